"""Developer studies of shapematch-warp: run from the repository root as ``python -m tools.NAME``.

- ``extremes``: the stability matrix at the extremes (``docs/extremes.md``);
- ``rest``: do resting contacts (stacks, piles, slopes) stay at rest;
- ``pile``: the cost of object-object contact in piles of 100 to 10 000 objects;
- ``bench_ab``: this checkout's throughput against an earlier commit's, in one process;
- ``error_budget``: what ``shapematch run --max-error E`` picks, and achieves against tradeoff's reference;
- ``render_preview``: a quick matplotlib picture of a USD frame (the README's gallery);
- ``blender_check``: opens an output file in Blender (run inside Blender's Python).

The tests import them the same way (``from tools import rest``). The user
commands (``shapematch run``, ``bench``, ``tradeoff``) are in ``shapematch_warp``.
"""

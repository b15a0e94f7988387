"""Throughput of this checkout against an earlier commit, in one process, frame by frame in turns.

Run as ``python -m tools.bench_ab BASE [--markdown]`` from the repository
root. BASE's ``shapematch_warp`` and ``kernels`` are extracted (``git
archive``) into a temporary package ``shapematch_base``, so both versions of
the solver run side by side in one process under the same machine load: each
round times one frame (``--substeps`` substeps) of every version on its own
copy of the bench's icospheres (``shapematch bench``'s rows), and the best
round of each is kept [vertex-steps/s]. Both run the same settings (the
production preset's by default); ``--reassociate`` adds a third column, this
checkout with ``Solver(reassociate=True)``. The timed frames start from the
drop, in the air, as in ``shapematch bench``; ``--settle S`` starts them
instead from each version's own state S seconds later (S = 2.5: the
icospheres have landed, bounced and rest on the ground).
"""

from __future__ import annotations

import argparse
import importlib
import math
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import warp as wp

from shapematch_warp import bench
from shapematch_warp.args import int_at_least, number_at_least
from shapematch_warp.solver import Solver

ROOT = Path(__file__).resolve().parent.parent
CASES = (
    ("1000 x 642", 1000, 3, "rigid", 1),
    ("1000 x 642", 1000, 3, "linear", 1),
    ("1000 x 642", 1000, 3, "quadratic", 1),
    ("10000 x 42", 10000, 1, "rigid", 1),
    ("10000 x 42", 10000, 1, "linear", 1),
    ("10000 x 42", 10000, 1, "quadratic", 1),
    ("1000 x 642", 1000, 3, "linear", 8),
)


def import_base(commit: str, into: Path):
    """Imports ``commit``'s package as ``shapematch_base`` from a copy under ``into``; returns the module."""
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", commit, "shapematch_warp", "kernels"],
        check=True,
        capture_output=True,
    ).stdout
    tar_path = into / "base.tar"
    tar_path.write_bytes(archive)
    with tarfile.open(tar_path) as tar:
        tar.extractall(into, filter="data")
    package = into / "shapematch_base"
    (into / "shapematch_warp").rename(package)
    shutil.move(str(into / "kernels"), str(package / "kernels"))
    sys.path.insert(0, str(into))
    return importlib.import_module("shapematch_base")


def measure(case, versions, substeps: int, rounds: int, settle: float = 0.0) -> list[float]:
    """Best rate [vertex-steps/s] of each ``(build_icospheres, Solver, kwargs)`` in ``versions``.

    Timed frames start ``settle`` seconds after the drop (at 60 frames/s).
    """
    _label, objects, subdiv, model_name, clusters = case
    dt = 1.0 / (60 * substeps)
    runs = []
    for build, solver_cls, kwargs in versions:
        model = build(objects, subdiv, model_name, clusters=clusters)
        vertex_count = model.vertex_count
        solver = solver_cls(model, dt, **kwargs)
        state, contacts = model.state(), model.contacts()
        solver.advance(state, substeps, contacts)  # compile, capture and warm up
        start = model.state()  # the drop
        if settle > 0:
            state.assign(start)
            solver.advance(state, substeps * round(60 * settle), contacts)
            start.assign(state)
        runs.append((start, solver, state, contacts))
    best = [math.inf] * len(runs)
    for r in range(rounds):
        for k, (start, solver, state, contacts) in enumerate(runs):
            if r % 4 == 0:
                state.assign(start)  # in the air from the drop, or on the ground after --settle
            t0 = time.perf_counter()
            solver.advance(state, substeps, contacts)
            best[k] = min(best[k], time.perf_counter() - t0)
    for _start, solver, *_ in runs:
        solver.close()
    vertex_steps = vertex_count * substeps
    return [vertex_steps / b for b in best]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench_ab", description=__doc__.split("\n")[0])
    p.add_argument("base", help="the commit to compare with (e.g. a tag, HEAD~3)")
    p.add_argument("--substeps", type=int_at_least(1), default=bench.PRODUCTION["substeps"])
    p.add_argument("--rounds", type=int_at_least(1), default=16, help="timed frames per version and case")
    p.add_argument("--reassociate", action="store_true", help="also this checkout with reassociate=True")
    after = "time the frames from S seconds after the drop"
    p.add_argument("--settle", type=number_at_least(0.0), default=0.0, metavar="S", help=after)
    p.add_argument("--only", default=None, help="run only cases whose model contains this")
    p.add_argument("--markdown", action="store_true", help="print a BENCHMARKS.md section")
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    wp.config.log_level = wp.LOG_WARNING
    settings = {k: bench.PRODUCTION[k] for k in ("polar", "polar_iterations", "accumulate64")}
    with tempfile.TemporaryDirectory() as tmp:
        try:
            base = import_base(args.base, Path(tmp))
        except subprocess.CalledProcessError as exc:
            print(f"{p.prog}: error: {args.base}: {exc.stderr.decode().strip()}", file=sys.stderr)
            return 2
        base_bench = importlib.import_module("shapematch_base.bench")
        base_solver = importlib.import_module("shapematch_base.solver").Solver
        versions = [
            (base_bench.build_icospheres, base_solver, settings),
            (bench.build_icospheres, Solver, settings),
        ]
        names = [f"{args.base}", "this checkout"]
        if args.reassociate:
            versions.append((bench.build_icospheres, Solver, {**settings, "reassociate": True}))
            names.append("reassociate")
        rows = []
        for case in CASES:
            if args.only and args.only not in case[3]:
                continue
            rates = measure(case, versions, args.substeps, args.rounds, args.settle)
            rows.append((case, rates))
            groups = f", {case[4]} clusters" if case[4] > 1 else ""
            print(f"  {case[0]} {case[3]}{groups}: " + ", ".join(f"{n} {r / 1e6:.1f} M/s" for n, r in
                  zip(names, rates, strict=True)), file=sys.stderr)  # fmt: skip
        del base
    head = "| objects x vertices | model | groups | " + " | ".join(f"{n} [M/s]" for n in names)
    head += " | " + " | ".join(f"{n} / {names[0]}" for n in names[1:]) + " |"
    lines = [head, "|---|---|---:|" + "---:|" * (2 * len(names) - 1)]
    for case, rates in rows:
        cells = [f"{r / 1e6:.1f}" for r in rates] + [f"{r / rates[0]:.2f}" for r in rates[1:]]
        lines.append(f"| {case[0]} | {case[3]} | {case[4]} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    if args.markdown:
        title = f"This checkout against {args.base}"
        title += f", from {args.settle:g} s after the drop" if args.settle > 0 else ", in the air"
        heading = bench.section_heading(title, "python -m tools.bench_ab", argv)
        print(f"{heading}\n\n{table}")
    else:
        print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())

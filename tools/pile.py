"""Collision benchmark: piles of 100, 1000 and 10 000 objects (``python -m tools.pile``).

Mixed balls, cubes and pills (the shapes of ``scenes/pile.toml``) are
dropped into an open box of static colliders sized to the object count, so
that the pile's density is the same at every size; after it has settled
for ``settle`` frames, a few frames are timed. Reported per size: the cost
per object-step [µs] (wall time per substep / objects), its ratio to the
smallest size (the goal: within 2x from 100 to 10 000, i.e. the cost grows
with the touching pairs, not with their square), and the share of the
substep spent in object-object contact (broad phase, the narrow-phase
passes, applying). ``--iterations 1,2`` also times each size at each count
of projections per substep (``[collisions] iterations``), in the same
process. ``--sleep`` also times each pile with ``[sleep]`` (default
settings; ``kernels/sleep.py``) after the same settling, with the share of
objects asleep when the timing starts: with the default 30 frames of
settling none is, and the row is what sleeping costs; with a longer
``--settle``, what it saves. Machines here are noisy: compare within one run.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import warp as wp

from shapematch_warp.args import int_at_least, int_list
from shapematch_warp.bench import section_heading
from shapematch_warp.builder import MAX_CONTACT_PROJECTIONS, Material, ModelBuilder
from shapematch_warp.meshes import make_primitive
from shapematch_warp.solver import Solver


def build_pile(count: int, device=None, seed: int = 0, iterations: int = 2, sleep: bool = False):
    """``count`` objects above an open box of static colliders, colliding with each other.

    ``iterations``: projections per substep (``Collisions.iterations``);
    ``sleep``: still objects sleep (``ModelBuilder.set_sleep`` defaults).
    """
    shapes = [
        make_primitive("icosphere", subdivisions=1, radius=0.2),
        make_primitive("box", extents=[0.3, 0.3, 0.3], subdivisions=2),
        make_primitive("capsule", radius=0.1, height=0.25, segments=8, cap_rings=2),
    ]
    side = math.ceil(math.sqrt(count / 3.0))  # 3 layers of objects in the air
    half = 0.55 * side / 2 + 0.3
    b = ModelBuilder()
    b.set_ground(0.0, 0.2, 0.6)
    b.set_collisions(thickness=0.01, restitution=0.2, friction=0.5, resolution=24, iterations=iterations)
    if sleep:
        b.set_sleep()
    for cx, cy, ex, ey in [
        (half, 0, 0.1, half),
        (-half, 0, 0.1, half),
        (0, half, half, 0.1),
        (0, -half, half, 0.1),
    ]:
        b.add_box_collider((cx, cy, 1.25), (ex, ey, 1.25), friction=0.5)
    rng = np.random.default_rng(seed)
    mat = Material(model="quadratic", stiffness=3e4, beta=0.4, damping=2.0)
    for k in range(count):
        i, j, layer = k % side, (k // side) % side, k // (side * side)
        mesh = shapes[k % 3]
        pos = (0.55 * (i - (side - 1) / 2), 0.55 * (j - (side - 1) / 2), 0.4 + 0.55 * layer)
        q = rng.normal(size=4)
        b.add_object(mesh.vertices, mesh.faces, mat, position=pos, rotation=q / np.linalg.norm(q))
    return b.finalize(device=device)


def measure(
    count: int, substeps: int, settle: int, frames: int, iterations: int = 2, sleep: bool = False
) -> dict:
    """Settles a pile of ``count`` objects, then times ``frames`` frames."""
    model = build_pile(count, iterations=iterations, sleep=sleep)
    solver = Solver(model, 1.0 / (60 * substeps))
    state, contacts = model.state(), model.contacts()
    for _ in range(settle):
        solver.advance(state, substeps, contacts)
    asleep = float(state.sleeping().mean())
    solver.phase_seconds = {"step": 0.0, "contacts": 0.0}
    t0 = time.perf_counter()
    for _ in range(frames):
        solver.advance(state, substeps, contacts)
    wall = time.perf_counter() - t0
    solver.close()
    steps = frames * substeps
    return {
        "objects": count,
        "iterations": iterations,
        "sleep": sleep,
        "asleep": asleep,
        "vertices": model.vertex_count,
        "us_per_object_step": 1e6 * wall / steps / count,
        "vertex_steps_per_s": model.vertex_count * steps / wall,
        "contact_share": solver.phase_seconds["contacts"] / max(1e-12, sum(solver.phase_seconds.values())),
    }


def main(argv: list[str] | None = None) -> int:
    """Runs the pile benchmark and prints a Markdown table."""
    p = argparse.ArgumentParser(prog="python -m tools.pile", description=__doc__.split("\n")[0])
    p.add_argument(
        "--sizes", type=int_list(), default=[100, 1000, 10000], help="object counts, comma separated"
    )
    p.add_argument("--substeps", type=int_at_least(1), default=8)
    p.add_argument("--settle", type=int_at_least(0), default=30, help="frames before timing (the pile forms)")
    p.add_argument("--frames", type=int_at_least(1), default=5, help="frames timed")
    p.add_argument(
        "--iterations",
        type=int_list(1, MAX_CONTACT_PROJECTIONS),
        default=[2],
        help=f"projections per substep (1 to {MAX_CONTACT_PROJECTIONS}), comma separated",
    )
    p.add_argument("--sleep", action="store_true", help="also time each pile with [sleep]")
    p.add_argument(
        "--markdown", action="store_true", help="print a BENCHMARKS.md section (heading, provenance)"
    )
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    wp.config.log_level = wp.LOG_WARNING
    counts = args.iterations
    sleeps = [False, True] if args.sleep else [False]
    rows = [
        measure(n, args.substeps, args.settle, args.frames, k, sleep)
        for n in args.sizes
        for k in counts
        for sleep in sleeps
    ]
    # Ratios against the smallest size at the same iterations, against the first
    # iteration count at the same size, and (sleep rows) against no sleep.
    key = {(r["objects"], r["iterations"], r["sleep"]): r["us_per_object_step"] for r in rows}
    smallest = rows[0]["objects"]
    if args.markdown:
        print(f"{section_heading('Collisions: piles', 'python -m tools.pile', argv)}\n")
    header = "| objects | iterations | sleep | vertices | cost per object-step [µs] | vs smallest |"
    header += f" vs {counts[0]} iterations | vs no sleep | asleep | M vertex-steps/s | share in contacts |"
    print(header)
    print("|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        cost = r["us_per_object_step"]
        n, k, sleep = r["objects"], r["iterations"], r["sleep"]
        print(
            f"| {n} | {k} | {'on' if sleep else 'off'} | {r['vertices']} | {cost:.2f} | "
            f"{cost / key[(smallest, k, sleep)]:.2f} | {cost / key[(n, counts[0], sleep)]:.2f} | "
            f"{cost / key[(n, k, False)]:.2f} | {r['asleep']:.0%} | {r['vertex_steps_per_s'] / 1e6:.1f} "
            f"| {r['contact_share']:.0%} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

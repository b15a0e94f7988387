"""What Ray costs a sweep: the sweep on a local Ray against its variants one after another in one process.

    python -m tools.sweep_overhead scenes/sweep_three_shapes.toml --workers 2

Prints, for the same variants on this machine: Ray's start; the sweep's wall
time once Ray is up and the sum of its tasks' in-task seconds; the
per-task overhead, (workers x wall - sum of task seconds) / tasks, i.e. the
worker time a task spends outside its simulation (scheduling, a worker
process's Warp start and kernel load, moving the USD bytes); the round trip
of an empty task; and the same variants run by ``run_scene`` one after
another in this process with ``--threads`` (default: the CPU count; this
one first, so it also loads the kernels) and with 1 thread. Output goes to a temporary folder that is deleted.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time
from pathlib import Path

from shapematch_warp.args import init_warp, int_at_least
from shapematch_warp.run import run_scene
from shapematch_warp.scene_file import scene_from_data
from shapematch_warp.sweep import run_sweep
from shapematch_warp.sweep_file import load_sweep


def _noop():
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.sweep_overhead", description=__doc__.splitlines()[0])
    p.add_argument("sweep", metavar="SWEEP.toml")
    p.add_argument("--workers", type=int_at_least(1), default=os.cpu_count() or 1, metavar="N")
    p.add_argument("--threads", type=int_at_least(1), default=os.cpu_count() or 1, metavar="N")
    p.add_argument("--round-trips", type=int_at_least(1), default=50, metavar="N")
    args = p.parse_args(argv)
    import ray

    sweep = load_sweep(args.sweep)
    n = len(sweep.variants)
    with tempfile.TemporaryDirectory(prefix="sweep-overhead-") as tmp:
        t = time.perf_counter()
        ray.init(num_cpus=args.workers, include_dashboard=False, logging_level=logging.WARNING)
        ray_start = time.perf_counter() - t
        try:
            summary = run_sweep(sweep, Path(tmp) / "ray", progress=False)
            noop = ray.remote(_noop).options(num_cpus=1)
            ray.get([noop.remote() for _ in range(4 * args.workers)])
            t = time.perf_counter()
            for _ in range(args.round_trips):
                ray.get(noop.remote())
            round_trip = (time.perf_counter() - t) / args.round_trips
        finally:
            ray.shutdown()
        sequential = {}
        t = time.perf_counter()
        init_warp()
        warp_start = time.perf_counter() - t
        for threads in dict.fromkeys((args.threads, 1)):
            out = Path(tmp) / f"seq{threads}"
            out.mkdir()
            t = time.perf_counter()
            for v in sweep.variants:
                scene = scene_from_data(v.data, file="<variant>", base_dir=sweep.base_dir)
                run_scene(scene, out / f"{v.id}.usd", threads=threads)
            sequential[threads] = time.perf_counter() - t
    overhead = (args.workers * summary.seconds - summary.task_seconds) / n
    lines = [
        ("Ray start", f"{ray_start:.2f} s"),
        ("sweep on Ray (Ray up)", f"{summary.seconds:.2f} s wall, tasks {summary.task_seconds:.2f} s"),
        ("Ray start + sweep", f"{ray_start + summary.seconds:.2f} s"),
        ("overhead per task", f"{overhead:.3f} s = (workers x wall - task seconds) / tasks"),
        ("empty task round trip", f"{1e3 * round_trip:.2f} ms"),
        ("one process: Warp start", f"{warp_start:.2f} s"),
    ]
    lines += [(f"one process, {k} thread(s), in turn", f"{s:.2f} s") for k, s in sequential.items()]
    print(f"{sweep.file}: {n} variants, local Ray of {args.workers} CPUs")
    for label, value in lines:
        print(f"  {label:36s} {value}")
    return 0 if summary.failed == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""``shapematch sweep``: many variants of a scene, one Ray task each, on this machine or a cluster.

Example:
    shapematch sweep scenes/sweep_three_shapes.toml --out sweep_out            # local Ray, all cores
    shapematch sweep scenes/sweep_three_shapes.toml --out sweep_out --address HEAD:6379

Each variant (see :mod:`shapematch_warp.sweep_file`) is one Ray task that
runs one simulation (one CPU, one thread; or one GPU with ``device =
"cuda"``) and returns its USD file's bytes and its outcome; the driver writes
``DIR/<id>.usd`` atomically and rewrites ``DIR/results.csv`` (and
``results.parquet`` where pyarrow is importable) as each task finishes, then
``DIR/sweep.md`` (and ``sweep.png`` where matplotlib is importable) at the
end. A rerun skips the variants whose USD file exists and whose row says
``ok``. Ray retries a task whose worker process dies (``--retries``); a
variant that fails (e.g. diverges) is a ``failed`` row and the others go on.

Exit status: 0 every variant ok, 1 some failed, 2 invalid input (the sweep
file, a variant, the arguments, or Ray not installed).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from .args import handling_sigterm, int_at_least, number_above
from .errors import ShapematchError, SweepError
from .meshes import MeshError
from .sweep_file import Sweep, Variant, load_sweep
from .sweep_report import MEASURES, ResultsTable, write_report

__all__ = ["Outcome", "SweepSummary", "main", "run_sweep"]

PROG = "shapematch sweep"
REST_SPEED = 0.05
"""Speed [m/s] below which every vertex must stay for the scene to count as at rest."""

KILL_MARKER_ENV = "SHAPEMATCH_SWEEP_TEST_KILL_MARKER"
"""Test only: a task whose marker file (this variable's value) does not exist creates it and SIGKILLs
its own worker process, as ``kill -9`` would."""


class Outcome:
    """A :func:`~shapematch_warp.run.run_scene` observer that measures how a variant ends.

    Attributes after the run:
        max_penetration: deepest vertex below the ground plane at any frame's end [m] (0 without ground).
        kinetic_energy: ½ Σ m |v|² at the last frame [J].
        time_to_rest: the first time [s] after which every vertex stays slower than
            ``rest_speed`` to the end (0 if always); NaN if the last frame still moves.
    """

    def __init__(self, fps: float, ground_height: float | None, rest_speed: float = REST_SPEED):
        self.fps, self.ground_height, self.rest_speed = fps, ground_height, rest_speed
        self.max_penetration = 0.0
        self.kinetic_energy = math.nan
        self._mass: np.ndarray | None = None
        self._last_frame = -1
        self._last_moving = -1

    def __call__(self, frame: int, state, model) -> None:
        if self._mass is None:
            self._mass = model.vertex_mass.numpy().astype(np.float64)
        v2 = np.einsum("ij,ij->i", v := state.velocities(), v)
        if self.ground_height is not None:
            low = float(state.positions()[:, 2].min())
            self.max_penetration = max(self.max_penetration, self.ground_height - low)
        self.kinetic_energy = 0.5 * float(np.dot(self._mass, v2))
        if float(v2.max(initial=0.0)) >= self.rest_speed**2:
            self._last_moving = frame
        self._last_frame = frame

    @property
    def time_to_rest(self) -> float:
        if self._last_frame < 0 or self._last_moving == self._last_frame:
            return math.nan
        return (self._last_moving + 1) / self.fps


# ---------------------------------------------------------------------------
# The task (runs in a Ray worker process)

_warp_ready = False


def run_variant(
    data: dict, base_dir: str, device: str, threads: int, kill_marker: str | None = None
) -> dict[str, Any]:
    """Runs one variant in this process; returns its row's values and the USD file's bytes.

    Returns:
        ``status`` (``"ok"``/``"failed"``), ``error`` (one line or ``""``),
        ``wall_s`` [s], ``vertex_steps_per_s``, the :data:`MEASURES`, and
        ``usd`` (bytes; None when failed).
    """
    global _warp_ready
    if kill_marker and not os.path.exists(kill_marker):
        Path(kill_marker).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    from .args import init_warp
    from .run import run_scene
    from .scene_file import scene_from_data

    if not _warp_ready:
        init_warp(verbose=False)
        _warp_ready = True
    start = time.perf_counter()
    row: dict[str, Any] = {"status": "failed", "error": "", "usd": None}
    row.update(dict.fromkeys(("vertex_steps_per_s", *MEASURES), math.nan))
    with tempfile.TemporaryDirectory(prefix="shapematch-sweep-") as tmp:
        out = Path(tmp) / "variant.usd"
        try:
            scene = scene_from_data(data, file="<variant>", base_dir=base_dir)
            ground = scene.ground.height if scene.ground is not None else None
            outcome = Outcome(scene.simulation.fps, ground)
            summary = run_scene(scene, out, device=device, threads=threads, observer=outcome)
            row.update(
                status="ok",
                vertex_steps_per_s=summary.vertex_steps_per_second,
                max_penetration_m=outcome.max_penetration,
                final_kinetic_energy_J=outcome.kinetic_energy,
                time_to_rest_s=outcome.time_to_rest,
                usd=out.read_bytes(),
            )
        except (ShapematchError, MeshError) as exc:
            row["error"] = str(exc)
    row["wall_s"] = time.perf_counter() - start
    return row


# ---------------------------------------------------------------------------
# The driver


@dataclass(frozen=True)
class SweepSummary:
    """What a sweep did.

    Attributes:
        variants: distinct variants in the sweep.
        skipped: variants complete from an earlier run (not run again).
        ran: tasks submitted in this run.
        ok: variants whose row says ok at the end (skipped ones included).
        failed: variants whose row says failed.
        seconds: wall time of this run [s].
        task_seconds: sum of the in-task wall seconds of this run's tasks [s].
        out: the output folder.
    """

    variants: int
    skipped: int
    ran: int
    ok: int
    failed: int
    seconds: float
    task_seconds: float
    out: Path

    def line(self) -> str:
        """One line for people."""
        return (
            f"sweep: {self.variants} variants, {self.ok} ok, {self.failed} failed, "
            f"{self.skipped} skipped (done before); {self.ran} run in {self.seconds:.1f} s "
            f"(tasks {self.task_seconds:.1f} s) -> {self.out}"
        )


class SweepProgress:
    """Progress over variants: one redrawn line on a terminal, a plain line every ``interval`` s off one.

    ``running`` counts the unfinished tasks up to the cluster's CPUs (GPUs for CUDA
    variants); the ETA is the mean time per finished variant since submission
    times the variants left.

    Args:
        total: variants to run in this run.
        stream: where to write (default ``sys.stderr``).
        interval: seconds between plain lines [s].
    """

    def __init__(self, total: int, stream: TextIO | None = None, interval: float = 5.0):
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        self.interval = interval
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._start = time.perf_counter()
        self._last = -math.inf
        self._drawn = False

    def start(self) -> None:
        """Restarts the clock (when the tasks are submitted: Ray's start is not in the ETA)."""
        self._start = time.perf_counter()

    def text(self, done: int, running: int, failed: int) -> str:
        elapsed = time.perf_counter() - self._start
        eta = elapsed / done * (self.total - done) if done else math.nan
        eta_text = f"ETA {eta:.0f} s" if math.isfinite(eta) else "ETA ?"
        return (
            f"sweep: {done}/{self.total} done, {running} running, {failed} failed, "
            f"{elapsed:.0f} s, {eta_text}"
        )

    def __call__(self, done: int, running: int, failed: int, final: bool = False) -> None:
        now = time.perf_counter()
        if not final and now - self._last < (0.1 if self.tty else self.interval):
            return
        self._last = now
        if self.tty:
            self.stream.write(f"\r{self.text(done, running, failed)}\x1b[K" + ("\n" if final else ""))
            self._drawn = not final
        else:
            self.stream.write(self.text(done, running, failed) + "\n")
        self.stream.flush()


def _start_ray(address: str | None, workers: int | None) -> bool:
    """Connects to Ray unless it is initialised already; returns whether this call started it."""
    try:
        import ray
    except ImportError:
        raise SweepError("sweep needs Ray: pip install 'shapematch-warp[sweep]'") from None
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
    address = address or os.environ.get("RAY_ADDRESS") or None
    handler = signal.getsignal(signal.SIGTERM)
    if address:
        ray.init(address=address, **kwargs)
    else:
        ray.init(num_cpus=workers, include_dashboard=False, **kwargs)
    try:
        signal.signal(signal.SIGTERM, handler)  # ray.init installs its own; the caller's stays
    except (ValueError, TypeError):
        pass  # not the main thread, or a handler set outside Python
    return True


def _error_of(exc: BaseException) -> str:
    """One line for a task that Ray could not complete (its process died past the retries, a bug)."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:300]}"


def run_sweep(
    sweep: Sweep,
    out_dir: str | os.PathLike,
    *,
    address: str | None = None,
    workers: int | None = None,
    retries: int = 3,
    progress: SweepProgress | bool | None = True,
) -> SweepSummary:
    """Runs the variants of ``sweep`` not complete in ``out_dir`` as Ray tasks.

    Uses Ray as it is where ``ray.init`` was called already (and leaves it
    running); otherwise joins ``address`` (or ``RAY_ADDRESS``) or starts a
    local instance of ``workers`` CPUs (default: all), and stops it at the end.

    Args:
        sweep: from :func:`~shapematch_warp.sweep_file.load_sweep`.
        out_dir: the output folder (created if missing).
        retries: Ray's retries of a task whose worker process dies.
        progress: a :class:`SweepProgress`, True for one on stderr, False or None for none.

    Raises:
        SweepError: the output folder cannot be made, or Ray is not installed.
    """
    start = time.perf_counter()
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SweepError(f"{out}: cannot create the output folder: {exc.strerror or exc}") from exc
    table = ResultsTable(out, sweep)
    todo = [v for v in sweep.variants if not table.complete(v)]
    skipped = len(sweep.variants) - len(todo)
    if progress is True:
        progress = SweepProgress(len(todo))
    task_seconds = 0.0
    if todo:
        started = _start_ray(address, workers)
        try:
            task_seconds = _drive(sweep, todo, table, retries, progress or None)
        finally:
            if started:
                import ray

                ray.shutdown()
    table.write()
    write_report(out, sweep, table)
    return SweepSummary(
        variants=len(sweep.variants), skipped=skipped, ran=len(todo), ok=table.count("ok"),
        failed=table.count("failed"), seconds=time.perf_counter() - start,
        task_seconds=task_seconds, out=out,
    )  # fmt: skip


def _drive(
    sweep: Sweep, todo: list[Variant], table: ResultsTable, retries: int, progress: SweepProgress | None
) -> float:
    """Submits one task per variant and records each as it finishes; returns the tasks' seconds."""
    import ray

    gpu = sweep.device == "cuda"
    task = ray.remote(run_variant).options(
        num_cpus=1, num_gpus=1 if gpu else 0, max_retries=retries, retry_exceptions=False
    )
    marker = os.environ.get(KILL_MARKER_ENV) or None
    device = "cuda:0" if gpu else "cpu"  # Ray makes the task's GPU the only visible one
    base = str(sweep.base_dir)
    slots = int(ray.cluster_resources().get("GPU" if gpu else "CPU", 0))
    if gpu and slots < 1:
        raise SweepError(f'{sweep.file}: device = "cuda", but the Ray cluster has no GPU')
    slots = max(1, slots)
    pending = {task.remote(v.data, base, device, 1, marker): v for v in todo}
    if progress is not None:
        progress.start()
    done = failed = 0
    task_seconds = 0.0
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
        if _terminated.is_set():
            raise Terminated()
        for ref in ready:
            variant = pending.pop(ref)
            try:
                row = ray.get(ref)
            except ray.exceptions.RayError as exc:
                row = {"status": "failed", "error": _error_of(exc), "usd": None}
            usd = row.pop("usd", None)
            if usd is not None:
                _write_atomic(table.usd_path(variant), usd)
            task_seconds += row.get("wall_s", 0.0) if math.isfinite(row.get("wall_s", math.nan)) else 0.0
            table.record(variant, row)
            table.write()
            done += 1
            failed += row["status"] != "ok"
        if progress is not None and pending:
            progress(done, min(len(pending), slots), failed)
    if progress is not None:
        progress(done, 0, failed, final=True)
    return task_seconds


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------
# Command line


def build_parser() -> argparse.ArgumentParser:
    """The sweep command's argument parser."""
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Run many variants of a scene as Ray tasks (local or on a cluster); "
        "write one USD per variant, results.csv and sweep.md.",
    )
    p.add_argument("sweep", metavar="SWEEP.toml", help="sweep file (see shapematch_warp/sweep_file.py)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (a rerun resumes in it)")
    p.add_argument(
        "--address",
        metavar="ADDR",
        help="join the Ray cluster at ADDR, e.g. HEAD:6379 (default: RAY_ADDRESS, else a local instance)",
    )
    p.add_argument(
        "--workers",
        type=int_at_least(1),
        metavar="N",
        help="CPUs of the local Ray instance, one variant each (default: this machine's cores)",
    )
    p.add_argument(
        "--retries",
        type=int_at_least(0),
        default=3,
        metavar="N",
        help="retries of a task whose worker process dies (default 3)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    p.add_argument(
        "--progress-interval",
        type=number_above(0.0),
        default=5.0,
        metavar="S",
        help="seconds between progress lines when stderr is not a terminal (default 5)",
    )
    return p


class Terminated(Exception):
    """SIGTERM arrived: the driver stops at its next wait (within a second)."""


_terminated = threading.Event()


def _on_sigterm(signum, frame):
    # Only a flag: an exception raised inside ray.wait would become Ray's SystemExit(1).
    _terminated.set()


def main(argv: list[str] | None = None) -> int:
    """Runs ``shapematch sweep``; returns the exit status (0 all ok, 1 some failed, 2 invalid input).

    SIGTERM exits with status 143 after stopping a local Ray instance; the rows written so far stay.
    """
    args = build_parser().parse_args(argv)
    _terminated.clear()
    with handling_sigterm(_on_sigterm):
        return _main(args)


def _main(args: argparse.Namespace) -> int:
    if args.workers is not None and (args.address or os.environ.get("RAY_ADDRESS")):
        print(f"{PROG}: error: --workers is for a local Ray instance, not --address", file=sys.stderr)
        return 2
    try:
        sweep = load_sweep(args.sweep)
        table = ResultsTable(Path(args.out), sweep)
        pending = sum(not table.complete(v) for v in sweep.variants)
        if not args.quiet:
            n = len(sweep.variants)
            print(
                f"{sweep.file}: {n} variants of {sweep.scene_file}, {n - pending} complete in {args.out}",
                file=sys.stderr,
            )
        progress = None if args.quiet else SweepProgress(pending, interval=args.progress_interval)
        summary = run_sweep(
            sweep, args.out, address=args.address, workers=args.workers, retries=args.retries,
            progress=progress,
        )  # fmt: skip
    except SweepError as exc:
        print(f"shapematch: error: {exc}", file=sys.stderr, flush=True)
        return 2
    except Terminated:
        print("shapematch: error: terminated", file=sys.stderr, flush=True)
        return 143
    if not args.quiet:
        print(summary.line(), flush=True)
    return 0 if summary.failed == 0 else 1

"""The ``shapematch`` command (also ``python -m shapematch_warp``).

Subcommands:
    run SCENE.toml        simulate a scene file and write a USD animation.
    bench                 throughput benchmark (shapematch_warp.bench).
    tradeoff [SCENE...]   speed against accuracy of the solver knobs (shapematch_warp.tradeoff).
    sweep SWEEP.toml      many variants of a scene as Ray tasks (shapematch_warp.sweep).

Developer studies (rest stability, the extremes matrix, the pile benchmark)
are tools, run as ``python -m tools.NAME`` from the repository root.

Adding a subcommand: either write ``_register_NAME(subparsers)`` that adds its
parser with ``set_defaults(handler=...)`` (the handler takes the parsed
arguments and returns the exit status) and list it in ``_COMMANDS``, or, for a
module that already has its own ``main(argv) -> int``, add one line to
``_DELEGATED``.

Exit status: 0 success, 1 a run failed on valid input (e.g. the simulation
diverged), 2 invalid input (scene, mesh, output path, arguments) or a scene
over the memory limit, 130 interrupted (SIGINT), 143 terminated (SIGTERM).
Errors are one line on stderr, ``shapematch: error: ...``, never a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import signal
import sys
import threading
import time
from typing import TextIO

from .args import (
    byte_size,
    handling_sigterm,
    init_warp,
    int_at_least,
    number_above,
    number_between,
    resolve_device,
)
from .errors import ShapematchError, SimulationError
from .meshes import MeshError
from .quality import QUALITY_PRESETS

PROG = "shapematch"

# name -> (module with main(argv) -> int, help line). Each parses its own arguments.
_DELEGATED: dict[str, tuple[str, str]] = {
    "bench": ("shapematch_warp.bench", "throughput benchmark (vertex-steps/s) against baselines"),
    "tradeoff": ("shapematch_warp.tradeoff", "measure speed against accuracy of every solver knob"),
    "sweep": ("shapematch_warp.sweep", "run many variants of a scene as Ray tasks (local or a cluster)"),
}


class Terminated(BaseException):
    """Raised in the main thread by SIGTERM, so that cleanup (the writer's abort) runs as on Ctrl-C."""


class ProgressBar:
    """A one-line progress bar with frames per second, redrawn in place.

    Draws only when ``stream`` is a terminal, at most ten times a second.

    Args:
        stream: where to draw (default ``sys.stderr``).
        width: bar width in characters.
    """

    def __init__(self, stream: TextIO | None = None, width: int = 30):
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self._start: float | None = None
        self._last_draw = 0.0
        self._drawn = False

    def message(self, text: str) -> None:
        """Shows ``text`` on the bar's line (e.g. what happens before the first frame)."""
        if self.enabled:
            self._draw(text)

    def _draw(self, text: str) -> None:
        # Erase to the end of the line: a shorter text must not leave a tail behind.
        self.stream.write(f"\r{text}\x1b[K")
        self.stream.flush()
        self._drawn = True

    def __call__(self, frame: int, frames: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self._start is None:
            # Frame 0 is the initial state: the rate counts from here.
            self._start = now
        if frame < frames and now - self._last_draw < 0.1:
            return
        self._last_draw = now
        elapsed = now - self._start
        fraction = frame / frames if frames else 1.0
        filled = round(self.width * fraction)
        bar = "#" * filled + "-" * (self.width - filled)
        rate = frame / elapsed if elapsed > 0 and frame else 0.0
        eta = (frames - frame) / rate if rate > 0 else 0.0
        self._draw(f"[{bar}] {frame}/{frames} frames  {rate:6.1f} fps  ETA {eta:5.0f} s")

    def clear(self) -> None:
        """Erases the bar's line (a message that is done with)."""
        if self._drawn:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._drawn = False

    def close(self) -> None:
        """Ends the bar's line, so that what follows starts on a fresh one."""
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False


class ProgressLog:
    """Progress as plain lines, for a stream that is not a terminal (a render farm's log).

    Writes ``progress: 120/180 frames (67%), 45.2 fps, ETA 1 s`` at most
    every ``interval`` seconds, and always once for the last frame.

    Args:
        stream: where to write (default ``sys.stderr``).
        interval: seconds between lines [s].
    """

    def __init__(self, stream: TextIO | None = None, interval: float = 5.0):
        self.stream = stream if stream is not None else sys.stderr
        self.interval = interval
        self._start: float | None = None
        self._last = 0.0

    def __call__(self, frame: int, frames: int) -> None:
        now = time.perf_counter()
        if self._start is None:
            self._start = self._last = now
            return
        if frame < frames and now - self._last < self.interval:
            return
        self._last = now
        elapsed = now - self._start
        rate = frame / elapsed if elapsed > 0 else 0.0
        eta = (frames - frame) / rate if rate > 0 else 0.0
        percent = 100 * frame // frames if frames else 100
        line = f"progress: {frame}/{frames} frames ({percent}%), {rate:.1f} fps, ETA {eta:.0f} s"
        self.stream.write(line + "\n")
        self.stream.flush()


class _Stages:
    """Reports run_scene's stages: a ``compiling kernels ...`` line once compiling takes over a second.

    On a terminal the line shares the progress bar's; elsewhere it is one
    plain line, ``compiling kernels ... 4.1 s``, ended when the solver is ready.
    """

    def __init__(self, bar: ProgressBar, stream: TextIO, enabled: bool, after: float = 1.0):
        self.bar, self.stream, self.enabled, self.after = bar, stream, enabled, after
        self._timer: threading.Timer | None = None
        self._lock = threading.Lock()
        self._shown = False
        self._start = 0.0

    def __call__(self, name: str) -> None:
        if not self.enabled:
            return
        if name == "compiling":
            self._start = time.perf_counter()
            self._timer = threading.Timer(self.after, self._show)
            self._timer.daemon = True
            self._timer.start()
        elif name == "simulating":
            self.finish()

    def _show(self) -> None:
        with self._lock:
            self._shown = True
            if self.bar.enabled:
                self.bar.message("compiling kernels ...")
            else:
                self.stream.write("compiling kernels ...")
                self.stream.flush()

    def finish(self) -> None:
        """Stops the timer; ends the line with the time taken where it was shown."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        with self._lock:
            if self._shown and not self.bar.enabled:
                self.stream.write(f" {time.perf_counter() - self._start:.1f} s\n")
                self.stream.flush()
            self._shown = False


def _register_run(subparsers) -> None:
    p = subparsers.add_parser(
        "run",
        help="simulate a scene file and write a USD animation",
        description="Simulate a scene file (TOML) and write its animation as USD.",
    )
    p.add_argument("scene", metavar="SCENE.toml", help="scene file")
    p.add_argument(
        "-o", "--output", metavar="OUT.usd", help="output file (.usd, .usdc or .usda); default SCENE.usd here"
    )
    p.add_argument(
        "--frames", type=int_at_least(0), metavar="N", help="frames after frame 0 (default: the scene's)"
    )
    p.add_argument("--device", metavar="DEVICE", help="Warp device, e.g. cpu or cuda:0 (default: Warp's)")
    p.add_argument("--precision", choices=("float32", "float64"), help="override the scene's precision")
    settings = p.add_mutually_exclusive_group()
    settings.add_argument(
        "--quality",
        choices=tuple(QUALITY_PRESETS),
        help="solver preset (substeps, precision, polar, accumulate64; see docs/tradeoff.md) "
        "replacing the scene's [simulation] settings (and its max_error); --precision still wins",
    )
    settings.add_argument(
        "--max-error",
        type=number_between(0.0, 1.0),
        metavar="E",
        help="error budget: RMS vertex error over the run / object RMS radius, worst object; a pilot "
        "picks the cheapest substeps, precision and polar that meet it, or exits 2 where the scene "
        "cannot (default: the scene's max_error)",
    )
    p.add_argument(
        "--threads",
        type=int_at_least(1),
        metavar="N",
        help="CPU threads launching shards (default: CPU count)",
    )
    p.add_argument("--no-write", action="store_true", help="simulate only, write no file")
    p.add_argument(
        "--max-memory",
        type=byte_size,
        metavar="SIZE",
        help="refuse (exit 2) a scene whose memory estimate is over SIZE: bytes, or K, M, G, T "
        "(powers of 1000; KiB .. TiB: of 1024), e.g. 8G (default: this machine's available memory)",
    )
    out = p.add_argument_group("output (override the scene's [output] table)")
    out.add_argument("--start-frame", type=int, metavar="N", help="time code of frame 0 (e.g. 1001)")
    out.add_argument(
        "--frame-step", type=int_at_least(1), metavar="N", help="write every Nth simulated frame"
    )
    out.add_argument("--up-axis", choices=("Y", "Z"), type=str.upper, help="up axis of the stage")
    out.add_argument(
        "--velocities",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="write per-point velocities for motion blur",
    )
    out.add_argument(
        "--normals", action="store_true", default=None, help="write normals recomputed per frame"
    )
    out.add_argument("--layer", choices=("full", "over"), help="a stage of its own, or over opinions only")
    msg = p.add_argument_group("messages")
    level = msg.add_mutually_exclusive_group()
    level.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="print only errors: no estimate, compiling, progress or summary line (the exit status tells)",
    )
    level.add_argument(
        "-v", "--verbose", action="store_true", help="also print Warp's own messages (greeting, module loads)"
    )
    msg.add_argument(
        "--progress-interval",
        type=number_above(0.0),
        default=5.0,
        metavar="S",
        help="seconds between progress lines when stderr is not a terminal (default 5)",
    )
    p.set_defaults(handler=_cmd_run)


_OUTPUT_FLAGS = ("start_frame", "frame_step", "up_axis", "velocities", "normals", "layer")


def _available_memory() -> int | None:
    """This machine's available memory [B] (Linux MemAvailable), or None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _on_sigterm(signum, frame):
    # Once: a second signal must not interrupt the cleanup the first one started.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated()


def _cmd_run(args: argparse.Namespace) -> int:
    with handling_sigterm(_on_sigterm):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from .estimate import estimate, format_bytes
    from .run import check_output_path, default_output_path, run_scene
    from .scene_file import load_scene

    scene = load_scene(args.scene)
    output = None
    if not args.no_write:
        output = check_output_path(args.output or default_output_path(scene))
    overrides = {k: getattr(args, k) for k in _OUTPUT_FLAGS if getattr(args, k) is not None}
    try:
        settings = dataclasses.replace(scene.output, **overrides)
    except ValueError as exc:
        _error(f"{scene.file}: {exc}")
        return 2

    init_warp(verbose=args.verbose)
    device = None
    if args.device is not None:
        try:
            device = resolve_device(args.device)
        except ValueError as exc:
            _error(f"--device {args.device}: {exc}")
            return 2
    import warp as wp

    device_name = str(wp.get_device(device))
    talk = not args.quiet
    bar = ProgressBar()

    budget = args.max_error
    if budget is None and args.quality is None:
        budget = scene.simulation.max_error
    if budget is not None:
        from .error_budget import choose_settings

        if talk:
            bar.message(f"max-error {budget:g}: pilot ...")
        try:
            scene, report = choose_settings(
                scene,
                budget,
                frames=args.frames,
                precision=args.precision,
                device=device,
                threads=args.threads,
                key="--max-error" if args.max_error is not None else "simulation.max_error",
            )
        finally:
            bar.clear()
        if talk:
            print(report.line(), file=sys.stderr, flush=True)

    est = estimate(
        scene,
        frames=args.frames,
        precision=args.precision,
        output_settings=settings,
        write=not args.no_write,
        usda=output is not None and str(output).endswith(".usda"),
    )
    if args.max_memory is not None:
        limit, what = args.max_memory, f"--max-memory {format_bytes(args.max_memory)}"
    else:
        limit, what = _available_memory(), "this machine's available memory"
        if limit is not None:
            what = f"the {format_bytes(limit)} available"
    if limit is not None and est.host_bytes > limit:
        need = format_bytes(est.host_bytes)
        _error(f"{scene.file}: needs ~{need} of memory ({est.counts()}), more than {what}")
        return 2
    if not device_name.startswith("cpu"):
        free = getattr(wp.get_device(device), "free_memory", None)
        if free and est.device_bytes > free:
            _error(
                f"{scene.file}: needs ~{format_bytes(est.device_bytes)} on {device_name} ({est.counts()}), "
                f"more than its {format_bytes(free)} free"
            )
            return 2

    if talk:
        print(est.line(device_name), file=sys.stderr, flush=True)
    progress = None
    if talk:
        progress = bar if bar.enabled else ProgressLog(interval=args.progress_interval)
    stages = _Stages(bar, sys.stderr, enabled=talk)
    try:
        summary = run_scene(
            scene,
            output,
            frames=args.frames,
            device=device,
            precision=args.precision,
            write=not args.no_write,
            progress=progress,
            threads=args.threads,
            quality=args.quality,
            output_settings=settings,
            events=stages,
        )
    finally:
        stages.finish()
        bar.close()
    if talk:
        print(summary.line(), flush=True)
    return 0


_COMMANDS = [_register_run]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of all subcommands."""
    from . import __version__

    parser = argparse.ArgumentParser(
        prog=PROG, description="Soft-body simulation by meshless shape matching, written as USD."
    )
    parser.add_argument("--version", action="version", version=_version_text(__version__))
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for register in _COMMANDS:
        register(sub)
    for name, (_module, help_text) in _DELEGATED.items():
        # Listed for --help only: main() hands these over before parsing.
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def _version_text(version: str) -> str:
    """``shapematch-warp X.Y.Z (warp A.B.C, usd-core D.E)``, from package metadata (nothing is imported)."""
    from importlib import metadata

    parts = []
    for dist, name in (("warp-lang", "warp"), ("usd-core", "usd-core")):
        try:
            parts.append(f"{name} {metadata.version(dist)}")
        except metadata.PackageNotFoundError:
            parts.append(f"{name} not installed")
    return f"shapematch-warp {version} ({', '.join(parts)})"


def _error(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    """Runs the command line; returns the exit status.

    Args:
        argv: arguments without the program name (default ``sys.argv[1:]``).
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        if argv and argv[0] in _DELEGATED:
            init_warp(verbose="--verbose" in argv)
            return importlib.import_module(_DELEGATED[argv[0]][0]).main(argv[1:])
        args = build_parser().parse_args(argv)
        return args.handler(args)
    except KeyboardInterrupt:
        _error("interrupted")
        return 130
    except Terminated:
        _error("terminated")
        return 143
    except SimulationError as exc:
        _error(str(exc))
        return 1
    except (ShapematchError, MeshError) as exc:
        _error(str(exc))
        return 2

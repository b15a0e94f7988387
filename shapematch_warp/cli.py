"""The ``shapematch`` command (also ``python -m shapematch_warp``).

Subcommands:
    run SCENE.toml        simulate a scene file and write a USD animation.
    bench                 throughput benchmark (shapematch_warp.bench).
    tradeoff [SCENE...]   speed against accuracy of the solver knobs (shapematch_warp.tradeoff).

Developer studies (rest stability, the extremes matrix, the pile benchmark)
are tools, run as ``python -m tools.NAME`` from the repository root.

Adding a subcommand: either write ``_register_NAME(subparsers)`` that adds its
parser with ``set_defaults(handler=...)`` (the handler takes the parsed
arguments and returns the exit status) and list it in ``_COMMANDS``, or, for a
module that already has its own ``main(argv) -> int``, add one line to
``_DELEGATED``.

Exit status: 0 success, 1 a run failed on valid input (e.g. the simulation
diverged), 2 invalid input (scene, mesh, output path, arguments), 130
interrupted. Errors are one line on stderr, ``shapematch: error: ...``, never a
traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from typing import TextIO

from .args import int_at_least, resolve_device
from .errors import ShapematchError, SimulationError
from .meshes import MeshError
from .quality import QUALITY_PRESETS

PROG = "shapematch"

# name -> (module with main(argv) -> int, help line). Each parses its own arguments.
_DELEGATED: dict[str, tuple[str, str]] = {
    "bench": ("shapematch_warp.bench", "throughput benchmark (vertex-steps/s) against baselines"),
    "tradeoff": ("shapematch_warp.tradeoff", "measure speed against accuracy of every solver knob"),
}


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

    def close(self) -> None:
        """Ends the bar's line, so that what follows starts on a fresh one."""
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False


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
    p.add_argument(
        "--quality",
        choices=tuple(QUALITY_PRESETS),
        help="solver preset (substeps, precision, polar, accumulate64; see docs/tradeoff.md) "
        "replacing the scene's [simulation] settings; --precision still wins",
    )
    p.add_argument(
        "--threads",
        type=int_at_least(1),
        metavar="N",
        help="CPU threads launching shards (default: CPU count)",
    )
    p.add_argument("--no-write", action="store_true", help="simulate only, write no file")
    p.set_defaults(handler=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    from .run import check_output_path, default_output_path, run_scene
    from .scene_file import load_scene

    scene = load_scene(args.scene)
    output = None
    if not args.no_write:
        output = check_output_path(args.output or default_output_path(scene))

    import warp as wp

    # Warp's greeting and module-load lines would mix with our one-line summary.
    wp.config.log_level = wp.LOG_WARNING
    device = None
    if args.device is not None:
        try:
            device = resolve_device(args.device)
        except ValueError as exc:
            _error(f"--device {args.device}: {exc}")
            return 2

    bar = ProgressBar()
    bar.message(f"building {len(scene.objects)} objects ({scene.vertex_count} vertices) ...")
    try:
        summary = run_scene(
            scene,
            output,
            frames=args.frames,
            device=device,
            precision=args.precision,
            write=not args.no_write,
            progress=bar,
            threads=args.threads,
            quality=args.quality,
        )
    finally:
        bar.close()
    print(summary.line(), flush=True)
    return 0


_COMMANDS = [_register_run]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of all subcommands."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="Soft-body simulation by meshless shape matching, written as USD."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for register in _COMMANDS:
        register(sub)
    for name, (_module, help_text) in _DELEGATED.items():
        # Listed for --help only: main() hands these over before parsing.
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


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
            return importlib.import_module(_DELEGATED[argv[0]][0]).main(argv[1:])
        args = build_parser().parse_args(argv)
        return args.handler(args)
    except KeyboardInterrupt:
        _error("interrupted")
        return 130
    except SimulationError as exc:
        _error(str(exc))
        return 1
    except (ShapematchError, MeshError) as exc:
        _error(str(exc))
        return 2

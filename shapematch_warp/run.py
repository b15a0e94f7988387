"""Running a scene: build, simulate frame by frame, stream the frames to USD.

Example:
    >>> import shapematch_warp as sm
    >>> scene = sm.load_scene("scenes/three_shapes.toml")
    >>> summary = sm.run_scene(scene, "three_shapes.usd", frames=60)
    >>> print(summary.line())

Everything that can be checked before simulating is checked first (scene
values, output path, device), and the USD file is only created after the
model is built, so a bad input never leaves a file behind. The writer puts
frames in a temporary file next to the output and renames it on success; any
failure or interrupt during the run deletes it.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .error_budget import BudgetReport, choose_settings
from .errors import OutputError, SimulationError
from .quality import apply_quality
from .scene import OutputSettings, Scene
from .scene_file import load_scene

__all__ = ["Observer", "RunSummary", "check_output_path", "default_output_path", "run_scene"]

USD_SUFFIXES = (".usd", ".usdc", ".usda")

ProgressCallback = Callable[[int, int], None]
"""``progress(frame, frames)``: called after frame ``frame`` of 0..``frames`` is done."""

Observer = Callable[[int, object, object], None]
"""``observer(frame, state, model)``: called after frame ``frame`` (0 included) is simulated."""


@dataclass(frozen=True)
class RunSummary:
    """What a run did and how fast.

    Attributes:
        scene: the scene file (as named by the user).
        output: the USD file written, or None (``write=False``).
        objects: number of objects.
        vertices: number of vertices (particles).
        frames: frames simulated after frame 0 (so ``frames + 1`` were written).
        substeps: substeps per frame.
        device: Warp device the run used.
        precision: ``"float32"`` or ``"float64"``.
        build_seconds: building the model and the solver (kernel compile or cache load) [s].
        simulate_seconds: inside the solver's substeps [s].
        seconds: the whole run, from build to closed file [s].
        asleep: objects asleep at the end (scenes with ``[sleep]``), else None.
        budget: what the error budget's pilot picked (a run with ``max_error``), else None.
    """

    scene: str
    output: Path | None
    objects: int
    vertices: int
    frames: int
    substeps: int
    device: str
    precision: str
    build_seconds: float
    simulate_seconds: float
    seconds: float
    asleep: int | None = None
    budget: BudgetReport | None = None

    @property
    def vertex_steps(self) -> int:
        """Vertices times substeps simulated."""
        return self.vertices * self.frames * self.substeps

    @property
    def vertex_steps_per_second(self) -> float:
        """Simulation throughput [vertex-steps/s] (NaN for a run of 0 frames)."""
        return self.vertex_steps / self.simulate_seconds if self.simulate_seconds > 0 else math.nan

    def line(self) -> str:
        """One line for people, e.g. for the end of a command-line run."""
        rate = self.vertex_steps_per_second
        rate_text = f", {rate / 1e6:.3g} M vertex-steps/s" if math.isfinite(rate) else ""
        where = f"-> {self.output}" if self.output is not None else "(not written)"
        asleep = f", {self.asleep} asleep at the end" if self.asleep is not None else ""
        return (
            f"{self.scene}: {self.objects} objects{asleep}, {self.vertices} vertices, "
            f"{self.frames} frames x {self.substeps} substeps in {self.seconds:.2f} s "
            f"(simulation {self.simulate_seconds:.2f} s{rate_text}) {where}"
        )


def default_output_path(scene: Scene) -> Path:
    """``<scene file stem>.usd`` in the current folder (``scene.usd`` for a scene without a file)."""
    stem = scene.path.stem if scene.path is not None else "scene"
    return Path(f"{stem}.usd")


def check_output_path(path: str | os.PathLike) -> Path:
    """Checks that a USD file can be created at ``path``, before any simulation time is spent.

    Raises:
        OutputError: wrong extension, missing folder, a folder in the way, or no write permission.
    """
    p = Path(os.fspath(path))
    if p.suffix.lower() not in USD_SUFFIXES:
        raise OutputError(f"{p}: output must end in {', '.join(USD_SUFFIXES)}")
    folder = p.parent
    if not folder.is_dir():
        raise OutputError(f"{p}: output folder {str(folder)!r} does not exist")
    if p.is_dir():
        raise OutputError(f"{p}: output path is a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{p}: output folder {str(folder)!r} is not writable")
    return p


def _first_bad_object(model, x: np.ndarray) -> str:
    bad = int(np.flatnonzero(~np.isfinite(x).all(axis=1))[0])
    obj = int(np.searchsorted(model.host_object_vertex_start, bad, side="right")) - 1
    return model.object_names[obj]


def run_scene(
    scene: Scene | str | os.PathLike,
    output: str | os.PathLike | None = None,
    *,
    frames: int | None = None,
    device=None,
    precision: str | None = None,
    write: bool = True,
    progress: ProgressCallback | None = None,
    threads: int | None = None,
    quality: str | None = None,
    max_error: float | None = None,
    output_settings: OutputSettings | None = None,
    events: Callable[[str], None] | None = None,
    observer: Observer | None = None,
) -> RunSummary:
    """Simulates a scene and streams it to a USD file, frame by frame (memory does not grow with the run).

    Args:
        scene: a :class:`Scene`, or the path of a scene file.
        output: the USD file (.usd, .usdc, .usda); default :func:`default_output_path`.
        frames: frames after frame 0; default the scene's.
        device, precision, threads: Warp device, storage precision and CPU shards; default the scene's/Warp's.
        write: False to simulate without writing anything.
        progress: ``progress(frame, frames)`` after each frame.
        quality: a :data:`~shapematch_warp.quality.QUALITY_PRESETS` name replacing the solver settings.
        max_error: an error budget in (0, 1) for
            :func:`~shapematch_warp.error_budget.choose_settings`; default the scene's.
            An explicit ``precision`` wins over ``quality`` and limits ``max_error``'s choice.
        output_settings: how the USD is written; default the scene's ``[output]``.
        events: called with ``"pilot"``, ``"building"``, ``"compiling"``, ``"simulating"`` as each begins.
        observer: ``observer(frame, state, model)`` after every frame, untimed, read-only.

    Returns:
        What was done and how fast.

    Raises:
        SceneError, ErrorBudgetError, OutputError, SimulationError (non-finite
        positions), ValueError (invalid arguments, or both quality and max_error).
    """
    import warp as wp

    start = time.perf_counter()
    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    if quality is not None and max_error is not None:
        raise ValueError("quality and max_error exclude each other: give one")
    solver_kwargs = {}
    if quality is not None:
        scene, solver_kwargs = apply_quality(scene, quality)
    frames = scene.simulation.frames if frames is None else frames
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        raise ValueError(f"frames must be an integer >= 0, got {frames!r}")
    out = None
    if write:
        out = check_output_path(output if output is not None else default_output_path(scene))
    dev = wp.get_device(device)
    settings = output_settings if output_settings is not None else scene.output

    def event(name: str) -> None:
        if events is not None:
            events(name)

    budget = None
    key = "max_error" if max_error is not None else "simulation.max_error"
    max_error = max_error if max_error is not None or quality is not None else scene.simulation.max_error
    if max_error is not None:
        event("pilot")
        scene, budget = choose_settings(
            scene, max_error, frames=frames, precision=precision, device=dev, threads=threads, key=key
        )
    sim = scene.simulation

    event("building")
    model = scene.build(device=dev, precision=precision)
    event("compiling")
    solver = scene.make_solver(model, threads=threads, **solver_kwargs)
    event("simulating")
    build_seconds = time.perf_counter() - start
    simulate_seconds = 0.0
    try:
        state, contacts = model.state(), model.contacts(solver_kwargs.get("accumulate64", True))
        writer = None
        if write:
            try:
                writer = _make_writer(out, model, sim.fps, frames, settings)
            except (OSError, ValueError) as exc:
                raise OutputError(f"{out}: {exc}") from exc
        step = settings.frame_step
        try:
            if writer is not None:
                writer.add_model(model, ground_half_size=scene.ground_half_size())
                writer.write_state(settings.start_frame, state)
            if observer is not None:
                observer(0, state, model)
            if progress is not None:
                progress(0, frames)
            for frame in range(1, frames + 1):
                t = time.perf_counter()
                solver.advance(state, sim.substeps, contacts)
                if writer is not None and frame % step == 0:
                    x = state.positions()  # waits for the device, so the timing is honest
                    simulate_seconds += time.perf_counter() - t
                    # A NaN would stop the writer with a less helpful message.
                    if not np.isfinite(np.sum(x, dtype=np.float64)):
                        raise SimulationError(
                            f"frame {frame}: positions of object {_first_bad_object(model, x)!r} became "
                            "non-finite (the simulation diverged)"
                        )
                    v = state.velocities() if settings.velocities else None
                    writer.write_frame(settings.start_frame + frame, x, v)
                else:
                    wp.synchronize_device(dev)
                    simulate_seconds += time.perf_counter() - t
                if observer is not None:
                    observer(frame, state, model)
                if progress is not None:
                    progress(frame, frames)
            if writer is None or frames % step:
                x = state.positions()
                if not np.isfinite(np.sum(x, dtype=np.float64)):
                    raise SimulationError(
                        f"positions of object {_first_bad_object(model, x)!r} became non-finite "
                        "(the simulation diverged)"
                    )
            if writer is not None:
                try:
                    writer.close()
                except OSError as exc:
                    raise OutputError(f"{out}: {exc}") from exc
        except BaseException:
            # Also on KeyboardInterrupt: no half-written file under the output name.
            if writer is not None:
                writer.abort()
            raise
    finally:
        solver.close()
    return RunSummary(
        scene=scene.file,
        output=out,
        objects=model.object_count,
        vertices=model.vertex_count,
        frames=frames,
        substeps=sim.substeps,
        device=str(dev),
        precision=model.precision,
        build_seconds=build_seconds,
        simulate_seconds=simulate_seconds,
        seconds=time.perf_counter() - start,
        asleep=int(state.sleeping().sum()) if model.sleep is not None else None,
        budget=budget,
    )


def _make_writer(out: Path, model, fps: float, frames: int, settings: OutputSettings):
    """The USD writer of a run: full or animation layer, in the output's (or the layout's) frame."""
    from .usd import UsdAnimationWriter

    up_axis, meters_per_unit = settings.up_axis, 1.0
    if settings.layer == "over":
        layouts = {s.usd for s in model.object_sources if s is not None and s.usd is not None}
        frames_of = {(u.up_axis, u.meters_per_unit) for u in layouts}
        if not frames_of:
            raise ValueError('layer = "over" needs objects read from USD (mesh = { usd = ... })')
        if len(frames_of) > 1:
            raise ValueError('layer = "over": the layouts differ in up axis or unit')
        ((up_axis, meters_per_unit),) = frames_of
    return UsdAnimationWriter(
        out,
        fps=fps,
        start_frame=settings.start_frame,
        end_frame=settings.start_frame + frames,
        up_axis=up_axis,
        meters_per_unit=meters_per_unit,
        velocities=settings.velocities,
        normals=settings.normals,
        layer=settings.layer,
    )

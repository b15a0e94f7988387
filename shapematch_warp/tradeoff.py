"""Speed against accuracy: every solver knob measured against a converged reference.

Run as ``shapematch tradeoff [SCENE ...] --out DIR``.
For each scene:

1. a **reference run**: float64, float64 SVD polar decomposition, and
   substeps doubled (from ``--ref-start``) until halving the step changes
   the animation by less than ``--ref-tol`` of the object size (largest
   vertex distance over all frames, relative to the object's RMS rest
   radius), or until ``--ref-max`` substeps per frame. The scheme is first
   order in h, so the last change is also about the reference's own error;
   the report says where the loop stopped and with which change;
2. runs over every knob, alone and in combination: substeps per frame
   (1, 2, 4, ..., 32) x the arithmetic (precision, polar decomposition and
   its iterations, ``accumulate64``); and, each against its own reference,
   every object's model overridden (rigid, linear, quadratic), and every
   object's goal fit (``fit``: conservative, mueller2005). Clusters
   are a knob only where a scene has them (scene files have none yet);
3. per run: wall time per simulated second and vertex-steps/s (the median
   frame, so that a busy machine's spikes do not count; the first frame,
   which captures the solver's graph, is left out), and the error against
   the reference at every frame: RMS and maximum vertex distance relative
   to the object's RMS rest radius L = sqrt(Σ m |q|² / M), over the whole
   animation and at the reference's first ground contact (the first frame
   where a vertex is within 1e-3 L of the ground).

Material parameters are physical (k [1/s²], c [1/s]): changing substeps
changes the accuracy, not the material, except where alpha = min(1, k h²)
saturates at 1 (coarse steps, stiff materials). Such runs are flagged.

Outputs in DIR: ``tradeoff.csv`` (a row per run, written as the run
finishes; the ``pareto`` column is filled in at the end), ``tradeoff.md``
and, with matplotlib, ``tradeoff.png`` (error against cost, log-log, Pareto
front marked).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .args import device, int_at_least, number_above, number_at_least
from .scene import Scene
from .scene_file import load_scene

__all__ = [
    "ARITHMETIC",
    "SUBSTEPS",
    "CsvLog",
    "Knobs",
    "Reference",
    "RunResult",
    "main",
    "object_errors",
    "object_sizes",
    "object_vertex_starts",
    "pareto_front",
    "reference_run",
    "simulate",
    "subset_scene",
    "with_model",
]

FITS = ("conservative", "mueller2005")
"""The goal fits measured as an override (:class:`~shapematch_warp.builder.Material`'s ``fit``)."""

SUBSTEPS = (1, 2, 4, 8, 16, 32)
"""Substeps per frame of the measured runs."""

# The scenes measured when none is named, and the object count the many-object
# scene is cut down to (its 1024 objects would make the reference take an hour).
_SCENES_DIR = Path(__file__).resolve().parent.parent / "scenes"
DEFAULT_SCENES = ("three_shapes.toml", "many_bouncing.toml")
DEFAULT_MAX_OBJECTS = 96
DEFAULT_FRAMES = 90
# The reference's first and largest substeps per frame, and with --quick (a smoke test).
REFERENCE_SUBSTEPS = (64, 4096)
QUICK_REFERENCE_SUBSTEPS = (8, 32)
# A vertex this close to the ground (relative to L) is touching it: the ground
# projection puts it exactly on the plane, but a frame may end just after it
# has started to rebound.
CONTACT_TOL = 1.0e-3


@dataclass(frozen=True)
class Knobs:
    """One setting of every knob.

    Attributes:
        substeps: substeps per frame.
        precision: ``"float32"`` or ``"float64"`` storage and arithmetic.
        polar: ``"svd"``, ``"svd64"`` or ``"iterative"``.
        polar_iterations: iterations of ``"iterative"``.
        accumulate64: float64 arithmetic on float32 storage (Solver keyword).
        model: every object's model replaced by this one, or None for the scene's.
        fit: every object's goal fit replaced by this one, or None for the scene's.
    """

    substeps: int
    precision: str = "float32"
    polar: str = "svd64"
    polar_iterations: int = 4
    accumulate64: bool = True
    model: str | None = None
    fit: str | None = None

    @property
    def variant(self) -> tuple[str | None, str | None]:
        """The scene overrides (model, fit): runs of one variant share a reference."""
        return self.model, self.fit

    @property
    def overrides(self) -> str:
        """The overrides in one short label (``scene``: none)."""
        return " ".join(filter(None, self.variant)) or "scene"

    @property
    def arithmetic(self) -> str:
        """The arithmetic knobs in one short label, e.g. ``f32 svd64 acc64``."""
        p = "f64" if self.precision == "float64" else "f32"
        polar = f"iter{self.polar_iterations}" if self.polar == "iterative" else self.polar
        acc = "" if self.precision == "float64" else (" acc64" if self.accumulate64 else " acc32")
        return f"{p} {polar}{acc}"

    @property
    def label(self) -> str:
        """Every knob in one short label."""
        extra = f" {self.overrides}" if any(self.variant) else ""
        return f"{self.substeps:>2} sub {self.arithmetic}{extra}"


# The arithmetic settings measured at every substep count: (precision, polar,
# polar iterations, accumulate64).
ARITHMETIC: tuple[tuple[str, str, int, bool], ...] = (
    ("float64", "svd64", 4, True),
    ("float32", "svd64", 4, True),
    ("float32", "svd", 4, True),
    ("float32", "svd64", 4, False),
    ("float32", "svd", 4, False),
    ("float32", "iterative", 1, True),
    ("float32", "iterative", 2, True),
    ("float32", "iterative", 4, True),
    ("float32", "iterative", 8, True),
)
MODELS = ("rigid", "linear", "quadratic")


@dataclass
class Trajectory:
    """Positions of one run at every frame, and what it cost.

    Attributes:
        x: vertex positions [m] at frames 0..N, float64, shape [N + 1, V, 3].
        frame_seconds: wall time of each frame's substeps [s], shape [N].
    """

    x: np.ndarray
    frame_seconds: np.ndarray


@dataclass
class Reference:
    """The converged run that the others are measured against.

    Attributes:
        substeps: substeps per frame where the convergence loop stopped.
        converged: True if the last halving changed the result by less than the tolerance.
        history: (substeps, max change, RMS change) for each halving: the
            largest and the RMS vertex distance from the run at half the
            substeps, over all frames, / L.
        x: positions [m], shape [N + 1, V, 3].
        first_contact: reference frame of the first ground contact, or None.
        seconds: wall time of the whole loop [s].
    """

    substeps: int
    converged: bool
    history: list[tuple[int, float, float]]
    x: np.ndarray
    first_contact: int | None
    seconds: float

    @property
    def last_change(self) -> float:
        """Largest change of the last halving (/ L): about the reference's own error (first order)."""
        return self.history[-1][1] if self.history else math.nan

    @property
    def last_rms_change(self) -> float:
        """RMS change of the last halving (/ L)."""
        return self.history[-1][2] if self.history else math.nan


@dataclass
class RunResult:
    """One measured run.

    Attributes:
        scene: scene name.
        knobs: the settings.
        vertices: vertex count.
        seconds_per_second: wall time per simulated second [s/s].
        vertex_steps_per_second: throughput [vertex-steps/s].
        rms_error: RMS vertex distance from the reference over all frames, / L.
        max_error: largest vertex distance from the reference over all frames, / L.
        contact_rms: RMS distance at the reference's first contact frame, / L (NaN without contact).
        contact_max: largest distance at the first contact frame, / L.
        kh2_max: largest k h² over the objects (alpha = min(1, k h²) saturates above 1).
        pareto: no other run of the scene is both cheaper and more accurate.
    """

    scene: str
    knobs: Knobs
    vertices: int
    seconds_per_second: float
    vertex_steps_per_second: float
    rms_error: float
    max_error: float
    contact_rms: float
    contact_max: float
    kh2_max: float
    pareto: bool = False

    @property
    def saturated(self) -> bool:
        """True if alpha = min(1, k h²) is clamped for some object."""
        return self.kh2_max > 1.0


@dataclass
class SceneReport:
    """Everything measured on one scene."""

    name: str
    objects: int
    vertices: int
    frames: int
    fps: float
    references: dict[tuple[str | None, str | None], Reference]
    runs: list[RunResult] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------
# Scenes and runs


def subset_scene(scene: Scene, max_objects: int) -> Scene:
    """``scene`` with at most ``max_objects`` objects, taken evenly from each ``[[objects]]`` table.

    The first copies of each table are kept, so that a scene of several grids
    of copies keeps all its kinds of objects.
    """
    if len(scene.objects) <= max_objects:
        return scene
    tables: dict[str, list] = {}
    for obj in scene.objects:
        tables.setdefault(obj.key, []).append(obj)
    per_table = max(1, max_objects // len(tables))
    kept = {id(o) for objs in tables.values() for o in objs[:per_table]}
    return dataclasses.replace(scene, objects=[o for o in scene.objects if id(o) in kept][:max_objects])


def with_model(scene: Scene, model: str | None, fit: str | None = None) -> Scene:
    """``scene`` with every object's model and goal fit replaced (None: unchanged)."""
    change = {k: v for k, v in (("model", model), ("fit", fit)) if v is not None}
    if not change:
        return scene
    objects = [
        dataclasses.replace(o, material=dataclasses.replace(o.material, **change)) for o in scene.objects
    ]
    return dataclasses.replace(scene, objects=objects)


def configured(scene: Scene, knobs: Knobs) -> Scene:
    """``scene`` with the knobs' substeps, precision, polar settings and overrides (no error budget)."""
    sim = dataclasses.replace(
        scene.simulation,
        substeps=knobs.substeps,
        precision=knobs.precision,
        polar=knobs.polar,
        polar_iterations=knobs.polar_iterations,
        max_error=None,
    )
    return dataclasses.replace(with_model(scene, *knobs.variant), simulation=sim)


def simulate(
    scene: Scene, knobs: Knobs, frames: int, *, device=None, threads: int | None = None
) -> Trajectory:
    """Runs ``scene`` with ``knobs`` for ``frames`` frames and records every frame.

    Args:
        scene: the scene.
        knobs: the settings.
        frames: frames after frame 0.
        device: Warp device (default: Warp's default).
        threads: CPU shards (default: the CPU count).

    Returns:
        The positions and the wall time of each frame. A diverged run's
        positions are NaN or inf from where it diverged.
    """
    import warp as wp

    sc = configured(scene, knobs)
    model = sc.build(device=device, precision=knobs.precision)
    solver = sc.make_solver(model, threads=threads, accumulate64=knobs.accumulate64)
    try:
        state, contacts = model.state(), model.contacts(knobs.accumulate64)
        x = np.empty((frames + 1, model.vertex_count, 3))
        x[0] = state.positions()
        seconds = np.empty(frames)
        for f in range(1, frames + 1):
            t = time.perf_counter()
            solver.advance(state, knobs.substeps, contacts)
            wp.synchronize_device(model.device)
            seconds[f - 1] = time.perf_counter() - t
            x[f] = state.positions()
    finally:
        solver.close()
    return Trajectory(x, seconds)


def object_sizes(scene: Scene, device=None) -> np.ndarray:
    """RMS rest radius L = sqrt(Σ m |q|² / M) [m] of each object's vertices, repeated per vertex [V]."""
    model = scene.build(device=device, precision="float64")
    q = model.vertex_rest.numpy()
    m = model.vertex_mass.numpy()
    starts = model.host_object_vertex_start
    counts = np.diff(starts)
    obj = np.repeat(np.arange(model.object_count), counts)
    mq2 = np.bincount(obj, m * np.einsum("ij,ij->i", q, q), minlength=model.object_count)
    mass = np.bincount(obj, m, minlength=model.object_count)
    size = np.sqrt(mq2 / mass)
    # A single vertex has no extent: measure it in metres.
    size = np.where(size > 0, size, 1.0)
    return size[obj]


def _distances(x: np.ndarray, ref: np.ndarray, size: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(x - ref, axis=-1) / size
    return np.where(np.isfinite(d), d, np.inf)


def object_vertex_starts(scene: Scene) -> np.ndarray:
    """Index of each object's first vertex in a run's positions, and the vertex count last [O + 1]."""
    return np.concatenate([[0], np.cumsum([o.mesh.n_vertices for o in scene.objects])])


def object_errors(x: np.ndarray, ref: np.ndarray, size: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """RMS vertex distance from ``ref`` / L of each object at each frame, shape [F, O].

    Args:
        x: positions [m], shape [F, V, 3].
        ref: reference positions [m], same shape.
        size: L per vertex [m] (:func:`object_sizes`).
        starts: :func:`object_vertex_starts`.

    The RMS over frames of one column is the object's RMS over all its
    vertices and frames (the measure of :class:`RunResult`, per object);
    a diverged object's entries are inf.
    """
    d = _distances(x, ref, size)
    with np.errstate(invalid="ignore", over="ignore"):
        sums = np.add.reduceat(d * d, starts[:-1], axis=1)
        return np.sqrt(sums / np.diff(starts))


def first_contact(scene: Scene, x: np.ndarray, size: np.ndarray) -> int | None:
    """First frame where a vertex is within ``CONTACT_TOL`` L of the ground (None: no ground, no contact)."""
    if scene.ground is None:
        return None
    gap = (x[..., 2] - scene.ground.height) / size
    touching = np.flatnonzero((gap <= CONTACT_TOL).any(axis=1))
    return int(touching[0]) if touching.size else None


def reference_run(
    scene: Scene,
    frames: int,
    *,
    start: int = 64,
    max_substeps: int = 4096,
    tol: float = 1.0e-6,
    device=None,
    threads: int | None = None,
    log: Callable[[str], None] | None = None,
) -> Reference:
    """Doubles the substeps of a float64, float64-SVD run until the animation stops changing.

    Args:
        scene: the scene (its models as they are).
        frames: frames after frame 0.
        start: substeps per frame of the first run.
        max_substeps: the cap; the loop stops at the first count >= it.
        tol: stop when halving the step moves no vertex at any frame by more
            than ``tol`` L.
        device: Warp device.
        threads: CPU shards.
        log: called with a line per halving.

    Returns:
        The finest run and the convergence history.
    """
    t0 = time.perf_counter()
    size = object_sizes(scene, device)
    n = start
    prev = simulate(scene, Knobs(n, "float64"), frames, device=device, threads=threads).x
    history: list[tuple[int, float, float]] = []
    converged = False
    while n < max_substeps:
        n *= 2
        cur = simulate(scene, Knobs(n, "float64"), frames, device=device, threads=threads).x
        d = _distances(cur[1:], prev[1:], size)
        change = float(d.max())
        history.append((n, change, float(np.sqrt(np.mean(d * d)))))
        if log is not None:
            log(f"    reference {n} substeps: change {change:.3g} L (RMS {history[-1][2]:.3g} L)")
        prev = cur
        if change < tol:
            converged = True
            break
    return Reference(n, converged, history, prev, first_contact(scene, prev, size), time.perf_counter() - t0)


def _max_kh2(scene: Scene, knobs: Knobs) -> float:
    h = 1.0 / (scene.simulation.fps * knobs.substeps)
    ks = [o.material.stiffness for o in scene.objects if o.material.stiffness is not None]
    return max(ks, default=0.0) * h * h


def measure(
    name: str,
    scene: Scene,
    knobs: Knobs,
    ref: Reference,
    frames: int,
    size: np.ndarray,
    *,
    device=None,
    threads: int | None = 1,
) -> RunResult:
    """Runs one setting and compares it with ``ref`` (see :class:`RunResult`)."""
    traj = simulate(scene, knobs, frames, device=device, threads=threads)
    # The first frame also captures the solver's graph: leave it out.
    timed = traj.frame_seconds[1:] if len(traj.frame_seconds) > 1 else traj.frame_seconds
    frame_s = float(np.median(timed))
    vertices = traj.x.shape[1]
    d = _distances(traj.x[1:], ref.x[1:], size)
    with np.errstate(invalid="ignore", over="ignore"):
        rms = float(np.sqrt(np.mean(d * d)))
    c = ref.first_contact
    dc = _distances(traj.x[c], ref.x[c], size) if c is not None else None
    return RunResult(
        scene=name,
        knobs=knobs,
        vertices=vertices,
        seconds_per_second=frame_s * scene.simulation.fps,
        vertex_steps_per_second=vertices * knobs.substeps / frame_s,
        rms_error=rms,
        max_error=float(d.max()),
        contact_rms=float(np.sqrt(np.mean(dc * dc))) if dc is not None else math.nan,
        contact_max=float(dc.max()) if dc is not None else math.nan,
        kh2_max=_max_kh2(scene, knobs),
    )


# A run joins the Pareto front only if it beats every cheaper run's error by
# this fraction: runs that differ only in rounding (1e-4 relative) are ties.
PARETO_MARGIN = 0.01


def pareto_front(runs: Sequence[RunResult]) -> list[RunResult]:
    """The runs that no cheaper run matches in RMS error (within ``PARETO_MARGIN``), cheapest first."""
    ok = sorted(
        (r for r in runs if math.isfinite(r.rms_error)), key=lambda r: (r.seconds_per_second, r.rms_error)
    )
    front, best = [], math.inf
    for r in ok:
        if r.rms_error < best * (1.0 - PARETO_MARGIN):
            front.append(r)
            best = r.rms_error
    return front


KNOB_FAMILIES = ("arithmetic", "model", "fit")
"""What ``--knobs`` picks from: the arithmetic settings, the model overrides, the fit overrides."""


def _plan(scene: Scene, quick: bool, families: Sequence[str] = KNOB_FAMILIES) -> list[Knobs]:
    """The runs of one scene: arithmetic x substeps, then models x substeps, then fits x substeps.

    ``families`` (of :data:`KNOB_FAMILIES`) picks which; the default arithmetic
    at every substep count (the scene as it is) is always measured.
    """
    if quick:
        return [
            Knobs(n, p, polar, it, acc)
            for n in (1, 4)
            for p, polar, it, acc in (("float32", "svd64", 4, True), ("float32", "svd", 4, False))
        ]
    default = Knobs(1)
    arithmetic = (
        ARITHMETIC
        if "arithmetic" in families
        else ((default.precision, default.polar, default.polar_iterations, default.accumulate64),)
    )
    runs = [Knobs(n, p, polar, it, acc) for p, polar, it, acc in arithmetic for n in SUBSTEPS]
    scene_models = {o.material.model for o in scene.objects}
    for model in MODELS if "model" in families else ():
        # Overriding every object with the model they all have already is the scene itself.
        if scene_models != {model}:
            runs += [Knobs(n, model=model) for n in SUBSTEPS]
    scene_fits = {o.material.fit for o in scene.objects if o.material.model != "rigid"}
    for fit in FITS if "fit" in families else ():
        # The fit matters only to deformable objects; a scene of rigid ones has one answer.
        if scene_fits and scene_fits != {fit}:
            runs += [Knobs(n, fit=fit) for n in SUBSTEPS]
    return runs


def measure_scene(
    path: str | os.PathLike,
    *,
    frames: int,
    max_objects: int,
    ref_start: int,
    ref_max: int,
    ref_tol: float,
    threads: int | None,
    quick: bool = False,
    families: Sequence[str] = KNOB_FAMILIES,
    friction: float | None = None,
    device=None,
    log: Callable[[str], None] = print,
    on_result: Callable[[RunResult], None] | None = None,
) -> SceneReport:
    """Measures every run of one scene file (see the module docstring).

    ``friction`` replaces the ground's friction coefficient (None: the scene's);
    ``on_result`` is called with each run as soon as it is measured.
    """
    full = load_scene(path)
    scene = subset_scene(full, max_objects)
    name = Path(path).stem
    if friction is not None and scene.ground is not None:
        scene = dataclasses.replace(scene, ground=dataclasses.replace(scene.ground, friction=friction))
        name = f"{name} (friction {friction:g})"
    report = SceneReport(
        name=name,
        objects=len(scene.objects),
        vertices=scene.vertex_count,
        frames=frames,
        fps=scene.simulation.fps,
        references={},
    )
    if len(scene.objects) < len(full.objects):
        report.notes.append(
            f"cut down from {len(full.objects)} to the first {len(scene.objects)} objects "
            "(evenly from each [[objects]] table)"
        )
    report.notes.append("the scene has no clusters: the cluster-count knob is not measured")
    plan = _plan(scene, quick, families)
    log(f"{name}: {report.objects} objects, {report.vertices} vertices, {frames} frames, {len(plan)} runs")
    for variant in dict.fromkeys(k.variant for k in plan):
        log(f"  reference ({_variant_label(variant)})")
        report.references[variant] = reference_run(
            with_model(scene, *variant),
            frames,
            start=ref_start,
            max_substeps=ref_max,
            tol=ref_tol,
            device=device,
            log=log,
        )
    size = object_sizes(scene, device)
    for knobs in plan:
        r = measure(
            name,
            scene,
            knobs,
            report.references[knobs.variant],
            frames,
            size,
            device=device,
            threads=threads,
        )
        report.runs.append(r)
        if on_result is not None:
            on_result(r)
        cost = f"{r.seconds_per_second:8.4f} s/s"
        log(f"  {knobs.label:<34} {cost}  rms {r.rms_error:.3g}  max {r.max_error:.3g}")
    for variant in dict.fromkeys(k.variant for k in plan):
        for r in pareto_front([r for r in report.runs if r.knobs.variant == variant]):
            r.pareto = True
    return report


def _variant_label(variant: tuple[str | None, str | None]) -> str:
    model, fit = variant
    what = [f"every object {model}" if model else "", f"every fit {fit}" if fit else ""]
    return ", ".join(filter(None, what)) or "scene models"


# ---------------------------------------------------------------------------
# Output

CSV_FIELDS = (
    "scene", "substeps", "precision", "polar", "polar_iterations", "accumulate64", "model", "fit",
    "seconds_per_simulated_second", "vertex_steps_per_second", "rms_error", "max_error",
    "first_contact_rms_error", "first_contact_max_error", "max_k_h2", "alpha_saturated", "pareto",
)  # fmt: skip


def _csv_row(r: RunResult, pareto: bool | str) -> list:
    k = r.knobs
    iters = k.polar_iterations if k.polar == "iterative" else ""
    acc = k.accumulate64 if k.precision == "float32" else ""
    return [
        r.scene, k.substeps, k.precision, k.polar, iters, acc, k.model or "scene", k.fit or "scene",
        f"{r.seconds_per_second:.6g}", f"{r.vertex_steps_per_second:.6g}",
        f"{r.rms_error:.6g}", f"{r.max_error:.6g}", f"{r.contact_rms:.6g}",
        f"{r.contact_max:.6g}", f"{r.kh2_max:.4g}", r.saturated, pareto,
    ]  # fmt: skip


class CsvLog:
    """``tradeoff.csv`` written row by row: each run is on disk as soon as it is measured.

    The ``pareto`` column stays empty until :func:`write_csv` rewrites the
    file at the end (the front needs every run of the scene), so a run
    killed half-way keeps every row it measured.
    """

    def __init__(self, path: Path):
        self.path = path
        self._file = open(path, "w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(CSV_FIELDS)
        self._file.flush()

    def write(self, r: RunResult) -> None:
        """Appends ``r`` and flushes it to the file."""
        self._writer.writerow(_csv_row(r, ""))
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def write_csv(reports: Sequence[SceneReport], path: Path) -> None:
    """All runs of all scenes, one row each (errors relative to the RMS rest radius).

    Written to a temporary file renamed over ``path``, so that the rows
    already there survive an interrupt.
    """
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for rep in reports:
            for r in rep.runs:
                w.writerow(_csv_row(r, r.pareto))
    os.replace(tmp, path)


def _g(x: float, digits: int = 3) -> str:
    if not math.isfinite(x):
        return "-" if math.isnan(x) else "diverged"
    return f"{x:.{digits}g}"


def markdown(reports: Sequence[SceneReport], *, threads: int | None, plot: str | None) -> str:
    """The report as Markdown: per scene its references and a table of the runs, cheapest first."""
    lines = ["# Speed against accuracy", ""]
    lines += [
        "Made by `shapematch tradeoff` (shapematch_warp/tradeoff.py). Errors are vertex distances",
        "from the reference run, relative to each object's RMS rest radius L = sqrt(Σ m |q|² / M),",
        "compared at every frame: RMS over all vertices and frames, the largest, and the same two",
        "at the reference's first ground contact. Cost is wall time per simulated second (the",
        f"median frame) on {threads or 'all'} CPU thread(s); vertex-steps/s is the throughput.",
        "**P** marks the Pareto front (no run is both cheaper and more accurate); **sat** marks",
        "runs where alpha = min(1, k h²) saturates (k h² > 1: the material is stiffer than the",
        "step can follow, so the run simulates a different material, not just a coarser one).",
        "",
    ]
    if plot:
        lines += [f"![error against cost]({plot})", ""]
    for rep in reports:
        lines += [f"## {rep.name}: {rep.objects} objects, {rep.vertices} vertices, {rep.frames} frames", ""]
        lines += [f"- {n}" for n in rep.notes]
        for variant, ref in rep.references.items():
            what = _variant_label(variant)
            state = "converged" if ref.converged else "stopped at the cap"
            hist = ", ".join(f"{n}: {c:.2g} ({r:.2g})" for n, c, r in ref.history)
            contact = (
                f"first contact at frame {ref.first_contact}"
                if ref.first_contact is not None
                else "no contact"
            )
            lines.append(
                f"- reference ({what}): float64, svd64, {ref.substeps} substeps per frame, {state}; "
                f"change per halving, max (RMS) / L: {hist}; {contact}; {ref.seconds:.0f} s"
            )
        lines += [
            "",
            "| substeps | arithmetic | overrides | s per sim. s | M vertex-steps/s | RMS error | max error "
            "| contact RMS | contact max | k h² | |",
            "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
        ]
        order = sorted(rep.runs, key=lambda r: (r.knobs.model or "", r.knobs.fit or "", r.seconds_per_second))
        for r in order:
            flags = " ".join(f for f, on in (("**P**", r.pareto), ("sat", r.saturated)) if on)
            lines.append(
                f"| {r.knobs.substeps} | {r.knobs.arithmetic} | {r.knobs.overrides} "
                f"| {_g(r.seconds_per_second)} | {_g(r.vertex_steps_per_second / 1e6)} | {_g(r.rms_error)} "
                f"| {_g(r.max_error)} | {_g(r.contact_rms)} | {_g(r.contact_max)} | {_g(r.kh2_max, 2)} "
                f"| {flags} |"
            )
        lines.append("")
    return "\n".join(lines)


def plot(reports: Sequence[SceneReport], path: Path) -> bool:
    """Error against cost (log-log), a panel per scene (scene models), Pareto front joined.

    Returns False (and draws nothing) without matplotlib.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    cols = min(2, len(reports))
    rows = math.ceil(len(reports) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.5 * cols, 5.2 * rows), squeeze=False)
    for ax in axes.flat[len(reports) :]:
        ax.set_visible(False)
    for ax, rep in zip(axes.flat, reports, strict=False):
        runs = [r for r in rep.runs if not any(r.knobs.variant) and math.isfinite(r.rms_error)]
        families = list(dict.fromkeys(r.knobs.arithmetic for r in runs))
        cmap = plt.get_cmap("tab10")
        for i, fam in enumerate(families):
            rs = sorted((r for r in runs if r.knobs.arithmetic == fam), key=lambda r: r.knobs.substeps)
            ax.plot(
                [r.seconds_per_second for r in rs],
                [r.rms_error for r in rs],
                marker="o",
                ms=4,
                lw=0.8,
                color=cmap(i % 10),
                label=fam,
            )
            for r in rs:
                if r.saturated:
                    ax.plot(r.seconds_per_second, r.rms_error, "x", color="grey", ms=9)
        front = pareto_front(runs)
        ax.plot(
            [r.seconds_per_second for r in front],
            [r.rms_error for r in front],
            color="black",
            lw=2,
            alpha=0.5,
            label="Pareto front",
            drawstyle="steps-post",
        )
        for r in front:
            ax.annotate(
                str(r.knobs.substeps), (r.seconds_per_second, r.rms_error), fontsize=7,
                xytext=(3, 3), textcoords="offset points",
            )  # fmt: skip
        ax.plot([], [], "x", color="grey", label="alpha saturated (k h² > 1)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time per simulated second [s]")
        ax.set_ylabel("RMS vertex error / RMS rest radius")
        ax.set_title(f"{rep.name}: {rep.objects} objects, {rep.vertices} vertices")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _families(text: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [n for n in names if n not in KNOB_FAMILIES]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"expected names of {', '.join(KNOB_FAMILIES)} separated by commas, got {text!r}"
        )
    return names


def main(argv: list[str] | None = None) -> int:
    """Measures the trade-off and writes the table (Markdown, CSV) and plot to ``--out``."""
    p = argparse.ArgumentParser(prog="shapematch tradeoff", description=__doc__.split("\n")[0])
    p.add_argument(
        "scenes",
        nargs="*",
        metavar="SCENE.toml",
        help="scene files (default: three_shapes and many_bouncing)",
    )
    p.add_argument(
        "-o", "--out", default="out/tradeoff", metavar="DIR", help="output folder (made if missing)"
    )
    p.add_argument(
        "--frames", type=int_at_least(1), default=None, help=f"frames per run (default {DEFAULT_FRAMES})"
    )
    p.add_argument(
        "--objects",
        type=int_at_least(1),
        default=DEFAULT_MAX_OBJECTS,
        help="keep at most this many objects per scene",
    )
    p.add_argument(
        "--ref-start",
        type=int_at_least(1),
        default=None,
        help=f"substeps of the first reference run (default {REFERENCE_SUBSTEPS[0]};"
        f" {QUICK_REFERENCE_SUBSTEPS[0]} with --quick)",
    )
    p.add_argument(
        "--ref-max",
        type=int_at_least(1),
        default=None,
        help=f"cap of the reference's substeps per frame (default {REFERENCE_SUBSTEPS[1]};"
        f" {QUICK_REFERENCE_SUBSTEPS[1]} with --quick)",
    )
    p.add_argument(
        "--ref-tol", type=number_above(0), default=1.0e-6, help="reference convergence tolerance / L"
    )
    p.add_argument(
        "--threads", type=int_at_least(1), default=1, help="CPU threads of the measured runs (default 1)"
    )
    p.add_argument(
        "--friction",
        type=number_at_least(0),
        default=None,
        help="replace every scene's ground friction (0: contacts converge in h; see docs/tradeoff.md)",
    )
    p.add_argument("--device", type=device, default=None, help="Warp device (default: Warp's)")
    p.add_argument(
        "--knobs",
        type=_families,
        default=KNOB_FAMILIES,
        help="the knobs to measure, of " + ",".join(KNOB_FAMILIES) + " (default all; "
        "the scene at every substep count always)",
    )
    p.add_argument("--quick", action="store_true", help="a few runs of a few frames: a smoke test")
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    out = Path(args.out)
    # --quick has a cheaper reference, unless one is asked for.
    default_start, default_max = QUICK_REFERENCE_SUBSTEPS if args.quick else REFERENCE_SUBSTEPS
    ref_start = args.ref_start if args.ref_start is not None else default_start
    ref_max = args.ref_max if args.ref_max is not None else default_max
    problem = None
    if ref_max < ref_start:
        problem = f"--ref-max ({ref_max}) must be >= --ref-start ({ref_start})"
    else:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            problem = f"--out: cannot make folder {str(out)!r}: {exc.strerror or exc}"
    if problem:
        print(f"shapematch tradeoff: error: {problem}", file=sys.stderr)
        return 2

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    scenes = args.scenes or [str(_SCENES_DIR / s) for s in DEFAULT_SCENES]
    if args.quick:
        scenes = scenes[:1]
        frames = args.frames if args.frames is not None else 6
    else:
        frames = args.frames if args.frames is not None else DEFAULT_FRAMES

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    rows = CsvLog(out / "tradeoff.csv")
    try:
        reports = [
            measure_scene(
                s,
                frames=frames,
                max_objects=args.objects,
                ref_start=ref_start,
                ref_max=ref_max,
                ref_tol=args.ref_tol,
                threads=args.threads,
                quick=args.quick,
                families=args.knobs,
                friction=args.friction,
                device=args.device,
                log=log,
                on_result=rows.write,
            )
            for s in scenes
        ]
    finally:
        rows.close()
    write_csv(reports, out / "tradeoff.csv")
    png = out / "tradeoff.png"
    plotted = plot(reports, png)
    if not plotted:
        log("matplotlib is not installed (pip install 'shapematch-warp[tools]'): no plot")
    (out / "tradeoff.md").write_text(
        markdown(reports, threads=args.threads, plot=png.name if plotted else None) + "\n"
    )
    log(f"wrote {out / 'tradeoff.md'}, {out / 'tradeoff.csv'}" + (f", {png}" if plotted else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

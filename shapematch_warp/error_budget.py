"""An error budget: the cheapest solver settings whose estimated error is at most E.

``shapematch run SCENE --max-error E``, ``[simulation] max_error = E`` and
``run_scene(..., max_error=E)`` replace a scene's substeps, precision and
polar settings with the ones :func:`choose_settings` picks.

The error is :mod:`~shapematch_warp.tradeoff`'s measure, per object: the
distance of each vertex from a converged float64 run, divided by the object's
RMS rest radius L = sqrt(Σ m |q|² / M) [m], RMS over the object's vertices
and frames 1..N; the worst object counts. It is dimensionless: E = 0.01 is 1 %
of the object's size.

The estimate comes from a pilot: the scene cut to at most
:data:`PILOT_OBJECTS` objects and to a window of frames around the first
ground contacts, run at 3 substep counts and each arithmetic against a
float64 pilot reference; the error constant and order come from those runs
(Richardson: the reference's own error taken out), the estimate is
extrapolated to the whole run, and the cheapest candidate whose estimate x
:data:`SAFETY` is at most E wins. Where the error stops falling with the step
(sliding friction), or no candidate meets E, :class:`ErrorBudgetError` says
so. docs/tradeoff.md ("How the pilot estimates") has each step and its
constants; BENCHMARKS.md ("Error budgets") compares estimates with errors
measured against tradeoff's converged reference.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import SceneError
from .scene import Scene
from .tradeoff import (
    CONTACT_TOL,
    DEFAULT_MAX_OBJECTS,
    Knobs,
    configured,
    object_errors,
    object_sizes,
    object_vertex_starts,
    simulate,
    subset_scene,
)

__all__ = [
    "ARITHMETIC",
    "SUBSTEP_LADDER",
    "BudgetReport",
    "Candidate",
    "ErrorBudgetError",
    "choose_settings",
]

SUBSTEP_LADDER = (1, 2, 4, 8, 16, 32, 64)
"""Substeps per frame a budget may pick (those where alpha saturates are left out)."""

ARITHMETIC: tuple[tuple[str, str, int], ...] = (
    ("float32", "iterative", 2),
    ("float32", "svd64", 4),
    ("float64", "iterative", 2),
    ("float64", "svd64", 4),
)
"""(precision, polar, polar_iterations) a budget may pick; the first runs the pilot's ladder."""

PILOT_OBJECTS = DEFAULT_MAX_OBJECTS
"""At most this many objects in the pilot (evenly from each ``[[objects]]`` table)."""

PILOT_MAX_FRAMES = 120
"""The pilot window's longest length [frames]."""

PILOT_MARGIN = 0.5
"""The pilot window reaches this far past the last first ground contact [s]."""

REFERENCE_FACTOR = 16
"""The pilot reference has this many times the substeps of the finest pilot run."""

SAFETY = 1.5
"""A candidate meets E when its estimate times this is at most E."""

FLOOR_RATIO = 0.8
"""D2 / D1 (or the 4 n0 run's error / the 2 n0 run's) above this: the error is not falling with the step."""

COST_TIE = 0.1
"""Costs within this fraction of the cheapest count as equal (timing noise): the earlier arithmetic wins."""

ORDER_RANGE = (0.5, 2.0)
"""The order p of the error in h is clamped to this range."""


class ErrorBudgetError(SceneError):
    """The budget is below what the scene reaches: ``"FILE: KEY: message"`` (exit status 2).

    Attributes:
        report: what the pilot measured (:class:`BudgetReport`; its ``knobs``
            and ``estimate`` are the most accurate candidate's), or None where
            no pilot ran.
    """

    def __init__(self, file, key: str | None, message: str, report: BudgetReport | None = None):
        super().__init__(file, key, message)
        self.report = report


@dataclass(frozen=True)
class Candidate:
    """One setting the budget considered.

    Attributes:
        knobs: substeps, precision and polar settings.
        estimate: estimated error over the run (worst object, / L).
        cost: estimated wall time per frame on the pilot's objects [s]
            (substeps x the arithmetic's measured time per substep).
    """

    knobs: Knobs
    estimate: float
    cost: float


@dataclass
class BudgetReport:
    """What the pilot measured and what it picked.

    Attributes:
        max_error: the budget E (/ L).
        knobs: the picked setting.
        estimate: its estimated error over the run (/ L).
        pilot_seconds: wall time of the whole pilot, compiling included [s].
        pilot_objects: objects in the pilot.
        pilot_frames: the window W [frames].
        frames: the run's frames N.
        ladder: the pilot's substeps per frame (n0, 2 n0, 4 n0).
        reference_substeps: the pilot reference's substeps per frame.
        ladder_estimates: each ladder run's estimated error over the run (/ L).
        differences: (D1, D2), worst object's RMS distance between successive ladder runs (/ L).
        richardson_order: log2(D1 / D2) (not used for the estimate; see the module docstring).
        order: p of the estimate, from the 2 n0 and 4 n0 runs.
        floor: the error floor where the error does not fall with the step, else None.
        reference_change: the estimated difference over the run between the pilot
            reference and a run at half its substeps (/ L; NaN where there is a floor).
        residual: what of ``reference_change`` C n^-p does not explain (at least
            0), added to every estimate (/ L).
        candidates: every setting considered, cheapest first.
    """

    max_error: float
    knobs: Knobs
    estimate: float
    pilot_seconds: float
    pilot_objects: int
    pilot_frames: int
    frames: int
    ladder: tuple[int, ...]
    reference_substeps: int
    ladder_estimates: tuple[float, ...]
    differences: tuple[float, float]
    richardson_order: float
    order: float
    floor: float | None
    reference_change: float = math.nan
    residual: float = 0.0
    candidates: list[Candidate] = field(default_factory=list)

    def line(self) -> str:
        """``max-error 0.02: picked 16 substeps, float32, iterative (estimated 0.013, pilot 0.4 s)``."""
        k = self.knobs
        return (
            f"max-error {self.max_error:g}: picked {k.substeps} substeps, {k.precision}, {k.polar} "
            f"(estimated {self.estimate:.2g}, pilot {self.pilot_seconds:.1f} s)"
        )


def _saturates(scene: Scene, substeps: int) -> bool:
    h = 1.0 / (scene.simulation.fps * substeps)
    ks = [o.material.stiffness for o in scene.objects if o.material.stiffness is not None]
    return max(ks, default=0.0) * h * h > 1.0


def _object_first_contacts(scene: Scene, x: np.ndarray, size: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Per object, the first frame (>= 1) a vertex is within CONTACT_TOL L of the ground; -1: none."""
    objects = len(starts) - 1
    if scene.ground is None or len(x) < 2:
        return np.full(objects, -1)
    touching = ((x[1:, :, 2] - scene.ground.height) / size) <= CONTACT_TOL  # [F, V]
    per_object = np.logical_or.reduceat(touching, starts[:-1], axis=1)  # [F, O]
    return np.where(per_object.any(axis=0), per_object.argmax(axis=0) + 1, -1)


def _run_estimates(e: np.ndarray, frames: int, contacts: np.ndarray) -> np.ndarray:
    """Each object's RMS error over frames 1..``frames`` from its errors ``e`` [W, O] over the window.

    Beyond the window the error grows linearly at its least-squares rate after
    the object's first contact (the window's second half without contact),
    from the larger of the last error and the fitted line's end, never falling.
    """
    w, objects = e.shape
    diverged = ~np.isfinite(e).all(axis=0)
    if diverged.any():
        out = _run_estimates(np.where(np.isfinite(e), e, 0.0), frames, contacts)
        return np.where(diverged, np.inf, out)
    sums = (e * e).sum(axis=0)
    if frames <= w:
        return np.sqrt(sums / w)
    t = np.arange(1, w + 1, dtype=float)
    out = np.empty(objects)
    later = np.arange(1, frames - w + 1, dtype=float)
    for o in range(objects):
        start = contacts[o] if 0 < contacts[o] <= w - 2 else (w + 1) // 2
        ts, es = t[start - 1 :], e[start - 1 :, o]
        if len(ts) >= 2:
            slope, icpt = np.polyfit(ts, es, 1)
            end = max(e[-1, o], slope * w + icpt)
        else:
            slope, end = 0.0, e[-1, o]
        beyond = end + max(slope, 0.0) * later
        out[o] = math.sqrt((sums[o] + float((beyond * beyond).sum())) / frames)
    return out


def _order(e_mid: float, e_fine: float, mid: int, fine: int, n_ref: int) -> float:
    """p such that e_mid / e_fine = (mid^-p - n_ref^-p) / (fine^-p - n_ref^-p), within ORDER_RANGE.

    The errors are measured against a reference of ``n_ref`` substeps, whose own
    error C n_ref^-p is in the same direction; returns the range's end where
    the ratio is outside what the range gives.
    """
    if not (e_fine > 0 and math.isfinite(e_mid) and math.isfinite(e_fine)):
        return ORDER_RANGE[1] if e_fine == 0 else ORDER_RANGE[0]

    def ratio(p: float) -> float:
        return (mid**-p - n_ref**-p) / (fine**-p - n_ref**-p)

    lo, hi = ORDER_RANGE
    target = e_mid / e_fine
    if target <= ratio(lo):
        return lo
    if target >= ratio(hi):
        return hi
    for _ in range(60):
        p = 0.5 * (lo + hi)
        lo, hi = (p, hi) if ratio(p) < target else (lo, p)
    return 0.5 * (lo + hi)


def _worst_rms(e: np.ndarray) -> float:
    """The worst object's RMS over frames of ``e`` [F, O]."""
    with np.errstate(invalid="ignore", over="ignore"):
        return float(np.sqrt(np.mean(e * e, axis=0)).max())


def _frame_cost(seconds: np.ndarray) -> float:
    # The fastest frame is the one least disturbed by other work on the machine; the
    # first also captures the solver's graph: leave it out where there are more.
    timed = seconds[1:] if len(seconds) > 1 else seconds
    return float(timed.min())


def choose_settings(
    scene: Scene,
    max_error: float,
    *,
    frames: int | None = None,
    precision: str | None = None,
    arithmetic: Sequence[tuple[str, str, int]] = ARITHMETIC,
    device=None,
    threads: int | None = None,
    key: str = "simulation.max_error",
    log: Callable[[str], None] | None = None,
) -> tuple[Scene, BudgetReport]:
    """Runs the pilot (see the module docstring) and picks the cheapest setting that meets ``max_error``.

    Args:
        scene: the scene.
        max_error: the budget E in (0, 1): RMS vertex error over the run / L, worst object.
        frames: the run's frames after frame 0 (default: the scene's).
        precision: ``"float32"`` or ``"float64"`` to pick only settings of it (None: either).
        arithmetic: the (precision, polar, polar_iterations) candidates; the first runs the ladder.
        device: Warp device of the pilot.
        threads: CPU shards of the pilot reference (the timed runs use one).
        key: the key or flag the budget came from, for messages.
        log: called with a line per pilot run.

    Returns:
        The scene with the picked substeps, precision and polar settings (and
        no ``max_error``), and the report.

    Raises:
        ErrorBudgetError: no candidate's estimate meets ``max_error`` (the
            other arithmetic is not run where the ladder already shows it).
        ValueError: ``max_error`` outside (0, 1), or no candidate of ``precision``.
    """
    if isinstance(max_error, bool) or not (isinstance(max_error, (int, float)) and 0.0 < max_error < 1.0):
        raise ValueError(f"max_error must be in (0, 1), got {max_error!r}")
    arithmetic = [tuple(a) for a in arithmetic if precision is None or a[0] == precision]
    if not arithmetic:
        raise ValueError(f"no candidate arithmetic of precision {precision!r}")
    t0 = time.perf_counter()
    frames = scene.simulation.frames if frames is None else frames
    say = log if log is not None else (lambda _line: None)
    substeps = [n for n in SUBSTEP_LADDER if not _saturates(scene, n)]
    if not substeps:
        most = SUBSTEP_LADDER[-1]
        message = f"alpha = min(1, k h²) saturates at every substep count up to {most}"
        raise ErrorBudgetError(scene.file, key, message)
    pilot = subset_scene(scene, PILOT_OBJECTS)
    n0 = next(n for n in (4 * 2**i for i in range(20)) if not _saturates(scene, n))
    ladder = (n0, 2 * n0, 4 * n0)
    n_ref = REFERENCE_FACTOR * ladder[-1]
    first = Knobs(ladder[0], *arithmetic[0])
    report = BudgetReport(
        max_error, first, math.nan, 0.0, len(pilot.objects), 0, frames, ladder, n_ref,
        (math.nan,) * 3, (math.nan, math.nan), math.nan, math.nan, None,
    )  # fmt: skip
    if frames == 0:
        # Nothing is simulated after frame 0: every setting is exact; take the cheapest.
        report.knobs, report.estimate = dataclasses.replace(first, substeps=substeps[0]), 0.0
        report.pilot_seconds = time.perf_counter() - t0
        return configured(scene, report.knobs), report
    size = object_sizes(pilot, device)
    starts = object_vertex_starts(pilot)

    # The window: from a cheap run, to a little after the last first contact.
    cap = min(frames, PILOT_MAX_FRAMES)
    coarse = simulate(pilot, first, cap, device=device, threads=1)
    contacts = _object_first_contacts(pilot, coarse.x, size, starts)
    window = cap
    if (contacts > 0).all():
        window = min(cap, int(contacts.max()) + math.ceil(PILOT_MARGIN * pilot.simulation.fps))
    report.pilot_frames = window
    say(f"pilot: {len(pilot.objects)} objects, {window} of {frames} frames, substeps {ladder}, ref. {n_ref}")

    def timed(knobs: Knobs) -> tuple[np.ndarray, float, float]:
        """Positions over the window, wall time per frame [s], estimated error over the run."""
        if knobs == first:
            x, cost = coarse.x[: window + 1], _frame_cost(coarse.frame_seconds[:window])
        else:
            traj = simulate(pilot, knobs, window, device=device, threads=1)
            x, cost = traj.x, _frame_cost(traj.frame_seconds)
        est = float(_run_estimates(object_errors(x[1:], ref[1:], size, starts), frames, contacts).max())
        say(f"  {knobs.label}: estimate {est:.3g}, {cost * 1e3:.3g} ms/frame")
        return x, cost, est

    ref = simulate(pilot, Knobs(n_ref, "float64", "svd64"), window, device=device, threads=threads).x
    runs = {n: timed(dataclasses.replace(first, substeps=n)) for n in ladder}
    _, mid, fine = ladder
    est = {n: r[2] for n, r in runs.items()}
    d1, d2 = (
        _worst_rms(object_errors(runs[a][0][1:], runs[b][0][1:], size, starts))
        for a, b in itertools.pairwise(ladder)
    )
    say(f"  differences D1 {d1:.3g}, D2 {d2:.3g}")
    falling = d2 <= FLOOR_RATIO * d1 and est[fine] <= FLOOR_RATIO * est[mid]
    report.ladder_estimates = tuple(est[n] for n in ladder)
    report.differences = (d1, d2)
    report.richardson_order = math.log2(d1 / d2) if d1 > 0 and d2 > 0 else math.nan
    report.order = _order(est[mid], est[fine], mid, fine, n_ref)
    report.floor = None if falling or est[fine] == 0.0 else est[fine]
    # err(n) = C n^-p; the pilot measured |x_n - x_ref| = C (n^-p - n_ref^-p).
    p = report.order
    c = est[fine] / (fine**-p - n_ref**-p) if est[fine] > 0 else 0.0
    if report.floor is None:
        # The reference at half its substeps: what C n^-p does not explain of their
        # difference does not fall with the step, and is added to every estimate.
        half = n_ref // 2
        x = simulate(pilot, Knobs(half, "float64", "svd64"), window, device=device, threads=threads).x
        change = float(_run_estimates(object_errors(x[1:], ref[1:], size, starts), frames, contacts).max())
        report.reference_change = change
        report.residual = max(0.0, change - c * (half**-p - n_ref**-p))
        say(f"  reference {half} against {n_ref}: {change:.3g}, residual {report.residual:.3g}")

    def candidates(a: tuple[str, str, int], added: float, per_substep: float) -> list[Candidate]:
        if report.floor is None:
            extra = added + report.residual
            return [Candidate(Knobs(n, *a), c * n**-p + extra, n * per_substep) for n in substeps]
        # The error does not fall with the step: only what was measured counts.
        ns = ladder if a == arithmetic[0] else (fine,)
        return [Candidate(Knobs(n, *a), est[n] + added, n * per_substep) for n in ns]

    report.candidates = candidates(arithmetic[0], 0.0, runs[fine][1] / fine)
    if min(k.estimate for k in report.candidates) * SAFETY <= max_error:
        # Every other arithmetic at the finest ladder step: what it adds to the error, what it costs.
        for a in arithmetic[1:]:
            _, cost, e = timed(Knobs(fine, *a))
            report.candidates += candidates(a, max(0.0, e - est[fine]), cost / fine)
    report.candidates.sort(key=lambda k: (k.cost, k.estimate))
    report.pilot_seconds = time.perf_counter() - t0
    ok = [k for k in report.candidates if k.estimate * SAFETY <= max_error]
    if not ok:
        best = min(report.candidates, key=lambda k: k.estimate)
        report.knobs, report.estimate = best.knobs, best.estimate
        raise ErrorBudgetError(scene.file, key, _unreachable(report), report)
    # Timings closer than COST_TIE are noise: then the earlier arithmetic, the fewer substeps.
    rank = {a: i for i, a in enumerate(arithmetic)}
    near = [k for k in ok if k.cost <= (1.0 + COST_TIE) * ok[0].cost]
    best = min(near, key=lambda k: (rank[_arith(k.knobs)], k.knobs.substeps))
    report.knobs, report.estimate = best.knobs, best.estimate
    say(report.line())
    return configured(scene, best.knobs), report


def _arith(k: Knobs) -> tuple[str, str, int]:
    return k.precision, k.polar, k.polar_iterations


def _unreachable(r: BudgetReport) -> str:
    pilot = f"pilot: {', '.join(map(str, r.ladder))} substeps over {r.pilot_frames} frames"
    if r.floor is not None:
        return (
            f"{r.max_error:g} is below what this scene reaches: its error stops falling with the step "
            f"at about {r.floor:.2g} ({pilot})"
        )
    k = r.knobs
    part = f", {r.residual:.2g} of it not falling with the step" if r.residual > 0.1 * r.estimate else ""
    return (
        f"{r.max_error:g} is below what this scene reaches within {k.substeps} substeps: the most accurate "
        f"candidate ({k.substeps} substeps, {k.precision}, {k.polar}) is estimated at {r.estimate:.2g}"
        f"{part}, over {r.max_error:g} / {SAFETY:g} ({pilot})"
    )

"""Error budgets measured: what ``--max-error E`` picks and achieves (``python -m tools.error_budget``).

For each scene (``three_shapes``, and the first 96 objects of
``many_bouncing`` as ``shapematch tradeoff`` cuts it, with its ground
friction and without) over ``--frames`` frames: tradeoff's converged
reference (float64, svd64, substeps doubled from 64 to ``--ref-max``), the
production preset, and for each E of ``--budgets`` the error budget's pick
(``shapematch_warp.error_budget.choose_settings``), run and measured against
that reference. Per row: the pick, its estimate, the error achieved (RMS
vertex distance / the object's RMS rest radius over all frames, worst
object), the pilot's wall time (compiling included), the run's (the median
frame x frames, one thread) and the run's cost relative to the production
preset's. A refused budget (exit status 2 on the command line) shows why,
and the same figures for the most accurate candidate the pilot considered.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from shapematch_warp import tradeoff
from shapematch_warp.args import int_at_least, number_at_least, number_between
from shapematch_warp.bench import section_heading
from shapematch_warp.error_budget import SUBSTEP_LADDER, ErrorBudgetError, choose_settings
from shapematch_warp.quality import QUALITY_PRESETS
from shapematch_warp.scene_file import load_scene

SCENES = Path(__file__).resolve().parent.parent / "scenes"
# (scene, ground friction or None for the scene's): many_bouncing also without
# friction, where its error converges in h (docs/tradeoff.md).
DEFAULT_CASES = (("three_shapes.toml", None), ("many_bouncing.toml", None), ("many_bouncing.toml", 0.0))
DEFAULT_BUDGETS = (0.05, 0.02, 0.01)


def _budgets(text: str) -> list[float]:
    parse = number_between(0.0, 1.0)
    try:
        return [parse(t) for t in text.split(",") if t.strip()] or [parse(text)]
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"expected numbers in (0, 1) separated by commas, got {text!r}"
        ) from None


def _worst_rms(scene, x: np.ndarray, ref: np.ndarray) -> float:
    e = tradeoff.object_errors(
        x[1:], ref[1:], tradeoff.object_sizes(scene), tradeoff.object_vertex_starts(scene)
    )
    with np.errstate(invalid="ignore", over="ignore"):
        return float(np.sqrt(np.mean(e * e, axis=0)).max())


def _run(scene, knobs: tradeoff.Knobs, frames: int, ref: np.ndarray) -> tuple[float, float]:
    """(achieved error, run seconds: the median frame x frames) of one setting, one thread."""
    traj = tradeoff.simulate(scene, knobs, frames, threads=1)
    timed = traj.frame_seconds[1:] if frames > 1 else traj.frame_seconds
    return _worst_rms(scene, traj.x, ref), float(np.median(timed)) * frames


def _label(k: tradeoff.Knobs) -> str:
    polar = f"iterative {k.polar_iterations}" if k.polar == "iterative" else k.polar
    return f"{k.substeps} substeps, {k.precision}, {polar}"


@dataclass
class Row:
    """One row of the table (NaN: not measured)."""

    scene: str
    budget: float | None
    picked: str
    reference: tradeoff.Reference
    estimate: float = math.nan
    achieved: float = math.nan
    pilot: float = math.nan
    run: float = math.nan
    cost: float = math.nan


def measure(
    path: Path, friction: float | None, frames: int, budgets, ref_max: int, objects: int, log
) -> list[Row]:
    """The rows of one scene: the production preset, then one per budget.

    ``friction`` replaces the ground's friction coefficient (None: the scene's).
    """
    full = load_scene(path)
    scene = tradeoff.subset_scene(full, objects)
    name = (
        path.stem
        if len(scene.objects) == len(full.objects)
        else f"{path.stem} ({len(scene.objects)} objects)"
    )
    if friction is not None and scene.ground is not None:
        scene = dataclasses.replace(scene, ground=dataclasses.replace(scene.ground, friction=friction))
        name = f"{name}, friction {friction:g}"
    log(f"{name}: {len(scene.objects)} objects, {scene.vertex_count} vertices, {frames} frames")
    ref = tradeoff.reference_run(scene, frames, start=64, max_substeps=ref_max, log=log)
    p = QUALITY_PRESETS["production"]
    production = tradeoff.Knobs(p["substeps"], p["precision"], p["polar"], p["polar_iterations"])
    error, prod_seconds = _run(scene, production, frames, ref.x)
    rows = [
        Row(name, None, f"production preset: {_label(production)}", ref, achieved=error, run=prod_seconds)
    ]
    rows[0].cost = 1.0
    log(f"  production: achieved {error:.3g}, {prod_seconds:.3g} s")
    for budget in budgets:
        try:
            _, report = choose_settings(scene, budget, frames=frames)
            picked, refusal = _label(report.knobs), None
        except ErrorBudgetError as exc:
            # What the refusal gave up: the most accurate candidate, run and measured all the same.
            report, refusal = exc.report, exc.message
            why = "error floor" if report.floor is not None else f"not within {SUBSTEP_LADDER[-1]} substeps"
            picked = f"refused (exit 2, {why}); most accurate: {_label(report.knobs)}"
        achieved, seconds = _run(scene, report.knobs, frames, ref.x)
        rows.append(
            Row(
                name,
                budget,
                picked,
                ref,
                estimate=report.estimate,
                achieved=achieved,
                pilot=report.pilot_seconds,
                run=seconds,
                cost=seconds / prod_seconds,
            )
        )
        if refusal is not None:
            log(f"  {budget:g}: refused: {refusal}; {_label(report.knobs)} achieves {achieved:.3g}")
        else:
            log(f"  {report.line()}: achieved {achieved:.3g}, run {seconds:.3g} s")
    return rows


def _g(x: float, digits: int = 2) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}g}"


def table(rows: list[Row]) -> str:
    """The rows as a Markdown table."""
    lines = [
        "| scene | E asked | picked | estimated | achieved | pilot [s] | run [s] | cost vs production |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        budget = "-" if r.budget is None else f"{r.budget:g}"
        lines.append(
            f"| {r.scene} | {budget} | {r.picked} | {_g(r.estimate, 3)} | {_g(r.achieved, 3)} "
            f"| {_g(r.pilot)} | {_g(r.run)} | {_g(r.cost)} |"
        )
    return "\n".join(lines)


def references(rows: list[Row]) -> str:
    """A line per scene on where its reference stopped."""
    seen, lines = set(), []
    for r in rows:
        ref = r.reference
        if id(ref) in seen:
            continue
        seen.add(id(ref))
        state = "converged" if ref.converged else "stopped at the cap"
        lines.append(
            f"- {r.scene}: reference float64, svd64, {ref.substeps} substeps per frame, {state} "
            f"(last halving moved a vertex by up to {ref.last_change:.2g} L, RMS {ref.last_rms_change:.2g} L)"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Measures the budgets and prints the table (with ``--markdown``, a BENCHMARKS.md section)."""
    p = argparse.ArgumentParser(prog="python -m tools.error_budget", description=__doc__.split("\n")[0])
    p.add_argument(
        "scenes",
        nargs="*",
        metavar="SCENE.toml",
        help="default: three_shapes, many_bouncing, and many_bouncing with ground friction 0",
    )
    p.add_argument(
        "--friction",
        type=number_at_least(0.0),
        default=None,
        help="replace the named scenes' ground friction",
    )
    p.add_argument("--frames", type=int_at_least(1), default=tradeoff.DEFAULT_FRAMES, help="frames per run")
    p.add_argument(
        "--budgets", type=_budgets, default=list(DEFAULT_BUDGETS), help="E values, comma separated"
    )
    p.add_argument(
        "--objects", type=int_at_least(1), default=tradeoff.DEFAULT_MAX_OBJECTS, help="objects kept per scene"
    )
    p.add_argument(
        "--ref-max",
        type=int_at_least(64),
        default=tradeoff.REFERENCE_SUBSTEPS[1],
        help="the reference's largest substeps per frame",
    )
    p.add_argument(
        "--markdown", action="store_true", help="print a BENCHMARKS.md section (heading, provenance)"
    )
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    wp.config.log_level = wp.LOG_WARNING

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    cases = [(Path(s), args.friction) for s in args.scenes] or [(SCENES / s, f) for s, f in DEFAULT_CASES]
    rows = [
        r
        for path, friction in cases
        for r in measure(path, friction, args.frames, args.budgets, args.ref_max, args.objects, log)
    ]
    if args.markdown:
        print(f"{section_heading('Error budgets', 'python -m tools.error_budget', argv)}\n")
    print(table(rows))
    if args.markdown:
        print(
            f"\n{args.frames} frames per run. *estimated*: the pick's error estimate from the pilot "
            "(`shapematch_warp/error_budget.py`; of a refused budget, the most accurate candidate's); "
            "*achieved*: RMS vertex distance from the reference over all frames / the object's RMS rest "
            "radius, worst object; *pilot*: its wall time, compiling "
            "included; *run*: the median frame x frames, one thread; *cost*: run / the production "
            "preset's run.\n"
        )
        print(references(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

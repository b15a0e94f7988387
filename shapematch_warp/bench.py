"""Throughput benchmark: vertex-steps per second of the solver, against baselines.

Run as ``shapematch bench``. Every row is
measured in one process against two baselines run alternately with it
(machines here are noisy, so ratios are the figures to compare):

- ``numpy``: the substep of the paper's fit (``fit = "mueller2005"``) as
  vectorised NumPy (objects of equal size stacked into [objects, vertices, 3]
  arrays, batched SVD), float32; the solver rows run the default fit;
- ``stream``: a Warp kernel that only streams the per-vertex arrays a
  substep must touch (the memory floor), sharded over the same threads.

A row's throughput is the best of several repetitions of one frame
(``substeps`` substeps), in vertex-steps/s. The solver runs the production
preset's settings unless ``--substeps``, ``--polar``, ``--polar-iterations``,
``--reassociate`` or ``--no-lanes`` say otherwise.

``--features`` measures instead what compiling out unused features is worth:
the same feature-free objects (no ground, colliders, pins, clusters,
plasticity or collisions) with the kernel variant the Solver picks for them,
with the variant that has every step-kernel feature flag on but the fit (features
present but inert: a ground and a static sphere collider far below, no
pinned vertex, one group per object, no plastic flow), launched the same
way, and with that plus object-object collisions switched on (the contact
stage runs every substep, objects 1.2 m apart never touch).

``--fits`` measures the two goal fits (``Material(fit=...)``) of the linear
and quadratic models on the same objects, alternately: the default
``conservative`` and the paper's ``mueller2005``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from .args import device, int_at_least
from .builder import Clusters, Material, ModelBuilder
from .kernels.stream import stream_kernel
from .meshes import make_primitive
from .quality import QUALITY_PRESETS
from .rest_shape import quad_coords
from .solver import Solver

# The solver settings measured by default: the production preset's (float32
# storage, float64 arithmetic, 2 iterations of the iterative rotation, 8 substeps).
PRODUCTION = QUALITY_PRESETS["production"]


@dataclass
class Row:
    """One benchmark configuration and its measured throughputs [vertex-steps/s]."""

    name: str
    objects: int
    vertices_per_object: int
    model: str
    clusters: int = 1
    solver: float = math.nan
    stream: float = math.nan
    numpy: float = math.nan


def build_icospheres(
    count: int,
    subdivisions: int,
    model: str,
    ground: bool = True,
    precision="float32",
    clusters: int = 1,
    inert: bool = False,
    collisions: bool = False,
    fit: str = "conservative",
):
    """``count`` icospheres in a grid above the ground, one model for all.

    ``clusters`` > 1 cuts each into n x n x n overlapping groups, n = round(cbrt(clusters)).
    ``inert`` adds a ground and a static sphere collider 1000 km below, which
    nothing reaches; ``collisions`` switches object-object contact on (the
    spheres, 1.2 m apart, never touch). ``fit``: the material's goal fit.
    """
    mesh = make_primitive("icosphere", subdivisions=subdivisions, radius=0.5)
    n = round(clusters ** (1.0 / 3.0))
    spec = Clusters(count=(n, n, n)) if n > 1 else None
    b = ModelBuilder()
    if ground:
        b.set_ground(0.0, 0.4, 0.5)
    if inert:
        b.set_ground(-1.0e6, 0.4, 0.5)
        b.add_sphere_collider((0.0, 0.0, -1.0e6), 1.0)
    if collisions:
        b.set_collisions(thickness=0.01, resolution=16)
    side = math.ceil(math.sqrt(count))
    mat = Material(model=model, stiffness=1.0e4, beta=0.5, damping=1.0, fit=fit)
    for k in range(count):
        b.add_object(
            mesh.vertices, mesh.faces, mat, position=(1.2 * (k % side), 1.2 * (k // side), 2.0), clusters=spec
        )
    return b.finalize(device=wp.get_device(), precision=precision)


class NumpyStep:
    """The substep in vectorised NumPy (float32) for objects of equal vertex count."""

    def __init__(self, model, dt: float, model_name: str, stiffness: float, damping: float, beta: float):
        n_obj = model.object_count
        self.x = model.initial_positions.reshape(n_obj, -1, 3).astype(np.float32)
        self.v = model.initial_velocities.reshape(n_obj, -1, 3).astype(np.float32)
        q = model.vertex_rest.numpy().reshape(n_obj, -1, 3).astype(np.float64)
        m = model.vertex_mass.numpy().reshape(n_obj, -1).astype(np.float64)
        self.m = m.astype(np.float32)[..., None]
        self.M = m.sum(axis=1).astype(np.float32)[:, None, None]
        self.q = q.astype(np.float32)
        self.model_name = model_name
        self.h = np.float32(dt)
        self.alpha = np.float32(min(1.0, stiffness * dt * dt))
        self.keep = np.float32(math.exp(-damping * dt))
        self.beta = np.float32(beta)
        self.g = np.asarray(model.gravity, np.float32)
        aqq = np.einsum("oi,oij,oik->ojk", m, q, q)
        self.aqq_inv = np.linalg.inv(aqq).astype(np.float32)
        if model_name == "quadratic":
            inv_size = model.group_quad_inv_size.numpy()[0]
            qt = np.stack([quad_coords(qo, inv_size) for qo in q])
            aqq9 = np.einsum("oi,oij,oik->ojk", m, qt, qt)
            self.aqq9_inv = np.linalg.pinv(aqq9).astype(np.float32)
            self.qt = qt.astype(np.float32)

    def step(self):
        x, v, m = self.x, self.v, self.m
        c = (m * x).sum(axis=1, keepdims=True) / self.M
        p = x - c
        basis = self.qt if self.model_name == "quadratic" else self.q
        apq = np.einsum("oij,oik->ojk", m * p, basis)
        u, _, vt = np.linalg.svd(apq[:, :, :3])
        d = np.sign(np.linalg.det(u @ vt))
        u[:, :, 2] *= d[:, None]
        r = u @ vt
        if self.model_name == "rigid":
            t = r
        elif self.model_name == "linear":
            a = apq @ self.aqq_inv
            det = np.linalg.det(a)
            ok = det > 1e-2
            a = np.where(ok[:, None, None], a / np.cbrt(np.where(ok, det, 1.0))[:, None, None], r)
            t = self.beta * a + (1 - self.beta) * r
        else:
            a = apq @ self.aqq9_inv
            lin = a[:, :, :3]
            det = np.linalg.det(lin)
            ok = det > 1e-2
            a[:, :, :3] = np.where(ok[:, None, None], lin / np.cbrt(np.where(ok, det, 1.0))[:, None, None], r)
            a[:, :, 3:] *= ok[:, None, None]
            t = self.beta * a
            t[:, :, :3] += (1 - self.beta) * r
        goal = np.einsum("ojk,oik->oij", t, basis) + c
        v *= self.keep
        v += (self.alpha / self.h) * (goal - x) + self.h * self.g
        x += self.h * v
        below = x[..., 2] < 0.0
        x[..., 2] = np.where(below, 0.0, x[..., 2])
        v[..., 2] = np.where(below & (v[..., 2] < 0), -0.4 * v[..., 2], v[..., 2])


def _best_rate(fn, vertex_steps: int, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return vertex_steps / best


def measure(row: Row, substeps: int, repeats: int, with_numpy: bool, settings: dict) -> Row:
    """Fills ``row``: the solver (``settings``: Solver keywords), then its baselines, alternately."""
    subdiv = {42: 1, 162: 2, 642: 3}[row.vertices_per_object]
    model = build_icospheres(row.objects, subdiv, row.model, clusters=row.clusters)
    dt = 1.0 / (60 * substeps)
    solver = Solver(model, dt, **settings)
    state, contacts = model.state(), model.contacts()
    stream = stream_kernel(model.scalar)
    starts = model.host_object_vertex_start
    stream_launches = [
        wp.launch(
            stream,
            dim=int(starts[first + count] - starts[first]),
            inputs=[
                model.vertex_rest,
                model.vertex_mass,
                int(starts[first]),
                model.scalar(dt),
                state.x,
                state.v,
            ],
            record_cmd=True,
        )
        for first, count, _index in solver.shards
    ]
    stream_graphs = []
    for launch in stream_launches:
        with wp.ScopedCapture() as cap:
            for _ in range(substeps):
                launch.launch()
        stream_graphs.append(cap.graph)

    def run_solver():
        solver.advance(state, substeps, contacts)

    def run_stream():
        solver._run_shards(wp.capture_launch, stream_graphs)

    run_solver()
    run_stream()
    vs = model.vertex_count * substeps
    solver_rates, stream_rates = [], []
    for _ in range(3):  # alternate, so that both see the same machine load
        state.assign(model.state())
        solver_rates.append(_best_rate(run_solver, vs, repeats))
        stream_rates.append(_best_rate(run_stream, vs, repeats))
    row.solver, row.stream = max(solver_rates), max(stream_rates)
    if with_numpy and row.clusters == 1:
        ref = NumpyStep(model, dt, row.model, 1.0e4, 1.0, 0.5)

        def run_numpy():
            for _ in range(substeps):
                ref.step()

        row.numpy = _best_rate(run_numpy, vs, max(1, repeats // 2))
    solver.close()
    return row


def _alternate(models, substeps: int, repeats: int, settings: dict, check=None) -> list[float]:
    """Best throughput of each model's Solver [vertex-steps/s], measured in turns under the same load.

    ``check``, if given, is called with the Solvers before anything is measured.
    """
    dt = 1.0 / (60 * substeps)
    runs = []
    for model in models:
        solver = Solver(model, dt, **settings)
        state, contacts = model.state(), model.contacts()
        solver.advance(state, substeps, contacts)  # capture the graph and warm up
        runs.append((solver, state, contacts, model))
    if check is not None:
        check([r[0] for r in runs])
    rates = [[] for _ in runs]
    for _ in range(3):
        for k, (solver, state, contacts, model) in enumerate(runs):
            state.assign(model.state())
            vs = model.vertex_count * substeps
            rates[k].append(
                _best_rate(lambda s=solver, st=state, c=contacts: s.advance(st, substeps, c), vs, repeats)
            )
    for solver, *_ in runs:
        solver.close()
    return [max(r) for r in rates]


@dataclass
class FeatureRow:
    """Throughput [vertex-steps/s] of feature-free objects with the bare and the all-features kernel."""

    name: str
    objects: int
    vertices_per_object: int
    model: str
    bare: float = math.nan
    all_features: float = math.nan
    with_collisions: float = math.nan


def with_inert_features(model):
    """``model`` (built with ``inert``) flagged also with pins, clusters and plasticity, none of them acting.

    No vertex is pinned, every object is one group and nothing is plastic, so
    a Solver built on it runs the all-features kernel variant on the same
    physics. The arrays that the variant reads per vertex or group are given
    their full size.
    """
    with wp.ScopedDevice(model.device):
        pinned = wp.zeros(model.vertex_count, dtype=wp.uint8)
        pin_weight = wp.ones(model.group_count, dtype=model.scalar)
    return dataclasses.replace(
        model,
        vertex_pinned=pinned,
        group_pin_weight=pin_weight,
        has_pins=True,
        has_clusters=True,
        has_plasticity=True,
    )


def measure_features(row: FeatureRow, substeps: int, repeats: int, settings: dict) -> FeatureRow:
    """Fills ``row``: the Solver's own variant, all features, all plus collisions; measured alternately."""
    subdiv = {42: 1, 162: 2, 642: 3}[row.vertices_per_object]

    def build(**kw):
        return build_icospheres(row.objects, subdiv, row.model, ground=False, **kw)

    models = (
        build(),
        with_inert_features(build(inert=True)),
        with_inert_features(build(inert=True, collisions=True)),
    )

    def check(solvers):
        f0, f1, f2 = (s.features for s in solvers)
        assert not (f0.ground or f0.colliders or f0.pins or f0.clusters or f0.plasticity or f0.collisions)
        assert f1.ground and f1.colliders and f1.pins and f1.clusters and f1.plasticity and not f1.collisions
        assert f2.collisions

    row.bare, row.all_features, row.with_collisions = _alternate(models, substeps, repeats, settings, check)
    return row


@dataclass
class FitRow:
    """Throughput [vertex-steps/s] of the same objects with each goal fit."""

    name: str
    objects: int
    vertices_per_object: int
    model: str
    conservative: float = math.nan
    mueller2005: float = math.nan


def measure_fits(row: FitRow, substeps: int, repeats: int, settings: dict) -> FitRow:
    """Fills ``row``: the conservative and the mueller2005 fit, measured alternately."""
    subdiv = {42: 1, 162: 2, 642: 3}[row.vertices_per_object]
    fits = ("conservative", "mueller2005")
    models = [build_icospheres(row.objects, subdiv, row.model, fit=f) for f in fits]
    row.conservative, row.mueller2005 = _alternate(models, substeps, repeats, settings)
    return row


def provenance(command: str) -> str:
    """One Markdown line saying how a table was measured: the command, commit, machine, versions and date."""
    import datetime
    import os
    import platform
    import subprocess

    here = os.path.dirname(os.path.abspath(__file__))

    def git(*args: str) -> str:
        try:
            out = subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return ""
        return out.stdout.strip() if out.returncode == 0 else ""

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    if commit != "unknown" and git("status", "--porcelain", "--untracked-files=no"):
        commit += " (with local changes)"
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return (
        f"`{command}` at commit {commit}; {cpu}, {os.cpu_count()} cores; Warp {wp.__version__}, "
        f"Python {platform.python_version()}; {datetime.date.today().isoformat()}."
    )


def format_feature_table(rows: list[FeatureRow]) -> str:
    """Markdown table of the feature comparison rows."""
    lines = [
        "| case | objects x vertices | model | feature-free kernel [M vertex-steps/s] "
        "| all features compiled in [M/s] | feature-free / all | all + collisions [M/s] "
        "| feature-free / all + collisions |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.name} | {r.objects} x {r.vertices_per_object} | {r.model} | {r.bare / 1e6:.1f} "
            f"| {r.all_features / 1e6:.1f} | {r.bare / r.all_features:.2f} "
            f"| {r.with_collisions / 1e6:.1f} | {r.bare / r.with_collisions:.2f} |"
        )
    return "\n".join(lines)


def format_fit_table(rows: list[FitRow]) -> str:
    """Markdown table of the fit comparison rows."""
    lines = [
        "| case | objects x vertices | model | conservative [M vertex-steps/s] | mueller2005 [M/s] "
        "| mueller2005 / conservative |",
        "|---|---|---|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.name} | {r.objects} x {r.vertices_per_object} | {r.model} | {r.conservative / 1e6:.1f} "
            f"| {r.mueller2005 / 1e6:.1f} | {r.mueller2005 / r.conservative:.2f} |"
        )
    return "\n".join(lines)


def format_table(rows: list[Row]) -> str:
    """Markdown table of the rows."""
    lines = [
        "| case | objects x vertices | model | groups per object | solver [M vertex-steps/s] "
        "| stream floor [M/s] | solver/stream | numpy [M/s] | solver/numpy |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        np_cols = "| - | -" if math.isnan(r.numpy) else f"| {r.numpy / 1e6:.2f} | {r.solver / r.numpy:.0f}"
        lines.append(
            f"| {r.name} | {r.objects} x {r.vertices_per_object} | {r.model} | {r.clusters} "
            f"| {r.solver / 1e6:.1f} | {r.stream / 1e6:.1f} | {r.solver / r.stream:.2f} {np_cols} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Runs the benchmark and prints a Markdown table."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(
        prog="shapematch bench",
        description=__doc__.split("\n")[0],
        epilog="The cost of object-object contact is measured by python -m tools.pile (piles of 100 to "
        "10 000 objects).",
    )
    p.add_argument("--device", type=device, default=None, help="Warp device (default: Warp's default)")
    p.add_argument(
        "--objects", type=int_at_least(1), default=None, help="override the object count of every row"
    )
    p.add_argument(
        "--substeps", type=int_at_least(1), default=PRODUCTION["substeps"],
        help="substeps per measured frame (default: the production preset's)",
    )  # fmt: skip
    p.add_argument(
        "--repeats", type=int_at_least(1), default=5, help="repetitions per measurement (best is kept)"
    )
    p.add_argument(
        "--polar", default=PRODUCTION["polar"], choices=["svd", "svd64", "iterative"],
        help="polar decomposition (default: the production preset's)",
    )  # fmt: skip
    p.add_argument(
        "--polar-iterations", type=int_at_least(1), default=PRODUCTION["polar_iterations"],
        help="iterations of --polar iterative (default: the production preset's)",
    )  # fmt: skip
    p.add_argument(
        "--reassociate", action="store_true",
        help="compile the step kernel at -O3 with reassociated sums (Solver(reassociate=True))",
    )  # fmt: skip
    p.add_argument(
        "--no-lanes", action="store_true",
        help="Warp's scalar vertex loops instead of the vectorised native ones (Solver(lanes=False))",
    )  # fmt: skip
    p.add_argument("--threads", type=int_at_least(1), default=None, help="CPU shards (default: CPU count)")
    p.add_argument("--no-numpy", action="store_true", help="skip the NumPy baseline (slow)")
    p.add_argument("--quick", action="store_true", help="small sizes, for a smoke test")
    p.add_argument("--only", default=None, help="run only rows whose name contains this")
    p.add_argument(
        "--features",
        action="store_true",
        help="compare the feature-free kernel with the all-features one on feature-free objects",
    )
    p.add_argument(
        "--fits",
        action="store_true",
        help="compare the two goal fits (conservative, mueller2005) of the linear and quadratic models",
    )
    p.add_argument(
        "--markdown",
        action="store_true",
        help="print a BENCHMARKS.md section: a heading, how and where it was measured, the table",
    )
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    wp.config.log_level = wp.LOG_WARNING
    if args.device is not None:
        wp.set_device(args.device)
    settings = {
        "polar": args.polar,
        "polar_iterations": args.polar_iterations,
        "threads": args.threads,
        "accumulate64": PRODUCTION["accumulate64"],
        "reassociate": args.reassociate,
        "lanes": not args.no_lanes,
    }
    big, small = (1000, 10000) if not args.quick else (20, 50)
    if args.objects is not None:
        big = small = args.objects
    models = ("rigid", "linear", "quadratic")
    if args.fits:
        fit_rows = [FitRow("large objects", big, 642, m) for m in models[1:]] + [
            FitRow("many small objects", small, 42, m) for m in models[1:]
        ]
        if args.only:
            fit_rows = [r for r in fit_rows if args.only in r.name]
        print(_settings_line(args), file=sys.stderr)
        for r in fit_rows:
            measure_fits(r, args.substeps, args.repeats, settings)
            print(
                f"  {r.name}: {r.objects} x {r.vertices_per_object} {r.model}: "
                f"{r.conservative / 1e6:.1f} M/s conservative, {r.mueller2005 / 1e6:.1f} M/s mueller2005",
                file=sys.stderr,
            )
        _print(args, "The two goal fits", format_fit_table(fit_rows), argv)
        return 0
    if args.features:
        frows = [FeatureRow("large objects", big, 642, m) for m in models] + [
            FeatureRow("many small objects", small, 42, m) for m in models
        ]
        if args.only:
            frows = [r for r in frows if args.only in r.name]
        print(_settings_line(args), file=sys.stderr)
        for r in frows:
            measure_features(r, args.substeps, args.repeats, settings)
            print(
                f"  {r.name}: {r.objects} x {r.vertices_per_object} {r.model}: {r.bare / 1e6:.1f} M/s "
                f"bare, {r.all_features / 1e6:.1f} M/s all features, "
                f"{r.with_collisions / 1e6:.1f} M/s with collisions",
                file=sys.stderr,
            )
        _print(args, "What compiling features out is worth", format_feature_table(frows), argv)
        return 0
    rows = (
        [Row("large objects", big, 642, model) for model in models]
        + [Row("many small objects", small, 42, model) for model in models]
        + [Row("clustered", big, 642, "linear", clusters=c) for c in (8, 27)]
    )
    if args.only:
        rows = [r for r in rows if args.only in r.name]
    print(_settings_line(args), file=sys.stderr)
    for r in rows:
        measure(r, args.substeps, args.repeats, not args.no_numpy, settings)
        print(
            f"  {r.name}: {r.objects} x {r.vertices_per_object} {r.model}: {r.solver / 1e6:.1f} M/s",
            file=sys.stderr,
        )
    _print(args, "Throughput", format_table(rows), argv)
    return 0


def _settings_line(args: argparse.Namespace) -> str:
    polar = args.polar + (f" x {args.polar_iterations}" if args.polar == "iterative" else "")
    return (
        f"device {wp.get_device()}, polar {polar}, {args.substeps} substeps per frame, threads "
        f"{args.threads or 'auto'}, reassociate {'on' if args.reassociate else 'off'}, "
        f"lanes {'off' if args.no_lanes else 'on'}"
    )


def section_heading(title: str, prog: str, argv: list[str] | None) -> str:
    """A BENCHMARKS.md heading and the provenance of ``prog`` run with ``argv``, less ``--markdown``."""
    given = sys.argv[1:] if argv is None else argv
    return f"## {title}\n\n{provenance(' '.join([prog, *(a for a in given if a != '--markdown')]))}"


def _print(args: argparse.Namespace, title: str, table: str, argv: list[str]) -> None:
    if args.markdown:
        print(f"{section_heading(title, 'shapematch bench', argv)}\n\n{table}")
    else:
        print(table)


if __name__ == "__main__":
    sys.exit(main())

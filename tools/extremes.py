"""Stability at the extremes: a matrix of hard cases, each checked for the same invariants.

Run ``python -m tools.extremes [--markdown docs/extremes.md]`` for the table;
``tests/test_extremes.py`` runs the same cases as tests. Every case builds a
small scene, advances it, and at ``samples`` checkpoints checks that

- positions and velocities are finite;
- positions stay within a bound: no vertex gets farther from its object's
  start centre than its start spread + 10 L + |v0| T + |g| T² / 2 (free flight
  for the run's duration T), L the object's RMS rest radius;
- no vertex is below the ground (the ground projection runs every substep,
  so the tolerance is zero);
- energy does not grow: kinetic plus gravitational energy of each object,
  E = Σ m (|v|² / 2 - g·x), never exceeds its start value plus the elastic
  energy stored in the goal springs at the start (nonzero only for cases that
  start deformed), plus ``ENERGY_TOL`` of the object's energy scale (its start
  energy above the ground, plus M |g| L and M L² / s² so that resting objects
  have a scale). Impacts (restitution, friction) only take energy out;

and, where a case asks for it, that a resting object does not drift and a
float32 object far from the origin keeps its shape.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

from shapematch_warp import Material, ModelBuilder, Solver
from shapematch_warp.builder import Clusters, Plasticity
from shapematch_warp.meshes import make_primitive

# Energy may exceed the budget by this fraction of the object's energy scale.
# What the explicit scheme legitimately adds: symplectic Euler keeps a
# modified energy, and the measured one oscillates about it by ~ omega h / 2
# of the elastic share (k h² = 0.05 at the default step: ~1%). The known
# pumping of the linear model is a growth of x2 to x100, not percent.
ENERGY_TOL = 0.05
# A resting object's largest vertex displacement over the run, / L.
DRIFT_TOL = 1.0e-4
# Float32 far from the origin: the largest difference of the centred shape
# from the same case run at the origin in float64, / L.
FAR_SHAPE_TOL = 1.0e-3

NO_GRAVITY = (0.0, 0.0, 0.0)
G = (0.0, 0.0, -9.81)

ICO1 = make_primitive("icosphere", subdivisions=1, radius=0.5)
ICO2 = make_primitive("icosphere", subdivisions=2, radius=0.5)
BOX = make_primitive("box", extents=[1.0, 0.8, 0.6], subdivisions=[3, 2, 2])
# An irregular turn, so that no case starts aligned with the ground.
TILT = (0.2, 0.3, 0.1, 0.93)
MODELS = ("rigid", "linear", "quadratic")


def _grid_plane(n: int = 5, size: float = 1.0) -> np.ndarray:
    u = np.linspace(-0.5 * size, 0.5 * size, n)
    xx, yy = np.meshgrid(u, 0.7 * u, indexing="ij")
    return np.column_stack([xx.ravel(), yy.ravel(), np.zeros(n * n)])


PLANE = _grid_plane()
LINE = np.column_stack([np.linspace(-0.5, 0.5, 6), np.zeros(6), np.zeros(6)])
POINT = np.zeros((1, 3))
TWO = np.array([[-0.3, 0.0, 0.0], [0.3, 0.0, 0.0]])
CORNERS = np.array([[sx * 0.5, sy * 0.4, sz * 0.3] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
DUPLICATES = np.concatenate([ICO1.vertices, ICO1.vertices[:12], ICO1.vertices[:3]])


@dataclass
class Setup:
    """One case's scene and run.

    Attributes:
        builder: the objects (finalised by the runner).
        dt: substep length h [s].
        steps: substeps in all.
        precision: model precision.
        solver: further Solver keywords.
        samples: checkpoints (the invariants are checked at each).
        initial: maps (model, x0, v0) to the start positions and velocities
            (float64 [V, 3]), for cases that do not start at rest shape.
        drift_after: check that no vertex moves by more than DRIFT_TOL L
            between this substep and the end (None: no drift check).
        far_reference: a builder of the same case at the origin, run in
            float64, whose centred shape the run must keep (None: no check).
    """

    builder: ModelBuilder
    dt: float
    steps: int
    precision: str = "float32"
    solver: dict = field(default_factory=dict)
    samples: int = 200
    initial: Callable | None = None
    drift_after: int | None = None
    far_reference: ModelBuilder | None = None


@dataclass
class Case:
    """A named hard case.

    Attributes:
        name: short identifier (pytest id).
        what: one line for the table.
        make: builds the :class:`Setup`.
        known_issue: why the case is expected to fail (an engine limitation
            with a measured figure), or None.
        paper_issue: why the case fails with fit = "mueller2005" (the paper's
            equations; a measured figure), or None.
    """

    name: str
    what: str
    make: Callable[[], Setup]
    known_issue: str | None = None
    paper_issue: str | None = None


@dataclass
class Result:
    """What a case measured.

    Attributes:
        case: the case.
        failures: the invariants that failed, with figures (empty: passed).
        energy_growth: the largest excess of an object's energy over its
            budget, / its energy scale (<= 0: none).
        penetration: deepest vertex below the ground [m] (0: none).
        reach: the largest vertex distance from its object's start centre, / the bound.
        drift: largest resting displacement / L (NaN: not checked).
        far_shape: largest shape difference from the float64 run at the origin / L (NaN: not checked).
        seconds: wall time of the case [s].
    """

    case: Case
    failures: list[str]
    energy_growth: float
    penetration: float
    reach: float
    drift: float = math.nan
    far_shape: float = math.nan
    seconds: float = 0.0

    @property
    def passed(self) -> bool:
        """True if every invariant held."""
        return not self.failures


def _drop(
    vertices,
    faces,
    materials,
    *,
    height: float = 1.5,
    gravity=G,
    ground: bool = True,
    restitution: float = 0.5,
    spacing: float = 3.0,
    velocity=(0.0, 0.0, 0.0),
    angular_velocity=(0.3, -0.5, 0.2),
    x: float = 0.0,
    **kwargs,
) -> ModelBuilder:
    """One object per material, side by side along X from ``x`` [m], tilted, ``height`` [m] up."""
    b = ModelBuilder(gravity=gravity)
    if ground:
        b.set_ground(0.0, restitution, 0.5)
    for k, mat in enumerate(materials):
        b.add_object(
            vertices,
            faces,
            mat,
            position=(x + spacing * k, 0.0, height),
            rotation=TILT,
            velocity=velocity,
            angular_velocity=angular_velocity,
            **kwargs,
        )
    return b


# The fit every case's deformable materials use while it is built (see run_case).
_FIT = ["conservative"]


def _mat(model: str, **kwargs) -> Material:
    """A material with the fit of the run (``run_case(fit=...)``)."""
    return Material(model, fit=_FIT[0], **kwargs)


def _mats(**kwargs) -> list[Material]:
    """One material per model with the given parameters."""
    return [_mat(model, **kwargs) for model in MODELS]


def _mirrored(model, x0, v0):
    """Start positions: each object's rest shape mirrored through its centre (x -> -x)."""
    x = x0.copy()
    for a, b in zip(model.host_object_vertex_start[:-1], model.host_object_vertex_start[1:], strict=True):
        c = x[a:b].mean(axis=0)
        x[a:b, 0] = 2.0 * c[0] - x[a:b, 0]
    return x, v0


def _crushed(model, x0, v0):
    """Start positions: every vertex pressed onto the plane z = 0 (the pinned top stays there)."""
    x = x0.copy()
    x[:, 2] = 0.0
    return x, np.zeros_like(v0)


def _far_pair(offset, gravity, ground, velocity, angular_velocity):
    def make(position):
        b = ModelBuilder(gravity=gravity)
        if ground:
            b.set_ground(0.0, 0.5, 0.5)
        b.add_object(
            ICO2.vertices,
            ICO2.faces,
            _mat("quadratic", stiffness=1.0e4, beta=0.5),
            position=position,
            rotation=TILT,
            scale=2.0,
            velocity=velocity,
            angular_velocity=angular_velocity,
        )
        return b

    return make((offset[0], offset[1], 1.5 if ground else offset[2])), make(
        (0.0, 0.0, 1.5 if ground else 0.0)
    )


def _far(gravity, ground):
    far, near = _far_pair((7071.07, 7071.07, 0.0), gravity, ground, (3.0, -2.0, 1.0), (1.0, 2.0, 3.0))
    return Setup(far, 1.0 / 480, 960, far_reference=near)


# A case that fails because of a known engine limitation takes
# ``known_issue="cause: measured figure"`` (a strict xfail in
# tests/test_extremes.py). None is known now: the eight cases the volume
# normalisation A / cbrt(det A) failed pass with the nearest volume-preserving
# fit (kernels/volume.py), and the three float32 cases far from the origin with
# positions stored relative to a per-object float64 origin (State.origin).


CASES: list[Case] = [
    Case(
        "alpha_1",
        "raw alpha = 1 (vertices jump onto their goals), 3 models, dropped",
        lambda: Setup(_drop(ICO2.vertices, ICO2.faces, _mats(alpha=1.0)), 1.0 / 480, 960),
    ),
    Case(
        "stiff_kh2_1e3",
        "k = 2.3e8 1/s², k h² = 1000 (alpha clamped to 1), 3 models, dropped",
        lambda: Setup(_drop(ICO2.vertices, ICO2.faces, _mats(stiffness=2.304e8)), 1.0 / 480, 960),
    ),
    Case(
        "stiffness_0",
        "k = 0: no shape restoring at all, free particles, 3 models, dropped",
        lambda: Setup(_drop(ICO2.vertices, ICO2.faces, _mats(stiffness=0.0)), 1.0 / 480, 960),
    ),
    Case(
        "stiffness_1e-3",
        "k = 1e-3 1/s² (nearly no restoring), 3 models, dropped",
        lambda: Setup(_drop(ICO2.vertices, ICO2.faces, _mats(stiffness=1.0e-3)), 1.0 / 480, 960),
    ),
    Case(
        "beta_0",
        "beta = 0 (goals rigid), linear and quadratic, undamped, dropped",
        lambda: Setup(
            _drop(ICO2.vertices, ICO2.faces, [_mat(m, stiffness=1e4, beta=0.0) for m in MODELS[1:]]),
            1.0 / 480,
            1440,
        ),
    ),
    Case(
        "beta_1_quadratic",
        "beta = 1 (goals fully deformable), quadratic, undamped, dropped",
        lambda: Setup(
            _drop(ICO2.vertices, ICO2.faces, [_mat("quadratic", stiffness=1e4, beta=1.0)]),
            1.0 / 480,
            1440,
        ),
    ),
    Case(
        "beta_1_linear",
        "beta = 1 (goals fully deformable), linear, undamped, dropped",
        lambda: Setup(
            _drop(ICO2.vertices, ICO2.faces, [_mat("linear", stiffness=1e4, beta=1.0)]), 1.0 / 480, 1440
        ),
    ),
    Case(
        "linear_beta_0.8_impact",
        "linear, beta 0.8, k = 3e3, thrown at the ground at 8 m/s without gravity",
        lambda: Setup(
            _drop(
                ICO2.vertices,
                ICO2.faces,
                [_mat("linear", stiffness=3e3, beta=0.8)],
                height=1.0,
                gravity=NO_GRAVITY,
                velocity=(0.0, 0.0, -8.0),
            ),
            1.0 / 480,
            1440,
        ),
    ),
    *[
        Case(
            f"dt_{label}",
            f"substep h = {label} s, 3 models, dropped",
            (lambda dt=dt, n=n: Setup(_drop(ICO1.vertices, ICO1.faces, _mats(stiffness=1e4)), dt, n)),
        )
        for label, dt, n in (
            ("1/10", 0.1, 30),
            ("1/100", 0.01, 300),
            ("1/1000", 1e-3, 3000),
            ("1/10000", 1e-4, 30000),
        )
    ],
    Case(
        "drop_100m",
        "dropped from 100 m (45 m/s at impact), 3 models",
        lambda: Setup(_drop(ICO1.vertices, ICO1.faces, _mats(stiffness=1e4), height=100.0), 1.0 / 480, 2880),
    ),
    Case(
        "thrown_1000m/s",
        "thrown at the ground at 1000 m/s (2 m per substep), 3 models",
        lambda: Setup(
            _drop(
                ICO1.vertices, ICO1.faces, _mats(stiffness=1e4), height=10.0, velocity=(300.0, 0.0, -1000.0)
            ),
            1.0 / 480,
            480,
        ),
    ),
    Case(
        "gravity_0",
        "no gravity, spinning and drifting, 3 models",
        lambda: Setup(
            _drop(
                ICO2.vertices,
                ICO2.faces,
                _mats(stiffness=1e4),
                gravity=NO_GRAVITY,
                ground=False,
                velocity=(1.0, 0.5, 0.0),
                angular_velocity=(2.0, -3.0, 1.0),
            ),
            1.0 / 480,
            960,
        ),
    ),
    Case(
        "gravity_1000",
        "gravity 1000 m/s², dropped and pressed on the ground, 3 models",
        lambda: Setup(
            _drop(ICO2.vertices, ICO2.faces, _mats(stiffness=1e4), gravity=(0.0, 0.0, -1000.0)),
            1.0 / 480,
            960,
        ),
    ),
    Case(
        "size_1mm",
        "1 mm objects (1 mg), dropped from 3 mm, 3 models",
        lambda: Setup(
            _drop(
                ICO2.vertices,
                ICO2.faces,
                _mats(stiffness=1e4),
                height=3e-3,
                spacing=3e-3,
                scale=1e-3,
                mass=1e-6,
            ),
            1.0 / 480,
            960,
        ),
    ),
    Case(
        "size_1km",
        "1 km objects (1e9 kg), dropped from 1.5 km, 3 models",
        lambda: Setup(
            _drop(
                ICO2.vertices,
                ICO2.faces,
                _mats(stiffness=1e4),
                height=1500.0,
                spacing=3000.0,
                scale=1e3,
                mass=1e9,
            ),
            1.0 / 480,
            9600,
            samples=400,
        ),
    ),
    Case(
        "far_10km_flight",
        "float32, 10 km from the origin, spinning in free flight; shape vs float64 at the origin",
        lambda: _far(NO_GRAVITY, ground=False),
    ),
    Case(
        "far_10km_drop",
        "float32, 10 km from the origin, dropped on the ground; shape vs float64 at the origin",
        lambda: _far(G, ground=True),
    ),
    Case(
        "plane",
        "flat 5x5 grid of vertices (A_qq rank 2), 3 models, dropped",
        lambda: Setup(_drop(PLANE, None, _mats(stiffness=1e4)), 1.0 / 480, 960),
    ),
    Case(
        "line",
        "6 collinear vertices (A_qq rank 1), 3 models, dropped",
        lambda: Setup(_drop(LINE, None, _mats(stiffness=1e4)), 1.0 / 480, 960),
    ),
    Case(
        "single_vertex",
        "one vertex (A_qq = 0), 3 models, dropped",
        lambda: Setup(_drop(POINT, None, _mats(stiffness=1e4)), 1.0 / 480, 960),
    ),
    Case(
        "two_vertices",
        "two vertices, 3 models, dropped",
        lambda: Setup(_drop(TWO, None, _mats(stiffness=1e4)), 1.0 / 480, 960),
    ),
    Case(
        "duplicate_vertices",
        "icosphere with 15 vertices repeated at the same rest positions, 3 models, dropped",
        lambda: Setup(_drop(DUPLICATES, None, _mats(stiffness=1e4)), 1.0 / 480, 960),
    ),
    Case(
        "box_corners_quadratic",
        "the 8 corners of a box, quadratic (Ã_qq rank 7), beta 0.5 and 1, dropped",
        lambda: Setup(
            _drop(CORNERS, None, [_mat("quadratic", stiffness=1e4, beta=b) for b in (0.5, 1.0)]),
            1.0 / 480,
            960,
        ),
    ),
    Case(
        "mirrored",
        "starts as the mirror image of its rest shape (inverted), 3 models, no gravity, undamped",
        lambda: Setup(
            _drop(
                BOX.vertices,
                BOX.faces,
                _mats(stiffness=1e3, beta=0.5),
                gravity=NO_GRAVITY,
                ground=False,
                angular_velocity=(0.0, 0.0, 0.0),
            ),
            1.0 / 480,
            1440,
            initial=_mirrored,
        ),
    ),
    Case(
        "crushed_by_pin",
        "a box pressed flat onto the ground, its top face pinned there, 3 models",
        lambda: Setup(
            _crushed_builder(),
            1.0 / 480,
            1440,
            initial=_crushed,
        ),
    ),
    Case(
        "mass_ratio_1e6",
        "vertex masses spanning 1e6 in one object (one vertex 1e6 x, others log-uniform), 3 models, dropped",
        lambda: Setup(
            _drop(ICO2.vertices, ICO2.faces, _mats(stiffness=1e4), vertex_weights=_mass_ratio_weights()),
            1.0 / 480,
            960,
        ),
    ),
    *[
        Case(
            name,
            f"100 000 substeps (208 s) of resting objects, 3 models, no gravity, {where}: drift < 1e-4 L",
            (
                lambda x=x: Setup(
                    _drop(
                        ICO1.vertices,
                        ICO1.faces,
                        _mats(stiffness=1e4),
                        gravity=NO_GRAVITY,
                        ground=False,
                        angular_velocity=(0.0, 0.0, 0.0),
                        spacing=0.0,
                        x=x,
                    ),
                    1.0 / 480,
                    100_000,
                    samples=100,
                    drift_after=0,
                )
            ),
        )
        for name, where, x in (
            ("rest_100k", "1.5 m from the origin", 0.0),
            ("rest_100k_6m", "6 m from the origin", 6.0),
        )
    ],
    Case(
        "rest_on_ground_100k",
        "100 000 substeps resting on the ground (damped, settled for 20 000 first), 3 models",
        lambda: Setup(
            _drop(
                ICO1.vertices,
                ICO1.faces,
                _mats(stiffness=1e4, damping=2.0),
                height=0.5,
                angular_velocity=(0.0, 0.0, 0.0),
                restitution=0.0,
            ),
            1.0 / 480,
            100_000,
            samples=100,
            drift_after=20_000,
        ),
    ),
    Case(
        "clusters",
        "8 overlapping clusters per object, linear and quadratic, dropped from 5 m",
        lambda: Setup(
            _drop(
                BOX.vertices,
                BOX.faces,
                [_mat(m, stiffness=1e4, beta=0.5) for m in MODELS[1:]],
                height=5.0,
                clusters=Clusters(count=(2, 2, 2)),
            ),
            1.0 / 480,
            1440,
        ),
    ),
    Case(
        "plasticity",
        "plastic flow (yield 0.05, creep 10/s), clustered and whole, thrown down at 10 m/s",
        lambda: Setup(_plastic_builder(), 1.0 / 480, 1440),
    ),
]


# The cases that fail with fit = "mueller2005", the paper's equations (strict
# xfails in tests/test_extremes.py), each with what it measured: the energy
# the non-conservative A / cbrt(det A) pumps in, and the momentum that the
# uncentred quadratic goals carry.
PAPER_ISSUES = {
    "beta_1_quadratic": "the paper's quadratic fit pumps energy: 3.8e7 of its scale, it leaves its bound",
    "beta_1_linear": "A / cbrt(det A) is no minimiser: energy grows 4.8e4 of its scale, it leaves its bound",
    "linear_beta_0.8_impact": "after the impact energy grows 399 of its scale",
    "drop_100m": "after the 45 m/s impact energy grows 1.6 (linear) and 5.2 (quadratic) of its scale",
    "far_10km_drop": "the uncentred quadratic goals amplify float32 rounding: 0.0089 L off float64",
    "box_corners_quadratic": "beta 1 on the 8 corners: energy grows 2.3e4 of its scale",
    "mirrored": "from the inverted start energy grows 0.66 of its scale (linear and quadratic)",
    "rest_100k": "the uncentred quadratic goals carry momentum: the resting quadratic object drifts 3.6 L",
    "rest_100k_6m": "the uncentred quadratic goals carry momentum: the resting quadratic object drifts 3.6 L",
    "clusters": "after the 5 m drop energy grows 32 (linear) and 74 (quadratic) of its scale",
    "plasticity": "energy of the clustered plastic object grows 12 of its scale",
}
for _case in CASES:
    _case.paper_issue = PAPER_ISSUES.get(_case.name)
assert set(PAPER_ISSUES) <= {c.name for c in CASES}


def _crushed_builder() -> ModelBuilder:
    b = ModelBuilder(gravity=G)
    b.set_ground(0.0, 0.5, 0.5)
    top = np.flatnonzero(BOX.vertices[:, 2] > BOX.vertices[:, 2].max() - 1e-9)
    for k, mat in enumerate(_mats(stiffness=1e3, beta=0.5)):
        b.add_object(BOX.vertices, BOX.faces, mat, position=(3.0 * k, 0.0, 0.3), pinned=top)
    return b


def _mass_ratio_weights() -> np.ndarray:
    rng = np.random.default_rng(3)
    w = 10.0 ** rng.uniform(0.0, 6.0, len(ICO2.vertices))
    w[0], w[1] = 1.0e6, 1.0
    return w


def _plastic_builder() -> ModelBuilder:
    b = ModelBuilder(gravity=G)
    b.set_ground(0.0, 0.5, 0.5)
    plastic = Plasticity(yield_strain=0.05, creep=10.0, max_strain=0.5)
    specs = [("linear", None), ("quadratic", None), ("linear", Clusters(count=(2, 2, 2)))]
    for k, (model, clusters) in enumerate(specs):
        b.add_object(
            BOX.vertices,
            BOX.faces,
            _mat(model, stiffness=1e4, beta=0.5),
            position=(3.0 * k, 0.0, 2.0),
            rotation=TILT,
            velocity=(0.0, 0.0, -10.0),
            clusters=clusters,
            plasticity=plastic,
        )
    return b


# ---------------------------------------------------------------------------
# Running a case


def _per_object(model, values: np.ndarray) -> np.ndarray:
    """Sums of a per-vertex quantity per object."""
    counts = np.diff(model.host_object_vertex_start)
    obj = np.repeat(np.arange(model.object_count), counts)
    return np.bincount(obj, values, minlength=model.object_count)


def _centres(model, m: np.ndarray, mass: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Mass-weighted mean of a per-vertex vector per object, [O, 3]."""
    return np.stack([_per_object(model, m * a[:, k]) for k in range(3)], axis=1) / mass[:, None]


def _goal_energy(model, setup: Setup, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Energy in the goal springs at positions x [J] per object (objects without clusters).

    The goal g = β g_fit + (1 - β) g_R pulls each vertex with acceleration
    k (g - x), k = alpha / h²; its potential is k/2 Σ m [β |x - g_fit|² +
    (1 - β) |x - g_R|²] (each part is the minimum of a residual, so its
    gradient is m (x - g)), which for a start far from the rest shape is
    well above k/2 Σ m |x - g|² (Jensen). g_R = c + R q comes from the
    solver's diagnostics, g_fit from g and g_R.
    """
    solver = Solver(model, setup.dt, diagnostics=True, threads=1, **setup.solver)
    try:
        state = model.state()
        state.set_positions(x)
        state.v.assign(v.astype(state.v.numpy().dtype))
        solver.step(state)
        d = solver.diagnostics
        goal = d.goal.numpy().astype(np.float64)
        rot = d.rotation.numpy().astype(np.float64).reshape(-1, 3, 3)
        centre = d.centroid.numpy().astype(np.float64)
        alpha = solver.data.object_alpha.numpy().astype(np.float64)
    finally:
        solver.close()
    m = model.vertex_mass.numpy().astype(np.float64)
    q = model.vertex_rest.numpy().astype(np.float64)
    beta = model.object_beta.numpy().astype(np.float64)
    counts = np.diff(model.host_object_vertex_start)
    obj = np.repeat(np.arange(model.object_count), counts)
    rigid = model.host_object_model == 0
    b = np.where(rigid, 0.0, beta)[obj]
    g_rot = centre[obj] + np.einsum("vij,vj->vi", rot[obj], q)
    with np.errstate(invalid="ignore", divide="ignore"):
        g_fit = np.where(b[:, None] > 0, (goal - (1.0 - b[:, None]) * g_rot) / b[:, None], g_rot)

    def sq(a):
        return np.einsum("ij,ij->i", a, a)

    k = np.repeat(alpha, counts) / setup.dt**2
    return _per_object(model, 0.5 * m * k * (b * sq(x - g_fit) + (1.0 - b) * sq(x - g_rot)))


def _run(
    model, setup: Setup, x0: np.ndarray, v0: np.ndarray, visit: Callable[[int, np.ndarray, np.ndarray], None]
):
    """Advances ``model`` from (x0, v0) by ``setup.steps`` substeps, calling ``visit(step, x, v)``."""
    solver = Solver(model, setup.dt, **setup.solver)
    try:
        state = model.state()
        dtype = state.v.numpy().dtype
        state.set_positions(x0)
        state.v.assign(v0.astype(dtype))
        contacts = model.contacts(setup.solver.get("accumulate64", True))
        per = max(1, setup.steps // setup.samples)
        step = 0
        while step < setup.steps:
            n = min(per, setup.steps - step)
            solver.advance(state, n, contacts)
            step += n
            visit(step, state.positions(), state.v.numpy().astype(np.float64))
    finally:
        solver.close()


def run_case(case: Case, fit: str = "conservative") -> Result:
    """Runs one case and checks every invariant (see the module docstring).

    ``fit`` is the goal fit of every linear and quadratic material in the case
    (:class:`Material`'s ``fit``).
    """
    t0 = time.perf_counter()
    _FIT[0] = fit
    try:
        setup = case.make()
    finally:
        _FIT[0] = "conservative"
    model = setup.builder.finalize(device="cpu", precision=setup.precision)
    x0, v0 = model.initial_positions.copy(), model.initial_velocities.copy()
    if setup.initial is not None:
        x0, v0 = setup.initial(model, x0, v0)
    m = model.vertex_mass.numpy().astype(np.float64)
    counts = np.diff(model.host_object_vertex_start)
    obj = np.repeat(np.arange(model.object_count), counts)
    mass = _per_object(model, m)
    q = model.vertex_rest.numpy().astype(np.float64)
    size = np.sqrt(_per_object(model, m * np.einsum("ij,ij->i", q, q)) / mass)
    size = np.where(size > 0, size, 1.0)  # a single vertex: metres
    g = np.asarray(model.gravity)
    g_norm = float(np.linalg.norm(g))
    ground = model.ground.height if model.ground is not None else None
    T = setup.dt * setup.steps

    def energy(x, v):
        return _per_object(model, m * (0.5 * np.einsum("ij,ij->i", v, v) - x @ g))

    e0 = energy(x0, v0)
    elastic0 = (
        _goal_energy(model, setup, x0, v0) if setup.initial is not None else np.zeros(model.object_count)
    )
    c0 = _centres(model, m, mass, x0)
    kin0 = _per_object(model, 0.5 * m * np.einsum("ij,ij->i", v0, v0))
    above = mass * g_norm * (c0[:, 2] - ground) if ground is not None else np.zeros(model.object_count)
    scale = kin0 + np.maximum(above, 0.0) + elastic0 + mass * (g_norm * size + size**2)
    spread0 = np.array(
        [np.linalg.norm(x0[obj == o] - c0[o], axis=1).max() for o in range(model.object_count)]
    )
    vmax0 = np.array([np.linalg.norm(v0[obj == o], axis=1).max() for o in range(model.object_count)])
    # Nothing can get farther from where its object started than free flight
    # from the start takes it, plus its size: the ground only stops things.
    bound = spread0 + 10.0 * size + vmax0 * T + 0.5 * g_norm * T * T

    failures: list[str] = []
    per_object_growth = np.full(model.object_count, -np.inf)
    models = ("rigid", "linear", "quadratic")
    betas = model.object_beta.numpy()

    def label(o: int) -> str:
        kind = models[int(model.host_object_model[o])]
        return f"object {o} ({kind}" + (f", beta {betas[o]:.2g})" if kind != "rigid" else ")")

    worst = {"energy": -math.inf, "pen": 0.0, "reach": 0.0, "drift": math.nan, "far": math.nan}
    drift_start: dict = {}

    failed_kinds: set = set()

    def fail(text: str, kind: str | None = None) -> None:
        # One message per object and kind of failure, the first.
        if kind is not None:
            if kind in failed_kinds:
                return
            failed_kinds.add(kind)
        if len(failures) < 6 and text not in failures:
            failures.append(text)

    def visit(step, x, v):
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(v))):
            fail(f"non-finite state at substep {step}", "nan")
            return
        growth = (energy(x, v) - e0 - elastic0) / scale
        worst["energy"] = max(worst["energy"], float(growth.max()))
        per_object_growth[:] = np.maximum(per_object_growth, growth)
        reach = np.linalg.norm(x - c0[obj], axis=1) / bound[obj]
        worst["reach"] = max(worst["reach"], float(reach.max()))
        if reach.max() > 1.0:
            o = int(obj[np.argmax(reach)])
            fail(f"{label(o)}: a vertex left its bound at substep {step}", f"bound{o}")
        if ground is not None:
            pen = float(np.max(ground - x[:, 2]))
            worst["pen"] = max(worst["pen"], pen)
            if pen > 0.0:
                fail(f"a vertex {pen:.3g} m below the ground at substep {step}", "ground")
        if setup.drift_after is not None and step >= setup.drift_after:
            if "x" not in drift_start:
                drift_start["x"] = x
            d = np.linalg.norm(x - drift_start["x"], axis=1) / size[obj]
            if math.isnan(worst["drift"]) or d.max() > worst["drift"]:
                worst["drift"] = float(d.max())
                worst["drift_object"] = int(obj[np.argmax(d)])

    _run(model, setup, x0, v0, visit)
    for o in np.flatnonzero(per_object_growth > ENERGY_TOL):
        fail(f"{label(int(o))}: energy grew by {per_object_growth[o]:.3g} of its scale")
    if not math.isnan(worst["drift"]) and worst["drift"] > DRIFT_TOL:
        fail(f"{label(worst['drift_object'])}: resting drift {worst['drift']:.3g} L")

    if setup.far_reference is not None:
        near = setup.far_reference.finalize(device="cpu", precision="float64")
        far_x, near_x = [], []
        _run(model, setup, x0, v0, lambda s, x, v: far_x.append(x))
        _run(near, setup, near.initial_positions, near.initial_velocities, lambda s, x, v: near_x.append(x))
        diff = 0.0
        for xf, xn in zip(far_x, near_x, strict=True):
            cf, cn = _centres(model, m, mass, xf), _centres(model, m, mass, xn)
            for o in range(model.object_count):
                # The shape only: the best rotation of one onto the other first
                # (float32 rounding turns a spinning object a little differently).
                pf, pn = (xf - cf[obj])[obj == o], (xn - cn[obj])[obj == o]
                u, _, vt = np.linalg.svd((m[obj == o, None] * pn).T @ pf)
                rot = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
                d = np.linalg.norm(pf @ rot.T - pn, axis=1) / size[o]
                diff = max(diff, float(d.max()))
        worst["far"] = diff
        if diff > FAR_SHAPE_TOL:
            fail(f"shape differs from float64 at the origin by {diff:.3g} L")

    return Result(
        case=case,
        failures=failures,
        energy_growth=worst["energy"],
        penetration=worst["pen"],
        reach=worst["reach"],
        drift=worst["drift"],
        far_shape=worst["far"],
        seconds=time.perf_counter() - t0,
    )


def format_table(results: list[Result], paper: list[Result] | None = None) -> str:
    """Markdown table of the results.

    ``paper``: the same cases run with fit = "mueller2005", shown as two more columns.
    """
    extra = " | mueller2005: passes | mueller2005: max energy growth" if paper else ""
    lines = [
        "| case | what | passes | max energy growth | max penetration [m] | reach | drift / L "
        f"| far shape / L{extra} | known issue / failure |",
        "|---|---|---|---:|---:|---:|---:|---:|" + ("---|---:|" if paper else "") + "---|",
    ]

    def g(x):
        return "-" if math.isnan(x) else f"{x:.2g}"

    def yes(r):
        return "yes" if r.passed else "**no**"

    for k, r in enumerate(results):
        why = "; ".join(r.failures)
        if r.case.known_issue:
            why = f"known issue: {r.case.known_issue}" + (f" ({why})" if why else " (passes now)")
        cols = ""
        if paper:
            p = paper[k]
            cols = f" | {yes(p)} | {g(p.energy_growth)}"
            paper_why = "; ".join(p.failures)
            if r.case.paper_issue:
                paper_why = "known issue" + (f" ({paper_why})" if paper_why else " (passes now)")
            if paper_why:
                why = "; ".join(filter(None, [why, f"mueller2005: {paper_why}"]))
        lines.append(
            f"| {r.case.name} | {r.case.what} | {yes(r)} | {g(r.energy_growth)} "
            f"| {g(r.penetration)} | {g(r.reach)} | {g(r.drift)} | {g(r.far_shape)}{cols} | {why} |"
        )
    return "\n".join(lines)


TABLE_BEGIN = "<!-- extremes table: written by python -m tools.extremes -->"
TABLE_END = "<!-- end of extremes table -->"


def write_markdown(path: Path, table: str) -> None:
    """Puts ``table`` between the table markers of ``path`` (a new file: a title, the table)."""
    block = f"{TABLE_BEGIN}\n{table}\n{TABLE_END}"
    text = path.read_text() if path.exists() else ""
    if TABLE_BEGIN in text and TABLE_END in text:
        head, rest = text.split(TABLE_BEGIN, 1)
        text = head + block + rest.split(TABLE_END, 1)[1]
    else:
        text = f"# Stability at the extremes\n\n{block}\n"
    path.write_text(text)


def main(argv: list[str] | None = None) -> int:
    """Runs every case and prints the table (optionally also into a Markdown file)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--markdown",
        metavar="FILE",
        help="also write the table into this Markdown file (between its table markers, text kept)",
    )
    p.add_argument("--only", default=None, help="run only cases whose name contains this")
    p.add_argument(
        "--no-paper",
        action="store_true",
        help='skip the second run of every case with fit = "mueller2005"',
    )
    args = p.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    cases = [c for c in CASES if not args.only or args.only in c.name]
    fits = ["conservative"] + ([] if args.no_paper else ["mueller2005"])
    runs: dict[str, list[Result]] = {}
    for fit in fits:
        runs[fit] = []
        for case in cases:
            r = run_case(case, fit)
            runs[fit].append(r)
            status = "pass" if r.passed else "FAIL"
            print(
                f"  {case.name} [{fit}]: {status} energy {r.energy_growth:.3g} ({r.seconds:.1f} s)",
                file=sys.stderr,
            )
    table = format_table(runs["conservative"], runs.get("mueller2005"))
    print(table)
    if args.markdown:
        write_markdown(Path(args.markdown), table)
    return 0


if __name__ == "__main__":
    sys.exit(main())

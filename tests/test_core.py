"""Each stage of the substep against the NumPy float64 reference (tests/reference.py).

One mixed batch of thirteen objects exercises every branch of the step: the
three models, eight meshes (the package's primitives and a trimesh capsule),
sizes from 4 cm to 1.6 m across, masses from 1 g to 24 kg (mass, density and
relative vertex weights), poses with rotations, an object 48 m from the
origin, a per-axis scale, raw alpha, stiffness (one with k h² > 1), damping,
a squashed linear object (det A = 1.8e-3: the volume-preserving fit far
from the least-squares one), a
mirrored one (det A_pq < 0), quadratic bending, the paper's fit (mueller2005,
one squashed below det A = 0.01), pinned vertices as points and clamped, and ground
contacts that bounce, that do not (slower than the bounce speed), whose
friction stops the tangential motion or not. Positions are deformed
non-uniformly and velocities are random, so that no term of the update is zero.

Errors are normalised per object: positions by L + |c| (L the object's RMS
rest radius, c its centroid: float32 stores a position to eps |x|), A_pq by
M L², rotations and goal maps are dimensionless, velocities times h like
positions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import reference as ref
import trimesh

from shapematch_warp import Ground, Material
from shapematch_warp.meshes import make_primitive

EPS32 = float(np.finfo(np.float32).eps)  # 1.19e-7
EPS64 = float(np.finfo(np.float64).eps)  # 2.22e-16

# --- Tolerances of one substep (normalised as in the module docstring) ---
#
# Measured figures below are the largest over the batch and the polar methods
# (float64: with the reference's cube root computed as the kernels do, see
# the last note), on the working tree of this commit.
#
# Positions (centroid, goals, x after the step, and h v): float32 rounds each
# stored position to eps/2 |x| and each of the ~3 operations of the update
# once more; the centroid's sum of n <= 162 offsets x - r (relative to the
# object's first vertex) adds a random-walk error ~ sqrt(n) eps L. 16 eps
# covers both; measured 1.2 eps (float32, 1.5e-7) and 1.7 eps (float64).
# Dropping one vertex's share of the centroid (L/162) or a substep's gravity
# is 1e3x over it.
POSITION_TOL = {"float32": 16 * EPS32, "float64": 64 * EPS64}
# A_pq = Σ m (x - c) qᵀ, relative to M L²: n <= 162 products of size <= m L²,
# summed: ~ sqrt(n) eps = 13 eps. float32: 32 eps, measured 2 eps. float64:
# 256 eps, measured 27 eps (the capsule 48 m from the origin: its Ã_pq's
# centroid term, shift ⊗ Σ m q~, carries the rounding of the shift).
APQ_TOL = {"float32": 32 * EPS32, "float64": 256 * EPS64}
# Polar rotation R: the SVD of A_pq is accurate to a few eps divided by the
# relative gap (σ_i + σ_j) / σ_1, which is >= 0.1 for every object here.
# 64 eps; measured 2.8 eps (float32 svd64) and 7.2 eps (float32 "svd"), both
# on the mirrored object, 8 eps (float64).
ROTATION_TOL = {"float32": 64 * EPS32, "float64": 64 * EPS64}
# Goal map T of rigid and linear objects: R, or the volume-preserving map
# nearest A = A_pq A_qq⁻¹ with cond(A_qq) <= 11 here: ~cond eps on top of R's
# error. 64 eps; measured 7.2 eps (float32), 5.5 eps (float64) with the cube-root
# normalisation used before kernels/volume.py, not re-measured since (the
# bound holds).
TRANSFORM_TOL = {"float32": 64 * EPS32, "float64": 64 * EPS64}
# Goal map Ã = Ã_pq Ã_qq⁺ of quadratic objects: the 9x9 rest moment has
# cond(Ã_qq) up to 4.3e3 here (the torus, scaled 1 : 1.5 : 0.8), and its
# inverse is stored in the run's precision, so Ã is good to ~cond eps (5e-4
# in float32, 1e-12 in float64) in its worst direction, where the goals are
# insensitive to it. Measured 1.6e-6 (float32) and 3.9e-14 (float64). float32:
# 5e-5, a tenth of the cond bound; float64: the cond bound.
QUAD_TRANSFORM_TOL = {"float32": 5.0e-5, "float64": 1.0e-12}
# Note (from the cube-root normalisation used before): a float32-rounded
# exponent in cbrt(det) (``scalar(1.0 / 3.0)`` in a Warp kernel is a float32
# literal) gave float64 errors of 2e-10 (linear T),
# 1.4e-9 (quadratic T), 1.3e-10 (goals), 5e-11 (x), 7e-8 (trajectory): it fails
# all the float64 bounds here (wp.cbrt is used since).

# The iterative polar decomposition (Müller et al. 2016) converges linearly,
# about 3x per iteration near a rotation, and stops once its update is below
# 1e-9 rad: after WARM_STEPS repeats of the same substep from the same state
# (WARM_STEPS x 4 iterations, each warm-started from the last), R is converged
# to its floor on every non-inverted object. Measured floors: 3.9e-7 (float32),
# 6.3e-9 (float64, the 1e-9 stop threshold times the slowest object's rate).
# Mirrored objects (det A_pq < 0) converge much more slowly (1.2 -> 2e-5 in 240
# iterations): for them only det R = +1 is checked. The goals and positions
# get the rotation's tolerance on top of POSITION_TOL.
WARM_STEPS = 30
ITERATIVE_ROTATION_TOL = {"float32": 4.0e-6, "float64": 1.0e-7}

# --- Tolerances of a 100-substep trajectory, relative to L + |c| ---
#
# float32: each substep rounds positions by ~eps |x|, and the deformable
# objects and the ground contacts (bounce or not, friction stop or not, both
# decided on rounded velocities) amplify earlier errors; measured 2.5e-5.
# 1e-4: 0.01 % of the object's size and distance after 100 substeps.
# float64: measured 6.3e-14; 1e-11 = cond(Ã_qq) eps x 10 substeps' growth.
TRAJECTORY_TOL = {"float32": 1.0e-4, "float64": 1.0e-11}
TRAJECTORY_STEPS = 100

DT = 1.0 / 60.0
TRAJECTORY_DT = 1.0 / 120.0
GROUND = Ground(height=0.0, restitution=0.5, friction=0.4)

CASES = [
    ("float32", "svd64"),
    ("float32", "svd"),
    ("float32", "iterative"),
    ("float64", "svd64"),
    ("float64", "svd"),
    ("float64", "iterative"),
]
# Centroid and A_pq come before the polar decomposition: one polar per precision.
PRE_POLAR_CASES = [c for c in CASES if c[1] == "svd64"]
# The iterative method is not compared over a trajectory: with 4 iterations
# per substep it lags a turning object by ~3^-4 of its per-step rotation
# (2e-4 rad at 2 rad/s, 120 Hz), which a trajectory accumulates far above any
# useful bound; the per-step agreement is tested above at convergence.
TRAJECTORY_CASES = [c for c in CASES if c[1] != "iterative"]

# Meshes live at module level: the builder caches rest shapes by array identity.
ICO2 = make_primitive("icosphere", radius=0.3, subdivisions=2)
BOX = make_primitive("box", extents=[0.6, 0.4, 0.2], subdivisions=[3, 2, 1])
CAPSULE = make_primitive("capsule", radius=0.15, height=0.5, segments=12, cap_rings=3, height_segments=2)
TORUS = make_primitive("torus", major_radius=0.4, minor_radius=0.12, major_segments=16, minor_segments=8)
UV_SPHERE = make_primitive("uv_sphere", radius=0.02, segments=10, rings=6)
CYLINDER = make_primitive("cylinder", radius=0.2, height=0.7, segments=10, height_segments=3)
TM_CAPSULE = trimesh.creation.capsule(height=0.4, radius=0.1, count=[8, 8])
TM_CAPSULE_V = np.asarray(TM_CAPSULE.vertices)
TM_CAPSULE_F = np.asarray(TM_CAPSULE.faces)
ICO1 = make_primitive("icosphere", radius=0.25, subdivisions=1)
UV_WEIGHTS = np.random.default_rng(1).uniform(0.5, 2.0, UV_SPHERE.n_vertices)

SQUASHED, MIRRORED = 4, 5  # objects of the batch below
PAPER_SQUASHED = 10  # the mueller2005 copy of SQUASHED: det A < 0.01, its goal is R
# The squashed object's fit has det A below this: far from volume-preserving.
CRUSHED_DET = 5.0e-3
BENT = (2, 3, 7, 9)


def mixed_batch(low_object_height: float = 0.5) -> list[ref.ObjectSpec]:
    """Eight objects, one of each kind of difficulty (see the module docstring)."""
    S = ref.ObjectSpec
    return [
        S(
            ICO2.vertices,
            ICO2.faces,
            Material("linear", stiffness=400.0, beta=0.35, damping=0.5),
            mass=2.0,
            position=(0.5, -1.0, 1.2),
            rotation=(0.2, -0.1, 0.4, 0.9),
            velocity=(0.3, 0.0, -1.0),
            angular_velocity=(1.0, 2.0, -0.5),
        ),
        S(
            BOX.vertices,
            BOX.faces,
            Material("rigid", stiffness=900.0),
            density=500.0,
            position=(-1.0, 0.5, 0.12),
            rotation=ref.axis_angle((1, 1, 0), 0.3),
            velocity=(1.0, 0.5, -2.0),
        ),
        S(
            CAPSULE.vertices,
            CAPSULE.faces,
            Material("quadratic", stiffness=900.0, beta=0.7),
            mass=0.3,
            position=(40.0, -25.0, 12.0),
            rotation=(0.0, 0.7, 0.0, 0.7),
            velocity=(0.0, 0.0, 0.5),
            angular_velocity=(0.0, 0.0, 3.0),
        ),
        S(
            TORUS.vertices,
            TORUS.faces,
            Material("quadratic", alpha=0.4, beta=0.3),
            mass=1.0,
            scale=(1.0, 1.5, 0.8),
            position=(2.0, 2.0, 1.0),
        ),
        S(
            UV_SPHERE.vertices,
            UV_SPHERE.faces,
            Material("linear", stiffness=5000.0, beta=0.8),
            mass=0.01,
            vertex_weights=UV_WEIGHTS,
            position=(-2.0, 1.0, low_object_height),
            rotation=ref.axis_angle((0, 0, 1), 2.0),
        ),
        S(
            CYLINDER.vertices,
            CYLINDER.faces,
            Material("linear", stiffness=300.0, beta=1.0, damping=2.0),
            mass=5.0,
            position=(0.0, 3.0, 2.0),
            pinned=[41, 31, 34, 37],
            pin="point",
        ),
        S(
            TM_CAPSULE_V,
            TM_CAPSULE_F,
            Material("rigid", alpha=0.7),
            mass=1e-3,
            position=(-3.0, -3.0, 0.3),
            pinned=[5, 9],
            pin="point",
        ),
        S(
            ICO1.vertices,
            ICO1.faces,
            Material("quadratic", stiffness=600.0, beta=1.0),
            mass=0.7,
            position=(3.0, -1.0, 0.15),
            rotation=ref.axis_angle((0.3, 1.0, 0.2), 2.5),
            velocity=(0.8, 0.0, 0.0),
        ),
        # The paper's fit (mueller2005) beside the conservative one: linear, quadratic
        # (bent, far from the origin), and a squashed linear object below det A = 0.01.
        S(
            ICO2.vertices,
            ICO2.faces,
            Material("linear", stiffness=400.0, beta=0.6, damping=0.5, fit="mueller2005"),
            mass=1.5,
            position=(-0.5, 1.5, 1.0),
            rotation=(0.1, 0.3, -0.2, 0.9),
            angular_velocity=(0.5, -1.0, 2.0),
        ),
        S(
            CAPSULE.vertices,
            CAPSULE.faces,
            Material("quadratic", stiffness=900.0, beta=0.7, fit="mueller2005"),
            mass=0.4,
            position=(-30.0, 20.0, 8.0),
            rotation=(0.0, 0.7, 0.0, 0.7),
            angular_velocity=(0.0, 2.0, 1.0),
        ),
        S(
            UV_SPHERE.vertices,
            UV_SPHERE.faces,
            Material("linear", stiffness=5000.0, beta=0.8, fit="mueller2005"),
            mass=0.01,
            position=(-2.5, -1.0, 1.0),
        ),
        # Clamped pins (the default): a linear box held by one end face, and a quadratic
        # capsule by one cap vertex (a pivot).
        S(
            BOX.vertices,
            BOX.faces,
            Material("linear", stiffness=700.0, beta=0.5, damping=1.0),
            mass=2.0,
            position=(1.5, 2.5, 1.5),
            rotation=ref.axis_angle((0, 1, 1), 0.4),
            pinned=np.flatnonzero(BOX.vertices[:, 0] < -0.299),
        ),
        S(
            CAPSULE.vertices,
            CAPSULE.faces,
            Material("quadratic", stiffness=500.0, beta=0.6),
            mass=0.5,
            position=(-1.5, -2.5, 1.5),
            pinned=[0],
            velocity=(0.0, 1.0, 0.0),
        ),
    ]


def deformed_state(r: ref.RefModel, amplitude: float, rng: np.random.Generator, *, extreme: bool = True):
    """Initial state with each object's offsets mapped by I + U(-a, a), bent and jittered.

    With ``extreme``, object SQUASHED is flattened to 0.2 % (det A = 1.8e-3 <
    CRUSHED_DET) and object MIRRORED reflected (det A_pq < 0). Velocities get
    N(0, 0.3 m/s) noise.
    """
    x0, v0 = r.initial_state()
    x, v = x0.copy(), v0.copy()
    for k, o in enumerate(r.objects):
        sl = r.slice(k)
        c = o.m @ x0[sl] / o.mass
        d = x0[sl] - c
        f = np.eye(3) + rng.uniform(-amplitude, amplitude, (3, 3))
        if extreme and k == MIRRORED:
            f = np.diag([-1.0, 1.0, 1.0]) @ f
        dn = d @ f.T
        if k in BENT:
            dn[:, 2] += 3 * amplitude * dn[:, 0] ** 2 / o.size
        dn += rng.normal(0.0, 0.15 * amplitude * o.size, d.shape)
        if extreme and k in (SQUASHED, PAPER_SQUASHED):
            dn[:, 2] *= 0.002
        x[sl] = c + dn
        v[sl] = v0[sl] + rng.normal(0.0, 0.3, d.shape)
    return x, v


def conditioning(r: ref.RefModel) -> np.ndarray:
    """Per object: cond(A_qq) with the fit weights over cond(A_qq) with the masses (>= 1).

    Clamped pins weigh up to PIN_DOMINANCE x more than their group's free
    vertices, so their rest moments are that much worse conditioned, and every
    rounding error of the fit grows by it; 1 for objects without clamped pins.
    """
    out = []
    for o in r.objects:
        plain = np.einsum("i,ij,ik->jk", o.m, o.q, o.q)
        out.append(max(1.0, np.linalg.cond(o.aqq) / np.linalg.cond(plain)))
    return np.array(out)


def object_scales(r: ref.RefModel, centroids: np.ndarray):
    """Per object: L + |c| [m] (position scale), W L² [kg m²] (A_pq scale; W the fit weights' sum),
    each times the object's :func:`conditioning`."""
    cond = conditioning(r)
    pos = np.array([o.size + np.linalg.norm(c) for o, c in zip(r.objects, centroids, strict=True)])
    apq = np.array([o.w.sum() * o.size**2 for o in r.objects])
    return pos * cond, apq * cond


def per_vertex(r: ref.RefModel, per_object: np.ndarray) -> np.ndarray:
    """Repeats a per-object value for each of the object's vertices, [V]."""
    return np.repeat(per_object, np.diff(r.start))


def assert_close(name: str, actual, expected, scale, tol: float, rows=None):
    """Asserts |actual - expected| <= tol * scale row by row (rows: objects or vertices; default all)."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert np.all(np.isfinite(actual)), f"{name}: non-finite entries (unwritten diagnostics?)"
    err = np.abs(actual - expected).reshape(len(actual), -1).max(axis=1) / np.asarray(scale)
    rows = np.arange(len(err)) if rows is None else np.asarray(rows)
    worst = rows[int(np.argmax(err[rows]))]
    assert err[worst] <= tol, f"{name}: error {err[worst]:.3g} > {tol:.3g} (row {worst})"


class StepCase:
    """One substep of the mixed batch by the library and by the reference."""

    def __init__(self, scene, precision: str, polar: str, diag: dict, result: ref.StepResult, x, v, state):
        self.scene, self.precision, self.polar = scene, precision, polar
        self.diag, self.ref, self.x, self.v, self.state = diag, result, x, v, state
        self.pos_scale, self.apq_scale = object_scales(scene.ref, result.centroid)
        self.vertex_scale = per_vertex(scene.ref, self.pos_scale)
        inverted = np.array([np.linalg.det(a[:, :3]) < 0 for a in result.apq])
        # Objects compared: all, except mirrored ones for the slowly converging iterative method.
        self.objects = np.flatnonzero(~inverted) if polar == "iterative" else np.arange(len(inverted))
        self.vertices = np.concatenate([np.arange(*scene.ref.start[k : k + 2]) for k in self.objects])

    def pos_tol(self) -> float:
        """Position tolerance, plus the rotation's where its error moves the goals."""
        extra = ITERATIVE_ROTATION_TOL[self.precision] if self.polar == "iterative" else 0.0
        return POSITION_TOL[self.precision] + extra


@pytest.fixture(scope="module", params=CASES, ids=[f"{p}-{m}" for p, m in CASES])
def step_case(request, make_module_scene) -> StepCase:
    precision, polar = request.param
    scene = make_module_scene(mixed_batch(), ground=GROUND, precision=precision)
    x, v = deformed_state(scene.ref, 0.15, np.random.default_rng(7))
    state = scene.model.state()
    solver = scene.solver(DT, polar=polar, diagnostics=True)
    repeats = WARM_STEPS if polar == "iterative" else 1
    for _ in range(repeats):
        xs, vs = scene.set_state(state, x, v)
        diag = scene.step_diagnostics(solver, state)
    return StepCase(scene, precision, polar, diag, ref.step(scene.ref, xs, vs, DT), xs, vs, state)


def test_batch_covers_every_branch():
    """The reference step of the batch hits every branch the tests rely on."""
    r = ref.ref_model(mixed_batch(), ground=(GROUND.height, GROUND.restitution, GROUND.friction))
    x, v = deformed_state(r, 0.15, np.random.default_rng(7))
    res = ref.step(r, x, v, DT)
    free = ~np.concatenate([o.pinned for o in r.objects])
    # Classify the ground contacts by the update before the ground response.
    pre = ref.step(ref.RefModel(r.objects, r.gravity, None), x, v, DT)
    vz = pre.v[:, 2]
    hits = free & (pre.x[:, 2] < GROUND.height) & (vz < 0)
    # A vertex bounces only where its object's rigid motion is faster than the bounce speed.
    b0 = r.bounce_speed(DT)
    bs = np.concatenate([
        ref.vertex_bounce_speeds(o, x[r.slice(k)], v[r.slice(k)], math.exp(-o.damping * DT), b0)
        for k, o in enumerate(r.objects)
    ])  # fmt: skip
    moving = np.isfinite(bs)
    assert not moving.all(), "every vertex's rigid motion is fast: none kept from bouncing"
    bounce = hits & moving & (-vz > b0)
    still = hits & ~moving & (-vz > b0)
    # Coulomb in position form: the push-out depth d is a normal velocity
    # change d / h, which stops tangential speeds up to friction x d / h.
    depth = GROUND.height - pre.x[:, 2]
    stopped = hits & (GROUND.friction * depth / DT >= np.hypot(pre.v[:, 0], pre.v[:, 1]))
    assert bounce.sum() >= 2, "no bounce"
    assert still.sum() >= 1, "no contact of a still object faster than the bounce speed"
    assert np.all(res.v[still, 2] >= 0.0) and np.all(res.v[still, 2] <= 1e-12), "a still object bounced"
    assert (hits & ~bounce).sum() >= 2, "no contact slower than the bounce speed"
    assert stopped.sum() >= 1, "friction never stops a vertex"
    assert (hits & ~stopped).sum() >= 1, "friction always stops"
    assert np.any(free & (pre.x[:, 2] < GROUND.height) & (vz >= 0)), "no vertex below moving out"
    dets = [np.linalg.det(res.apq[k][:, :3] @ o.aqq_inv) for k, o in enumerate(r.objects)]
    assert 0 < dets[SQUASHED] < CRUSHED_DET and dets[MIRRORED] < 0
    assert 0 < dets[PAPER_SQUASHED] < ref.MUELLER_DET_MIN
    assert all(d > 0.5 for k, d in enumerate(dets) if k not in (SQUASHED, MIRRORED, PAPER_SQUASHED))
    # Both fits, every model of each; the squashed paper fit's goal map is R.
    fits = {(o.fit, o.model) for o in r.objects}
    assert {("mueller2005", ref.LINEAR), ("mueller2005", ref.QUADRATIC)} <= fits
    assert {("conservative", ref.LINEAR), ("conservative", ref.QUADRATIC)} <= fits
    np.testing.assert_allclose(res.transform[PAPER_SQUASHED][:, :3], res.rotation[PAPER_SQUASHED], atol=1e-12)
    assert {o.model for o in r.objects} == {ref.RIGID, ref.LINEAR, ref.QUADRATIC}
    clamped = np.flatnonzero(BOX.vertices[:, 0] < -0.299)
    assert sum(o.pinned.sum() for o in r.objects) == 6 + len(clamped) + 1
    # Two objects' pins are clamped (their fit weights are not their masses), two are points.
    assert sum(not np.array_equal(o.w, o.m) for o in r.objects) == 2
    # Quadratic objects are really bent: their quadratic goal block is not negligible.
    for k in BENT:
        assert np.abs(res.transform[k][:, 3:]).max() > 0.05


def test_rest_data_matches_reference(make_scene):
    """Rest offsets, masses, sizes and the initial state (public API), float64."""
    scene = make_scene(mixed_batch(), ground=GROUND, precision="float64")
    m = scene.model
    start = m.host_object_vertex_start
    np.testing.assert_array_equal(start, scene.ref.start)
    for k, o in enumerate(scene.ref.objects):
        q, masses = scene.builder.object_rest_shape(k)
        np.testing.assert_allclose(q, o.q, rtol=0, atol=1e-14 * o.size)
        np.testing.assert_allclose(masses, o.m, rtol=1e-13)
        assert m.object_mass.numpy()[k] == pytest.approx(o.mass, rel=1e-13)
    x0, v0 = scene.ref.initial_state()
    state = m.state()
    x, v = scene.get_state(state)
    np.testing.assert_allclose(x, x0, rtol=0, atol=1e-13)
    np.testing.assert_allclose(v, v0, rtol=0, atol=1e-13)
    q = scene.rotations(state).numpy()
    np.testing.assert_allclose(1.0 / scene.quad_inv_size(), [o.size for o in scene.ref.objects], rtol=1e-13)
    for k, spec in enumerate(scene.specs):
        np.testing.assert_allclose(ref.quat_to_matrix(q[k]), ref.rotation_matrix(spec.rotation), atol=1e-12)


@pytest.mark.parametrize("step_case", PRE_POLAR_CASES, indirect=True, ids=[p for p, _ in PRE_POLAR_CASES])
def test_centroid(step_case):
    c = step_case
    assert_close(
        "centroid", c.diag["centroid"], c.ref.centroid, c.pos_scale, POSITION_TOL[c.precision], c.objects
    )


@pytest.mark.parametrize("step_case", PRE_POLAR_CASES, indirect=True, ids=[p for p, _ in PRE_POLAR_CASES])
def test_apq(step_case):
    """A_pq (rigid, linear: zero beyond the 3x3 block) and Ã_pq (quadratic)."""
    c = step_case
    assert_close("apq", c.diag["apq"], c.ref.apq, c.apq_scale, APQ_TOL[c.precision], c.objects)


def test_rotation(step_case):
    c = step_case
    tol = ITERATIVE_ROTATION_TOL if c.polar == "iterative" else ROTATION_TOL
    assert_close(
        "rotation",
        c.diag["rotation"],
        c.ref.rotation,
        np.ones(len(c.ref.rotation)),
        tol[c.precision],
        c.objects,
    )
    # Every rotation is proper, the mirrored object's included.
    rot = c.diag["rotation"]
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=16 * ROTATION_TOL[c.precision])
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5)
    if c.polar == "iterative":
        # The warm start the iterative method keeps is the rotation it returned.
        q = c.scene.rotations(c.state).numpy().astype(np.float64)
        warm = np.stack([ref.quat_to_matrix(qk) for qk in q])
        np.testing.assert_allclose(warm, rot, atol=16 * ROTATION_TOL[c.precision])


def test_transform(step_case):
    """Goal maps: R (rigid), β A + (1-β) R (linear), β Ã + (1-β) [R 0 0] (quadratic)."""
    c = step_case
    models = [o.model for o in c.scene.ref.objects]
    rot_tol = ITERATIVE_ROTATION_TOL[c.precision] if c.polar == "iterative" else 0.0
    for kind, tol in (
        (ref.RIGID, TRANSFORM_TOL),
        (ref.LINEAR, TRANSFORM_TOL),
        (ref.QUADRATIC, QUAD_TRANSFORM_TOL),
    ):
        rows = [k for k in c.objects if models[k] == kind]
        assert rows, kind
        assert_close(
            f"{kind} transform",
            c.diag["transform"],
            c.ref.transform,
            conditioning(c.scene.ref),
            tol[c.precision] + rot_tol,
            rows,
        )


def test_goals(step_case):
    c = step_case
    assert_close("goal", c.diag["goal"], c.ref.goal, c.vertex_scale, c.pos_tol(), c.vertices)


def test_integrated_step(step_case):
    """Positions and velocities after the substep: update, ground response, pins."""
    c = step_case
    x, v = c.scene.get_state(c.state)
    assert_close("x", x, c.ref.x, c.vertex_scale, c.pos_tol(), c.vertices)
    assert_close("h v", DT * v, DT * c.ref.v, c.vertex_scale, c.pos_tol(), c.vertices)
    # Vertices on the ground are exactly on it, pinned ones exactly where they were with v = 0.
    pinned = np.concatenate([o.pinned for o in c.scene.ref.objects])
    on_ground = ~pinned & (c.ref.x[:, 2] == GROUND.height)
    np.testing.assert_array_equal(x[on_ground, 2], GROUND.height)
    np.testing.assert_array_equal(x[pinned], c.x[pinned])
    np.testing.assert_array_equal(v[pinned], 0.0)


@pytest.mark.parametrize(("precision", "polar"), TRAJECTORY_CASES)
def test_trajectory(make_scene, precision, polar):
    """100 substeps by ``advance`` (graph replay) against the reference."""
    # The small sphere starts high: its contacts at 2 cm would make float32
    # rounding decide bounces (see TRAJECTORY_TOL); the others still land.
    scene = make_scene(mixed_batch(low_object_height=5.0), ground=GROUND, precision=precision)
    x, v = deformed_state(scene.ref, 0.05, np.random.default_rng(3), extreme=False)
    state = scene.model.state()
    x, v = scene.set_state(state, x, v)
    solver = scene.solver(TRAJECTORY_DT, polar=polar, diagnostics=True)
    solver.advance(state, TRAJECTORY_STEPS)
    xr, vr = ref.trajectory(scene.ref, x, v, TRAJECTORY_DT, TRAJECTORY_STEPS)
    xw, vw = scene.get_state(state)
    centroids = np.stack([o.m @ xr[scene.ref.slice(k)] / o.mass for k, o in enumerate(scene.ref.objects)])
    scale = per_vertex(scene.ref, object_scales(scene.ref, centroids)[0])
    # The trajectory is not trivial: every free vertex moves, and some land.
    free = ~np.concatenate([o.pinned for o in scene.ref.objects])
    assert np.abs(xr - x).max(axis=1)[free].min() > 0.01 and np.any(xr[:, 2] == GROUND.height)
    tol = TRAJECTORY_TOL[precision]
    assert_close("x", xw, xr, scale, tol)
    assert_close("h v", TRAJECTORY_DT * vw, TRAJECTORY_DT * vr, scale, tol)
    assert math.isfinite(float(np.abs(xw).max()))

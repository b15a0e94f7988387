"""Physical and numerical invariants of the solver, independent of the reference's details.

Rigid motions are matched exactly, rest stays at rest, momentum is conserved
without external forces, the batch size and the thread count do not change
an object's result, alpha = 1 snaps to the goals, nothing sinks into the
ground, masses are lumped as specified, pinned vertices stay put, degenerate
and inverted shapes give proper rotations, and runs are deterministic.
"""

from __future__ import annotations

import numpy as np
import pytest
import reference as ref

from shapematch_warp import Ground, Material, ModelBuilder, Solver
from shapematch_warp.kernels import shape_match
from shapematch_warp.meshes import make_primitive

EPS32 = float(np.finfo(np.float32).eps)
EPS64 = float(np.finfo(np.float64).eps)
NO_GRAVITY = (0.0, 0.0, 0.0)
DT = 1.0 / 60.0
POLARS = ("svd64", "svd", "iterative")
PRECISIONS = ("float32", "float64")

# A rigidly moved rest shape: the goals are the positions up to the rounding
# of the stored positions (eps/2 |x|) and of the fit (a few eps L), relative
# to L + |c|. Same bound as a stage of tests/test_core.py (POSITION_TOL):
# measured <= 1.6 eps (float32) and 6 eps (float64), over all three polar
# methods, planar shapes and the 8 corners of a box included.
RIGID_GOAL_TOL = {"float32": 16 * EPS32, "float64": 64 * EPS64}

# Rest without gravity, 1000 substeps of 1/60 s (16.7 s), max vertex
# displacement / L. The floor is the float32 storage of x and v: the float64
# reference on this test's objects, with x and v rounded to float32 after
# every substep, drifts 1.1e-6 to 9.6e-6. 1e-4 leaves 10x for float32
# arithmetic inside the substep. With float32 arithmetic (Solver's
# accumulate64=False) the library drifted 1.5e-3 to 3.5e-3: at rest the
# rounding of its sums is the same every substep, a steady push on the free
# modes (translation, rotation) that nothing pulls back. The default float64
# arithmetic on float32 storage removes it. float64: measured 1.4e-9 on the
# rigid sphere, whose default stiffness (1e4 1/s²) gives alpha = 1 at this
# step: each substep's rounding of the goal goes straight into the velocity
# (5.8e-11 at alpha = 0.11); 1e-8.
REST_STEPS = 1000
REST_DRIFT_TOL = {"float32": 1.0e-4, "float64": 1.0e-8}
# The same run, its deformation only: the largest offset from the best rigid
# placement of the rest shape, / L. The goals pull the shape back, so only
# rounding noise remains. Measured 1.7e-5 (float32, 140 eps) and 4e-14
# (float64, 180 eps).
REST_SHAPE_TOL = {"float32": 1.0e-4, "float64": 1.0e-12}

# Momentum without gravity, ground or damping, 200 substeps. Linear momentum
# relative to M max|v0|; angular momentum (about the origin) relative to
# M max|v0| (L + max|x|). float32: each substep rounds every velocity (eps |v|)
# and the centroid's sum of n offsets (~sqrt(n) eps L) once; over 200
# substeps that random-walks to ~sqrt(200) x 16 eps = 3e-5; measured 1.1e-5
# (P), 9.5e-6 (L). float64: the same random walk at eps = 1.1e-16 gives
# ~2e-13; measured 1.8e-12 (object 1, whose centroid offsets c - x are
# rounded at eps |c| every substep); 1e-11.
MOMENTUM_STEPS = 200
MOMENTUM_TOL = {"float32": 1.0e-4, "float64": 1.0e-11}

# alpha = 1: x_new = x + h ((c - x) + T q) / h rounds h (1/h) and three sums:
# a few eps of L + |c|. Measured <= 1 eps.
SNAP_TOL = {"float32": 8 * EPS32, "float64": 8 * EPS64}

# Meshes at module level: the builder caches rest shapes by array identity.
ICO = make_primitive("icosphere", radius=0.3, subdivisions=2)
ICO1 = make_primitive("icosphere", radius=0.2, subdivisions=1)
BOX = make_primitive("box", extents=[0.6, 0.4, 0.2], subdivisions=[3, 2, 1])
CAPSULE = make_primitive("capsule", radius=0.15, height=0.5, segments=12, cap_rings=3, height_segments=2)
TORUS = make_primitive("torus", major_radius=0.4, minor_radius=0.12, major_segments=16, minor_segments=8)
CYLINDER = make_primitive("cylinder", radius=0.2, height=0.7, segments=10, height_segments=3)


def _plane(n: int = 5, extent: float = 0.8):
    """A flat square grid in the xy-plane (open mesh): A_qq has rank 2, Ã_qq rank 5."""
    u = np.linspace(-0.5 * extent, 0.5 * extent, n)
    xx, yy = np.meshgrid(u, 0.7 * u, indexing="ij")
    vertices = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(n * n)])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])]).astype(np.int32)
    return vertices, faces


PLANE_V, PLANE_F = _plane()
# The 8 corners of a box as a point set: Ã_qq has rank 7 (x², y², z² are constant).
CORNERS = np.array([[sx * 0.3, sy * 0.2, sz * 0.1] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])

MODELS = ("rigid", "linear", "quadratic")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random proper rotation."""
    q = rng.normal(size=4)
    return ref.quat_to_matrix(q)


def rigid_offsets(scene, x: np.ndarray, k: int) -> float:
    """Largest distance [m] of object k's vertices from the best rigid placement of its rest shape."""
    o = scene.ref.objects[k]
    xk = x[scene.ref.slice(k)]
    c, _, rot, _ = ref.goal_map(o, xk)
    return float(np.abs(xk - (o.q @ rot.T + c)).max())


# ---------------------------------------------------------------------------
# Rigid motion and rest


@pytest.mark.parametrize("polar", POLARS)
@pytest.mark.parametrize("precision", PRECISIONS)
def test_rigid_motion_goals_equal_positions(make_scene, precision, polar):
    """A rotated and translated rest shape is its own goal, for each model and shape."""
    rng = np.random.default_rng(11)
    shapes = [(ICO.vertices, ICO.faces), (BOX.vertices, BOX.faces), (PLANE_V, PLANE_F), (CORNERS, None)]
    specs = [
        ref.ObjectSpec(
            v, f, Material(model, beta=0.7), position=rng.uniform(-5, 5, 3), rotation=random_rotation(rng)
        )
        for model in MODELS
        for v, f in shapes
    ]
    scene = make_scene(specs, gravity=NO_GRAVITY, precision=precision)
    state = scene.model.state()
    x, _ = scene.get_state(state)
    solver = scene.solver(DT, polar=polar, diagnostics=True)
    diag = scene.step_diagnostics(solver, state)
    xn, vn = scene.get_state(state)
    tol = RIGID_GOAL_TOL[precision]
    for k, o in enumerate(scene.ref.objects):
        sl = scene.ref.slice(k)
        scale = o.size + np.linalg.norm(diag["centroid"][k])
        what = f"object {k} ({o.model}, shape {k % len(shapes)})"
        assert np.abs(diag["goal"][sl] - x[sl]).max() <= tol * scale, what
        assert np.abs(xn[sl] - x[sl]).max() <= tol * scale, what
        assert np.abs(vn[sl]).max() * DT <= tol * scale, what
        np.testing.assert_allclose(diag["rotation"][k], ref.rotation_matrix(specs[k].rotation), atol=tol * 8)


@pytest.mark.parametrize("precision", PRECISIONS)
def test_uniform_scale_is_normalised_away(make_scene, precision):
    """An isotropic rest shape (A_qq ∝ I) scaled by s has A0 = s R; its nearest det-1 fit is R.

    This isolates the volume constraint of the linear and quadratic fits:
    any β gives T = R, for scales that grow and shrink volume. (For an
    anisotropic shape the fit nearest s R in the rest metric is not R, and
    beyond s ≈ 1.9 squashing one axis is nearer than shrinking all three:
    tests/test_volume.py checks those against the reference.)
    """
    rng = np.random.default_rng(12)
    cases = []
    for model, beta in (("linear", 1.0), ("linear", 0.4), ("quadratic", 1.0), ("quadratic", 0.6)):
        # An icosphere's vertex masses keep its symmetry, so A_qq ∝ I (a
        # triangulated cube's diagonals break the cube's symmetry).
        for mesh, s in ((ICO, 1.6), (ICO1, 0.6)):
            spec = ref.ObjectSpec(mesh.vertices, mesh.faces, Material(model, beta=beta))
            spec.position, spec.rotation = rng.uniform(-3, 3, 3), random_rotation(rng)
            cases.append((spec, s))
    specs = [c for c, _ in cases]
    scene = make_scene(specs, gravity=NO_GRAVITY, precision=precision)
    x, v = scene.ref.initial_state()
    for k, (_, s) in enumerate(cases):
        sl = scene.ref.slice(k)
        o = scene.ref.objects[k]
        c = o.m @ x[sl] / o.mass
        x[sl] = c + s * (x[sl] - c)
    state = scene.model.state()
    x, _ = scene.set_state(state, x, v)
    solver = scene.solver(DT, diagnostics=True)
    diag = scene.step_diagnostics(solver, state)
    tol = RIGID_GOAL_TOL[precision]
    for k, (spec, s) in enumerate(cases):
        sl = scene.ref.slice(k)
        o = scene.ref.objects[k]
        c = diag["centroid"][k]
        expected = o.q @ ref.rotation_matrix(spec.rotation).T + c
        scale = s * o.size + np.linalg.norm(c)
        err = np.abs(diag["goal"][sl] - expected).max() / scale
        assert err <= tol, f"object {k} ({o.model}, β {o.beta}, scale {s}): goal error {err:.3g} > {tol:.3g}"


@pytest.fixture(scope="module", params=PRECISIONS)
def rest_run(request, make_module_scene):
    """1000 substeps without gravity from a posed rest shape, each model: (scene, x0, x)."""
    rng = np.random.default_rng(5)
    # β < 1: at β = 1 every volume-preserving linear (and quadratic) deformation
    # is its own goal, a neutral mode that nothing pulls back to the rest shape.
    specs = [
        ref.ObjectSpec(ICO.vertices, ICO.faces, Material("rigid"), position=(1.5, -1.0, 0.5)),
        ref.ObjectSpec(BOX.vertices, BOX.faces, Material("linear", beta=0.6), position=(-3.0, 2.0, 1.0)),
        ref.ObjectSpec(
            CAPSULE.vertices, CAPSULE.faces, Material("quadratic", beta=0.6), position=(0.5, 3.0, -2.0)
        ),
        ref.ObjectSpec(TORUS.vertices, TORUS.faces, Material("quadratic", beta=0.8, stiffness=1000.0)),
    ]
    for s in specs:
        s.rotation = random_rotation(rng)
    scene = make_module_scene(specs, gravity=NO_GRAVITY, precision=request.param)
    state = scene.model.state()
    x0, _ = scene.get_state(state)
    solver = scene.solver(DT, diagnostics=True)
    solver.advance(state, REST_STEPS)
    x, _ = scene.get_state(state)
    return scene, x0, x


def test_rest_stays_undeformed(rest_run):
    """After 1000 substeps at rest the shape is still its rest shape, rigidly placed."""
    scene, _, x = rest_run
    resid = [rigid_offsets(scene, x, k) / o.size for k, o in enumerate(scene.ref.objects)]
    tol = REST_SHAPE_TOL[scene.precision]
    assert max(resid) <= tol, "offset from the rigid fit / L per object: " + ", ".join(
        f"{r:.2g}" for r in resid
    )


def test_rest_stays_at_rest(rest_run):
    """Without gravity a posed rest shape stays where it is for 1000 substeps, each model."""
    scene, x0, x = rest_run
    drift = [
        np.abs(x[scene.ref.slice(k)] - x0[scene.ref.slice(k)]).max() / o.size
        for k, o in enumerate(scene.ref.objects)
    ]
    tol = REST_DRIFT_TOL[scene.precision]
    assert max(drift) <= tol, "drift / L per object: " + ", ".join(f"{d:.2g}" for d in drift)


def _momenta(scene, x, v):
    out = []
    for k, o in enumerate(scene.ref.objects):
        sl = scene.ref.slice(k)
        out.append((o.m @ v[sl], o.m @ np.cross(x[sl], v[sl])))
    return out


@pytest.mark.parametrize("precision", PRECISIONS)
def test_momentum_conserved(make_scene, precision):
    """Linear and angular momentum of spinning, translating, deformed rigid and linear objects.

    Σ m (g - x) = 0 and Σ m (x - c) × (g - x) = 0 hold for rigid goals R q + c
    (Σ m (R q)(x - c)ᵀ = R S Rᵀ is symmetric) and for linear ones (A A_pqᵀ is
    symmetric), so the update conserves both exactly in exact arithmetic. The
    quadratic model does not: Σ m q~ ≠ 0, so its goals' centroid is not c.
    """
    specs = [
        ref.ObjectSpec(
            BOX.vertices,
            BOX.faces,
            Material("rigid", stiffness=900.0),
            mass=3.0,
            position=(1.0, -2.0, 1.0),
            rotation=ref.axis_angle((1, 2, 3), 1.0),
            velocity=(1.0, -0.5, 0.3),
            angular_velocity=(2.0, -1.0, 3.0),
        ),
        ref.ObjectSpec(
            ICO.vertices,
            ICO.faces,
            Material("rigid", alpha=0.6),
            mass=0.5,
            position=(-3.0, 1.0, 2.0),
            velocity=(-0.2, 0.4, 0.1),
            angular_velocity=(-4.0, 0.5, 1.0),
        ),
        ref.ObjectSpec(
            CAPSULE.vertices,
            CAPSULE.faces,
            Material("linear", stiffness=600.0, beta=0.6),
            mass=1.5,
            position=(0.0, 4.0, 0.0),
            velocity=(0.3, 0.3, -0.6),
            angular_velocity=(1.0, 1.0, 5.0),
        ),
        # A bystander, so that the kernel variant is the one of the other tests here.
        ref.ObjectSpec(TORUS.vertices, TORUS.faces, Material("quadratic"), position=(5.0, 5.0, 5.0)),
    ]
    scene = make_scene(specs, gravity=NO_GRAVITY, precision=precision)
    rng = np.random.default_rng(5)
    x0, v0 = scene.ref.initial_state()
    for k, o in enumerate(scene.ref.objects):
        sl = scene.ref.slice(k)
        c = o.m @ x0[sl] / o.mass
        f = np.eye(3) + rng.uniform(-0.1, 0.1, (3, 3))
        x0[sl] = c + (x0[sl] - c) @ f.T + rng.normal(0.0, 0.01 * o.size, (sl.stop - sl.start, 3))
    state = scene.model.state()
    x0, v0 = scene.set_state(state, x0, v0)
    solver = scene.solver(DT, diagnostics=True)
    solver.advance(state, MOMENTUM_STEPS)
    x, v = scene.get_state(state)
    before, after = _momenta(scene, x0, v0), _momenta(scene, x, v)
    tol = MOMENTUM_TOL[precision]
    for k, o in enumerate(scene.ref.objects[:3]):
        sl = scene.ref.slice(k)
        p_scale = o.mass * np.abs(v0[sl]).max()
        l_scale = p_scale * (o.size + np.abs(x[sl]).max())
        assert np.abs(after[k][0] - before[k][0]).max() <= tol * p_scale, f"linear momentum, object {k}"
        assert np.abs(after[k][1] - before[k][1]).max() <= tol * l_scale, f"angular momentum, object {k}"
        # The run is not trivial: the object turned and moved.
        assert np.abs(x[sl] - x0[sl]).max() > o.size


# ---------------------------------------------------------------------------
# Batch size, threads, determinism


def _unit_specs():
    """Four different objects, every model, deformed by their initial spin in a few substeps."""
    return [
        ref.ObjectSpec(
            BOX.vertices,
            BOX.faces,
            Material("rigid", stiffness=900.0),
            mass=2.0,
            rotation=ref.axis_angle((1, 0, 1), 0.4),
            velocity=(1.0, 0.0, 0.5),
            angular_velocity=(0.0, 3.0, 1.0),
        ),
        ref.ObjectSpec(
            ICO1.vertices,
            ICO1.faces,
            Material("linear", stiffness=300.0, beta=0.6, damping=0.3),
            position=(1.0, 2.0, 3.0),
            angular_velocity=(5.0, 0.0, -2.0),
        ),
        ref.ObjectSpec(
            CAPSULE.vertices,
            CAPSULE.faces,
            Material("quadratic", stiffness=500.0, beta=0.7),
            position=(-2.0, 0.5, 1.0),
            velocity=(0.0, -1.0, 2.0),
            angular_velocity=(1.0, 4.0, 0.0),
        ),
        ref.ObjectSpec(
            CYLINDER.vertices,
            CYLINDER.faces,
            Material("linear", alpha=0.5, beta=0.3),
            position=(3.0, -1.0, 0.0),
            angular_velocity=(0.0, 0.0, 6.0),
        ),
    ]


def _run(scene, steps: int, **solver_kwargs):
    state = scene.model.state()
    solver = scene.solver(DT, diagnostics=True, **solver_kwargs)
    solver.advance(state, steps)
    x, v = scene.get_state(state)
    return x, v, scene.diagnostics(solver)


@pytest.mark.parametrize("precision", PRECISIONS)
def test_batch_of_one_and_of_1000_agree(make_scene, precision):
    """1000 objects (250 copies of 4) give each copy exactly the result of the 4 alone.

    The CPU solver shards the batch over threads (contiguous object ranges),
    so this also compares 1 and 2 threads: each object is one thread's
    sequential work, so the results must be bitwise equal.
    """
    unit = _unit_specs()
    copies = 250
    single = make_scene(unit, precision=precision)
    batch = make_scene(unit * copies, precision=precision)
    steps = 10
    runs = {
        ("single", 1): _run(single, steps, threads=1),
        ("single", 2): _run(single, steps, threads=2),
        ("batch", 1): _run(batch, steps, threads=1),
        ("batch", 2): _run(batch, steps, threads=2),
    }
    x1, v1, d1 = runs[("single", 1)]
    n = len(x1)
    assert np.abs(x1 - single.ref.initial_state()[0]).max() > 0.1  # they moved
    for (kind, threads), (x, v, d) in runs.items():
        reps = copies if kind == "batch" else 1
        what = f"{kind}, {threads} thread(s)"
        np.testing.assert_array_equal(x.reshape(reps, n, 3), np.broadcast_to(x1, (reps, n, 3)), err_msg=what)
        np.testing.assert_array_equal(v.reshape(reps, n, 3), np.broadcast_to(v1, (reps, n, 3)), err_msg=what)
        for key in ("centroid", "rotation", "transform"):
            got = d[key].reshape(reps, len(unit), -1)
            np.testing.assert_array_equal(
                got, np.broadcast_to(d1[key].reshape(1, len(unit), -1), got.shape), err_msg=what
            )


def test_deterministic(make_scene):
    """The same run twice, by graph replay and by single steps, is bitwise identical."""
    scene = make_scene(_unit_specs() * 8)
    xa, va, _ = _run(scene, 30)
    xb, vb, _ = _run(scene, 30)
    np.testing.assert_array_equal(xa, xb)
    np.testing.assert_array_equal(va, vb)
    state = scene.model.state()
    solver = scene.solver(DT, diagnostics=True)
    for _ in range(30):
        solver.step(state)
    xc, vc = scene.get_state(state)
    np.testing.assert_array_equal(xa, xc)
    np.testing.assert_array_equal(va, vc)


# ---------------------------------------------------------------------------
# alpha = 1


@pytest.mark.parametrize("precision", PRECISIONS)
def test_alpha_one_snaps_to_goal(make_scene, precision):
    """With alpha = 1 (raw, or k h² >= 1), zero velocity and no gravity, one substep lands on the goals."""
    materials = [Material(m, alpha=1.0, beta=0.6) for m in MODELS] + [
        Material(m, stiffness=1.0e9, beta=0.6) for m in MODELS
    ]
    meshes = [ICO1, BOX, CAPSULE]
    rng = np.random.default_rng(3)
    specs = [
        ref.ObjectSpec(
            meshes[k % 3].vertices,
            meshes[k % 3].faces,
            mat,
            position=rng.uniform(-3, 3, 3),
            rotation=random_rotation(rng),
        )
        for k, mat in enumerate(materials)
    ]
    scene = make_scene(specs, gravity=NO_GRAVITY, precision=precision)
    x, _ = scene.ref.initial_state()
    for k, o in enumerate(scene.ref.objects):
        sl = scene.ref.slice(k)
        f = np.eye(3) + rng.uniform(-0.2, 0.2, (3, 3))
        c = o.m @ x[sl] / o.mass
        x[sl] = c + (x[sl] - c) @ f.T + rng.normal(0.0, 0.03 * o.size, (sl.stop - sl.start, 3))
    state = scene.model.state()
    x, v = scene.set_state(state, x, np.zeros_like(x))
    solver = scene.solver(DT, diagnostics=True)
    diag = scene.step_diagnostics(solver, state)
    xn, vn = scene.get_state(state)
    expected = ref.step(scene.ref, x, v, DT).goal
    tol = SNAP_TOL[precision]
    for k, o in enumerate(scene.ref.objects):
        sl = scene.ref.slice(k)
        scale = o.size + np.linalg.norm(diag["centroid"][k])
        assert np.abs(xn[sl] - diag["goal"][sl]).max() <= tol * scale, f"object {k}"
        assert np.abs(DT * vn[sl] - (diag["goal"][sl] - x[sl])).max() <= tol * scale, f"object {k}"
        # ... and those goals are the reference's (see tests/test_core.py for the tolerance).
        assert np.abs(diag["goal"][sl] - expected[sl]).max() <= 1e-4 * scale, f"object {k}"


# ---------------------------------------------------------------------------
# Ground


@pytest.mark.parametrize("restitution", [0.5, 0.0])
@pytest.mark.parametrize("substeps", [1, 4, 16])
def test_drop_never_below_ground(make_scene, substeps, restitution):
    """A 2 m drop of spinning, sliding objects at 60 fps for 2 s: no vertex ever below the plane."""
    height = 0.5  # a plane that is not z = 0, so that a solver ignoring the height fails
    rng = np.random.default_rng(8)
    shapes = [ICO, BOX, CAPSULE, TORUS, CYLINDER, ICO1]
    specs = []
    for k, (model, mesh) in enumerate(zip(MODELS * 2, shapes, strict=True)):
        specs.append(
            ref.ObjectSpec(
                mesh.vertices,
                mesh.faces,
                Material(model, stiffness=[200.0, 2000.0][k % 2], beta=0.6),
                mass=1.0 + k,
                position=(1.5 * k, 0.0, height + 2.0 + 0.5),
                rotation=random_rotation(rng),
                velocity=(rng.uniform(-2, 2), rng.uniform(-2, 2), 0.0),
                angular_velocity=rng.uniform(-6, 6, 3),
            )
        )
    scene = make_scene(specs, ground=Ground(height, restitution, 0.5))
    state = scene.model.state()
    solver = scene.solver(DT / substeps)
    low = np.float32(height)
    lowest = np.full(len(specs), np.inf)  # per object, over the whole run
    start = scene.ref.start
    for frame in range(120):
        solver.advance(state, substeps)
        z = state.positions()[:, 2]
        assert np.all(np.isfinite(z))
        assert z.min() >= low, f"frame {frame}: a vertex at z = {z.min()!r} below the ground at {height}"
        lowest = np.minimum(lowest, np.minimum.reduceat(z, start[:-1]))
    # Every object landed on the plane: exactly in float64; in float32, whose
    # positions are offsets from a float64 origin near the object, rounded up
    # onto it by at most an ulp of the offset (offsets here are < 4 m: 4.8e-7 m).
    assert np.all(lowest >= low)
    np.testing.assert_allclose(lowest, low, rtol=0.0, atol=0.0 if scene.dtype == np.float64 else 4.8e-7)


# ---------------------------------------------------------------------------
# Masses


def _jittered_box():
    box = make_primitive("box", extents=[1.0, 0.6, 0.4], subdivisions=[3, 2, 2])
    rng = np.random.default_rng(2)
    return box.vertices + rng.uniform(-0.05, 0.05, box.vertices.shape), box.faces


def test_area_lumped_masses_hand_computed():
    """Two unequal triangles: m_i = M (Σ area / 3) / total area, by hand."""
    # Triangles (0, 1, 2) of area 1 and (1, 3, 2) of area 3 [m²].
    vertices = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [2.0, 3.0, 0.0]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    b = ModelBuilder()
    b.add_object(vertices, faces, Material("rigid"), mass=6.0)
    q, m = b.object_rest_shape(0)
    # Per vertex area shares: 1/3, 1/3 + 1, 1/3 + 1, 1 of the total 4 m².
    np.testing.assert_allclose(m, 6.0 * np.array([1 / 3, 4 / 3, 4 / 3, 1]) / 4.0, rtol=1e-14)
    np.testing.assert_allclose(m @ q, 0.0, atol=1e-14)
    np.testing.assert_allclose(q, vertices - m @ vertices / 6.0, atol=1e-14)


def test_area_lumped_masses_unequal_triangles():
    """A jittered, subdivided box: masses sum to M and match the formula vertex by vertex."""
    vertices, faces = _jittered_box()
    areas = ref.triangle_areas(vertices, faces)
    assert areas.max() > 1.5 * areas.min()
    b = ModelBuilder()
    b.add_object(vertices, faces, Material("linear"), mass=7.5)
    b.add_object(vertices, faces, Material("linear"), mass=2.0, scale=(2.0, 1.0, 0.5))
    _, m = b.object_rest_shape(0)
    assert m.sum() == pytest.approx(7.5, rel=1e-14)
    np.testing.assert_allclose(m, ref.lumped_masses(vertices, faces, 7.5), rtol=1e-12)
    _, m2 = b.object_rest_shape(1)
    scaled = vertices * np.array([2.0, 1.0, 0.5])
    np.testing.assert_allclose(m2, ref.lumped_masses(scaled, faces, 2.0), rtol=1e-12)
    model = b.finalize(device="cpu", precision="float64")
    np.testing.assert_allclose(model.object_mass.numpy(), [7.5, 2.0], rtol=1e-14)


def test_point_set_and_vertex_weights_masses():
    b = ModelBuilder()
    b.add_object(CORNERS, None, Material("quadratic"), mass=4.0)
    weights = np.arange(1.0, 9.0)
    b.add_object(CORNERS, None, Material("linear"), mass=3.0, vertex_weights=weights)
    np.testing.assert_allclose(b.object_rest_shape(0)[1], 0.5, rtol=1e-14)
    np.testing.assert_allclose(b.object_rest_shape(1)[1], 3.0 * weights / weights.sum(), rtol=1e-14)


def test_density_times_volume():
    """density x enclosed volume of a closed mesh, at its scale."""
    box = make_primitive("box", extents=[2.0, 0.5, 0.3], subdivisions=[4, 2, 1])
    b = ModelBuilder()
    b.add_object(box.vertices, box.faces, Material("rigid"), density=1000.0)
    b.add_object(box.vertices, box.faces, Material("rigid"), density=1000.0, scale=2.0)
    b.add_object(box.vertices, box.faces, Material("rigid"), density=250.0, scale=(1.0, 2.0, 3.0))
    expected = [1000.0 * 0.3, 1000.0 * 0.3 * 8, 250.0 * 0.3 * 6]
    for k, mass in enumerate(expected):
        assert b.object_rest_shape(k)[1].sum() == pytest.approx(mass, rel=1e-12)
    model = b.finalize(device="cpu", precision="float64")
    np.testing.assert_allclose(model.object_mass.numpy(), expected, rtol=1e-12)


def test_density_needs_a_closed_outward_mesh():
    box = make_primitive("box", extents=[1.0, 1.0, 1.0], subdivisions=[1, 1, 1])
    b = ModelBuilder()
    with pytest.raises(ValueError):
        b.add_object(box.vertices, box.faces[:-1], Material("rigid"), density=1000.0)  # open
    with pytest.raises(ValueError):
        b.add_object(box.vertices, box.faces[:, ::-1], Material("rigid"), density=1000.0)  # inside out
    with pytest.raises(ValueError):
        b.add_object(CORNERS, None, Material("rigid"), density=1000.0)  # no surface
    with pytest.raises(ValueError):
        b.add_object(box.vertices, box.faces, Material("rigid"), density=1000.0, mass=1.0)  # both


# ---------------------------------------------------------------------------
# Pins


PIN_STEPS = 100
# The centroid of the state before each substep, relative to L + |c|: as
# POSITION_TOL in tests/test_core.py. Leaving the pinned vertices out would
# move it by ~0.1 L here.
PIN_CENTROID_TOL = {"float32": 16 * EPS32, "float64": 64 * EPS64}


@pytest.mark.parametrize("pin", ["point", "clamp"])
@pytest.mark.parametrize("precision", PRECISIONS)
def test_pinned_vertices(make_scene, precision, pin):
    """Pinned vertices never move, and weigh in the centroid as the reference says (against it).

    ``point``: with their mass; ``clamp``: their mass times the group's pin weight.
    """
    top = np.flatnonzero(CYLINDER.vertices[:, 2] > 0.3)  # the top ring and pole
    specs = [
        # A hanging linear cylinder, a rigid pendulum pinned at one vertex,
        # a quadratic capsule pinned at both ends.
        ref.ObjectSpec(
            CYLINDER.vertices,
            CYLINDER.faces,
            Material("linear", stiffness=300.0, beta=0.8),
            mass=4.0,
            position=(0.0, 0.0, 2.0),
            pinned=top,
            pin=pin,
        ),
        ref.ObjectSpec(
            BOX.vertices,
            BOX.faces,
            Material("rigid", stiffness=900.0),
            position=(2.0, 0.0, 1.0),
            rotation=ref.axis_angle((0, 1, 0), 0.5),
            pinned=[0],
            pin=pin,
            angular_velocity=(0.0, 0.0, 2.0),
        ),
        ref.ObjectSpec(
            CAPSULE.vertices,
            CAPSULE.faces,
            Material("quadratic", stiffness=500.0, beta=0.7),
            position=(-2.0, 0.0, 1.0),
            rotation=ref.axis_angle((1, 0, 0), 1.2),
            pinned=[0, CAPSULE.n_vertices - 1],
            pin=pin,
            velocity=(0.0, 1.0, 0.0),
        ),
    ]
    scene = make_scene(specs, ground=Ground(0.0, 0.3, 0.5), precision=precision)
    state = scene.model.state()
    x0, _ = scene.get_state(state)
    pinned = np.concatenate([o.pinned for o in scene.ref.objects])
    solver = scene.solver(DT, diagnostics=True)
    tol = PIN_CENTROID_TOL[precision]
    for _ in range(PIN_STEPS):
        x_before, v_before = scene.get_state(state)
        diag = scene.step_diagnostics(solver, state)
        r = ref.step(scene.ref, x_before, v_before, DT)
        x, v = scene.get_state(state)
        np.testing.assert_array_equal(x[pinned], x0[pinned])
        np.testing.assert_array_equal(v[pinned], 0.0)
        # The centroid counts the pinned masses (the reference does), clamped ones weighted.
        for k, o in enumerate(scene.ref.objects):
            scale = o.size + np.linalg.norm(r.centroid[k])
            assert np.abs(diag["centroid"][k] - r.centroid[k]).max() <= tol * scale, f"object {k}"
    # The free vertices did move (they swing under gravity).
    assert np.abs(x[~pinned] - x0[~pinned]).max() > 0.1


# ---------------------------------------------------------------------------
# Degenerate and inverted shapes


@pytest.mark.parametrize("polar", POLARS)
@pytest.mark.parametrize("precision", PRECISIONS)
def test_inverted_flat_and_corner_shapes(make_scene, precision, polar):
    """Mirrored positions, a planar rest shape and box corners: finite, det R = +1, and they recover.

    The materials are damped, so that the inverted volumetric shapes settle
    on their proper goals instead of swinging through them for ever.
    """
    mirror = np.diag([-1.0, 1.0, 1.0])
    DAMPING = 3.0  # [1/s]
    cases = []  # (spec, map applied to the rest offsets at the start or None)
    for model in MODELS:
        cases += [
            (
                ref.ObjectSpec(
                    BOX.vertices, BOX.faces, Material(model, stiffness=400.0, beta=0.6, damping=DAMPING)
                ),
                mirror,
            ),
            (
                ref.ObjectSpec(
                    ICO1.vertices, ICO1.faces, Material(model, stiffness=400.0, beta=0.6, damping=DAMPING)
                ),
                -np.eye(3),
            ),
            (
                ref.ObjectSpec(PLANE_V, PLANE_F, Material(model, stiffness=400.0, beta=0.6, damping=DAMPING)),
                mirror,
            ),
            (
                ref.ObjectSpec(PLANE_V, PLANE_F, Material(model, stiffness=400.0, beta=0.6, damping=DAMPING)),
                None,
            ),
            (
                ref.ObjectSpec(CORNERS, None, Material(model, stiffness=400.0, beta=0.6, damping=DAMPING)),
                mirror,
            ),
            (
                ref.ObjectSpec(CORNERS, None, Material(model, stiffness=400.0, beta=0.6, damping=DAMPING)),
                None,
            ),
        ]
    rng = np.random.default_rng(4)
    specs = [s for s, _ in cases]
    for k, s in enumerate(specs):
        s.position = (2.0 * (k % 6), 2.0 * (k // 6), 0.0)
        s.rotation = random_rotation(rng)
    scene = make_scene(specs, gravity=NO_GRAVITY, precision=precision)
    x, v = scene.ref.initial_state()
    for k, (_, f) in enumerate(cases):
        sl = scene.ref.slice(k)
        o = scene.ref.objects[k]
        c = o.m @ x[sl] / o.mass
        if f is not None:
            rot = ref.rotation_matrix(specs[k].rotation)
            x[sl] = c + (x[sl] - c) @ (rot @ f @ rot.T).T
        x[sl] += rng.normal(0.0, 0.02 * o.size, (sl.stop - sl.start, 3))
        v[sl] = rng.normal(0.0, 0.1, (sl.stop - sl.start, 3))
    state = scene.model.state()
    scene.set_state(state, x, v)
    solver = scene.solver(DT, polar=polar, diagnostics=True)
    for step in range(60):
        diag = scene.step_diagnostics(solver, state)
        for key, val in diag.items():
            assert np.all(np.isfinite(val)), f"step {step}: non-finite {key}"
        rot = diag["rotation"]
        np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5, err_msg=f"step {step}")
        np.testing.assert_allclose(
            rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5
        )
    x, v = scene.get_state(state)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(v))
    # The volumetric shapes are no longer inverted: their A_pq has det > 0 again.
    for k in range(len(cases)):
        o = scene.ref.objects[k]
        if specs[k].vertices is BOX.vertices or specs[k].vertices is ICO1.vertices:
            _, apq, _, _ = ref.goal_map(o, x[scene.ref.slice(k)])
            assert np.linalg.det(apq[:, :3]) > 0, f"object {k} ({o.model}) still inverted"


def test_float32_positions_are_offsets_from_a_moving_float64_origin():
    """float32 storage keeps x relative to State.origin, which follows a flying object.

    A sphere 10 km out thrown at 50 m/s for 2 s without gravity: the stored
    offsets stay within a few object sizes (REBASE_DISTANCE RMS radii), the
    origin moves along, and the world positions match a float64 run to float32
    resolution of the offsets, not of the 10 km coordinates (ulp 1e-3 m).
    """
    mesh = make_primitive("icosphere", radius=0.5, subdivisions=2)
    runs = {}
    for precision in ("float32", "float64"):
        b = ModelBuilder(gravity=NO_GRAVITY)
        b.add_object(mesh.vertices, mesh.faces, Material("linear", stiffness=2e3, beta=0.5),
                     position=(7071.0, 7071.0, 3.0), velocity=(50.0, 0.0, 0.0),
                     angular_velocity=(0.0, 0.0, 2.0))  # fmt: skip
        model = b.finalize("cpu", precision)
        state = model.state()
        assert model.local_frames == (precision == "float32")
        # Offsets < 1 m: float32 rounds them by half an ulp, < 6e-8 m (the world coordinates: 5e-4 m).
        np.testing.assert_allclose(state.positions(), model.initial_positions, rtol=0, atol=6e-8)
        origin0 = state.origin.numpy().copy()
        Solver(model, 1.0 / 480, threads=1).advance(state, 960)
        runs[precision] = state.positions()
        if precision == "float32":
            moved = state.origin.numpy()[0] - origin0[0]
            assert moved[0] > 90.0, moved  # the origin followed the object (100 m)
            radius = np.linalg.norm(mesh.vertices, axis=1).max()
            assert np.abs(state.x.numpy()).max() < (shape_match.REBASE_DISTANCE + 2) * radius
        else:
            assert not state.origin.numpy().any()
    err = np.abs(runs["float32"] - runs["float64"]).max()
    # 2 s of float32 offsets (ulp 6e-8 m at 0.5 m) against ulp 1e-3 m of world coordinates.
    assert err < 1e-4, err


@pytest.mark.parametrize("precision", PRECISIONS)
def test_non_finite_positions_still_show_with_reassociated_sums(precision):
    """The step kernel with reassociated sums (``Solver(reassociate=True)``) keeps NaN and inf visible.

    One vertex of the first object is set to NaN, one of the second to inf;
    after a substep (ground and gravity on, so the bounce path is compiled
    in) each of those objects has non-finite positions, which is what
    ``run_scene``'s divergence check reads, and the third object is untouched
    by them.
    """
    mesh = make_primitive("icosphere", radius=0.5, subdivisions=1)
    b = ModelBuilder()
    b.set_ground(0.0, 0.4, 0.5)
    for k in range(3):
        b.add_object(mesh.vertices, mesh.faces, Material("linear", stiffness=1e4, beta=0.5),
                     position=(2.0 * k, 0.0, 1.0))  # fmt: skip
    model = b.finalize("cpu", precision)
    state = model.state()
    x = state.x.numpy()
    starts = model.host_object_vertex_start
    x[starts[0] + 3] = np.nan
    x[starts[1] + 5, 2] = np.inf
    state.x.assign(x)
    solver = Solver(model, DT / 8, polar="iterative", polar_iterations=2, threads=1, reassociate=True)
    assert solver.features.reassociate
    solver.advance(state, 1)
    finite = np.isfinite(state.positions()).all(axis=1)
    assert not finite[starts[0] : starts[1]].all()
    assert not finite[starts[1] : starts[2]].all()
    assert finite[starts[2] : starts[3]].all()

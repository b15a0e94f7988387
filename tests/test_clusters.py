"""Overlapping clusters and plasticity (Müller 2005 §4.4, §4.5), batched."""

import itertools

import numpy as np
import pytest
import reference as ref
import warp as wp

from shapematch_warp import Material, ModelBuilder, Solver
from shapematch_warp.builder import Clusters, Plasticity
from shapematch_warp.meshes import make_primitive

wp.config.log_level = wp.LOG_WARNING

H = 1.0 / 480.0
# float32 positions of O(1 m) objects carry ~1e-7 relative error per
# operation; a goal sums ~100 terms and a mean of up to 8 groups.
GOAL_TOL = 2e-5  # [m]
# Rest drift after 500 substeps of an unforced rest shape, float32 storage:
# the floor is the float32 rounding of x and v every substep (see
# test_invariants.REST_DRIFT_TOL). Measured up to 4.3e-5 m on a sphere of
# radius 0.5 m cut into 64 groups of 9 to 40 vertices (cell = 0.3 m),
# 1.2e-5 linear, 2e-6 with 2 groups; 1e-4 of the size catches any bias
# (the quadratic fit of small groups, unregularised, drifted 12 m).
REST_DRIFT_TOL = 1e-4


def bar():
    return make_primitive("box", extents=[2.0, 0.2, 0.2], subdivisions=[20, 2, 2])


def sphere():
    return make_primitive("icosphere", subdivisions=2, radius=0.5)


def _groups(mesh, clusters):
    b = ModelBuilder()
    b.add_object(mesh.vertices, mesh.faces, clusters=clusters)
    return b.object_groups(0)


@pytest.mark.parametrize(
    "clusters",
    [Clusters(count=(4, 1, 1)), Clusters(count=(2, 2, 2)), Clusters(cell=0.25), Clusters(count=(8, 3, 3))],
    ids=["4x1x1", "2x2x2", "cell0.25", "8x3x3"],
)
def test_cluster_layout_covers_every_vertex_with_solid_groups(clusters):
    mesh = bar()
    groups = _groups(mesh, clusters)
    count = np.zeros(len(mesh.vertices), int)
    for g in groups:
        count[g] += 1
        assert len(g) >= 4
        q = mesh.vertices[g] - mesh.vertices[g].mean(axis=0)
        lam = np.linalg.eigvalsh(q.T @ q)
        assert lam[0] > 1e-6 * lam[-1], "a flat group was kept"
    assert count.min() >= 1
    assert count.max() >= 2, "regions do not overlap"


def test_bar_layout_has_one_group_per_cell_and_neighbours_share_vertices():
    groups = _groups(bar(), Clusters(count=(4, 1, 1)))
    assert len(groups) == 4
    for a, b in itertools.pairwise(groups):
        assert len(np.intersect1d(a, b)) > 0


def test_thin_regions_are_merged_not_dropped():
    # 8 x 3 x 3 cells on a 0.2 m thick bar: cells are 7 cm thick, most
    # regions hold one vertex layer or none; all vertices stay covered.
    mesh = bar()
    groups = _groups(mesh, Clusters(count=(8, 3, 3)))
    assert 1 < len(groups) < 8 * 3 * 3
    assert np.unique(np.concatenate(groups)).size == len(mesh.vertices)


def _run(builder_fn, steps, gravity=(0.0, 0.0, -9.81), precision="float32", diagnostics=False, substeps=1):
    b = ModelBuilder(gravity=gravity)
    builder_fn(b)
    model = b.finalize("cpu", precision)
    state = model.state()
    solver = Solver(model, H, diagnostics=diagnostics)
    for _ in range(steps):
        solver.step(state)
    return model, state, solver, b


def test_one_cluster_over_the_whole_object_equals_the_plain_object():
    mesh = sphere()

    def build(b):
        # Objects do not interact: all three start at the same place, so
        # that equal arithmetic gives bitwise equal positions.
        for clusters in [None, Clusters(count=(1, 1, 1)), Clusters(count=(2, 1, 1), overlap=1.0)]:
            b.add_object(
                mesh.vertices, mesh.faces, Material(model="quadratic", stiffness=5e3),
                position=(0.0, 0.0, 1.0), velocity=(1.0, 0.0, 2.0), angular_velocity=(0.0, 3.0, 1.0),
                clusters=clusters,
            )  # fmt: skip

    model, state, _, _b = _run(build, 50)
    assert model.group_count == 3  # both layouts collapse to one group
    x = state.positions().reshape(3, -1, 3)
    np.testing.assert_array_equal(x[1], x[0])
    np.testing.assert_array_equal(x[2], x[0])


def _reference_group_goals(x, rest, mass, members, model_name, beta):
    """Mean over groups of the NumPy float64 goal of each vertex (rigid and linear)."""
    goal_sum = np.zeros_like(x)
    count = np.zeros(len(x))
    for g in members:
        m = mass[g]
        c = (m[:, None] * x[g]).sum(0) / m.sum()
        q0 = (m[:, None] * rest[g]).sum(0) / m.sum()
        q = rest[g] - q0
        apq = ((x[g] - c) * m[:, None]).T @ q
        u, _, vt = np.linalg.svd(apq)
        r = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
        t = r
        if model_name == "linear":
            aqq = (q * m[:, None]).T @ q
            a = ref.nearest_volume_preserving(apq @ np.linalg.inv(aqq), aqq)
            t = beta * a + (1 - beta) * r
        goal_sum[g] += q @ t.T + c
        count[g] += 1
    with np.errstate(invalid="ignore"):  # vertices in none of the given groups
        return goal_sum / count[:, None]


@pytest.mark.parametrize("model_name", ["rigid", "linear"])
def test_shared_vertices_get_the_mean_of_their_groups_goals(model_name):
    mesh = bar()
    rng = np.random.default_rng(3)

    def build(b):
        b.add_object(
            mesh.vertices, mesh.faces, Material(model=model_name, stiffness=1e4, beta=0.6),
            position=(0.0, 0.0, 1.0), clusters=Clusters(count=(4, 2, 1)),
        )  # fmt: skip

    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    build(b)
    model = b.finalize("cpu", "float64")
    state = model.state()
    # Deform: bend the bar and add noise, so every group has its own fit.
    x0 = model.initial_positions.copy()
    x0[:, 2] += 0.1 * x0[:, 0] ** 2 + 0.01 * rng.standard_normal(len(x0))
    state.set_positions(x0)
    solver = Solver(model, H, diagnostics=True)
    solver.diagnostics.goal.fill_(float("inf"))
    solver.step(state)
    rest, mass = b.object_rest_shape(0)
    members = b.object_groups(0)
    assert len(members) > 2
    shared = np.flatnonzero(np.bincount(np.concatenate(members)) > 1)
    assert len(shared) > 10
    want = _reference_group_goals(x0, rest, mass, members, model_name, 0.6)
    got = solver.diagnostics.goal.numpy()
    np.testing.assert_allclose(got, want, atol=1e-9)
    # Not the goal of any single group: the mean really mixes them.
    single = _reference_group_goals(x0, rest, mass, members[:1], model_name, 0.6)
    assert np.abs(got[members[0]] - single[members[0]]).max() > 1e-4


@pytest.mark.parametrize("model_name", ["rigid", "linear", "quadratic"])
@pytest.mark.parametrize(
    "clusters", [Clusters(count=(2, 1, 1)), Clusters(count=(2, 2, 2)), Clusters(cell=0.3)], ids=str
)
def test_rest_shape_stays_at_rest_with_any_cluster_layout(model_name, clusters):
    mesh = sphere()

    def build(b):
        b.add_object(
            mesh.vertices, mesh.faces, Material(model=model_name, stiffness=2e4, beta=0.5),
            position=(1.0, -2.0, 3.0), rotation=(0.3, 0.2, 0.1, 0.9), clusters=clusters,
        )  # fmt: skip

    model, state, _, _ = _run(build, 500, gravity=(0.0, 0.0, 0.0))
    assert model.group_count > 1
    drift = np.abs(state.positions() - model.initial_positions).max()
    assert drift < REST_DRIFT_TOL * 1.0, drift


def _pinned_bar_deflection(counts, model_name="linear"):
    mesh = bar()
    pins = np.flatnonzero(mesh.vertices[:, 0] < -0.6)

    def build(b):
        for k, n in enumerate(counts):
            b.add_object(
                mesh.vertices, mesh.faces, Material(model=model_name, stiffness=5e4, beta=0.0, damping=5.0),
                position=(0.0, 0.5 * k, 2.0), pinned=pins,
                clusters=Clusters(count=(n, 1, 1)) if n > 1 else None,
            )  # fmt: skip

    model, state, _, _ = _run(build, 1200)
    z = state.positions()[:, 2]
    starts = model.host_object_vertex_start
    return [2.0 - 0.1 - z[starts[k] : starts[k + 1]].min() for k in range(len(counts))]


def test_bar_deflection_grows_with_cluster_count():
    deflection = _pinned_bar_deflection([1, 2, 3, 8])
    assert all(b > a * 1.1 for a, b in itertools.pairwise(deflection)), deflection


def _drop(plasticity, steps=1440, clusters=None, spread=1.0):
    mesh = sphere()

    def build(b):
        b.set_ground(0.0, 0.2, 0.8)
        for k, p in enumerate(plasticity):
            b.add_object(
                mesh.vertices, mesh.faces, Material(model="linear", stiffness=3e3, beta=0.5, damping=2.0),
                position=(1.5 * k * spread, 0.0, 1.0), velocity=(0.0, 0.0, -8.0),
                plasticity=p, clusters=clusters,
            )  # fmt: skip

    return _run(build, steps)


def _heights(model, state):
    z = state.positions()[:, 2]
    s = model.host_object_vertex_start
    return [z[s[k] : s[k + 1]].max() - z[s[k] : s[k + 1]].min() for k in range(model.object_count)]


@pytest.mark.parametrize("clusters", [None, Clusters(count=(2, 2, 1))], ids=["whole", "clusters"])
def test_plastic_dent_stays_after_unloading_and_is_bounded_by_max(clusters):
    max_strain = 0.3
    model, state, _solver, _ = _drop([None, Plasticity(0.02, 20.0, max_strain)], clusters=clusters)
    sp = state.group_plastic.numpy()
    g = model.host_object_group_start
    plastic_groups = sp[g[1] : g[2]]
    dev = np.linalg.norm(plastic_groups - np.eye(3), axis=(1, 2))
    assert dev.max() > 0.5 * max_strain, dev
    # Capped at max, then renormalised to det 1, which moves the norm by
    # O(max²) relative: measured 4e-5 at max = 0.3.
    assert dev.max() <= max_strain * (1 + 1e-3), dev
    np.testing.assert_allclose(np.linalg.det(plastic_groups), 1.0, atol=1e-5)
    # Unload: no gravity, no ground contact, 2 s more. The elastic sphere
    # springs back to its height; the plastic one keeps its dent.
    model.gravity = (0.0, 0.0, 0.0)
    state.set_positions(state.positions() + np.array([0.0, 0.0, 5.0]))
    solver2 = Solver(model, H)
    for _ in range(960):
        solver2.step(state)
    elastic, plastic = _heights(model, state)
    assert abs(elastic - 1.0) < 0.05, elastic
    assert plastic < 0.9, plastic


def test_without_yield_nothing_changes():
    # Both objects start at the same place (they do not interact), so the
    # elastic one and the never-yielding plastic one must agree bitwise.
    _model, state, _, _ = _drop([None, Plasticity(1e9, 20.0, 0.5)], steps=480, spread=0.0)
    np.testing.assert_array_equal(state.group_plastic.numpy(), np.broadcast_to(np.eye(3), (2, 3, 3)))
    x = state.positions().reshape(2, -1, 3)
    np.testing.assert_array_equal(x[1], x[0])

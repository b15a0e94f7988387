"""The native vertex loops (``kernels/lanes.py``) against Warp's own loops of the same kernel.

``Solver(lanes=True)`` (the CPU default) sums an object's vertices in 8
lanes and moves the ones away from the ground in a native loop;
``lanes=False`` runs the kernel's scalar Warp loops. Both compute the same
substep: only the order of the sums differs, so trajectories agree to a few
ulps of the sums, through drops, bounces and rest on the ground.
"""

from __future__ import annotations

import numpy as np
import pytest

from shapematch_warp import Clusters, Material, ModelBuilder, Solver
from shapematch_warp.kernels.shape_match import MASK_GROUPS, MASK_VISITS, uses_lanes
from shapematch_warp.meshes import make_primitive

DT = 1.0 / 240.0


def _batch(precision: str, ground: bool, models=("rigid", "linear", "quadratic"), clusters=None):
    # Objects of 4, 8, 12, 42 and 162 vertices (lane tails of 4, 0, 4, 2 and 2), every model.
    tetra = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, 0.3, 0.0], [0.1, 0.1, 0.3]])
    meshes = [
        tetra,
        make_primitive("box", extents=(0.4, 0.3, 0.2)).vertices,
        make_primitive("icosphere", subdivisions=0, radius=0.3).vertices,
        make_primitive("icosphere", subdivisions=1, radius=0.4).vertices,
        make_primitive("icosphere", subdivisions=2, radius=0.5).vertices,
    ]
    b = ModelBuilder()
    if ground:
        b.set_ground(0.0, 0.4, 0.5)
    k = 0
    for model in models:
        for vertices in meshes:
            mat = Material(model=model, stiffness=2.0e4, beta=0.5, damping=0.5)
            b.add_object(
                vertices, None, mat, position=(1.5 * k, 0.0, 0.8 + 0.1 * k), velocity=(0.3, -0.2, 0.0),
                angular_velocity=(0.5, 1.0, -2.0), clusters=clusters if len(vertices) > 12 else None,
            )  # fmt: skip
            k += 1
    return b.finalize(device="cpu", precision=precision)


def _masked(model) -> list[bool]:
    # Per clustered object, whether the kernel sums its groups with vertex masks (else gathers).
    groups, verts = model.host_object_group_start, model.host_object_vertex_start
    members = model.group_member_start.numpy()
    out = []
    for o in range(model.object_count):
        n = int(groups[o + 1] - groups[o])
        if n > 1:
            visits = n * int(verts[o + 1] - verts[o])
            count = int(members[groups[o + 1]] - members[groups[o]])
            out.append(n <= MASK_GROUPS and visits <= MASK_VISITS * count)
    return out


def _run(model, lanes: bool, substeps: int, accumulate64: bool = True):
    solver = Solver(model, DT, polar="iterative", polar_iterations=2, lanes=lanes, accumulate64=accumulate64)
    state = model.state()
    solver.advance(state, substeps, model.contacts())
    return solver, state.positions(), state.velocities()


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("ground", [True, False])
def test_lanes_follow_the_warp_loops(precision, ground):
    # 360 substeps (1.5 s): every object falls, bounces and slides on the ground.
    model = _batch(precision, ground)
    fast, x_lanes, v_lanes = _run(model, True, 360)
    slow, x_warp, v_warp = _run(model, False, 360)
    assert uses_lanes(fast.features) and not uses_lanes(slow.features)
    assert np.all(np.isfinite(x_lanes))
    scale = 1.0 + np.abs(x_warp).max()
    # Measured: float32 storage agrees bit for bit; in float64 the difference of the
    # sums' order grows through the contacts to 1.1e-10 m and 3.3e-9 m/s.
    tol = 1e-5 if precision == "float32" else 1e-8
    assert np.abs(x_lanes - x_warp).max() <= tol * scale
    assert np.abs(v_lanes - v_warp).max() <= tol * (1.0 + np.abs(v_warp).max())
    if ground:
        assert x_lanes[:, 2].min() >= -1e-6  # and it rests on the ground, not below
        assert x_lanes[:, 2].min() <= 1e-3


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("cells", [2, 4])
def test_clustered_lanes_follow_the_warp_loops(precision, cells):
    # Objects of 42 and 162 vertices in n x n x n overlapping clusters, beside unclustered
    # ones: at n = 2 every object sums its groups with vertex masks; at n = 4 (22 and 64
    # groups) the masks would visit too many vertices, and they gather their members.
    model = _batch(precision, True, models=("linear", "quadratic"), clusters=Clusters(count=(cells,) * 3))
    masked = _masked(model)
    assert masked == [cells == 2] * len(masked)
    fast, x_lanes, v_lanes = _run(model, True, 360)
    _, x_warp, v_warp = _run(model, False, 360)
    assert uses_lanes(fast.features)
    tol = 1e-5 if precision == "float32" else 1e-8
    assert np.abs(x_lanes - x_warp).max() <= tol * (1.0 + np.abs(x_warp).max())
    assert np.abs(v_lanes - v_warp).max() <= tol * (1.0 + np.abs(v_warp).max())
    assert x_lanes[:, 2].min() >= -1e-6


@pytest.mark.parametrize("ground", [True, False])
def test_lanes_in_float32_arithmetic_are_as_close_to_float64_as_the_warp_loops(ground):
    # In float32 arithmetic the order of the sums shows: each loop's error against
    # the float64-arithmetic run (measured at 240 substeps: lanes 2.5e-3 / 1.0e-3 m,
    # Warp's loops 2.9e-3 / 2.2e-3 m, with / without the ground).
    model = _batch("float32", ground)
    _, x64, _ = _run(model, False, 240)
    _, x_lanes, _ = _run(model, True, 240, accumulate64=False)
    _, x_warp, _ = _run(model, False, 240, accumulate64=False)
    err_lanes = np.abs(x_lanes - x64).max()
    err_warp = np.abs(x_warp - x64).max()
    assert 0.0 < err_lanes <= 1.5 * err_warp


def test_lanes_only_where_their_loops_have_the_features():
    b = ModelBuilder()
    b.set_ground(0.0, 0.4, 0.5)
    mesh = make_primitive("icosphere", subdivisions=1, radius=0.5)
    b.add_object(mesh.vertices, mesh.faces, Material(model="linear"), position=(0.0, 0.0, 1.0), pinned=[0])
    pinned = b.finalize(device="cpu")
    assert not uses_lanes(Solver(pinned, DT).features)
    assert uses_lanes(Solver(_batch("float32", True, models=("linear",)), DT).features)
    assert not uses_lanes(Solver(_batch("float32", True, models=("linear",)), DT, diagnostics=True).features)

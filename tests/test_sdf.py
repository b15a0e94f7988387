"""Tests for shapematch_warp.sdf: signed distance grids of rest meshes and their Warp sampling.

No ``from __future__ import annotations``: the sampling kernel below is a Warp
kernel, and Warp reads its annotations as types.
"""

import functools
import math
import time

import numpy as np
import pytest
import trimesh
import warp as wp

from shapematch_warp.kernels.sdf import triangle_weights_func
from shapematch_warp.kernels.types import types_for
from shapematch_warp.meshes import make_primitive
from shapematch_warp.sdf import FAR, PackedGrids, SdfGrid, build_sdf, grid_layout, pack_grids, sdf_funcs

PRECISIONS = {"float32": (wp.float32, np.float32), "float64": (wp.float64, np.float64)}

RADIUS = 0.5


@functools.cache
def sample_kernel(scalar):
    """A kernel that samples point t in grid ``grid_of[t]`` of a packed set."""
    vec3 = types_for(scalar).vec3
    sample = sdf_funcs(scalar)

    @wp.kernel(enable_backward=False, module="unique")
    def sample_points(
        distance: wp.array(dtype=wp.float32),
        offset: wp.array(dtype=wp.int32),
        origin: wp.array(dtype=vec3),
        cell: wp.array(dtype=scalar),
        dims: wp.array(dtype=wp.vec3i),
        grid_of: wp.array(dtype=wp.int32),
        points: wp.array(dtype=vec3),
        phi: wp.array(dtype=scalar),
        grad: wp.array(dtype=vec3),
        node: wp.array(dtype=wp.int32),
    ):
        t = wp.tid()
        g = grid_of[t]
        f, df, n = sample(distance, offset[g], origin[g], cell[g], dims[g], points[t])
        phi[t] = f
        grad[t] = df
        node[t] = n

    return sample_points


def sample(packed: PackedGrids, points, precision="float32", grid_of=None):
    """Samples ``points`` (P, 3) [m] in the packed grids (grid 0 unless ``grid_of``); float64 results."""
    scalar, dtype = PRECISIONS[precision]
    vec3 = types_for(scalar).vec3
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if grid_of is None:
        grid_of = np.zeros(len(points), dtype=np.int32)
    n = len(points)
    phi = wp.empty(n, dtype=scalar, device="cpu")
    grad = wp.empty(n, dtype=vec3, device="cpu")
    node = wp.empty(n, dtype=wp.int32, device="cpu")
    wp.launch(
        sample_kernel(scalar),
        dim=n,
        inputs=[
            wp.array(packed.distance, dtype=wp.float32, device="cpu"),
            wp.array(packed.offset, dtype=wp.int32, device="cpu"),
            wp.array(packed.origin.astype(dtype), dtype=vec3, device="cpu"),
            wp.array(packed.cell.astype(dtype), dtype=scalar, device="cpu"),
            wp.array(packed.dims, dtype=wp.vec3i, device="cpu"),
            wp.array(np.asarray(grid_of, dtype=np.int32), dtype=wp.int32, device="cpu"),
            wp.array(points.astype(dtype), dtype=vec3, device="cpu"),
        ],
        outputs=[phi, grad, node],
        device="cpu",
    )
    return phi.numpy().astype(np.float64), grad.numpy().astype(np.float64), node.numpy()


def timed_build(label, vertices, faces, **kwargs) -> SdfGrid:
    """build_sdf, printing its wall time (the first call of a session includes the kernel compile)."""
    t0 = time.perf_counter()
    grid = build_sdf(vertices, faces, **kwargs)
    print(f"build_sdf {label}: {len(vertices)} vertices, dims {grid.dims}: {time.perf_counter() - t0:.3f} s")
    return grid


@pytest.fixture(scope="module")
def sphere():
    """Icosphere (subdivisions 3: 642 vertices) of radius 0.5 m and its grid at resolution 32."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=RADIUS)
    grid = timed_build("icosphere-3", mesh.vertices, mesh.faces, resolution=32)
    # Again, now that the kernel is compiled: the time a scene pays per mesh.
    grid = timed_build("icosphere-3 (warm)", mesh.vertices, mesh.faces, resolution=32)
    return mesh, grid


def sphere_sag(mesh) -> float:
    """Largest gap [m] between the sphere and its inscribed mesh, at the face nearest the centre.

    Every mesh point lies at a radius in [RADIUS - sag, RADIUS], and radial
    projection maps the two surfaces onto each other within sag, so the
    signed distances to the two differ by at most sag anywhere.
    """
    v = np.asarray(mesh.vertices)
    a, b, c = (v[mesh.faces[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    plane = np.abs(np.einsum("ij,ij->i", n, a)) / np.linalg.norm(n, axis=1)
    return RADIUS - float(plane.min())


def box_sdf(p, half):
    """Analytic signed distance [m] to the axis-aligned box of half extents ``half`` [m]."""
    q = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


# ---------------------------------------------------------------------------
# Grid layout


def test_layout_longest_axis_gets_resolution_and_cells_are_cubic():
    origin, cell, dims = grid_layout(np.array([-0.5, -0.25, -0.125]), np.array([0.5, 0.25, 0.125]), 32, 0.1)
    assert dims[0] == 32
    assert cell == pytest.approx(1.2 / 31)
    # Shorter axes: the fewest nodes covering extent + 2 margin, centred.
    for axis, extent in ((1, 0.5), (2, 0.25)):
        assert (dims[axis] - 2) * cell < extent + 0.2 <= (dims[axis] - 1) * cell
        assert origin[axis] + 0.5 * (dims[axis] - 1) * cell == pytest.approx(0.0, abs=1e-15)
    assert origin[0] == pytest.approx(-0.6)
    # A flat mesh still gets two node layers.
    _, _, flat = grid_layout(np.zeros(3), np.array([1.0, 1.0, 0.0]), 8, 0.0)
    assert flat == (8, 8, 2)


def test_default_margin_is_ten_percent_of_largest_extent(sphere):
    _, grid = sphere
    assert np.allclose(grid.origin, -0.6)
    assert np.allclose(grid.upper, 0.6)
    assert grid.dims == (32, 32, 32)
    assert grid.distance.dtype == np.float32 and grid.face.dtype == np.int32
    assert grid.face.shape == (grid.n_nodes, 3)
    assert not grid.distance.flags.writeable


@pytest.mark.parametrize(
    "kwargs",
    [{"resolution": 1}, {"resolution": 2.5}, {"margin": -0.1}, {"margin": float("nan")}],
)
def test_bad_arguments(kwargs):
    box = make_primitive("box")
    with pytest.raises(ValueError):
        build_sdf(box.vertices, box.faces, **kwargs)


def test_bad_meshes():
    box = make_primitive("box")
    with pytest.raises(ValueError, match="faces reference"):
        build_sdf(box.vertices, box.faces + 100)
    with pytest.raises(ValueError, match="faces must be integers"):
        build_sdf(box.vertices, box.faces.astype(np.float64))
    with pytest.raises(ValueError, match="finite"):
        build_sdf(np.full((3, 3), np.nan), [[0, 1, 2]])
    with pytest.raises(ValueError, match="zero extent"):
        build_sdf(np.zeros((3, 3)), [[0, 1, 2]], margin=0.0)


# ---------------------------------------------------------------------------
# Sphere: distances, sign and gradients


def test_sphere_node_distances(sphere):
    mesh, grid = sphere
    r = np.linalg.norm(grid.node_positions(), axis=1)
    err = np.abs(grid.distance - (r - RADIUS))
    # The mesh is within sag of the sphere (see sphere_sag), so the node
    # distances to it are within sag of the analytic ones; float32 adds ~1e-7 m.
    sag = sphere_sag(mesh)
    print(f"sphere nodes: max |error| {err.max():.2e} m, sag {sag:.2e} m, cell {grid.cell:.4f} m")
    assert err.max() <= sag + 1e-6
    # Signs: all nodes farther than sag from the sphere are classified correctly.
    clear = np.abs(r - RADIUS) > sag
    assert np.all(np.sign(grid.distance[clear]) == np.sign(r - RADIUS)[clear])


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_sphere_sampled_distance_and_gradient(sphere, precision):
    mesh, grid = sphere
    rng = np.random.default_rng(1)
    # Random directions at radii 0.25..0.6 m (inside the grid box [-0.6, 0.6]^3).
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.25, 0.6, size=(len(d), 1))
    p = d * r
    phi, grad, node = sample(pack_grids([grid]), p, precision)
    r = r[:, 0]

    # Distance: node errors (<= sag, interpolated as a convex combination) plus
    # the trilinear error of |p| - R, at most h²/8 times the trace of its
    # Hessian (2/|p|) at the cell's nearest point to the centre.
    h = grid.cell
    tol = sphere_sag(mesh) + h * h / (4.0 * (r - math.sqrt(3.0) * h)) + 1e-6
    err = np.abs(phi - (r - RADIUS))
    print(f"sphere sampled ({precision}): max |error| {err.max():.2e} m (max tol {tol.max():.2e} m)")
    assert np.all(err <= tol)
    assert np.all(phi[r < RADIUS - tol] < 0.0)
    assert np.all(phi[r > RADIUS + tol] > 0.0)

    # Gradient: close to the outward unit normal p/|p|. Its error is first
    # order in h (a difference quotient across the cell) plus the facets'
    # normals deviating from the sphere's by up to half the angle between
    # neighbouring faces (~4 degrees at subdivisions 3). No tight bound: the
    # limit of 10 degrees leaves margin over the 6.1 degrees seen.
    norm = np.linalg.norm(grad, axis=1)
    cos = np.einsum("ij,ij->i", grad, d) / norm
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    print(
        f"sphere gradient ({precision}): max angle {angle.max():.2f} deg, "
        f"|grad| in [{norm.min():.3f}, {norm.max():.3f}]"
    )
    assert angle.max() < 10.0
    assert np.all(np.abs(norm - 1.0) < 0.2)

    # Nearest node: the grid node closest to p.
    ijk = np.rint((p - grid.origin) / h).astype(np.int64)
    nx, ny, _ = grid.dims
    assert np.array_equal(node, ijk[:, 0] + nx * (ijk[:, 1] + ny * ijk[:, 2]))


def test_sample_at_nodes_returns_node_values(sphere):
    _, grid = sphere
    rng = np.random.default_rng(2)
    idx = rng.choice(grid.n_nodes, size=500, replace=False)
    phi, _, node = sample(pack_grids([grid]), grid.node_positions()[idx], "float64")
    assert np.allclose(phi, grid.distance[idx], rtol=0.0, atol=1e-7)
    assert np.array_equal(node, idx)


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_outside_grid_is_far_with_zero_gradient(sphere, precision):
    _, grid = sphere
    h = grid.cell
    p = np.array(
        [
            [0.6 + 0.01 * h, 0.0, 0.0],
            [0.0, -0.6 - 0.01 * h, 0.0],
            [0.0, 0.0, 5.0],
            [-3.0, 2.0, 1.0],
            [np.nan, 0.0, 0.0],
            [0.0, np.inf, 0.0],
        ]
    )
    phi, grad, node = sample(pack_grids([grid]), p, precision)
    assert np.all(phi >= 0.99 * FAR)
    assert np.all(grad == 0.0)
    assert np.all(node == -1)
    # On the boundary itself, still inside.
    phi, _, node = sample(pack_grids([grid]), [[0.6 - 1e-9, 0.0, 0.0]], "float64")
    assert phi[0] == pytest.approx(0.1, abs=0.01) and node[0] >= 0


# ---------------------------------------------------------------------------
# Box and torus


@pytest.fixture(scope="module")
def box():
    mesh = make_primitive("box", extents=[1.0, 0.5, 0.25], subdivisions=4)
    return mesh, timed_build("box", mesh.vertices, mesh.faces, resolution=32)


def test_box_node_distances(box):
    _, grid = box
    half = np.array([0.5, 0.25, 0.125])
    p = grid.node_positions()
    exact = box_sdf(p, half)
    err = np.abs(grid.distance - exact)
    inside = exact < 0.0
    print(f"box nodes: max |error| inside {err[inside].max():.2e} m, outside {err[~inside].max():.2e} m")
    # The box mesh is exact (flat faces), so only float32 round-off remains.
    assert inside.sum() > 100 and (~inside).sum() > 100
    assert err.max() < 1e-6
    assert np.array_equal(grid.distance[np.abs(exact) > 1e-6] < 0.0, inside[np.abs(exact) > 1e-6])


def test_box_sampled_where_sdf_is_linear(box):
    _, grid = box
    rng = np.random.default_rng(3)
    # Above the middle of the top face, the box SDF is z - 0.125 over every
    # cell touched (also the node layer just below the face): trilinear is exact.
    p = np.column_stack(
        [rng.uniform(-0.3, 0.3, 300), rng.uniform(-0.1, 0.1, 300), rng.uniform(0.13, 0.2, 300)]
    )
    phi, grad, _ = sample(pack_grids([grid]), p, "float64")
    assert np.allclose(phi, p[:, 2] - 0.125, atol=2e-6)
    assert np.allclose(grad, [0.0, 0.0, 1.0], atol=1e-4)


def test_torus_sign_in_hole_and_tube():
    R, r = 0.35, 0.15
    mesh = make_primitive("torus", major_radius=R, minor_radius=r, major_segments=48, minor_segments=24)
    grid = timed_build("torus", mesh.vertices, mesh.faces, resolution=40)
    angle = np.linspace(0.0, 2.0 * np.pi, 17)[:-1]
    ring = np.column_stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)])
    hole = np.concatenate([ring * 0.1, [[0.0, 0.0, 0.0], [0.0, 0.0, 0.1], [0.0, 0.0, -0.1]]])
    tube = np.concatenate([ring * R, ring * R + [0.0, 0.0, 0.05], ring * (R + 0.05)])
    phi_hole, _, _ = sample(pack_grids([grid]), hole)
    phi_tube, _, _ = sample(pack_grids([grid]), tube)
    assert np.all(phi_hole > 0.0)
    assert np.all(phi_tube < 0.0)
    # Distances: the hole's centre is R - r from the inner equator, the tube's
    # centre line r from the surface. Both are cone tips of the SDF (it is
    # |ρ| there), where trilinear interpolation is only good to the SDF's
    # Lipschitz bound, sqrt(3) cell; the tessellation (48 x 24 segments)
    # moves the surface by at most R+r times (1 - cos(pi/48)) plus
    # r (1 - cos(pi/24)), < 3 mm.
    tol = math.sqrt(3.0) * grid.cell + 3e-3
    assert phi_hole[len(ring)] == pytest.approx(R - r, abs=tol)
    assert np.all(np.abs(phi_tube[: len(ring)] + r) <= tol)
    # At nodes (no interpolation), only the tessellation is left.
    p = grid.node_positions()
    exact = np.hypot(np.hypot(p[:, 0], p[:, 1]) - R, p[:, 2]) - r
    err = np.abs(grid.distance - exact)
    print(f"torus nodes: max |error| {err.max():.2e} m")
    assert err.max() < 3e-3


def test_mesh_with_a_hole_keeps_its_sign_away_from_the_hole(sphere):
    mesh, _ = sphere
    # One triangle missing: the winding number drops by its solid angle / 4π,
    # far from 1/2 except right at the gap.
    faces = np.asarray(mesh.faces)[1:]
    grid = build_sdf(mesh.vertices, faces, resolution=32)
    p = grid.node_positions()
    r = np.linalg.norm(p, axis=1)
    gap = np.asarray(mesh.vertices)[np.asarray(mesh.faces)[0]].mean(axis=0)
    clear = (np.abs(r - RADIUS) > sphere_sag(mesh)) & (np.linalg.norm(p - gap, axis=1) > 2.0 * grid.cell)
    assert np.all(np.sign(grid.distance[clear]) == np.sign(r - RADIUS)[clear])


# ---------------------------------------------------------------------------
# Closest face, and the barycentric weights of its closest point


def closest_on_triangles(p, a, b, c):
    """Closest points of triangles (a, b, c) to points p, all (n, 3), by brute force.

    The projection onto the triangle's plane where it falls inside, else the
    nearest of the three edges' closest points: a different construction
    from the kernel's Voronoi regions.
    """
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1)[:, None]
    q = p - ((p - a) * n).sum(1)[:, None] * n
    inside = np.ones(len(p), bool)
    for u, w in ((a, b), (b, c), (c, a)):
        inside &= (np.cross(w - u, q - u) * n).sum(1) >= 0
    best = np.where(inside[:, None], q, np.nan)
    best_d = np.where(inside, np.linalg.norm(p - q, axis=1), np.inf)
    for u, w in ((a, b), (b, c), (c, a)):
        e = w - u
        t = np.clip(((p - u) * e).sum(1) / (e * e).sum(1), 0.0, 1.0)
        s = u + t[:, None] * e
        d = np.linalg.norm(p - s, axis=1)
        closer = d < best_d
        best[closer], best_d[closer] = s[closer], d[closer]
    return best, best_d


@pytest.mark.parametrize("which", ["sphere", "box"])
def test_closest_face_matches_brute_force(which, sphere, box):
    mesh, grid = sphere if which == "sphere" else box
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    rng = np.random.default_rng(4)
    idx = rng.choice(grid.n_nodes, size=min(grid.n_nodes, 300), replace=False)
    p = grid.node_positions()[idx]
    # The node's face is a face of the mesh (its three vertices, in its winding).
    faces = {tuple(np.roll(t, k)) for t in f.tolist() for k in range(3)}
    assert all(tuple(t) in faces for t in grid.face[idx].tolist())
    # Its distance is the node's |distance|, and no face is closer (ties: any).
    face = grid.face[idx]
    _, got = closest_on_triangles(p, v[face[:, 0]], v[face[:, 1]], v[face[:, 2]])
    assert np.allclose(got, np.abs(grid.distance[idx]), atol=1e-6)
    pf = np.repeat(p, len(f), axis=0)
    tri = np.tile(f, (len(p), 1))
    _, all_d = closest_on_triangles(pf, v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]])
    assert np.all(got <= all_d.reshape(len(p), len(f)).min(axis=1) + 1e-6)


@functools.cache
def weights_kernel(scalar):
    vec3 = types_for(scalar).vec3
    weights = triangle_weights_func(scalar)

    @wp.kernel(enable_backward=False, module="unique")
    def k(p: wp.array(dtype=vec3), a: wp.array(dtype=vec3), b: wp.array(dtype=vec3),
          c: wp.array(dtype=vec3), out: wp.array(dtype=vec3)):  # fmt: skip
        i = wp.tid()
        out[i] = weights(p[i], a[i], b[i], c[i])

    return k


@pytest.mark.parametrize("precision", [np.float32, np.float64])
def test_triangle_weights_give_the_closest_point(precision):
    """Random triangles and points all round them (corners, edges, the face, both sides)."""
    scalar = wp.float32 if precision == np.float32 else wp.float64
    vec3 = types_for(scalar).vec3
    rng = np.random.default_rng(7)
    n = 4000
    a, b, c = (rng.normal(size=(n, 3)) for _ in range(3))
    p = (a + b + c) / 3 + 1.5 * rng.normal(size=(n, 3))
    arrays = [wp.array(x.astype(precision), dtype=vec3) for x in (p, a, b, c)]
    out = wp.zeros(n, dtype=vec3)
    wp.launch(weights_kernel(scalar), dim=n, inputs=arrays, outputs=[out])
    w = out.numpy().astype(np.float64)
    assert np.all(w >= 0.0) and np.allclose(w.sum(axis=1), 1.0, atol=1e-5)
    got = w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c
    expected, _ = closest_on_triangles(p, a, b, c)
    tol = 1e-4 if precision == np.float32 else 1e-9
    assert np.abs(got - expected).max() < tol
    # Each kind of region was visited: a corner (one weight), an edge (two), the face (three).
    kinds = set((w > 0).sum(axis=1).tolist())
    assert kinds == {1, 2, 3}


# ---------------------------------------------------------------------------
# Packing


def test_pack_layout(sphere, box):
    _, a = sphere
    _, b = box
    packed = pack_grids([a, b])
    assert packed.n_grids == 2
    assert packed.offset.tolist() == [0, a.n_nodes]
    assert packed.count.tolist() == [a.n_nodes, b.n_nodes]
    assert packed.dims.tolist() == [list(a.dims), list(b.dims)]
    assert np.array_equal(packed.distance[a.n_nodes :], b.distance)
    assert np.array_equal(packed.face[: a.n_nodes], a.face)
    assert np.array_equal(packed.origin[1], b.origin) and packed.cell[1] == b.cell
    empty = pack_grids([])
    assert empty.n_grids == 0 and empty.distance.shape == (0,) and empty.origin.shape == (0, 3)


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_packed_sampling_equals_single(sphere, box, precision):
    _, a = sphere
    _, b = box
    rng = np.random.default_rng(5)
    # Both grids' boxes and a bit beyond, so the outside case is mixed in too.
    p = rng.uniform(-0.7, 0.7, size=(1000, 3))
    which = rng.integers(0, 2, size=len(p)).astype(np.int32)
    packed = sample(pack_grids([a, b]), p, precision, grid_of=which)
    alone = [sample(pack_grids([g]), p, precision) for g in (a, b)]
    offsets = (0, a.n_nodes)
    for g in (0, 1):
        sel = which == g
        phi, grad, node = (out[sel] for out in packed)
        phi1, grad1, node1 = (out[sel] for out in alone[g])
        assert np.array_equal(phi, phi1)
        assert np.array_equal(grad, grad1)
        assert np.array_equal(node, np.where(node1 >= 0, node1 + offsets[g], -1))
    assert np.any(packed[2] == -1) and np.any(packed[2] >= a.n_nodes)


# ---------------------------------------------------------------------------
# CUDA path and timing (printed, not asserted)


def test_kernels_compile_for_cuda(tmp_path):
    # Ahead of time with NVRTC, so this runs without a GPU (as tests/test_cuda_compile.py).
    from shapematch_warp.kernels.sdf import sdf_build_kernel

    for kernel in (sdf_build_kernel, sample_kernel(wp.float32), sample_kernel(wp.float64)):
        paths = wp.compile_aot_module(kernel.module, arch=[75, 90], module_dir=str(tmp_path))
        assert len(paths) == 2 and all(p.stat().st_size > 0 for p in paths)


def test_build_time_large_mesh():
    mesh = make_primitive("uv_sphere", radius=0.5, segments=200, rings=100)  # 19802 vertices
    grid = timed_build("uv_sphere 20k", mesh.vertices, mesh.faces, resolution=48)
    r = np.linalg.norm(grid.node_positions(), axis=1)
    assert np.abs(grid.distance - (r - 0.5)).max() < 1e-3

"""Tests for shapematch_warp.meshes: primitives and mesh-file loading."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from shapematch_warp.meshes import PRIMITIVES, MeshError, TriMesh, load_mesh, make_primitive

PI = math.pi


def _sphere_volume(r):
    return 4.0 / 3.0 * PI * r**3


# (kind, params, analytic volume [m^3], rtol). Coarse and fine tessellations of
# each kind: the error of an inscribed polyhedron shrinks like 1/segments^2, so
# the fine rows also check that tessellation converges to the right shape.
VOLUME_CASES = [
    ("icosphere", {}, _sphere_volume(0.5), 0.05),
    ("icosphere", {"subdivisions": 4, "radius": 0.3}, _sphere_volume(0.3), 0.003),
    ("uv_sphere", {}, _sphere_volume(0.5), 0.025),
    ("uv_sphere", {"radius": 2.0, "segments": 128, "rings": 64}, _sphere_volume(2.0), 0.002),
    ("box", {}, 1.0, 1e-12),
    ("box", {"extents": [2.0, 0.2, 0.3], "subdivisions": [20, 2, 3]}, 2.0 * 0.2 * 0.3, 1e-12),
    ("capsule", {}, PI * 0.25**2 * 0.5 + _sphere_volume(0.25), 0.015),
    (
        "capsule",
        {"radius": 0.1, "height": 1.0, "segments": 128, "cap_rings": 32, "height_segments": 5},
        PI * 0.1**2 * 1.0 + _sphere_volume(0.1),
        0.001,
    ),
    ("cylinder", {}, PI * 0.25**2 * 1.0, 0.01),
    ("cylinder", {"radius": 1.0, "height": 0.1, "segments": 256}, PI * 0.1, 2e-4),
    ("torus", {}, 2 * PI**2 * 0.35 * 0.15**2, 0.04),
    (
        "torus",
        {"major_radius": 1.0, "minor_radius": 0.2, "major_segments": 128, "minor_segments": 64},
        2 * PI**2 * 1.0 * 0.2**2,
        0.003,
    ),
]


def _check_clean_closed(m: TriMesh) -> None:
    assert m.vertices.dtype == np.float64 and m.vertices.flags.c_contiguous
    assert m.faces.dtype == np.int32 and m.faces.flags.c_contiguous
    assert not m.vertices.flags.writeable and not m.faces.flags.writeable
    assert m.faces.min() >= 0 and m.faces.max() < m.n_vertices
    assert len(np.unique(m.faces)) == m.n_vertices, "unreferenced vertices"
    assert len(np.unique(m.vertices, axis=0)) == m.n_vertices, "duplicate vertices"
    # No near-duplicates either (e.g. a pole repeated with a 1e-17 offset).
    assert len(np.unique(np.round(m.vertices, 9), axis=0)) == m.n_vertices
    assert m.is_watertight
    # Cross-check closedness and winding with trimesh's independent code.
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert m.volume > 0
    assert tm.volume == pytest.approx(m.volume, rel=1e-9)
    # Euler characteristic of a sphere (2) or a torus (0).
    n_edges = 3 * m.n_faces // 2
    assert m.n_vertices - n_edges + m.n_faces in (0, 2)


@pytest.mark.parametrize(("kind", "params", "analytic", "rtol"), VOLUME_CASES)
def test_primitive_closed_and_volume(kind, params, analytic, rtol):
    m = make_primitive(kind, **params)
    _check_clean_closed(m)
    assert m.volume == pytest.approx(analytic, rel=rtol)
    # Centred at the origin (up to symmetric tessellation).
    lo, hi = m.bounds
    np.testing.assert_allclose(lo + hi, 0.0, atol=1e-12)


def test_every_primitive_covered_by_volume_cases():
    assert {c[0] for c in VOLUME_CASES} == set(PRIMITIVES)


@pytest.mark.parametrize("kind", sorted(PRIMITIVES))
def test_defaults_match_spec(kind):
    explicit = {k: p.default for k, p in PRIMITIVES[kind].items()}
    a, b = make_primitive(kind), make_primitive(kind, **explicit)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)


@pytest.mark.parametrize(("subdivisions", "n"), [(0, 12), (1, 42), (2, 162), (3, 642)])
def test_icosphere_vertex_counts(subdivisions, n):
    m = make_primitive("icosphere", subdivisions=subdivisions, radius=0.2)
    assert m.n_vertices == n
    np.testing.assert_allclose(np.linalg.norm(m.vertices, axis=1), 0.2, rtol=1e-12)


@pytest.mark.parametrize("subdivisions", [1, 2, [3, 4, 5], [20, 2, 2], [1, 1, 7]])
def test_box_vertex_count_formula(subdivisions):
    nx, ny, nz = (subdivisions,) * 3 if isinstance(subdivisions, int) else subdivisions
    m = make_primitive("box", extents=[2.0, 0.2, 0.4], subdivisions=subdivisions)
    # Surface points of the (nx+1)(ny+1)(nz+1) lattice, i.e. the lattice minus
    # its (nx-1)(ny-1)(nz-1) interior points.
    pairs = nx * ny + ny * nz + nz * nx
    assert m.n_vertices == 2 * pairs + 2
    assert m.n_vertices == (nx + 1) * (ny + 1) * (nz + 1) - (nx - 1) * (ny - 1) * (nz - 1)
    assert m.n_faces == 4 * pairs
    _check_clean_closed(m)
    np.testing.assert_allclose(m.bounds, [[-1.0, -0.1, -0.2], [1.0, 0.1, 0.2]])


def test_long_bar_has_vertices_along_its_length():
    m = make_primitive("box", extents=[2, 0.2, 0.2], subdivisions=[20, 2, 2])
    np.testing.assert_allclose(np.unique(m.vertices[:, 0]), np.linspace(-1.0, 1.0, 21), atol=1e-15)
    # Every vertex lies on the surface.
    on_face = np.isclose(np.abs(m.vertices), [1.0, 0.1, 0.1]).any(axis=1)
    assert on_face.all()


def test_uv_sphere_counts_and_single_poles():
    m = make_primitive("uv_sphere", segments=12, rings=6, radius=1.5)
    assert m.n_vertices == 12 * 5 + 2
    assert m.n_faces == 2 * 12 * 5
    assert np.sum(np.all(m.vertices[:, :2] == 0.0, axis=1)) == 2
    np.testing.assert_allclose(np.linalg.norm(m.vertices, axis=1), 1.5, rtol=1e-12)


def test_capsule_uses_cylindrical_height():
    m = make_primitive("capsule", radius=0.1, height=0.6, segments=8, cap_rings=4, height_segments=3)
    np.testing.assert_allclose(m.bounds, [[-0.1, -0.1, -0.4], [0.1, 0.1, 0.4]], atol=1e-12)
    # 2 poles, 3 inner rings per cap, 4 rings on the cylinder (2 equators + 2 between).
    assert m.n_vertices == 2 + 8 * (2 * 3 + 4)


def test_cylinder_and_torus_counts():
    c = make_primitive("cylinder", segments=10, height_segments=4)
    assert c.n_vertices == 2 + 10 * 5
    t = make_primitive("torus", major_segments=10, minor_segments=6)
    assert t.n_vertices == 60
    r = np.linalg.norm(t.vertices[:, :2], axis=1)
    assert r.min() == pytest.approx(0.35 - 0.15) and r.max() == pytest.approx(0.35 + 0.15)


def test_numpy_scalars_and_tuples_accepted():
    m = make_primitive("box", extents=np.array([1.0, 2.0, 3.0]), subdivisions=(np.int64(2), 1, 1))
    assert m.volume == pytest.approx(6.0)
    assert make_primitive("icosphere", radius=np.float32(0.5), subdivisions=np.int32(1)).n_vertices == 42
    assert make_primitive("icosphere", radius=1).volume > 0  # int length is fine


@pytest.mark.parametrize(
    ("kind", "params", "fragment"),
    [
        ("teapot", {}, "'teapot'"),
        ("box", {"radius": 1.0}, "'radius'"),
        ("icosphere", {"subdivisions": 2.0}, "icosphere.subdivisions"),
        ("icosphere", {"subdivisions": -1}, "icosphere.subdivisions"),
        ("icosphere", {"subdivisions": True}, "icosphere.subdivisions"),
        ("icosphere", {"subdivisions": 12}, "icosphere.subdivisions"),
        ("icosphere", {"radius": 0.0}, "icosphere.radius"),
        ("icosphere", {"radius": "1"}, "icosphere.radius"),
        ("uv_sphere", {"radius": float("nan")}, "uv_sphere.radius"),
        ("uv_sphere", {"segments": 2}, "uv_sphere.segments"),
        ("uv_sphere", {"rings": 1}, "uv_sphere.rings"),
        ("box", {"extents": [1.0, -1.0, 1.0]}, "box.extents[1]"),
        ("box", {"extents": [1.0, 1.0]}, "box.extents"),
        ("box", {"extents": 1.0}, "box.extents"),
        ("box", {"subdivisions": 0}, "box.subdivisions"),
        ("box", {"subdivisions": [1, 2, 0]}, "box.subdivisions[2]"),
        ("box", {"subdivisions": [1, 2]}, "box.subdivisions"),
        ("box", {"subdivisions": [1, 2.5, 1]}, "box.subdivisions[1]"),
        ("capsule", {"height": -0.1}, "capsule.height"),
        ("cylinder", {"segments": 3.0}, "cylinder.segments"),
        ("torus", {"minor_radius": 0.5}, "torus.minor_radius"),
        ("torus", {"major_radius": float("inf")}, "torus.major_radius"),
    ],
)
def test_bad_parameters_raise(kind, params, fragment):
    with pytest.raises(MeshError) as info:
        make_primitive(kind, **params)
    msg = str(info.value)
    assert fragment in msg
    assert "\n" not in msg


def test_trimesh_is_read_only_copy():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    m = TriMesh(v, f)
    assert v.flags.writeable  # caller's array untouched
    with pytest.raises(ValueError):
        m.vertices[0, 0] = 1.0
    assert m.is_watertight and m.volume == pytest.approx(1 / 6)
    assert m.area == pytest.approx(1.5 + math.sqrt(3) / 2)
    flipped = TriMesh(v, f[:, ::-1])
    assert flipped.volume == pytest.approx(-1 / 6)
    assert not TriMesh(v, f[:3]).is_watertight
    with pytest.raises(MeshError):
        TriMesh(v, [[0, 1, 4]])


# ---------------------------------------------------------------------------
# load_mesh


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "off", "glb"])
def test_load_roundtrip(tmp_path, ext):
    src = make_primitive("icosphere", subdivisions=1, radius=0.3)
    path = tmp_path / f"sphere.{ext}"
    tm = trimesh.Trimesh(src.vertices, src.faces, process=False)
    if ext == "off":  # trimesh has no OFF exporter; the format is trivial
        lines = ["OFF", f"{src.n_vertices} {src.n_faces} 0"]
        lines += [" ".join(repr(float(x)) for x in row) for row in src.vertices]
        lines += ["3 " + " ".join(str(i) for i in row) for row in src.faces]
        path.write_text("\n".join(lines) + "\n")
    else:
        tm.export(path)
    m = load_mesh(str(path))
    # STL has no shared vertices; load_mesh merges the identical corners back.
    assert m.n_vertices == 42 and m.n_faces == 80
    _check_clean_closed(m)
    assert m.volume == pytest.approx(src.volume, rel=1e-6)
    if ext != "stl":
        np.testing.assert_allclose(m.vertices, src.vertices, atol=1e-6)


def test_load_welds_duplicate_vertices_and_keeps_every_point_in_the_source(tmp_path):
    path = tmp_path / "seam.obj"
    # Two triangles meeting along an edge whose vertices are duplicated
    # (v2 == v5, v3 == v6), plus an unreferenced vertex v4 in the middle.
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 9 9 9\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 5 7 6\n")
    m = load_mesh(path)
    # The duplicates are one particle each; the stray point is not simulated.
    assert m.n_vertices == 4
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [1, 3, 2]])
    # The source keeps all 7 points; the stray one follows its nearest vertex (1, 1, 0).
    assert m.source is not None and m.source.point_count == 7
    np.testing.assert_array_equal(m.source.point_vertex, [0, 1, 2, 3, 1, 2, 3])
    np.testing.assert_array_equal(m.source.face_vertex_indices, [0, 1, 2, 4, 6, 5])


def test_load_ply_drops_unreferenced_keeps_order(tmp_path):
    # PLY goes through load_mesh's own clean-up (trimesh's OBJ reader already
    # drops unreferenced vertices by itself).
    src = make_primitive("box")
    extra = np.array([[5.0, 5.0, 5.0]])
    v = np.concatenate([src.vertices[:3], extra, src.vertices[3:], extra])
    f = np.where(src.faces >= 3, src.faces + 1, src.faces)
    path = tmp_path / "stray.ply"
    trimesh.Trimesh(v, f, process=False).export(path)
    m = load_mesh(path)
    np.testing.assert_array_equal(m.vertices, src.vertices)
    np.testing.assert_array_equal(m.faces, src.faces)


def test_load_stl_merges_corners_in_file_order(tmp_path):
    src = make_primitive("box", subdivisions=2)
    path = tmp_path / "box.stl"
    trimesh.Trimesh(src.vertices, src.faces, process=False).export(path)
    m = load_mesh(path)
    assert m.n_vertices == src.n_vertices
    # Vertex i first appears as corner i of the soup.
    corners = src.vertices[src.faces.ravel()]
    _, first = np.unique(corners, axis=0, return_index=True)
    np.testing.assert_allclose(m.vertices, corners[np.sort(first)], atol=1e-6)
    _check_clean_closed(m)


def test_load_triangulates_quads(tmp_path):
    path = tmp_path / "cube.obj"
    # Unit cube with outward-facing quads.
    path.write_text(
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n"
        "f 1 4 3 2\nf 5 6 7 8\nf 1 2 6 5\nf 2 3 7 6\nf 3 4 8 7\nf 4 1 5 8\n"
    )
    m = load_mesh(path)
    assert m.n_vertices == 8 and m.n_faces == 12
    assert m.is_watertight and m.volume == pytest.approx(1.0)
    # The output keeps the quads.
    np.testing.assert_array_equal(m.source.face_vertex_counts, [4] * 6)
    np.testing.assert_array_equal(m.source.point_vertex, np.arange(8))


def test_load_multi_geometry_scene_concatenates(tmp_path):
    scene = trimesh.Scene()
    box = make_primitive("box")
    ball = make_primitive("icosphere", subdivisions=1)
    scene.add_geometry(trimesh.Trimesh(box.vertices, box.faces, process=False), node_name="box")
    scene.add_geometry(
        trimesh.Trimesh(ball.vertices, ball.faces, process=False),
        node_name="ball",
        transform=trimesh.transformations.translation_matrix([3.0, 0.0, 0.0]),
    )
    path = tmp_path / "scene.glb"
    scene.export(path)
    m = load_mesh(path)
    assert m.n_vertices == 8 + 42 and m.n_faces == 12 + 80
    assert m.is_watertight
    assert m.volume == pytest.approx(box.volume + ball.volume, rel=1e-6)
    assert m.bounds[1, 0] == pytest.approx(3.5)


@pytest.mark.parametrize(
    ("name", "content"),
    [
        ("empty.obj", b""),
        ("empty.stl", b""),
        ("garbage.ply", b"this is not a ply file\n\x00\x01\x02"),
        ("garbage.obj", bytes(range(256)) * 4),
        ("garbage.stl", b"\xff\xfe\x00\x07 nonsense"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"),
        ("nan.obj", b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"),
        ("inf.obj", b"v inf 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"),
        ("badindex.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"),
        ("mesh.unknownformat", b"v 0 0 0\n"),
    ],
)
def test_load_bad_files_raise(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(MeshError) as info:
        load_mesh(path)
    msg = str(info.value)
    assert str(path) in msg
    assert "\n" not in msg


def test_load_missing_file_and_directory(tmp_path):
    missing = tmp_path / "nope.obj"
    with pytest.raises(MeshError, match="not found") as info:
        load_mesh(missing)
    assert str(missing) in str(info.value)
    with pytest.raises(MeshError) as info:
        load_mesh(tmp_path)
    assert str(tmp_path) in str(info.value)


def test_nan_in_unreferenced_vertex_is_harmless(tmp_path):
    path = tmp_path / "stray.obj"
    path.write_text("v 0 0 0\nv nan nan nan\nv 1 0 0\nv 0 1 0\nf 1 3 4\n")
    m = load_mesh(path)
    assert m.n_vertices == 3 and np.isfinite(m.vertices).all()

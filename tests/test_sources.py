"""Source topology: mesh files and USD layouts welded for the simulation, their own points kept.

No Warp kernels: these read files and check the simulated mesh against the
file's points, faces and primvars, and the scene keys that reach them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from shapematch_warp.errors import SceneError
from shapematch_warp.meshes import MeshError, load_mesh, weld_polygons
from shapematch_warp.scene_file import load_scene, parse_scene
from shapematch_warp.usd_source import read_usd_meshes

SCENES = Path(__file__).resolve().parent.parent / "scenes"

CUBE_POINTS = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
# Outward (counter-clockwise seen from outside) quads of the unit cube.
CUBE_QUADS = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
# A cross unwrap: 14 UVs, each quad's corners in the order of CUBE_QUADS.
CUBE_UV = [
    (0.25, 0.0), (0.5, 0.0), (0.0, 0.25), (0.25, 0.25), (0.5, 0.25), (0.75, 0.25), (1.0, 0.25),
    (0.0, 0.5), (0.25, 0.5), (0.5, 0.5), (0.75, 0.5), (1.0, 0.5), (0.25, 0.75), (0.5, 0.75),
]  # fmt: skip
CUBE_UV_INDEX = [[3, 0, 1, 4], [8, 9, 13, 12], [3, 4, 9, 8], [4, 5, 10, 9], [5, 6, 11, 10], [2, 3, 8, 7]]


def _uv_cube_obj() -> str:
    """The usual DCC export of a UV-mapped cube: 8 v, 14 vt, 6 vn, 6 quads of v/vt/vn corners."""
    lines = ["# exported cube", "mtllib cube.mtl", "o Cube"]
    lines += [f"v {x} {y} {z}" for x, y, z in CUBE_POINTS]
    lines += [f"vt {u} {v}" for u, v in CUBE_UV]
    lines += ["vn 0 0 -1", "vn 0 0 1", "vn 0 -1 0", "vn 1 0 0", "vn 0 1 0", "vn -1 0 0"]
    lines += ["usemtl Wood", "s off"]
    for f, (quad, uvs) in enumerate(zip(CUBE_QUADS, CUBE_UV_INDEX, strict=True)):
        lines.append("f " + " ".join(f"{p + 1}/{t + 1}/{f + 1}" for p, t in zip(quad, uvs, strict=True)))
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------
# Mesh files


def test_uv_mapped_obj_cube_is_8_particles_closed_with_its_quads_and_uvs(tmp_path):
    path = tmp_path / "cube.obj"
    path.write_text(_uv_cube_obj())
    m = load_mesh(path)
    assert m.n_vertices == 8 and m.n_faces == 12
    np.testing.assert_array_equal(m.vertices, CUBE_POINTS)
    assert m.is_watertight and m.volume == pytest.approx(1.0)

    s = m.source
    assert s is not None and s.usd is None and s.point_count == 8
    np.testing.assert_array_equal(s.face_vertex_counts, [4] * 6)
    np.testing.assert_array_equal(s.face_vertex_indices, np.ravel(CUBE_QUADS))
    np.testing.assert_array_equal(s.point_vertex, np.arange(8))
    st = s.primvar("st")
    assert (st.type_name, st.interpolation) == ("texCoord2f[]", "faceVarying")
    np.testing.assert_allclose(st.values, CUBE_UV)
    assert len(st.indices) == 24
    np.testing.assert_array_equal(st.indices, np.ravel(CUBE_UV_INDEX))
    normals = s.primvar("normals")
    assert (normals.type_name, normals.interpolation) == ("normal3f[]", "faceVarying")
    np.testing.assert_array_equal(normals.indices, np.repeat(np.arange(6), 4))


def test_uv_mapped_obj_cube_takes_density_in_a_scene(tmp_path):
    (tmp_path / "cube.obj").write_text(_uv_cube_obj())
    scene = parse_scene(
        '[[objects]]\nmesh = { path = "cube.obj" }\ndensity = 500\n', file="s.toml", base_dir=tmp_path
    )
    (obj,) = scene.objects
    assert obj.name == "cube" and obj.density == 500.0 and obj.mass is None
    assert obj.mesh.n_vertices == 8 and obj.mesh.source.point_count == 8


def test_obj_with_split_positions_welds_and_keeps_every_point(tmp_path):
    # 24 v lines: each quad has its own 4 corners, as exporters write hard edges.
    lines = []
    for quad in CUBE_QUADS:
        lines += [f"v {x} {y} {z}" for x, y, z in (CUBE_POINTS[i] for i in quad)]
    lines += [f"f {4 * f + 1} {4 * f + 2} {4 * f + 3} {4 * f + 4}" for f in range(6)]
    path = tmp_path / "split.obj"
    path.write_text("\n".join(lines) + "\n")
    m = load_mesh(path)
    assert m.n_vertices == 8 and m.is_watertight and m.volume == pytest.approx(1.0)
    s = m.source
    assert s.point_count == 24
    np.testing.assert_array_equal(s.face_vertex_indices, np.arange(24))
    points = np.array([CUBE_POINTS[i] for quad in CUBE_QUADS for i in quad], dtype=float)
    # Every source point follows the simulated vertex at its own position.
    np.testing.assert_array_equal(m.vertices[s.point_vertex], points)


def test_obj_corner_forms_negative_indices_and_polygons(tmp_path):
    # A square pyramid: the base a quad with v//vn corners, the sides triangles
    # with negative (relative) indices, a continued line and comments.
    text = (
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0  # base\nv 0.5 0.5 1\nvn 0 0 -1\n"
        "f 1//1 4//1 3//1 2//1\n"
        "f -5 -4 \\\n -1\nf -4 -3 -1\nf -3 -2 -1\nf -2 -5 -1\n"
        "l 1 2\np 3\ng side\n"
    )
    path = tmp_path / "pyramid.obj"
    path.write_text(text)
    m = load_mesh(path)
    assert m.n_vertices == 5 and m.n_faces == 2 + 4
    assert m.is_watertight and m.volume == pytest.approx(1.0 / 3.0)
    np.testing.assert_array_equal(m.source.face_vertex_counts, [4, 3, 3, 3, 3])
    # Normals only on some corners: left out (a primvar covers every corner or none).
    assert m.source.primvar("normals") is None


def test_obj_pentagon_is_fan_triangulated_for_the_simulation_only(tmp_path):
    angles = 2 * np.pi * np.arange(5) / 5
    text = "".join(f"v {float(np.cos(a))!r} {float(np.sin(a))!r} 0\n" for a in angles) + "f 1 2 3 4 5\n"
    path = tmp_path / "pentagon.obj"
    path.write_text(text)
    m = load_mesh(path)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    np.testing.assert_array_equal(m.source.face_vertex_counts, [5])
    assert m.area == pytest.approx(2.5 * np.sin(2 * np.pi / 5))


@pytest.mark.parametrize(
    ("text", "line", "fragment"),
    [
        ("v 0 0 0\nv 1 0\n", 2, "at least 3 numbers"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", 4, "at least 3 corners"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\n\nf 1 2 x\n", 5, "not an integer"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", 4, "index 0"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n", 4, "before the first"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1/1/1 2 3\n", 4, "bad face corner"),
        ("v 0 0 0\nvt a b\n", 2, "needs numbers"),
        ("v 0 0 0\nfrobnicate 3\n", 2, "unknown OBJ statement"),
    ],
)
def test_malformed_obj_lines_name_the_file_and_line(tmp_path, text, line, fragment):
    path = tmp_path / "bad.obj"
    path.write_text(text)
    with pytest.raises(MeshError) as info:
        load_mesh(path)
    msg = str(info.value)
    assert f"{path}, line {line}:" in msg and fragment in msg and "\n" not in msg


def test_obj_missing_texture_coordinate_is_an_error(tmp_path):
    path = tmp_path / "uv.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/7\n")
    with pytest.raises(MeshError, match="missing st") as info:
        load_mesh(path)
    assert str(path) in str(info.value)


def test_glb_with_uvs_welds_and_carries_st_per_vertex(tmp_path):
    # A cube split per face (24 vertices), each face with its own UV square.
    points = np.array([CUBE_POINTS[i] for quad in CUBE_QUADS for i in quad], dtype=float)
    tris = np.concatenate([[[4 * f, 4 * f + 1, 4 * f + 2], [4 * f, 4 * f + 2, 4 * f + 3]] for f in range(6)])
    uv = np.tile([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], (6, 1))
    tm = trimesh.Trimesh(points, tris, process=False, visual=trimesh.visual.TextureVisuals(uv=uv))
    path = tmp_path / "cube.glb"
    tm.export(path)
    m = load_mesh(path)
    assert m.n_vertices == 8 and m.is_watertight and m.volume == pytest.approx(1.0)
    s = m.source
    assert s.point_count == 24
    np.testing.assert_array_equal(s.face_vertex_counts, [3] * 12)
    st = s.primvar("st")
    assert st.interpolation == "vertex" and st.values.shape == (24, 2)
    np.testing.assert_allclose(m.vertices[s.point_vertex], points, atol=1e-6)


def test_source_is_none_only_where_the_file_is_simulated_as_is(tmp_path):
    path = tmp_path / "cube.obj"
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in CUBE_POINTS) + "f 1 3 2\nf 1 4 3\n")
    assert load_mesh(tmp_path / "cube.obj").source is not None  # unused points: the source keeps them
    tri = tmp_path / "tri.obj"
    tri.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert load_mesh(tri).source is None


def test_weld_reverses_winding_with_faceVarying_primvars():
    from shapematch_warp.topology import Primvar

    # The cube's quads given clockwise (each reversed), as a leftHanded mesh has them.
    cw = [[q[0], *q[:0:-1]] for q in CUBE_QUADS]
    cw_uv = [[u[0], *u[:0:-1]] for u in CUBE_UV_INDEX]
    st = Primvar("st", "texCoord2f[]", np.array(CUBE_UV), "faceVarying", np.ravel(cw_uv))
    m = weld_polygons(CUBE_POINTS, [4] * 6, np.ravel(cw), primvars=(st,), reverse_winding=True)
    assert m.volume == pytest.approx(1.0)
    np.testing.assert_array_equal(m.source.face_vertex_indices, np.ravel(CUBE_QUADS))
    np.testing.assert_array_equal(m.source.primvar("st").indices, np.ravel(CUBE_UV_INDEX))


def test_usd_file_as_mesh_path_is_refused_with_a_pointer(tmp_path):
    with pytest.raises(SceneError) as info:
        parse_scene('[[objects]]\nmesh = { path = "layout.usda" }\n', file="s.toml", base_dir=tmp_path)
    assert info.value.key == "objects[0].mesh.path" and 'usd = "layout.usda"' in str(info.value)


# ---------------------------------------------------------------------------
# USD layouts


def _define_cube(stage, path, *, split=False, left=False):
    """A unit cube Mesh with faceVarying indexed st (24 points, one per corner, when ``split``)."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    quads = [[q[0], *q[:0:-1]] for q in CUBE_QUADS] if left else CUBE_QUADS
    uv_index = [[u[0], *u[:0:-1]] for u in CUBE_UV_INDEX] if left else CUBE_UV_INDEX
    if split:
        mesh.CreatePointsAttr([CUBE_POINTS[i] for q in quads for i in q])
        mesh.CreateFaceVertexIndicesAttr(list(range(24)))
    else:
        mesh.CreatePointsAttr(CUBE_POINTS)
        mesh.CreateFaceVertexIndicesAttr([i for q in quads for i in q])
    mesh.CreateFaceVertexCountsAttr([4] * 6)
    if left:
        mesh.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
        "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
    )
    st.Set(CUBE_UV)
    st.SetIndices(Vt.IntArray([i for u in uv_index for i in u]))
    return mesh


def _y_up_cm_layout(path: Path) -> Path:
    """A Y-up, centimetre layout: /World/Props (translate, rotate, scale) with Crate and Box below."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    props = UsdGeom.Xform.Define(stage, "/World/Props")
    props.AddTranslateOp().Set(Gf.Vec3d(10.0, 50.0, -20.0))
    props.AddRotateXYZOp().Set(Gf.Vec3f(10.0, 30.0, 5.0))
    props.AddScaleOp().Set(Gf.Vec3f(20.0, 20.0, 20.0))
    crate = _define_cube(stage, "/World/Props/Crate", split=True)
    crate.AddTranslateOp().Set(Gf.Vec3d(0.5, 1.0, 0.0))
    box = _define_cube(stage, "/World/Props/Group/Box", left=True)
    box.AddScaleOp().Set(Gf.Vec3f(1.0, 2.0, 1.0))
    UsdGeom.Scope.Define(stage, "/World/Looks")
    stage.GetRootLayer().Save()
    return path


def _expected_world_points_z_up_m(path: Path, prim: str) -> np.ndarray:
    stage = Usd.Stage.Open(str(path))
    p = stage.GetPrimAtPath(prim)
    m = UsdGeom.XformCache(Usd.TimeCode.Default()).GetLocalToWorldTransform(p)
    world = [m.Transform(Gf.Vec3d(*q)) for q in UsdGeom.Mesh(p).GetPointsAttr().Get()]
    cm = np.array([[q[0], q[1], q[2]] for q in world])
    return 0.01 * np.column_stack([cm[:, 0], -cm[:, 2], cm[:, 1]])


def test_usd_mesh_is_read_in_world_space_z_up_metres(tmp_path):
    path = _y_up_cm_layout(tmp_path / "layout.usda")
    (crate,) = read_usd_meshes(path, "/World/Props/Crate")
    expected = _expected_world_points_z_up_m(path, "/World/Props/Crate")
    m = crate.mesh
    # 24 split points weld to the cube's 8 corners; each point follows its own corner.
    assert m.n_vertices == 8 and m.source.point_count == 24
    np.testing.assert_allclose(m.vertices[m.source.point_vertex], expected, atol=1e-9)
    assert m.is_watertight and m.volume == pytest.approx(0.2**3)
    assert m.source.usd.file == str(path) and m.source.usd.prim == "/World/Props/Crate"
    assert (m.source.usd.up_axis, m.source.usd.meters_per_unit) == ("Y", pytest.approx(0.01))
    st = m.source.primvar("st")
    assert st.interpolation == "faceVarying" and len(st.indices) == 24
    assert not crate.from_parent


def test_left_handed_usd_mesh_has_positive_volume_and_right_handed_source(tmp_path):
    path = _y_up_cm_layout(tmp_path / "layout.usda")
    (box,) = read_usd_meshes(path, "/World/Props/Group/Box")
    m = box.mesh
    assert m.n_vertices == 8 and m.is_watertight and m.volume == pytest.approx(2 * 0.2**3)
    np.testing.assert_array_equal(m.source.face_vertex_indices, np.ravel(CUBE_QUADS))
    np.testing.assert_array_equal(m.source.primvar("st").indices, np.ravel(CUBE_UV_INDEX))
    expected = _expected_world_points_z_up_m(path, "/World/Props/Group/Box")
    np.testing.assert_allclose(m.vertices[m.source.point_vertex], expected, atol=1e-9)


def test_usd_parent_prim_gives_one_object_per_mesh(tmp_path):
    _y_up_cm_layout(tmp_path / "layout.usda")
    scene = parse_scene(
        '[[objects]]\nmesh = { usd = "layout.usda", prim = "/World/Props" }\ndensity = 100\n'
        "color = [[1, 0, 0], [0, 1, 0]]\n"
        '[[objects]]\nname = "again"\nmesh = { usd = "layout.usda" }\n',
        file="s.toml",
        base_dir=tmp_path,
    )
    names = [o.name for o in scene.objects]
    assert names == ["Crate", "Box", "again_Crate", "again_Box"]
    assert [o.mesh.source.usd.prim for o in scene.objects] == [
        "/World/Props/Crate",
        "/World/Props/Group/Box",
    ] * 2
    assert [o.color for o in scene.objects[:2]] == [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0)]
    # Read once per file and prim: /World (the default prim) is read apart from /World/Props.
    assert scene.objects[0].mesh is not scene.objects[2].mesh
    twice = parse_scene(_obj('{ usd = "layout.usda" }') * 2, base_dir=tmp_path)
    assert twice.objects[0].mesh is twice.objects[2].mesh
    assert all(o.position == (0.0, 0.0, 0.0) and np.array_equal(o.rotation, np.eye(3)) for o in scene.objects)


def test_usd_mesh_names_are_made_unique(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "l.usda"))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    for parent in ("A", "B"):
        _define_cube(stage, f"/Root/{parent}/mesh")
    stage.GetRootLayer().Save()
    found = read_usd_meshes(tmp_path / "l.usda", "/Root")
    assert [u.name for u in found] == ["mesh", "mesh_1"]
    assert all(u.from_parent and u.root == "/Root" for u in found)


def test_usd_start_time_code_is_read(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "t.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetStartTimeCode(1001)
    mesh = _define_cube(stage, "/Cube")
    xf = mesh.AddTranslateOp()
    xf.Set(Gf.Vec3d(0, 0, 5), 1001)
    xf.Set(Gf.Vec3d(0, 0, 9), 1010)
    mesh.GetPointsAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*p) * 2 for p in CUBE_POINTS]), 1001)
    stage.GetRootLayer().Save()
    (cube,) = read_usd_meshes(tmp_path / "t.usda", "/Cube")
    np.testing.assert_allclose(cube.mesh.bounds, [[0, 0, 5], [2, 2, 7]])


def test_usd_in_the_scene_with_position_and_pinned_box_in_world(tmp_path):
    _y_up_cm_layout(tmp_path / "layout.usda")
    (obj,) = parse_scene(
        '[[objects]]\nmesh = { usd = "layout.usda", prim = "/World/Props/Crate" }\n'
        "pinned = { box = [[-10, -10, -10], [10, 10, 0.75]] }\nposition = [0, 0, 3]\n",
        file="s.toml",
        base_dir=tmp_path,
    ).objects
    assert obj.name == "Crate" and obj.position == (0.0, 0.0, 3.0)
    z = obj.mesh.vertices[:, 2]
    np.testing.assert_array_equal(obj.pinned, np.flatnonzero(z <= 0.75))
    assert 0 < len(obj.pinned) < 8


def _fail(text: str, tmp_path: Path) -> SceneError:
    with pytest.raises(SceneError) as info:
        parse_scene(text, file="scene.toml", base_dir=tmp_path)
    err = info.value
    assert "\n" not in str(err) and str(err).startswith("scene.toml: ")
    return err


def _obj(mesh: str, extra: str = "") -> str:
    return f"[[objects]]\nmesh = {mesh}\n{extra}"


@pytest.mark.parametrize(
    ("mesh", "key", "fragment"),
    [
        ('{ usd = "missing.usda" }', "usd", "not found"),
        ('{ usd = "garbage.usda" }', "usd", "cannot open"),
        ('{ usd = "layout.usda", prim = "/World/Nope" }', "prim", "no prim at /World/Nope"),
        ('{ usd = "layout.usda", prim = "World" }', "prim", "absolute prim path"),
        ('{ usd = "layout.usda", prim = "/World/Looks" }', "prim", "no Mesh at or below /World/Looks"),
        ('{ usd = "broken.usda", prim = "/Empty" }', "prim", "/Empty has no faces"),
        ('{ usd = "broken.usda", prim = "/NaN" }', "prim", "/NaN has 1 vertex with non-finite"),
        ('{ usd = "broken.usda", prim = "/Flat" }', "prim", "/Flat has a singular world transform"),
        ('{ usd = "broken.usda", prim = "/Two" }', "prim", "/Two has a face with 2 corners"),
        ('{ usd = "broken.usda" }', "prim", "no defaultPrim"),
        ('{ usd = "layout.usda", prim = 3 }', "prim", "must be a prim path string"),
        ('{ usd = "layout.usda", path = "a.obj" }', "path", "give one of"),
        ('{ usd = "layout.usda", prims = "/World" }', "prims", "did you mean 'prim'"),
    ],
)
def test_usd_errors_name_the_key(tmp_path, mesh, key, fragment):
    _y_up_cm_layout(tmp_path / "layout.usda")
    (tmp_path / "garbage.usda").write_bytes(b"#usda 1.0\n(\n this is not usd {{{\n")
    stage = Usd.Stage.CreateNew(str(tmp_path / "broken.usda"))
    UsdGeom.Mesh.Define(stage, "/Empty").CreatePointsAttr(CUBE_POINTS)
    nan = _define_cube(stage, "/NaN")
    nan.GetPointsAttr().Set([(float("nan"), 0, 0), *CUBE_POINTS[1:]])
    _define_cube(stage, "/Flat").AddScaleOp().Set(Gf.Vec3f(1.0, 0.0, 1.0))
    two = UsdGeom.Mesh.Define(stage, "/Two")
    two.CreatePointsAttr(CUBE_POINTS[:3])
    two.CreateFaceVertexCountsAttr([3, 2])
    two.CreateFaceVertexIndicesAttr([0, 1, 2, 0, 1])
    stage.GetRootLayer().Save()
    err = _fail(_obj(mesh), tmp_path)
    assert err.key == f"objects[0].mesh.{key}" and fragment in err.message, str(err)
    if key == "usd" and "missing" in mesh:
        assert str(tmp_path / "missing.usda") in err.message


def test_copies_of_a_parent_prim_are_refused(tmp_path):
    _y_up_cm_layout(tmp_path / "layout.usda")
    err = _fail(
        _obj('{ usd = "layout.usda", prim = "/World" }', "copies = { count = [2, 1, 1], spacing = 1 }\n"),
        tmp_path,
    )
    assert err.key == "objects[0].copies" and "/World is a parent of 2 Mesh prims" in err.message


def test_density_on_an_open_usd_mesh_names_the_prim(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "open.usda"))
    m = UsdGeom.Mesh.Define(stage, "/Root/Sheet")
    m.CreatePointsAttr(CUBE_POINTS[:4])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    _define_cube(stage, "/Root/Cube")
    stage.GetRootLayer().Save()
    err = _fail(_obj('{ usd = "open.usda", prim = "/Root" }', "density = 10\n"), tmp_path)
    assert err.key == "objects[0].density" and "/Root/Sheet" in err.message


def test_instance_proxies_are_read_but_refused_in_an_over_layer(tmp_path):
    stage = Usd.Stage.CreateNew(str(tmp_path / "inst.usda"))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    _define_cube(stage, "/Proto/Cube")
    inst = UsdGeom.Xform.Define(stage, "/World/Inst").GetPrim()
    inst.GetReferences().AddInternalReference("/Proto")
    inst.SetInstanceable(True)
    stage.GetRootLayer().Save()
    (found,) = read_usd_meshes(tmp_path / "inst.usda", "/World")
    assert found.prim == "/World/Inst/Cube" and found.instance_proxy and found.mesh.n_vertices == 8
    err = _fail('[output]\nlayer = "over"\n' + _obj('{ usd = "inst.usda", prim = "/World" }'), tmp_path)
    assert err.key == "output.layer" and "instance proxy" in err.message


# ---------------------------------------------------------------------------
# color and [output]


def test_color_per_object_and_cycled_over_copies():
    scene = parse_scene(
        '[[objects]]\nmesh = { primitive = "box" }\ncolor = [0.1, 0.2, 0.3]\n'
        '[[objects]]\nmesh = { primitive = "box" }\ncopies = { count = [3, 1, 1], spacing = 2 }\n'
        "color = [[1, 0, 0], [0, 0, 1]]\n"
        '[[objects]]\nmesh = { primitive = "box" }\n'
    )
    assert [o.color for o in scene.objects] == [
        (0.1, 0.2, 0.3), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), None,
    ]  # fmt: skip


@pytest.mark.parametrize(
    ("color", "key", "fragment"),
    [
        ("[1, 0]", "objects[0].color", "[r, g, b]"),
        ("[1, 0, 2]", "objects[0].color[2]", "in [0, 1]"),
        ("[[1, 0, 0], [0, 1]]", "objects[0].color[1]", "[r, g, b]"),
        ('"red"', "objects[0].color", "[r, g, b]"),
        ("[]", "objects[0].color", "[r, g, b]"),
    ],
)
def test_bad_colors(tmp_path, color, key, fragment):
    err = _fail(_obj('{ primitive = "box" }', f"color = {color}\n"), tmp_path)
    assert err.key == key and fragment in err.message


def test_output_table_reaches_the_scene(tmp_path):
    _y_up_cm_layout(tmp_path / "layout.usda")
    scene = parse_scene(
        '[output]\nstart_frame = 1001\nframe_step = 2\nup_axis = "Y"\nvelocities = false\n'
        'normals = true\nlayer = "over"\n' + _obj('{ usd = "layout.usda", prim = "/World/Props" }'),
        file="s.toml",
        base_dir=tmp_path,
    )
    o = scene.output
    assert (o.start_frame, o.frame_step, o.up_axis, o.velocities, o.normals, o.layer) == (
        1001, 2, "Y", False, True, "over",
    )  # fmt: skip
    assert parse_scene(_obj('{ primitive = "box" }')).output.layer == "full"


@pytest.mark.parametrize(
    ("output", "key", "fragment"),
    [
        ("frame_step = 0", "output.frame_step", ">= 1"),
        ("start_frame = 1.5", "output.start_frame", "integer"),
        ('up_axis = "X"', "output.up_axis", "one of"),
        ("velocities = 1", "output.velocities", "true or false"),
        ('layer = "under"', "output.layer", "one of"),
        ("fps = 24", "output.fps", "unknown key"),
        ('layer = "over"', "output.layer", "no object here has mesh = { usd"),
    ],
)
def test_bad_output_values(tmp_path, output, key, fragment):
    err = _fail(f"[output]\n{output}\n" + _obj('{ primitive = "box" }'), tmp_path)
    assert err.key == key and fragment in err.message


def test_over_layer_refuses_layouts_of_different_frames_and_shared_prims(tmp_path):
    _y_up_cm_layout(tmp_path / "y.usda")
    stage = Usd.Stage.CreateNew(str(tmp_path / "z.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    _define_cube(stage, "/Cube")
    stage.GetRootLayer().Save()
    over = '[output]\nlayer = "over"\n'
    crate = '{ usd = "y.usda", prim = "/World/Props/Crate" }'
    err = _fail(over + _obj(crate) + _obj('{ usd = "z.usda", prim = "/Cube" }'), tmp_path)
    assert err.key == "output.layer" and "Y up at 0.01" in err.message and "Z up at 1" in err.message
    err = _fail(over + _obj(crate) + _obj(crate), tmp_path)
    assert "objects[0] and objects[1] both read /World/Props/Crate" in err.message
    err = _fail(over + _obj(crate, "copies = { count = [2, 1, 1], spacing = 1 }\n"), tmp_path)
    assert "objects[0] has copies of /World/Props/Crate" in err.message
    # A primitive beside a USD object is fine.
    parse_scene(over + _obj(crate) + _obj('{ primitive = "box" }'), base_dir=tmp_path)


# ---------------------------------------------------------------------------
# The shipped layout


def test_props_layout_counts_in_and_out():
    found = {u.name: u.mesh for u in read_usd_meshes(SCENES / "props_layout.usda", "/World/Props")}
    assert list(found) == ["Crate", "Ball"]
    crate, ball = found["Crate"], found["Ball"]
    assert (crate.source.point_count, crate.n_vertices) == (8, 8)
    assert crate.source.primvar("st").interpolation == "faceVarying"
    assert len(crate.source.primvar("st").indices) == 24
    # 12 segments x 6 rings split at the seam and poles: 7 x 13 points, 6 x 12 + 2 welded.
    assert (ball.source.point_count, ball.n_vertices) == (91, 62)
    assert ball.source.primvar("st").interpolation == "vertex"
    assert all(m.is_watertight and m.volume > 0 and m.bounds[0, 2] > 0 for m in (crate, ball))


def test_props_scene_loads():
    scene = load_scene(SCENES / "props.toml")
    assert [o.name for o in scene.objects] == ["Crate", "Ball"]
    assert scene.output.layer == "over" and scene.output.start_frame == 1001
    assert scene.vertex_count == 8 + 62
    assert all(o.mesh.source.usd is not None for o in scene.objects)

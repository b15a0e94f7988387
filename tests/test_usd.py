"""Tests for shapematch_warp.usd: the streaming USD animation writer."""

from __future__ import annotations

import gc
import os

import numpy as np
import pytest
import trimesh
from pxr import Kind, Sdf, Tf, Usd, UsdGeom, UsdShade, UsdValidation, Vt

from shapematch_warp.errors import OutputError, SimulationError
from shapematch_warp.topology import Primvar, SourceTopology, UsdPrimRef
from shapematch_warp.usd import UsdAnimationWriter

FPS = 30.0
NUM_FRAMES = 5
GROUND_HEIGHT = -0.25  # [m]


def _meshes():
    """Two small meshes of different vertex counts: (name, points, faces)."""
    ball = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    box = trimesh.creation.box(extents=(1.0, 0.5, 0.25))
    box.apply_translation((2.0, 0.0, 0.0))
    return [("ball", ball.vertices, ball.faces), ("box", box.vertices, box.faces)]


def _frames(rest: np.ndarray, num_frames: int) -> list[np.ndarray]:
    """Float64 positions that are not exactly representable in float32, so the
    round trip checks the writer's conversion rather than the input's."""
    rng = np.random.default_rng(0)
    return [rest + 0.1 * f + rng.normal(scale=1e-3, size=rest.shape) for f in range(num_frames)]


def _write(path, *, num_frames=NUM_FRAMES, end_frame=10, ground=True, **kwargs):
    meshes = _meshes()
    rest = np.concatenate([points for _, points, _ in meshes])
    frames = _frames(rest, num_frames)
    with UsdAnimationWriter(path, fps=FPS, end_frame=end_frame, **kwargs) as writer:
        prim_paths = [writer.add_mesh(name, points, faces) for name, points, faces in meshes]
        ground_path = writer.add_ground(GROUND_HEIGHT, 5.0) if ground else None
        assert writer.num_vertices == len(rest)
        for frame, points in enumerate(frames):
            writer.write_frame(frame, points)
    return meshes, frames, prim_paths, ground_path


def _error_free_validation(stage: Usd.Stage) -> list[str]:
    """Runs every registered validator; returns the Error-severity messages."""
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert validators, "no validators registered"
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return [
        f"{e.GetIdentifier()}: {e.GetMessage()}"
        for e in errors
        if e.GetType() == UsdValidation.ValidationErrorType.Error
    ]


@pytest.mark.parametrize("suffix", [".usd", ".usdc", ".usda"])
def test_round_trip(tmp_path, suffix):
    path = tmp_path / f"anim{suffix}"
    meshes, frames, prim_paths, ground_path = _write(path)
    # Temporaries are gone; only the result is left.
    assert os.listdir(tmp_path) == [path.name]
    head = path.read_bytes()[:8]
    assert head.startswith(b"#usda" if suffix == ".usda" else b"PXR-USDC")

    stage = Usd.Stage.Open(str(path))
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/World")
    assert stage.GetDefaultPrim().GetTypeName() == "Xform"
    assert stage.GetTimeCodesPerSecond() == FPS
    assert stage.GetFramesPerSecond() == FPS
    assert stage.GetStartTimeCode() == 0
    # Lowered from end_frame=10 to the last frame written.
    assert stage.GetEndTimeCode() == NUM_FRAMES - 1
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z

    expected_times = [float(f) for f in range(NUM_FRAMES)]
    offset = 0
    assert Usd.ModelAPI(stage.GetDefaultPrim()).GetKind() == Kind.Tokens.assembly
    for (name, rest, faces), prim_path in zip(meshes, prim_paths, strict=True):
        # Each object is a component Xform named after it, its Mesh below.
        component = stage.GetPrimAtPath(prim_path).GetParent()
        assert component.GetPath() == Sdf.Path(f"/World/{name}") and component.GetTypeName() == "Xform"
        assert Usd.ModelAPI(component).GetKind() == Kind.Tokens.component
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim_path))
        assert mesh.GetPrim().GetTypeName() == "Mesh"
        assert mesh.GetDoubleSidedAttr().Get() is False  # both are closed
        assert mesh.GetDisplayColorPrimvar().GetInterpolation() == UsdGeom.Tokens.constant
        assert mesh.GetVelocitiesAttr().GetNumTimeSamples() == 0  # none given
        n = len(rest)

        counts, indices = mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr()
        assert counts.GetNumTimeSamples() == 0 and indices.GetNumTimeSamples() == 0
        np.testing.assert_array_equal(np.asarray(counts.Get()), np.full(len(faces), 3))
        np.testing.assert_array_equal(np.asarray(indices.Get()), np.asarray(faces).ravel())
        assert mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.rightHanded
        assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none

        points_attr, extent_attr = mesh.GetPointsAttr(), mesh.GetExtentAttr()
        assert points_attr.GetTypeName() == Sdf.ValueTypeNames.Point3fArray
        np.testing.assert_array_equal(np.asarray(points_attr.Get()), rest.astype(np.float32))
        assert points_attr.GetTimeSamples() == expected_times
        assert extent_attr.GetTimeSamples() == expected_times
        for frame, all_points in enumerate(frames):
            expected = all_points[offset : offset + n].astype(np.float32)
            got = np.asarray(points_attr.Get(frame))
            assert got.dtype == np.float32
            np.testing.assert_array_equal(got, expected)
            np.testing.assert_array_equal(
                np.asarray(extent_attr.Get(frame)), [expected.min(axis=0), expected.max(axis=0)]
            )
        offset += n

    ground = UsdGeom.Mesh(stage.GetPrimAtPath(ground_path))
    assert ground_path == "/World/Ground"
    assert ground.GetPrim().GetTypeName() == "Mesh"
    ground_points = np.asarray(ground.GetPointsAttr().Get())
    np.testing.assert_array_equal(ground_points[:, 2], np.float32(GROUND_HEIGHT))
    np.testing.assert_array_equal(np.abs(ground_points[:, :2]), 5.0)
    for attr in ground.GetPrim().GetAttributes():
        assert attr.GetNumTimeSamples() == 0, attr.GetName()


@pytest.mark.parametrize("suffix", [".usd", ".usda"])
def test_all_validators_pass(tmp_path, suffix):
    path = tmp_path / f"anim{suffix}"
    _write(path)
    with UsdAnimationWriter(tmp_path / "static.usd", fps=FPS, end_frame=0) as writer:
        _, points, faces = _meshes()[1]
        writer.add_static_mesh("collider", points, faces)
    for checked in (path, tmp_path / "static.usd"):
        assert _error_free_validation(Usd.Stage.Open(str(checked))) == []


def test_validation_harness_detects_errors():
    # Guards the test above against passing vacuously: a bare stage lacks
    # defaultPrim, upAxis and metersPerUnit, which validators must report.
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.Mesh.Define(stage, "/Mesh")
    assert len(_error_free_validation(stage)) >= 3


def test_names_are_valid_and_unique(tmp_path):
    _, points, faces = _meshes()[1]
    with UsdAnimationWriter(tmp_path / "names.usd", fps=FPS, end_frame=0) as writer:
        ground = writer.add_ground(0.0, 1.0)
        paths = [writer.add_mesh(name, points, faces) for name in ("ball", "ball", "my ball!", "Ground", "")]
        paths.append(writer.add_static_mesh("ball", points, faces))
    names = [Sdf.Path(p).name for p in [ground, paths[-1]]]
    names[1:1] = [Sdf.Path(p).GetParentPath().name for p in paths[:-1]]
    assert len(set(names)) == len(names)
    assert all(Tf.IsValidIdentifier(name) for name in names)
    assert names[:3] == ["Ground", "ball", "ball_1"]
    stage = Usd.Stage.Open(str(tmp_path / "names.usd"))
    assert [p.GetName() for p in stage.GetPrimAtPath("/World").GetChildren()] == names


@pytest.mark.parametrize("up_axis", ["Y", "Z"])
def test_ground_faces_up(tmp_path, up_axis):
    path = tmp_path / "ground.usda"
    with UsdAnimationWriter(path, fps=FPS, end_frame=0, up_axis=up_axis) as writer:
        writer.add_ground(0.5, 2.0)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == up_axis
    points = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Ground")).GetPointsAttr().Get())
    up = np.eye(3)["XYZ".index(up_axis)]
    np.testing.assert_array_equal(points @ up, 0.5)
    # Right-handed winding: the normal of the first corner points up.
    normal = np.cross(points[1] - points[0], points[2] - points[1])
    assert normal @ up > 0.0


def test_streams_to_disk_while_writing(tmp_path):
    path = tmp_path / "stream.usd"
    meshes = _meshes()
    rest = np.concatenate([points for _, points, _ in meshes])
    frames = _frames(rest, 20)
    # flush_bytes=1 saves after every frame, exercising the incremental path.
    with UsdAnimationWriter(path, fps=FPS, end_frame=19, flush_bytes=1, velocities=False) as writer:
        for name, points, faces in meshes:
            writer.add_mesh(name, points, faces)
        sizes = []
        for frame, points in enumerate(frames):
            writer.write_frame(frame, points)
            (temp,) = os.listdir(tmp_path)
            assert temp.startswith(".stream.usd.tmp-") and temp.endswith(".usd")
            sizes.append(os.path.getsize(tmp_path / temp))
        assert not path.exists()
    # Saves get rarer as the sample tables grow, but the file keeps growing.
    assert sizes == sorted(sizes) and len(set(sizes)) >= 5
    stage = Usd.Stage.Open(str(path))
    points_attr = UsdGeom.Mesh(stage.GetPrimAtPath("/World/box/box")).GetPointsAttr()
    assert points_attr.GetNumTimeSamples() == 20
    for frame, points in enumerate(frames):
        np.testing.assert_array_equal(np.asarray(points_attr.Get(frame)), points[-8:].astype(np.float32))


def test_exception_leaves_nothing(tmp_path):
    path = tmp_path / "out.usd"
    _, points, faces = _meshes()[0]
    with pytest.raises(KeyError), UsdAnimationWriter(path, fps=FPS, end_frame=10) as writer:
        writer.add_mesh("ball", points, faces)
        writer.write_frame(0, points)
        raise KeyError("simulated failure")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("suffix", [".usd", ".usda"])
def test_failed_run_keeps_existing_file(tmp_path, suffix):
    path = tmp_path / f"out{suffix}"
    path.write_bytes(b"previous result")
    _, points, faces = _meshes()[0]
    bad = points.copy()
    bad[3, 1] = np.nan
    with (
        pytest.raises(SimulationError, match="non-finite"),
        UsdAnimationWriter(path, fps=FPS, end_frame=10) as writer,
    ):
        writer.add_mesh("ball", points, faces)
        writer.write_frame(0, points)
        writer.write_frame(1, bad)
    assert path.read_bytes() == b"previous result"
    assert os.listdir(tmp_path) == [path.name]
    # A successful run replaces it.
    _write(path)
    assert Usd.Stage.Open(str(path)).GetPrimAtPath("/World/ball/ball").IsValid()
    assert os.listdir(tmp_path) == [path.name]


def test_abort_and_close_are_idempotent(tmp_path):
    path = tmp_path / "out.usd"
    writer = UsdAnimationWriter(path, fps=FPS, end_frame=0)
    assert len(os.listdir(tmp_path)) == 1
    writer.abort()
    writer.abort()
    writer.close()
    assert os.listdir(tmp_path) == []
    with pytest.raises(RuntimeError, match="closed"):
        writer.add_ground(0.0, 1.0)


def test_dropped_writer_removes_its_temp_file(tmp_path):
    writer = UsdAnimationWriter(tmp_path / "out.usd", fps=FPS, end_frame=0)
    assert len(os.listdir(tmp_path)) == 1
    del writer
    gc.collect()
    assert os.listdir(tmp_path) == []


def test_output_file_honours_umask(tmp_path):
    path = tmp_path / "out.usd"
    _write(path, ground=False)
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_missing_folder_fails_at_construction(tmp_path):
    with pytest.raises(OutputError, match="does not exist"):
        UsdAnimationWriter(tmp_path / "no" / "such" / "out.usd", fps=FPS, end_frame=1)
    with pytest.raises(OutputError, match="extension"):
        UsdAnimationWriter(tmp_path / "out.abc", fps=FPS, end_frame=1)
    with pytest.raises(OutputError, match="folder"):
        UsdAnimationWriter(tmp_path, fps=FPS, end_frame=1)
    assert os.listdir(tmp_path) == []


def test_invalid_use_is_rejected(tmp_path):
    _, points, faces = _meshes()[0]
    with pytest.raises(ValueError, match="fps"):
        UsdAnimationWriter(tmp_path / "a.usd", fps=0.0, end_frame=1)
    with pytest.raises(ValueError, match="end_frame"):
        UsdAnimationWriter(tmp_path / "a.usd", fps=FPS, start_frame=5, end_frame=1)
    with UsdAnimationWriter(tmp_path / "a.usd", fps=FPS, start_frame=1, end_frame=3) as writer:
        with pytest.raises(ValueError, match="faces"):
            writer.add_mesh("ball", points, faces.astype(float))
        with pytest.raises(ValueError, match="indices"):
            writer.add_mesh("ball", points[:5], faces)
        writer.add_mesh("ball", points, faces)
        with pytest.raises(ValueError, match="shape"):
            writer.write_frame(1, points[:-1])
        with pytest.raises(ValueError, match="outside"):
            writer.write_frame(0, points)
        writer.write_frame(2, points)
        with pytest.raises(ValueError, match="after frame"):
            writer.write_frame(2, points)
        with pytest.raises(RuntimeError, match="before the first"):
            writer.add_mesh("late", points, faces)
    stage = Usd.Stage.Open(str(tmp_path / "a.usd"))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1, 2)


# -- shot-ready output: sources, primvars, velocities, normals, axes, layers --


def _split_cube():
    """A unit cube as DCC tools export it: 6 quads over 24 points split at the UV seams.

    Returns (vertices [8, 3], triangles [12, 3], SourceTopology of 24 points).
    """
    corners = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=np.float64)
    quads = np.array([[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]])
    point_vertex = quads.ravel()  # each quad has its own 4 points
    indices = np.arange(24)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    st = Primvar(
        "st", "texCoord2f[]", np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float), "faceVarying", indices % 4
    )
    normals = Primvar(
        "normals",
        "normal3f[]",
        np.repeat(np.cross(*(corners[quads[:, k]] - corners[quads[:, 0]] for k in (1, 2))), 4, axis=0),
        "faceVarying",
    )
    source = SourceTopology(
        np.full(6, 4, np.int32), indices.astype(np.int32), point_vertex.astype(np.int32), (st, normals)
    )
    return corners, tris, source


def test_source_topology_primvars_and_hard_normals(tmp_path):
    corners, tris, source = _split_cube()
    path = tmp_path / "cube.usda"
    moved = corners * [1.0, 2.0, 1.0] + [0.0, 0.0, 3.0]  # stretched along y, lifted
    with UsdAnimationWriter(path, fps=FPS, end_frame=1) as writer:
        mesh_path = writer.add_mesh("cube", corners, tris, source=source)
        assert (writer.num_vertices, writer.num_points) == (8, 24)
        writer.write_frame(0, corners)
        writer.write_frame(1, moved, np.tile([0.0, 0.0, -1.0], (8, 1)))
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path))
    # The source's own topology, point for point.
    np.testing.assert_array_equal(mesh.GetFaceVertexCountsAttr().Get(), [4] * 6)
    np.testing.assert_array_equal(mesh.GetFaceVertexIndicesAttr().Get(), np.arange(24))
    np.testing.assert_array_equal(
        np.asarray(mesh.GetPointsAttr().Get(1)), moved[source.point_vertex].astype(np.float32)
    )
    np.testing.assert_array_equal(np.asarray(mesh.GetVelocitiesAttr().Get(1))[:, 2], -1.0)
    assert mesh.GetVelocitiesAttr().GetTimeSamples() == [1.0]
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert (
        st.GetInterpolation() == UsdGeom.Tokens.faceVarying
        and st.GetTypeName() == Sdf.ValueTypeNames.TexCoord2fArray
    )
    np.testing.assert_array_equal(st.ComputeFlattened()[5], (1.0, 0.0))
    # Hard edges stay hard: every corner's normal is its (axis-aligned) face's.
    assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.faceVarying
    n = np.asarray(mesh.GetNormalsAttr().Get(1))
    counts = (np.abs(n) > 0.999).sum(axis=1)
    np.testing.assert_array_equal(counts, 1)
    points = np.asarray(mesh.GetPointsAttr().Get(1)).reshape(6, 4, 3)
    centre = points.reshape(-1, 3).mean(axis=0)
    # Outward: each face's normal points away from the cube's centre.
    assert np.all(np.einsum("fj,fj->f", n.reshape(6, 4, 3)[:, 0], points.mean(axis=1) - centre) > 0)
    assert mesh.GetDoubleSidedAttr().Get() is False
    assert _error_free_validation(stage) == []


def test_smooth_vertex_normals_and_y_up(tmp_path):
    ball = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    x = ball.vertices + np.array([0.0, 0.0, 2.0])
    v = np.tile([1.0, 2.0, 3.0], (len(x), 1))
    path = tmp_path / "ball.usd"
    with UsdAnimationWriter(path, fps=FPS, end_frame=0, up_axis="Y", normals=True) as writer:
        writer.add_mesh("ball", x, ball.faces)
        writer.add_ground(0.0, 3.0)
        writer.write_frame(0, x, v)
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/ball/ball"))
    points = np.asarray(mesh.GetPointsAttr().Get(0))
    # Z up (x, y, z) is Y up (x, z, -y): the ball sits 2 m up the Y axis.
    np.testing.assert_array_equal(points, np.stack([x[:, 0], x[:, 2], -x[:, 1]], axis=1).astype(np.float32))
    np.testing.assert_array_equal(np.asarray(mesh.GetVelocitiesAttr().Get(0))[0], (1.0, 3.0, -2.0))
    assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.vertex
    n = np.asarray(mesh.GetNormalsAttr().Get(0))
    radial = (points - [0.0, 2.0, 0.0]) / np.linalg.norm(points - [0.0, 2.0, 0.0], axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", n, radial).min() > 0.99
    ground = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Ground")).GetPointsAttr().Get())
    np.testing.assert_array_equal(ground[:, 1], 0.0)
    assert _error_free_validation(stage) == []


def _layout(path, up_axis="Z", meters_per_unit=1.0):
    """A layout an artist might hand over: a moved parent, a cube with its own transform, a material."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, up_axis)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    props = UsdGeom.Xform.Define(stage, "/World/Props")
    props.AddTranslateOp().Set((10.0, 0.0, 0.0))
    crate = UsdGeom.Mesh.Define(stage, "/World/Props/Crate")
    crate.AddTranslateOp().Set((0.0, 5.0, 1.0))
    corners, _, source = _split_cube()
    crate.CreatePointsAttr(corners[source.point_vertex].astype(np.float32))
    crate.CreateFaceVertexCountsAttr(source.face_vertex_counts)
    crate.CreateFaceVertexIndicesAttr(source.face_vertex_indices)
    st = source.primvar("st")
    pv = UsdGeom.PrimvarsAPI(crate).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, "faceVarying")
    pv.Set(st.values.astype(np.float32))
    pv.SetIndices(Vt.IntArray(st.indices.tolist()))
    material = UsdShade.Material.Define(stage, "/World/Looks/Wood")
    UsdShade.MaterialBindingAPI.Apply(crate.GetPrim()).Bind(material)
    stage.Save()
    world_points = np.asarray(crate.GetPointsAttr().Get()) + np.array([10.0, 5.0, 1.0])
    return world_points, source


def test_animation_layer_composes_over_the_layout(tmp_path):
    layout = tmp_path / "layout.usda"
    world_points, source = _layout(layout)
    corners, tris, _ = _split_cube()
    rest = corners + np.array([10.0, 5.0, 1.0])
    ref = SourceTopology(
        source.face_vertex_counts, source.face_vertex_indices, source.point_vertex, source.primvars,
        UsdPrimRef(str(layout), "/World/Props/Crate"),
    )  # fmt: skip
    np.testing.assert_array_equal(rest[ref.point_vertex], world_points)
    frames = [rest + np.array([0.0, 0.0, -0.1 * f]) for f in range(3)]
    anim = tmp_path / "anim.usd"
    with UsdAnimationWriter(anim, fps=FPS, start_frame=1001, end_frame=1003, layer="over") as writer:
        writer.add_mesh("Crate", rest, tris, source=ref)
        for f, x in enumerate(frames):
            writer.write_frame(1001 + f, x, np.tile([0.0, 0.0, -6.0], (8, 1)))
    # The animation layer alone holds only overs.
    alone = Usd.Stage.Open(str(anim))
    assert all(p.GetSpecifier() == Sdf.SpecifierOver for p in alone.TraverseAll())
    # The layout's transforms stay the layout's: the points are the prim's local ones.
    assert not any(
        a.GetName().startswith("xformOp") for p in alone.TraverseAll() for a in p.GetAuthoredAttributes()
    )
    assert alone.GetDefaultPrim().GetPath() == Sdf.Path("/World")

    shot = Usd.Stage.CreateInMemory()
    # Same time codes per second as the animation, or USD rescales its samples.
    shot.SetTimeCodesPerSecond(FPS)
    shot.GetRootLayer().subLayerPaths = [str(anim), str(layout)]
    crate = UsdGeom.Mesh(shot.GetPrimAtPath("/World/Props/Crate"))
    assert crate.GetPrim().IsDefined()
    # The artist's material, UVs and hierarchy are untouched.
    assert (
        UsdShade.MaterialBindingAPI(crate.GetPrim()).ComputeBoundMaterial()[0].GetPath()
        == "/World/Looks/Wood"
    )
    assert UsdGeom.PrimvarsAPI(crate).GetPrimvar("st").IsIndexed()
    assert shot.GetPrimAtPath("/World/Props").GetParent().GetPath() == Sdf.Path("/World")
    for f, x in enumerate(frames):
        t = Usd.TimeCode(1001 + f)
        to_world = np.asarray(UsdGeom.XformCache(t).GetLocalToWorldTransform(crate.GetPrim()))
        local = np.asarray(crate.GetPointsAttr().Get(t), dtype=np.float64)
        composed = local @ to_world[:3, :3] + to_world[3, :3]
        np.testing.assert_allclose(composed, x[ref.point_vertex], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(crate.GetVelocitiesAttr().Get(1002))[:, 2], -6.0)
    # The source had (hard) normals: recomputed per frame, outward, in the prim's primvars:normals.
    normals = UsdGeom.PrimvarsAPI(crate).GetPrimvar("normals")
    assert normals.GetInterpolation() == UsdGeom.Tokens.faceVarying and not normals.IsIndexed()
    n = np.asarray(normals.Get(1002)).reshape(6, 4, 3)
    faces = np.asarray(crate.GetPointsAttr().Get(1002))[np.asarray(ref.face_vertex_indices)].reshape(6, 4, 3)
    outward = faces.mean(axis=1) - faces.reshape(-1, 3).mean(axis=0)
    assert np.all(np.einsum("fj,fj->f", n[:, 0], outward) > 0.49)


def test_animation_layer_writes_in_the_layouts_frame(tmp_path):
    """A Y-up, centimetre layout gets its points back in Y up and centimetres."""
    layout = tmp_path / "layout.usda"
    _layout(layout, up_axis="Y", meters_per_unit=0.01)
    corners, tris, source = _split_cube()
    ref = SourceTopology(
        source.face_vertex_counts, source.face_vertex_indices, source.point_vertex, (),
        UsdPrimRef(str(layout), "/World/Props/Crate", "Y", 0.01),
    )  # fmt: skip
    anim = tmp_path / "anim.usda"
    with UsdAnimationWriter(anim, fps=FPS, end_frame=0, layer="over", up_axis="Y", meters_per_unit=0.01) as w:
        w.add_mesh("Crate", corners, tris, source=ref)
        w.write_frame(0, corners)
    stage = Usd.Stage.Open(str(anim))
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 0.01
    shot = Usd.Stage.CreateInMemory()
    shot.SetTimeCodesPerSecond(FPS)
    shot.GetRootLayer().subLayerPaths = [str(anim), str(layout)]
    crate = shot.GetPrimAtPath("/World/Props/Crate")
    to_world = np.asarray(UsdGeom.XformCache(0).GetLocalToWorldTransform(crate))
    local = np.asarray(crate.GetAttribute("points").Get(0), dtype=np.float64)
    expected = np.stack([corners[:, 0], corners[:, 2], -corners[:, 1]], axis=1)[ref.point_vertex] * 100.0
    np.testing.assert_allclose(local @ to_world[:3, :3] + to_world[3, :3], expected, atol=1e-4)


def test_animation_layer_follows_an_animated_layout_transform(tmp_path):
    """Where the layout moves a parent over time, each frame's local points undo that frame's transform."""
    layout = tmp_path / "layout.usda"
    _layout(layout)
    stage = Usd.Stage.Open(str(layout))
    translate = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Props")).GetOrderedXformOps()[0]
    for t in range(3):
        translate.Set((10.0 + t, 0.0, 0.0), t)
    stage.Save()
    corners, tris, source = _split_cube()
    ref = SourceTopology(
        source.face_vertex_counts, source.face_vertex_indices, source.point_vertex, (),
        UsdPrimRef(str(layout), "/World/Props/Crate"),
    )  # fmt: skip
    frames = [corners + np.array([0.0, 0.0, 2.0 - 0.5 * t]) for t in range(3)]
    anim = tmp_path / "anim.usd"
    with UsdAnimationWriter(anim, fps=FPS, end_frame=2, layer="over") as writer:
        writer.add_mesh("Crate", corners, tris, source=ref)
        for t, x in enumerate(frames):
            writer.write_frame(t, x)
    shot = Usd.Stage.CreateInMemory()
    shot.SetTimeCodesPerSecond(FPS)
    shot.GetRootLayer().subLayerPaths = [str(anim), str(layout)]
    crate = shot.GetPrimAtPath("/World/Props/Crate")
    for t, x in enumerate(frames):
        to_world = np.asarray(UsdGeom.XformCache(t).GetLocalToWorldTransform(crate))
        local = np.asarray(crate.GetAttribute("points").Get(t), dtype=np.float64)
        np.testing.assert_allclose(local @ to_world[:3, :3] + to_world[3, :3], x[ref.point_vertex], atol=1e-5)

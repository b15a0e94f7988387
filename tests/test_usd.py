"""Tests for shapematch_warp.usd: the streaming USD animation writer."""

from __future__ import annotations

import gc
import os

import numpy as np
import pytest
import trimesh
from pxr import Sdf, Tf, Usd, UsdGeom, UsdValidation

from shapematch_warp.errors import OutputError, SimulationError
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
    for (_, rest, faces), prim_path in zip(meshes, prim_paths, strict=True):
        assert Sdf.Path(prim_path).GetParentPath() == Sdf.Path("/World")
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim_path))
        assert mesh.GetPrim().GetTypeName() == "Mesh"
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
    names = [Sdf.Path(p).name for p in [ground, *paths]]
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
    with UsdAnimationWriter(path, fps=FPS, end_frame=19, flush_bytes=1) as writer:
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
    points_attr = UsdGeom.Mesh(stage.GetPrimAtPath("/World/box")).GetPointsAttr()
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
    assert Usd.Stage.Open(str(path)).GetPrimAtPath("/World/ball").IsValid()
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

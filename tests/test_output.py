"""The [output] settings of a run: frame range and step, velocities, up axis, file size."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from shapematch_warp import parse_scene, run_scene
from shapematch_warp.scene import OutputSettings

SCENE = """
[simulation]
fps = 30
substeps = 2
frames = 6

[ground]

[[objects]]
name = "ball"
mesh = { primitive = "icosphere", subdivisions = 1, radius = 0.5 }
position = [0, 0, 1.5]
velocity = [1, 0, 0]
"""


def _run(tmp_path, settings: OutputSettings | None = None, name="out.usd", text=SCENE):
    out = tmp_path / name
    scene = parse_scene(text)
    run_scene(scene, out, device="cpu", output_settings=settings)
    return Usd.Stage.Open(str(out)), scene


def test_start_frame_and_frame_step(tmp_path):
    stage, _ = _run(tmp_path, OutputSettings(start_frame=1001, frame_step=2))
    points = UsdGeom.Mesh(stage.GetPrimAtPath("/World/ball/ball")).GetPointsAttr()
    assert points.GetTimeSamples() == [1001.0, 1003.0, 1005.0, 1007.0]
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1001, 1007)
    # The same motion as an unstepped run from 0, frame for frame.
    full, _ = _run(tmp_path, name="full.usd")
    full_points = UsdGeom.Mesh(full.GetPrimAtPath("/World/ball/ball")).GetPointsAttr()
    for f in (0, 2, 4, 6):
        np.testing.assert_array_equal(points.Get(1001 + f), full_points.Get(f))


def test_velocities_are_what_the_solver_used(tmp_path):
    stage, _ = _run(tmp_path)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/ball/ball"))
    v = np.asarray(mesh.GetVelocitiesAttr().Get(3))
    # Falling freely for 3 frames at 30 fps: vz = -9.81 * 0.1 m/s, vx unchanged (1 m/s).
    np.testing.assert_allclose(v[:, 0], 1.0, atol=1e-4)
    np.testing.assert_allclose(v[:, 2], -9.81 * 3 / 30, atol=1e-3)
    # And they agree with the points they come with: x(4) - x(3) ≈ v h.
    x3, x4 = (np.asarray(mesh.GetPointsAttr().Get(t)) for t in (3, 4))
    np.testing.assert_allclose((x4 - x3)[:, 0] * 30, 1.0, atol=1e-3)

    none, _ = _run(tmp_path, OutputSettings(velocities=False), name="novel.usd")
    assert not UsdGeom.Mesh(none.GetPrimAtPath("/World/ball/ball")).GetVelocitiesAttr().HasAuthoredValue()


def test_y_up_rotates_the_whole_result(tmp_path):
    z_up, _ = _run(tmp_path, name="z.usd")
    y_up, _ = _run(tmp_path, OutputSettings(up_axis="Y"), name="y.usd")
    assert UsdGeom.GetStageUpAxis(y_up) == "Y" and UsdGeom.GetStageMetersPerUnit(y_up) == 1.0
    z = np.asarray(UsdGeom.Mesh(z_up.GetPrimAtPath("/World/ball/ball")).GetPointsAttr().Get(6))
    y = np.asarray(UsdGeom.Mesh(y_up.GetPrimAtPath("/World/ball/ball")).GetPointsAttr().Get(6))
    np.testing.assert_array_equal(y, np.stack([z[:, 0], z[:, 2], -z[:, 1]], axis=1))
    ground = np.asarray(UsdGeom.Mesh(y_up.GetPrimAtPath("/World/Ground")).GetPointsAttr().Get())
    np.testing.assert_array_equal(ground[:, 1], 0.0)


def test_colours_per_object_and_palette(tmp_path):
    text = (
        SCENE
        + """
[[objects]]
name = "red"
mesh = { primitive = "box" }
position = [3, 0, 1]
color = [1.0, 0.0, 0.0]
"""
    )
    stage, _ = _run(tmp_path, text=text)
    colour = {
        name: tuple(UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/{name}/{name}")).GetDisplayColorAttr().Get()[0])
        for name in ("ball", "red")
    }
    assert colour["red"] == (1.0, 0.0, 0.0)
    assert colour["ball"] != colour["red"] and max(colour["ball"]) > 0.0


@pytest.mark.parametrize("velocities", [True, False])
def test_output_size_per_vertex_frame(tmp_path, velocities):
    """Crate stores 12 bytes a point per sample (and 12 more for velocities), plus a fixed part."""
    text = SCENE.replace("frames = 6", "frames = 40")
    sizes = {}
    for frames in (20, 40):
        out = tmp_path / f"f{frames}.usd"
        settings = dataclasses.replace(OutputSettings(), velocities=velocities)
        run_scene(parse_scene(text), out, frames=frames, device="cpu", output_settings=settings)
        sizes[frames] = out.stat().st_size
    per_vertex_frame = (sizes[40] - sizes[20]) / (20 * 42)
    expected = 24.0 if velocities else 12.0
    assert expected <= per_vertex_frame <= expected * 1.25


def test_props_layout_round_trip(tmp_path):
    """scenes/props.toml as an animation layer over its layout: the props move, all else stays."""
    from pathlib import Path

    from pxr import Sdf, UsdShade

    from shapematch_warp import load_scene

    scenes = Path(__file__).resolve().parents[1] / "scenes"
    scene = load_scene(scenes / "props.toml")
    assert scene.output.layer == "over"
    anim, full = tmp_path / "anim.usd", tmp_path / "full.usd"
    run_scene(scene, anim, frames=12, device="cpu")
    run_scene(
        scene, full, frames=12, device="cpu", output_settings=dataclasses.replace(scene.output, layer="full")
    )
    alone = Usd.Stage.Open(str(anim))
    assert all(p.GetSpecifier() == Sdf.SpecifierOver for p in alone.TraverseAll())

    layout = Usd.Stage.Open(str(scenes / "props_layout.usda"))
    shot = Usd.Stage.CreateInMemory()
    shot.SetTimeCodesPerSecond(scene.simulation.fps)
    shot.GetRootLayer().subLayerPaths = [str(anim), str(scenes / "props_layout.usda")]
    reference = Usd.Stage.Open(str(full))
    start = scene.output.start_frame
    assert [p.GetPath() for p in shot.Traverse()] == [p.GetPath() for p in layout.Traverse()]
    for obj in scene.objects:
        prim = shot.GetPrimAtPath(obj.mesh.source.usd.prim)
        source = layout.GetPrimAtPath(obj.mesh.source.usd.prim)
        mesh = UsdGeom.Mesh(prim)
        # Topology, UVs and the material binding are the layout's.
        for name in ("faceVertexCounts", "faceVertexIndices", "primvars:st", "primvars:st:indices"):
            assert prim.GetAttribute(name).Get() == source.GetAttribute(name).Get(), name
        bound = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0].GetPath()
        assert bound == UsdShade.MaterialBindingAPI(source).ComputeBoundMaterial()[0].GetPath()
        assert bound != Sdf.Path.emptyPath
        # The composed world points are the simulation's (the full layer's), frame for frame.
        simulated = UsdGeom.Mesh(reference.GetPrimAtPath(f"/World/{obj.name}/{obj.name}")).GetPointsAttr()
        assert len(mesh.GetPointsAttr().Get(start)) == len(source.GetAttribute("points").Get())
        for t in (start, start + 12):
            to_world = np.asarray(UsdGeom.XformCache(t).GetLocalToWorldTransform(prim))
            local = np.asarray(mesh.GetPointsAttr().Get(t), dtype=np.float64)
            np.testing.assert_allclose(
                local @ to_world[:3, :3] + to_world[3, :3], simulated.Get(t), atol=1e-6
            )
        # At the start they are where the layout has them; by the end they have fallen.
        layout_world = np.asarray(UsdGeom.XformCache(start).GetLocalToWorldTransform(source))
        rest = np.asarray(source.GetAttribute("points").Get(), dtype=np.float64)
        np.testing.assert_allclose(
            simulated.Get(start), rest @ layout_world[:3, :3] + layout_world[3, :3], atol=1e-5
        )
        assert (
            np.asarray(simulated.Get(start + 12))[:, 2].mean()
            < rest.mean(axis=0)[2] + layout_world[3, 2] - 0.05
        )

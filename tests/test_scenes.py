"""The shipped scene files: each runs on the CPU and writes a sound USD animation.

Also guards the tuning of the demos: after their default frames, the objects
of the small scenes are back near their rest shapes (not sagging or turned
inside out), and none is below the ground.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from pxr import Kind, Usd, UsdGeom

from shapematch_warp.run import run_scene
from shapematch_warp.scene import OutputSettings
from shapematch_warp.scene_file import load_scene

SCENES = Path(__file__).resolve().parent.parent / "scenes"

# Frames each test run writes after frame 0: a few, to stay fast.
FRAMES = {
    "three_shapes": 8,
    "models_compared": 8,
    "many_bouncing": 3,
    "bar_clusters": 8,
    "plastic_drop": 8,
    "pile": 3,
    "stack": 8,
    "props": 8,
}


def test_every_shipped_scene_is_covered():
    # scenes/sweep_*.toml are sweep files (tests/test_sweep.py loads them).
    assert {p.stem for p in SCENES.glob("*.toml") if not p.stem.startswith("sweep_")} == set(FRAMES)


@pytest.mark.parametrize("name", sorted(FRAMES))
def test_scene_writes_a_sound_animation(tmp_path, name):
    scene = load_scene(SCENES / f"{name}.toml")
    frames = FRAMES[name]
    out = tmp_path / f"{name}.usd"
    # A full layer from frame 0 whatever the scene's [output] (tests/test_output.py has those).
    summary = run_scene(scene, out, frames=frames, device="cpu", output_settings=OutputSettings())
    assert summary.output == out and summary.frames == frames
    assert summary.objects == len(scene.objects) and summary.vertices == scene.vertex_count

    stage = Usd.Stage.Open(str(out))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, frames)
    assert stage.GetTimeCodesPerSecond() == scene.simulation.fps
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    world = stage.GetPrimAtPath("/World")
    assert Usd.ModelAPI(world).GetKind() == Kind.Tokens.assembly
    static = [p.GetName() for p in world.GetChildren() if p.IsA(UsdGeom.Mesh)]
    components = [p for p in world.GetChildren() if Usd.ModelAPI(p).GetKind() == Kind.Tokens.component]
    # Static meshes are the ground and the colliders; each object is a component with its mesh.
    assert sorted(static) == sorted(
        ["Ground"] * (scene.ground is not None) + [c.name for c in scene.colliders]
    )
    assert len(static) + len(components) == len(world.GetChildren())
    assert [p.GetName() for p in components] == [o.name for o in scene.objects]
    bodies = [UsdGeom.Mesh(p.GetChild(p.GetName())) for p in components]
    height = scene.ground.height if scene.ground is not None else -np.inf
    for mesh, obj in zip(bodies, scene.objects, strict=True):
        points = mesh.GetPointsAttr()
        assert points.GetTimeSamples() == list(range(frames + 1))
        source = obj.mesh.source
        corners = len(source.face_vertex_indices) if source is not None else 3 * obj.mesh.n_faces
        assert len(mesh.GetFaceVertexIndicesAttr().Get()) == corners
        x = np.stack([np.asarray(points.Get(t)) for t in range(frames + 1)])
        n = source.point_count if source is not None else obj.mesh.n_vertices
        assert x.shape == (frames + 1, n, 3)
        assert mesh.GetVelocitiesAttr().GetTimeSamples() == list(range(frames + 1))
        assert np.all(np.isfinite(x)), obj.name
        assert x[..., 2].min() >= height - 1e-5, obj.name


def test_many_bouncing_is_many_and_varied():
    scene = load_scene(SCENES / "many_bouncing.toml")
    assert len(scene.objects) >= 1000
    assert len({id(o.mesh) for o in scene.objects}) >= 3
    assert len({o.material.model for o in scene.objects}) >= 2
    assert len({o.name for o in scene.objects}) == len(scene.objects)


@pytest.mark.parametrize("name", ["three_shapes", "models_compared"])
def test_objects_keep_their_shape_after_the_default_run(name):
    """At the end of the run, every object is within 10% of its size of a rigid copy of its rest shape."""
    scene, _, xs = _run_default(name)
    assert min(x[:, 2].min() for x in xs) >= scene.ground.height - 1e-5
    for obj, x in zip(scene.objects, xs, strict=True):
        rest = obj.mesh.vertices * obj.scale
        a = rest - rest.mean(axis=0)
        b = x - x.mean(axis=0)
        # Best rotation onto the current shape (Kabsch), then the worst vertex's distance.
        u, _, vt = np.linalg.svd(b.T @ a)
        u[:, -1] *= np.sign(np.linalg.det(u @ vt))
        deviation = np.linalg.norm(b - a @ (u @ vt).T, axis=1).max()
        size = np.ptp(rest, axis=0).max()
        assert deviation < 0.1 * size, f"{obj.name}: {deviation / size:.3f} of its size off its rest shape"


def _run_default(name):
    scene = load_scene(SCENES / f"{name}.toml")
    model = scene.build(device="cpu")
    solver = scene.make_solver(model)
    try:
        state, contacts = model.state(), model.contacts()
        for _ in range(scene.simulation.frames):
            solver.advance(state, scene.simulation.substeps, contacts)
        x = state.positions()
    finally:
        solver.close()
    starts = model.host_object_vertex_start
    return scene, model, [x[starts[k] : starts[k + 1]] for k in range(model.object_count)]


def test_bar_clusters_bend_more_with_more_clusters():
    _scene, model, xs = _run_default("bar_clusters")
    groups = np.diff(model.host_object_group_start)
    assert list(groups) == [1, 2, 3, 8]
    # Tip sag below the clamped height (2 m, half thickness 0.1 m).
    sag = [2.0 - 0.1 - x[:, 2].min() for x in xs]
    assert all(b > 1.1 * a for a, b in itertools.pairwise(sag)), sag


def test_plastic_objects_keep_a_dent_that_elastic_ones_do_not():
    scene, _model, xs = _run_default("plastic_drop")
    height = {o.name: x[:, 2].max() - x[:, 2].min() for o, x in zip(scene.objects, xs, strict=True)}
    for kind in ("ball", "box", "clustered_ball"):
        elastic, plastic = height[f"elastic_{kind}"], height[f"plastic_{kind}"]
        assert plastic < 0.85 * elastic, (kind, elastic, plastic)

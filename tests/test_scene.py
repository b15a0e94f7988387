"""Tests for shapematch_warp.scene: parsing, defaults, copies, and every kind of bad input."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import trimesh

from shapematch_warp.builder import Clusters, ModelBuilder, Plasticity
from shapematch_warp.errors import SceneError
from shapematch_warp.scene import DEFAULT_STIFFNESS, GroundSettings, SimulationSettings
from shapematch_warp.scene_file import load_scene, parse_scene

BOX = '[[objects]]\nmesh = { primitive = "box" }\n'


def write(tmp_path, text: str, name: str = "scene.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_minimal_scene_defaults():
    scene = parse_scene(BOX)
    assert scene.simulation == SimulationSettings()
    s = scene.simulation
    assert (s.fps, s.substeps, s.frames, s.precision, s.polar) == (60.0, 8, 180, "float32", "svd64")
    assert s.dt == pytest.approx(1.0 / 480.0)
    assert scene.ground is None
    (obj,) = scene.objects
    assert obj.name == "box" and obj.key == "objects[0]"
    assert obj.mass == 1.0 and obj.density is None and obj.pinned is None
    assert obj.position == (0.0, 0.0, 0.0) and obj.scale == (1.0, 1.0, 1.0)
    assert obj.velocity == (0.0, 0.0, 0.0) and obj.angular_velocity == (0.0, 0.0, 0.0)
    np.testing.assert_array_equal(obj.rotation, np.eye(3))
    m = obj.material
    assert (m.model, m.stiffness, m.alpha, m.beta, m.damping) == ("linear", DEFAULT_STIFFNESS, None, 0.5, 0.0)


def test_full_scene_parses_every_key():
    scene = parse_scene(
        """
        [simulation]
        fps = 30
        substeps = 4
        frames = 12
        gravity = [0.0, -9.81, 0]
        precision = "float64"
        polar = "iterative"
        polar_iterations = 2

        [ground]
        height = -0.5
        restitution = 0.0
        friction = 1.5
        half_size = 7

        [collisions]
        thickness = 0.02
        restitution = 0.1
        friction = 0.9
        resolution = 20
        iterations = 3
        max_push_speed = 0.5

        [sleep]
        distance = 0.002
        time = 0.75

        [[objects]]
        name = "ball"
        mesh = { primitive = "icosphere", subdivisions = 1, radius = 0.25 }
        position = [1, 2, 3]
        rotation = [0, 0, 90]
        scale = [1, 2, 3]
        velocity = [0.5, 0, 0]
        angular_velocity = [0, 0, 1]
        density = 500.0
        model = "quadratic"
        alpha = 0.25
        beta = 1
        damping = 2
        pinned = { indices = [3, 1, 3] }
        """
    )
    s = scene.simulation
    assert (s.fps, s.substeps, s.frames, s.gravity) == (30.0, 4, 12, (0.0, -9.81, 0.0))
    assert (s.precision, s.polar, s.polar_iterations) == ("float64", "iterative", 2)
    assert scene.ground == GroundSettings(height=-0.5, restitution=0.0, friction=1.5, half_size=7.0)
    assert scene.ground_half_size() == 7.0
    c = scene.collisions
    assert (c.thickness, c.restitution, c.friction, c.resolution, c.iterations) == (0.02, 0.1, 0.9, 20, 3)
    assert c.max_push_speed == 0.5
    assert scene.build(device="cpu").collisions == c
    assert (scene.sleep.distance, scene.sleep.time) == (0.002, 0.75)
    assert scene.build(device="cpu").sleep == scene.sleep
    (obj,) = scene.objects
    assert obj.name == "ball" and obj.mesh.n_vertices == 42
    assert obj.position == (1.0, 2.0, 3.0) and obj.scale == (1.0, 2.0, 3.0)
    assert obj.velocity == (0.5, 0.0, 0.0) and obj.angular_velocity == (0.0, 0.0, 1.0)
    assert obj.mass is None and obj.density == 500.0
    m = obj.material
    assert (m.model, m.stiffness, m.alpha, m.beta, m.damping) == ("quadratic", None, 0.25, 1.0, 2.0)
    np.testing.assert_array_equal(obj.pinned, [1, 3])


def test_rotation_is_extrinsic_xyz_in_degrees():
    def rot(angles):
        return parse_scene(BOX + f"rotation = {angles}\n").objects[0].rotation

    np.testing.assert_allclose(rot([0, 0, 90]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rot([90, 0, 0]) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # X first, then Y (fixed axes): y -> z by Rx(90), then z -> x by Ry(90).
    np.testing.assert_allclose(rot([90, 90, 0]) @ [0, 1, 0], [1, 0, 0], atol=1e-12)
    a, b, c = 10.0, -35.0, 120.0
    r = rot([a, b, c])
    expected = rot([0, 0, c]) @ rot([0, b, 0]) @ rot([a, 0, 0])
    np.testing.assert_allclose(r, expected, atol=1e-12)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)


def test_copies_grid_names_and_positions():
    scene = parse_scene(
        '[[objects]]\nname = "b"\nmesh = { primitive = "box" }\nposition = [1, 0, 5]\n'
        "copies = { count = [2, 3, 2], spacing = [1.0, 2.0, 3.0] }\n"
    )
    objs = scene.objects
    assert len(objs) == 12
    assert [o.name for o in objs[:3]] == ["b_0000", "b_0001", "b_0002"]
    assert objs[-1].name == "b_0011"
    # Number = i + nx (j + ny k).
    for n, o in enumerate(objs):
        i, j, k = n % 2, (n // 2) % 3, n // 6
        assert o.position == pytest.approx((1 + i * 1.0, j * 2.0, 5 + k * 3.0))
    # Copies share one mesh (the builder caches rest shapes by array identity).
    assert all(o.mesh is objs[0].mesh for o in objs)
    assert scene.vertex_count == 12 * 8


def test_copies_name_width_grows_past_10000():
    scene = parse_scene(BOX + "copies = { count = [101, 100, 1], spacing = 1 }\n")
    assert scene.objects[0].name == "box_00000" and scene.objects[-1].name == "box_10099"


def test_copies_jitter_and_random_rotation_are_seeded():
    def text(extra):
        return BOX + f"copies = {{ count = [5, 4, 1], spacing = 2, jitter = [0.1, 0.2, 0.0], {extra} }}\n"

    a = parse_scene(text("random_rotation = true, seed = 3")).objects
    b = parse_scene(text("random_rotation = true, seed = 3")).objects
    c = parse_scene(text("random_rotation = true, seed = 4")).objects
    pa = np.array([o.position for o in a])
    grid = np.array([[2.0 * (n % 5), 2.0 * (n // 5), 0.0] for n in range(20)])
    offset = pa - grid
    assert np.all(np.abs(offset) <= [0.1, 0.2, 0.0]) and np.abs(offset[:, :2]).max() > 0.05
    np.testing.assert_array_equal(pa, [o.position for o in b])
    assert not np.allclose(pa, [o.position for o in c])
    rots = np.array([o.rotation for o in a])
    np.testing.assert_allclose(
        rots @ rots.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (20, 3, 3)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(rots), 1.0)
    assert not np.allclose(rots[0], rots[1])
    np.testing.assert_array_equal(rots, [o.rotation for o in b])
    # Turning random rotation off keeps the same jitter.
    d = parse_scene(text("seed = 3")).objects
    np.testing.assert_array_equal(pa, [o.position for o in d])
    assert all(np.array_equal(o.rotation, np.eye(3)) for o in d)


def test_copies_of_two_tables_draw_different_numbers():
    entry = BOX + "copies = { count = [3, 1, 1], spacing = 1, jitter = 0.5 }\n"
    a, b = parse_scene(entry + entry).objects[:3], parse_scene(entry + entry).objects[3:]
    assert not np.allclose([o.position for o in a], [o.position for o in b])


def test_meshes_are_built_once_per_distinct_primitive():
    scene = parse_scene(
        '[[objects]]\nmesh = { primitive = "icosphere" }\n'
        '[[objects]]\nmesh = { primitive = "icosphere", radius = 0.5, subdivisions = 2 }\n'
        '[[objects]]\nmesh = { primitive = "icosphere", subdivisions = 1 }\n'
    )
    a, b, c = (o.mesh for o in scene.objects)
    assert a is b and a is not c


def test_mesh_file_relative_to_scene_and_loaded_once(tmp_path):
    (tmp_path / "meshes").mkdir()
    trimesh.creation.box(extents=(1, 2, 3)).export(tmp_path / "meshes" / "brick.obj")
    entry = '[[objects]]\nmesh = { path = "meshes/brick.obj" }\ndensity = 100\n'
    path = write(tmp_path, entry + entry)
    scene = load_scene(path)
    a, b = scene.objects
    assert a.name == "brick" and a.mesh is b.mesh and a.mesh.n_vertices == 8
    assert scene.file == str(path) and scene.path == path


def test_pinned_box_in_scaled_local_frame():
    text = (
        '[[objects]]\nmesh = { primitive = "box", subdivisions = 2 }\nscale = 2\nrotation = [90, 0, 0]\n'
        "pinned = { box = [[-2, -2, 0.9], [2, 2, 2]] }\n"
    )
    obj = parse_scene(text).objects[0]
    # Scaled, the box spans [-1, 1]; its top face (z = 1: 9 vertices) is pinned, rotation ignored.
    top = np.flatnonzero(np.isclose(obj.mesh.vertices[:, 2] * 2, 1.0))
    np.testing.assert_array_equal(obj.pinned, top)
    assert len(top) == 9


def test_ground_half_size_covers_objects():
    scene = parse_scene("[ground]\n" + BOX + "position = [4, -6, 1]\n")
    assert scene.ground_half_size() > 6.0 + math.sqrt(3) / 2


def test_build_makes_the_model():
    scene = parse_scene(
        "[ground]\nheight = 0.1\n"
        + BOX
        + 'name = "a"\nposition = [0, 0, 2]\nmass = 3\n'
        + "copies = { count = [3, 1, 1], spacing = 1.5 }\n"
        + '[[objects]]\nmesh = { primitive = "icosphere", subdivisions = 1 }\nmodel = "quadratic"\n'
        + "pinned = { indices = [0] }\n"
    )
    model = scene.build(device="cpu")
    assert model.object_count == 4 and model.vertex_count == 3 * 8 + 42
    assert model.object_names == ["a_0000", "a_0001", "a_0002", "icosphere"]
    assert model.ground.height == 0.1 and model.has_pins and model.precision == "float32"
    np.testing.assert_allclose(model.object_mass.numpy()[:3], 3.0)
    centres = [model.initial_positions[8 * k : 8 * k + 8].mean(0) for k in range(3)]
    np.testing.assert_allclose(centres, [[0, 0, 2], [1.5, 0, 2], [3, 0, 2]], atol=1e-12)
    assert scene.build(device="cpu", precision="float64").precision == "float64"
    with pytest.raises(ValueError, match="precision"):
        scene.build(device="cpu", precision="float16")


def test_builder_errors_become_scene_errors(monkeypatch):
    def reject(self, *args, name=None, **kwargs):
        raise ValueError(f"object {name!r}: not today")

    monkeypatch.setattr(ModelBuilder, "add_object", reject)
    scene = parse_scene(BOX, file="s.toml")
    with pytest.raises(SceneError) as info:
        scene.build(device="cpu")
    assert str(info.value) == "s.toml: objects[0]: object 'box': not today"


def test_scene_error_format():
    e = SceneError("scenes/x.toml", "objects[2].mass", "must be > 0 [kg],\n got -1")
    assert str(e) == "scenes/x.toml: objects[2].mass: must be > 0 [kg], got -1"
    assert (e.file, e.key) == ("scenes/x.toml", "objects[2].mass")
    assert str(SceneError("a.toml", None, "invalid TOML")) == "a.toml: invalid TOML"


# (id, scene text, key the message must name, fragment of the message). BOX is
# a valid object table; the cases add or replace one key.
BAD = [
    ("malformed-toml", "[simulation\nfps = 60\n" + BOX, None, "invalid TOML"),
    ("unknown-top-key", "title = 'x'\n" + BOX, "title", "unknown key"),
    ("unknown-simulation-key", "[simulation]\nfsp = 60\n" + BOX, "simulation.fsp", "did you mean 'fps'"),
    ("unknown-ground-key", "[ground]\nbounce = 0.2\n" + BOX, "ground.bounce", "unknown key"),
    ("unknown-object-key", BOX + "stifness = 1e4\n", "objects[0].stifness", "did you mean 'stiffness'"),
    (
        "unknown-mesh-key",
        '[[objects]]\nmesh = { primitive = "icosphere", radios = 1 }\n',
        "objects[0].mesh.radios",
        "did you mean 'radius'",
    ),
    (
        "unknown-mesh-path-key",
        '[[objects]]\nmesh = { path = "x.obj", scale = 2 }\n',
        "objects[0].mesh.scale",
        "unknown key",
    ),
    ("unknown-pinned-key", BOX + "pinned = { index = [0] }\n", "objects[0].pinned.index", "unknown key"),
    (
        "unknown-copies-key",
        BOX + "copies = { count = [2, 1, 1], spacing = 1, jiter = 0.1 }\n",
        "objects[0].copies.jiter",
        "did you mean 'jitter'",
    ),
    ("string-for-number", '[simulation]\nfps = "60"\n' + BOX, "simulation.fps", 'got string "60"'),
    ("bool-for-number", "[simulation]\nfps = true\n" + BOX, "simulation.fps", "got boolean true"),
    (
        "bool-for-integer",
        "[simulation]\nsubsteps = true\n" + BOX,
        "simulation.substeps",
        "must be an integer",
    ),
    (
        "float-for-integer",
        "[simulation]\nsubsteps = 8.5\n" + BOX,
        "simulation.substeps",
        "must be an integer",
    ),
    ("bool-for-mass", BOX + "mass = false\n", "objects[0].mass", "got boolean false"),
    ("string-in-vector", BOX + 'position = [0, "a", 0]\n', "objects[0].position[1]", "must be a number"),
    ("short-vector", BOX + "position = [0, 0]\n", "objects[0].position", "array of 3 numbers"),
    ("table-for-vector", BOX + "velocity = { x = 1 }\n", "objects[0].velocity", "got table"),
    ("negative-mass", BOX + "mass = -1\n", "objects[0].mass", "must be > 0 [kg], got -1"),
    ("zero-mass", BOX + "mass = 0\n", "objects[0].mass", "must be > 0 [kg]"),
    ("zero-density", BOX + "density = 0\n", "objects[0].density", "must be > 0 [kg/m³]"),
    ("negative-density", BOX + "density = -5.0\n", "objects[0].density", "got -5.0"),
    ("zero-substeps", "[simulation]\nsubsteps = 0\n" + BOX, "simulation.substeps", "must be >= 1"),
    ("zero-fps", "[simulation]\nfps = 0\n" + BOX, "simulation.fps", "must be > 0"),
    ("negative-fps", "[simulation]\nfps = -30\n" + BOX, "simulation.fps", "must be > 0"),
    ("negative-frames", "[simulation]\nframes = -1\n" + BOX, "simulation.frames", "must be >= 0"),
    (
        "nan-gravity",
        "[simulation]\ngravity = [0, 0, nan]\n" + BOX,
        "simulation.gravity[2]",
        "finite, got nan",
    ),
    ("inf-position", BOX + "position = [inf, 0, 0]\n", "objects[0].position[0]", "finite, got inf"),
    ("minus-inf-mass", BOX + "mass = -inf\n", "objects[0].mass", "finite"),
    ("nan-fps", "[simulation]\nfps = nan\n" + BOX, "simulation.fps", "finite"),
    ("nan-ground", "[ground]\nheight = nan\n" + BOX, "ground.height", "finite"),
    ("nan-stiffness", BOX + "stiffness = nan\n", "objects[0].stiffness", "finite"),
    (
        "nan-mesh-param",
        '[[objects]]\nmesh = { primitive = "icosphere", radius = nan }\n',
        "objects[0].mesh.radius",
        "finite",
    ),
    (
        "nan-spacing",
        BOX + "copies = { count = [2, 1, 1], spacing = nan }\n",
        "objects[0].copies.spacing",
        "finite",
    ),
    (
        "nan-pin-box",
        BOX + "pinned = { box = [[0, 0, nan], [1, 1, 1]] }\n",
        "objects[0].pinned.box[0][2]",
        "finite",
    ),
    ("mass-and-density", BOX + "mass = 1\ndensity = 1000\n", "objects[0].density", "not both"),
    ("stiffness-and-alpha", BOX + "stiffness = 1e4\nalpha = 0.1\n", "objects[0].alpha", "not both"),
    ("unknown-model", BOX + 'model = "elastic"\n', "objects[0].model", '"rigid", "linear", "quadratic"'),
    ("unknown-fit", BOX + 'fit = "mueller"\n', "objects[0].fit", '"conservative", "mueller2005"'),
    (
        "unknown-pin",
        BOX + 'pinned = { indices = [0] }\npin = "hinge"\n',
        "objects[0].pin",
        '"clamp", "point"',
    ),
    ("pin-without-pinned", BOX + 'pin = "point"\n', "objects[0].pin", "give pinned"),
    ("beta-above-one", BOX + "beta = 1.5\n", "objects[0].beta", "must be in [0, 1], got 1.5"),
    ("beta-negative", BOX + "beta = -0.1\n", "objects[0].beta", "must be in [0, 1]"),
    ("alpha-zero", BOX + "alpha = 0\n", "objects[0].alpha", "must be > 0"),
    ("alpha-above-one", BOX + "alpha = 1.5\n", "objects[0].alpha", "(0, 1]"),
    ("negative-stiffness", BOX + "stiffness = -5\n", "objects[0].stiffness", "must be >= 0"),
    ("negative-damping", BOX + "damping = -1\n", "objects[0].damping", "must be >= 0 [1/s]"),
    ("restitution-above-one", "[ground]\nrestitution = 1.2\n" + BOX, "ground.restitution", "[0, 1]"),
    ("restitution-negative", "[ground]\nrestitution = -0.1\n" + BOX, "ground.restitution", "[0, 1]"),
    ("negative-friction", "[ground]\nfriction = -1\n" + BOX, "ground.friction", "must be >= 0"),
    ("zero-half-size", "[ground]\nhalf_size = 0\n" + BOX, "ground.half_size", "must be > 0"),
    ("zero-scale", BOX + "scale = 0\n", "objects[0].scale", "must be > 0"),
    ("negative-scale-axis", BOX + "scale = [1, -1, 1]\n", "objects[0].scale[1]", "must be > 0"),
    (
        "pinned-index-out-of-range",
        BOX + "pinned = { indices = [0, 8] }\n",
        "objects[0].pinned.indices[1]",
        "out of range 0..7",
    ),
    (
        "pinned-index-negative",
        BOX + "pinned = { indices = [-1] }\n",
        "objects[0].pinned.indices[0]",
        "out of range",
    ),
    ("pinned-index-float", BOX + "pinned = { indices = [1.0] }\n", "objects[0].pinned.indices[0]", "integer"),
    ("pinned-empty", BOX + "pinned = { indices = [] }\n", "objects[0].pinned.indices", "non-empty"),
    ("pinned-nothing", BOX + "pinned = {}\n", "objects[0].pinned", "give indices"),
    (
        "pinned-both",
        BOX + "pinned = { indices = [0], box = [[0, 0, 0], [1, 1, 1]] }\n",
        "objects[0].pinned.box",
        "not both",
    ),
    (
        "pin-box-empty",
        BOX + "pinned = { box = [[2, 2, 2], [3, 3, 3]] }\n",
        "objects[0].pinned.box",
        "pins no vertex",
    ),
    (
        "pin-box-inverted",
        BOX + "pinned = { box = [[1, 1, 1], [0, 0, 0]] }\n",
        "objects[0].pinned.box",
        "minimum",
    ),
    ("pin-box-shape", BOX + "pinned = { box = [0, 0, 0] }\n", "objects[0].pinned.box", "two corners"),
    ("empty-objects", "objects = []\n", "objects", "no objects"),
    ("no-objects", "[simulation]\nfps = 30\n", "objects", "no objects"),
    ("objects-not-tables", "objects = 3\n", "objects", "array of tables"),
    ("objects-single-table", '[objects]\nmesh = { primitive = "box" }\n', "objects", "array of tables"),
    ("no-mesh", "[[objects]]\nmass = 1\n", "objects[0].mesh", "is required"),
    ("mesh-string", '[[objects]]\nmesh = "icosphere"\n', "objects[0].mesh", "must be a table"),
    ("mesh-empty", "[[objects]]\nmesh = {}\n", "objects[0].mesh", "give primitive"),
    (
        "mesh-primitive-and-path",
        '[[objects]]\nmesh = { primitive = "box", path = "a.obj" }\n',
        "objects[0].mesh.path",
        "not both",
    ),
    (
        "unknown-primitive",
        '[[objects]]\nmesh = { primitive = "cube" }\n',
        "objects[0].mesh.primitive",
        '"icosphere"',
    ),
    (
        "float-subdivisions",
        '[[objects]]\nmesh = { primitive = "icosphere", subdivisions = 2.0 }\n',
        "objects[0].mesh.subdivisions",
        "integer",
    ),
    (
        "too-many-subdivisions",
        '[[objects]]\nmesh = { primitive = "icosphere", subdivisions = 99 }\n',
        "objects[0].mesh.subdivisions",
        "in [0, 7]",
    ),
    (
        "bad-extents",
        '[[objects]]\nmesh = { primitive = "box", extents = [1, 0, 1] }\n',
        "objects[0].mesh.extents[1]",
        "must be > 0",
    ),
    (
        "torus-self-intersecting",
        '[[objects]]\nmesh = { primitive = "torus", major_radius = 0.1, minor_radius = 0.2 }\n',
        "objects[0].mesh",
        "minor_radius",
    ),
    ("mesh-file-missing", '[[objects]]\nmesh = { path = "nope.obj" }\n', "objects[0].mesh.path", "not found"),
    ("mesh-path-empty", '[[objects]]\nmesh = { path = "" }\n', "objects[0].mesh.path", "file path"),
    ("bad-precision", '[simulation]\nprecision = "float16"\n' + BOX, "simulation.precision", '"float32"'),
    ("bad-polar", '[simulation]\npolar = "qr"\n' + BOX, "simulation.polar", '"svd64"'),
    (
        "zero-polar-iterations",
        "[simulation]\npolar_iterations = 0\n" + BOX,
        "simulation.polar_iterations",
        ">= 1",
    ),
    ("empty-name", BOX + 'name = " "\n', "objects[0].name", "empty"),
    ("number-name", BOX + "name = 5\n", "objects[0].name", "must be a string"),
    (
        "copies-zero-count",
        BOX + "copies = { count = [0, 1, 1], spacing = 1 }\n",
        "objects[0].copies.count[0]",
        ">= 1",
    ),
    (
        "copies-int-count",
        BOX + "copies = { count = 10, spacing = 1 }\n",
        "objects[0].copies.count",
        "array of 3",
    ),
    ("copies-no-count", BOX + "copies = { spacing = 1 }\n", "objects[0].copies.count", "is required"),
    (
        "copies-no-spacing",
        BOX + "copies = { count = [2, 1, 1] }\n",
        "objects[0].copies.spacing",
        "is required",
    ),
    (
        "copies-negative-jitter",
        BOX + "copies = { count = [2, 1, 1], spacing = 1, jitter = -1 }\n",
        "objects[0].copies.jitter",
        ">= 0",
    ),
    (
        "copies-bool-rotation",
        BOX + "copies = { count = [2, 1, 1], spacing = 1, random_rotation = 1 }\n",
        "objects[0].copies.random_rotation",
        "true or false",
    ),
    (
        "copies-negative-seed",
        BOX + "copies = { count = [2, 1, 1], spacing = 1, seed = -1 }\n",
        "objects[0].copies.seed",
        ">= 0",
    ),
    (
        "copies-too-many",
        BOX + "copies = { count = [1000, 1000, 1000], spacing = 1 }\n",
        "objects[0].copies.count",
        "more than",
    ),
    ("copies-not-table", BOX + "copies = 3\n", "objects[0].copies", "must be a table"),
    ("second-object", BOX + BOX + "mass = -2\n", "objects[1].mass", "got -2"),
    (
        "unknown-clusters-key",
        BOX + "clusters = { cells = 0.2 }\n",
        "objects[0].clusters.cells",
        "unknown key",
    ),
    (
        "clusters-cell-and-count",
        BOX + "clusters = { cell = 0.2, count = [2, 1, 1] }\n",
        "objects[0].clusters",
        "exactly one",
    ),
    ("clusters-neither", BOX + "clusters = { overlap = 0.5 }\n", "objects[0].clusters", "exactly one"),
    ("clusters-zero-cell", BOX + "clusters = { cell = 0.0 }\n", "objects[0].clusters.cell", "got 0"),
    (
        "clusters-bad-count",
        BOX + "clusters = { count = [2, 0, 1] }\n",
        "objects[0].clusters.count[1]",
        ">= 1",
    ),
    (
        "clusters-overlap",
        BOX + "clusters = { cell = 0.2, overlap = 2 }\n",
        "objects[0].clusters.overlap",
        "got 2",
    ),
    (
        "plasticity-key",
        BOX + "plasticity = { yeld = 0.1 }\n",
        "objects[0].plasticity.yeld",
        "did you mean 'yield'",
    ),
    ("plasticity-negative", BOX + "plasticity = { creep = -1 }\n", "objects[0].plasticity.creep", "got -1"),
    ("plasticity-nan", BOX + "plasticity = { max = nan }\n", "objects[0].plasticity.max", "nan"),
    (
        "collisions-key",
        "[collisions]\niteration = 2\n" + BOX,
        "collisions.iteration",
        "did you mean 'iterations'",
    ),
    (
        "collisions-iterations-0",
        "[collisions]\niterations = 0\n" + BOX,
        "collisions.iterations",
        ">= 1, got 0",
    ),
    ("collisions-iterations-big", "[collisions]\niterations = 17\n" + BOX, "collisions.iterations", "<= 16"),
    (
        "collisions-push-speed-0",
        "[collisions]\nmax_push_speed = 0\n" + BOX,
        "collisions.max_push_speed",
        "> 0",
    ),
    (
        "collisions-push-speed-text",
        '[collisions]\nmax_push_speed = "fast"\n' + BOX,
        "collisions.max_push_speed",
        "number",
    ),
    (
        "collisions-iterations-float",
        "[collisions]\niterations = 1.5\n" + BOX,
        "collisions.iterations",
        "integer",
    ),
    (
        "collisions-resolution-big",
        "[collisions]\nresolution = 300\n" + BOX,
        "collisions.resolution",
        "<= 256",
    ),
    ("collisions-thickness", "[collisions]\nthickness = -0.1\n" + BOX, "collisions.thickness", "got -0.1"),
    ("sleep-key", "[sleep]\nspeed = 0.1\n" + BOX, "sleep.speed", "unknown key"),
    ("sleep-distance-0", "[sleep]\ndistance = 0\n" + BOX, "sleep.distance", "must be > 0 [m]"),
    ("sleep-time-negative", "[sleep]\ntime = -1\n" + BOX, "sleep.time", "got -1"),
    ("sleep-time-string", '[sleep]\ntime = "long"\n' + BOX, "sleep.time", "must be a number"),
]


@pytest.mark.parametrize(("text", "key", "fragment"), [c[1:] for c in BAD], ids=[c[0] for c in BAD])
def test_bad_input_is_one_line_naming_file_and_key(tmp_path, text, key, fragment):
    path = write(tmp_path, text)
    with pytest.raises(SceneError) as info:
        load_scene(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    if key is not None:
        assert info.value.key == key
        assert message.startswith(f"{path}: {key}: ")
    assert fragment in message


def test_clusters_and_plasticity_reach_the_model(tmp_path):
    text = (
        '[[objects]]\nmesh = { primitive = "box", subdivisions = 4 }\n'
        "clusters = { count = [2, 1, 1], overlap = 0.25 }\n"
        "plasticity = { yield = 0.1, creep = 5, max = 0.3 }\n"
    )
    scene = load_scene(write(tmp_path, text))
    (obj,) = scene.objects
    assert obj.clusters == Clusters(count=(2, 1, 1), overlap=0.25)
    assert obj.plasticity == Plasticity(yield_strain=0.1, creep=5.0, max_strain=0.3)
    model = scene.build(device="cpu")
    assert model.group_count == 2 and model.has_clusters and model.has_plasticity


def test_fit_and_pin_reach_the_model(tmp_path):
    text = (
        '[[objects]]\nmesh = { primitive = "box", subdivisions = 2 }\nmodel = "quadratic"\n'
        'fit = "mueller2005"\npinned = { indices = [0, 1, 2] }\n'
        '[[objects]]\nmesh = { primitive = "box", subdivisions = 2 }\n'
        'pinned = { indices = [0, 1, 2] }\npin = "point"\n'
    )
    scene = load_scene(write(tmp_path, text))
    a, b = scene.objects
    assert a.material.fit == "mueller2005" and a.pin == "clamp"
    assert b.material.fit == "conservative" and b.pin == "point"
    model = scene.build(device="cpu")
    assert model.has_mueller2005 and model.host_object_fit.tolist() == [1, 0]
    weights = model.group_pin_weight.numpy()
    assert weights[0] > 1e3 and weights[1] == 1.0


def test_bad_mesh_files(tmp_path):
    (tmp_path / "garbage.stl").write_bytes(b"\x00\x01 not a mesh \xff" * 7)
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (tmp_path / "folder.obj").mkdir()
    # trimesh raises on the garbage without charset_normalizer (a dependency of requests, which
    # ray brings) and returns an empty scene with it: either is a one-line refusal.
    for name, fragment in [
        ("garbage.stl", r"cannot read|contains no geometry"),
        ("points.obj", "no triangle faces"),
        ("folder.obj", "not a file"),
    ]:
        path = write(tmp_path, f'[[objects]]\nmesh = {{ path = "{name}" }}\n')
        with pytest.raises(SceneError) as info:
            load_scene(path)
        assert info.value.key == "objects[0].mesh.path", name
        assert re.search(fragment, str(info.value)) and "\n" not in str(info.value), name


def test_density_needs_a_closed_mesh(tmp_path):
    open_box = trimesh.creation.box()
    open_box.faces = open_box.faces[:-2]
    open_box.export(tmp_path / "open.obj")
    path = write(tmp_path, '[[objects]]\nmesh = { path = "open.obj" }\ndensity = 1000\n')
    with pytest.raises(SceneError, match=r"objects\[0\]\.density: needs a closed"):
        load_scene(path)
    # A mass is fine for the same mesh.
    path = write(tmp_path, '[[objects]]\nmesh = { path = "open.obj" }\nmass = 2\n')
    assert load_scene(path).objects[0].mass == 2.0


def test_unreadable_scene_files(tmp_path):
    with pytest.raises(SceneError, match="cannot read scene file"):
        load_scene(tmp_path / "missing.toml")
    with pytest.raises(SceneError, match="cannot read scene file"):
        load_scene(tmp_path)
    (tmp_path / "latin1.toml").write_bytes(b"# caf\xe9\n" + BOX.encode())
    with pytest.raises(SceneError, match="not a UTF-8 text file"):
        load_scene(tmp_path / "latin1.toml")

"""Static colliders: planes at any angle, spheres, boxes and triangle meshes."""

import math

import numpy as np
import pytest
import warp as wp

from shapematch_warp import Material, ModelBuilder, Solver
from shapematch_warp.meshes import make_primitive

wp.config.log_level = wp.LOG_WARNING

H = 1.0 / 480.0
THETA = math.radians(30.0)
DOWNHILL = -np.array([math.cos(THETA), 0.0, math.sin(THETA)])
NORMAL = np.array([-math.sin(THETA), 0.0, math.cos(THETA)])


def _box_on_ramp(friction, ramp="plane"):
    box = make_primitive("box", extents=[0.4, 0.4, 0.2], subdivisions=2)
    b = ModelBuilder()
    if ramp == "plane":
        b.add_plane((0.0, 0.0, 0.0), NORMAL, restitution=0.0, friction=friction)
    else:
        # The same slope as a triangle mesh: a 20 m x 4 m quad through the origin.
        u = -DOWNHILL * 10.0
        w = np.array([0.0, 2.0, 0.0])
        quad = np.array([-u - w, u - w, u + w, -u + w])
        b.add_mesh_collider(quad, np.array([[0, 1, 2], [0, 2, 3]]), restitution=0.0, friction=friction)
    c, s = math.cos(-THETA), math.sin(-THETA)
    rotation = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # box bottom parallel to the slope
    b.add_object(box.vertices, box.faces, Material(model="rigid", stiffness=1e5), position=0.1 * NORMAL,
                 rotation=rotation)  # fmt: skip
    model = b.finalize("cpu")
    return model, model.state(), Solver(model, H)


def _centroid(state):
    return state.positions().mean(axis=0)


@pytest.mark.parametrize("ramp", ["plane", "mesh"])
def test_friction_one_holds_an_object_on_a_30_degree_ramp(ramp):
    _, state, solver = _box_on_ramp(1.0, ramp)
    solver.advance(state, 240)  # 0.5 s to settle
    a = _centroid(state)
    solver.advance(state, 720)  # 1.5 s more
    b = _centroid(state)
    # tan 30° = 0.58 < 1: static friction. The contact vertices hold, but the
    # shape-matched block creeps ~0.7 mm/s (measured 1.0 mm over 1.5 s, plane
    # and mesh alike), against 3.7 m on a frictionless ramp in the same time.
    assert np.linalg.norm(b - a) < 2e-3, np.linalg.norm(b - a)


@pytest.mark.parametrize("ramp", ["plane", "mesh"])
def test_frictionless_ramp_slides_with_g_sin_theta(ramp):
    _, state, solver = _box_on_ramp(0.0, ramp)
    a = _centroid(state)
    solver.advance(state, 480)  # 1 s
    b = _centroid(state)
    travelled = float(np.dot(b - a, DOWNHILL))
    expected = 0.5 * 9.81 * math.sin(THETA) * 1.0**2
    assert abs(travelled / expected - 1.0) < 0.05, (travelled, expected)
    # It slides on the slope, neither sinking into it nor lifting off.
    assert abs(float(np.dot(b - a, NORMAL))) < 1e-3


def _drop_onto(add_collider, inside):
    ball = make_primitive("icosphere", subdivisions=2, radius=0.25)
    b = ModelBuilder()
    add_collider(b)
    for k in range(3):
        b.add_object(ball.vertices, ball.faces, Material(model="quadratic", stiffness=2e4, damping=1.0),
                     position=(0.3 * (k - 1), 0.1 * k, 1.5 + 0.6 * k), velocity=(0.0, 0.0, -3.0))  # fmt: skip
    model = b.finalize("cpu")
    state, contacts = model.state(), model.contacts()
    solver = Solver(model, H)
    deepest = 0.0
    for _ in range(120):
        solver.advance(state, 8, contacts)
        x = state.positions()
        assert np.all(np.isfinite(x))
        deepest = max(deepest, float(inside(x).max()))
    return deepest, x


def test_box_collider_stops_falling_objects():
    center, half = np.array([0.0, 0.0, 0.25]), np.array([1.0, 1.0, 0.25])
    deepest, x = _drop_onto(
        lambda b: b.add_box_collider(center, half, restitution=0.2, friction=0.5),
        lambda x: np.min(half - np.abs(x - center), axis=1),  # > 0 inside the box
    )
    assert deepest <= 1e-5
    assert x[:, 2].min() > 0.5 - 1e-4  # resting on top of the box, not fallen through


def test_sphere_collider_stops_falling_objects():
    deepest, _ = _drop_onto(
        lambda b: b.add_sphere_collider((0.0, 0.0, 0.0), 0.8, restitution=0.2, friction=0.5),
        lambda x: 0.8 - np.linalg.norm(x, axis=1),
    )
    assert deepest <= 1e-5


def test_collider_parameters_are_checked():
    b = ModelBuilder()
    with pytest.raises(ValueError, match="radius"):
        b.add_sphere_collider((0, 0, 0), -1.0)
    with pytest.raises(ValueError, match="normal"):
        b.add_plane((0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError, match="restitution"):
        b.add_box_collider((0, 0, 0), (1, 1, 1), restitution=2.0)
    with pytest.raises(ValueError, match="faces"):
        b.add_mesh_collider(np.zeros((3, 3)), np.array([[0, 1, 5]]))


def test_a_wall_standing_on_the_ground_has_no_seam_at_its_foot():
    # A very soft ball (stiffness 300) is thrown at another, which it presses
    # into a wall whose bottom face is at the ground's height. The contact
    # kernels see that wall doubled into the ground (builder._below_ground):
    # before, a vertex slid along the ground under the wall's foot, where it is
    # on the wall's bottom face at distance 0, and was never pushed out (43 mm
    # under the wall at 16 substeps).
    ball = make_primitive("icosphere", subdivisions=2, radius=0.15)
    b = ModelBuilder()
    b.set_ground(0.0, 0.0, 0.6)
    b.set_collisions(thickness=0.01, restitution=0.0, friction=0.6)
    b.add_box_collider((1.0, 0.0, 0.5), (0.1, 1.0, 0.5), friction=0.6, name="wall")
    soft = Material(model="quadratic", stiffness=300.0, beta=0.3, damping=3.0)
    b.add_object(ball.vertices, ball.faces, soft, position=(0.0, 0.0, 0.3), velocity=(10.0, 0.0, 0.0))
    b.add_object(ball.vertices, ball.faces, soft, position=(0.4, 0.02, 0.3))
    model = b.finalize("cpu")
    # The wall as given is what the USD writes.
    wall = model.collider_specs[0]
    np.testing.assert_array_equal(wall.position, [1.0, 0.0, 0.5])
    np.testing.assert_array_equal(wall.size, [0.1, 1.0, 0.5])
    state, contacts = model.state(), model.contacts()
    solver = Solver(model, 1.0 / 960, threads=1)
    deepest = 0.0
    for _ in range(60):  # 1 s
        solver.advance(state, 16, contacts)
        deepest = max(deepest, state.positions()[:, 0].max() - 0.9)
    assert deepest <= 0.01, deepest


def test_only_upright_boxes_on_the_ground_are_extended():
    from shapematch_warp.builder import _below_ground
    from shapematch_warp.kernels.static_contact import COLLIDER_BOX
    from shapematch_warp.model import Collider, Ground

    def box(center, half, rotation=None):
        rotation = np.eye(3) if rotation is None else rotation
        center, half = np.asarray(center, float), np.asarray(half, float)
        return Collider("b", COLLIDER_BOX, center, rotation, half, 0.0, 0.5)

    ground = Ground(0.5, 0.0, 0.5)
    pos, size = _below_ground(box([0, 0, 1.0], [1, 2, 0.5]), ground)  # on the ground
    np.testing.assert_allclose(pos, [0, 0, 0.5])
    np.testing.assert_allclose(size, [1, 2, 1.0])  # top at 1.5 as before, bottom at -0.5
    # On its side (local y vertical): its y half extent doubles.
    turned = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    pos, size = _below_ground(box([0, 0, 2.5], [1, 2, 0.5], turned), ground)
    np.testing.assert_allclose(pos, [0, 0, 0.5])
    np.testing.assert_allclose(size, [1, 4, 0.5])
    for c in (box([0, 0, 1.2], [1, 2, 0.5]), box([0, 0, 0.6], [1, 2, 0.5])):  # above, into the ground
        pos, size = _below_ground(c, ground)
        np.testing.assert_array_equal(pos, c.position)
        np.testing.assert_array_equal(size, c.size)
    tilted = box([0, 0, 1.0], [1, 2, 0.5], np.array([[1.0, 0, 0], [0, 0.8, -0.6], [0, 0.6, 0.8]]))
    np.testing.assert_array_equal(_below_ground(tilted, ground)[1], tilted.size)
    np.testing.assert_array_equal(_below_ground(box([0, 0, 1.0], [1, 2, 0.5]), None)[1], [1, 2, 0.5])


def _held_responses(first_z, second_z, second_v, friction=0.5, h=0.01):
    """Two ground responses of one vertex in one substep (the second one starting from what the first held).

    Returns (x, v, held) after each, float64, ground at z = 0.
    """
    from shapematch_warp.kernels.static_contact import collider_struct, static_response_func

    vec2, vec3 = wp.vec2d, wp.vec3d
    respond, _store = static_response_func(wp.float64, wp.float64, False, True, False)
    Colliders = collider_struct(wp.float64)
    colliders = Colliders()  # none: the ground alone (its arrays are not read)

    @wp.kernel(module="unique")
    def twice(pos: wp.array(dtype=vec3), vel: wp.array(dtype=vec3), out: wp.array(dtype=vec3),
              held_out: wp.array(dtype=vec2), colliders: Colliders):  # fmt: skip
        zero = wp.float64(0.0)
        x1, v1, held, _b1 = respond(
            pos[0], vel[0], vec3(zero), zero, zero, wp.float64(friction), colliders, wp.float64(1.0e30),
            wp.float64(h), vec2(zero),
        )  # fmt: skip
        x2, v2, held2, _b2 = respond(
            pos[1], vel[1], vec3(zero), zero, zero, wp.float64(friction), colliders, wp.float64(1.0e30),
            wp.float64(h), held,
        )  # fmt: skip
        out[0] = x1
        out[1] = v1
        out[2] = x2
        out[3] = v2
        held_out[0] = held
        held_out[1] = held2

    pos = wp.array([[0.0, 0.0, first_z], [0.0, 0.0, second_z]], dtype=vec3, device="cpu")
    vel = wp.array([[0.0, 0.0, -1.0], second_v], dtype=vec3, device="cpu")
    out = wp.zeros(4, dtype=vec3, device="cpu")
    held = wp.zeros(2, dtype=vec2, device="cpu")
    wp.launch(twice, dim=1, inputs=[pos, vel, out, held, colliders], device="cpu")
    return out.numpy(), held.numpy()


def test_a_vertex_pushed_out_earlier_in_the_substep_is_still_held_on_the_surface():
    # First response: 2 mm under the ground, pushed out (D = 2 mm, friction budget
    # 0.5 x 2 mm = 1 mm). Second: the vertex lies on the surface (not inside) and
    # slides at 0.05 m/s, 0.5 mm in the substep: the budget holds it (the
    # projections' and contact passes' responses of a collision substep).
    out, held = _held_responses(-2e-3, 0.0, [0.05, 0.0, 0.0])
    assert out[0][2] == 0.0 and out[1][2] == 0.0  # pushed out, the approach stopped
    np.testing.assert_allclose(held[0], [2e-3, 1e-3], rtol=1e-12)
    np.testing.assert_allclose(out[3], [0.0, 0.0, 0.0], atol=1e-15)  # stuck
    np.testing.assert_allclose(out[2], [-5e-4, 0.0, 0.0], rtol=1e-12)  # moved back by the 0.5 mm slide
    np.testing.assert_allclose(held[1], [2e-3, 5e-4], rtol=1e-12)  # what is left of the budget
    # Sliding faster than the budget: 2 mm in the substep, reduced by the 1 mm left.
    out, held = _held_responses(-2e-3, 0.0, [0.2, 0.0, 0.0])
    np.testing.assert_allclose(out[3], [0.1, 0.0, 0.0], rtol=1e-12)
    assert held[1][1] == 0.0
    # Farther above the surface than it was pushed (3 mm > 2 mm): it has left the contact.
    out, held = _held_responses(-2e-3, 3e-3, [0.05, 0.0, 0.0])
    np.testing.assert_allclose(out[3], [0.05, 0.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(held[1], held[0], rtol=1e-12)
    # The first response of a substep alone is the one of a Müller substep: a vertex
    # on the surface, not inside, is not touched.
    out, held = _held_responses(0.0, 0.0, [0.05, 0.0, 0.0])
    np.testing.assert_allclose(out[1], [0.0, 0.0, -1.0])
    np.testing.assert_allclose(out[3], [0.05, 0.0, 0.0])


def test_a_resting_soft_sphere_stops_chattering_on_a_bouncy_ground():
    # Müller's substep bounces a vertex only where its object's rigid motion is
    # faster than the bounce speed (kernels/shape_match.py, vertex_bounce_speed).
    # Every vertex bounced before: a soft sphere set down on ground of
    # restitution 0.4 kept its contact vertices chattering at 0.37 m/s through
    # its eighth second (scenes/three_shapes.toml's sphere: 0.38 m/s at 20 s).
    ball = make_primitive("icosphere", subdivisions=3, radius=0.5)
    b = ModelBuilder()
    b.set_ground(0.0, restitution=0.4, friction=0.5)
    material = Material(model="quadratic", stiffness=2e4, beta=0.5, damping=1.0)
    b.add_object(ball.vertices, ball.faces, material, position=(0.0, 0.0, 0.5))
    model = b.finalize("cpu")
    state, contacts = model.state(), model.contacts()
    solver = Solver(model, 1.0 / 480)
    solver.advance(state, 7 * 480, contacts)
    worst = 0.0
    for _ in range(8):
        solver.advance(state, 60, contacts)
        worst = max(worst, float(np.abs(state.v.numpy()).max()))
    assert worst < 0.05, worst

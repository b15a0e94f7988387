"""The substep of a collision scene: predict, then project (position-based).

A scene without object-object contacts takes Müller's substep
(``kernels/shape_match.py``): goals from the positions at the start of the
substep, then x += h v. With contacts, that substep dents resting contacts:
a contact push moves only the vertices that touch, the next substep's fit
turns the dent into a velocity back into the contact, and the contact makes
the dent again. A stack of boxes rests on dents that grow with its load (at
2 substeps, ~10 mm under 4 boxes, a joint so soft that the tower leans).

A collision substep of length h instead predicts the positions and then
projects them onto the shapes and the contacts in turn, so that the shape
match sees the contacts' pushes within the same substep and carries them to
the whole object:

1. :func:`predict_kernel`: x_old = x, v = keep v + h g, x = x + h v, then the
   ground and static colliders (the only place where they bounce). What of
   the new velocity the motion does not explain (a bounce, the stop of a
   push-out that must not become a velocity) is kept as ``v_extra``;
2. ``iterations`` times: the shape-matching kernel as a projection (no
   gravity, no damping: x += alpha_k (g(x) - x), with
   alpha_k = 1 - (1 - alpha)^(1/iterations), so that the projections
   together restore as much as one substep of alpha), then
   :func:`velocity_kernel` (v = (x - x_old) / h + v_extra and the ground and
   colliders again, without bounce), then the object-object contacts
   (``kernels/collide.py``), which read that velocity;
3. :func:`velocity_kernel` once more, without the colliders: the velocity of
   the substep is the motion it made, plus ``v_extra``.
"""

import functools

import warp as wp

from .contact import collider_struct, static_response_func
from .shape_match import REBASE_DISTANCE
from .types import types_for

# The bounce speed of the projections' collider passes: they never bounce
# (a bounce is decided once, on the prediction).
NO_BOUNCE = 1.0e30


@functools.cache
def predict_kernel(storage, compute, pins: bool, ground: bool, colliders: bool):
    """Returns the prediction kernel; launch with dim = objects of a shard.

    Per vertex: x_old = x, v = keep v + h g, x = x + h v, the ground and
    static colliders (with their bounce), and v_extra = v - (x - x_old) / h.
    Pinned vertices stay, at rest. With float32 storage the object's origin
    moves to its first vertex here when that is more than REBASE_DISTANCE
    radii away (x and x_old move with it).
    """
    st = types_for(storage)
    local = storage == wp.float32  # positions relative to each object's origin (State.origin)
    t = types_for(compute)
    scalar = compute
    vec3 = t.vec3
    static_response, store = static_response_func(scalar, storage, local, ground, colliders)
    Colliders = collider_struct(storage)

    @wp.kernel(enable_backward=False, module="unique")
    def predict(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        object_group_start: wp.array(dtype=wp.int32),
        group_quad_inv_size: wp.array(dtype=st.scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
        gravity: vec3,
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        static_colliders: Colliders,
        # Step:
        object_offset: int,
        h: scalar,
        object_keep: wp.array(dtype=st.scalar),
        bounce_speed: scalar,
        # State in/out:
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        origin: wp.array(dtype=wp.vec3d),
        # Out:
        x_old: wp.array(dtype=st.vec3),
        v_extra: wp.array(dtype=vec3),
    ):
        o = wp.tid() + object_offset
        start = object_vertex_start[o]
        end = object_vertex_start[o + 1]
        keep = scalar(object_keep[o])
        hg = h * gravity
        org = vec3(scalar(0.0))
        shift = vec3(scalar(0.0))
        if wp.static(local):
            # Keep the origin near the object (as the step kernel does without contacts).
            first = vec3(x[start])
            size = scalar(1.0) / scalar(group_quad_inv_size[object_group_start[o]])
            if wp.length(first) > scalar(REBASE_DISTANCE) * size:
                shift = first
                origin[o] = origin[o] + wp.vec3d(shift)
            org = vec3(origin[o])
        for i in range(start, end):
            xi = vec3(x[i]) - shift
            if wp.static(local):
                # Stored, so that x - x_old is exact for a vertex that does not move.
                x[i] = st.vec3(xi)
                xi = vec3(x[i])
            x_old[i] = st.vec3(xi)
            if wp.static(pins):
                if vertex_pinned[i] != wp.uint8(0):
                    # Kinematic: stays, at rest, whatever the colliders.
                    v[i] = st.vec3(st.scalar(0.0))
                    v_extra[i] = vec3(scalar(0.0))
                    continue
            vi = keep * vec3(v[i]) + hg
            xn = xi + h * vi
            if wp.static(ground or colliders):
                xn, vi = static_response(
                    xn, vi, org, ground_height, ground_restitution, ground_friction, static_colliders,
                    bounce_speed, h,
                )  # fmt: skip
            store(x, i, xn, org, ground_height)
            v_extra[i] = vi - (vec3(x[i]) - xi) / h
            v[i] = st.vec3(vi)

    return predict


@functools.cache
def velocity_kernel(storage, compute, pins: bool, ground: bool, colliders: bool):
    """Returns the kernel setting v = (x - x_old) / h + v_extra; launch with dim = objects of a shard.

    With ``ground`` or ``colliders`` it then applies them to (x, v), without
    bounce (the projections must not end inside them); not to pinned
    vertices (``pins``), which stay where they are.
    """
    st = types_for(storage)
    local = storage == wp.float32  # positions relative to each object's origin (State.origin)
    t = types_for(compute)
    scalar = compute
    vec3 = t.vec3
    static_response, store = static_response_func(scalar, storage, local, ground, colliders)
    Colliders = collider_struct(storage)

    @wp.kernel(enable_backward=False, module="unique")
    def velocity_from_motion(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        vertex_pinned: wp.array(dtype=wp.uint8),
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        static_colliders: Colliders,
        # Step:
        object_offset: int,
        h: scalar,
        # State in/out:
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        origin: wp.array(dtype=wp.vec3d),
        # The prediction's:
        x_old: wp.array(dtype=st.vec3),
        v_extra: wp.array(dtype=vec3),
    ):
        o = wp.tid() + object_offset
        start = object_vertex_start[o]
        end = object_vertex_start[o + 1]
        org = vec3(scalar(0.0))
        if wp.static(local):
            org = vec3(origin[o])
        inv_h = scalar(1.0) / h
        for i in range(start, end):
            xi = vec3(x[i])
            vi = (xi - vec3(x_old[i])) * inv_h + v_extra[i]
            touch = True
            if wp.static(pins):
                touch = vertex_pinned[i] == wp.uint8(0)
            if wp.static(ground or colliders):
                if touch:
                    xn, vn = static_response(
                        xi, vi, org, ground_height, ground_restitution, ground_friction, static_colliders,
                        scalar(NO_BOUNCE), h,
                    )  # fmt: skip
                    store(x, i, xn, org, ground_height)
                    vi = vn
            v[i] = st.vec3(vi)

    return velocity_from_motion

"""The substep of a collision scene: predict, then project (position-based).

A scene without object-object contacts takes Müller's substep
(``kernels/shape_match.py``): goals from the positions at the start of the
substep, then x += h v. With contacts, that substep dents resting contacts:
a push moves only the vertices that touch, the next fit turns the dent into a
velocity back into the contact, and a stack rests on dents that grow with its
load. A collision substep of length h instead predicts the positions and then
projects them onto the shapes and the contacts in turn, so that the shape
match sees the contacts' pushes within the same substep:

1. :func:`predict`: x_old = x, v = keep v + h g, x = x + h v, then the ground
   and static colliders, the only place in the substep where they bounce;
   what of a bounce's velocity the motion does not show is kept as
   ``v_extra`` (a contact that only stopped the vertex keeps nothing);
2. ``Collisions.iterations`` times: the shape-matching kernel as a projection
   (``StepFeatures.project``: x += alpha_k (g(x) - x) with
   alpha_k = 1 - (1 - alpha)^(1/iterations), so the projections together
   restore one substep's alpha; v = (x - x_old)/h + v_extra; the ground and
   colliders again, without bounce), then the contacts (``kernels/collide.py``);
3. :func:`finish_velocity`: the velocity of every object the contacts moved
   is the substep's motion, v = (x - x_old)/h + v_extra.

A vertex meets the ground and colliders several times in a substep; each
response starts from what the earlier ones held (``static_held``: the depth
pushed out so far and the friction left, ``kernels/static_contact.py``).
"""

import functools
from typing import TYPE_CHECKING

import warp as wp

from .collide import ContactFeatures, pair_count_func
from .shape_match import StepFeatures, rebase_func
from .static_contact import advance_func, collider_struct, static_response_func
from .types import compute_scalar, restricted, types_for

if TYPE_CHECKING:
    from ..model import Contacts, Model, State
    from ..solver import Shard, StepData


@functools.cache
def predict_kernel(storage, features: StepFeatures):
    """Returns the prediction kernel of a collision substep; launch with dim = objects of a shard.

    With float32 storage it first moves each object's origin along
    (``kernels/shape_match.py``, :data:`~.shape_match.REBASE_DISTANCE`), once
    per substep. Sleeping objects are skipped.
    """
    return _predict_kernel(
        storage, restricted(features, "ground", "colliders", "pins", "sleep", "accumulate64")
    )


@functools.cache
def _predict_kernel(storage, f: StepFeatures):
    st = types_for(storage)
    local = storage == wp.float32
    scalar = compute_scalar(storage, f.accumulate64)
    t = types_for(scalar)
    vec2, vec3 = t.vec2, t.vec3
    Colliders = collider_struct(storage)
    advance = advance_func(scalar, storage, local, f.ground, f.colliders)
    _respond, store = static_response_func(scalar, storage, local, f.ground, f.colliders)
    rebase = rebase_func(scalar)

    @wp.kernel(enable_backward=False, module="unique")
    def predict_positions(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        object_group_start: wp.array(dtype=wp.int32),
        group_quad_inv_size: wp.array(dtype=st.scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
        colliders: Colliders,
        # Solver:
        object_offset: int,
        h: scalar,
        gravity: vec3,
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        bounce_speed: scalar,
        object_keep: wp.array(dtype=st.scalar),
        # State in:
        asleep_in: wp.array(dtype=wp.int32),
        # State out:
        x_out: wp.array(dtype=st.vec3),
        v_out: wp.array(dtype=st.vec3),
        origin_out: wp.array(dtype=wp.vec3d),
        # Solver out:
        x_old: wp.array(dtype=st.vec3),
        v_extra: wp.array(dtype=vec3),
        static_held: wp.array(dtype=vec2),
    ):
        o = wp.tid() + object_offset
        if wp.static(f.sleep):
            if asleep_in[o] != 0:
                return
        start = object_vertex_start[o]
        end = object_vertex_start[o + 1]
        keep = scalar(object_keep[o])
        hg = h * gravity
        moved = vec3(scalar(0.0))
        org = vec3(scalar(0.0))
        if wp.static(local):
            moved = rebase(
                o, vec3(x_out[start]), scalar(group_quad_inv_size[object_group_start[o]]), origin_out
            )
            org = vec3(origin_out[o])
        for i in range(start, end):
            xi = vec3(x_out[i]) - moved
            if wp.static(local):
                # Stored, so that x - x_old is exact for a vertex that does not move.
                x_out[i] = st.vec3(xi)
                xi = vec3(x_out[i])
            x_old[i] = st.vec3(xi)
            if wp.static(f.pins):
                if vertex_pinned[i] != wp.uint8(0):
                    v_out[i] = st.vec3(storage(0.0))
                    v_extra[i] = vec3(scalar(0.0))
                    if wp.static(f.ground or f.colliders):
                        static_held[i] = vec2(scalar(0.0))
                    continue
            xn, vi, held, bounced = advance(
                xi, keep * vec3(v_out[i]) + hg, h, org, ground_height, ground_restitution, ground_friction,
                colliders, bounce_speed,
            )  # fmt: skip
            if wp.static(f.ground or f.colliders):
                static_held[i] = held
            store(x_out, i, xn, org, ground_height)
            # A bounce is kept as v_extra (the motion does not show it); a contact that
            # only stopped the vertex adds nothing: the substep's velocity is its motion.
            v_extra[i] = vec3(scalar(0.0))
            if bounced:
                v_extra[i] = vi - (vec3(x_out[i]) - xi) / h
            v_out[i] = st.vec3(vi)

    return predict_positions


def predict(
    m: "Model", state: "State", contacts: "Contacts", data: "StepData", shard: "Shard", *, record=False
):
    """Predicts the positions of the shard's objects: the first stage of a collision substep."""
    return wp.launch(
        predict_kernel(m.scalar, data.step_features),
        dim=shard.count,
        inputs=[
            m.object_vertex_start, m.object_group_start, m.group_quad_inv_size, m.vertex_pinned, m.colliders,
            shard.first, data.h, data.gravity, *data.ground, data.bounce_speed, data.object_keep,
            state.asleep,
        ],
        outputs=[state.x, state.v, state.origin, data.x_old, data.v_extra, data.static_held],
        device=m.device,
        record_cmd=record,
    )  # fmt: skip


@functools.cache
def velocity_kernel(storage, features: ContactFeatures):
    """Returns the kernel setting v = (x - x_old) / h + v_extra; launch with dim = objects of a shard.

    Only objects with contact pairs this substep are visited (the others'
    velocity is already that of the last projection, which nothing has moved
    since), and not sleeping ones (they stay still).
    """
    return _velocity_kernel(storage, restricted(features, "shards", "sleep", "accumulate64"))


@functools.cache
def _velocity_kernel(storage, f: ContactFeatures):
    st = types_for(storage)
    scalar = compute_scalar(storage, f.accumulate64)
    vec3 = types_for(scalar).vec3
    pair_count = pair_count_func(scalar, f.shards)

    @wp.kernel(enable_backward=False, module="unique")
    def velocity_from_motion(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        # Solver:
        object_offset: int,
        h: scalar,
        object_count: wp.array2d(dtype=scalar),
        x_old: wp.array(dtype=st.vec3),
        v_extra: wp.array(dtype=vec3),
        # State in:
        x_in: wp.array(dtype=st.vec3),
        asleep_in: wp.array(dtype=wp.int32),
        # State out:
        v_out: wp.array(dtype=st.vec3),
    ):
        o = wp.tid() + object_offset
        if pair_count(object_count, o) == scalar(0.0):
            return
        if wp.static(f.sleep):
            if asleep_in[o] != 0:
                return
        inv_h = scalar(1.0) / h
        for i in range(object_vertex_start[o], object_vertex_start[o + 1]):
            v_out[i] = st.vec3((vec3(x_in[i]) - vec3(x_old[i])) * inv_h + v_extra[i])

    return velocity_from_motion


def finish_velocity(
    m: "Model", state: "State", contacts: "Contacts", data: "StepData", shard: "Shard", *, record=False
):
    """Sets the velocity of the shard's objects the contacts moved to the motion of the substep."""
    return wp.launch(
        velocity_kernel(m.scalar, data.contact_features),
        dim=shard.count,
        inputs=[
            m.object_vertex_start,
            shard.first,
            data.h,
            data.contact.object_count,
            data.x_old,
            data.v_extra,
            state.x,
            state.asleep,
        ],
        outputs=[state.v],
        device=m.device,
        record_cmd=record,
    )

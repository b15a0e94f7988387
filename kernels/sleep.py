"""Sleeping: objects that stay still stop being simulated until a neighbour moves.

A scene with ``[sleep]`` (``Model.sleep``, :class:`shapematch_warp.model.Sleep`)
ends every substep with two launches over the objects:

1. :func:`measure_stillness`: an awake object is still while none of its
   vertices is farther than the sleep distance from where its still time
   began (``State.still_from``); its still time then grows by h. One that
   has moved farther starts its still time again from where it is now and,
   with object-object contacts, marks every object whose bounds are within
   its reach (``woken``): the contact reach, the sleep distance and twice
   its fastest vertex's motion in a substep, so that it wakes what it will
   touch before it touches it;
2. :func:`update_sleep`: a marked object wakes (awake, its still time
   restarts from where it is then: nothing falls asleep beside a moving
   object); an awake one still for the sleep time falls asleep, its
   velocity zeroed.

Two kernels, because every mark must be in before an object decides; each
writes only its own object's state, except the marks, which every writer
sets to the same value. Still is a displacement over a window, not a speed:
at rest a contact vertex can flicker for one substep at about twice g h and
back while its object stays put.

A sleeping object is skipped by the step kernel (``StepFeatures.sleep``: no
fit, no motion; its bounds and frame in ``Contacts`` stay those of its last
substep) and is anchored in the contacts (``kernels/collide.py``). Without
``[sleep]`` none of this is compiled or launched.
"""

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import warp as wp

from .collide import REACH
from .types import compute_scalar, types_for

if TYPE_CHECKING:
    from ..model import Contacts, Model, State
    from ..solver import Shard, StepData


@dataclass(frozen=True)
class SleepFeatures:
    """What the sleep kernels are compiled with.

    Attributes:
        collisions: objects collide (a moving object wakes the neighbours within its reach).
        accumulate64: float64 arithmetic on float32 storage.
    """

    collisions: bool = False
    accumulate64: bool = True


@functools.cache
def measure_kernel(storage, features: SleepFeatures):
    """Returns the kernel measuring each awake object's stillness; launch with dim = objects of a shard."""
    st = types_for(storage)
    scalar = compute_scalar(storage, features.accumulate64)
    vec3 = types_for(scalar).vec3
    collisions = features.collisions

    @wp.kernel(enable_backward=False, module="unique")
    def measure_stillness(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        sleep_distance: scalar,
        reach: scalar,
        # Solver:
        object_offset: int,
        h: scalar,
        # State in:
        x_in: wp.array(dtype=st.vec3),
        v_in: wp.array(dtype=st.vec3),
        asleep_in: wp.array(dtype=wp.int32),
        # Contacts in:
        bvh: wp.uint64,
        object_lower: wp.array(dtype=wp.vec3f),
        object_upper: wp.array(dtype=wp.vec3f),
        # State out:
        still_time_out: wp.array(dtype=wp.float32),
        still_from_out: wp.array(dtype=st.vec3),
        # Solver out:
        woken: wp.array(dtype=wp.int32),
    ):
        o = wp.tid() + object_offset
        if asleep_in[o] != 0:
            return
        start = object_vertex_start[o]
        end = object_vertex_start[o + 1]
        moved = scalar(0.0)
        fastest = scalar(0.0)  # squared; only the wake marks of a contact scene need it
        for i in range(start, end):
            moved = wp.max(moved, wp.length_sq(vec3(x_in[i]) - vec3(still_from_out[i])))
            if wp.static(collisions):
                fastest = wp.max(fastest, wp.length_sq(vec3(v_in[i])))
        moving = moved > sleep_distance * sleep_distance
        if moving:
            # Its still time starts again from here.
            still_time_out[o] = wp.float32(0.0)
            for i in range(start, end):
                still_from_out[i] = x_in[i]
        else:
            still_time_out[o] = still_time_out[o] + wp.float32(h)
        if wp.static(collisions):
            if moving:
                # Wake what it may reach before it has moved that far again.
                pad = wp.vec3f(wp.float32(reach + sleep_distance + scalar(2.0) * h * wp.sqrt(fastest)))
                query = wp.bvh_query_aabb(bvh, object_lower[o] - pad, object_upper[o] + pad)
                b = int(0)
                while wp.bvh_query_next(query, b):
                    if b != o:
                        woken[b] = 1  # every writer stores the same value

    return measure_stillness


@functools.cache
def update_kernel(storage):
    """Returns the kernel putting still objects to sleep and waking marked ones; dim = objects of a shard."""
    st = types_for(storage)

    @wp.kernel(enable_backward=False, module="unique")
    def update_sleep(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        sleep_time: wp.float32,
        # Solver:
        object_offset: int,
        # State in:
        x_in: wp.array(dtype=st.vec3),
        # State out:
        v_out: wp.array(dtype=st.vec3),
        asleep_out: wp.array(dtype=wp.int32),
        still_time_out: wp.array(dtype=wp.float32),
        still_from_out: wp.array(dtype=st.vec3),
        # Solver out:
        woken: wp.array(dtype=wp.int32),
    ):
        o = wp.tid() + object_offset
        if woken[o] != 0:
            # Woken (or, awake, kept awake: nothing falls asleep beside a moving object).
            # Its still time starts again, and from where it is now.
            woken[o] = 0
            asleep_out[o] = 0
            still_time_out[o] = wp.float32(0.0)
            for i in range(object_vertex_start[o], object_vertex_start[o + 1]):
                still_from_out[i] = x_in[i]
        elif asleep_out[o] == 0 and still_time_out[o] >= sleep_time:
            asleep_out[o] = 1
            for i in range(object_vertex_start[o], object_vertex_start[o + 1]):
                v_out[i] = st.vec3(st.scalar(0.0))

    return update_sleep


def measure_stillness(
    m: "Model", state: "State", contacts: "Contacts", data: "StepData", shard: "Shard", *, record=False
):
    """Measures how long each awake object of the shard has been still; marks what a moving one may reach."""
    scalar = data.compute
    reach = REACH * m.collisions.thickness if m.collisions is not None else 0.0
    c = contacts
    return wp.launch(
        measure_kernel(m.scalar, data.sleep_features),
        dim=shard.count,
        inputs=[
            m.object_vertex_start,
            scalar(m.sleep.distance),
            scalar(reach),
            shard.first,
            data.h,
            state.x,
            state.v,
            state.asleep,
            c.bvh.id if c.bvh is not None else 0,
            c.object_lower,
            c.object_upper,
        ],
        outputs=[state.still_time, state.still_from, data.woken],
        device=m.device,
        record_cmd=record,
    )


def update_sleep(
    m: "Model", state: "State", contacts: "Contacts", data: "StepData", shard: "Shard", *, record=False
):
    """Puts the shard's objects that stayed still to sleep and wakes the marked ones."""
    return wp.launch(
        update_kernel(m.scalar),
        dim=shard.count,
        inputs=[m.object_vertex_start, wp.float32(m.sleep.time), shard.first, state.x],
        outputs=[state.v, state.asleep, state.still_time, state.still_from, data.woken],
        device=m.device,
        record_cmd=record,
    )

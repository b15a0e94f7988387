"""Sleeping: objects that stay still stop being simulated until a neighbour moves.

A scene with ``[sleep]`` (``Model.sleep``, :class:`shapematch_warp.model.Sleep`)
ends every substep with two launches over the objects:

1. :func:`measure_kernel`: an awake object is still while none of its
   vertices is farther than the sleep distance from where its still time
   began (``State.still_from``); its still time then grows by h. One that
   has moved farther starts its still time again from where it is now and,
   with object-object contacts, marks every object whose bounds are within
   its reach (``woken``): the contact reach, the sleep distance and twice
   its fastest vertex's motion in a substep, so that it wakes what it will
   touch before it touches it, and marks again before it has moved that far;
2. :func:`update_kernel`: a marked object wakes (awake, its still time
   restarts: nothing falls asleep beside a moving object); an awake one
   still for the sleep time falls asleep, its velocity zeroed. A mark
   restarts the still time from where the object is then, not from where
   its last still time began: kept from there, an object that had crept
   most of the sleep distance was "moving" a few millimetres after the
   mark and marked its own neighbours, and the marks went round a pile
   (the 1000 objects of ``scenes/pile.toml``: 220 asleep at 10 s, over
   1800 wakes from the third second on; now all asleep from 9 s on).

Two kernels, because every mark must be in before an object decides; each
writes only its own object's state, except the marks, which every writer
sets to the same value.

Still is a displacement over a window, not a speed. Measured on the sphere
pile at 2 substeps (``tests/test_collisions.py``): at rest, a vertex
flickers for a substep at 0.16-0.18 m/s (about twice g h) and back, every
few substeps, while its object's centre moves 0.003 m/s. Against the
largest vertex speed, no threshold below those flickers let the pile
sleep; against 10 mm in 0.5 s, the pile of 16 spheres was asleep at 3 s in
8 of 8 jitter seeds at 2 substeps. A group that falls asleep only when all
its touching objects are still (tried: each object not yet still held its
neighbours awake) slept later, or not at all: one creeping sphere kept the
whole pile awake.

A sleeping object is skipped by the step kernel (``StepFeatures.sleep``: no
fit, no motion; its bounds and frame stay those of its last substep) and is
anchored in the contacts (``kernels/collide.py``): what rests on it is
held, and its vertices are not moved. Without ``[sleep]`` none of this is
compiled or launched.
"""

import functools

import warp as wp

from .types import types_for


@functools.cache
def measure_kernel(storage, compute, collisions: bool):
    """Returns the kernel measuring each awake object's stillness; launch with dim = objects of a shard."""
    st = types_for(storage)
    scalar = compute
    vec3 = types_for(compute).vec3

    @wp.kernel(enable_backward=False, module="unique")
    def measure_stillness(
        object_vertex_start: wp.array(dtype=wp.int32),
        object_offset: int,
        h: scalar,
        sleep_distance: scalar,
        reach: scalar,
        bvh: wp.uint64,
        object_lower: wp.array(dtype=wp.vec3f),
        object_upper: wp.array(dtype=wp.vec3f),
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        asleep: wp.array(dtype=wp.int32),
        still_time: wp.array(dtype=wp.float32),
        still_from: wp.array(dtype=st.vec3),
        woken: wp.array(dtype=wp.int32),
    ):
        o = wp.tid() + object_offset
        if asleep[o] != 0:
            return
        start = object_vertex_start[o]
        end = object_vertex_start[o + 1]
        moved = scalar(0.0)
        fastest = scalar(0.0)  # squared; only the wake marks of a contact scene need it
        for i in range(start, end):
            moved = wp.max(moved, wp.length_sq(vec3(x[i]) - vec3(still_from[i])))
            if wp.static(collisions):
                fastest = wp.max(fastest, wp.length_sq(vec3(v[i])))
        moving = moved > sleep_distance * sleep_distance
        if moving:
            # Its still time starts again from here.
            still_time[o] = wp.float32(0.0)
            for i in range(start, end):
                still_from[i] = x[i]
        else:
            still_time[o] = still_time[o] + wp.float32(h)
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
        object_vertex_start: wp.array(dtype=wp.int32),
        object_offset: int,
        sleep_time: wp.float32,
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        asleep: wp.array(dtype=wp.int32),
        still_time: wp.array(dtype=wp.float32),
        still_from: wp.array(dtype=st.vec3),
        woken: wp.array(dtype=wp.int32),
    ):
        o = wp.tid() + object_offset
        if woken[o] != 0:
            # Woken (or, awake, kept awake: nothing falls asleep beside a moving object).
            # Its still time starts again, and from where it is now.
            woken[o] = 0
            asleep[o] = 0
            still_time[o] = wp.float32(0.0)
            for i in range(object_vertex_start[o], object_vertex_start[o + 1]):
                still_from[i] = x[i]
        elif asleep[o] == 0 and still_time[o] >= sleep_time:
            asleep[o] = 1
            for i in range(object_vertex_start[o], object_vertex_start[o + 1]):
                v[i] = st.vec3(st.scalar(0.0))

    return update_sleep

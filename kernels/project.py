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
the whole object. ``Collisions.iterations`` times:

1. the shape-matching kernel with ``StepFeatures.project``: in the first
   projection it first predicts each object's vertices (x_old = x,
   v = keep v + h g, x = x + h v, then the ground and static colliders, the
   only place where they bounce; what of a bounce's velocity the motion
   does not explain is kept as ``v_extra``, and a contact that only stopped
   the vertex keeps nothing: the velocity is the motion); then
   x += alpha_k (g(x) - x), with
   alpha_k = 1 - (1 - alpha)^(1/iterations) so that the projections together
   restore as much as one substep of alpha, v = (x - x_old) / h + v_extra,
   and the ground and colliders again, without bounce;
2. the object-object contacts (``kernels/collide.py``), which read that
   velocity and move the vertices (and the ground and colliders again).

A vertex meets the ground and colliders several times in a substep; each
response starts from what the earlier ones held (``static_held``: the depth
pushed out so far and the friction left, ``kernels/contact.py``), so a vertex
pushed out in the prediction is still held by friction where a later
response finds it on the surface rather than inside.

Last, :func:`velocity_kernel` sets the velocity of every object the contacts
moved to the motion of the substep, v = (x - x_old) / h + v_extra.
"""

import functools

import warp as wp

from .collide import pair_count_func
from .types import types_for


@functools.cache
def velocity_kernel(storage, compute, shards: int, sleep: bool = False):
    """Returns the kernel setting v = (x - x_old) / h + v_extra; launch with dim = objects of a shard.

    Only objects with contact pairs this substep (``object_count``, summed
    over the shards) are visited: the others' velocity is already that of
    the last projection, which nothing has moved since. With ``sleep``, nor
    are sleeping objects (``asleep``): they stay still, and their x_old is
    from their last awake substep.
    """
    st = types_for(storage)
    t = types_for(compute)
    scalar = compute
    vec3 = t.vec3
    pair_count = pair_count_func(compute, shards)

    @wp.kernel(enable_backward=False, module="unique")
    def velocity_from_motion(
        object_vertex_start: wp.array(dtype=wp.int32),
        object_offset: int,
        h: scalar,
        object_count: wp.array2d(dtype=scalar),
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        x_old: wp.array(dtype=st.vec3),
        v_extra: wp.array(dtype=vec3),
        asleep: wp.array(dtype=wp.int32),
    ):
        o = wp.tid() + object_offset
        if pair_count(object_count, o) == scalar(0.0):
            return
        if wp.static(sleep):
            if asleep[o] != 0:
                return
        inv_h = scalar(1.0) / h
        for i in range(object_vertex_start[o], object_vertex_start[o + 1]):
            v[i] = st.vec3((vec3(x[i]) - vec3(x_old[i])) * inv_h + v_extra[i])

    return velocity_from_motion

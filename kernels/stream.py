"""A kernel that only streams the per-vertex arrays of a substep: the memory floor.

``shapematch bench`` runs it beside the solver: it reads x, v, q and m and
writes x and v once per vertex, which is the least traffic any substep of
the shape-matching scheme can have, so its throughput bounds the solver's.
"""

import functools

import warp as wp

from .types import types_for


@functools.cache
def stream_kernel(scalar):
    """Returns the streaming kernel for one precision; launch with dim = vertex count of a shard."""
    t = types_for(scalar)

    @wp.kernel(enable_backward=False, module="unique")
    def stream_vertices(
        # Model:
        vertex_rest: wp.array(dtype=t.vec3),
        vertex_mass: wp.array(dtype=scalar),
        # Step:
        vertex_offset: int,
        h: scalar,
        # State in/out:
        x: wp.array(dtype=t.vec3),
        v: wp.array(dtype=t.vec3),
    ):
        i = wp.tid() + vertex_offset
        vi = v[i] + vertex_mass[i] * vertex_rest[i]
        x[i] = x[i] + h * vi
        v[i] = vi

    return stream_vertices

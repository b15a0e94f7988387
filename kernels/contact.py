"""Contact responses, as Warp functions the substep kernel calls per vertex.

Contacts are position projections with a velocity response, applied after
the vertex update of every substep: nothing ends a substep inside a
collider, whatever the step length or speed (the student report's penalty
force let objects sink).
"""

import functools

import warp as wp

from .types import types_for


@functools.cache
def ground_response_func(scalar):
    """Returns ``ground(x, v, height, restitution, friction, bounce_speed) -> (x, v)``.

    A vertex below the plane z = height is put back on it (a position
    projection, so nothing sinks whatever the step). If it moves into the
    plane, its normal velocity is reflected with the restitution (zero when
    slower than ``bounce_speed``, so resting contact does not chatter), and
    its tangential velocity loses friction times the normal velocity change
    (Coulomb), stopping at zero rather than reversing.
    """
    vec3 = types_for(scalar).vec3

    @wp.func
    def ground(x: vec3, v: vec3, height: scalar, restitution: scalar, friction: scalar, bounce_speed: scalar):
        xo = x
        vo = v
        if x[2] < height:
            xo = vec3(x[0], x[1], height)
            vz = v[2]
            if vz < scalar(0.0):
                e = wp.where(-vz > bounce_speed, restitution, scalar(0.0))
                dv = -(scalar(1.0) + e) * vz
                vt = wp.sqrt(v[0] * v[0] + v[1] * v[1])
                keep_t = scalar(0.0)
                if vt > scalar(0.0):
                    keep_t = wp.max(scalar(0.0), scalar(1.0) - friction * dv / vt)
                vo = vec3(v[0] * keep_t, v[1] * keep_t, -e * vz)
        return xo, vo

    return ground

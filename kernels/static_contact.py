"""The ground and static colliders: Warp functions the substep kernels call per vertex.

A static contact is a position projection with a velocity response, applied
after every vertex update: nothing ends a substep inside a collider, at any
step length or speed. One response (:func:`contact_response_func`) serves the
ground and every collider (plane, sphere, box, triangle mesh); colliders
differ only in their signed distance (:func:`collider_distance_func`).
:func:`static_response_func` applies them all to a vertex and
:func:`advance_func` is the free update x + h v followed by them.
"""

import functools

import warp as wp

from .types import types_for

# Static collider kinds (``Colliders.kind``, ``Collider.kind``).
COLLIDER_PLANE = 0
COLLIDER_SPHERE = 1
COLLIDER_BOX = 2
COLLIDER_MESH = 3
# A bounce speed no contact reaches: the response stops the approach, never
# reflects it (a collision substep after its prediction, ``kernels/project.py``).
NO_BOUNCE = 1.0e30
COLLIDER_KINDS = {
    "plane": COLLIDER_PLANE,
    "sphere": COLLIDER_SPHERE,
    "box": COLLIDER_BOX,
    "mesh": COLLIDER_MESH,
}


@functools.cache
def collider_struct(scalar):
    """Returns the Warp struct type holding a batch's static colliders, arrays in ``scalar`` precision.

    Fields, each of shape [C]: ``kind`` (COLLIDER_*), ``position`` [m],
    ``rotation`` (world from local), ``size`` (sphere radius in x, box half
    extents [m], mesh search distance in x [m]), ``mesh`` (``wp.Mesh`` id or
    0), ``material`` (restitution, friction, unused), and ``lower``/``upper``
    [m], a world box outside which no point touches the collider.
    """
    t = types_for(scalar)

    @wp.struct
    class Colliders:
        kind: wp.array(dtype=wp.int32)
        position: wp.array(dtype=t.vec3)
        rotation: wp.array(dtype=t.mat33)
        size: wp.array(dtype=t.vec3)
        mesh: wp.array(dtype=wp.uint64)
        material: wp.array(dtype=t.vec3)
        lower: wp.array(dtype=t.vec3)
        upper: wp.array(dtype=t.vec3)

    return Colliders


@functools.cache
def contact_response_func(scalar):
    """Returns one static contact's response of a vertex.

    ``respond(x, v, n, phi, restitution, friction, bounce_speed, h, held) -> (x, v, held, bounced)``.

    ``x`` is the vertex after its update x_old + h v, ``phi`` its signed
    distance to the collider (< 0 inside) and ``n`` the collider's outward
    normal there. ``held`` = (D, B) [m] is what the vertex's static contacts
    did earlier in the same substep: D the depth they pushed it out by, B the
    friction they may still remove (see :func:`touches_func`); (0, 0) for the
    first response of a substep:

    - position: pushed out by -phi along n where phi < 0 (a projection: no
      sinking); D += -phi;
    - friction (Coulomb, in position form): a push of depth d is a normal
      velocity change of d/h, so it adds friction x d to B, and the
      tangential velocity is reduced by up to B/h (stopping at zero, never
      reversing; B keeps what is left), the position following the reduced
      velocity, so a vertex held by static friction does not creep. The
      budget is the substep's, not one response's: a collision substep
      responds several times (``kernels/project.py``), and a vertex pushed
      out earlier in it is still held where a later response finds it on
      the surface;
    - normal velocity: where phi < 0, reflected with the restitution when
      moving in faster than ``bounce_speed`` (``bounced``: it came out moving
      away), else zeroed, so resting contact does not chatter.

    On a slope of angle θ, each substep's gravity h g sin θ tangential against
    a projection h² g cos θ deep: a vertex stays put iff friction >= tan θ.
    With ``v`` the substep's motion so far (a projection's response), the
    friction acts on all of the substep's tangential motion.
    """
    t = types_for(scalar)
    vec2, vec3 = t.vec2, t.vec3

    @wp.func
    def respond(
        x: vec3,
        v: vec3,
        n: vec3,
        phi: scalar,
        restitution: scalar,
        friction: scalar,
        bounce_speed: scalar,
        h: scalar,
        held: vec2,
    ):
        depth = wp.max(scalar(0.0), -phi)
        budget = held[1] + friction * depth
        vn = wp.dot(v, n)
        vt = v - vn * n
        lt = wp.length(vt)
        vt_new = vt
        if lt > scalar(0.0):
            removed = wp.min(lt, budget / h)
            vt_new = vt * ((lt - removed) / lt)
            budget = budget - h * removed
        vn_new = vn
        if phi < scalar(0.0) and vn < scalar(0.0):
            vn_new = wp.where(-vn > bounce_speed, -restitution * vn, scalar(0.0))
        bounced = vn_new > scalar(0.0) and vn < scalar(0.0)
        return x + depth * n + h * (vt_new - vt), vt_new + vn_new * n, vec2(held[0] + depth, budget), bounced

    return respond


@functools.cache
def touches_func(scalar):
    """Returns ``touches(phi, held) -> bool``: does a vertex at signed distance phi take a static response?

    Inside (phi < 0), or pushed out earlier in the substep (``held``, see
    :func:`contact_response_func`) and still no farther out than that push
    (phi <= D): a vertex projected onto a surface lies on it, and the next
    response must still hold it by friction. The push is the tolerance: it
    scales with the step, and a vertex that did leave the surface by more
    than it was pushed has left the contact.
    """
    vec2 = types_for(scalar).vec2

    @wp.func
    def touches(phi: scalar, held: vec2):
        return phi < scalar(0.0) or (held[0] > scalar(0.0) and phi <= held[0])

    return touches


@functools.cache
def ground_response_func(scalar):
    """Returns the ground's response of a vertex.

    ``ground(x, v, height, restitution, friction, bounce_speed, h, held) -> (x, v, held, bounced)``.

    The ground is the plane z = height; ``held`` as in :func:`contact_response_func`.
    """
    t = types_for(scalar)
    vec2, vec3 = t.vec2, t.vec3
    respond = contact_response_func(scalar)
    touches = touches_func(scalar)

    @wp.func
    def ground(
        x: vec3,
        v: vec3,
        height: scalar,
        restitution: scalar,
        friction: scalar,
        bounce_speed: scalar,
        h: scalar,
        held: vec2,
    ):
        xo = x
        vo = v
        ho = held
        bounced = False
        phi = x[2] - height
        if touches(phi, held):
            up = vec3(scalar(0.0), scalar(0.0), scalar(1.0))
            xo, vo, ho, bounced = respond(x, v, up, phi, restitution, friction, bounce_speed, h, held)
            if phi < scalar(0.0):
                xo = vec3(xo[0], xo[1], height)  # exactly on the plane, whatever the rounding
        return xo, vo, ho, bounced

    return ground


@functools.cache
def collider_distance_func(scalar):
    """Returns ``distance(kind, position, rotation, size, mesh, p) -> (phi, n)``.

    Signed distance phi [m] of point p to a static collider (negative
    inside) and the outward unit normal n at the nearest surface point:

    - plane: through ``position`` with normal ``rotation`` times +Z; the
      half-space below it is solid;
    - sphere: centre ``position``, radius ``size[0]``;
    - box: centre ``position``, orientation ``rotation``, half extents ``size``;
    - mesh: the ``wp.Mesh`` ``mesh`` (world coordinates), searched within
      ``size[0]`` of p; the side its faces point to is outside, so an open
      mesh (a ramp, a bowl) is solid behind its faces up to that depth.
      Farther than the search distance: phi = +inf-like, no contact.
    """
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    far = scalar(1.0e30)

    @wp.func
    def distance(kind: int, position: vec3, rotation: mat33, size: vec3, mesh: wp.uint64, p: vec3):
        phi = far
        n = vec3(scalar(0.0), scalar(0.0), scalar(1.0))
        if kind == COLLIDER_PLANE:
            n = vec3(rotation[0, 2], rotation[1, 2], rotation[2, 2])
            phi = wp.dot(p - position, n)
        elif kind == COLLIDER_SPHERE:
            d = p - position
            r = wp.length(d)
            phi = r - size[0]
            if r > scalar(0.0):
                n = d / r
        elif kind == COLLIDER_BOX:
            local = wp.transpose(rotation) * (p - position)
            q = vec3(wp.abs(local[0]), wp.abs(local[1]), wp.abs(local[2])) - size
            if q[0] <= scalar(0.0) and q[1] <= scalar(0.0) and q[2] <= scalar(0.0):
                # Inside: out through the nearest face.
                axis = 0
                if q[1] > q[axis]:
                    axis = 1
                if q[2] > q[axis]:
                    axis = 2
                nl = vec3(scalar(0.0))
                nl[axis] = wp.sign(local[axis])
                if nl[axis] == scalar(0.0):
                    nl[axis] = scalar(1.0)
                phi = q[axis]
                n = rotation * nl
            else:
                closest = vec3(
                    wp.clamp(local[0], -size[0], size[0]),
                    wp.clamp(local[1], -size[1], size[1]),
                    wp.clamp(local[2], -size[2], size[2]),
                )
                diff = local - closest
                phi = wp.length(diff)
                n = rotation * (diff / phi)
        elif kind == COLLIDER_MESH:
            pf = wp.vec3f(p)
            query = wp.mesh_query_point_sign_normal(mesh, pf, wp.float32(size[0]))
            if query.result:
                cp = vec3(wp.mesh_eval_position(mesh, query.face, query.u, query.v))
                d = p - cp
                r = wp.length(d)
                phi = scalar(query.sign) * r
                if r > scalar(1.0e-9) and query.sign > wp.float32(0.0):
                    n = d * (scalar(query.sign) / r)
                else:
                    # Inside (or on the surface): out along the nearest face's
                    # normal. d / r points anywhere for a vertex a rounding
                    # error under the surface (the closest point is float32),
                    # and the response zeroes the velocity along n.
                    n = vec3(wp.mesh_eval_face_normal(mesh, query.face))
        return phi, n

    return distance


@functools.cache
def static_contacts_func(scalar, storage):
    """Returns ``static_contacts(x, v, colliders, bounce_speed, h, held) -> (x, v, held, bounced)``.

    Every static collider in turn; ``held`` as in :func:`contact_response_func`.

    ``colliders`` is the :func:`collider_struct` of ``storage`` precision; the
    arithmetic is in ``scalar`` precision. A collider is skipped where the
    point is outside its world box (widened by the depth held so far).
    """
    t = types_for(scalar)
    vec2, vec3, mat33 = t.vec2, t.vec3, t.mat33
    Colliders = collider_struct(storage)
    distance = collider_distance_func(scalar)
    respond = contact_response_func(scalar)
    touches = touches_func(scalar)

    @wp.func
    def static_contacts(x: vec3, v: vec3, colliders: Colliders, bounce_speed: scalar, h: scalar, held: vec2):
        xo = x
        vo = v
        ho = held
        bounced = bool(False)
        for c in range(colliders.kind.shape[0]):
            # The world box, widened by what the substep pushed the vertex out
            # (a vertex held on a face may lie that far outside it, see touches).
            lo = vec3(colliders.lower[c]) - vec3(ho[0])
            hi = vec3(colliders.upper[c]) + vec3(ho[0])
            if xo[0] >= lo[0] and xo[1] >= lo[1] and xo[2] >= lo[2]:
                if xo[0] <= hi[0] and xo[1] <= hi[1] and xo[2] <= hi[2]:
                    phi, n = distance(
                        colliders.kind[c], vec3(colliders.position[c]), mat33(colliders.rotation[c]),
                        vec3(colliders.size[c]), colliders.mesh[c], xo,
                    )  # fmt: skip
                    if touches(phi, ho):
                        mat = vec3(colliders.material[c])
                        xo, vo, ho, b = respond(xo, vo, n, phi, mat[0], mat[1], bounce_speed, h, ho)
                        bounced = bounced or b
        return xo, vo, ho, bounced

    return static_contacts


@functools.cache
def store_above_func(scalar, storage):
    """Returns ``store_above(x_local, origin, height) -> storage vec3``: x stored on or above the ground.

    A local position (relative to a float64 origin) rounded to float32 may
    land a fraction of its ulp below the plane it was projected onto; this
    rounds its z up until ``origin + stored >= height`` in float64, which is
    how :meth:`State.positions` adds them.
    """
    vec3 = types_for(scalar).vec3
    svec3 = types_for(storage).vec3

    @wp.func
    def store_above(x: vec3, origin: vec3, height: scalar):
        xs = svec3(x)
        for _ in range(4):
            z = scalar(xs[2])
            if origin[2] + z >= height:
                break
            xs[2] = storage(z + wp.max(wp.abs(z), scalar(1.0e-30)) * scalar(1.2e-7))
        return xs

    return store_above


@functools.cache
def static_response_func(scalar, storage, local: bool, ground: bool, colliders: bool):
    """Returns the ground and static-collider response of one vertex, and its store.

    ``respond(x, v, origin, height, restitution, friction, colliders, bounce_speed, h, held)
    -> (x, v, held, bounced)``
    applies the ground (if ``ground``) and the static colliders (if
    ``colliders``) in world coordinates; ``held``: what the vertex's static
    contacts did earlier in the substep (:func:`contact_response_func`).
    With ``local`` positions (offsets from
    a float64 origin) the offset takes the response's change only, so an
    untouched vertex keeps its digits. ``store(x, i, x_new, origin, height)``
    writes x[i] in storage precision, rounded up onto the ground where it
    would land a rounding error below it (:func:`store_above_func`).
    """
    t = types_for(scalar)
    vec2, vec3 = t.vec2, t.vec3
    svec3 = types_for(storage).vec3
    Colliders = collider_struct(storage)
    ground_response = ground_response_func(scalar)
    static_contacts = static_contacts_func(scalar, storage)
    store_above = store_above_func(scalar, storage)

    @wp.func
    def respond(
        x: vec3,
        v: vec3,
        origin: vec3,
        height: scalar,
        restitution: scalar,
        friction: scalar,
        static_colliders: Colliders,
        bounce_speed: scalar,
        h: scalar,
        held: vec2,
    ):
        xw = x
        if wp.static(local):
            xw = x + origin
        xo = xw
        vo = v
        ho = held
        bounced = False
        if wp.static(ground):
            xo, vo, ho, bounced = ground_response(xo, vo, height, restitution, friction, bounce_speed, h, ho)
        if wp.static(colliders):
            xo, vo, ho, b = static_contacts(xo, vo, static_colliders, bounce_speed, h, ho)
            bounced = bounced or b
        if wp.static(local):
            return x + (xo - xw), vo, ho, bounced
        return xo, vo, ho, bounced

    @wp.func
    def store(x: wp.array(dtype=svec3), i: int, xn: vec3, origin: vec3, height: scalar):
        stored = False
        if wp.static(local and ground):
            # Within float32 rounding of the plane (half an ulp of the offset is
            # < 6e-8 |z|): stored so that the world position stays on or above it.
            if xn[2] + origin[2] <= height + wp.abs(xn[2]) * scalar(2.4e-7):
                x[i] = store_above(xn, origin, height)
                stored = True
        if not stored:
            x[i] = svec3(xn)

    return respond, store


@functools.cache
def advance_func(scalar, storage, local: bool, ground: bool, colliders: bool):
    """Returns the free update of a vertex followed by its first static response of a substep.

    ``advance(x, v, h, origin, height, restitution, friction, colliders, bounce_speed)
    -> (x, v, held, bounced)``: x + h v, then the ground and static colliders
    (as :func:`static_response_func`, from nothing held); ``held`` is what
    they held (zero without ground and colliders).
    """
    t = types_for(scalar)
    vec2, vec3 = t.vec2, t.vec3
    Colliders = collider_struct(storage)
    respond, _store = static_response_func(scalar, storage, local, ground, colliders)

    @wp.func
    def advance(
        x: vec3,
        v: vec3,
        h: scalar,
        origin: vec3,
        height: scalar,
        restitution: scalar,
        friction: scalar,
        static_colliders: Colliders,
        bounce_speed: scalar,
    ):
        xn = x + h * v
        vn = v
        held = vec2(scalar(0.0))
        bounced = False
        if wp.static(ground or colliders):
            xn, vn, held, bounced = respond(
                xn, v, origin, height, restitution, friction, static_colliders, bounce_speed, h, held
            )
        return xn, vn, held, bounced

    return advance

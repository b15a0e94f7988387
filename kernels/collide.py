"""Object-object contact: the contact stage of each projection of a collision substep.

After a projection of the shape match (``kernels/project.py``) has moved every
vertex, set v to the substep's motion so far and written each object's bounds
and frame (``Contacts``), :func:`resolve` runs:

1. the broad phase: a ``wp.Bvh`` over the objects' bounds, refitted, finds
   the objects whose bounds overlap (cost grows with the touching pairs, not
   with the square of the object count);
2. :func:`count_pairs`: per object A, every vertex i of A inside an
   overlapping object B's bounds is mapped into B's rest frame through B's
   linear goal map, p_r = F_B⁻¹ (p - c_B), and looked up in the signed
   distance grid of B's rest mesh (``kernels/sdf.py``). Closer than
   :data:`REACH` x thickness, i and B's contact point (the closest point of
   the rest face the grid names there, carried by that face's three vertices
   with barycentric weights) form a pair; each vertex and object counts its
   pairs;
3. :data:`CONTACT_ITERATIONS` Jacobi passes (:func:`relaxation_passes`): the
   objects' rigid motions (:func:`object_motion`), then per pair
   (:func:`solve_pairs`) a push apart along the pair normal, friction on
   the substep's relative tangential displacement, a rigid-body impulse
   between the two objects through the contact point, and the rest of the
   vertices' approach stopped; then :func:`apply_contacts` adds each vertex's
   corrections and applies the ground and static colliders again.

Corrections are shared by 1 / max(n_i, n_j) on vertices and 1 / max(n_A, n_B)
on objects, so every velocity change is equal and opposite (momentum is kept
exactly). Each pass writes into the buffers of its CPU shard, so shards never
write the same memory. The pairs' rigid-body impulses add up over the
substep (Coulomb on the totals) and a pair that persists restarts from the
impulses it ended the last substep with (:func:`carry_impulses`, then a
restart pass). ``docs/contact.md`` gives the design and what it was measured
against.
"""

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import warp as wp

from .rigid import rigid_funcs
from .sdf import sdf_funcs, triangle_weights_func
from .static_contact import NO_BOUNCE, collider_struct, static_response_func
from .types import compute_scalar, restricted, types_for

if TYPE_CHECKING:
    from ..model import Contacts, Model, State
    from ..solver import Shard, StepData

# Pairs are found up to REACH x thickness. Beyond the thickness nothing is
# pushed: only the approach that would cross it within the substep is stopped,
# so a pair pushed out to the thickness stays a pair.
REACH = 1.5
# Weight of A's own normal at vertex i in the pair normal, n ∝ n_B(i) - w n_A(i):
# where a rim meets a rim (a stack of boxes) B's normal points sideways and the
# rims would slip past each other; the blend points up.
TWO_SIDED = 0.6
# Share of a pair's penetration (below the thickness) that one pass pushes out:
# a full push overshoots between rigid-like objects (the fit undoes the dent
# into the contact and the next pass pushes again).
PUSH_RELAXATION = 0.3
# A pair sticks (its static-friction anchor holds) while its tangential impulse
# is inside this share of Coulomb's cone; nearer the edge it slides.
STICK = 0.95
# Relaxation passes per projection, and in the first projection (on the
# prediction, after the restart pass) where more projections follow.
CONTACT_ITERATIONS = 2
FIRST_PROJECTION_ITERATIONS = 1


@dataclass(frozen=True)
class ContactFeatures:
    """What the kernels of a collision substep are compiled with.

    Attributes:
        shards: CPU shards whose per-shard buffers the passes sum, >= 1.
        pins: the batch has pinned vertices (they take no correction).
        sleep: objects may sleep (a sleeping object is anchored).
        ground: the scene has a ground plane (applied again after the contacts).
        colliders: the scene has static colliders (the same).
        accumulate64: float64 arithmetic on float32 storage.
    """

    shards: int = 1
    pins: bool = False
    sleep: bool = False
    ground: bool = False
    colliders: bool = False
    accumulate64: bool = True


@functools.cache
def impulse_struct(compute):
    """Returns the Warp struct type of the pairs' rigid-body impulses, in ``compute`` precision.

    A pair is keyed by its vertex i of A (one pair per vertex: the first
    partner's). Per vertex [V]: ``normal`` [N s] and ``tangent`` [N s] (world),
    accumulated over the substep so far; ``partner`` (object B, -1 for
    none); ``warm_normal``, ``warm_tangent``, ``warm_partner``: the same at
    the end of the last substep; ``anchor``: the contact point in B's rest
    frame where the pair started sticking, F_B⁻¹ (p - c_B - d) with d the
    point's displacement from B's fit, and ``anchor_partner`` (B, -1 for
    none). Per object [O]: ``written`` (1 if any of its vertices' entries is
    set this substep) and ``warm`` (1 if any of its last-substep entries is
    set), so that :func:`carry_impulses` visits only objects in contact.
    """
    t = types_for(compute)

    @wp.struct
    class Impulses:
        normal: wp.array(dtype=compute)
        tangent: wp.array(dtype=t.vec3)
        partner: wp.array(dtype=wp.int32)
        warm_normal: wp.array(dtype=compute)
        warm_tangent: wp.array(dtype=t.vec3)
        warm_partner: wp.array(dtype=wp.int32)
        written: wp.array(dtype=wp.int32)
        warm: wp.array(dtype=wp.int32)
        anchor: wp.array(dtype=t.vec3)
        anchor_partner: wp.array(dtype=wp.int32)

    return Impulses


IMPULSE_FIELDS = ("normal", "tangent", "partner", "warm_normal", "warm_tangent", "warm_partner", "written",
                  "warm", "anchor", "anchor_partner")  # fmt: skip


def make_impulses(compute, vertex_count: int, object_count: int, device=None):
    """Allocates an :func:`impulse_struct` with no pair set."""
    t = types_for(compute)
    out = impulse_struct(compute)()
    out.normal = wp.zeros(vertex_count, dtype=compute, device=device)
    out.tangent = wp.zeros(vertex_count, dtype=t.vec3, device=device)
    out.partner = wp.full(vertex_count, -1, dtype=wp.int32, device=device)
    out.warm_normal = wp.zeros(vertex_count, dtype=compute, device=device)
    out.warm_tangent = wp.zeros(vertex_count, dtype=t.vec3, device=device)
    out.warm_partner = wp.full(vertex_count, -1, dtype=wp.int32, device=device)
    out.written = wp.zeros(object_count, dtype=wp.int32, device=device)
    out.warm = wp.zeros(object_count, dtype=wp.int32, device=device)
    out.anchor = wp.zeros(vertex_count, dtype=t.vec3, device=device)
    out.anchor_partner = wp.full(vertex_count, -1, dtype=wp.int32, device=device)
    return out


@dataclass
class ContactScratch:
    """The contact passes' buffers, allocated once by the solver.

    Per-shard rows [shards, V] and [shards, O] (each shard writes its own row;
    readers sum the rows): ``dx`` [m] and ``dv`` [m/s], each vertex's
    corrections of a pass; ``count``, each vertex's pairs (a face vertex
    counts its weight); ``object_dv`` [m/s] and ``object_dw`` [rad/s], each
    object's rigid velocity change; ``object_count``, each object's pairs.
    Per object [O], the rigid motions of :func:`object_motion`: ``velocity``
    [m/s], ``omega`` [rad/s], ``com`` [m] (relative to the object's origin)
    and ``inertia_inv`` [1/(kg m²)]; and ``inv_mass`` [1/kg], 0 for an
    object with pinned vertices (its pins anchor it).
    """

    dx: wp.array
    dv: wp.array
    count: wp.array
    object_dv: wp.array
    object_dw: wp.array
    object_count: wp.array
    velocity: wp.array
    omega: wp.array
    com: wp.array
    inertia_inv: wp.array
    inv_mass: wp.array


def contact_scratch(model: "Model", compute, shards: int) -> ContactScratch:
    """Allocates the contact buffers of ``model`` for ``shards`` CPU shards, arithmetic in ``compute``."""
    import numpy as np

    t = types_for(compute)
    nv, no = model.vertex_count, model.object_count
    starts = model.host_object_vertex_start
    pinned = np.zeros(no, dtype=bool)
    if model.has_pins:
        pinned = np.add.reduceat(model.vertex_pinned.numpy().astype(np.int64), starts[:-1]) > 0
    mass = model.object_mass.numpy().astype(np.float64)
    with wp.ScopedDevice(model.device):
        return ContactScratch(
            dx=wp.zeros((shards, nv), dtype=t.vec3),
            dv=wp.zeros((shards, nv), dtype=t.vec3),
            count=wp.zeros((shards, nv), dtype=compute),
            object_dv=wp.zeros((shards, no), dtype=t.vec3),
            object_dw=wp.zeros((shards, no), dtype=t.vec3),
            object_count=wp.zeros((shards, no), dtype=compute),
            velocity=wp.zeros(no, dtype=t.vec3),
            omega=wp.zeros(no, dtype=t.vec3),
            com=wp.zeros(no, dtype=t.vec3),
            inertia_inv=wp.zeros(no, dtype=t.mat33),
            inv_mass=wp.array(np.where(pinned, 0.0, 1.0 / mass), dtype=compute),
        )


@functools.cache
def pair_count_func(compute, shards: int):
    """Returns ``pair_count(counts, k) -> scalar``: row k's pairs this substep, summed over the shards.

    ``counts`` is a [shards, N] buffer of pair counts, per object or per vertex.
    """

    @wp.func
    def pair_count(object_count: wp.array2d(dtype=compute), o: int) -> compute:
        n = compute(0.0)
        for k in range(wp.static(shards)):
            n += object_count[k, o]
        return n

    return pair_count


# -- the start of a substep: the last substep's impulses become the warm start -------------------


@functools.cache
def carry_impulses_kernel(compute):
    """Returns the kernel that starts a substep's impulses; launch with dim = objects of a shard.

    An object whose pairs set impulses in the last substep moves them to the
    ``warm_*`` fields and clears its own; one whose warm entries are older
    than that clears them (a pair restarts only from the substep just
    before). A vertex keeps its anchor only while its pair persists.
    """
    vec3 = types_for(compute).vec3
    scalar = compute
    Impulses = impulse_struct(compute)

    @wp.kernel(enable_backward=False, module="unique")
    def carry_impulses(object_vertex_start: wp.array(dtype=wp.int32), object_offset: int, impulses: Impulses):
        o = wp.tid() + object_offset
        if impulses.written[o] != 0:
            for i in range(object_vertex_start[o], object_vertex_start[o + 1]):
                if impulses.partner[i] != impulses.anchor_partner[i]:
                    impulses.anchor_partner[i] = -1
                impulses.warm_normal[i] = impulses.normal[i]
                impulses.warm_tangent[i] = impulses.tangent[i]
                impulses.warm_partner[i] = impulses.partner[i]
                impulses.normal[i] = scalar(0.0)
                impulses.tangent[i] = vec3(scalar(0.0))
                impulses.partner[i] = -1
            impulses.written[o] = 0
            impulses.warm[o] = 1
        elif impulses.warm[o] != 0:
            for i in range(object_vertex_start[o], object_vertex_start[o + 1]):
                impulses.warm_partner[i] = -1
                impulses.anchor_partner[i] = -1
            impulses.warm[o] = 0

    return carry_impulses


def carry_impulses(
    m: "Model", state: "State", contacts: "Contacts", data: "StepData", shard: "Shard", *, record=False
):
    """Starts the substep's impulses of the shard's objects from the last substep's."""
    return wp.launch(
        carry_impulses_kernel(data.compute),
        dim=shard.count,
        inputs=[m.object_vertex_start, shard.first],
        outputs=[contacts.impulses],
        device=m.device,
        record_cmd=record,
    )


def broad_phase(contacts: "Contacts", data: "StepData") -> None:
    """Refits the BVH over the objects' bounds (on the host) and clears the objects' pair counts."""
    contacts.bvh.refit()
    data.contact.object_count.zero_()


# -- the objects' rigid motions ---------------------------------------------------------------------


@functools.cache
def object_motion_kernel(storage, features: ContactFeatures):
    """Returns the kernel writing each object's rigid motion; dim = objects of a shard.

    Writes the centre-of-mass velocity, the angular velocity ω = I⁻¹ L and
    the centre of mass (of the positions as they are now; local to the
    object's origin for float32 storage); with ``full``, first I⁻¹ (about the
    centre of mass; the later passes of a projection reuse it), zero for an
    anchored object (``inv_mass`` 0). Only objects with pairs are visited.
    """
    return _object_motion_kernel(storage, restricted(features, "shards", "accumulate64"))


@functools.cache
def _object_motion_kernel(storage, f: ContactFeatures):
    st = types_for(storage)
    scalar = compute_scalar(storage, f.accumulate64)
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    pair_count = pair_count_func(scalar, f.shards)
    _add_moments, centre_motion, inertia_inv_of = rigid_funcs(scalar)

    @wp.kernel(enable_backward=False, module="unique")
    def object_motion(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        vertex_mass: wp.array(dtype=st.scalar),
        # Solver:
        object_offset: int,
        full: int,
        object_inv_mass: wp.array(dtype=scalar),
        object_count: wp.array2d(dtype=scalar),
        # State in:
        x_in: wp.array(dtype=st.vec3),
        v_in: wp.array(dtype=st.vec3),
        # Solver out:
        velocity: wp.array(dtype=vec3),
        omega: wp.array(dtype=vec3),
        com: wp.array(dtype=vec3),
        inertia_inv: wp.array(dtype=mat33),
    ):
        o = wp.tid() + object_offset
        if pair_count(object_count, o) == scalar(0.0):
            return
        # One pass: the moments about the object's origin, then moved to its centre
        # of mass (offsets near the object in float32 storage: the shift loses few digits).
        m = scalar(0.0)
        mx = vec3(scalar(0.0))
        p = vec3(scalar(0.0))
        L = vec3(scalar(0.0))
        second = mat33(scalar(0.0))
        for i in range(object_vertex_start[o], object_vertex_start[o + 1]):
            mi = scalar(vertex_mass[i])
            xi = vec3(x_in[i])
            vi = vec3(v_in[i])
            m += mi
            mx += mi * xi
            p += mi * vi
            L += mi * wp.cross(xi, vi)
            if full != 0:
                second += mi * wp.outer(xi, xi)
        c, V, L = centre_motion(m, mx, p, L)  # L about the centre of mass
        Iinv = inertia_inv[o]
        if full != 0:
            Iinv = inertia_inv_of(m, c, second)
            if object_inv_mass[o] == scalar(0.0):
                # Anchored (pinned): the rigid-body impulses neither move nor turn it.
                Iinv = mat33(scalar(0.0))
        velocity[o] = V
        omega[o] = Iinv * L
        com[o] = c
        inertia_inv[o] = Iinv

    return object_motion


def object_motion(
    m: "Model",
    state: "State",
    contacts: "Contacts",
    data: "StepData",
    shard: "Shard",
    *,
    full: bool,
    record=False,
):
    """Writes the rigid motion of the shard's objects in contact (with ``full``, their inertia too)."""
    s = data.contact
    return wp.launch(
        object_motion_kernel(m.scalar, data.contact_features),
        dim=shard.count,
        inputs=[
            m.object_vertex_start,
            m.vertex_mass,
            shard.first,
            int(full),
            s.inv_mass,
            s.object_count,
            state.x,
            state.v,
        ],
        outputs=[s.velocity, s.omega, s.com, s.inertia_inv],
        device=m.device,
        record_cmd=record,
    )


# -- the narrow phase: pairs, and their corrections -------------------------------------------------


@functools.cache
def surface_funcs(storage, features: ContactFeatures):
    """Warp functions of a pair's geometry (vertex i of A, B's contact point), for the narrow phase.

    - ``contact_point(p, ...) -> (phi, n, j0, j1, j2, bw, dent)``: B's surface at
      world point p: the distance phi [m] (B's rest surface under its linear
      fit, less the contact point's own displacement ``dent`` from the fit
      along the normal: B's actual surface, not its fitted one), the normal n,
      and the point as weights ``bw`` on the vertices j0..j2 of the rest face
      closest to the grid node there;
    - ``pair_weights(...) -> (wi, wj, wsum)``: the inverse masses of i and of
      the face vertices (0 where pinned or asleep), and of the pair along n;
    - ``two_sided_normal(n, ...)``: B's normal blended with the opposite of
      A's own rest normal at i (weight :data:`TWO_SIDED`).
    """
    f = features
    st = types_for(storage)
    scalar = compute_scalar(storage, f.accumulate64)
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    sample = sdf_funcs(scalar)
    triangle_weights = triangle_weights_func(scalar)

    @wp.func
    def contact_point(
        p: vec3,
        c: vec3,
        cb: vec3,
        F: mat33,
        F_inv: mat33,
        F_inv_t: mat33,
        g: int,
        b0: int,
        grid_origin: wp.array(dtype=st.vec3),
        grid_cell: wp.array(dtype=st.scalar),
        grid_dims: wp.array(dtype=wp.vec3i),
        grid_offset: wp.array(dtype=wp.int32),
        grid_distance: wp.array(dtype=wp.float32),
        grid_face: wp.array(dtype=wp.vec3i),
        vertex_rest: wp.array(dtype=st.vec3),
        x: wp.array(dtype=st.vec3),
    ):
        # c: B's centre with its origin (world); cb: the same in B's own frame.
        p_rest = F_inv * (p - c)  # p in B's rest frame
        phi, grad, node = sample(
            grid_distance, grid_offset[g], vec3(grid_origin[g]), scalar(grid_cell[g]), grid_dims[g], p_rest
        )
        # Back to the world: the normal is F⁻ᵀ ∇φ, and the distance scales by the stretch along it.
        gw = F_inv_t * grad
        glen = wp.length(gw)
        if glen > scalar(0.0):
            phi = phi * wp.length(grad) / glen
        n = gw / wp.max(glen, scalar(1.0e-30))
        j0 = int(b0)
        j1 = int(b0)
        j2 = int(b0)
        bw = vec3(scalar(0.0))
        dent = vec3(scalar(0.0))
        if glen > scalar(0.0) and node >= 0:
            tri = grid_face[node]
            j0 = b0 + tri[0]
            j1 = b0 + tri[1]
            j2 = b0 + tri[2]
            bw = triangle_weights(p_rest, vec3(vertex_rest[j0]), vec3(vertex_rest[j1]), vec3(vertex_rest[j2]))
            dent = (
                bw[0] * (vec3(x[j0]) - (cb + F * vec3(vertex_rest[j0])))
                + bw[1] * (vec3(x[j1]) - (cb + F * vec3(vertex_rest[j1])))
                + bw[2] * (vec3(x[j2]) - (cb + F * vec3(vertex_rest[j2])))
            )
            phi = phi - wp.dot(dent, n)
        else:
            phi = scalar(1.0e30)
        return phi, n, j0, j1, j2, bw, dent

    @wp.func
    def pair_weights(
        i: int,
        j0: int,
        j1: int,
        j2: int,
        bw: vec3,
        a_asleep: bool,
        b_asleep: bool,
        vertex_mass: wp.array(dtype=st.scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
    ):
        wi = scalar(1.0) / scalar(vertex_mass[i])
        wj = vec3(
            scalar(1.0) / scalar(vertex_mass[j0]),
            scalar(1.0) / scalar(vertex_mass[j1]),
            scalar(1.0) / scalar(vertex_mass[j2]),
        )
        if wp.static(f.pins):
            if vertex_pinned[i] != wp.uint8(0):
                wi = scalar(0.0)
            if vertex_pinned[j0] != wp.uint8(0):
                wj[0] = scalar(0.0)
            if vertex_pinned[j1] != wp.uint8(0):
                wj[1] = scalar(0.0)
            if vertex_pinned[j2] != wp.uint8(0):
                wj[2] = scalar(0.0)
        if wp.static(f.sleep):
            if a_asleep:
                wi = scalar(0.0)
            if b_asleep:
                wj = vec3(scalar(0.0))
        # The pair's inverse mass along its normal: i's and the contact point's (Σ w_k² / m_k).
        return wi, wj, wi + wp.dot(wp.cw_mul(bw, bw), wj)

    @wp.func
    def two_sided_normal(
        n: vec3,
        i: int,
        ga: int,
        Fa_inv_t: mat33,
        grid_origin: wp.array(dtype=st.vec3),
        grid_cell: wp.array(dtype=st.scalar),
        grid_dims: wp.array(dtype=wp.vec3i),
        grid_offset: wp.array(dtype=wp.int32),
        grid_distance: wp.array(dtype=wp.float32),
        vertex_rest: wp.array(dtype=st.vec3),
    ):
        out = n
        _phia, grada, _nodea = sample(
            grid_distance, grid_offset[ga], vec3(grid_origin[ga]), scalar(grid_cell[ga]), grid_dims[ga],
            vec3(vertex_rest[i]),
        )  # fmt: skip
        own = Fa_inv_t * grada
        la = wp.length(own)
        if la > scalar(0.0):
            m2 = n - scalar(TWO_SIDED) * own / la
            lm = wp.length(m2)
            if lm > scalar(1.0e-6):
                out = m2 / lm
        return out

    return contact_point, pair_weights, two_sided_normal


@functools.cache
def rigid_pair_funcs(storage, features: ContactFeatures):
    """Warp functions of a pair's two objects as rigid bodies, for the narrow phase.

    - ``rigid_bodies(...) -> (wa, wb, Ia, Ib)``: their inverse masses and inertias;
    - ``rigid_approach(...) -> (ra, rb, u, Vn)``: the arms to the contact point and
      the approach of their rigid motions there;
    - ``rigid_impulse(...) -> (kept, new_n, new_t)``: the impulse through the
      contact point, accumulated over the substep, applied to both objects.
    """
    f = features
    local = storage == wp.float32
    scalar = compute_scalar(storage, f.accumulate64)
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    Impulses = impulse_struct(scalar)

    @wp.func
    def rigid_bodies(
        a: int,
        b: int,
        a_asleep: bool,
        b_asleep: bool,
        object_inv_mass: wp.array(dtype=scalar),
        object_inertia_inv: wp.array(dtype=mat33),
    ):
        # The two objects' inverse masses and inertias (zero where asleep: anchored).
        wa = object_inv_mass[a]
        wb = object_inv_mass[b]
        Ia = object_inertia_inv[a]
        Ib = object_inertia_inv[b]
        if wp.static(f.sleep):
            if a_asleep:
                wa = scalar(0.0)
                Ia = mat33(scalar(0.0))
            if b_asleep:
                wb = scalar(0.0)
                Ib = mat33(scalar(0.0))
        return wa, wb, Ia, Ib

    @wp.func
    def rigid_approach(
        a: int,
        b: int,
        p: vec3,
        xi: vec3,
        n: vec3,
        origin: wp.array(dtype=wp.vec3d),
        object_velocity: wp.array(dtype=vec3),
        object_omega: wp.array(dtype=vec3),
        object_com: wp.array(dtype=vec3),
    ):
        # The arms from the objects' centres of mass to the contact (p: world; xi: as
        # stored) and the approach of the objects' rigid motions there, u and u · n.
        ra = xi - object_com[a]
        rb = p - object_com[b]
        if wp.static(local):
            rb = p - (object_com[b] + vec3(origin[b]))
        u = (object_velocity[a] + wp.cross(object_omega[a], ra)) - (
            object_velocity[b] + wp.cross(object_omega[b], rb)
        )
        return ra, rb, u, wp.dot(u, n)

    @wp.func
    def inverse_mass_along(wa: scalar, wb: scalar, Ia: mat33, Ib: mat33, ra: vec3, rb: vec3, d: vec3):
        # The two rigid bodies' velocity change at the contact point along d per unit impulse.
        ka = wp.cross(ra, d)
        kb = wp.cross(rb, d)
        return wa + wb + wp.dot(ka, Ia * ka) + wp.dot(kb, Ib * kb)

    @wp.func
    def in_cone(new_n: scalar, t: vec3, n: vec3, friction: scalar):
        # The tangential impulse t in the contact's tangent plane, within friction x the normal one.
        new_t = t - wp.dot(t, n) * n
        lt = wp.length(new_t)
        if lt > friction * new_n:
            new_t = new_t * (friction * new_n / lt)
        return new_t

    @wp.func
    def accumulate_impulse(
        old_n: scalar,
        old_t: vec3,
        n: vec3,
        u: vec3,
        Vn: scalar,
        gap: scalar,
        bounce: int,
        restitution: scalar,
        friction: scalar,
        share: scalar,
        touching: bool,
        wa: scalar,
        wb: scalar,
        Ia: mat33,
        Ib: mat33,
        ra: vec3,
        rb: vec3,
    ):
        # The pair's accumulated impulses [N s] after this pass: a step of `share` of what
        # stops the rigid motions' approach (Vn + gap: what would cross the thickness)
        # and, in contact, their sliding. The normal one stays >= 0.
        target = -(Vn + gap)
        if bounce != 0:
            target = -(scalar(1.0) + restitution) * Vn
        kn = inverse_mass_along(wa, wb, Ia, Ib, ra, rb, n)
        new_n = wp.max(scalar(0.0), old_n + share * target / kn)
        new_t = old_t
        if touching or new_n > scalar(0.0):
            ut = u - Vn * n
            lu = wp.length(ut)
            if lu > scalar(0.0):
                tdir = ut / lu
                kt = inverse_mass_along(wa, wb, Ia, Ib, ra, rb, tdir)
                new_t = new_t - (share * lu / kt) * tdir
        return new_n, in_cone(new_n, new_t, n, friction)

    @wp.func
    def rigid_impulse(
        i: int,
        a: int,
        b: int,
        shard: int,
        warm: int,
        first: int,
        n: vec3,
        u: vec3,
        Vn: scalar,
        gap: scalar,
        depth: scalar,
        na: scalar,
        nb: scalar,
        wa: scalar,
        wb: scalar,
        Ia: mat33,
        Ib: mat33,
        ra: vec3,
        rb: vec3,
        bounce_speed: scalar,
        restitution: scalar,
        friction: scalar,
        impulses: Impulses,
        object_dv: wp.array2d(dtype=vec3),
        object_dw: wp.array2d(dtype=vec3),
    ):
        # The objects as rigid bodies: an impulse J through the contact point. In the
        # restart pass (warm) a persisting pair applies the impulse it ended the last
        # substep with; otherwise the pair's total steps towards stopping the objects'
        # approach, shared over the pairs of the objects it moves (an anchored or
        # sleeping object's pairs take no share). An impact (first relaxation, faster
        # than the bounce speed) is applied but not kept. Vertex i keeps one pair's
        # impulses: its first partner's (kept).
        kept = impulses.partner[i] == b or impulses.partner[i] == -1
        old_n = scalar(0.0)
        old_t = vec3(scalar(0.0))
        if kept:
            old_n = impulses.normal[i]
            old_t = impulses.tangent[i]
        apply_J = warm == 0
        new_n = old_n
        new_t = old_t
        bounce = int(0)
        if warm != 0:
            if kept and impulses.warm_partner[i] == b:
                apply_J = True
                new_n = impulses.warm_normal[i]
                new_t = in_cone(new_n, impulses.warm_tangent[i], n, friction)
        else:
            bounce = int(first != 0 and -Vn > bounce_speed)
            na_moved = wp.where(wa > scalar(0.0), na, scalar(0.0))
            nb_moved = wp.where(wb > scalar(0.0), nb, scalar(0.0))
            share_ab = scalar(1.0) / wp.max(scalar(1.0), wp.max(na_moved, nb_moved))
            new_n, new_t = accumulate_impulse(
                old_n, old_t, n, u, Vn, gap, bounce, restitution, friction, share_ab, depth > scalar(0.0), wa,
                wb, Ia, Ib, ra, rb,
            )  # fmt: skip
        if apply_J:
            J = (new_n - old_n) * n + (new_t - old_t)
            if kept:
                if bounce != 0:
                    new_n = scalar(0.0)
                    new_t = vec3(scalar(0.0))
                impulses.normal[i] = new_n
                impulses.tangent[i] = new_t
                impulses.partner[i] = b
                impulses.written[a] = 1
            wp.atomic_add(object_dv, shard, a, wa * J)
            wp.atomic_add(object_dv, shard, b, -wb * J)
            wp.atomic_add(object_dw, shard, a, Ia * wp.cross(ra, J))
            wp.atomic_add(object_dw, shard, b, -(Ib * wp.cross(rb, J)))
        return kept, new_n, new_t

    return rigid_bodies, rigid_approach, rigid_impulse


@functools.cache
def vertex_correction_func(storage, features: ContactFeatures):
    """Returns ``vertex_correction(...)``: a pair's corrections of its vertices, into the shard's buffers."""
    f = features
    st = types_for(storage)
    scalar = compute_scalar(storage, f.accumulate64)
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    Impulses = impulse_struct(scalar)

    @wp.func
    def vertex_correction(
        i: int,
        j0: int,
        j1: int,
        j2: int,
        b: int,
        shard: int,
        bw: vec3,
        wi: scalar,
        wj: vec3,
        n: vec3,
        p: vec3,
        c: vec3,
        F: mat33,
        F_inv: mat33,
        dent: vec3,
        Vn: scalar,
        gap: scalar,
        depth: scalar,
        kept: bool,
        new_n: scalar,
        new_t: vec3,
        h: scalar,
        friction: scalar,
        max_push_speed: scalar,
        v: wp.array(dtype=st.vec3),
        impulses: Impulses,
        dx: wp.array2d(dtype=vec3),
        dv: wp.array2d(dtype=vec3),
    ):
        # The vertices' corrections, split between i and the contact point by their
        # inverse masses (wi, wj): the push out (depth), the approach left after the
        # objects' (all of it, or beyond the thickness what would cross it), and
        # Coulomb friction in position form on the substep's relative tangential
        # displacement, bounded by the normal correction.
        vrel = vec3(v[i]) - (bw[0] * vec3(v[j0]) + bw[1] * vec3(v[j1]) + bw[2] * vec3(v[j2]))
        vn = wp.dot(vrel, n)
        Vn_stop = wp.min(scalar(0.0), Vn + gap)
        vn_own = vn - Vn_stop
        dvn = wp.max(scalar(0.0), -vn_own - gap)
        normal = wp.max(depth, h * (dvn - Vn_stop))
        dt = h * (vrel - vn * n)
        lt = wp.length(dt)
        slide = vec3(scalar(0.0))
        if lt > scalar(0.0):
            slide = -dt * wp.min(scalar(1.0), friction * normal / lt)
        corr_t = slide
        if kept:
            # Static friction anchored: while the objects' impulses stick, i is pulled back
            # to the point of B (its actual surface, as for phi) where the pair started
            # sticking, at most max_push_speed x h a pass, with no velocity.
            off_t = vec3(scalar(0.0))
            anchored = impulses.anchor_partner[i] == b
            if anchored:
                off = p - (c + F * impulses.anchor[i] + dent)
                off_t = off - wp.dot(off, n) * n
            sticking = new_n > scalar(0.0) and wp.length(new_t) < (scalar(STICK) * friction * new_n)
            if sticking and anchored:
                lt_off = wp.length(off_t)
                corr_t = -off_t * wp.min(scalar(1.0), max_push_speed * h / lt_off)
            else:
                impulses.anchor[i] = F_inv * (p - c - dent)
                impulses.anchor_partner[i] = b
        corr = depth * n + corr_t
        # The sliding is reduced in velocity as the positions are (the push and the
        # anchor's pull write none: the substep's velocity is its motion).
        dvel = slide / h + dvn * n
        wp.atomic_add(dx, shard, i, wi * corr)
        wp.atomic_add(dv, shard, i, wi * dvel)
        wp.atomic_add(dx, shard, j0, -wj[0] * corr)
        wp.atomic_add(dv, shard, j0, -wj[0] * dvel)
        wp.atomic_add(dx, shard, j1, -wj[1] * corr)
        wp.atomic_add(dv, shard, j1, -wj[1] * dvel)
        wp.atomic_add(dx, shard, j2, -wj[2] * corr)
        wp.atomic_add(dv, shard, j2, -wj[2] * dvel)

    return vertex_correction


@functools.cache
def narrow_phase_kernel(storage, features: ContactFeatures, counting: bool):
    """Returns a narrow-phase kernel; launch with dim = objects of a shard.

    Two kernels find the same pairs: the ``counting`` one (once per
    projection) counts each vertex's and each object's pairs (a face vertex j
    counts its weight); the other (once per pass) writes each pair's
    corrections, scaled by 1 / max(n_i, n_j) (n_j the largest of the face's
    three) on its vertices and 1 / max(n_A, n_B) on the objects. Only pairs
    of objects the count found are corrected, so later stages skip every
    object without pairs. A sleeping object (with ``features.sleep``) is
    anchored, and two sleeping objects are not tested against each other.
    """
    return _narrow_phase_kernel(
        storage, restricted(features, "shards", "pins", "sleep", "accumulate64"), counting
    )


@functools.cache
def _narrow_phase_kernel(storage, f: ContactFeatures, counting: bool):
    st = types_for(storage)
    local = storage == wp.float32  # positions relative to each object's origin (State.origin)
    scalar = compute_scalar(storage, f.accumulate64)
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    pair_count = pair_count_func(scalar, f.shards)
    Impulses = impulse_struct(scalar)
    contact_point, pair_weights, two_sided_normal = surface_funcs(storage, f)
    rigid_bodies, rigid_approach, rigid_impulse = rigid_pair_funcs(storage, f)
    vertex_correction = vertex_correction_func(storage, f)

    @wp.kernel(enable_backward=False, module="unique")
    def narrow_phase(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        object_grid: wp.array(dtype=wp.int32),
        grid_origin: wp.array(dtype=st.vec3),
        grid_cell: wp.array(dtype=st.scalar),
        grid_dims: wp.array(dtype=wp.vec3i),
        grid_offset: wp.array(dtype=wp.int32),
        grid_distance: wp.array(dtype=wp.float32),
        grid_face: wp.array(dtype=wp.vec3i),
        vertex_mass: wp.array(dtype=st.scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
        vertex_rest: wp.array(dtype=st.vec3),
        thickness: scalar,
        restitution: scalar,
        friction: scalar,
        max_push_speed: scalar,
        # Solver:
        object_offset: int,
        shard: int,
        h: scalar,
        bounce_speed: scalar,
        first: int,
        warm: int,
        object_inv_mass: wp.array(dtype=scalar),
        object_velocity: wp.array(dtype=vec3),
        object_omega: wp.array(dtype=vec3),
        object_com: wp.array(dtype=vec3),
        object_inertia_inv: wp.array(dtype=mat33),
        # State in:
        x_in: wp.array(dtype=st.vec3),
        v_in: wp.array(dtype=st.vec3),
        origin_in: wp.array(dtype=wp.vec3d),
        asleep_in: wp.array(dtype=wp.int32),
        # Contacts in:
        bvh: wp.uint64,
        object_lower_in: wp.array(dtype=wp.vec3f),
        object_upper_in: wp.array(dtype=wp.vec3f),
        object_center_in: wp.array(dtype=st.vec3),
        object_frame_in: wp.array(dtype=st.mat33),
        # Solver out (this shard's rows; the vertex counts are read from every row):
        dx: wp.array2d(dtype=vec3),
        dv: wp.array2d(dtype=vec3),
        count: wp.array2d(dtype=scalar),
        object_dv: wp.array2d(dtype=vec3),
        object_dw: wp.array2d(dtype=vec3),
        object_count: wp.array2d(dtype=scalar),
        # Contacts out (per vertex of A, written only by A's thread):
        impulses: Impulses,
    ):
        a = wp.tid() + object_offset
        a_asleep = False
        if wp.static(f.sleep):
            a_asleep = asleep_in[a] != 0
        na = scalar(0.0)
        if wp.static(not counting):
            na = pair_count(object_count, a)
            if na == scalar(0.0):
                return
        reach = thickness * scalar(REACH)
        pad = wp.vec3f(wp.float32(reach))
        query = wp.bvh_query_aabb(bvh, object_lower_in[a] - pad, object_upper_in[a] + pad)
        ga = object_grid[a]
        Fa_inv_t = wp.transpose(wp.inverse(mat33(object_frame_in[a])))
        b = int(0)
        while wp.bvh_query_next(query, b):
            touched = True
            nb = scalar(0.0)
            if wp.static(not counting):
                nb = pair_count(object_count, b)
                touched = nb > scalar(0.0)
            b_asleep = False
            if wp.static(f.sleep):
                b_asleep = asleep_in[b] != 0
                if a_asleep and b_asleep:
                    touched = False
            if b != a and touched:
                lo = vec3(object_lower_in[b]) - vec3(reach)
                hi = vec3(object_upper_in[b]) + vec3(reach)
                # Positions relative to b's centre, from each object's origin.
                cb = vec3(object_center_in[b])
                c = cb
                oa = vec3(scalar(0.0))
                if wp.static(local):
                    oa = vec3(origin_in[a])
                    c = c + vec3(origin_in[b])
                F = mat33(object_frame_in[b])
                F_inv = wp.inverse(F)
                F_inv_t = wp.transpose(F_inv)
                for i in range(object_vertex_start[a], object_vertex_start[a + 1]):
                    p = vec3(x_in[i]) + oa
                    inside = p[0] >= lo[0] and p[1] >= lo[1] and p[2] >= lo[2]
                    if not (inside and p[0] <= hi[0] and p[1] <= hi[1] and p[2] <= hi[2]):
                        continue
                    phi, n, j0, j1, j2, bw, dent = contact_point(
                        p, c, cb, F, F_inv, F_inv_t, object_grid[b], object_vertex_start[b], grid_origin,
                        grid_cell, grid_dims, grid_offset, grid_distance, grid_face, vertex_rest, x_in,
                    )  # fmt: skip
                    if not (phi < reach):
                        continue
                    wi, wj, wsum = pair_weights(
                        i, j0, j1, j2, bw, a_asleep, b_asleep, vertex_mass, vertex_pinned
                    )
                    if not (wsum > scalar(0.0)):
                        continue
                    if wp.static(counting):
                        wp.atomic_add(count, shard, i, scalar(1.0))
                        wp.atomic_add(count, shard, j0, bw[0])
                        wp.atomic_add(count, shard, j1, bw[1])
                        wp.atomic_add(count, shard, j2, bw[2])
                        wp.atomic_add(object_count, shard, a, scalar(1.0))
                        wp.atomic_add(object_count, shard, b, scalar(1.0))
                        continue
                    if wp.static(TWO_SIDED > 0.0):
                        n = two_sided_normal(
                            n, i, ga, Fa_inv_t, grid_origin, grid_cell, grid_dims, grid_offset, grid_distance,
                            vertex_rest,
                        )  # fmt: skip
                    # The pair's share of its vertices' corrections.
                    ni = pair_count(count, i)
                    nj = wp.max(pair_count(count, j0), pair_count(count, j1))
                    nj = wp.max(nj, pair_count(count, j2))
                    share = scalar(1.0) / wp.max(scalar(1.0), wp.max(ni, nj))
                    wi = share * wi / wsum
                    wj = (share / wsum) * wp.cw_mul(bw, wj)
                    # Beyond the thickness (up to the reach) no push; a pass pushes out
                    # PUSH_RELAXATION of the penetration, at most max_push_speed x h.
                    depth = wp.min(
                        scalar(PUSH_RELAXATION) * wp.max(scalar(0.0), thickness - phi), max_push_speed * h
                    )
                    gap = wp.max(scalar(0.0), phi - thickness) / h
                    wa, wb, Ia, Ib = rigid_bodies(
                        a, b, a_asleep, b_asleep, object_inv_mass, object_inertia_inv
                    )
                    ra, rb, u, Vn = rigid_approach(
                        a, b, p, vec3(x_in[i]), n, origin_in, object_velocity, object_omega, object_com
                    )
                    kept, new_n, new_t = rigid_impulse(
                        i, a, b, shard, warm, first, n, u, Vn, gap, depth, na, nb, wa, wb, Ia, Ib, ra, rb,
                        bounce_speed, restitution, friction, impulses, object_dv, object_dw,
                    )  # fmt: skip
                    if warm == 0:  # the restart moves the objects only
                        vertex_correction(
                            i, j0, j1, j2, b, shard, bw, wi, wj, n, p, c, F, F_inv, dent, Vn, gap, depth,
                            kept, new_n, new_t, h, friction, max_push_speed, v_in, impulses, dx, dv,
                        )  # fmt: skip

    return narrow_phase


def _narrow_phase(
    m: "Model",
    state: "State",
    contacts: "Contacts",
    data: "StepData",
    shard: "Shard",
    *,
    counting: bool,
    restart: bool,
    first: bool,
    record: bool,
):
    col, s, c = m.collisions, data.contact, contacts
    scalar = data.compute
    return wp.launch(
        narrow_phase_kernel(m.scalar, data.contact_features, counting),
        dim=shard.count,
        inputs=[
            m.object_vertex_start, m.object_grid, m.grid_origin, m.grid_cell, m.grid_dims, m.grid_offset,
            m.grid_distance, m.grid_face, m.vertex_mass, m.vertex_pinned, m.vertex_rest,
            scalar(col.thickness), scalar(col.restitution), scalar(col.friction), scalar(col.max_push_speed),
            shard.first, shard.index, data.h, data.bounce_speed, int(first), int(restart),
            s.inv_mass, s.velocity, s.omega, s.com, s.inertia_inv,
            state.x, state.v, state.origin, state.asleep,
            c.bvh.id, c.object_lower, c.object_upper, c.object_center, c.object_frame,
        ],
        outputs=[s.dx, s.dv, s.count, s.object_dv, s.object_dw, s.object_count, c.impulses],
        device=m.device,
        record_cmd=record,
    )  # fmt: skip


def count_pairs(
    m: "Model", state: "State", contacts: "Contacts", data: "StepData", shard: "Shard", *, record=False
):
    """Counts the pairs of the shard's objects (once per projection, after the broad phase)."""
    return _narrow_phase(m, state, contacts, data, shard, counting=True, restart=False, first=False,
                         record=record)  # fmt: skip


def solve_pairs(
    m: "Model",
    state: "State",
    contacts: "Contacts",
    data: "StepData",
    shard: "Shard",
    *,
    restart: bool,
    first: bool,
    record=False,
):
    """One pass over the pairs of the shard's objects: their corrections into this shard's buffers.

    ``restart``: only apply the impulses each persisting pair ended the last
    substep with; ``first``: the substep's first relaxation, where an
    approach faster than the bounce speed bounces.
    """
    return _narrow_phase(m, state, contacts, data, shard, counting=False, restart=restart, first=first,
                         record=record)  # fmt: skip


# -- applying a pass's corrections --------------------------------------------------------------------


@functools.cache
def apply_kernel(storage, features: ContactFeatures):
    """Returns the kernel applying the shards' contact buffers; launch with dim = objects of a shard.

    v += dv + the rigid velocity change of the vertex's object (object_dv +
    object_dw × r, r from its centre of mass) and x += dx + h times that
    rigid change (the approach stopped does not sink in), then the ground
    and static colliders again, without bounce. ``last``: also clear the
    vertices' pair counts (the projection's last pass).
    """
    return _apply_kernel(storage, restricted(features, "shards", "ground", "colliders", "accumulate64"))


@functools.cache
def _apply_kernel(storage, f: ContactFeatures):
    st = types_for(storage)
    local = storage == wp.float32
    scalar = compute_scalar(storage, f.accumulate64)
    t = types_for(scalar)
    vec2, vec3 = t.vec2, t.vec3
    pair_count = pair_count_func(scalar, f.shards)
    static_response, store = static_response_func(scalar, storage, local, f.ground, f.colliders)
    Colliders = collider_struct(storage)

    @wp.kernel(enable_backward=False, module="unique")
    def apply_contacts(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        colliders: Colliders,
        # Solver:
        object_offset: int,
        h: scalar,
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        last: int,
        object_com: wp.array(dtype=vec3),
        # State in:
        origin_in: wp.array(dtype=wp.vec3d),
        # Solver, read and cleared ([shards, V] and [shards, O]; counts read, cleared in the last pass):
        dx: wp.array2d(dtype=vec3),
        dv: wp.array2d(dtype=vec3),
        count: wp.array2d(dtype=scalar),
        object_dv: wp.array2d(dtype=vec3),
        object_dw: wp.array2d(dtype=vec3),
        object_count: wp.array2d(dtype=scalar),
        static_held: wp.array(dtype=vec2),
        # State out:
        x_out: wp.array(dtype=st.vec3),
        v_out: wp.array(dtype=st.vec3),
    ):
        # One thread per object: an object without pairs has nothing to apply.
        o = wp.tid() + object_offset
        if pair_count(object_count, o) == scalar(0.0):
            return
        dV = vec3(scalar(0.0))
        dW = vec3(scalar(0.0))
        for k in range(wp.static(f.shards)):
            dV += object_dv[k, o]
            dW += object_dw[k, o]
            object_dv[k, o] = vec3(scalar(0.0))
            object_dw[k, o] = vec3(scalar(0.0))
        com = object_com[o]
        for i in range(object_vertex_start[o], object_vertex_start[o + 1]):
            sdv = dV + wp.cross(dW, vec3(x_out[i]) - com)
            sdx = h * sdv
            n = scalar(0.0)
            for k in range(wp.static(f.shards)):
                sdx += dx[k, i]
                sdv += dv[k, i]
                n += count[k, i]
            if n > scalar(0.0) or wp.length_sq(sdx) + wp.length_sq(sdv) > scalar(0.0):
                for k in range(wp.static(f.shards)):
                    dx[k, i] = vec3(scalar(0.0))
                    dv[k, i] = vec3(scalar(0.0))
                    if last != 0:
                        count[k, i] = scalar(0.0)
                # A push must not end inside the ground or a collider.
                org = vec3(scalar(0.0))
                if wp.static(local):
                    org = vec3(origin_in[o])
                xn, vn, held, _bounced = static_response(
                    vec3(x_out[i]) + sdx, vec3(v_out[i]) + sdv, org, ground_height, ground_restitution,
                    ground_friction, colliders, scalar(NO_BOUNCE), h, static_held[i],
                )  # fmt: skip
                if wp.static(f.ground or f.colliders):
                    static_held[i] = held
                store(x_out, i, xn, org, ground_height)
                v_out[i] = st.vec3(vn)

    return apply_contacts


def apply_contacts(
    m: "Model",
    state: "State",
    contacts: "Contacts",
    data: "StepData",
    shard: "Shard",
    *,
    last: bool,
    record=False,
):
    """Applies a pass's corrections to the shard's objects in contact, then the ground and colliders."""
    s = data.contact
    return wp.launch(
        apply_kernel(m.scalar, data.contact_features),
        dim=shard.count,
        inputs=[
            m.object_vertex_start,
            m.colliders,
            shard.first,
            data.h,
            *data.ground,
            int(last),
            s.com,
            state.origin,
        ],
        outputs=[
            s.dx,
            s.dv,
            s.count,
            s.object_dv,
            s.object_dw,
            s.object_count,
            data.static_held,
            state.x,
            state.v,
        ],
        device=m.device,
        record_cmd=record,
    )


# -- the stage ---------------------------------------------------------------------------------------


def relaxation_passes(projection: int, projections: int) -> list[bool]:
    """The passes of one projection's contacts, each True for a restart pass.

    The first projection restarts from the last substep's impulses (a pass
    that only applies them), then relaxes :data:`FIRST_PROJECTION_ITERATIONS`
    times where more projections follow, else :data:`CONTACT_ITERATIONS`.
    """
    relaxations = CONTACT_ITERATIONS
    if projection == 0 and projections > 1:
        relaxations = FIRST_PROJECTION_ITERATIONS
    return ([True] if projection == 0 else []) + [False] * relaxations


def resolve(
    run: Callable, contacts: "Contacts", data: "StepData", *, projection: int, projections: int
) -> None:
    """The object-object contacts of one projection: broad phase, pair count, relaxation passes.

    ``run(stage, **kwargs)`` launches a stage on every shard (``Solver``). The
    first relaxation of the first projection is where approaches bounce (the
    approach they reflect is the prediction's).
    """
    broad_phase(contacts, data)
    run(count_pairs)
    passes = relaxation_passes(projection, projections)
    for p, restart in enumerate(passes):
        run(object_motion, full=p == 0)
        run(solve_pairs, restart=restart, first=projection == 0 and p == 1)
        run(apply_contacts, last=p == len(passes) - 1)

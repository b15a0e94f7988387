"""Object-object contact: a broad phase over object bounds, a narrow phase in rest frames.

After each projection of a collision substep (``kernels/project.py``: the
shape-matching kernel has moved every vertex, set v to the substep's motion
so far and written each object's bounds and frame, see
``StepFeatures.collisions``):

1. a ``wp.Bvh`` over the objects' bounds, refitted once per projection, finds
   the objects whose bounds overlap (cost grows with the touching pairs, not
   with the square of the object count);
2. :func:`object_motion_kernel` writes each object's rigid motion
   (centre of mass, its velocity, angular velocity and inverse inertia),
   then :func:`collide_kernel`, one thread per object A: for each
   overlapping object B, every vertex of A inside B's bounds is mapped into
   B's rest frame, p_r = F_B⁻¹ (p - c_B) (F_B: B's linear goal map this
   substep, its rotation with the fitted stretch), and looked up in the
   signed distance grid of B's rest mesh (``kernels/sdf.py``). Closer than
   ``thickness`` (or inside), vertex i of A and B's contact point (the
   closest point of the rest face the grid names there, carried by that
   face's three vertices j with its barycentric weights) form a pair (found
   up to :data:`REACH` x ``thickness``, where only the approach is
   stopped): i and the point are pushed apart
   along the pair normal (B's normal blended with A's own, see
   :func:`collide_kernel`; position form,
   with sticking friction on the substep's relative tangential displacement,
   no velocity from the push here), the two objects' approach is stopped between
   the objects as rigid bodies (an impulse through the contact point), and
   the rest of the vertices' approach between i and the point. Each pair's
   corrections go to buffers of the launching thread, so CPU shards never
   write the same memory;
3. :func:`apply_kernel`, one thread per object: its vertices' corrections are
   applied, then the ground and static colliders again.

Steps 2-3 are relaxed (Jacobi) ``solver.CONTACT_ITERATIONS`` times per
projection (``solver.FIRST_PROJECTION_ITERATIONS`` in the first, on the
prediction, where more projections follow), each time with the objects'
velocities taken afresh; the projections that follow carry the pushes to
the whole of each object.

The objects' rigid-body impulses are accumulated per pair over the substep
(the normal one stays >= 0, the friction within Coulomb's cone of the
total), and a pair that persists from the last substep starts from the
impulses it ended with (:func:`carry_impulses_kernel`, then a restart pass
before the first relaxation): at rest the relaxation only corrects what
changed, instead of finding the whole load again every substep from a
Jacobi sweep that shares each correction among the objects' pairs.

B's shape is taken as its rest shape under its linear fit, moved by the
contact point's own displacement from that fit (its face's vertices',
weighted): a lookup that costs the same whatever the penetration depth,
exact where B's faces stay flat around the contact.
"""

import functools

import warp as wp

from .contact import NO_BOUNCE, collider_struct, static_response_func
from .rigid import rigid_funcs
from .sdf import sdf_funcs, triangle_weights_func
from .types import types_for

# Pairs are found up to REACH x thickness. Beyond the thickness nothing is
# pushed: only the approach that would cross it within the substep is stopped.
# Measured (stack of 5 boxes, 16 substeps): a pair pushed out to exactly the
# thickness dropped out of the contact every other substep, and the shape
# match pulled its vertices back in at ~0.2 m/s unstopped (the chatter).
REACH = 1.5
# Weight of A's own normal at vertex i in the pair normal, n ∝ n_B(i) - w n_A(i)
# (see collide_kernel). Measured on the stack at 2 substeps: 0 lets the rims slip
# 9 cm past each other; 1 makes an offset box lean further (creep 26 mm); 0.6: 14 mm.
TWO_SIDED = 0.6
# Share of a pair's penetration (below the thickness) that one pass pushes out
# (an under-relaxation: the passes and the next substeps close the rest).
# With the whole of it, a resting contact between rigid-like objects overshoots:
# the push dents the touching vertices, the next fit undoes the dent into the
# contact and the pass pushes again, a 2-substep cycle whose vertex speed the
# pile's vmax is, and which kept the pile and the pyramid of spheres moving.
# Measured with `shapematch rest` and 10 s runs (8 drops): 1 (no relaxation)
# 0.5, 0.4, 0.3, 0.25, 0.2 in BENCHMARKS.md ("Rest stability"); 0.3: creep of
# the pile at 16 substeps in the tenth second median 0.7 mm (2.2 with 1).
PUSH_RELAXATION = 0.3
# A pair sticks (its anchor holds) while its tangential impulse is inside this
# share of Coulomb's cone: near the cone's edge it slides, and the anchor moves.
# At 0.999, a pair whose impulse hovered at the edge stuck and slid in turn; the
# anchor it set while sliding was stale by the next pass (the shape match had
# moved i), and the pull back to it shook i by 0.6 mm every substep (0.07 m/s).
# Measured over 64 drops of each pile at 2 substeps (rest in the third second):
# 0.999 65 of 128, 0.95 82, 0.9 79 (BENCHMARKS.md, "Rest stability").
STICK = 0.95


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


@functools.cache
def impulse_struct(compute):
    """Returns the Warp struct type holding the contact pairs' rigid-body impulses, in ``compute`` precision.

    A pair is keyed by its vertex i of A (one pair per vertex: the first
    partner's), with fields of shape [V]: ``normal`` [N s] and ``tangent``
    [N s] (world), accumulated over the substep so far (from after the impact,
    for a pair that approached faster than the bounce speed), ``partner``
    (object B, -1 for none); ``warm_normal``, ``warm_tangent`` and ``warm_partner``, the
    same at the end of the last substep (where a pair persists, its
    relaxation restarts from them); ``anchor``, where the pair stuck: the
    contact point in B's rest frame when it last started sticking,
    F_B⁻¹ (p - c_B - d) with d the contact point's displacement from B's
    fit, and ``anchor_partner`` (B, -1 for none; kept while the pair
    persists from substep to substep, see :func:`collide_kernel`). Per object,
    shape [O]: ``written`` (1 if
    any of its vertices' entries is set this substep) and ``warm`` (1 if any
    of its last-substep entries is set), so that :func:`carry_impulses_kernel`
    visits only the vertices of objects in contact.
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


@functools.cache
def carry_impulses_kernel(compute):
    """Returns the kernel that starts a substep's impulses; launch with dim = objects of a shard.

    An object whose pairs set impulses in the last substep moves them to the
    ``warm_*`` fields and clears its own; one whose last-substep entries are
    older than that clears them (a pair restarts only from the substep just
    before). A vertex keeps its anchor only while its pair persists (the
    last substep's partner is the anchor's).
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


@functools.cache
def collide_kernel(storage, compute, pins: bool, counting: bool, shards: int, sleep: bool = False):
    """Returns a narrow-phase kernel; launch with dim = objects of a shard.

    With ``sleep``, a sleeping object (``asleep``, ``kernels/sleep.py``) is
    anchored: neither its vertices nor the object move, and two sleeping
    objects are not tested against each other.

    Two passes find the same pairs: the ``counting`` one (once per substep)
    counts each vertex's and each object's pairs (a face vertex j counts its
    weight in the pair); the other (once per relaxation iteration) writes
    each pair's corrections, scaled by 1 / max(n_i, n_j) (n_j the largest of
    the face's three) on all of its vertices and 1 / max(n_A, n_B) on both
    objects, so that every velocity change stays equal and opposite
    (momentum is kept exactly) and none is applied many times over. An
    object the impulses do not move (pinned or asleep) is left out of
    1 / max(n_A, n_B): its pairs do not share it. Shared over them, a ball
    landing at 1 m/s on a pinned slab that 8 other balls rest on, 0.1 m
    away, still approached at 0.69 m/s after its first substep at 2
    substeps (0.06 m/s with the slab to itself); now 0.07. The
    vertices' 1 / max(n_i, n_j) still counts pinned face vertices' pairs:
    without it (i's push not shared) the ball on a pinned slab at 8° kept
    a vertex flickering at 0.10 m/s at 2 substeps (creep 4.5 mm in the
    third second, 0.0 with it).

    A pair (vertex i of A, B's contact point) is active while i is closer
    than ``thickness`` to B's surface. The point is the closest point to
    F_B⁻¹ (p - c_B) of the rest face closest to the grid node there
    (``grid_face``), as weights w_k on that face's vertices j_k: it moves as
    w_k x_jk, and a correction on it is shared out as w_k / m_k over
    Σ w_k² / m_k (the inverse mass of the point), so i and the point move
    apart by exactly the correction. Measured on the pile of 16 spheres at 2
    substeps: with B's nearest vertex alone for the point, a vertex of one
    sphere resting on the middle of a face of another (weight 0.37 on the
    nearest of its corners, 51 mm from it) pushed that corner in by half the
    correction, and the corner's dent counted as the face's: the pair read
    as open the next pass, the fit undid the dent, and the corner cycled
    1.2 mm in and out every substep (0.185 m/s, for seconds). Over 64 drops
    of each pile (rest in the third second): 56 of 128 on the nearest
    vertex, 65 on the face (82 with :data:`STICK` 0.95).

    B's surface is its actual one at the point: the grid gives the distance to
    B's rest surface under its linear fit, less the point's displacement from
    its place under that fit along the normal. Measured on the stack of 5
    boxes at 16 substeps: against the fitted surface, both faces of a contact
    were dented a thickness deep (each object kept out of the other's undented
    shape), the next fit undid the dents at ~1 m/s into the contact every
    substep, and the stack kept vmax 0.040 m/s and crept 1.5 mm a second;
    against the actual surface, 0.010 m/s and 0.3 mm.

    - normal: B's normal at i blended with the opposite of A's own rest
      normal at i (weight :data:`TWO_SIDED`). Where a rim meets a rim (a
      stack of boxes), B's normal there points sideways and the rims slip
      past each other; A's own normal at its rim points the other way
      sideways, and the blend points up. Where the surfaces are smooth the
      two agree;
    - position (``dx``, vertex level, split between i and the point by their
      inverse masses): the gap is opened :data:`PUSH_RELAXATION` of the way back to
      ``thickness`` along the normal, and the
      relative tangential displacement of the substep, h (v_i - v_point)_t, is
      removed while it is within ``friction`` x the normal correction
      (sticking, so a resting stack does not creep), else reduced by that
      much (sliding). While the pair's rigid-body friction impulse (below)
      is inside Coulomb's cone (:data:`STICK`), i is also pulled back to the
      point of B where the pair started sticking (``impulses.anchor``, B's
      actual surface as for phi; at most ``max_push_speed`` x h a pass, no
      velocity): each substep's slide is stopped only up to what the passes
      converge to, and what they leave adds up. Measured on the pile of 16
      spheres at 2 substeps, seconds 9-10, 6 drops: its sphere-sphere
      contacts slid 0.59-1.25 mm a second (each drop's median; 0.68 over
      the drops), anchored 0.13-1.05 (0.47). The normal correction is the
      push-out or, where larger,
      the approach stopped (below) times h: at rest the gap is held at the
      thickness by stopping the approach, with next to no push-out, and a
      bound by the push-out alone let the contact slide (the stack of 5
      boxes at 2 substeps: creep 51 mm in the third second, 30 mm with this
      bound). The push-out writes no velocity here; the substep's velocity
      is the motion it made (``kernels/project.py``), so it counts as
      motion like any other correction of the substep. So each pass pushes
      by at most ``max_push_speed`` x h (a speed of at most that per pass):
      soft objects that sink deep into each other came apart at depth / h,
      and the next contact pushed deeper still. Measured on the pile of 16
      spheres (2 s, the worst vertex speed; free fall gives 2.1 m/s):
      stiffness 300 reached 1330 m/s (linear, 8 and 16 substeps) and 1120
      m/s (quadratic, 16), stiffness 1000 at 16 substeps 58 (linear) and
      1010 m/s (quadratic); with 1 m/s at most 7.5 m/s, and 2.1–3.0 m/s from
      stiffness 1000 up; with 0.3 m/s at most 2.8 m/s. The rest cases
      (``shapematch rest``) were as before;
    - object velocity (``object_dv``, ``object_dw``): the objects as rigid
      bodies (centre-of-mass velocity V, angular velocity ω = I⁻¹ L, from
      :func:`object_motion_kernel`). An impulse through the contact point,
      with the rigid bodies' inverse masses along n, stops their approach
      there, (V_A + ω_A × r_A - V_B - ω_B × r_B) · n (or, faster than the
      bounce speed in the ``first`` relaxation, reflects it with the
      restitution), and a tangential one their sliding. The pair's impulses
      are accumulated over the substep (``impulses``, keyed by vertex i):
      each pass adds 1 / max(n_A, n_B) of the step that would stop the
      motion at the point alone, the normal total stays >= 0 and the
      tangential total within ``friction`` x the normal total. In the
      ``warm`` (restart) pass, a pair that had impulses at the end of the
      last substep applies them and does nothing else. A contact vertex
      alone is too light to carry the objects above it: stopped only
      there, the next substep's fit carries it back in. Through the point
      rather than between the centres, an off-centre contact turns the
      objects as well: measured on the sphere pile (4 seeds), creep in the
      third second at 2 substeps 38-71 mm between centres, 5-15 mm through
      the point. Restarting from the last substep's impulses, with Coulomb
      on the totals, measured over 8 jitter seeds, creep in the third
      second: the pile at 16 substeps 1.9-40.7 mm (median 3.8, 5 of 8
      drops at rest), at 2 substeps 5.5-20.4 mm (median 9.2); when each
      pass started from zero and stopped only what was still approaching,
      with a friction bound from that pass alone: 3.4-28.6 mm (median 7.3,
      2 of 8) and 7.0-28.4 mm (median 20). The 5-box stack at 2 substeps:
      0.6 mm (was 0.5). In the ``first`` relaxation, a pair approaching
      faster than the bounce speed (an impact) applies its impulse but
      restarts its accumulation after it: carried into the next substep,
      an impact's impulse relaunched a ball dropped with restitution 0
      by 7 mm. The apply
      pass also moves the vertices by h times this velocity change, so
      that the stopped approach does not sink into the substep's positions;
    - vertex velocity (``dv``): what is left of the vertices' approach
      relative to their objects is stopped (all of it: capped at what had
      closed the gap, a resting pair kept part of the shape match's pull back
      in, and chattered), and the
      friction's tangential correction is also a velocity change (/ h).

    Between ``thickness`` and the reach, a pair has no push and no friction;
    its approach (objects' and vertices') is stopped down to what would just
    close the gap to ``thickness`` within the substep.
    """
    st = types_for(storage)
    local = storage == wp.float32  # positions relative to each object's origin (State.origin)
    t = types_for(compute)
    scalar = compute
    vec3, mat33 = t.vec3, t.mat33
    sample = sdf_funcs(scalar)
    triangle_weights = triangle_weights_func(scalar)
    pair_count = pair_count_func(compute, shards)
    Impulses = impulse_struct(compute)

    @wp.func
    def inverse_mass_along(wa: scalar, wb: scalar, Ia: mat33, Ib: mat33, ra: vec3, rb: vec3, d: vec3):
        # The two rigid bodies' inverse mass at the contact point along d (the
        # velocity change there per unit impulse, with the turns it causes).
        ka = wp.cross(ra, d)
        kb = wp.cross(rb, d)
        return wa + wb + wp.dot(ka, Ia * ka) + wp.dot(kb, Ib * kb)

    @wp.func
    def in_cone(new_n: scalar, t: vec3, n: vec3, friction: scalar):
        # The tangential impulse t in the contact's tangent plane now, within
        # friction x the normal one (Coulomb on the substep's totals).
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
        # The pair's accumulated normal and tangential impulse [N s] after this pass,
        # from old_n / old_t by a step that stops the rigid motions' approach (Vn +
        # gap: what would cross the thickness) and, in contact, their sliding, each
        # time share of it (Jacobi: the objects' pairs all correct at once). The
        # normal one stays >= 0 (it may give back what it pushed too much).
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

    @wp.kernel(enable_backward=False, module="unique")
    def collide_objects(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        object_grid: wp.array(dtype=wp.int32),
        grid_origin: wp.array(dtype=st.vec3),
        grid_cell: wp.array(dtype=st.scalar),
        grid_dims: wp.array(dtype=wp.vec3i),
        grid_offset: wp.array(dtype=wp.int32),
        grid_distance: wp.array(dtype=wp.float32),
        grid_face: wp.array(dtype=wp.vec3i),
        object_inv_mass: wp.array(dtype=scalar),
        vertex_mass: wp.array(dtype=st.scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
        vertex_rest: wp.array(dtype=st.vec3),
        thickness: scalar,
        restitution: scalar,
        friction: scalar,
        max_push_speed: scalar,
        # Step:
        object_offset: int,
        h: scalar,
        bounce_speed: scalar,
        first: int,
        bvh: wp.uint64,
        # State in:
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        origin: wp.array(dtype=wp.vec3d),
        object_lower: wp.array(dtype=wp.vec3f),
        object_upper: wp.array(dtype=wp.vec3f),
        object_center: wp.array(dtype=st.vec3),
        object_frame: wp.array(dtype=st.mat33),
        object_velocity: wp.array(dtype=vec3),
        object_omega: wp.array(dtype=vec3),
        object_com: wp.array(dtype=vec3),
        object_inertia_inv: wp.array(dtype=mat33),
        shard: int,
        # Out (this shard's rows of the buffers; counts: read all rows):
        dx: wp.array2d(dtype=vec3),
        dv: wp.array2d(dtype=vec3),
        count: wp.array2d(dtype=scalar),
        object_dv: wp.array2d(dtype=vec3),
        object_dw: wp.array2d(dtype=vec3),
        object_count: wp.array2d(dtype=scalar),
        # The pairs' impulses (per vertex of A; written only by A's thread):
        warm: int,
        impulses: Impulses,
        asleep: wp.array(dtype=wp.int32),
    ):
        a = wp.tid() + object_offset
        a_asleep = False
        if wp.static(sleep):
            a_asleep = asleep[a] != 0
        a0 = object_vertex_start[a]
        a1 = object_vertex_start[a + 1]
        # The pair counts of this substep's count pass (read, not written,
        # in the correcting passes).
        na = scalar(0.0)
        if wp.static(not counting):
            # Only the pairs of objects the count pass found are corrected (a
            # pair that appears within the relaxation waits for the next
            # substep), so the other stages may skip every untouched object.
            na = pair_count(object_count, a)
            if na == scalar(0.0):
                return
        reach = thickness * scalar(REACH)
        pad = wp.vec3f(wp.float32(reach))
        query = wp.bvh_query_aabb(bvh, object_lower[a] - pad, object_upper[a] + pad)
        ga = object_grid[a]
        Fa_inv_t = wp.transpose(wp.inverse(mat33(object_frame[a])))
        b = int(0)
        while wp.bvh_query_next(query, b):
            touched = True
            nb = scalar(0.0)
            if wp.static(not counting):
                nb = pair_count(object_count, b)
                touched = nb > scalar(0.0)
            b_asleep = False
            if wp.static(sleep):
                b_asleep = asleep[b] != 0
                if a_asleep and b_asleep:
                    touched = False
            if b != a and touched:
                lo = vec3(object_lower[b]) - vec3(reach)
                hi = vec3(object_upper[b]) + vec3(reach)
                # Positions relative to b's centre, from each object's origin.
                c = vec3(object_center[b])
                oa = vec3(scalar(0.0))
                if wp.static(local):
                    oa = vec3(origin[a])
                    c = c + vec3(origin[b])
                F = mat33(object_frame[b])
                F_inv = wp.inverse(F)
                F_inv_t = wp.transpose(F_inv)
                g = object_grid[b]
                b0 = object_vertex_start[b]
                for i in range(a0, a1):
                    p = vec3(x[i]) + oa
                    if p[0] >= lo[0] and p[1] >= lo[1] and p[2] >= lo[2]:
                        if p[0] <= hi[0] and p[1] <= hi[1] and p[2] <= hi[2]:
                            p_rest = F_inv * (p - c)  # i in B's rest frame
                            phi, grad, node = sample(
                                grid_distance, grid_offset[g], vec3(grid_origin[g]), scalar(grid_cell[g]),
                                grid_dims[g], p_rest,
                            )  # fmt: skip
                            # Back to the world: the normal is F⁻ᵀ ∇φ, and the
                            # distance scales by the stretch along it.
                            gw = F_inv_t * grad
                            glen = wp.length(gw)
                            if glen > scalar(0.0):
                                phi = phi * wp.length(grad) / glen
                            n = gw / wp.max(glen, scalar(1.0e-30))
                            # B's contact point: the closest point of the rest face
                            # closest to the grid node, weights bw (barycentric) on its
                            # vertices j0, j1, j2.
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
                                bw = triangle_weights(
                                    p_rest, vec3(vertex_rest[j0]), vec3(vertex_rest[j1]),
                                    vec3(vertex_rest[j2]),
                                )  # fmt: skip
                                # B's actual surface there, not its fitted one: the
                                # point's displacement from its place under B's linear
                                # fit, from its face's vertices (see collide_kernel).
                                cb = vec3(object_center[b])
                                dent = (
                                    bw[0] * (vec3(x[j0]) - (cb + F * vec3(vertex_rest[j0])))
                                    + bw[1] * (vec3(x[j1]) - (cb + F * vec3(vertex_rest[j1])))
                                    + bw[2] * (vec3(x[j2]) - (cb + F * vec3(vertex_rest[j2])))
                                )
                                phi = phi - wp.dot(dent, n)
                            else:
                                phi = scalar(1.0e30)
                            if phi < reach:
                                wi = scalar(1.0) / scalar(vertex_mass[i])
                                wj = vec3(
                                    scalar(1.0) / scalar(vertex_mass[j0]),
                                    scalar(1.0) / scalar(vertex_mass[j1]),
                                    scalar(1.0) / scalar(vertex_mass[j2]),
                                )
                                if wp.static(pins):
                                    if vertex_pinned[i] != wp.uint8(0):
                                        wi = scalar(0.0)
                                    if vertex_pinned[j0] != wp.uint8(0):
                                        wj[0] = scalar(0.0)
                                    if vertex_pinned[j1] != wp.uint8(0):
                                        wj[1] = scalar(0.0)
                                    if vertex_pinned[j2] != wp.uint8(0):
                                        wj[2] = scalar(0.0)
                                if wp.static(sleep):
                                    if a_asleep:
                                        wi = scalar(0.0)
                                    if b_asleep:
                                        wj = vec3(scalar(0.0))
                                # The pair's inverse mass along its normal: i's and the
                                # contact point's (w_k² / m_k summed over the face).
                                wsum = wi + wp.dot(wp.cw_mul(bw, bw), wj)
                                if wp.static(counting):
                                    if wsum > scalar(0.0):
                                        wp.atomic_add(count, shard, i, scalar(1.0))
                                        wp.atomic_add(count, shard, j0, bw[0])
                                        wp.atomic_add(count, shard, j1, bw[1])
                                        wp.atomic_add(count, shard, j2, bw[2])
                                        wp.atomic_add(object_count, shard, a, scalar(1.0))
                                        wp.atomic_add(object_count, shard, b, scalar(1.0))
                                    wsum = scalar(0.0)
                                if wsum > scalar(0.0):
                                    # Two-sided normal: B's normal at i and the opposite of
                                    # A's own (rest) normal at i. Where two rims or edges
                                    # meet, each side's normal alone points sideways (and
                                    # the rims slip past each other); their blend does not.
                                    if wp.static(TWO_SIDED > 0.0):
                                        _phia, grada, _nodea = sample(
                                            grid_distance, grid_offset[ga], vec3(grid_origin[ga]),
                                            scalar(grid_cell[ga]), grid_dims[ga], vec3(vertex_rest[i]),
                                        )  # fmt: skip
                                        own = Fa_inv_t * grada
                                        la = wp.length(own)
                                        if la > scalar(0.0):
                                            m2 = n - scalar(TWO_SIDED) * own / la
                                            lm = wp.length(m2)
                                            if lm > scalar(1.0e-6):
                                                n = m2 / lm
                                    ni = pair_count(count, i)
                                    nj = wp.max(pair_count(count, j0), pair_count(count, j1))
                                    nj = wp.max(nj, pair_count(count, j2))
                                    share = scalar(1.0) / wp.max(scalar(1.0), wp.max(ni, nj))
                                    wi = share * wi / wsum
                                    # The face vertices' shares of the point's correction.
                                    wj = (share / wsum) * wp.cw_mul(bw, wj)
                                    # Beyond the thickness (up to the reach), no push:
                                    # only the approach that would cross the thickness
                                    # within this substep is stopped. A pass pushes out
                                    # PUSH_RELAXATION of the penetration, at most
                                    # max_push_speed x h (see collide_kernel).
                                    depth = wp.min(
                                        scalar(PUSH_RELAXATION) * wp.max(scalar(0.0), thickness - phi),
                                        max_push_speed * h,
                                    )
                                    gap = wp.max(scalar(0.0), phi - thickness) / h
                                    # Velocity: the approach of the objects' rigid motions
                                    # at the contact point is stopped between the objects
                                    # (first), what is left of the vertices' approach
                                    # between i and the point (all of it, or beyond the
                                    # thickness all that would cross it).
                                    ra = vec3(x[i]) - object_com[a]
                                    rb = p - object_com[b]
                                    if wp.static(local):
                                        rb = p - (object_com[b] + vec3(origin[b]))
                                    u = (object_velocity[a] + wp.cross(object_omega[a], ra)) - (
                                        object_velocity[b] + wp.cross(object_omega[b], rb)
                                    )
                                    Vn = wp.dot(u, n)
                                    # The objects as rigid bodies: an impulse J through the
                                    # contact point, accumulated over the substep and
                                    # started from the pair's last one (see collide_kernel).
                                    wa = object_inv_mass[a]
                                    wb = object_inv_mass[b]
                                    Ia = object_inertia_inv[a]
                                    Ib = object_inertia_inv[b]
                                    if wp.static(sleep):
                                        if a_asleep:
                                            wa = scalar(0.0)
                                            Ia = mat33(scalar(0.0))
                                        if b_asleep:
                                            wb = scalar(0.0)
                                            Ib = mat33(scalar(0.0))
                                    # Vertex i keeps one pair's impulses: its first partner's.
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
                                        # The restart: the pair's impulses at the end of the
                                        # last substep, in this contact's frame.
                                        if kept and impulses.warm_partner[i] == b:
                                            apply_J = True
                                            new_n = impulses.warm_normal[i]
                                            new_t = in_cone(new_n, impulses.warm_tangent[i], n, friction)
                                    else:
                                        bounce = int(first != 0 and -Vn > bounce_speed)
                                        # Shared over the pairs of the objects it moves (an
                                        # anchored or sleeping one's pairs take nothing).
                                        na_moved = wp.where(wa > scalar(0.0), na, scalar(0.0))
                                        nb_moved = wp.where(wb > scalar(0.0), nb, scalar(0.0))
                                        share_ab = scalar(1.0) / wp.max(
                                            scalar(1.0), wp.max(na_moved, nb_moved)
                                        )
                                        new_n, new_t = accumulate_impulse(
                                            old_n, old_t, n, u, Vn, gap, bounce, restitution, friction,
                                            share_ab, depth > scalar(0.0), wa, wb, Ia, Ib, ra, rb,
                                        )  # fmt: skip
                                    if apply_J:
                                        J = (new_n - old_n) * n + (new_t - old_t)
                                        if kept:
                                            if bounce != 0:
                                                # An impact: its impulse is applied, not kept
                                                # (restarting from it would launch the objects
                                                # apart again); what follows accumulates anew.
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
                                    if warm != 0:
                                        continue  # the restart moves the objects only
                                    vrel = vec3(v[i]) - (
                                        bw[0] * vec3(v[j0]) + bw[1] * vec3(v[j1]) + bw[2] * vec3(v[j2])
                                    )
                                    vn = wp.dot(vrel, n)
                                    Vn_stop = wp.min(scalar(0.0), Vn + gap)
                                    vn_own = vn - Vn_stop
                                    dvn = wp.max(scalar(0.0), -vn_own - gap)
                                    # Coulomb, position form: the normal correction (the
                                    # push-out, or the approach stopped over the substep)
                                    # bounds the tangential one.
                                    normal = wp.max(depth, h * (dvn - Vn_stop))
                                    dt = h * (vrel - vn * n)
                                    lt = wp.length(dt)
                                    slide = vec3(scalar(0.0))
                                    if lt > scalar(0.0):
                                        slide = -dt * wp.min(scalar(1.0), friction * normal / lt)
                                    corr_t = slide
                                    if kept:
                                        # Static friction anchored (see collide_kernel): while
                                        # the objects' impulses stick, i is held to the point
                                        # of B where the pair stuck, not only against this
                                        # substep's slide.
                                        # B's point is its rest point under B's fit, moved by
                                        # the contact point's own displacement from the fit (B's
                                        # actual surface, as for phi): against the fitted point
                                        # alone, the dents going and coming every substep pulled
                                        # i with them (the pyramid at 2 substeps crept 8.9 mm,
                                        # 1.0 with the nearest vertex's displacement).
                                        off_t = vec3(scalar(0.0))
                                        anchored = impulses.anchor_partner[i] == b
                                        if anchored:
                                            off = p - (c + F * impulses.anchor[i] + dent)
                                            off_t = off - wp.dot(off, n) * n
                                        sticking = new_n > scalar(0.0) and wp.length(new_t) < (
                                            scalar(STICK) * friction * new_n
                                        )
                                        if sticking and anchored:
                                            lt_off = wp.length(off_t)
                                            corr_t = -off_t * wp.min(scalar(1.0), max_push_speed * h / lt_off)
                                        else:
                                            impulses.anchor[i] = F_inv * (p - c - dent)
                                            impulses.anchor_partner[i] = b
                                    corr = depth * n + corr_t
                                    # The sliding is reduced in velocity as the positions
                                    # are (the anchor's pull and the push-out write none).
                                    dvel = slide / h + dvn * n
                                    wp.atomic_add(dx, shard, i, wi * corr)
                                    wp.atomic_add(dv, shard, i, wi * dvel)
                                    wp.atomic_add(dx, shard, j0, -wj[0] * corr)
                                    wp.atomic_add(dv, shard, j0, -wj[0] * dvel)
                                    wp.atomic_add(dx, shard, j1, -wj[1] * corr)
                                    wp.atomic_add(dv, shard, j1, -wj[1] * dvel)
                                    wp.atomic_add(dx, shard, j2, -wj[2] * corr)
                                    wp.atomic_add(dv, shard, j2, -wj[2] * dvel)

    return collide_objects


@functools.cache
def apply_kernel(storage, compute, shards: int, ground: bool, colliders: bool):
    """Returns the kernel applying the shards' contact buffers; launch with dim = objects of a shard.

    v += dv + the rigid velocity change of the vertex's object
    (object_dv + object_dw × r, r from its centre of mass) and x += dx + h
    times that rigid change, then the ground and static colliders again,
    without bounce (a push must not end below the ground; a collision
    substep's bounces are decided in its prediction).
    ``last``: also clear the pair counts (the substep's last iteration).
    """
    st = types_for(storage)
    local = storage == wp.float32  # positions relative to each object's origin (State.origin)
    t = types_for(compute)
    scalar = compute
    vec2, vec3 = t.vec2, t.vec3
    pair_count = pair_count_func(compute, shards)
    static_response, store = static_response_func(scalar, storage, local, ground, colliders)
    Colliders = collider_struct(storage)

    @wp.kernel(enable_backward=False, module="unique")
    def apply_contacts(
        # Model:
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        static_colliders: Colliders,
        # Step:
        object_offset: int,
        h: scalar,
        last: int,
        object_vertex_start: wp.array(dtype=wp.int32),
        # Buffers of every shard, [shards, V] and [shards, O]: the corrections are read, then
        # cleared; the counts are read (the vertices' cleared in the last iteration):
        dx: wp.array2d(dtype=vec3),
        dv: wp.array2d(dtype=vec3),
        count: wp.array2d(dtype=scalar),
        object_dv: wp.array2d(dtype=vec3),
        object_dw: wp.array2d(dtype=vec3),
        object_count: wp.array2d(dtype=scalar),
        # The objects' centres of mass (object_motion_kernel):
        object_com: wp.array(dtype=vec3),
        # State in/out:
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        origin: wp.array(dtype=wp.vec3d),
        # What the substep's static contacts have held (kernels/contact.py), in/out:
        static_held: wp.array(dtype=vec2),
    ):
        # One thread per object: an object without pairs this substep has
        # nothing to apply and returns at once (per vertex, even that test
        # cost as much as the step kernel on 642 000 vertices).
        o = wp.tid() + object_offset
        if pair_count(object_count, o) == scalar(0.0):
            return
        # The object's rows of the buffers are read, then cleared for the next
        # iteration (only this thread reads them).
        dV = vec3(scalar(0.0))
        dW = vec3(scalar(0.0))
        for k in range(wp.static(shards)):
            dV += object_dv[k, o]
            dW += object_dw[k, o]
            object_dv[k, o] = vec3(scalar(0.0))
            object_dw[k, o] = vec3(scalar(0.0))
        com = object_com[o]
        start = object_vertex_start[o]
        end = object_vertex_start[o + 1]
        for i in range(start, end):
            # The objects' velocity change, and the position it would have
            # made in this substep (the approach stopped does not sink in).
            sdv = dV + wp.cross(dW, vec3(x[i]) - com)
            sdx = h * sdv
            n = scalar(0.0)
            for k in range(wp.static(shards)):
                sdx += dx[k, i]
                sdv += dv[k, i]
                n += count[k, i]
            if n > scalar(0.0) or wp.length_sq(sdx) + wp.length_sq(sdv) > scalar(0.0):
                for k in range(wp.static(shards)):
                    dx[k, i] = vec3(scalar(0.0))
                    dv[k, i] = vec3(scalar(0.0))
                    if last != 0:
                        count[k, i] = scalar(0.0)
                # The ground and static colliders again: a push must not end inside them.
                org = vec3(scalar(0.0))
                if wp.static(local):
                    org = vec3(origin[o])
                xn, vn, held, _bounced = static_response(
                    vec3(x[i]) + sdx, vec3(v[i]) + sdv, org, ground_height, ground_restitution,
                    ground_friction, static_colliders, scalar(NO_BOUNCE), h, static_held[i],
                )  # fmt: skip
                if wp.static(ground or colliders):
                    static_held[i] = held
                store(x, i, xn, org, ground_height)
                v[i] = st.vec3(vn)

    return apply_contacts


@functools.cache
def object_motion_kernel(storage, compute, shards: int):
    """Returns a kernel writing each object's rigid motion; dim = objects of a shard.

    Writes the centre-of-mass velocity, the angular velocity ω = I⁻¹ L and
    the centre of mass (of the positions as they are now; local to the
    object's origin for float32 storage); with ``full``, first I⁻¹ (about the
    centre of mass; the relaxation's later passes reuse it), zero for an
    anchored object (``object_inv_mass`` 0: it has pinned vertices).

    Only objects with pairs this substep (``object_count``) are visited.
    """
    st = types_for(storage)
    t = types_for(compute)
    scalar = compute
    vec3 = t.vec3
    mat33 = t.mat33
    pair_count = pair_count_func(compute, shards)
    _add_moments, centre_motion, inertia_inv_of = rigid_funcs(compute)

    @wp.kernel(enable_backward=False, module="unique")
    def object_motion(
        object_vertex_start: wp.array(dtype=wp.int32),
        vertex_mass: wp.array(dtype=st.scalar),
        object_inv_mass: wp.array(dtype=scalar),
        object_offset: int,
        object_count: wp.array2d(dtype=scalar),
        full: int,
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        velocity: wp.array(dtype=vec3),
        omega: wp.array(dtype=vec3),
        com: wp.array(dtype=vec3),
        inertia_inv: wp.array(dtype=mat33),
    ):
        o = wp.tid() + object_offset
        if pair_count(object_count, o) == scalar(0.0):
            return
        start = object_vertex_start[o]
        end = object_vertex_start[o + 1]
        # One pass: the moments about the object's origin, then moved to its
        # centre of mass (positions are offsets near the object in float32
        # storage, so the shift loses few digits; kernels/rigid.py).
        m = scalar(0.0)
        mx = vec3(scalar(0.0))
        p = vec3(scalar(0.0))
        L = vec3(scalar(0.0))
        second = mat33(scalar(0.0))
        for i in range(start, end):
            mi = scalar(vertex_mass[i])
            xi = vec3(x[i])
            vi = vec3(v[i])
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

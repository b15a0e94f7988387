"""Shape matching, the fused substep of every object: one thread per object.

One launch advances the objects of a shard by one substep of length h
(Müller et al. 2005, eq. 9-10, with damping). Each object is matched as one
or more *groups* (an object without clusters is one group; clusters are
overlapping groups, §4.4):

1. per group, one pass over its vertices (:func:`group_sums`) sums the
   mass-weighted offsets from a reference vertex r: the centroid c and
   A_pq (quadratic: Ã_pq) come out of that single pass;
2. per group, the polar rotation R and the goal map T
   (``kernels/goal_map.py``), and the plastic flow of its rest shape;
3. per vertex (:func:`move_vertex`): the goal g (T q~ + c, or the mean of
   its groups' goals), ``v <- keep v + alpha (g - x)/h + h gravity``,
   ``x <- x + h v``, then the ground and static colliders
   (``kernels/static_contact.py``) and pins.

Every group is matched against the positions at the start of the substep.
An object's vertices stay in cache between the passes, which is why the
stages are fused. On the CPU (``StepFeatures.lanes``) the passes of 1 and 3
are native loops that clang vectorises (``kernels/lanes.py``). In a
collision scene the same kernel is a projection (``StepFeatures.project``,
``kernels/project.py``): x += alpha (g - x) and v = (x - x_old)/h + v_extra.
Features a scene does not use are compiled out with ``wp.static``:
:func:`step_kernel` builds one kernel per precision and :class:`StepFeatures`.
"""

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import warp as wp

from .goal_map import goal_map_funcs
from .lanes import lane_funcs, read_sums_func
from .quadratic import quadratic_funcs
from .rigid import rigid_funcs
from .static_contact import NO_BOUNCE, advance_func, collider_struct, static_response_func
from .types import MODEL_QUADRATIC, compute_scalar, cpu_module_options, types_for

if TYPE_CHECKING:
    from ..model import Contacts, Model, State
    from ..solver import Shard, StepData

# float32 storage keeps positions relative to a per-object float64 origin
# (``State.origin``); the origin moves to the object's first vertex when that
# vertex is farther from it than this many RMS radii of the object's first
# group, so the stored offsets stay of the object's size.
REBASE_DISTANCE = 4.0

# In Müller's substep with the ground and no colliders, a vertex predicted this
# far above the ground [m per m of height], or closer, takes the ground's
# response with its object's rigid motion in its bounce speed; one farther up
# cannot touch it this substep (the margin covers the prediction's rounding).
BOUNCE_MARGIN = 1.0e-3

# A clustered object of at most MASK_GROUPS groups sums them with vertex masks
# (``Solver``'s vertex_group_mask, bit j: group j of the object) instead of
# gathering their members, where that visits at most MASK_VISITS vertices per
# member (a masked pass visits all the object's vertices for each group).
MASK_GROUPS = 32
MASK_VISITS = 3


@dataclass(frozen=True)
class StepFeatures:
    """What a step kernel variant is compiled with.

    Attributes:
        linear: the batch has linear objects.
        quadratic: the batch has quadratic objects.
        ground: the scene has a ground plane.
        colliders: the scene has static colliders (planes, spheres, boxes, meshes).
        collisions: objects collide with each other: the kernel also writes each
            object's bounds, centroid and linear goal map (``Contacts``).
        pins: the batch has pinned vertices.
        polar: polar decomposition method (``kernels/polar.py``).
        polar_iterations: iterations of the ``"iterative"`` method.
        clusters: some object is matched as several overlapping groups.
        plasticity: some object is plastic.
        mueller2005: some deformable object uses the paper's fit (``Material.fit``).
        sleep: objects may sleep: a sleeping object's substep is skipped.
        accumulate64: with float32 storage, compute in float64 and round once
            on store (a resting float32 object drifts otherwise: the same
            rounding every substep is a steady push).
        diagnostics: write per-group centroid, A_pq, rotation, goal map and
            per-vertex goals (tests and tools).
        project: the kernel is a projection of a collision substep
            (``kernels/project.py``) instead of Müller's substep.
        reassociate: compile the CPU code at -O3 and let clang reassociate
            floating-point sums (:func:`~.types.cpu_module_options`).
        lanes: on the CPU, the vertex passes run as vectorised native loops
            (``kernels/lanes.py``) where nothing but the ground touches the
            objects (:func:`uses_lanes`).
    """

    linear: bool = True
    quadratic: bool = False
    ground: bool = False
    colliders: bool = False
    collisions: bool = False
    pins: bool = False
    polar: str = "svd64"
    polar_iterations: int = 4
    clusters: bool = False
    plasticity: bool = False
    mueller2005: bool = False
    sleep: bool = False
    accumulate64: bool = True
    diagnostics: bool = False
    project: bool = False
    reassociate: bool = False
    lanes: bool = False


def uses_lanes(f: StepFeatures) -> bool:
    """Whether a step kernel of ``f`` runs its vertex loops through ``kernels/lanes.py``.

    Only Müller's substep with at most the ground, without pins, plasticity,
    static colliders, collisions or diagnostics: the native loops have no
    code for those.
    """
    excluded = f.project or f.colliders or f.collisions or f.pins or f.plasticity or f.diagnostics
    return f.lanes and not excluded


# The on/off features of a step kernel variant.
FEATURE_FLAGS = ("linear", "quadratic", "ground", "colliders", "collisions", "pins", "clusters", "plasticity",
                 "mueller2005", "sleep")  # fmt: skip


def all_step_features(diagnostics: bool = False) -> list[StepFeatures]:
    """Every production variant of the step kernel: each feature on and off, each polar method.

    The iterative method is listed with its default iteration count; other
    counts differ only in a loop bound.
    """
    out = []
    for bits in range(2 ** len(FEATURE_FLAGS)):
        on = {name: bool(bits >> k & 1) for k, name in enumerate(FEATURE_FLAGS)}
        for polar in ("svd", "svd64", "iterative"):
            iters = StepFeatures.polar_iterations if polar == "iterative" else 0
            out.append(StepFeatures(polar=polar, polar_iterations=iters, diagnostics=diagnostics, **on))
    return out


def pairwise_step_features() -> list[StepFeatures]:
    """Variants with no feature, each feature alone, every pair of features, and all, for each polar method.

    Every pair of feature flags is on together in at least one variant (the
    code of two features meets only in shared variables, never deeper), at
    a twentieth of the cost of compiling all 2^10 x 3 variants.
    """
    sets = [()] + [(a,) for a in FEATURE_FLAGS]
    sets += [(a, b) for k, a in enumerate(FEATURE_FLAGS) for b in FEATURE_FLAGS[k + 1 :]]
    sets.append(FEATURE_FLAGS)
    out = []
    for on in sets:
        for polar in ("svd", "svd64", "iterative"):
            iters = StepFeatures.polar_iterations if polar == "iterative" else 0
            flags = {name: name in on for name in FEATURE_FLAGS}
            out.append(StepFeatures(polar=polar, polar_iterations=iters, **flags))
    return out


@functools.cache
def rebase_func(scalar):
    """Returns ``rebase(o, first, inv_size, origin) -> shift``, which keeps object o's origin near it.

    With float32 storage: moves the origin to the first vertex once that is
    more than :data:`REBASE_DISTANCE` RMS radii away, and returns the move,
    which the caller takes off the object's positions.
    """
    vec3 = types_for(scalar).vec3

    @wp.func
    def rebase(o: int, first: vec3, inv_size: scalar, origin: wp.array(dtype=wp.vec3d)):
        shift = vec3(scalar(0.0))
        size = scalar(1.0) / inv_size
        if wp.length(first) > scalar(REBASE_DISTANCE) * size:
            shift = first
            origin[o] = origin[o] + wp.vec3d(shift)
        return shift

    return rebase


@functools.cache
def group_funcs(storage, features: StepFeatures):
    """Returns ``(group_sums, goal_delta)``: the two passes over a group's vertices.

    ``group_sums(m0, m1, indexed, moments, ...)`` sums over members m0..m1 (of
    ``group_members`` where ``indexed``, else vertices m0..m1) relative to the
    first member r: Σ w, Σ w q, Σ w (x - r), Σ w (x - r) qᵀ and the quadratic
    blocks, with the fit weights w (the masses, pinned ones times the group's
    ``pin_weight``), and (with ``moments``) the rigid-motion moments of the
    bounce with the masses. ``goal_delta(i, ...)`` is g_i - x_i for the group's map.
    """
    f = features
    scalar = compute_scalar(storage, f.accumulate64)
    st = types_for(storage)
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    squares, cross_terms, _join39, _block39, _quad_lift = quadratic_funcs(scalar)
    add_moments, _centre_motion, _inertia_inv = rigid_funcs(scalar)
    # Müller's substep bounces off the ground and colliders (a collision substep in its prediction).
    bounces = (not f.project) and (f.ground or f.colliders)

    @wp.func
    def member(k: int, indexed: bool, group_members: wp.array(dtype=wp.int32)) -> int:
        i = k
        if wp.static(f.clusters):
            if indexed:
                i = group_members[k]
        return i

    @wp.func
    def rest_offset(i: int, qc: vec3, Sp: mat33, vertex_rest: wp.array(dtype=st.vec3)) -> vec3:
        # q of vertex i in its group (qc: the group's rest centre), in the plastic rest shape.
        q = vec3(vertex_rest[i]) - qc
        if wp.static(f.plasticity):
            q = Sp * q
        return q

    @wp.func
    def group_sums(
        m0: int,
        m1: int,
        indexed: bool,
        moments: bool,
        qc: vec3,
        Sp: mat33,
        s: scalar,
        is_quad: bool,
        pin_weight: scalar,
        group_members: wp.array(dtype=wp.int32),
        vertex_rest: wp.array(dtype=st.vec3),
        vertex_mass: wp.array(dtype=st.scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
    ):
        # Σ m and Σ m q are summed here, in the kernel's own rounding, not taken
        # from the host: float32 masses and offsets would bias the centroid the
        # same way every substep, and a resting object would drift.
        r = vec3(x[member(m0, indexed, group_members)])
        bm = scalar(0.0)
        bmd = vec3(scalar(0.0))
        sum_m = scalar(0.0)
        sum_mq = vec3(scalar(0.0))
        sum_md = vec3(scalar(0.0))
        apq = mat33(scalar(0.0))
        apq_sq = mat33(scalar(0.0))
        apq_x = mat33(scalar(0.0))
        mv = vec3(scalar(0.0))
        mdv = vec3(scalar(0.0))
        mdd = mat33(scalar(0.0))
        for k in range(m0, m1):
            i = member(k, indexed, group_members)
            q = rest_offset(i, qc, Sp, vertex_rest)
            mi = scalar(vertex_mass[i])
            di = vec3(x[i]) - r
            md = mi * di
            if wp.static(bounces):
                if moments:
                    mv, mdv, mdd = add_moments(mi, md, di, vec3(v[i]), mv, mdv, mdd)
                    if wp.static(f.pins):
                        bm += mi
                        bmd += md
            if wp.static(f.pins):
                if vertex_pinned[i] != wp.uint8(0):
                    mi = mi * pin_weight
                    md = mi * di
            sum_m += mi
            sum_mq += mi * q
            sum_md += md
            apq += wp.outer(md, q)
            if wp.static(f.quadratic):
                if is_quad:
                    apq_sq += wp.outer(md, squares(q, s))
                    apq_x += wp.outer(md, cross_terms(q, s))
        if wp.static(not f.pins):
            bm = sum_m  # the fit weights are the masses
            bmd = sum_md
        return r, sum_m, sum_mq, sum_md, apq, apq_sq, apq_x, mv, mdv, mdd, bm, bmd

    @wp.func
    def goal_delta(
        i: int,
        qc: vec3,
        Sp: mat33,
        s: scalar,
        is_quad: bool,
        c: vec3,
        TL: mat33,
        TS: mat33,
        TX: mat33,
        vertex_rest: wp.array(dtype=st.vec3),
        x: wp.array(dtype=st.vec3),
    ) -> vec3:
        # (c - x) + T q~ rather than (T q~ + c) - x: c and x are both far from the
        # origin and their difference is exact; T q~ (without its mean, which c
        # holds) is small.
        q = rest_offset(i, qc, Sp, vertex_rest)
        gq = TL * q
        if wp.static(f.quadratic):
            if is_quad:
                gq += TS * squares(q, s) + TX * cross_terms(q, s)
        return (c - vec3(x[i])) + gq

    return group_sums, goal_delta


@functools.cache
def vertex_funcs(storage, features: StepFeatures):
    """Returns ``(move_vertex, rigid_motion, object_moments)``: the vertex update, the bounce's motion.

    ``move_vertex(i, d, ...)`` moves vertex i towards its goal x_i + d and
    returns its new position; in Müller's substep a vertex bounces off the
    ground or a collider only where its object's rigid motion there (from
    ``rigid_motion``) is faster than the bounce speed: slower, its motion
    into the surface is the object's wobble, not an impact, and a bounce
    would feed it. ``object_moments`` sums the moments of that rigid motion
    over an object's vertices (clustered objects; a single group sums them
    in its own pass).
    """
    f = features
    scalar = compute_scalar(storage, f.accumulate64)
    local = storage == wp.float32
    st = types_for(storage)
    t = types_for(scalar)
    vec2, vec3, mat33 = t.vec2, t.vec3, t.mat33
    Colliders = collider_struct(storage)
    static_response, store = static_response_func(scalar, storage, local, f.ground, f.colliders)
    advance = advance_func(scalar, storage, local, f.ground, f.colliders)
    add_moments, centre_motion, inertia_inv = rigid_funcs(scalar)
    bounces = (not f.project) and (f.ground or f.colliders)

    @wp.func
    def rigid_motion(r: vec3, m: scalar, md: vec3, mv: vec3, mdv: vec3, mdd: mat33):
        # The object's centre of mass c, its velocity V and angular velocity W = I⁻¹ L
        # at the start of the substep, from moments about vertex r (kernels/rigid.py).
        e, V, L = centre_motion(m, md, mv, mdv)
        return r + e, V, inertia_inv(m, e, mdd) * L

    @wp.func
    def object_moments(
        start: int,
        end: int,
        vertex_mass: wp.array(dtype=st.scalar),
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
    ):
        r = vec3(x[start])
        m = scalar(0.0)
        md = vec3(scalar(0.0))
        mv = vec3(scalar(0.0))
        mdv = vec3(scalar(0.0))
        mdd = mat33(scalar(0.0))
        for i in range(start, end):
            mi = scalar(vertex_mass[i])
            di = vec3(x[i]) - r
            m += mi
            mdi = mi * di
            md += mdi
            mv, mdv, mdd = add_moments(mi, mdi, di, vec3(v[i]), mv, mdv, mdd)
        return r, m, md, mv, mdv, mdd

    @wp.func
    def bounce_speed_at(xi: vec3, c: vec3, V: vec3, W: vec3, keep: scalar, bounce_speed: scalar):
        out = bounce_speed
        if wp.length(keep * (V + wp.cross(W, xi - c))) <= bounce_speed:
            out = scalar(NO_BOUNCE)
        return out

    @wp.func
    def move_vertex(
        i: int,
        d: vec3,
        ah: scalar,
        keep: scalar,
        h: scalar,
        hg: vec3,
        c_rigid: vec3,
        V_rigid: vec3,
        W_rigid: vec3,
        bounce_speed: scalar,
        vertex_pinned: wp.array(dtype=wp.uint8),
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        colliders: Colliders,
        org: vec3,
        x_old: wp.array(dtype=st.vec3),
        v_extra: wp.array(dtype=vec3),
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        static_held: wp.array(dtype=vec2),
        diag_goal: wp.array(dtype=st.vec3),
    ):
        xi = vec3(x[i])
        if wp.static(f.diagnostics):
            diag_goal[i] = st.vec3((xi + d) + org)
        if wp.static(f.pins):
            if vertex_pinned[i] != wp.uint8(0):
                v[i] = st.vec3(storage(0.0))
                return xi
        xn = xi
        vi = vec3(scalar(0.0))
        if wp.static(f.project):
            # A projection: x += alpha (g - x); the velocity is the substep's motion, and
            # the substep's static contacts so far hold the vertex (static_held).
            xn = xi + h * (ah * d)
            vi = (xn - vec3(x_old[i])) / h + v_extra[i]
            if wp.static(f.ground or f.colliders):
                xn, vi, held, _bounced = static_response(
                    xn, vi, org, ground_height, ground_restitution, ground_friction, colliders,
                    scalar(NO_BOUNCE), h, static_held[i],
                )  # fmt: skip
                static_held[i] = held
        else:
            vi = keep * vec3(v[i]) + ah * d + hg
            near = True
            if wp.static(f.ground and not f.colliders):
                # Only a vertex predicted within BOUNCE_MARGIN of the ground can touch it
                # and needs its bounce speed and the ground's response.
                zw = xi[2] + h * vi[2]
                if wp.static(local):
                    zw = zw + org[2]
                near = zw - ground_height < scalar(BOUNCE_MARGIN) * (scalar(1.0) + wp.abs(zw))
            if near:
                bounce = bounce_speed
                if wp.static(bounces):
                    bounce = bounce_speed_at(xi, c_rigid, V_rigid, W_rigid, keep, bounce_speed)
                xn, vi, _held, _bounced = advance(
                    xi, vi, h, org, ground_height, ground_restitution, ground_friction, colliders, bounce
                )
            else:
                xn = xi + h * vi
        store(x, i, xn, org, ground_height)
        v[i] = st.vec3(vi)
        return xn

    return move_vertex, rigid_motion, object_moments


@functools.cache
def cluster_funcs(storage, features: StepFeatures):
    """Returns ``cluster_goals(...) -> frame``: the goals of every group of a clustered object.

    Every group is fitted to the positions at the start of the substep, and
    each vertex's goal offsets g - x from its groups are summed into
    ``vertex_goal_sum``. Returns the object's contact frame, its first
    group's rotation.
    """
    f = features
    scalar = compute_scalar(storage, f.accumulate64)
    st = types_for(storage)
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    fit_group = goal_map_funcs(storage, f)
    group_sums, goal_delta = group_funcs(storage, f)
    lanes = uses_lanes(f)
    native = lane_funcs(storage, f.accumulate64, f.ground, f.quadratic)
    lane_group_sums, lane_goal_sums = native.group_sums, native.goal_sums
    masked_sums, masked_goals = native.masked_group_sums, native.masked_goal_sums
    read_sums, _read_moments, _read_mass_moments, _reach = read_sums_func(scalar, f.quadratic)

    @wp.func
    def cluster_goals(
        start: int,
        end: int,
        g0: int,
        g1: int,
        model: int,
        fit: int,
        is_quad: bool,
        beta: scalar,
        plastic_h: scalar,
        plastic: vec3,
        org: vec3,
        group_member_start: wp.array(dtype=wp.int32),
        group_members: wp.array(dtype=wp.int32),
        group_rest_center: wp.array(dtype=st.vec3),
        group_quad_inv_size: wp.array(dtype=st.scalar),
        group_aqq_inv: wp.array(dtype=st.mat33),
        group_aqq_inv_sqrt: wp.array(dtype=st.mat33),
        group_aqq_inv_quad: wp.array(dtype=st.mat99),
        group_quad_mean: wp.array(dtype=st.vec9),
        group_pin_weight: wp.array(dtype=st.scalar),
        vertex_rest: wp.array(dtype=st.vec3),
        vertex_mass: wp.array(dtype=st.scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        group_rotation: wp.array(dtype=st.quat),
        group_plastic: wp.array(dtype=st.mat33),
        vertex_goal_sum: wp.array(dtype=vec3),
        lane_sums_out: wp.array2d(dtype=scalar),
        vertex_group_mask: wp.array(dtype=wp.int32),
        diag_centroid: wp.array(dtype=st.vec3),
        diag_apq: wp.array(dtype=st.mat39),
        diag_rotation: wp.array(dtype=st.mat33),
        diag_transform: wp.array(dtype=st.mat39),
    ):
        frame = wp.identity(3, dtype=scalar)
        Sp = wp.identity(3, dtype=scalar)
        masked = False
        if wp.static(lanes):
            visits = (g1 - g0) * (end - start)
            members = group_member_start[g1] - group_member_start[g0]
            masked = g1 - g0 <= MASK_GROUPS and visits <= MASK_VISITS * members
        for g in range(g0, g1):
            if wp.static(f.plasticity):
                Sp = mat33(group_plastic[g])
            s = scalar(group_quad_inv_size[g])
            m0 = group_member_start[g]
            m1 = group_member_start[g + 1]
            qc = vec3(group_rest_center[g])
            pw = scalar(1.0)
            if wp.static(f.pins):
                pw = scalar(group_pin_weight[g])
            if wp.static(lanes):
                first = group_members[m0]
                r = vec3(x[first])
                if masked:
                    masked_sums(
                        g, start, end, first, g - g0, is_quad, s, x, v, vertex_rest, vertex_mass,
                        vertex_group_mask, qc, lane_sums_out,
                    )  # fmt: skip
                else:
                    lane_group_sums(
                        g, m0, m1, is_quad, s, x, v, vertex_rest, vertex_mass, group_members, qc,
                        lane_sums_out,
                    )  # fmt: skip
                sum_m, sum_mq, sum_md, apq, apq_sq, apq_x = read_sums(lane_sums_out, g, is_quad)
            else:
                r, sum_m, sum_mq, sum_md, apq, apq_sq, apq_x, _mv, _mdv, _mdd, _bm, _bmd = group_sums(
                    m0, m1, True, False, qc, Sp, s, is_quad, pw, group_members, vertex_rest, vertex_mass,
                    vertex_pinned, x, v,
                )  # fmt: skip
            shift, t0, R, TL, TS, TX = fit_group(
                g, model, fit, is_quad, beta, plastic_h, plastic, sum_m, sum_mq, sum_md, apq, apq_sq, apq_x,
                Sp, group_aqq_inv, group_aqq_inv_sqrt, group_aqq_inv_quad, group_quad_mean, group_rotation,
                group_plastic, diag_apq, diag_rotation, diag_transform,
            )  # fmt: skip
            if g == g0:
                frame = R
            c = r + shift
            if wp.static(f.diagnostics):
                diag_centroid[g] = st.vec3(c + org)
            c = c - t0
            if wp.static(lanes):
                if masked:
                    masked_goals(
                        start, end, g - g0, is_quad, s, qc, c, TL, TS, TX, x, vertex_rest, vertex_group_mask,
                        vertex_goal_sum,
                    )  # fmt: skip
                else:
                    lane_goal_sums(
                        m0, m1, is_quad, s, qc, c, TL, TS, TX, x, vertex_rest, group_members, vertex_goal_sum
                    )
            else:
                for k in range(m0, m1):
                    i = group_members[k]
                    vertex_goal_sum[i] += goal_delta(i, qc, Sp, s, is_quad, c, TL, TS, TX, vertex_rest, x)
        return frame

    return cluster_goals


@functools.cache
def contact_frame_funcs(storage, features: StepFeatures):
    """Returns ``(add_to_bounds, write_contact_frame)``: each object's bounds and frame for the contacts.

    The bounds and centre of mass are summed relative to the object's first
    vertex r0 as its vertices move; the frame is its linear goal map (the
    first group's rotation for a clustered object), which maps the rest
    shape onto the current one for the narrow phase (``kernels/collide.py``).
    """
    scalar = compute_scalar(storage, features.accumulate64)
    st = types_for(storage)
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33

    @wp.func
    def add_to_bounds(m: scalar, xn: vec3, r0: vec3, new_m: scalar, new_md: vec3, lo: vec3, hi: vec3):
        return new_m + m, new_md + m * (xn - r0), wp.min(lo, xn), wp.max(hi, xn)

    @wp.func
    def write_contact_frame(
        o: int,
        r0: vec3,
        shift: vec3,
        org: vec3,
        new_m: scalar,
        new_md: vec3,
        lo: vec3,
        hi: vec3,
        frame: mat33,
        object_lower: wp.array(dtype=wp.vec3f),
        object_upper: wp.array(dtype=wp.vec3f),
        object_center: wp.array(dtype=st.vec3),
        object_frame: wp.array(dtype=st.mat33),
    ):
        # World bounds for the broad phase, rounded outwards to float32.
        lo_w = lo + org
        hi_w = hi + org
        pad_lo = vec3(wp.abs(lo_w[0]), wp.abs(lo_w[1]), wp.abs(lo_w[2])) * scalar(2.5e-7)
        pad_hi = vec3(wp.abs(hi_w[0]), wp.abs(hi_w[1]), wp.abs(hi_w[2])) * scalar(2.5e-7)
        object_lower[o] = wp.vec3f(lo_w - pad_lo)
        object_upper[o] = wp.vec3f(hi_w + pad_hi)
        object_center[o] = st.vec3((r0 + new_md / new_m) - shift)
        object_frame[o] = st.mat33(frame)

    return add_to_bounds, write_contact_frame


@functools.cache
def step_kernel(storage, features: StepFeatures):
    """Returns the fused substep kernel for one storage precision and feature set.

    Launch it with ``dim`` = the shard's object count (:func:`shape_match`);
    it updates the state in place (each thread owns its object's vertices
    and groups). With float32 storage, positions are relative to the
    object's ``origin`` (float64), which Müller's substep moves along with
    the object (:data:`REBASE_DISTANCE`; a collision substep moves it in its
    prediction); contacts, bounds and diagnostics are in world coordinates.
    """
    f = features
    scalar = compute_scalar(storage, f.accumulate64)
    local = storage == wp.float32
    st = types_for(storage)
    t = types_for(scalar)
    vec2, vec3, mat33 = t.vec2, t.vec3, t.mat33
    Colliders = collider_struct(storage)
    fit_group = goal_map_funcs(storage, f)
    group_sums, goal_delta = group_funcs(storage, f)
    move_vertex, rigid_motion, object_moments = vertex_funcs(storage, f)
    cluster_goals = cluster_funcs(storage, f)
    add_to_bounds, write_contact_frame = contact_frame_funcs(storage, f)
    rebase = rebase_func(scalar)
    bounces = (not f.project) and (f.ground or f.colliders)
    lanes = uses_lanes(f)
    native = lane_funcs(storage, f.accumulate64, f.ground, f.quadratic)
    lane_sums, lane_moments, lane_move = native.object_sums, native.moments, native.move
    lane_mass_moments, lane_move_summed = native.object_moments, native.move_summed
    read_sums, read_moments, read_mass_moments, lane_reach = read_sums_func(scalar, f.quadratic)

    @wp.kernel(enable_backward=False, module="unique", module_options=cpu_module_options(f.reassociate))
    def shape_match_step(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        object_group_start: wp.array(dtype=wp.int32),
        object_model: wp.array(dtype=wp.int32),
        object_fit: wp.array(dtype=wp.int32),
        object_beta: wp.array(dtype=st.scalar),
        object_plastic: wp.array(dtype=st.vec3),
        group_member_start: wp.array(dtype=wp.int32),
        group_members: wp.array(dtype=wp.int32),
        group_rest_center: wp.array(dtype=st.vec3),
        group_aqq_inv: wp.array(dtype=st.mat33),
        group_aqq_inv_sqrt: wp.array(dtype=st.mat33),
        group_aqq_inv_quad: wp.array(dtype=st.mat99),
        group_quad_inv_size: wp.array(dtype=st.scalar),
        group_quad_mean: wp.array(dtype=st.vec9),
        group_pin_weight: wp.array(dtype=st.scalar),
        vertex_rest: wp.array(dtype=st.vec3),
        vertex_mass: wp.array(dtype=st.scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
        vertex_inv_group_count: wp.array(dtype=st.scalar),
        colliders: Colliders,
        # Solver:
        object_offset: int,
        h: scalar,
        gravity: vec3,
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        bounce_speed: scalar,
        plastic_h: scalar,
        object_alpha: wp.array(dtype=st.scalar),
        object_keep: wp.array(dtype=st.scalar),
        vertex_group_mask: wp.array(dtype=wp.int32),
        x_old: wp.array(dtype=st.vec3),
        v_extra: wp.array(dtype=vec3),
        # State in:
        asleep_in: wp.array(dtype=wp.int32),
        # State out:
        x_out: wp.array(dtype=st.vec3),
        v_out: wp.array(dtype=st.vec3),
        group_rotation_out: wp.array(dtype=st.quat),
        group_plastic_out: wp.array(dtype=st.mat33),
        origin_out: wp.array(dtype=wp.vec3d),
        # Solver scratch (read and written):
        vertex_goal_sum: wp.array(dtype=vec3),
        static_held: wp.array(dtype=vec2),
        lane_sums_out: wp.array2d(dtype=scalar),
        near_list: wp.array(dtype=wp.int32),
        # Contacts out:
        object_lower_out: wp.array(dtype=wp.vec3f),
        object_upper_out: wp.array(dtype=wp.vec3f),
        object_center_out: wp.array(dtype=st.vec3),
        object_frame_out: wp.array(dtype=st.mat33),
        # Diagnostics out:
        diag_centroid: wp.array(dtype=st.vec3),
        diag_apq: wp.array(dtype=st.mat39),
        diag_rotation: wp.array(dtype=st.mat33),
        diag_transform: wp.array(dtype=st.mat39),
        diag_goal: wp.array(dtype=st.vec3),
    ):
        o = wp.tid() + object_offset
        if wp.static(f.sleep):
            if asleep_in[o] != 0:
                return  # nothing moves it; its bounds and frame stay those of its last substep
        x = x_out
        v = v_out
        start = object_vertex_start[o]
        end = object_vertex_start[o + 1]
        g0 = object_group_start[o]
        g1 = object_group_start[o + 1]
        model = object_model[o]
        fit = int(0)
        if wp.static(f.mueller2005):
            fit = object_fit[o]
        beta = scalar(object_beta[o])
        is_quad = False
        if wp.static(f.quadratic):
            is_quad = model == MODEL_QUADRATIC
        plastic = vec3(scalar(0.0))
        if wp.static(f.plasticity):
            plastic = vec3(object_plastic[o])
        ah = scalar(object_alpha[o]) / h
        keep = scalar(object_keep[o])
        hg = h * gravity
        org = vec3(scalar(0.0))
        if wp.static(local):
            org = vec3(origin_out[o])
        Sp = wp.identity(3, dtype=scalar)
        zero = vec3(scalar(0.0))

        # The updated positions' bounds and centre of mass (relative to the first vertex),
        # and the contact frame, for the contact stage.
        r0 = vec3(x[start])
        new_m = scalar(0.0)
        new_md = vec3(scalar(0.0))
        lo = vec3(scalar(1.0e30))
        hi = vec3(scalar(-1.0e30))
        frame = wp.identity(3, dtype=scalar)

        single = True
        if wp.static(f.clusters):
            single = g1 - g0 == 1
        if single:
            # One group over the object's contiguous vertices, moved as soon as it is fitted.
            if wp.static(f.plasticity):
                Sp = mat33(group_plastic_out[g0])
            s = scalar(group_quad_inv_size[g0])
            pw = scalar(1.0)
            if wp.static(f.pins):
                pw = scalar(group_pin_weight[g0])
            if wp.static(lanes):
                r = vec3(x[start])
                lane_sums(
                    g0, start, end, is_quad, s, x, v, vertex_rest, vertex_mass, group_members, zero,
                    lane_sums_out,
                )  # fmt: skip
                sum_m, sum_mq, sum_md, apq, apq_sq, apq_x = read_sums(lane_sums_out, g0, is_quad)
                mv = zero
                mdv = zero
                mdd = mat33(scalar(0.0))
                bm = sum_m
                bmd = sum_md
            else:
                r, sum_m, sum_mq, sum_md, apq, apq_sq, apq_x, mv, mdv, mdd, bm, bmd = group_sums(
                    start, end, False, True, zero, Sp, s, is_quad, pw, group_members, vertex_rest,
                    vertex_mass, vertex_pinned, x, v,
                )  # fmt: skip
            shift, t0, _R, TL, TS, TX = fit_group(
                g0, model, fit, is_quad, beta, plastic_h, plastic, sum_m, sum_mq, sum_md, apq, apq_sq,
                apq_x, Sp, group_aqq_inv, group_aqq_inv_sqrt, group_aqq_inv_quad, group_quad_mean,
                group_rotation_out, group_plastic_out, diag_apq, diag_rotation, diag_transform,
            )  # fmt: skip
            c = r + shift
            if wp.static(f.diagnostics):
                diag_centroid[g0] = st.vec3(c + org)
            c = c - t0
            frame = TL
            c_rigid = zero
            V_rigid = zero
            W_rigid = zero
            reach = True
            if wp.static(lanes and f.ground):
                # The bounce's moments only where a vertex may come near the ground.
                reach = lane_reach(
                    lane_sums_out, g0, r, c, TL, TS, TX, s, is_quad, keep, ah, hg, h, org[2], ground_height,
                    scalar(BOUNCE_MARGIN),
                )  # fmt: skip
                if reach:
                    lane_moments(
                        g0, start, end, is_quad, s, x, v, vertex_rest, vertex_mass, group_members, zero,
                        lane_sums_out,
                    )  # fmt: skip
                    mv, mdv, mdd = read_moments(lane_sums_out, g0)
            if wp.static(bounces):
                if reach:
                    c_rigid, V_rigid, W_rigid = rigid_motion(r, bm, bmd, mv, mdv, mdd)
            # Every vertex moves here, or (lanes) only those the native loop left near the ground.
            count = end - start
            if wp.static(lanes):
                count = lane_move(
                    start, end, reach, is_quad, s, zero, c, TL, TS, TX, keep, ah, hg, h, org[2],
                    ground_height, scalar(BOUNCE_MARGIN), x, v, vertex_rest, near_list,
                )  # fmt: skip
            for k in range(start, start + count):
                i = k
                if wp.static(lanes):
                    i = near_list[k]
                d = goal_delta(i, zero, Sp, s, is_quad, c, TL, TS, TX, vertex_rest, x)
                xn = move_vertex(
                    i, d, ah, keep, h, hg, c_rigid, V_rigid, W_rigid, bounce_speed, vertex_pinned,
                    ground_height, ground_restitution, ground_friction, colliders, org, x_old, v_extra, x,
                    v, static_held, diag_goal,
                )  # fmt: skip
                if wp.static(f.collisions):
                    new_m, new_md, lo, hi = add_to_bounds(
                        scalar(vertex_mass[i]), xn, r0, new_m, new_md, lo, hi
                    )
        if wp.static(f.clusters):
            if not single:
                # Each vertex moves once all its groups' goals are in, to their mean (a sum
                # would raise the effective alpha above 1).
                frame = cluster_goals(
                    start, end, g0, g1, model, fit, is_quad, beta, plastic_h, plastic, org,
                    group_member_start, group_members, group_rest_center, group_quad_inv_size, group_aqq_inv,
                    group_aqq_inv_sqrt, group_aqq_inv_quad, group_quad_mean, group_pin_weight, vertex_rest,
                    vertex_mass, vertex_pinned, x, v, group_rotation_out, group_plastic_out, vertex_goal_sum,
                    lane_sums_out, vertex_group_mask, diag_centroid, diag_apq, diag_rotation, diag_transform,
                )  # fmt: skip
                c_rigid = zero
                V_rigid = zero
                W_rigid = zero
                if wp.static(bounces):
                    if wp.static(lanes):
                        # Into the first group's row: its sums were read by cluster_goals.
                        r = vec3(x[start])
                        lane_mass_moments(
                            g0, start, end, False, scalar(0.0), x, v, vertex_rest, vertex_mass, group_members,
                            zero, lane_sums_out,
                        )  # fmt: skip
                        m, md, mv, mdv, mdd = read_mass_moments(lane_sums_out, g0)
                    else:
                        r, m, md, mv, mdv, mdd = object_moments(start, end, vertex_mass, x, v)
                    c_rigid, V_rigid, W_rigid = rigid_motion(r, m, md, mv, mdv, mdd)
                count = end - start
                if wp.static(lanes):
                    count = lane_move_summed(
                        start, end, keep, ah, hg, h, org[2], ground_height, scalar(BOUNCE_MARGIN), x, v,
                        vertex_goal_sum, vertex_inv_group_count, near_list,
                    )  # fmt: skip
                for k in range(start, start + count):
                    i = k
                    if wp.static(lanes):
                        i = near_list[k]
                    d = vertex_goal_sum[i] * scalar(vertex_inv_group_count[i])
                    vertex_goal_sum[i] = vec3(scalar(0.0))
                    xn = move_vertex(
                        i, d, ah, keep, h, hg, c_rigid, V_rigid, W_rigid, bounce_speed, vertex_pinned,
                        ground_height, ground_restitution, ground_friction, colliders, org, x_old, v_extra, x,
                        v, static_held, diag_goal,
                    )  # fmt: skip
                    if wp.static(f.collisions):
                        new_m, new_md, lo, hi = add_to_bounds(
                            scalar(vertex_mass[i]), xn, r0, new_m, new_md, lo, hi
                        )
        shift = vec3(scalar(0.0))
        if wp.static(local and not f.project):
            shift = rebase(o, vec3(x[start]), scalar(group_quad_inv_size[g0]), origin_out)
            if wp.length_sq(shift) > scalar(0.0):
                for i in range(start, end):
                    x[i] = st.vec3(vec3(x[i]) - shift)
        if wp.static(f.collisions):
            write_contact_frame(
                o, r0, shift, org, new_m, new_md, lo, hi, frame, object_lower_out, object_upper_out,
                object_center_out, object_frame_out,
            )  # fmt: skip

    return shape_match_step


def shape_match(
    m: "Model", state: "State", contacts: "Contacts", data: "StepData", shard: "Shard", *, record=False
):
    """Matches the shard's objects and moves their vertices: one Müller substep, or one projection.

    Returns the recorded launch where ``record`` (``wp.launch(record_cmd=True)``), else launches.
    """
    d, c, diag = data, contacts, data.diagnostics
    return wp.launch(
        step_kernel(m.scalar, d.step_features),
        dim=shard.count,
        inputs=[
            m.object_vertex_start, m.object_group_start, m.object_model, m.object_fit, m.object_beta,
            m.object_plastic, m.group_member_start, m.group_members, m.group_rest_center, m.group_aqq_inv,
            m.group_aqq_inv_sqrt, m.group_aqq_inv_quad, m.group_quad_inv_size, m.group_quad_mean,
            m.group_pin_weight,
            m.vertex_rest, m.vertex_mass, m.vertex_pinned, m.vertex_inv_group_count, m.colliders,
            shard.first, d.h, d.gravity, *d.ground, d.bounce_speed, d.plastic_h, d.object_alpha,
            d.object_keep, d.vertex_group_mask, d.x_old, d.v_extra,
            state.asleep,
        ],
        outputs=[
            state.x, state.v, state.group_rotation, state.group_plastic, state.origin,
            d.vertex_goal_sum, d.static_held, d.lane_sums, d.near_list,
            c.object_lower, c.object_upper, c.object_center, c.object_frame,
            diag.centroid, diag.apq, diag.rotation, diag.transform, diag.goal,
        ],
        device=m.device,
        record_cmd=record,
    )  # fmt: skip

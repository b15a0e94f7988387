"""The fused shape-matching substep: one thread per object.

One launch advances every object of a batch (or of a shard of it) by one
substep of length h (Müller et al. 2005, eq. 9-10, with damping). Each
object is matched as one or more *groups* (an object without clusters is
one group; clusters are overlapping groups, §4.4):

1. per group, one pass over its vertices sums the mass-weighted offsets
   from a reference vertex r: the centroid c and A_pq (and the quadratic
   Ã_pq) come out of that single pass;
2. per group, the polar rotation R of A_pq and the goal map T (rigid: R;
   linear: β A* + (1-β) R, A* the volume-preserving fit nearest A_pq A_qq⁻¹
   (``kernels/volume.py``); quadratic: β Ã + (1-β) [R 0 0], its linear
   block constrained the same way), and the
   plastic update of the group's rest shape (§4.5) where a scene uses it;
3. per vertex: the goal g (T q + c, or the mean over the vertex's groups),
   ``v <- keep v + alpha (g - x)/h + h gravity``, ``x <- x + h v``, then
   the ground response and pinned vertices.

Every group is matched against the positions at the start of the substep
(all goals of a clustered object are computed before any of its vertices
moves). An object's vertices stay in cache between the passes, which is
why the stages are fused. Features a scene does not use (linear or
quadratic objects, clusters, plasticity, ground, pins, diagnostics) are
compiled out with ``wp.static``: :func:`step_kernel` builds and caches one
kernel per feature set.

Quadratic coordinates are q~ = [x, y, z, s x², s y², s z², s xy, s yz, s zx]
with s = 1/L, L the group's rest size, so that every entry is in metres.
Goals are centred, g = c + T (q~ - mean q~) with Ã_qq the centred moment
Σ m (q~ - mean)(q~ - mean)ᵀ: then Σ m (g - x) = 0 for every model, and the
quadratic goals add no momentum (uncentred q~, whose squares have a
positive mean, would move the goals' centroid away from c).
"""

import functools
from dataclasses import dataclass

import warp as wp

from .contact import NO_BOUNCE, collider_struct, static_response_func
from .polar import polar_rotation_func
from .rigid import rigid_funcs
from .types import MODEL_LINEAR, MODEL_QUADRATIC, MODEL_RIGID, types_for
from .volume import nearest_volume_preserving_func

# float32 storage keeps positions relative to a per-object float64 origin
# (``State.origin``); the origin moves to the object's first vertex when that
# vertex is farther from it than this many RMS radii of the object's first
# group, so the stored offsets stay of the object's size.
REBASE_DISTANCE = 4.0
# A plastic rest-shape update whose determinant falls below this is dropped
# (the update S_p <- (I + h c (S - I)) S_p is then close to singular).
PLASTIC_DET_MIN = 1.0e-2


@dataclass(frozen=True)
class StepFeatures:
    """What a step kernel variant is compiled with.

    Attributes:
        linear: the batch has linear objects.
        quadratic: the batch has quadratic objects.
        ground: the scene has a ground plane.
        colliders: the scene has static colliders (planes, spheres, boxes, meshes).
        collisions: objects collide with each other: the kernel also writes each
            object's bounds, centroid and rotation after the update, for the
            contact stage (``kernels/collide.py``).
        pins: the batch has pinned vertices.
        polar: polar decomposition method (see :mod:`polar`).
        polar_iterations: iterations of the ``"iterative"`` method.
        clusters: some object is matched as several overlapping groups.
        plasticity: some object is plastic.
        accumulate64: with float32 storage, compute the sums, goal maps and
            vertex updates in float64 and round once on store. A resting
            float32 object otherwise drifts: its rounding is the same every
            substep, a steady push that nothing pulls back.
        sleep: objects may sleep (``kernels/sleep.py``): a sleeping object's
            substep is skipped.
        diagnostics: write per-group centroid, A_pq, rotation, goal map and
            per-vertex goals (for tests and tools; off in production).
        project: the kernel is a projection of a collision substep
            (``kernels/project.py``): with ``predicting``, each object's vertices
            are first predicted (x_old = x, v = keep v + h g, x += h v, the
            ground and colliders with their bounce, what of a bounce's v the
            motion does not explain kept in v_extra; the origin moves here, once per
            substep); then x += alpha (g(x) - x), v = (x - x_old)/h +
            v_extra, the ground and colliders without bounce (each static
            response holding what the substep's earlier ones held,
            ``static_held``, see ``kernels/project.py``).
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
    sleep: bool = False
    accumulate64: bool = True
    diagnostics: bool = False
    project: bool = False


@functools.cache
def quadratic_funcs(scalar):
    """Warp functions on the quadratic coordinates of one precision.

    Returns (squares, cross_terms, join39, block39, quad_lift):
    ``squares(q, s)`` = s (x², y², z²); ``cross_terms(q, s)`` = s (xy, yz, zx);
    ``join39(a, b, c)`` the 3x9 matrix [a b c]; ``block39(m, k)`` its k-th 3x3
    block; ``quad_lift(S)`` the 9x9 matrix K with q~(S q) = K q~(q).
    """
    t = types_for(scalar)
    vec3, mat33, mat39, mat99 = t.vec3, t.mat33, t.mat39, t.mat99

    @wp.func
    def squares(q: vec3, s: scalar) -> vec3:
        return vec3(s * q[0] * q[0], s * q[1] * q[1], s * q[2] * q[2])

    @wp.func
    def cross_terms(q: vec3, s: scalar) -> vec3:
        return vec3(s * q[0] * q[1], s * q[1] * q[2], s * q[2] * q[0])

    @wp.func
    def join39(a: mat33, b: mat33, c: mat33) -> mat39:
        m = mat39(scalar(0.0))
        for i in range(3):
            for j in range(3):
                m[i, j] = a[i, j]
                m[i, j + 3] = b[i, j]
                m[i, j + 6] = c[i, j]
        return m

    @wp.func
    def block39(m: mat39, k: int) -> mat33:
        a = mat33(scalar(0.0))
        for i in range(3):
            for j in range(3):
                a[i, j] = m[i, 3 * k + j]
        return a

    @wp.func
    def quad_lift(S: mat33) -> mat99:
        # Row u of q~(S q) as a combination of q~(q): for a product of
        # coordinates a, b of S q, (S_a · q)(S_b · q) = Σ_jk S_aj S_bk q_j q_k.
        K = mat99(scalar(0.0))
        for a in range(3):
            for j in range(3):
                K[a, j] = S[a, j]
        for u in range(6):
            a = u % 3  # squares: (0,0) (1,1) (2,2); cross: (0,1) (1,2) (2,0)
            b = a
            if u >= 3:
                b = (a + 1) % 3
            for j in range(3):
                K[3 + u, 3 + j] = S[a, j] * S[b, j]
                k = (j + 1) % 3
                K[3 + u, 6 + j] = S[a, j] * S[b, k] + S[a, k] * S[b, j]
        return K

    return squares, cross_terms, join39, block39, quad_lift


def compute_scalar(storage, features: StepFeatures):
    """Scalar type of a step kernel's arithmetic (and of its scalar parameters)."""
    return wp.float64 if features.accumulate64 else storage


@functools.cache
def step_kernel(scalar, features: StepFeatures):
    """Returns the fused substep kernel for one precision and feature set.

    Launch it with ``dim`` = number of objects of the shard and
    ``object_offset`` = its first object; it updates the state in place
    (each thread owns its object's vertices and groups). With float32
    storage, positions are relative to the object's ``origin`` (float64),
    which the kernel moves along with the object (:data:`REBASE_DISTANCE`);
    contacts, bounds and diagnostics are in world coordinates.
    """
    f = features
    # Arrays are stored in `storage` precision (st), arithmetic is in
    # `scalar` precision (t): float64 when accumulating float32 in float64.
    storage = scalar
    scalar = compute_scalar(storage, features)
    local = storage == wp.float32
    st = types_for(storage)
    t = types_for(scalar)
    vec2, vec3, vec9, mat33, mat39, mat99, quat = t.vec2, t.vec3, t.vec9, t.mat33, t.mat39, t.mat99, t.quat
    polar = polar_rotation_func(scalar, f.polar, f.polar_iterations)
    static_response, store = static_response_func(scalar, storage, local, f.ground, f.colliders)
    # Müller's substep bounces off the ground and colliders (a collision substep bounces in its prediction).
    bounces = (not f.project) and (f.ground or f.colliders)
    add_moments, centre_motion, inertia_inv = rigid_funcs(scalar)
    nearest_volume_preserving = nearest_volume_preserving_func(scalar)
    squares, cross_terms, join39, block39, quad_lift = quadratic_funcs(scalar)

    Colliders = collider_struct(storage)

    @wp.func
    def accumulate(
        m: scalar,
        d: vec3,
        q: vec3,
        s: scalar,
        is_quad: bool,
        sum_m: scalar,
        sum_mq: vec3,
        sum_md: vec3,
        apq: mat33,
        apq_sq: mat33,
        apq_x: mat33,
    ):
        # Σ m and Σ m q are summed here, in the kernel's own rounding, rather
        # than taken from the host: float32 rounding of the masses and rest
        # offsets would otherwise bias the centroid the same way every step
        # and make a resting object drift.
        md = m * d
        sum_m += m
        sum_mq += m * q
        sum_md += md
        apq += wp.outer(md, q)
        if wp.static(f.quadratic):
            if is_quad:
                # The quadratic sums as three 3x3 blocks: Warp's built-in
                # mat33 code is much faster than generic 3x9 matrices.
                apq_sq += wp.outer(md, squares(q, s))
                apq_x += wp.outer(md, cross_terms(q, s))
        return sum_m, sum_mq, sum_md, apq, apq_sq, apq_x

    @wp.func
    def goal_offset(q: vec3, s: scalar, is_quad: bool, TL: mat33, TS: mat33, TX: mat33) -> vec3:
        # T q~ without the mean of q~, which the centroid term holds.
        gq = TL * q
        if wp.static(f.quadratic):
            if is_quad:
                gq += TS * squares(q, s) + TX * cross_terms(q, s)
        return gq

    @wp.func
    def match_group(
        g: int,
        model: int,
        is_quad: bool,
        beta: scalar,
        h: scalar,
        plastic: vec3,
        sum_m: scalar,
        sum_mq: vec3,
        sum_md: vec3,
        apq: mat33,
        apq_sq: mat33,
        apq_x: mat33,
        Sp: mat33,
        group_aqq_inv: wp.array(dtype=st.mat33),
        group_aqq_inv_sqrt: wp.array(dtype=st.mat33),
        group_aqq_inv_quad: wp.array(dtype=st.mat99),
        group_quad_mean: wp.array(dtype=st.vec9),
        group_rotation: wp.array(dtype=st.quat),
        group_plastic: wp.array(dtype=st.mat33),
        diag_apq: wp.array(dtype=st.mat39),
        diag_rotation: wp.array(dtype=st.mat33),
        diag_transform: wp.array(dtype=st.mat39),
    ):
        # The goal map of group g from its sums (taken with the plastic rest
        # offsets): returns the centroid relative to the reference vertex,
        # T mean(q~), and the blocks TL, TS, TX of T.
        shift = sum_md / sum_m
        q_mean = sum_mq / sum_m
        sq_mean = vec3(scalar(0.0))
        cr_mean = vec3(scalar(0.0))
        # A_pq = Σ m (x - c)(q - mean q)ᵀ from the sums relative to r.
        apq = apq - wp.outer(sum_md, q_mean)
        apq_quad = mat39(scalar(0.0))
        if wp.static(f.quadratic):
            if is_quad:
                mean = vec9(group_quad_mean[g])
                if wp.static(f.plasticity):
                    mean = quad_lift(Sp) * mean
                sq_mean = vec3(mean[3], mean[4], mean[5])
                cr_mean = vec3(mean[6], mean[7], mean[8])
                apq_sq = apq_sq - wp.outer(sum_md, sq_mean)
                apq_x = apq_x - wp.outer(sum_md, cr_mean)
                apq_quad = join39(apq, apq_sq, apq_x)

        R, q_rot = polar(apq, quat(group_rotation[g]))
        group_rotation[g] = st.quat(q_rot)

        # The plastic rest shape S_p q has A_qq = S_p A_qq0 S_pᵀ, so
        # A_qq⁻¹ = S_p⁻ᵀ A_qq0⁻¹ S_p⁻¹ and A_qq^(-1/2) -> A_qq0^(-1/2) S_p⁻¹.
        aqq_inv = mat33(scalar(0.0))
        Sp_inv = mat33(scalar(0.0))
        if wp.static(f.plasticity):
            Sp_inv = wp.inverse(Sp)
            aqq_inv = wp.transpose(Sp_inv) * mat33(group_aqq_inv[g]) * Sp_inv

        TL = R
        TS = mat33(scalar(0.0))
        TX = mat33(scalar(0.0))
        if wp.static(f.linear or f.quadratic):
            if model != MODEL_RIGID:
                G = mat33(group_aqq_inv_sqrt[g])
                if wp.static(f.plasticity):
                    G = G * Sp_inv
                # The volume-preserving fit nearest the least-squares one A0
                # (kernels/volume.py); R where the rest shape has no volume.
                A, A0, ok = nearest_volume_preserving(apq, G, R)
                if wp.static(f.linear):
                    if model == MODEL_LINEAR:
                        TL = beta * A + (scalar(1.0) - beta) * R
                if wp.static(f.quadratic):
                    if is_quad and ok:
                        aqq_inv_quad = mat99(group_aqq_inv_quad[g])
                        if wp.static(f.plasticity):
                            K_inv = quad_lift(Sp_inv)
                            aqq_inv_quad = wp.transpose(K_inv) * aqq_inv_quad * K_inv
                        A_quad = apq_quad * aqq_inv_quad
                        # In the builder's coordinates, where the quadratic
                        # terms are orthogonal to the linear ones, the linear
                        # block's pure part is A0 = A_pq A_qq⁻¹: constrain it
                        # to det 1 and carry the change over to the block.
                        TL = beta * (block39(A_quad, 0) + (A - A0)) + (scalar(1.0) - beta) * R
                        TS = beta * block39(A_quad, 1)
                        TX = beta * block39(A_quad, 2)

        if wp.static(f.plasticity):
            # Müller 2005 §4.5 with A = R S of the (unnormalised) linear fit;
            # creep [1/s] times h keeps the flow rate time-step independent.
            yield_ = plastic[0]
            creep = plastic[1]
            max_ = plastic[2]
            if creep > scalar(0.0):
                I = wp.identity(3, dtype=scalar)
                S = wp.transpose(R) * (apq * aqq_inv)
                S = scalar(0.5) * (S + wp.transpose(S))
                if wp.ddot(S - I, S - I) > yield_ * yield_:
                    Sp_new = (I + (h * creep) * (S - I)) * Sp
                    dev = wp.sqrt(wp.ddot(Sp_new - I, Sp_new - I))
                    if dev > max_:
                        Sp_new = I + (max_ / dev) * (Sp_new - I)
                    det_p = wp.determinant(Sp_new)
                    if det_p > scalar(PLASTIC_DET_MIN):
                        group_plastic[g] = st.mat33(Sp_new * (scalar(1.0) / wp.cbrt(det_p)))

        if wp.static(f.diagnostics):
            diag_rotation[g] = st.mat33(R)
            if is_quad:
                diag_apq[g] = st.mat39(apq_quad)
            else:
                diag_apq[g] = st.mat39(join39(apq, mat33(scalar(0.0)), mat33(scalar(0.0))))
            diag_transform[g] = st.mat39(join39(TL, TS, TX))
        # Centred goals g = c + T (q~ - mean q~): Σ m (g - x) = 0, so the
        # goals add no momentum. t0 = T mean(q~) comes off the centroid.
        t0 = TL * q_mean + TS * sq_mean + TX * cr_mean
        return shift, t0, R, TL, TS, TX

    @wp.func
    def rebase(o: int, first: vec3, inv_size: scalar, origin: wp.array(dtype=wp.vec3d)):
        # Keeps object o's origin near it (float32 storage): moves it to the
        # first vertex once that is more than REBASE_DISTANCE radii away.
        # Returns the move, which the caller takes off the object's positions.
        shift = vec3(scalar(0.0))
        size = scalar(1.0) / inv_size
        if wp.length(first) > scalar(REBASE_DISTANCE) * size:
            shift = first
            origin[o] = origin[o] + wp.vec3d(shift)
        return shift

    @wp.func
    def advance(
        xi: vec3,
        vi: vec3,
        h: scalar,
        org: vec3,
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        colliders: Colliders,
        bounce_speed: scalar,
    ):
        # x + h v, then the ground and static colliders (with their bounce), the
        # first static response of a substep; also returns what it held
        # (kernels/contact.py).
        xn = xi + h * vi
        held = vec2(scalar(0.0))
        bounced = False
        if wp.static(f.ground or f.colliders):
            xn, vi, held, bounced = static_response(
                xn, vi, org, ground_height, ground_restitution, ground_friction, colliders, bounce_speed, h,
                held,
            )  # fmt: skip
        return xn, vi, held, bounced

    @wp.func
    def integrate(
        i: int,
        d: vec3,
        ah: scalar,
        keep: scalar,
        h: scalar,
        hg: vec3,
        vertex_pinned: wp.array(dtype=wp.uint8),
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        bounce_speed: scalar,
        colliders: Colliders,
        org: vec3,
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        x_old: wp.array(dtype=st.vec3),
        v_extra: wp.array(dtype=vec3),
        static_held: wp.array(dtype=vec2),
        diag_goal: wp.array(dtype=st.vec3),
    ):
        # Moves vertex i towards its goal x[i] + d (org: the object's origin).
        xi = vec3(x[i])
        if wp.static(f.diagnostics):
            diag_goal[i] = st.vec3((xi + d) + org)
        if wp.static(f.pins):
            if vertex_pinned[i] != wp.uint8(0):
                v[i] = st.vec3(storage(0.0))
                return xi
        if wp.static(f.project):
            # A projection: x += alpha (g - x); the velocity is the substep's motion.
            xn = xi + h * (ah * d)
            vi = (xn - vec3(x_old[i])) / h + v_extra[i]
            if wp.static(f.ground or f.colliders):
                # The substep's static contacts so far hold it (kernels/contact.py).
                xn, vi, held, _bounced = static_response(
                    xn, vi, org, ground_height, ground_restitution, ground_friction, colliders,
                    scalar(NO_BOUNCE), h, static_held[i],
                )  # fmt: skip
                static_held[i] = held
        else:
            xn, vi, _held, _bounced = advance(
                xi, keep * vec3(v[i]) + ah * d + hg, h, org, ground_height, ground_restitution,
                ground_friction, colliders, bounce_speed,
            )  # fmt: skip
        store(x, i, xn, org, ground_height)
        v[i] = st.vec3(vi)
        return xn

    @wp.func
    def rigid_velocity(r: vec3, m: scalar, md: vec3, mv: vec3, mdv: vec3, mdd: mat33):
        # The object's rigid motion at the start of the substep from its moments about
        # vertex r (kernels/rigid.py): centre of mass c, its velocity V and the angular
        # velocity W = I⁻¹ L about it.
        e, V, L = centre_motion(m, md, mv, mdv)
        return r + e, V, inertia_inv(m, e, mdd) * L

    @wp.func
    def vertex_bounce_speed(xi: vec3, c: vec3, V: vec3, W: vec3, keep: scalar, bounce_speed: scalar):
        # Müller's substep: a vertex bounces off the ground or a collider only where its
        # object's rigid motion there, keep (V + W x r), is faster than the bounce speed.
        # Slower, its motion into the surface is the object's wobble, not an impact, and
        # bounced it fed itself: the resting sphere of scenes/three_shapes.toml
        # (restitution 0.4) kept vertices at 0.38 m/s at 20 s, and a slowly rolling one
        # chattered as much. Returns the bounce speed for the vertex (kernels/contact.py).
        out = bounce_speed
        if wp.length(keep * (V + wp.cross(W, xi - c))) <= bounce_speed:
            out = scalar(NO_BOUNCE)
        return out

    @wp.kernel(enable_backward=False, module="unique")
    def shape_match_step(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        object_group_start: wp.array(dtype=wp.int32),
        object_model: wp.array(dtype=wp.int32),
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
        vertex_rest: wp.array(dtype=st.vec3),
        vertex_mass: wp.array(dtype=st.scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
        vertex_inv_group_count: wp.array(dtype=st.scalar),
        gravity: vec3,
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        colliders: Colliders,
        # Step:
        object_offset: int,
        h: scalar,
        object_alpha: wp.array(dtype=st.scalar),
        object_keep: wp.array(dtype=st.scalar),
        bounce_speed: scalar,
        plastic_h: scalar,
        predicting: int,
        # State in/out:
        x: wp.array(dtype=st.vec3),
        v: wp.array(dtype=st.vec3),
        group_rotation: wp.array(dtype=st.quat),
        group_plastic: wp.array(dtype=st.mat33),
        origin: wp.array(dtype=wp.vec3d),
        asleep: wp.array(dtype=wp.int32),
        # Scratch:
        vertex_goal_sum: wp.array(dtype=vec3),
        # A collision substep's (``project``): the positions at its start, the velocity not from motion:
        x_old: wp.array(dtype=st.vec3),
        v_extra: wp.array(dtype=vec3),
        # ... and what its static contacts have held so far (kernels/contact.py):
        static_held: wp.array(dtype=vec2),
        # Out, for the contact stage (collisions only):
        object_lower: wp.array(dtype=wp.vec3f),
        object_upper: wp.array(dtype=wp.vec3f),
        object_center: wp.array(dtype=st.vec3),
        object_frame: wp.array(dtype=st.mat33),
        # Diagnostics out:
        diag_centroid: wp.array(dtype=st.vec3),
        diag_apq: wp.array(dtype=st.mat39),
        diag_rotation: wp.array(dtype=st.mat33),
        diag_transform: wp.array(dtype=st.mat39),
        diag_goal: wp.array(dtype=st.vec3),
    ):
        o = wp.tid() + object_offset
        if wp.static(f.sleep):
            if asleep[o] != 0:
                return  # nothing moves it; its bounds and frame stay those of its last substep
        start = object_vertex_start[o]
        end = object_vertex_start[o + 1]
        g0 = object_group_start[o]
        g1 = object_group_start[o + 1]
        model = object_model[o]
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
        Sp = wp.identity(3, dtype=scalar)
        org = vec3(scalar(0.0))
        if wp.static(local):
            org = vec3(origin[o])

        if wp.static(f.project):
            if predicting != 0:
                # The prediction of a collision substep (see StepFeatures.project).
                moved = vec3(scalar(0.0))
                if wp.static(local):
                    moved = rebase(o, vec3(x[start]), scalar(group_quad_inv_size[g0]), origin)
                    org = vec3(origin[o])
                for i in range(start, end):
                    xi = vec3(x[i]) - moved
                    if wp.static(local):
                        # Stored, so that x - x_old is exact for a vertex that does not move.
                        x[i] = st.vec3(xi)
                        xi = vec3(x[i])
                    x_old[i] = st.vec3(xi)
                    if wp.static(f.pins):
                        if vertex_pinned[i] != wp.uint8(0):
                            v[i] = st.vec3(storage(0.0))
                            v_extra[i] = vec3(scalar(0.0))
                            if wp.static(f.ground or f.colliders):
                                static_held[i] = vec2(scalar(0.0))
                            continue
                    xn, vi, held, bounced = advance(
                        xi, keep * vec3(v[i]) + hg, h, org, ground_height, ground_restitution,
                        ground_friction, colliders, bounce_speed,
                    )  # fmt: skip
                    if wp.static(f.ground or f.colliders):
                        static_held[i] = held
                    store(x, i, xn, org, ground_height)
                    # A bounce is kept as v_extra (the motion does not show it); a
                    # contact that only stopped the vertex adds nothing: the
                    # substep's velocity is its motion. Kept, a stop's v_extra
                    # (the approach it cancels) outlived the contact: a vertex the
                    # fit lifted back off the ground left with it, 0.08 m/s up.
                    v_extra[i] = vec3(scalar(0.0))
                    if bounced:
                        v_extra[i] = vi - (vec3(x[i]) - xi) / h
                    v[i] = st.vec3(vi)

        # Bounds and centroid of the updated positions (relative to the first
        # vertex), and the linear goal map (a rotation for clustered objects),
        # for the contact stage: it maps the rest shape onto the current one.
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
            # One group over the object's contiguous vertices. Sums are taken
            # relative to the first vertex, so float32 keeps its digits far
            # from the origin.
            g = g0
            if wp.static(f.plasticity):
                Sp = mat33(group_plastic[g])
            s = scalar(group_quad_inv_size[g])
            r = vec3(x[start])
            sum_m = scalar(0.0)
            sum_mq = vec3(scalar(0.0))
            sum_md = vec3(scalar(0.0))
            apq = mat33(scalar(0.0))
            apq_sq = mat33(scalar(0.0))
            apq_x = mat33(scalar(0.0))
            # The rest of the rigid motion's moments for the bounce (rigid_velocity).
            b_mv = vec3(scalar(0.0))
            b_mdv = vec3(scalar(0.0))
            b_mdd = mat33(scalar(0.0))
            for i in range(start, end):
                q = vec3(vertex_rest[i])
                if wp.static(f.plasticity):
                    q = Sp * q
                mi = scalar(vertex_mass[i])
                di = vec3(x[i]) - r
                if wp.static(bounces):
                    b_mv, b_mdv, b_mdd = add_moments(mi, di, vec3(v[i]), b_mv, b_mdv, b_mdd)
                sum_m, sum_mq, sum_md, apq, apq_sq, apq_x = accumulate(
                    mi,
                    di,
                    q,
                    s,
                    is_quad,
                    sum_m,
                    sum_mq,
                    sum_md,
                    apq,
                    apq_sq,
                    apq_x,
                )
            shift, t0, R, TL, TS, TX = match_group(
                g, model, is_quad, beta, plastic_h, plastic, sum_m, sum_mq, sum_md, apq, apq_sq, apq_x, Sp,
                group_aqq_inv, group_aqq_inv_sqrt, group_aqq_inv_quad, group_quad_mean, group_rotation,
                group_plastic, diag_apq, diag_rotation, diag_transform,
            )  # fmt: skip
            c = r + shift
            if wp.static(f.diagnostics):
                diag_centroid[g] = st.vec3(c + org)
            c = c - t0
            frame = TL
            c_o = vec3(scalar(0.0))
            V_o = vec3(scalar(0.0))
            W_o = vec3(scalar(0.0))
            if wp.static(bounces):
                c_o, V_o, W_o = rigid_velocity(r, sum_m, sum_md, b_mv, b_mdv, b_mdd)
            for i in range(start, end):
                bounce_o = bounce_speed
                if wp.static(bounces):
                    bounce_o = vertex_bounce_speed(vec3(x[i]), c_o, V_o, W_o, keep, bounce_speed)
                q = vec3(vertex_rest[i])
                if wp.static(f.plasticity):
                    q = Sp * q
                # (c - x) + T q rather than (T q + c) - x: c and x are both
                # far from the origin, their difference is exact, T q small.
                d = (c - vec3(x[i])) + goal_offset(q, s, is_quad, TL, TS, TX)
                xn = integrate(
                    i, d, ah, keep, h, hg, vertex_pinned, ground_height, ground_restitution,
                    ground_friction, bounce_o, colliders, org, x, v, x_old, v_extra, static_held,
                    diag_goal,
                )  # fmt: skip
                if wp.static(f.collisions):
                    new_m += scalar(vertex_mass[i])
                    new_md += scalar(vertex_mass[i]) * (xn - r0)
                    lo = wp.min(lo, xn)
                    hi = wp.max(hi, xn)
        if wp.static(f.clusters):
            if not single:
                # Every group matches the positions at the start of the
                # substep; each vertex collects its groups' goal offsets and
                # moves only once all are in.
                for g in range(g0, g1):
                    if wp.static(f.plasticity):
                        Sp = mat33(group_plastic[g])
                    s = scalar(group_quad_inv_size[g])
                    m0 = group_member_start[g]
                    m1 = group_member_start[g + 1]
                    qc = vec3(group_rest_center[g])
                    r = vec3(x[group_members[m0]])
                    sum_m = scalar(0.0)
                    sum_mq = vec3(scalar(0.0))
                    sum_md = vec3(scalar(0.0))
                    apq = mat33(scalar(0.0))
                    apq_sq = mat33(scalar(0.0))
                    apq_x = mat33(scalar(0.0))
                    for k in range(m0, m1):
                        i = group_members[k]
                        q = vec3(vertex_rest[i]) - qc
                        if wp.static(f.plasticity):
                            q = Sp * q
                        sum_m, sum_mq, sum_md, apq, apq_sq, apq_x = accumulate(
                            scalar(vertex_mass[i]),
                            vec3(x[i]) - r,
                            q,
                            s,
                            is_quad,
                            sum_m,
                            sum_mq,
                            sum_md,
                            apq,
                            apq_sq,
                            apq_x,
                        )
                    shift, t0, R, TL, TS, TX = match_group(
                        g, model, is_quad, beta, plastic_h, plastic, sum_m, sum_mq, sum_md, apq, apq_sq,
                        apq_x, Sp, group_aqq_inv, group_aqq_inv_sqrt, group_aqq_inv_quad, group_quad_mean,
                        group_rotation, group_plastic, diag_apq, diag_rotation, diag_transform,
                    )  # fmt: skip
                    if g == g0:
                        # A clustered object's contact frame: its first group's rotation.
                        frame = R
                    c = r + shift
                    if wp.static(f.diagnostics):
                        diag_centroid[g] = st.vec3(c + org)
                    c = c - t0
                    for k in range(m0, m1):
                        i = group_members[k]
                        q = vec3(vertex_rest[i]) - qc
                        if wp.static(f.plasticity):
                            q = Sp * q
                        vertex_goal_sum[i] += (c - vec3(x[i])) + goal_offset(q, s, is_quad, TL, TS, TX)
                c_c = vec3(scalar(0.0))
                V_c = vec3(scalar(0.0))
                W_c = vec3(scalar(0.0))
                if wp.static(bounces):
                    # The moments in a pass of their own (the groups' passes are per group).
                    r_c = vec3(x[start])
                    m_c = scalar(0.0)
                    md_c = vec3(scalar(0.0))
                    mv_c = vec3(scalar(0.0))
                    mdv_c = vec3(scalar(0.0))
                    mdd_c = mat33(scalar(0.0))
                    for i in range(start, end):
                        mi = scalar(vertex_mass[i])
                        di = vec3(x[i]) - r_c
                        m_c += mi
                        md_c += mi * di
                        mv_c, mdv_c, mdd_c = add_moments(mi, di, vec3(v[i]), mv_c, mdv_c, mdd_c)
                    c_c, V_c, W_c = rigid_velocity(r_c, m_c, md_c, mv_c, mdv_c, mdd_c)
                for i in range(start, end):
                    bounce_c = bounce_speed
                    if wp.static(bounces):
                        bounce_c = vertex_bounce_speed(vec3(x[i]), c_c, V_c, W_c, keep, bounce_speed)
                    # The mean of the groups' goals keeps the effective alpha
                    # <= 1 (a sum would not).
                    d = vertex_goal_sum[i] * scalar(vertex_inv_group_count[i])
                    vertex_goal_sum[i] = vec3(scalar(0.0))
                    xn = integrate(
                        i, d, ah, keep, h, hg, vertex_pinned, ground_height, ground_restitution,
                        ground_friction, bounce_c, colliders, org, x, v, x_old, v_extra, static_held,
                        diag_goal,
                    )  # fmt: skip
                    if wp.static(f.collisions):
                        new_m += scalar(vertex_mass[i])
                        new_md += scalar(vertex_mass[i]) * (xn - r0)
                        lo = wp.min(lo, xn)
                        hi = wp.max(hi, xn)
        shift = vec3(scalar(0.0))
        if wp.static(local and not f.project):
            shift = rebase(o, vec3(x[start]), scalar(group_quad_inv_size[g0]), origin)
            if wp.length_sq(shift) > scalar(0.0):
                for i in range(start, end):
                    x[i] = st.vec3(vec3(x[i]) - shift)
        if wp.static(f.collisions):
            # World bounds for the broad phase, rounded outwards to float32.
            lo_w = lo + org
            hi_w = hi + org
            pad_lo = vec3(wp.abs(lo_w[0]), wp.abs(lo_w[1]), wp.abs(lo_w[2])) * scalar(2.5e-7)
            pad_hi = vec3(wp.abs(hi_w[0]), wp.abs(hi_w[1]), wp.abs(hi_w[2])) * scalar(2.5e-7)
            object_lower[o] = wp.vec3f(lo_w - pad_lo)
            object_upper[o] = wp.vec3f(hi_w + pad_hi)
            object_center[o] = st.vec3((r0 + new_md / new_m) - shift)
            object_frame[o] = st.mat33(frame)

    return shape_match_step


# The on/off features of a step kernel variant.
FEATURE_FLAGS = ("linear", "quadratic", "ground", "colliders", "collisions", "pins", "clusters", "plasticity",
                 "sleep")  # fmt: skip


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
    a tenth of the cost of compiling all 2^9 x 3 variants.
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

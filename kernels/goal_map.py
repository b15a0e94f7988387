"""The goal map of one match group from its sums: Müller 2005 §4.1-4.3 and §4.5, as Warp functions.

From the mass-weighted sums of a group's vertices taken relative to a
reference vertex r (``kernels/shape_match.py``), :func:`goal_map_funcs`
builds ``fit_group``, which returns the group's centroid, its polar rotation
R and the goal map T:

- rigid: T = R;
- linear: T = β A* + (1 - β) R, A* the volume-preserving map nearest the
  least-squares fit A_pq A_qq⁻¹ in the rest-shape metric (``kernels/volume.py``);
- quadratic: T = β Ã + (1 - β) [R 0 0] with Ã = Ã_pq Ã_qq⁻¹ on the centred
  quadratic coordinates (``kernels/quadratic.py``), its linear block
  constrained to det 1 in the same way;
- plasticity (§4.5): the group's rest shape S_p q flows towards the fit's
  stretch where it exceeds the yield strain.

Goals are centred, g = c + T (q~ - mean q~), so Σ m (g - x) = 0 for every
model: the goals add no momentum. An object with ``fit = "mueller2005"``
takes the paper's equations as printed instead (compiled in only where a
scene has one): linear T = β A / cbrt(det A) + (1 - β) R, A = A_pq A_qq⁻¹
(R where det A <= :data:`MUELLER_DET_MIN`); quadratic Ã = Ã_pq Ã_qq⁻¹ on the
uncentred q~, its linear block divided by the cube root of its determinant
(else [R 0 0]), goals g = c + T q~.
"""

import functools

import warp as wp

from .polar import polar_rotation_func
from .quadratic import quadratic_funcs
from .types import FIT_MUELLER2005, MODEL_LINEAR, MODEL_RIGID, compute_scalar, types_for
from .volume import nearest_volume_preserving_func

# A plastic rest-shape update whose determinant falls below this is dropped
# (the update S_p <- (I + h c (S - I)) S_p is then close to singular).
PLASTIC_DET_MIN = 1.0e-2
# The mueller2005 fit normalises A by cbrt(det A) only above this determinant
# (below, inverted or nearly singular, the goal is the rotation): it bounds the
# normalisation's stretch at 1 / cbrt(1e-2) = 4.6.
MUELLER_DET_MIN = 1.0e-2


@functools.cache
def goal_map_funcs(storage, features):
    """Returns ``fit_group`` for one storage precision and ``StepFeatures``.

    ``fit_group(g, model, is_quad, beta, h, plastic, sum_m, sum_mq, sum_md, apq, apq_sq, apq_x, Sp,
    group arrays..., diagnostics arrays...) -> (shift, t0, R, TL, TS, TX)``: ``shift`` is the
    centroid's offset from the reference vertex [m], ``t0`` = T mean(q~) [m], and TL, TS, TX the
    linear, square and cross-term blocks of T. It also writes the group's rotation (the
    iterative polar decomposition's warm start), its plastic rest shape and, with
    ``features.diagnostics``, its A_pq, R and T.
    """
    f = features
    scalar = compute_scalar(storage, f.accumulate64)
    st = types_for(storage)
    t = types_for(scalar)
    vec3, vec9, mat33, mat39, mat99, quat = t.vec3, t.vec9, t.mat33, t.mat39, t.mat99, t.quat
    polar = polar_rotation_func(scalar, f.polar, f.polar_iterations)
    nearest_volume_preserving = nearest_volume_preserving_func(scalar)
    _squares, _cross_terms, join39, block39, quad_lift = quadratic_funcs(scalar)

    @wp.func
    def quad_mean(g: int, Sp: mat33, group_quad_mean: wp.array(dtype=st.vec9)) -> vec9:
        # mean q~ of the group's (plastic) rest shape.
        mean = vec9(group_quad_mean[g])
        if wp.static(f.plasticity):
            mean = quad_lift(Sp) * mean
        return mean

    @wp.func
    def centred(
        sum_m: scalar,
        sum_mq: vec3,
        sum_md: vec3,
        apq: mat33,
        apq_sq: mat33,
        apq_x: mat33,
        mean: vec9,
        is_quad: bool,
    ):
        # The sums about the centroid: the centroid's offset from r, mean q (and of the
        # squares and cross terms), A_pq = Σ m (x - c)(q - mean q)ᵀ and Ã_pq.
        shift = sum_md / sum_m
        q_mean = sum_mq / sum_m
        sq_mean = vec3(scalar(0.0))
        cr_mean = vec3(scalar(0.0))
        apq_c = apq - wp.outer(sum_md, q_mean)
        apq_quad = mat39(scalar(0.0))
        if wp.static(f.quadratic):
            if is_quad:
                sq_mean = vec3(mean[3], mean[4], mean[5])
                cr_mean = vec3(mean[6], mean[7], mean[8])
                apq_quad = join39(
                    apq_c, apq_sq - wp.outer(sum_md, sq_mean), apq_x - wp.outer(sum_md, cr_mean)
                )
        return shift, q_mean, sq_mean, cr_mean, apq_c, apq_quad

    @wp.func
    def deformable_map(
        g: int,
        model: int,
        is_quad: bool,
        beta: scalar,
        apq: mat33,
        apq_quad: mat39,
        R: mat33,
        Sp_inv: mat33,
        group_aqq_inv_sqrt: wp.array(dtype=st.mat33),
        group_aqq_inv_quad: wp.array(dtype=st.mat99),
    ):
        # The linear or quadratic goal map (blocks TL, TS, TX); R for rigid objects.
        TL = R
        TS = mat33(scalar(0.0))
        TX = mat33(scalar(0.0))
        if wp.static(f.linear or f.quadratic):
            if model != MODEL_RIGID:
                # The plastic rest shape S_p q has A_qq^(-1/2) -> A_qq0^(-1/2) S_p⁻¹.
                G = mat33(group_aqq_inv_sqrt[g])
                if wp.static(f.plasticity):
                    G = G * Sp_inv
                # The volume-preserving fit nearest the least-squares one A0; R where
                # the rest shape has no volume.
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
                        # In the builder's coordinates the quadratic terms are orthogonal
                        # to the linear ones, so the linear block's pure part is A0:
                        # constrain it to det 1 and carry the change over to the block.
                        TL = beta * (block39(A_quad, 0) + (A - A0)) + (scalar(1.0) - beta) * R
                        TS = beta * block39(A_quad, 1)
                        TX = beta * block39(A_quad, 2)
        return TL, TS, TX

    @wp.func
    def paper_map(
        g: int,
        model: int,
        is_quad: bool,
        beta: scalar,
        apq: mat33,
        apq_quad: mat39,
        R: mat33,
        aqq_inv: mat33,
        Sp_inv: mat33,
        group_aqq_inv_quad: wp.array(dtype=st.mat99),
    ):
        # Müller 2005's goal map as printed (the mueller2005 fit): A / cbrt(det A).
        TL = R
        TS = mat33(scalar(0.0))
        TX = mat33(scalar(0.0))
        if wp.static(f.linear):
            if model == MODEL_LINEAR:
                A = apq * aqq_inv
                det = wp.determinant(A)
                if det > scalar(MUELLER_DET_MIN):
                    A = A * (scalar(1.0) / wp.cbrt(det))
                else:
                    A = R
                TL = beta * A + (scalar(1.0) - beta) * R
        if wp.static(f.quadratic):
            if is_quad:
                aqq_inv_quad = mat99(group_aqq_inv_quad[g])
                if wp.static(f.plasticity):
                    K_inv = quad_lift(Sp_inv)
                    aqq_inv_quad = wp.transpose(K_inv) * aqq_inv_quad * K_inv
                A_quad = apq_quad * aqq_inv_quad
                L = block39(A_quad, 0)
                det = wp.determinant(L)
                if det > scalar(MUELLER_DET_MIN):
                    TL = beta * (L * (scalar(1.0) / wp.cbrt(det))) + (scalar(1.0) - beta) * R
                    TS = beta * block39(A_quad, 1)
                    TX = beta * block39(A_quad, 2)
        return TL, TS, TX

    @wp.func
    def plastic_flow(
        g: int,
        plastic: vec3,
        h: scalar,
        R: mat33,
        apq: mat33,
        aqq_inv: mat33,
        Sp: mat33,
        group_plastic: wp.array(dtype=st.mat33),
    ):
        # Müller 2005 §4.5 with A = R S the unnormalised linear fit. plastic = (yield
        # strain, creep [1/s], max strain); creep times h keeps the flow rate
        # time-step independent.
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

    @wp.func
    def fit_group(
        g: int,
        model: int,
        fit: int,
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
        mean = vec9(scalar(0.0))
        if wp.static(f.quadratic):
            if is_quad:
                mean = quad_mean(g, Sp, group_quad_mean)
        shift, q_mean, sq_mean, cr_mean, apq_c, apq_quad = centred(
            sum_m, sum_mq, sum_md, apq, apq_sq, apq_x, mean, is_quad
        )
        R, q_rot = polar(apq_c, quat(group_rotation[g]))
        group_rotation[g] = st.quat(q_rot)
        Sp_inv = mat33(scalar(0.0))
        if wp.static(f.plasticity):
            Sp_inv = wp.inverse(Sp)
        aqq_inv = mat33(scalar(0.0))
        if wp.static(f.plasticity):
            # The plastic rest shape has A_qq = S_p A_qq0 S_pᵀ, A_qq⁻¹ = S_p⁻ᵀ A_qq0⁻¹ S_p⁻¹.
            aqq_inv = wp.transpose(Sp_inv) * mat33(group_aqq_inv[g]) * Sp_inv
        elif wp.static(f.mueller2005):
            aqq_inv = mat33(group_aqq_inv[g])
        if wp.static(f.mueller2005):
            if fit == FIT_MUELLER2005:
                TL, TS, TX = paper_map(
                    g, model, is_quad, beta, apq_c, apq_quad, R, aqq_inv, Sp_inv, group_aqq_inv_quad
                )
            else:
                TL, TS, TX = deformable_map(
                    g,
                    model,
                    is_quad,
                    beta,
                    apq_c,
                    apq_quad,
                    R,
                    Sp_inv,
                    group_aqq_inv_sqrt,
                    group_aqq_inv_quad,
                )
        else:
            TL, TS, TX = deformable_map(
                g, model, is_quad, beta, apq_c, apq_quad, R, Sp_inv, group_aqq_inv_sqrt, group_aqq_inv_quad
            )
        if wp.static(f.plasticity):
            plastic_flow(g, plastic, h, R, apq_c, aqq_inv, Sp, group_plastic)
        if wp.static(f.diagnostics):
            diag_rotation[g] = st.mat33(R)
            if is_quad:
                diag_apq[g] = st.mat39(apq_quad)
            else:
                diag_apq[g] = st.mat39(join39(apq_c, mat33(scalar(0.0)), mat33(scalar(0.0))))
            diag_transform[g] = st.mat39(join39(TL, TS, TX))
        # t0 = T mean(q~) comes off the centroid (centred goals; the paper's
        # quadratic terms are uncentred).
        t0 = TL * q_mean + TS * sq_mean + TX * cr_mean
        if wp.static(f.mueller2005):
            if fit == FIT_MUELLER2005:
                t0 = TL * q_mean
        return shift, t0, R, TL, TS, TX

    return fit_group

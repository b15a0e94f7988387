"""The fused shape-matching substep: one thread per object.

One launch advances every object of a batch (or of a shard of it) by one
substep of length h (Müller et al. 2005, eq. 9-10, with damping):

1. one pass over the object's vertices sums the mass-weighted offsets from a
   reference vertex r = x[first]: the centroid c and A_pq (and the quadratic
   Ã_pq) come out of that single pass, because Σ m q = 0;
2. the polar rotation R of A_pq and the goal map T (rigid: R; linear:
   β A + (1-β) R; quadratic: β Ã + (1-β) [R 0 0]);
3. a second pass: goals g = T q + c, ``v <- keep v + alpha (g - x)/h + h gravity``,
   ``x <- x + h v``, then the ground response and pinned vertices.

The object's vertices stay in cache between the two passes, which is why
the stages are fused. Features a scene does not use (linear or quadratic
objects, ground, pins, diagnostics) are compiled out with ``wp.static``:
:func:`step_kernel` builds and caches one kernel per feature set.
"""

import functools
from dataclasses import dataclass

import warp as wp

from .polar import polar_rotation_func
from .types import MODEL_LINEAR, MODEL_QUADRATIC, types_for

# Below this determinant A = A_pq A_qq⁻¹ is too close to singular (or
# inverted) to be volume normalised by cbrt(det A): the goal falls back to
# the rotation. 1e-2 bounds the normalisation's stretch at 1/cbrt(1e-2) ≈ 4.6.
DET_EPS = 1.0e-2


@dataclass(frozen=True)
class StepFeatures:
    """What a step kernel variant is compiled with.

    Attributes:
        linear: the batch has linear objects.
        quadratic: the batch has quadratic objects.
        ground: the scene has a ground plane.
        pins: the batch has pinned vertices.
        polar: polar decomposition method (see :mod:`polar`).
        polar_iterations: iterations of the ``"iterative"`` method.
        diagnostics: write per-object centroid, rotation, goal map and
            per-vertex goals (for tests and tools; off in production).
    """

    linear: bool = True
    quadratic: bool = False
    ground: bool = False
    pins: bool = False
    polar: str = "svd64"
    polar_iterations: int = 4
    diagnostics: bool = False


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


@functools.cache
def step_kernel(scalar, features: StepFeatures):
    """Returns the fused substep kernel for one precision and feature set.

    Launch it with ``dim`` = number of objects of the shard and
    ``object_offset`` = its first object; it updates ``x``, ``v`` and
    ``object_rotation`` in place (each thread owns its object's vertices).
    """
    t = types_for(scalar)
    vec3, vec9, mat33, mat39, mat99, quat = t.vec3, t.vec9, t.mat33, t.mat39, t.mat99, t.quat
    f = features
    polar = polar_rotation_func(scalar, f.polar, f.polar_iterations)
    ground = ground_response_func(scalar)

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
    def integrate(
        i: int,
        gq: vec3,
        c: vec3,
        ah: scalar,
        keep: scalar,
        h: scalar,
        hg: vec3,
        vertex_pinned: wp.array(dtype=wp.uint8),
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        bounce_speed: scalar,
        x: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        diag_goal: wp.array(dtype=vec3),
    ):
        if wp.static(f.diagnostics):
            diag_goal[i] = gq + c
        if wp.static(f.pins):
            if vertex_pinned[i] != wp.uint8(0):
                v[i] = vec3(scalar(0.0))
                return
        xi = x[i]
        # (c - x) + T q rather than (T q + c) - x: c and x are both far from
        # the origin, their difference is exact, T q is small.
        vi = keep * v[i] + ah * ((c - xi) + gq) + hg
        xn = xi + h * vi
        if wp.static(f.ground):
            xn, vi = ground(xn, vi, ground_height, ground_restitution, ground_friction, bounce_speed)
        x[i] = xn
        v[i] = vi

    @wp.kernel(enable_backward=False, module="unique")
    def shape_match_step(
        # Model:
        object_vertex_start: wp.array(dtype=wp.int32),
        object_model: wp.array(dtype=wp.int32),
        object_mass: wp.array(dtype=scalar),
        object_beta: wp.array(dtype=scalar),
        object_aqq_inv: wp.array(dtype=mat33),
        object_aqq_inv_quad: wp.array(dtype=mat99),
        object_quad_inv_size: wp.array(dtype=scalar),
        object_mq_quad: wp.array(dtype=vec9),
        vertex_rest: wp.array(dtype=vec3),
        vertex_mass: wp.array(dtype=scalar),
        vertex_pinned: wp.array(dtype=wp.uint8),
        gravity: vec3,
        ground_height: scalar,
        ground_restitution: scalar,
        ground_friction: scalar,
        # Step:
        object_offset: int,
        h: scalar,
        object_alpha: wp.array(dtype=scalar),
        object_keep: wp.array(dtype=scalar),
        bounce_speed: scalar,
        # State in/out:
        x: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        object_rotation: wp.array(dtype=quat),
        # Diagnostics out:
        diag_centroid: wp.array(dtype=vec3),
        diag_apq: wp.array(dtype=mat39),
        diag_rotation: wp.array(dtype=mat33),
        diag_transform: wp.array(dtype=mat39),
        diag_goal: wp.array(dtype=vec3),
    ):
        o = wp.tid() + object_offset
        start = object_vertex_start[o]
        end = object_vertex_start[o + 1]
        model = object_model[o]
        is_quad = False
        if wp.static(f.quadratic):
            is_quad = model == MODEL_QUADRATIC

        # Pass 1: Σ m (x - r) and Σ m (x - r) qᵀ (or q~ᵀ) relative to the first
        # vertex, so float32 keeps its digits far from the origin.
        r = x[start]
        sum_md = vec3(scalar(0.0))
        apq = mat33(scalar(0.0))
        # The quadratic sums as three 3x3 blocks (q, q², cross terms): Warp's
        # built-in mat33 code is much faster than generic 3x9 matrices.
        apq_sq = mat33(scalar(0.0))
        apq_x = mat33(scalar(0.0))
        quad_s = scalar(0.0)
        if is_quad:
            quad_s = object_quad_inv_size[o]
            for i in range(start, end):
                md = vertex_mass[i] * (x[i] - r)
                q = vertex_rest[i]
                sum_md += md
                apq += wp.outer(md, q)
                apq_sq += wp.outer(md, squares(q, quad_s))
                apq_x += wp.outer(md, cross_terms(q, quad_s))
        else:
            for i in range(start, end):
                md = vertex_mass[i] * (x[i] - r)
                sum_md += md
                apq += wp.outer(md, vertex_rest[i])
        shift = sum_md / object_mass[o]
        c = r + shift
        apq_quad = mat39(scalar(0.0))
        if is_quad:
            # Σ m q~ has non-zero quadratic entries: remove the centroid term.
            apq_quad = join39(apq, apq_sq, apq_x) - wp.outer(shift, object_mq_quad[o])
            apq = block39(apq_quad, 0)

        # Goal map.
        R, q_rot = polar(apq, object_rotation[o])
        object_rotation[o] = q_rot
        T = R
        beta = object_beta[o]
        if wp.static(f.linear):
            if model == MODEL_LINEAR:
                A = apq * object_aqq_inv[o]
                det = wp.determinant(A)
                if det > scalar(DET_EPS):
                    A = A * (scalar(1.0) / wp.pow(det, scalar(1.0 / 3.0)))
                else:
                    A = R
                T = beta * A + (scalar(1.0) - beta) * R
        TL = T
        TS = mat33(scalar(0.0))
        TX = mat33(scalar(0.0))
        T_quad = mat39(scalar(0.0))
        if is_quad:
            A_quad = apq_quad * object_aqq_inv_quad[o]
            L = block39(A_quad, 0)
            AS = block39(A_quad, 1)
            AX = block39(A_quad, 2)
            det = wp.determinant(L)
            if det > scalar(DET_EPS):
                L = L * (scalar(1.0) / wp.pow(det, scalar(1.0 / 3.0)))
            else:
                L = R
                AS = mat33(scalar(0.0))
                AX = mat33(scalar(0.0))
            TL = beta * L + (scalar(1.0) - beta) * R
            TS = beta * AS
            TX = beta * AX
            if wp.static(f.diagnostics):
                T_quad = join39(TL, TS, TX)

        if wp.static(f.diagnostics):
            diag_centroid[o] = c
            diag_rotation[o] = R
            if is_quad:
                diag_apq[o] = apq_quad
                diag_transform[o] = T_quad
            else:
                zero = mat33(scalar(0.0))
                diag_apq[o] = join39(apq, zero, zero)
                diag_transform[o] = join39(T, zero, zero)

        # Pass 2: goals and integration.
        ah = object_alpha[o] / h
        keep = object_keep[o]
        hg = h * gravity
        if is_quad:
            for i in range(start, end):
                q = vertex_rest[i]
                gq = TL * q + TS * squares(q, quad_s) + TX * cross_terms(q, quad_s)
                integrate(
                    i, gq, c, ah, keep, h, hg, vertex_pinned,
                    ground_height, ground_restitution, ground_friction, bounce_speed, x, v, diag_goal,
                )  # fmt: skip
        else:
            for i in range(start, end):
                integrate(
                    i, T * vertex_rest[i], c, ah, keep, h, hg, vertex_pinned,
                    ground_height, ground_restitution, ground_friction, bounce_speed, x, v, diag_goal,
                )  # fmt: skip

    return shape_match_step


def all_step_features(diagnostics: bool = False) -> list[StepFeatures]:
    """Every production variant of the step kernel: each feature on and off, each polar method.

    The iterative method is listed with its default iteration count; other
    counts differ only in a loop bound.
    """
    out = []
    for linear in (False, True):
        for quadratic in (False, True):
            for ground in (False, True):
                for pins in (False, True):
                    for polar in ("svd", "svd64", "iterative"):
                        iters = StepFeatures.polar_iterations if polar == "iterative" else 0
                        out.append(StepFeatures(linear, quadratic, ground, pins, polar, iters, diagnostics))
    return out

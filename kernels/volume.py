"""The volume-preserving fit of the linear model, as a Warp function.

The goal map is the volume-preserving map nearest the least-squares one in
the rest shape's metric, A* = argmin over det A = 1 of
tr((A - A₀) A_qq (A - A₀)ᵀ), A₀ = A_pq A_qq⁻¹. Unlike the paper's
A₀ / cbrt(det A₀) it minimises the fit residual over {det A = 1}, so its goal
forces are the gradient of an energy and add none (``docs/algorithm.md``,
"The nearest volume-preserving fit", has the derivation).

With G = A_qq^(-1/2) per group (zero where the rest shape has no volume: the
rotation is used there), B₀ = A_pq Gᵀ = U diag(s) Vᵀ and A = U diag(s') Vᵀ G,
where s'ᵢ (s'ᵢ - sᵢ) = μ; τ = s'₃ is found by a safeguarded Newton iteration,
after a fixed-point fast path near a rotation. A plastic rest shape uses
G_p = G S_p⁻¹. Scaled so the target determinant is 1 at any size and mass.
"""

import functools

import warp as wp

from .types import types_for

# Newton tolerance on log det (computed in float64), and the iteration caps.
LOG_DET_TOL = 1.0e-13
NEWTON_ITERATIONS = 40
BRACKET_ITERATIONS = 60
GOLDEN_ITERATIONS = 40
# Fast path (no SVD) for fits with det in (FAST_DET_MIN, FAST_DET_MAX) of the
# rest volume: at most FAST_ITERATIONS fixed-point steps to FAST_TOL (relative).
FAST_DET_MIN = 0.25
FAST_DET_MAX = 1.9
FAST_ITERATIONS = 8
FAST_TOL = 1.0e-13


@functools.cache
def nearest_volume_preserving_func(scalar):
    """Returns ``nearest(apq: mat33, G: mat33, R: mat33) -> (A*, A0, ok)`` in precision ``scalar``.

    ``apq`` = A_pq (centred), ``G`` = A_qq^(-1/2) (or any G with GᵀG = A_qq⁻¹),
    ``R`` the rotation returned where the rest shape has no volume (det G <= 0:
    ``ok`` False). A0 = A_pq GᵀG is the unconstrained linear fit. The fit is
    computed in float64 for both precisions: Warp's float32 svd3 was off by
    2e-3 on a moderately anisotropic fit (measured against NumPy), and the
    cost is per group, not per vertex.
    """
    nearest64 = _nearest_func64()
    if scalar == wp.float64:
        return nearest64
    mat33 = types_for(scalar).mat33

    @wp.func
    def nearest(apq: mat33, G: mat33, R: mat33):
        A, A0, ok = nearest64(wp.mat33d(apq), wp.mat33d(G), wp.mat33d(R))
        return mat33(A), mat33(A0), ok

    return nearest


@functools.cache
def _nearest_func64():
    scalar = wp.float64
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33
    tol = scalar(LOG_DET_TOL)

    @wp.func
    def radius(si: scalar, mu: scalar) -> scalar:
        # sqrt(sᵢ² + 4 mu), floored at 0; the + root of t² - sᵢ t - mu is (sᵢ + radius) / 2.
        return wp.sqrt(wp.max(si * si + scalar(4.0) * mu, scalar(0.0)))

    @wp.func
    def values(tau: scalar, s1: scalar, s2: scalar, s3: scalar) -> vec3:
        # (s'₁, s'₂, s'₃) on the curve s'₃ = τ, mu = τ (τ - s₃).
        mu = tau * (tau - s3)
        return vec3(scalar(0.5) * (s1 + radius(s1, mu)), scalar(0.5) * (s2 + radius(s2, mu)), tau)

    @wp.func
    def log_det(tau: scalar, s1: scalar, s2: scalar, s3: scalar) -> scalar:
        # g(τ) = log s'₁ + log s'₂ + log s'₃, the log det of the candidate (target 0).
        sp = values(tau, s1, s2, s3)
        return wp.log(sp[0]) + wp.log(sp[1]) + wp.log(sp[2])

    @wp.func
    def slope(tau: scalar, s1: scalar, s2: scalar, s3: scalar, sp: vec3) -> scalar:
        # dg/dτ = 1/τ + (dmu/dτ) Σ d log s'ᵢ/dmu, with dmu/dτ = 2τ - s₃ and
        # d log s'ᵢ/dmu = 1 / (s'ᵢ rᵢ); |2τ - s₃| <= rᵢ, so the ratio is bounded.
        mu = tau * (tau - s3)
        w = scalar(2.0) * tau - s3
        r1 = radius(s1, mu)
        r2 = radius(s2, mu)
        d = scalar(1.0) / tau
        if r1 > scalar(0.0):
            d += (w / r1) / sp[0]
        if r2 > scalar(0.0):
            d += (w / r2) / sp[1]
        return d

    @wp.func
    def solve(lo: scalar, hi: scalar, tau: scalar, s1: scalar, s2: scalar, s3: scalar):
        # The root of g in (lo, hi), g(lo) < 0 < g(hi), from tau: safeguarded Newton.
        for _ in range(NEWTON_ITERATIONS):
            sp = values(tau, s1, s2, s3)
            gv = wp.log(sp[0]) + wp.log(sp[1]) + wp.log(sp[2])
            if wp.abs(gv) < tol:
                break
            if gv > scalar(0.0):
                hi = tau
            else:
                lo = tau
            step = tau - gv / slope(tau, s1, s2, s3, sp)
            if not (step > lo and step < hi):
                step = scalar(0.5) * (lo + hi)
            tau = step
        return values(tau, s1, s2, s3)

    @wp.func
    def distance2(sp: vec3, s1: scalar, s2: scalar, s3: scalar) -> scalar:
        return (sp[0] - s1) * (sp[0] - s1) + (sp[1] - s2) * (sp[1] - s2) + (sp[2] - s3) * (sp[2] - s3)

    @wp.func
    def fixed_point(B0: mat33):
        # The fast path, for fits of less than FAST_DET_MAX times the rest
        # volume (where the + branch holds the only minimiser): the
        # stationarity condition B - B0 = mu B⁻ᵀ as a fixed-point iteration
        # B <- B0 + mu B⁻ᵀ, mu from det(B0 + mu B⁻ᵀ) = det B, a cubic in mu
        # (det(Bᵀ B0 + mu I) = det B), solved by Newton from the last mu. It
        # contracts by about |mu| / s² per iteration: a few iterations near
        # rest, a miss (then the SVD path) for strong deformations. No SVD.
        d0 = wp.determinant(B0)
        B = B0
        ok = bool(False)
        if d0 > scalar(FAST_DET_MIN) and d0 < scalar(FAST_DET_MAX):
            B = B0 * (scalar(1.0) / wp.cbrt(d0))
            mu = scalar(0.0)
            scale = scalar(0.0)
            for i in range(3):
                for j in range(3):
                    scale = wp.max(scale, wp.abs(B0[i, j]))
            for _ in range(FAST_ITERATIONS):
                C = wp.transpose(wp.inverse(B))
                M = wp.transpose(B) * B0
                c2 = M[0, 0] + M[1, 1] + M[2, 2]
                c1 = scalar(0.5) * (c2 * c2 - wp.ddot(M, wp.transpose(M)))
                c0 = wp.determinant(M)
                rhs = wp.determinant(B)
                for _j in range(4):
                    p = ((mu + c2) * mu + c1) * mu + c0 - rhs
                    dp = (scalar(3.0) * mu + scalar(2.0) * c2) * mu + c1
                    mu = mu - p / dp
                Bn = B0 + mu * C
                err = scalar(0.0)
                for i in range(3):
                    for j in range(3):
                        err = wp.max(err, wp.abs(Bn[i, j] - B[i, j]))
                B = Bn
                if err <= scalar(FAST_TOL) * scale:
                    ok = True
                    break
        return B, ok

    @wp.func
    def nearest(apq: mat33, G: mat33, R: mat33):
        det_g = wp.determinant(G)
        if not (det_g > scalar(0.0)):
            return R, R, False
        # B₀ scaled by 1/cbrt(det F) = cbrt(det G): the target det B is 1.
        k = wp.cbrt(det_g)
        B0 = (apq * wp.transpose(G)) * k
        A0 = (B0 * G) * (scalar(1.0) / k)
        B, converged = fixed_point(B0)
        if converged:
            return (B * G) * (scalar(1.0) / k), A0, True
        U = mat33()
        s = vec3()
        V = mat33()
        wp.svd3(B0, U, s, V)
        # i3: the smallest (signed) singular value; i1, i2 the others.
        i3 = int(0)
        if s[1] < s[i3]:
            i3 = int(1)
        if s[2] < s[i3]:
            i3 = int(2)
        i1 = (i3 + 1) % 3
        i2 = (i3 + 2) % 3
        s1 = s[i1]
        s2 = s[i2]
        s3 = s[i3]
        # τ_j = max(s₃/2, 0) joins the two branches; above it g increases.
        tau_j = wp.max(scalar(0.5) * s3, scalar(0.0))
        # On the − branch s'ᵢ <= sᵢ, so g <= log(τ s₁ s₂): roots there need
        # s₁ s₂ s₃ >= 2 (a fit of twice the volume or more) and τ >= 1/(s₁ s₂).
        minus = s3 > scalar(0.0) and s1 * s2 * s3 >= scalar(2.0)
        best = vec3(scalar(0.0))
        found = False
        g_j = scalar(-1.0)
        if tau_j > scalar(0.0):
            g_j = log_det(tau_j, s1, s2, s3)
        if g_j < scalar(0.0):
            # The + branch root: bracket (τ_j, hi), uniform-scale guess.
            lo = tau_j
            hi = wp.max(scalar(1.0), scalar(2.0) * tau_j)
            for _ in range(BRACKET_ITERATIONS):
                if log_det(hi, s1, s2, s3) > scalar(0.0):
                    break
                lo = hi
                hi = scalar(2.0) * hi
            tau = scalar(0.5) * (lo + hi)
            det_s = s1 * s2 * s3
            if det_s > scalar(0.0):
                guess = wp.cbrt(scalar(1.0) / det_s) * s3
                if guess > lo and guess < hi:
                    tau = guess
            best = solve(lo, hi, tau, s1, s2, s3)
            found = True
        if minus:
            # The leftmost − branch root, below the maximum of g on
            # [1/(s₁ s₂), τ_j] (golden-section search), if that maximum is > 0.
            a = scalar(1.0) / (s1 * s2)
            b = tau_j
            for _ in range(GOLDEN_ITERATIONS):
                c = b - scalar(0.6180339887498949) * (b - a)
                d = a + scalar(0.6180339887498949) * (b - a)
                if log_det(c, s1, s2, s3) > log_det(d, s1, s2, s3):
                    b = d
                else:
                    a = c
            peak = scalar(0.5) * (a + b)
            if log_det(peak, s1, s2, s3) > scalar(0.0):
                lo = scalar(1.0) / (s1 * s2)
                cand = solve(lo, peak, scalar(0.5) * (lo + peak), s1, s2, s3)
                if not found or distance2(cand, s1, s2, s3) < distance2(best, s1, s2, s3):
                    best = cand
                found = True
        sp = vec3()
        sp[i1] = best[0]
        sp[i2] = best[1]
        sp[i3] = best[2]
        return (U * wp.diag(sp) * wp.transpose(V) * G) * (scalar(1.0) / k), A0, True

    return nearest

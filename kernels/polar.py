"""Rotation of the polar decomposition A = R S of a 3x3 matrix, as Warp functions.

Three methods, one speed/accuracy knob (measured by ``shapematch tradeoff``):

- ``"svd"``: ``wp.svd3`` in the precision of the kernel's arithmetic, R = U Vᵀ.
  That is float64 for float32 storage with float64 arithmetic (the solver's
  default ``accumulate64``), so there it equals ``"svd64"``; only pure
  float32 kernels run a float32 SVD, whose polar factor is off by up to ~1e-3
  on near-rotations and much more on badly conditioned inputs (measured
  against NumPy's float64 SVD).
- ``"svd64"``: the same SVD promoted to float64 inside the kernel, rounded
  back; exact to the run's precision at ~3x the cost of ``"svd"``.
- ``"iterative"``: a fixed number of quaternion updates warm-started from
  the previous substep's rotation (after Müller et al. 2016, "A Robust
  Method to Extract the Rotational Part of Deformations"), each a Newton
  step on tr(Rᵀ A) with Müller's step as the fallback far from the
  solution, so that a turning object converges in one or two iterations.

All three are scale invariant: A is normalised by its largest entry first,
because ``wp.svd3`` uses absolute thresholds and loses accuracy on the tiny
A_pq of small or light objects (1e-9 for a 1 mm, 1 g object).

Every method returns a proper rotation (det R = +1), also for inverted
shapes (det A < 0), where the orthogonal polar factor would be a reflection.
"""

import functools

import warp as wp

from .types import types_for

POLAR_METHODS = ("svd", "svd64", "iterative")


@functools.cache
def polar_rotation_func(scalar, method: str, iterations: int = 4):
    """Returns a Warp function ``polar(A: mat33, q_prev: quat) -> (mat33, quat)``.

    Args:
        scalar: ``wp.float32`` or ``wp.float64``.
        method: one of :data:`POLAR_METHODS`.
        iterations: quaternion updates per call for ``"iterative"``.

    The function returns the rotation R and its quaternion. ``q_prev`` is the
    warm start of the iterative method; the SVD methods return it unchanged
    (they need no state).
    """
    t = types_for(scalar)
    mat33, quat = t.mat33, t.quat

    if method not in POLAR_METHODS:
        raise ValueError(f"unknown polar decomposition {method!r}; expected one of {POLAR_METHODS}")

    @wp.func
    def normalised(A: mat33) -> mat33:
        s = scalar(0.0)
        for i in range(3):
            for j in range(3):
                s = wp.max(s, wp.abs(A[i, j]))
        # An all-zero A (no mass, or every vertex at the centroid) has no
        # rotation to recover; the identity comes out of every method.
        if s > scalar(0.0):
            return A * (scalar(1.0) / s)
        return wp.identity(3, dtype=scalar)

    if method == "svd":

        @wp.func
        def polar(A: mat33, q_prev: quat):
            U = mat33()
            sigma = t.vec3()
            V = mat33()
            wp.svd3(normalised(A), U, sigma, V)
            return U * wp.transpose(V), q_prev

        return polar

    if method == "svd64":

        @wp.func
        def polar(A: mat33, q_prev: quat):
            U = wp.mat33d()
            sigma = wp.vec3d()
            V = wp.mat33d()
            wp.svd3(wp.mat33d(normalised(A)), U, sigma, V)
            return mat33(U * wp.transpose(V)), q_prev

        return polar

    n_iter = int(iterations)
    if n_iter < 1:
        raise ValueError(f"iterative polar decomposition needs at least 1 iteration, got {iterations}")

    @wp.func
    def polar(A: mat33, q_prev: quat):
        An = normalised(A)
        q = q_prev
        for _ in range(n_iter):
            # In the body frame, R <- R exp([w]x) maximises tr(Rᵀ A): with
            # M = Rᵀ A the gradient is b = vee(M - Mᵀ) and the Hessian
            # tr(M) I - sym(M). The Newton step converges quadratically; Müller
            # 2016's step, b / tr(M), divides by about 3 where Newton divides
            # by about 2, so it lags a turning object (a sphere spinning at
            # 2.8 rad/s kept 59% of its angular momentum after 1 s with 4
            # iterations). Far from the solution (Hessian not positive
            # definite) Müller's step is the safe one; a step is capped at 1 rad.
            R = wp.quat_to_matrix(q)
            M = wp.transpose(R) * An
            b = t.vec3(M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1])
            tr = M[0, 0] + M[1, 1] + M[2, 2]
            H = tr * wp.identity(3, dtype=scalar) - scalar(0.5) * (M + wp.transpose(M))
            m2 = H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0]
            omega = b * (scalar(1.0) / (wp.abs(tr) + scalar(1.0e-9)))
            if H[0, 0] > scalar(1.0e-6) and m2 > scalar(1.0e-6) and wp.determinant(H) > scalar(1.0e-6):
                omega = wp.inverse(H) * b
            w = wp.length(omega)
            if w < scalar(1.0e-12):
                break
            q = wp.normalize(q * wp.quat_from_axis_angle(omega / w, wp.min(w, scalar(1.0))))
        return wp.quat_to_matrix(q), q

    return polar

"""The quadratic rest coordinates of Müller 2005 §4.3, as Warp functions.

q~ = [x, y, z, s x², s y², s z², s xy, s yz, s zx] with s = 1/L, L a group's
RMS rest radius (``Model.group_quad_inv_size``), so that every entry is in
metres and Ã_qq stays well conditioned at any object size. The 3x9 sums and
maps are kept as three 3x3 blocks (linear, squares, cross terms): Warp's
built-in mat33 code is much faster than generic 3x9 matrices.
"""

import functools

import warp as wp

from .types import types_for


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

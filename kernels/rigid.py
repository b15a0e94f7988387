"""An object's rigid motion from its vertices' mass moments, as Warp functions.

Shared by the contacts' rigid-body impulses (``kernels/collide.py``,
``object_motion_kernel``) and the bounce of Müller's substep
(``kernels/shape_match.py``). The moments are taken about any point r near
the object (d = x - r): Σ m, Σ m d, Σ m v, Σ m d × v and Σ m d dᵀ.
"""

import functools

import warp as wp

from .types import types_for


@functools.cache
def rigid_funcs(scalar):
    """Returns ``(add_moments, centre_motion, inertia_inv)`` in ``scalar`` precision.

    - ``add_moments(m, md, d, v, mv, mdv, mdd) -> (mv, mdv, mdd)``: one vertex's
      Σ m v, Σ m d × v and Σ m d dᵀ added, from its mass m, md = m d and d;
    - ``centre_motion(m, md, mv, mdv) -> (e, V, L)``: the centre of mass as an
      offset e from r, its velocity V and the angular momentum L about it;
    - ``inertia_inv(m, e, mdd) -> I⁻¹``: the inverse inertia about the centre
      of mass, I = Σ m (|r|² E - r rᵀ) regularised by 1e-6 of its trace (only
      a needle of collinear vertices would need it).
    """
    t = types_for(scalar)
    vec3, mat33 = t.vec3, t.mat33

    @wp.func
    def add_moments(m: scalar, md: vec3, d: vec3, v: vec3, mv: vec3, mdv: vec3, mdd: mat33):
        return mv + m * v, mdv + wp.cross(md, v), mdd + wp.outer(md, d)

    @wp.func
    def centre_motion(m: scalar, md: vec3, mv: vec3, mdv: vec3):
        e = md / m
        V = mv / m
        return e, V, mdv - m * wp.cross(e, V)

    @wp.func
    def inertia_inv(m: scalar, e: vec3, mdd: mat33):
        eye = wp.identity(n=3, dtype=scalar)
        S = mdd - m * wp.outer(e, e)
        inertia = wp.trace(S) * eye - S
        inertia += (scalar(1.0e-6) * wp.trace(inertia)) * eye
        return wp.inverse(inertia)

    return add_moments, centre_motion, inertia_inv

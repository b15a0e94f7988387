"""Rest shapes: the linear algebra of shape matching, done once per mesh on the host in float64.

For one mesh at one scale: vertex mass fractions (area lumping by default),
rest offsets q from the centre of mass [m], the enclosed volume [m³], and per
match group (the whole object, or each of its clusters) A_qq⁻¹ [1/m²],
A_qq^(-1/2) [1/m] and the quadratic Ã_qq⁻¹. All of it is per unit object mass
(the weights sum to 1); :class:`~shapematch_warp.builder.ModelBuilder` caches
it per distinct mesh and scale and scales it by each object's mass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .builder import Clusters

# Eigenvalues of A_qq (and Ã_qq) below this fraction of the largest are
# treated as zero: a planar, collinear or box-corner rest shape has no extent
# (or no quadratic mode) in that direction, and a pseudo-inverse maps it to
# zero instead of amplifying round-off.
PINV_RTOL = 1.0e-9
# The quadratic modes of a group are dropped below this fraction of its
# largest linear moment: a small cluster (a cap of a few vertices) has
# quadratic modes that barely exist, and inverting them would amplify
# round-off into goals far off the shape.
QUAD_PINV_RTOL = 1.0e-2
# Clamped pins weigh in their group's fits this many times as much as the
# group's free vertices together, in mass and in moment about the pins (see
# pin_weight): the fit follows them to about 1/PIN_DOMINANCE, and the rest
# moments stay well conditioned in float32.
PIN_DOMINANCE = 1.0e3


@dataclass
class Group:
    """Mass-normalised rest data of one match group (weights of the whole object sum to 1).

    The fit weights are the vertex masses, times :func:`pin_weight` for
    clamped pinned vertices; the moments below are taken with them.
    """

    members: np.ndarray | None  # vertex indices (local), or None for the whole object
    center: np.ndarray  # rest centre of the fit weights relative to the object's centre of mass [m], [3]
    mass: float  # mass fraction of the object, (0, 1] (more than 1 in total with overlaps)
    aqq_inv: np.ndarray  # (Σ w q qᵀ)⁻¹ [1/m²], [3, 3]
    aqq_inv_sqrt: np.ndarray  # (Σ w q qᵀ)^(-1/2) [1/m], zero without volume, [3, 3]
    aqq_inv_quad: np.ndarray  # (Σ w q~ q~ᵀ)⁻¹ (q~ centred, uncentred for the mueller2005 fit), [9, 9]
    quad_mean: np.ndarray  # fit-weighted mean of q~ over the group, [9]
    size: float  # RMS radius sqrt(tr Σ m q qᵀ / Σ m) [m] (masses); q~ uses q²/size
    pin_weight: float = 1.0  # factor of the group's pinned vertices' masses in its fits


@dataclass
class RestShape:
    """Mass-normalised rest data of one mesh at one scale (total mass 1)."""

    weights: np.ndarray  # vertex mass fractions, sum 1, [n]
    rest: np.ndarray  # rest offsets from the centre of mass [m], [n, 3]
    com: np.ndarray  # centre of mass in mesh coordinates [m], [3]
    volume: float  # enclosed volume [m³], NaN if not closed
    groups: list[Group]  # one for the whole object, or the clusters
    inv_group_count: np.ndarray | None  # 1 / groups per vertex [n], None without clusters


def quad_coords(q: np.ndarray, inv_size: float) -> np.ndarray:
    """q~ = [x, y, z, x², y², z², xy, yz, zx] / (1, 1, 1, L, ..., L) of rest offsets q [n, 3] -> [n, 9].

    The quadratic terms are divided by the object's size L = 1/inv_size so
    that every entry of q~ is in metres: Ã_qq then has entries of one scale
    and stays well conditioned in float32 for objects of any size.
    """
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    s = inv_size
    return np.stack([x, y, z, x * x * s, y * y * s, z * z * s, x * y * s, y * z * s, z * x * s], axis=1)


def _pinv_sym(a: np.ndarray, floor: float | None = None) -> np.ndarray:
    """Pseudo-inverse of a symmetric positive semi-definite matrix.

    Eigenvalues below ``floor`` (default: PINV_RTOL times the largest) are dropped.
    """
    lam, vec = np.linalg.eigh(a)
    top = lam.max(initial=0.0)
    if not top > 0:
        return np.zeros_like(a)
    floor = PINV_RTOL * top if floor is None else max(floor, PINV_RTOL * top)
    inv = np.where(lam > floor, 1.0 / np.where(lam > floor, lam, 1.0), 0.0)
    return (vec * inv) @ vec.T


def _inv_sqrt_sym(a: np.ndarray) -> np.ndarray:
    """a^(-1/2) of a symmetric positive definite matrix; zero if an eigenvalue is under PINV_RTOL of the top.

    Zero marks a rest shape without volume (planar, collinear, a point) for
    the volume-preserving fit, which then uses the rotation.
    """
    lam, vec = np.linalg.eigh(a)
    if not lam[-1] > 0 or lam[0] <= PINV_RTOL * lam[-1]:
        return np.zeros_like(a)
    return (vec / np.sqrt(lam)) @ vec.T


def _volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume [m³] of a closed, consistently wound mesh; NaN if not closed."""
    if len(faces) == 0:
        return math.nan
    # Closed and consistently wound: every directed edge appears once and
    # its reverse once.
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    fwd = e[:, 0].astype(np.int64) * (len(vertices) + 1) + e[:, 1]
    rev = e[:, 1].astype(np.int64) * (len(vertices) + 1) + e[:, 0]
    if len(np.unique(fwd)) != len(fwd) or not np.array_equal(np.sort(fwd), np.sort(rev)):
        return math.nan
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def rest_shape(
    vertices: np.ndarray,
    faces: np.ndarray,
    weights: np.ndarray | None,
    clusters: Clusters | None,
    pinned: np.ndarray | None = None,
    clamp: bool = True,
    uncentred_quadratic: bool = False,
) -> RestShape:
    """Rest data of a mesh (``vertices`` [m], already scaled).

    Vertex masses are the relative ``weights``, or by area lumping if None;
    the match groups are the ``clusters``, or the whole object if None.
    ``pinned`` vertex indices weigh in the fits by :func:`pin_weight` with
    ``clamp``, by their mass without. ``uncentred_quadratic``: Ã_qq of the
    uncentred quadratic coordinates (the ``mueller2005`` fit).
    """
    n = len(vertices)
    if weights is None:
        if len(faces):
            # Area lumping: each triangle gives a third of its area to each corner.
            a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
            area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
            w = np.zeros(n)
            for k in range(3):
                np.add.at(w, faces[:, k], area / 3.0)
        else:
            w = np.zeros(n)
        if not w.sum() > 0.0:
            # No faces or zero area (point sets, degenerate test shapes): equal masses.
            w = np.ones(n)
    else:
        w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    com = w @ vertices
    rest = vertices - com
    # Round-off of the centre of mass leaves offsets of ~1e-18 m where a
    # symmetric mesh has exact zeros; their squares in the quadratic terms are
    # float32 denormals, which made pure-float32 quadratic kernels 1.8x slower.
    extent = float(np.ptp(vertices, axis=0).max()) if n > 1 else 1.0
    rest[np.abs(rest) < 1e-12 * extent] = 0.0
    pins = np.zeros(n, dtype=bool)
    if pinned is not None and clamp:
        pins[np.asarray(pinned, dtype=np.int64)] = True

    def group(members):
        return _group(rest, w, members, pins, uncentred_quadratic)

    if clusters is None:
        groups = [group(None)]
        inv_count = None
    else:
        groups = _cluster_groups(rest, w, clusters)
        if len(groups) == 1:
            groups, inv_count = [group(None)], None
        else:
            if pins.any() or uncentred_quadratic:
                groups = [group(g.members) for g in groups]
            count = np.zeros(n)
            for g in groups:
                count[g.members] += 1
            if count.min() < 1:  # every region grows from a cell of a grid over the bounding box
                raise AssertionError("a vertex belongs to no cluster")
            inv_count = 1.0 / count
    return RestShape(
        weights=w,
        rest=rest,
        com=com,
        volume=_volume(vertices, faces),
        groups=groups,
        inv_group_count=inv_count,
    )


def pin_weight(q: np.ndarray, m: np.ndarray, pinned: np.ndarray) -> float:
    """The factor λ of a group's clamped pinned vertices' masses in its fits.

    λ = PIN_DOMINANCE max(M_free / M_pinned, I_free / I_pinned), I the second
    moments Σ m |q - q_p|² about the pins' centre q_p: the pins outweigh the
    free vertices PIN_DOMINANCE times in translation and, unless they are a
    single point (a pivot), in rotation. 1 where the group has no pins or no
    free vertex. ``q`` [n, 3] rest offsets [m], ``m`` [n] masses, ``pinned`` [n] bool.
    """
    if not pinned.any() or pinned.all():
        return 1.0
    mp, mf = m[pinned], m[~pinned]
    qp = (mp @ q[pinned]) / mp.sum()
    ip = float(mp @ np.sum((q[pinned] - qp) ** 2, axis=1))
    i_f = float(mf @ np.sum((q[~pinned] - qp) ** 2, axis=1))
    ratio = mf.sum() / mp.sum()
    if ip > 1e-12 * (ip + i_f):
        ratio = max(ratio, i_f / ip)
    return PIN_DOMINANCE * max(ratio, 1.0)


def _group(
    rest: np.ndarray,
    w: np.ndarray,
    members: np.ndarray | None,
    pins: np.ndarray | None = None,
    uncentred_quadratic: bool = False,
) -> Group:
    """Rest data of the group of ``members`` (all vertices if None).

    The offsets q the kernel matches are the object's (its rest centre of
    mass at 0) for a whole object and the group's for a cluster (its centre
    of fit weights at 0); the moments are about the centre of fit weights.
    ``pins``: which vertices are clamped pins (bool, [n]), or None.
    """
    if pins is None:
        pins = np.zeros(len(rest), dtype=bool)
    if members is not None:
        rest, w, pins = rest[members], w[members], pins[members]
    mass = float(w.sum())
    scale = float(np.abs(rest).max()) or 1.0

    def centre(weights):
        c = (weights @ rest) / weights.sum()
        c[np.abs(c) < 1e-12 * scale] = 0.0
        return c

    lam = pin_weight(rest, w, pins)
    wf = np.where(pins, w * lam, w) if lam != 1.0 else w
    center = centre(wf)
    qm = rest - center
    aqq = np.einsum("i,ij,ik->jk", wf, qm, qm)
    qs = qm if wf is w else rest - centre(w)
    size = math.sqrt(max(np.trace(np.einsum("i,ij,ik->jk", w, qs, qs)) / mass, 0.0)) or 1.0
    q = qm if members is not None else rest - centre(w)
    qt = quad_coords(q, 1.0 / size)
    # Centred quadratic moments: goals are g = c + T (q~ - mean q~) (uncentred for mueller2005).
    quad_mean = (wf @ qt) / wf.sum()
    return Group(
        members=members,
        center=center,
        mass=mass,
        aqq_inv=_pinv_sym(aqq),
        aqq_inv_sqrt=_inv_sqrt_sym(aqq),
        aqq_inv_quad=_quad_inverse(qt if uncentred_quadratic else qt - quad_mean, wf),
        quad_mean=quad_mean,
        size=size,
        pin_weight=lam,
    )


def _quad_inverse(qc: np.ndarray, w: np.ndarray) -> np.ndarray:
    """A generalised inverse G of C = Σ w q~ q~ᵀ (centred q~) that fits linear terms first.

    Rest shapes on a quadric (a sphere, a cylinder, a plane: most meshes'
    clusters) make C singular, and a relation such as x² + y² + z² = r²
    about an off-centre cluster ties the linear coordinates to the
    quadratic ones. The minimum-norm pseudo-inverse then spreads the rest
    shape over both, so the fit's linear block at rest is not I and its
    volume normalisation distorts a shape that should stay at rest. Here
    the quadratic coordinates u are first made orthogonal to the linear
    ones, u' = u - B q (B their least-squares regression on q), so that any
    singular direction is purely quadratic; G = Mᵀ (M C Mᵀ)⁺ M with
    M = [[I, 0], [-B, I]]. Ã = Ã_pq G is then [I 0 0] at rest.
    """
    lin, quad = qc[:, :3], qc[:, 3:]
    c_ll = np.einsum("i,ij,ik->jk", w, lin, lin)
    c_lu = np.einsum("i,ij,ik->jk", w, lin, quad)
    m = np.eye(9)
    m[3:, :3] = -(_pinv_sym(c_ll) @ c_lu).T
    qm = qc @ m.T
    c = np.einsum("i,ij,ik->jk", w, qm, qm)
    # Exactly block diagonal: the off-diagonal blocks are round-off.
    c[:3, 3:] = 0.0
    c[3:, :3] = 0.0
    pinv = np.zeros((9, 9))
    pinv[:3, :3] = _pinv_sym(c[:3, :3])
    pinv[3:, 3:] = _pinv_sym(c[3:, 3:], QUAD_PINV_RTOL * np.linalg.eigvalsh(c[:3, :3])[-1])
    return m.T @ pinv @ m


def _is_solid(rest: np.ndarray, w: np.ndarray, members: np.ndarray) -> bool:
    """True if the group has at least 4 vertices spanning a volume (A_qq of full rank)."""
    if len(members) < 4:
        return False
    q = rest[members] - (w[members] @ rest[members]) / w[members].sum()
    lam = np.linalg.eigvalsh(np.einsum("i,ij,ik->jk", w[members], q, q))
    return bool(lam[0] > 1e-6 * lam[-1])


def _cluster_groups(rest: np.ndarray, w: np.ndarray, spec: Clusters) -> list[Group]:
    """Overlapping regions of a grid over the rest shape's bounding box, as match groups."""
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    extent = hi - lo
    if spec.count is not None:
        counts = np.array(spec.count)
    else:
        counts = np.maximum(1, np.ceil(extent / spec.cell - 1e-9)).astype(int)
    width = np.where(extent > 0, extent / counts, 1.0)
    cell = np.clip(np.floor((rest - lo) / width).astype(int), 0, counts - 1)
    regions = []
    for idx in np.ndindex(*counts):
        idx = np.array(idx)
        a = lo + (idx - spec.overlap) * width
        b = lo + (idx + 1 + spec.overlap) * width
        inside = np.all((rest >= a - 1e-9 * width) & (rest <= b + 1e-9 * width), axis=1)
        # A vertex always belongs to the region of its own cell.
        inside |= np.all(cell == idx, axis=1)
        members = np.flatnonzero(inside)
        if len(members):
            regions.append(members)
    # Merge regions too small or flat to match into their nearest neighbour.
    while len(regions) > 1:
        bad = [k for k, m in enumerate(regions) if not _is_solid(rest, w, m)]
        if not bad:
            break
        k = bad[0]
        centers = np.array([rest[m].mean(axis=0) for m in regions])
        d = np.linalg.norm(centers - centers[k], axis=1)
        d[k] = np.inf
        j = int(np.argmin(d))
        regions[j] = np.union1d(regions[j], regions[k])
        del regions[k]
    unique = {m.tobytes(): m for m in regions}
    return [_group(rest, w, m.astype(np.int64)) for m in unique.values()]

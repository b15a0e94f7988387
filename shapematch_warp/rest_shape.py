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


@dataclass
class Group:
    """Mass-normalised rest data of one match group (weights of the whole object sum to 1)."""

    members: np.ndarray | None  # vertex indices (local), or None for the whole object
    center: np.ndarray  # rest centre of mass relative to the object's [m], [3]
    mass: float  # mass fraction of the object, (0, 1] (more than 1 in total with overlaps)
    aqq_inv: np.ndarray  # (Σ w q qᵀ)⁻¹ [1/m²], [3, 3]
    aqq_inv_sqrt: np.ndarray  # (Σ w q qᵀ)^(-1/2) [1/m], zero without volume, [3, 3]
    aqq_inv_quad: np.ndarray  # (Σ w q~ q~ᵀ)⁻¹, [9, 9]
    quad_mean: np.ndarray  # mass-weighted mean of q~ over the group, [9]
    size: float  # RMS radius sqrt(tr Σ w q qᵀ / Σ w) [m]; q~ uses q²/size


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
    vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray | None, clusters: Clusters | None
) -> RestShape:
    """Rest data of a mesh (``vertices`` [m], already scaled).

    Vertex masses are the relative ``weights``, or by area lumping if None;
    the match groups are the ``clusters``, or the whole object if None.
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
    if clusters is None:
        groups = [_group(rest, w, None)]
        inv_count = None
    else:
        groups = _cluster_groups(rest, w, clusters)
        if len(groups) == 1:
            groups, inv_count = [_group(rest, w, None)], None
        else:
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


def _group(rest: np.ndarray, w: np.ndarray, members: np.ndarray | None) -> Group:
    """Rest data of the group of ``members`` (all vertices if None)."""
    if members is not None:
        rest, w = rest[members], w[members]
    mass = float(w.sum())
    center = (w @ rest) / mass
    scale = float(np.abs(rest).max()) or 1.0
    center[np.abs(center) < 1e-12 * scale] = 0.0
    q = rest - center
    aqq = np.einsum("i,ij,ik->jk", w, q, q)
    size = math.sqrt(max(np.trace(aqq) / mass, 0.0)) or 1.0
    qt = quad_coords(q, 1.0 / size)
    # Centred quadratic moments: goals are g = c + T (q~ - mean q~).
    quad_mean = (w @ qt) / mass
    return Group(
        members=members,
        center=center,
        mass=mass,
        aqq_inv=_pinv_sym(aqq),
        aqq_inv_sqrt=_inv_sqrt_sym(aqq),
        aqq_inv_quad=_quad_inverse(qt - quad_mean, w),
        quad_mean=quad_mean,
        size=size,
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

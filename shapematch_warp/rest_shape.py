"""Rest shapes: the linear algebra of shape matching, done once per mesh on the host in float64.

For one mesh at one scale: vertex mass fractions (area lumping by default),
rest offsets q from the centre of mass [m], the enclosed volume [m³], and per
match group (the whole object, or each of its clusters) A_qq⁻¹ [1/m²],
A_qq^(-1/2) [1/m] and the quadratic Ã_qq⁻¹. All of it is per unit object mass
(the weights sum to 1); :class:`~shapematch_warp.builder.ModelBuilder` caches
it per distinct mesh and scale and scales it by each object's mass.
"""

from __future__ import annotations

import heapq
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
# Two clusters are linked (rigidly coupled, not hinged) when the vertices
# they share are not collinear: the second eigenvalue of their scatter is
# above about this fraction of the first (see _spans_plane_scatter).
LINK_RTOL = 1.0e-6
# Where a layout has to be repaired, a pair of regions is linked until they
# share at least this fraction of the smaller one's vertices (three shared
# vertices of sixty hold two regions only loosely).
LINK_SHARE = 0.5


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
        groups = _cluster_groups(rest, w, clusters, faces)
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


def _spans_plane_scatter(c: np.ndarray) -> np.ndarray:
    """True where scatter matrices c [..., 3, 3] have a second eigenvalue of at least ~LINK_RTOL of the first.

    With λ1 >= λ2 >= λ3 >= 0 the eigenvalues, the sum of the principal 2x2
    minors m2 = λ1 λ2 + λ2 λ3 + λ3 λ1 and the trace t = λ1 + λ2 + λ3 give
    λ2 / (9 λ1) <= m2 / t² <= 3 λ2 / λ1: the test m2 > LINK_RTOL t² needs
    no eigenvalues, so it runs on millions of pairs at once.
    """
    c00, c11, c22 = c[..., 0, 0], c[..., 1, 1], c[..., 2, 2]
    c01, c12, c02 = c[..., 0, 1], c[..., 1, 2], c[..., 0, 2]
    m2 = c00 * c11 - c01 * c01 + c11 * c22 - c12 * c12 + c00 * c22 - c02 * c02
    t = c00 + c11 + c22
    return (t > 0) & (m2 > LINK_RTOL * t * t)


def _spans_plane(p: np.ndarray) -> bool:
    """True if the points p [k, 3] are at least 3 and not collinear (see :func:`_spans_plane_scatter`)."""
    if len(p) < 3:
        return False
    q = p - p.mean(axis=0)
    return bool(_spans_plane_scatter(q.T @ q))


def _cluster_groups(rest: np.ndarray, w: np.ndarray, spec: Clusters, faces: np.ndarray) -> list[Group]:
    """Overlapping regions of a grid over the rest shape's bounding box, as match groups forming one whole.

    1. Each grid cell grows by ``overlap`` cell widths into a region; empty
       regions are dropped (:func:`_grid_regions`).
    2. Regions too small or flat to match merge, one at a time in cell
       order, into the region with the nearest mean (:func:`_merge_unsolid`).
    3. Where the regions do not form one whole through shared vertices
       (two regions are linked when they share at least 3 vertices that are
       not collinear), neighbouring regions grow towards each other until
       the link graph is connected and no mesh edge runs between regions
       that are not linked (:func:`_link_regions`). A layout whose link
       graph is already connected is kept as it is.
    """
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    extent = hi - lo
    if spec.count is not None:
        counts = np.array(spec.count)
    else:
        counts = np.maximum(1, np.ceil(extent / spec.cell - 1e-9)).astype(int)
    width = np.where(extent > 0, extent / counts, 1.0)
    regions = _grid_regions(rest, lo, width, counts, spec.overlap)
    regions = _merge_unsolid(rest, w, regions, lo, width, counts)
    regions = list({m.tobytes(): m for m in regions}.values())
    regions = _link_regions(rest, w, regions, faces)
    return [_group(rest, w, m) for m in regions]


def _grid_regions(
    rest: np.ndarray, lo: np.ndarray, width: np.ndarray, counts: np.ndarray, overlap: float
) -> list[np.ndarray]:
    """The vertices of each grid cell grown by ``overlap`` cell widths on every side, in cell order.

    Each vertex belongs to the regions of the cells within ceil(overlap) + 1
    of its own (and always to its own cell's): those offsets are tested for
    all vertices at once, so the cost is in the vertices, not the cells.
    Empty regions are left out; members are sorted.
    """
    cell = np.clip(np.floor((rest - lo) / width).astype(int), 0, counts - 1)
    k = math.ceil(overlap) + 2  # one cell more than needed, against round-off at cell faces
    offsets = np.arange(-k, k + 1)
    candidates, inside = [], []
    for ax in range(3):
        c = cell[:, ax, None] + offsets
        a = lo[ax] + (c - overlap) * width[ax]
        b = lo[ax] + (c + 1 + overlap) * width[ax]
        x = rest[:, ax, None]
        tol = 1e-9 * width[ax]
        inside.append((c >= 0) & (c < counts[ax]) & (x >= a - tol) & (x <= b + tol))
        candidates.append(c)
    mask = inside[0][:, :, None, None] & inside[1][:, None, :, None] & inside[2][:, None, None, :]
    mask[:, k, k, k] = True  # a vertex always belongs to the region of its own cell
    v, i, j, l = np.nonzero(mask)
    linear = (candidates[0][v, i] * counts[1] + candidates[1][v, j]) * counts[2] + candidates[2][v, l]
    order = np.argsort(linear, kind="stable")  # by cell, then vertex
    v, linear = v[order].astype(np.int64), linear[order]
    starts = np.flatnonzero(np.r_[True, linear[1:] != linear[:-1]])
    return np.split(v, starts[1:])


def _solid_flags(rest: np.ndarray, w: np.ndarray, regions: list[np.ndarray]) -> np.ndarray:
    """:func:`_is_solid` of every region, vectorised (the exact test where it is close)."""
    sizes = np.array([len(m) for m in regions])
    idx = np.concatenate(regions)
    starts = np.cumsum(sizes) - sizes
    d = rest[idx] - np.repeat(rest[idx[starts]], sizes, axis=0)  # relative to a member: no cancellation
    wi = w[idx]
    mass = np.add.reduceat(wi, starts)
    first = np.add.reduceat(wi[:, None] * d, starts)
    second = np.add.reduceat(wi[:, None, None] * d[:, :, None] * d[:, None, :], starts)
    scatter = second - first[:, :, None] * first[:, None, :] / mass[:, None, None]
    lam = np.linalg.eigvalsh(scatter)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = lam[:, 0] / lam[:, 2]
    solid = (sizes >= 4) & (ratio > 1e-6)
    for k in np.flatnonzero((sizes >= 4) & ~((ratio > 1e-4) | (ratio < 1e-8))):
        solid[k] = _is_solid(rest, w, regions[k])
    return solid


class _NearestCenter:
    """The nearest live centre to another, ties to the lowest index (as np.argmin over all picks it).

    Centres are kept in buckets of the cluster grid; a query searches the
    buckets in shells outwards until no unsearched bucket can hold a nearer
    centre, or, where that is more buckets than there are live centres,
    searches them all. Distances are computed as np.linalg.norm over all
    centres computes them, so the answer is the same bit for bit.
    """

    def __init__(self, centers: np.ndarray, lo: np.ndarray, width: np.ndarray, counts: np.ndarray):
        self.centers = centers
        self.lo, self.width = lo, width
        self.lo_list, self.width_list = lo.tolist(), width.tolist()
        self.counts = [int(c) for c in counts]
        self.step = float(width.min())
        self.alive = np.ones(len(centers), bool)
        self.live = len(centers)
        # Bucket keys on a grid padded by its size on every side: a shell's
        # keys are the home key plus fixed offsets, and keys off the grid hold nothing.
        self.pad = max(self.counts)
        self.dims = [c + 2 * self.pad for c in self.counts]
        cells = np.clip(np.floor((centers - lo) / width).astype(np.int64), 0, counts - 1) + self.pad
        self.bucket = ((cells[:, 0] * self.dims[1] + cells[:, 1]) * self.dims[2] + cells[:, 2]).tolist()
        self.members: dict[int, list[int]] = {}
        for i, key in enumerate(self.bucket):
            self.members.setdefault(key, []).append(i)
        self.shells: list[list[int]] = []

    def _home(self, center: np.ndarray) -> tuple[list[int], int]:
        home = [
            min(max(math.floor((x - lo) / w), 0), c - 1)
            for x, lo, w, c in zip(center.tolist(), self.lo_list, self.width_list, self.counts, strict=True)
        ]
        x, y, z = (h + self.pad for h in home)
        return home, (x * self.dims[1] + y) * self.dims[2] + z

    def _shell(self, r: int) -> list[int]:
        while len(self.shells) <= r:
            q = len(self.shells)
            o = np.arange(-q, q + 1)
            g = np.stack(np.meshgrid(o, o, o, indexing="ij"), axis=-1).reshape(-1, 3)
            g = g[np.abs(g).max(axis=1) == q]
            self.shells.append(((g[:, 0] * self.dims[1] + g[:, 1]) * self.dims[2] + g[:, 2]).tolist())
        return self.shells[r]

    def remove(self, i: int) -> None:
        self.members[self.bucket[i]].remove(i)
        self.alive[i] = False
        self.live -= 1

    def move(self, i: int, center: np.ndarray) -> None:
        self.members[self.bucket[i]].remove(i)
        self.centers[i] = center
        self.bucket[i] = self._home(center)[1]
        self.members.setdefault(self.bucket[i], []).append(i)

    def nearest(self, k: int) -> int:
        ck = self.centers[k]
        home, key = self._home(ck)
        limit = max(
            max(h, c - 1 - h) for h, c in zip(home, self.counts, strict=True)
        )  # the last shell on the grid
        best_d, best_i = math.inf, -1
        members = self.members
        searched, r = 0, 0
        while r <= limit:
            # One shell at a time until a centre is found, then all the shells that may hold a nearer one.
            top = r if best_i < 0 else limit
            ids = []
            for q in range(r, top + 1):
                shell = self._shell(q)
                searched += len(shell)
                if q > 1 and searched > self.live:
                    return self._brute(k)
                for o in shell:
                    m = members.get(key + o)
                    if m:
                        ids.extend(m)
            r = top + 1
            ids = [i for i in ids if i != k]
            if ids:
                ids = np.array(ids)
                d = np.linalg.norm(self.centers[ids] - ck, axis=1)
                m = d.min()
                i = int(ids[d == m].min())
                if m < best_d or (m == best_d and i < best_i):
                    best_d, best_i = m, i
            if best_i >= 0:
                # A centre in shell q is at least (q - 1) bucket widths away.
                limit = min(limit, math.floor(best_d * (1 + 1e-9) / self.step) + 1)
        return best_i if best_i >= 0 else self._brute(k)

    def _brute(self, k: int) -> int:
        ids = np.flatnonzero(self.alive)
        ids = ids[ids != k]
        return int(ids[np.argmin(np.linalg.norm(self.centers[ids] - self.centers[k], axis=1))])


def _merge_unsolid(
    rest: np.ndarray,
    w: np.ndarray,
    regions: list[np.ndarray],
    lo: np.ndarray,
    width: np.ndarray,
    counts: np.ndarray,
) -> list[np.ndarray]:
    """Merges regions too small or flat to match (not :func:`_is_solid`) into their nearest neighbour.

    The first such region in cell order goes into the region whose mean is
    nearest to its own (the lowest in cell order of equally near ones),
    which keeps its place; repeated until all are solid or one is left.
    """
    if len(regions) <= 1:
        return regions
    solid = _solid_flags(rest, w, regions)
    if solid.all():
        return regions
    regions = list(regions)
    near = _NearestCenter(np.array([rest[m].mean(axis=0) for m in regions]), lo, width, counts)
    bad = np.flatnonzero(~solid).tolist()  # ascending: a heap
    while near.live > 1 and bad:
        k = heapq.heappop(bad)
        if solid[k] or not near.alive[k]:
            continue
        j = near.nearest(k)
        union = np.union1d(regions[j], regions[k])
        regions[j], regions[k] = union, None
        near.remove(k)
        near.move(j, rest[union].mean(axis=0))
        solid[j] = _is_solid(rest, w, union)
        if not solid[j]:
            heapq.heappush(bad, j)
    return [m for m in regions if m is not None]


def _shared_pairs(rest: np.ndarray, regions: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair of regions a < b that shares a vertex, and whether it is linked.

    Linked: the shared vertices are at least 3 and not collinear
    (:func:`_spans_plane_scatter`). Returns a, b [P] and linked [P] (bool).
    """
    g = len(regions)
    sizes = np.array([len(m) for m in regions])
    gid = np.repeat(np.arange(g), sizes)
    vid = np.concatenate(regions)
    order = np.argsort(vid, kind="stable")  # by vertex, then region
    gid, vid = gid[order], vid[order]
    pa, pb, pv = [], [], []
    for s in range(1, len(vid)):
        same = np.flatnonzero(vid[s:] == vid[:-s])
        if not len(same):
            break
        pa.append(gid[same])
        pb.append(gid[same + s])
        pv.append(vid[same])
    if not pa:
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros(0, bool)
    key = np.concatenate(pa) * g + np.concatenate(pb)
    v = np.concatenate(pv)
    order = np.argsort(key, kind="stable")
    key, v = key[order], v[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    count = np.diff(np.r_[starts, len(key)])
    d = rest[v] - np.repeat(rest[v[starts]], count, axis=0)  # relative to a shared vertex
    first = np.add.reduceat(d, starts)
    scatter = np.empty((len(starts), 3, 3))
    for i in range(3):
        for j in range(i, 3):
            scatter[:, i, j] = scatter[:, j, i] = np.add.reduceat(d[:, i] * d[:, j], starts)
    scatter -= first[:, :, None] * first[:, None, :] / count[:, None, None]
    a, b = key[starts] // g, key[starts] % g
    linked = (count >= 3) & _spans_plane_scatter(scatter)
    return a, b, linked


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected components of the graph of n nodes and edges (a, b): the smallest node of each, [n]."""
    label = np.arange(n)
    while True:
        la, lb = label[a], label[b]
        differ = la != lb
        if not differ.any():
            return label
        low = np.minimum(la[differ], lb[differ])
        np.minimum.at(label, la[differ], low)  # hook the roots to the lower one
        np.minimum.at(label, lb[differ], low)
        while True:
            jumped = label[label]
            if np.array_equal(jumped, label):
                break
            label = jumped


def _box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance of points p [k, 3] to the box [lo, hi] (zero inside)."""
    return np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi)), axis=1)


def _grow_towards(rest: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Regions a and b, each grown by the other's vertices within t of its box, t the least that links them.

    Linked here: the shared vertices span a plane and are at least
    LINK_SHARE of the smaller region's. t runs over the distances of those
    vertices (whole layers: round-off equal distances go together); at the
    largest both are a ∪ b, which is solid, so some t links them.
    """
    common = np.intersect1d(a, b, assume_unique=True)
    only_a = np.setdiff1d(a, b, assume_unique=True)
    only_b = np.setdiff1d(b, a, assume_unique=True)
    to_a = _box_distance(rest[only_b], rest[a].min(axis=0), rest[a].max(axis=0))  # b's vertices to a's box
    to_b = _box_distance(rest[only_a], rest[b].min(axis=0), rest[b].max(axis=0))
    levels = np.unique(np.concatenate([to_a, to_b]))
    if not len(levels):
        return a, b

    def shared(t):
        return np.concatenate([common, only_b[to_a <= t], only_a[to_b <= t]])

    need = LINK_SHARE * min(len(a), len(b))

    def linked(s):
        return len(s) >= need and _spans_plane(rest[s])

    low, high = 0, len(levels) - 1
    while low < high:
        mid = (low + high) // 2
        if linked(shared(levels[mid])):
            high = mid
        else:
            low = mid + 1
    t = levels[low] * (1 + 1e-9) + 1e-12 * levels[-1]
    return np.union1d(a, only_b[to_a <= t]), np.union1d(b, only_a[to_b <= t])


def _pair_linked(rest: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """True if regions a and b share vertices that span a plane, 3 or more and LINK_SHARE of the smaller."""
    shared = np.intersect1d(a, b, assume_unique=True)
    return len(shared) >= max(3, LINK_SHARE * min(len(a), len(b))) and _spans_plane(rest[shared])


def _seams(n: int, regions: list[np.ndarray], faces: np.ndarray) -> np.ndarray:
    """Pairs (a, b), a < b, of the first regions of the ends of each mesh edge that no region holds whole."""
    if not len(faces):
        return np.zeros((0, 2), np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    e = np.unique(np.sort(e, axis=1), axis=0)
    sizes = np.array([len(m) for m in regions])
    gid = np.repeat(np.arange(len(regions)), sizes)
    vid = np.concatenate(regions)
    held = np.sort(gid * n + vid)  # (region, vertex) memberships
    order = np.argsort(vid, kind="stable")
    by_vertex = gid[order]  # the regions of each vertex, ascending
    start = np.searchsorted(vid[order], np.arange(n + 1))
    # For each edge (u, v) and each region of u: does it hold v too?
    count = start[e[:, 0] + 1] - start[e[:, 0]]
    edge = np.repeat(np.arange(len(e)), count)
    rank = np.arange(len(edge)) - np.repeat(np.cumsum(count) - count, count)
    region = by_vertex[start[e[edge, 0]] + rank]
    key = region * n + e[edge, 1]
    found = held[np.minimum(np.searchsorted(held, key), len(held) - 1)] == key
    whole = np.bincount(edge[found], minlength=len(e)) > 0
    first = by_vertex[start[:-1]]
    pairs = np.sort(first[e[~whole]], axis=1)
    return np.unique(pairs[pairs[:, 0] != pairs[:, 1]], axis=0)


def _link_regions(
    rest: np.ndarray, w: np.ndarray, regions: list[np.ndarray], faces: np.ndarray
) -> list[np.ndarray]:
    """Grows regions until they form one whole: the graph of linked regions connected.

    A layout whose link graph is connected is kept as it is. Otherwise:

    1. Seams: for each mesh edge that no region holds whole, the first
       regions of its two ends are linked (nearest bounding boxes first),
       so that no edge runs between regions that can part.
    2. The components left are joined Kruskal-fashion over neighbouring
       pairs, nearest first: regions that share vertices, and the first
       regions of the ends of mesh edges. Components no such pair joins (a
       mesh in several pieces, a point set) join by their nearest bounding
       boxes, Borůvka-fashion.

    Linking grows the pair towards each other (:func:`_grow_towards`);
    growing only adds vertices, so links made stay. A pair whose growth is
    not solid merges into one region.
    """
    g = len(regions)
    if g <= 1:
        return regions
    a, b, linked = _shared_pairs(rest, regions)
    label = _components(g, a[linked], b[linked])
    roots = int((label == np.arange(g)).sum())
    if roots == 1:
        return regions
    regions = list(regions)
    parent = label.tolist()

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def union(i, j):
        nonlocal roots
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
            roots -= 1

    def link(i, j):
        gi, gj = _grow_towards(rest, regions[i], regions[j])
        if not (_is_solid(rest, w, gi) and _is_solid(rest, w, gj)):
            gi = gj = np.union1d(regions[i], regions[j])
        regions[i], regions[j] = gi, gj
        union(i, j)

    def boxes():
        return (
            np.array([rest[m].min(axis=0) for m in regions]),
            np.array([rest[m].max(axis=0) for m in regions]),
        )

    def nearest_first(pairs):
        lo, hi = boxes()
        i, j = pairs[:, 0], pairs[:, 1]
        gap = np.linalg.norm(np.maximum(0.0, np.maximum(lo[j] - hi[i], lo[i] - hi[j])), axis=1)
        return pairs[np.lexsort((j, i, gap))].tolist()

    for i, j in nearest_first(_seams(len(rest), regions, faces)):
        if _pair_linked(rest, regions[i], regions[j]):
            union(i, j)
        else:
            link(i, j)
    if roots > 1:
        pairs = [np.stack([a, b], axis=1)]
        if len(faces):
            edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
            first = np.full(len(rest), g)
            for r in range(g - 1, -1, -1):
                first[regions[r]] = r
            pairs.append(np.sort(first[edges], axis=1))
        pairs = np.concatenate(pairs)
        root = np.array([find(r) for r in range(g)])
        pairs = np.unique(pairs[root[pairs[:, 0]] != root[pairs[:, 1]]], axis=0)
        for i, j in nearest_first(pairs) if len(pairs) else []:
            if find(i) != find(j):
                link(i, j)
                if roots == 1:
                    break
    while roots > 1:
        # Each component's nearest region in another component, by bounding boxes.
        lo, hi = boxes()
        root = np.array([find(r) for r in range(g)])
        best = []
        chunk = max(1, 2_000_000 // g)
        for s in range(0, g, chunk):
            rows = np.arange(s, min(g, s + chunk))
            gap = np.linalg.norm(
                np.maximum(0.0, np.maximum(lo[None, :] - hi[rows, None], lo[rows, None] - hi[None, :])),
                axis=2,
            )
            gap[root[rows, None] == root[None, :]] = np.inf
            col = np.argmin(gap, axis=1)
            best.append(np.stack([gap[np.arange(len(rows)), col], rows, col], axis=1))
        best = np.concatenate(best)
        for gap_, i_, j_ in best[np.lexsort((best[:, 2], best[:, 1], best[:, 0]))].tolist():
            i, j = int(min(i_, j_)), int(max(i_, j_))
            if gap_ < np.inf and find(i) != find(j):
                link(i, j)
    return list({m.tobytes(): m for m in regions}.values())

"""Surface meshes for scene files: closed primitives and mesh-file loading.

Everything here returns a :class:`TriMesh` of plain, read-only numpy arrays in
metres. Shape matching treats every vertex as a particle, so the generators
below take care that a mesh has no duplicate vertices (a duplicate would be an
extra, unconnected particle carrying its own mass) and no unreferenced vertices
(a particle with no surface around it gets no lumped mass and floats freely).

All primitives are centred at the origin with Z up, closed (every edge is shared
by exactly two triangles), and wound counter-clockwise seen from outside, so
their signed volume is positive.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from .topology import Primvar, SourceTopology, UsdPrimRef

__all__ = [
    "PRIMITIVES",
    "MeshError",
    "Param",
    "TriMesh",
    "load_mesh",
    "make_primitive",
    "weld_polygons",
]


class MeshError(ValueError):
    """A mesh cannot be built or loaded; the message is one clear line."""


@dataclass(frozen=True, eq=False)
class TriMesh:
    """An indexed triangle mesh.

    The constructor copies its inputs into fresh read-only arrays, so a
    ``TriMesh`` never aliases (or freezes) the caller's arrays.

    Attributes:
        vertices: (n, 3) float64 vertex positions [m], C-contiguous, read-only.
        faces: (F, 3) int32 vertex indices per triangle, C-contiguous,
            read-only. Counter-clockwise seen from outside for the primitives.
        source: the mesh as its file has it (points split at seams,
            polygons, primvars) in terms of these vertices, or None where the
            vertices and triangles are the source (primitives).
    """

    vertices: np.ndarray
    faces: np.ndarray
    source: SourceTopology | None = None

    def __post_init__(self) -> None:
        vertices = np.array(self.vertices, dtype=np.float64, order="C", copy=True)
        faces_in = np.asarray(self.faces)
        if faces_in.size and not np.issubdtype(faces_in.dtype, np.integer):
            raise MeshError(f"TriMesh faces must be integers, got dtype {faces_in.dtype}")
        faces = np.array(faces_in, dtype=np.int32, order="C", copy=True)
        if faces.size == 0:
            faces = faces.reshape(0, 3)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise MeshError(f"TriMesh vertices must have shape (n, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise MeshError(f"TriMesh faces must have shape (F, 3), got {faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise MeshError(
                f"TriMesh faces reference vertex indices outside [0, {len(vertices)}): "
                f"min {faces.min()}, max {faces.max()}"
            )
        if self.source is not None:
            pv = self.source.point_vertex
            if len(pv) and (pv.min() < 0 or pv.max() >= len(vertices)):
                raise MeshError(f"TriMesh source points follow vertices outside [0, {len(vertices)})")
        vertices.flags.writeable = False
        faces.flags.writeable = False
        # The dataclass is frozen; this is the one place the fields are set.
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)

    @property
    def n_vertices(self) -> int:
        """Number of vertices (= shape-matching particles)."""
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        """Number of triangles."""
        return int(self.faces.shape[0])

    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounding box as a (2, 3) array [[min], [max]] [m]."""
        if self.n_vertices == 0:
            return np.zeros((2, 3))
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @cached_property
    def is_watertight(self) -> bool:
        """True if the surface is closed and consistently oriented.

        Every directed edge must occur exactly once and its reverse exactly once;
        this is what makes the signed volume meaningful. Duplicate vertices at
        the same position are not merged, so a seam of split vertices counts as
        an open boundary.
        """
        if self.n_faces == 0:
            return False
        f = self.faces.astype(np.int64)
        directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        n = np.int64(self.n_vertices)
        keys = directed[:, 0] * n + directed[:, 1]
        reverse = directed[:, 1] * n + directed[:, 0]
        unique_keys, counts = np.unique(keys, return_counts=True)
        if np.any(counts != 1) or np.any(directed[:, 0] == directed[:, 1]):
            return False
        return bool(np.all(np.isin(reverse, unique_keys, assume_unique=False)))

    @cached_property
    def volume(self) -> float:
        """Signed enclosed volume [m^3], positive for outward-facing winding.

        Only meaningful for a watertight mesh; computed by the divergence
        theorem as the sum of signed tetrahedra against the origin, after
        shifting to the centroid of the vertices to limit round-off.
        """
        if self.n_faces == 0:
            return 0.0
        v = self.vertices - self.vertices.mean(axis=0)
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    @cached_property
    def area(self) -> float:
        """Total surface area [m^2]."""
        if self.n_faces == 0:
            return 0.0
        v = self.vertices
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


# ---------------------------------------------------------------------------
# Primitive parameters


@dataclass(frozen=True)
class Param:
    """Specification of one primitive parameter, for validation by scene loaders.

    Attributes:
        default: Value used when the key is absent.
        kind: One of ``"length"`` (positive finite number [m]), ``"count"``
            (integer in ``[minimum, maximum]``), ``"extents"`` (three positive
            finite numbers [m]) or ``"count3"`` (one integer or three integers,
            each in ``[minimum, maximum]``).
        doc: One-line description, including the unit.
        minimum: Smallest allowed integer, for ``"count"`` and ``"count3"``.
        maximum: Largest allowed integer, or None for no bound.
    """

    default: Any
    kind: str
    doc: str
    minimum: int = 0
    maximum: int | None = None


def _length(default: float, doc: str) -> Param:
    return Param(default, "length", doc)


def _count(default: int, doc: str, minimum: int, maximum: int | None = None) -> Param:
    return Param(default, "count", doc, minimum, maximum)


PRIMITIVES: dict[str, dict[str, Param]] = {
    "icosphere": {
        "radius": _length(0.5, "sphere radius [m]"),
        # Each level quadruples the faces; 7 already gives 163842 particles.
        "subdivisions": _count(2, "icosahedron subdivision levels (1: 42 vertices, 3: 642)", 0, 7),
    },
    "uv_sphere": {
        "radius": _length(0.5, "sphere radius [m]"),
        "segments": _count(32, "vertices around each latitude ring", 3),
        "rings": _count(16, "latitude bands from pole to pole", 2),
    },
    "box": {
        "extents": Param((1.0, 1.0, 1.0), "extents", "edge lengths along x, y, z [m]"),
        "subdivisions": Param(1, "count3", "segments along x, y, z (one int for all three)", 1),
    },
    "capsule": {
        "radius": _length(0.25, "radius of the cylinder and the hemispherical caps [m]"),
        "height": _length(0.5, "length of the cylindrical part [m]; total length is height + 2 radius"),
        "segments": _count(32, "vertices around each ring", 3),
        "cap_rings": _count(8, "latitude bands per hemispherical cap", 1),
        "height_segments": _count(1, "bands along the cylindrical part", 1),
    },
    "cylinder": {
        "radius": _length(0.25, "cylinder radius [m]"),
        "height": _length(1.0, "total length along z [m]"),
        "segments": _count(32, "vertices around each ring", 3),
        "height_segments": _count(1, "bands along the height", 1),
    },
    "torus": {
        "major_radius": _length(0.35, "distance from the z axis to the centre of the tube [m]"),
        "minor_radius": _length(0.15, "tube radius [m], less than major_radius"),
        "major_segments": _count(32, "rings around the z axis", 3),
        "minor_segments": _count(16, "vertices around each ring of the tube", 3),
    },
}
"""Allowed parameters per primitive kind, with defaults. Treat as read-only."""


def _is_int(value: Any) -> bool:
    # bool is an Integral, but `subdivisions: true` in a scene file is a mistake.
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _check_length(name: str, value: Any) -> float:
    if not _is_real(value):
        raise MeshError(f"{name} must be a number [m], got {type(value).__name__} {value!r}")
    x = float(value)
    if not (math.isfinite(x) and x > 0.0):
        raise MeshError(f"{name} must be positive and finite [m], got {value!r}")
    return x


def _check_count(name: str, value: Any, spec: Param) -> int:
    if not _is_int(value):
        raise MeshError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    n = int(value)
    if n < spec.minimum or (spec.maximum is not None and n > spec.maximum):
        bound = f">= {spec.minimum}" if spec.maximum is None else f"in [{spec.minimum}, {spec.maximum}]"
        raise MeshError(f"{name} must be an integer {bound}, got {n}")
    return n


def _as_triple(name: str, value: Any, what: str) -> list[Any]:
    if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__len__"):
        raise MeshError(f"{name} must be a list of 3 {what}, got {type(value).__name__} {value!r}")
    items = list(value)
    if len(items) != 3:
        raise MeshError(f"{name} must be a list of 3 {what}, got {len(items)} items")
    return items


def _check_param(name: str, value: Any, spec: Param) -> Any:
    if spec.kind == "length":
        return _check_length(name, value)
    if spec.kind == "count":
        return _check_count(name, value, spec)
    if spec.kind == "extents":
        items = _as_triple(name, value, "lengths [m]")
        return tuple(_check_length(f"{name}[{i}]", x) for i, x in enumerate(items))
    if spec.kind == "count3":
        if _is_int(value):
            n = _check_count(name, value, spec)
            return (n, n, n)
        items = _as_triple(name, value, "integers")
        return tuple(_check_count(f"{name}[{i}]", x, spec) for i, x in enumerate(items))
    raise AssertionError(f"unknown parameter kind {spec.kind!r}")  # pragma: no cover


def make_primitive(kind: str, **params: Any) -> TriMesh:
    """Build a closed primitive mesh centred at the origin, Z up.

    See :data:`PRIMITIVES` for each kind's keys and defaults. Surfaces of
    revolution (``uv_sphere``, ``capsule``, ``cylinder``, ``torus``) have their
    axis along z, a single vertex at each pole or cap centre, and exactly
    ``segments`` vertices per ring.

    Args:
        kind: Primitive name, a key of :data:`PRIMITIVES`.
        **params: Parameters of that primitive; lengths in metres.

    Returns:
        A watertight mesh with outward winding (positive :attr:`TriMesh.volume`)
        and no duplicate or unreferenced vertices.

    Raises:
        MeshError: Unknown kind or key, wrong type, a non-positive or
            non-finite length, or a count out of range. The message names the
            offending key.
    """
    if kind not in PRIMITIVES:
        raise MeshError(f"unknown primitive {kind!r}; expected one of: {', '.join(sorted(PRIMITIVES))}")
    spec = PRIMITIVES[kind]
    unknown = sorted(set(params) - set(spec))
    if unknown:
        raise MeshError(f"{kind}: unknown parameter {unknown[0]!r}; allowed: {', '.join(sorted(spec))}")
    values = {key: _check_param(f"{kind}.{key}", params.get(key, p.default), p) for key, p in spec.items()}
    return _BUILDERS[kind](**values)


# ---------------------------------------------------------------------------
# Builders. Arguments are already validated.


def _icosphere(radius: float, subdivisions: int) -> TriMesh:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return TriMesh(np.asarray(m.vertices), np.asarray(m.faces))


def _revolve(profile: np.ndarray, segments: int, closed: bool = False) -> TriMesh:
    """Revolve an (r, z) profile about the z axis.

    Profile points with r == 0 (only allowed at the ends of an open profile)
    become single pole vertices, so the result has no duplicate vertices.
    The winding is outward when the profile runs counter-clockwise around the
    solid in the (r, z) plane (r to the right, z up), e.g. bottom to top.

    Args:
        profile: (m, 2) array of (r [m], z [m]).
        segments: Vertices per ring around the axis.
        closed: Whether the profile is a closed loop (torus); its last point
            must then not repeat the first.
    """
    r, z = profile[:, 0], profile[:, 1]
    bottom_pole = not closed and r[0] == 0.0
    top_pole = not closed and r[-1] == 0.0
    lo = 1 if bottom_pole else 0
    hi = len(profile) - 1 if top_pole else len(profile)
    n_rings = hi - lo

    phi = 2.0 * np.pi * np.arange(segments) / segments
    ring_xyz = np.empty((n_rings, segments, 3))
    ring_xyz[..., 0] = r[lo:hi, None] * np.cos(phi)
    ring_xyz[..., 1] = r[lo:hi, None] * np.sin(phi)
    ring_xyz[..., 2] = z[lo:hi, None]

    parts = []
    offset = 0
    if bottom_pole:
        parts.append(np.array([[0.0, 0.0, z[0]]]))
        offset = 1
    parts.append(ring_xyz.reshape(-1, 3))
    if top_pole:
        parts.append(np.array([[0.0, 0.0, z[-1]]]))
    vertices = np.concatenate(parts)

    ring = offset + np.arange(n_rings)[:, None] * segments + np.arange(segments)[None, :]
    nxt = np.roll(ring, -1, axis=1)  # next vertex around the same ring
    faces = []
    # Quads between consecutive rings; for a closed profile the last ring
    # wraps back to the first. Going around (+phi) then up the profile gives
    # an outward normal: e_phi x e_up = e_r on the outside.
    lower = ring if closed else ring[:-1]
    upper = np.roll(ring, -1, axis=0) if closed else ring[1:]
    lower_n = nxt if closed else nxt[:-1]
    upper_n = np.roll(nxt, -1, axis=0) if closed else nxt[1:]
    faces.append(np.stack([lower, lower_n, upper_n], axis=-1).reshape(-1, 3))
    faces.append(np.stack([lower, upper_n, upper], axis=-1).reshape(-1, 3))
    if bottom_pole:
        faces.append(np.stack([np.zeros(segments, int), nxt[0], ring[0]], axis=-1))
    if top_pole:
        pole = np.full(segments, len(vertices) - 1)
        faces.append(np.stack([ring[-1], nxt[-1], pole], axis=-1))
    return TriMesh(vertices, np.concatenate(faces))


def _uv_sphere(radius: float, segments: int, rings: int) -> TriMesh:
    theta = np.linspace(0.0, np.pi, rings + 1)
    profile = np.column_stack([np.sin(theta), -np.cos(theta)]) * radius
    # sin(pi) is 1e-16, not 0: force exact poles so they collapse to one vertex.
    profile[[0, -1], 0] = 0.0
    return _revolve(profile, segments)


def _cylinder(radius: float, height: float, segments: int, height_segments: int) -> TriMesh:
    h = 0.5 * height
    z = np.linspace(-h, h, height_segments + 1)
    profile = np.concatenate([[[0.0, -h]], np.column_stack([np.full_like(z, radius), z]), [[0.0, h]]])
    return _revolve(profile, segments)


def _capsule(radius: float, height: float, segments: int, cap_rings: int, height_segments: int) -> TriMesh:
    h = 0.5 * height
    theta = np.linspace(-0.5 * np.pi, 0.0, cap_rings + 1)  # south pole to equator
    bottom = np.column_stack([np.cos(theta), np.sin(theta)]) * radius + [0.0, -h]
    bottom[0, 0] = 0.0
    top = bottom[::-1] * [1.0, -1.0]
    z_mid = np.linspace(-h, h, height_segments + 1)[1:-1]
    middle = np.column_stack([np.full_like(z_mid, radius), z_mid])
    return _revolve(np.concatenate([bottom, middle, top]), segments)


def _torus(major_radius: float, minor_radius: float, major_segments: int, minor_segments: int) -> TriMesh:
    if minor_radius >= major_radius:
        raise MeshError(
            f"torus.minor_radius ({minor_radius!r} m) must be less than "
            f"torus.major_radius ({major_radius!r} m), or the tube self-intersects"
        )
    # Start at the outer equator and go up: the tube's outside is then on the
    # same side as for the open profiles, giving outward winding.
    theta = 2.0 * np.pi * np.arange(minor_segments) / minor_segments
    profile = np.column_stack([major_radius + minor_radius * np.cos(theta), minor_radius * np.sin(theta)])
    return _revolve(profile, major_segments, closed=True)


def _box(extents: tuple[float, float, float], subdivisions: tuple[int, int, int]) -> TriMesh:
    counts = np.array(subdivisions)
    # Index the full (nx+1, ny+1, nz+1) lattice and keep only its surface
    # points, so edge and corner vertices are shared between faces for free.
    shape = tuple(counts + 1)
    ii, jj, kk = np.meshgrid(*(np.arange(s) for s in shape), indexing="ij")
    on_surface = (ii == 0) | (ii == counts[0]) | (jj == 0) | (jj == counts[1]) | (kk == 0) | (kk == counts[2])
    index = np.full(shape, -1, dtype=np.int64)
    index[on_surface] = np.arange(int(on_surface.sum()))
    axes = [np.linspace(-0.5 * e, 0.5 * e, n + 1) for e, n in zip(extents, counts, strict=True)]
    vertices = np.column_stack([axes[0][ii[on_surface]], axes[1][jj[on_surface]], axes[2][kk[on_surface]]])

    faces = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for side in (0, counts[a]):
            # Grid on this face indexed [u along b, v along c]. With (b, c)
            # cyclic after a, e_b x e_c = +e_a: outward on the max side, so the
            # min side takes the reversed winding.
            sl = [slice(None)] * 3
            sl[a] = side
            grid = index[tuple(sl)]
            if b > c:  # index[...] keeps axis order, so put b first
                grid = grid.T
            p00, p10 = grid[:-1, :-1], grid[1:, :-1]
            p11, p01 = grid[1:, 1:], grid[:-1, 1:]
            tri = np.concatenate(
                [np.stack([p00, p10, p11], -1).reshape(-1, 3), np.stack([p00, p11, p01], -1).reshape(-1, 3)]
            )
            faces.append(tri if side else tri[:, ::-1])
    return TriMesh(vertices, np.concatenate(faces))


_BUILDERS: dict[str, Callable[..., TriMesh]] = {
    "icosphere": _icosphere,
    "uv_sphere": _uv_sphere,
    "box": _box,
    "capsule": _capsule,
    "cylinder": _cylinder,
    "torus": _torus,
}


# ---------------------------------------------------------------------------
# Welding polygon meshes


def _corner_reversal(counts: np.ndarray) -> np.ndarray:
    """Corner permutation that reverses every face's winding, keeping its first corner."""
    starts = np.cumsum(counts) - counts
    face = np.repeat(np.arange(len(counts)), counts)
    k = np.arange(int(counts.sum())) - starts[face]
    return starts[face] + np.where(k == 0, 0, counts[face] - k)


def _fan(counts: np.ndarray) -> np.ndarray:
    """Corner indices (T, 3) of the fan triangulation (0, j, j + 1) of every face."""
    starts = np.cumsum(counts) - counts
    n_tri = counts - 2
    face = np.repeat(np.arange(len(counts)), n_tri)
    j = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    s = starts[face]
    return np.stack([s, s + j, s + j + 1], axis=1)


def _nearest(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Index of the nearest of ``targets`` for each point (0 for a non-finite point)."""
    out = np.zeros(len(points), dtype=np.int64)
    finite = np.flatnonzero(np.isfinite(points).all(axis=1))
    chunk = max(1, 4_000_000 // max(1, len(targets)))
    for s in range(0, len(finite), chunk):
        idx = finite[s : s + chunk]
        d = ((points[idx, None, :] - targets[None, :, :]) ** 2).sum(axis=2)
        out[idx] = d.argmin(axis=1)
    return out


def weld_polygons(
    points,
    face_vertex_counts,
    face_vertex_indices,
    *,
    primvars: tuple[Primvar, ...] = (),
    usd: UsdPrimRef | None = None,
    reverse_winding: bool = False,
    hole_faces=None,
) -> TriMesh:
    """The simulated mesh of a polygon mesh, and its source topology.

    Points at exactly the same position (UV or normal seams) become one
    simulated vertex; polygons are fan-triangulated (corners 0, j, j + 1) for
    the simulation; triangles that welding made degenerate are dropped.
    Simulated vertices follow the order of the first point at each position.
    Points that no face uses are not simulated; in the source they follow the
    nearest simulated vertex, so the source keeps every point.

    Args:
        points: source points [m], (P, 3) in the simulation's frame.
        face_vertex_counts: corners per face, each >= 3, [F].
        face_vertex_indices: source point per corner, [sum of counts].
        primvars: the source's primvars (faceVarying ones are per corner in
            the input order).
        usd: the source prim of a mesh read from USD; such a mesh always has a source.
        reverse_winding: the faces are wound clockwise seen from outside
            (USD ``leftHanded``, or a mirroring transform): every face's
            corners are reversed (first corner kept), faceVarying primvars
            with them, in the source as well as the simulation.
        hole_faces: indices of faces that are holes: kept in the source, not simulated.

    Returns:
        The mesh; its ``source`` is None when the simulated mesh is the source
        itself (no welding, no unused points, triangles only, no primvars,
        not from USD). The source's faces are counter-clockwise seen from
        outside in the simulation's frame.

    Raises:
        MeshError: a face with fewer than 3 corners, counts and indices that
            disagree, an index outside the points, no face to simulate, or a
            used point with non-finite coordinates. The message has no file
            name; callers add it.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(face_vertex_counts, dtype=np.int64).ravel()
    indices = np.asarray(face_vertex_indices, dtype=np.int64).ravel()
    n_points = len(pts)
    if counts.size and counts.min() < 3:
        bad = int(np.flatnonzero(counts < 3)[0])
        raise MeshError(f"has a face with {int(counts[bad])} corners (face {bad}); faces need >= 3")
    if int(counts.sum()) != len(indices):
        raise MeshError(
            f"face corner counts add up to {int(counts.sum())} but there are {len(indices)} indices"
        )
    if indices.size and (indices.min() < 0 or indices.max() >= n_points):
        raise MeshError(
            f"has faces referencing missing vertices (index {int(indices.max())}, {n_points} vertices)"
        )
    if reverse_winding and counts.size:
        perm = _corner_reversal(counts)
        indices = indices[perm]
        primvars = tuple(_permute_corners(p, perm) for p in primvars)

    simulated = np.ones(len(counts), dtype=bool)
    if hole_faces is not None and len(hole_faces):
        holes = np.asarray(hole_faces, dtype=np.int64)
        simulated[holes[(holes >= 0) & (holes < len(counts))]] = False
    corners = _fan(counts)
    if not simulated.all():
        corners = corners[np.repeat(simulated, counts - 2)]
    tri_points = indices[corners] if len(corners) else np.zeros((0, 3), dtype=np.int64)

    used = np.unique(tri_points)
    used_pos = pts[used] + 0.0  # + 0.0 makes -0.0 into 0.0
    if not np.isfinite(used_pos).all():
        bad = int((~np.isfinite(used_pos)).any(axis=1).sum())
        noun = "vertex" if bad == 1 else "vertices"
        raise MeshError(f"has {bad} {noun} with non-finite coordinates")
    point_vertex = np.full(n_points, -1, dtype=np.int64)
    if len(used):
        _, first, inverse = np.unique(used_pos, axis=0, return_index=True, return_inverse=True)
        # np.unique sorts; renumber by first occurrence to keep the file's order.
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        vertices = used_pos[first[order]]
        point_vertex[used] = rank[inverse.reshape(-1)]
    else:
        vertices = np.zeros((0, 3))
    tri = point_vertex[tri_points]
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 2] != tri[:, 0])]
    if len(tri) == 0:
        raise MeshError("has no faces to simulate" if len(counts) else "has no faces")
    alive = np.zeros(len(vertices), dtype=bool)
    alive[tri.ravel()] = True
    if not alive.all():  # every triangle of some vertex was degenerate
        remap = np.cumsum(alive) - 1
        vertices, tri = vertices[alive], remap[tri]
        point_vertex = np.where(point_vertex >= 0, np.where(alive[point_vertex], remap[point_vertex], -1), -1)
    orphans = np.flatnonzero(point_vertex < 0)
    if len(orphans):
        point_vertex[orphans] = _nearest(pts[orphans], vertices)

    identity = (
        usd is None
        and not primvars
        and bool(np.all(counts == 3))
        and len(vertices) == n_points
        and np.array_equal(point_vertex, np.arange(n_points))
        and np.array_equal(tri, indices.reshape(-1, 3))
    )
    source = None
    if not identity:
        source = SourceTopology(
            face_vertex_counts=_frozen(counts, np.int32),
            face_vertex_indices=_frozen(indices, np.int32),
            point_vertex=_frozen(point_vertex, np.int32),
            primvars=tuple(primvars),
            usd=usd,
        )
    return TriMesh(vertices, tri, source)


def _frozen(a, dtype) -> np.ndarray:
    out = np.array(a, dtype=dtype, order="C", copy=True)
    out.flags.writeable = False
    return out


def _permute_corners(p: Primvar, perm: np.ndarray) -> Primvar:
    if p.interpolation != "faceVarying":
        return p
    if p.indices is not None:
        return Primvar(p.name, p.type_name, p.values, p.interpolation, _frozen(p.indices[perm], np.int32))
    values = np.asarray(p.values)
    return Primvar(p.name, p.type_name, _frozen(values[perm], values.dtype), p.interpolation)


# ---------------------------------------------------------------------------
# OBJ

# Statements of the OBJ format that say nothing about a polygon mesh's
# geometry (groups, materials, smoothing, free-form surfaces, display).
_OBJ_IGNORED = frozenset(
    "o g s mg usemtl mtllib usemap maplib l p vp cstype deg bmat step curv curv2 surf parm trim "
    "hole scrv sp end con bevel c_interp d_interp lod shadow_obj trace_obj ctech stech".split()
)


def _obj_index(token: str, count: int, what: str, where: str) -> int:
    try:
        i = int(token)
    except ValueError:
        raise MeshError(f"{where}: {what} index {token!r} is not an integer") from None
    if i == 0:
        raise MeshError(f"{where}: {what} index 0 (OBJ indices start at 1; negative ones count back)")
    if i < 0:
        if -i > count:
            raise MeshError(f"{where}: {what} index {i} reaches before the first of {count}")
        return count + i
    return i - 1


def _read_obj(path: Path) -> TriMesh:
    """An OBJ file's polygon mesh, welded (see :func:`load_mesh`)."""
    try:
        text = path.read_bytes().decode("utf-8", errors="replace")
    except OSError as exc:
        raise MeshError(f"cannot read mesh file {path}: {_one_line(exc)}") from exc
    v: list[list[float]] = []
    vt: list[list[float]] = []
    vn: list[list[float]] = []
    counts: list[int] = []
    corner_v: list[int] = []
    corner_vt: list[int] = []
    corner_vn: list[int] = []
    colours = True
    lines = text.split("\n")
    n = 0
    while n < len(lines):
        start = n + 1
        line = lines[n].rstrip("\r")
        n += 1
        while line.endswith("\\") and n < len(lines):  # a continued line
            line = line[:-1] + " " + lines[n].rstrip("\r")
            n += 1
        line = line.split("#", 1)[0]
        tokens = line.split()
        if not tokens:
            continue
        key, args = tokens[0], tokens[1:]
        where = f"{path}, line {start}"
        if key in ("v", "vt", "vn"):
            need = {"v": 3, "vt": 1, "vn": 3}[key]
            try:
                numbers = [float(x) for x in args]
            except ValueError:
                raise MeshError(f"{where}: {key} needs numbers, got {line.strip()!r}") from None
            if len(numbers) < need:
                raise MeshError(f"{where}: {key} needs at least {need} numbers, got {len(numbers)}")
            if key == "v":
                colours = colours and len(numbers) == 6
                v.append(numbers[:6] if len(numbers) == 6 else numbers[:3])
            elif key == "vt":
                vt.append([*numbers, 0.0][:2])
            else:
                vn.append(numbers[:3])
        elif key == "f":
            if len(args) < 3:
                raise MeshError(f"{where}: a face needs at least 3 corners, got {len(args)}")
            for corner in args:
                parts = corner.split("/")
                if len(parts) > 3 or not parts[0]:
                    raise MeshError(f"{where}: bad face corner {corner!r} (v, v/vt, v//vn or v/vt/vn)")
                corner_v.append(_obj_index(parts[0], len(v), "vertex", where))
                has_vt = len(parts) > 1 and parts[1] != ""
                has_vn = len(parts) > 2 and parts[2] != ""
                corner_vt.append(_obj_index(parts[1], len(vt), "texture coordinate", where) if has_vt else -1)
                corner_vn.append(_obj_index(parts[2], len(vn), "normal", where) if has_vn else -1)
            counts.append(len(args))
        elif key not in _OBJ_IGNORED:
            shown = key if len(key) <= 20 else key[:17] + "..."
            raise MeshError(f"{where}: unknown OBJ statement {shown!r}")

    if not counts:
        raise MeshError(f"mesh file has no triangle faces (found {len(v)} vertices and 0 faces): {path}")
    cv = np.asarray(corner_v, dtype=np.int64)
    if cv.max() >= len(v):
        raise MeshError(
            f"mesh file has faces referencing missing vertices ({int(cv.max()) + 1} of {len(v)}): {path}"
        )
    points = np.asarray([p[:3] for p in v], dtype=np.float64)
    primvars = []
    for name, type_name, values, idx in (
        ("st", "texCoord2f[]", vt, corner_vt),
        ("normals", "normal3f[]", vn, corner_vn),
    ):
        ix = np.asarray(idx, dtype=np.int64)
        if values and ix.min() >= 0:  # every corner has one; else leave it out
            if ix.max() >= len(values):
                raise MeshError(
                    f"mesh file has faces referencing missing {name} "
                    f"({int(ix.max()) + 1} of {len(values)}): {path}"
                )
            primvars.append(
                Primvar(name, type_name, _frozen(values, np.float32), "faceVarying", _frozen(ix, np.int32))
            )
    if colours and v:
        primvars.append(
            Primvar("displayColor", "color3f[]", _frozen([p[3:] for p in v], np.float32), "vertex")
        )
    try:
        return weld_polygons(points, counts, cv, primvars=tuple(primvars))
    except MeshError as exc:
        raise MeshError(f"mesh file {exc}: {path}") from None


# ---------------------------------------------------------------------------
# Loading

# Formats that store a triangle soup with no vertex indexing, where "the file's
# vertices" are just triangle corners repeated once per incident face.
_SOUP_FORMATS = {".stl"}

# Read by shapematch_warp.usd_source, not here.
USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _describe(geometry: Any) -> str:
    vertices = getattr(geometry, "vertices", None)
    n = 0 if vertices is None else len(vertices)
    if hasattr(geometry, "faces"):
        return f"a mesh with {n} vertices and 0 faces"
    name = type(geometry).__name__
    return f"a {name} with {n} vertices" if vertices is not None else f"a {name}"


def load_mesh(path: str | os.PathLike[str]) -> TriMesh:
    """Load a mesh file: the simulated (welded, triangulated) mesh and its source topology.

    Coordinates are taken as metres, unscaled. Points at exactly the same
    position (split at UV or normal seams) are simulated once; polygons are
    fan-triangulated for the simulation only; unreferenced points are not
    simulated. The mesh's ``source`` keeps the file's own points, faces and
    primvars (see :func:`weld_polygons`), so the output matches the file point
    for point; it is None where the file's points and triangles are simulated
    as they are.

    - OBJ is read by this module: ``v`` (with ``x y z r g b`` colours, when
      every ``v`` has them, as a vertex ``displayColor``), ``vt`` and ``vn``
      (as indexed faceVarying primvars ``st``, ``texCoord2f[]``, and
      ``normals``, ``normal3f[]``, when every face corner has one), and ``f``
      with ``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn`` corners (negative indices
      count back), polygons of any size. Groups, materials, smoothing, lines
      and points are ignored.
    - STL, a triangle soup, has its bit-identical corners merged; no source.
    - Every other format goes through trimesh: multi-geometry scenes (glTF)
      are flattened with their node transforms applied and concatenated;
      the source is trimesh's vertices and triangles, with ``visual.uv`` as
      a vertex primvar ``st`` when every part has one.
    - USD files are refused: they are read by
      :func:`shapematch_warp.usd_source.read_usd_meshes` (in scene files
      ``mesh = { usd = ..., prim = ... }``).

    Args:
        path: Mesh file path.

    Returns:
        The mesh; simulated vertices follow the file's order of first use.

    Raises:
        MeshError: The file does not exist, cannot be read or parsed (OBJ:
            with its line number), holds no geometry or no faces (e.g. a point
            cloud), has faces that reference missing vertices, or has
            non-finite coordinates on a used vertex. The message is one line
            and contains the path.
    """
    path = Path(os.fspath(path))
    if not path.exists():
        raise MeshError(f"mesh file not found: {path}")
    if not path.is_file():
        raise MeshError(f"mesh path is not a file: {path}")
    suffix = path.suffix.lower()
    if suffix in USD_SUFFIXES:
        raise MeshError(f"USD files are read by prim, with mesh = {{ usd = ..., prim = ... }}: {path}")
    if suffix == ".obj":
        return _read_obj(path)

    import trimesh

    try:
        # process=False: trimesh would otherwise merge vertices by tolerance
        # and drop faces it considers degenerate, changing the particle set.
        loaded = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises anything from IndexError to ImportError
        raise MeshError(f"cannot read mesh file {path}: {_one_line(exc)}") from exc

    if isinstance(loaded, trimesh.Scene):
        if len(loaded.geometry) == 0:
            raise MeshError(f"mesh file contains no geometry: {path}")
        try:
            geometries = loaded.dump()  # copies with node transforms applied
        except Exception as exc:
            raise MeshError(f"cannot flatten scene in mesh file {path}: {_one_line(exc)}") from exc
    else:
        geometries = [loaded]
    meshes = [g for g in geometries if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
    if not meshes:
        found = ", ".join(sorted({_describe(g) for g in geometries}))
        raise MeshError(f"mesh file has no triangle faces (found {found}): {path}")

    vertex_parts, face_parts, uv_parts, offset = [], [], [], 0
    for m in meshes:
        v = np.asarray(m.vertices, dtype=np.float64)
        f = np.asarray(m.faces, dtype=np.int64)
        if f.min() < 0 or f.max() >= len(v):
            raise MeshError(f"mesh file has faces referencing missing vertices: {path}")
        uv = getattr(m.visual, "uv", None)
        uv_parts.append(None if uv is None or len(uv) != len(v) else np.asarray(uv, dtype=np.float64)[:, :2])
        vertex_parts.append(v)
        face_parts.append(f + offset)
        offset += len(v)
    vertices = np.concatenate(vertex_parts)
    faces = np.concatenate(face_parts)
    primvars: tuple[Primvar, ...] = ()
    if all(uv is not None for uv in uv_parts):
        primvars = (Primvar("st", "texCoord2f[]", _frozen(np.concatenate(uv_parts), np.float32), "vertex"),)
    try:
        mesh = weld_polygons(vertices, np.full(len(faces), 3), faces, primvars=primvars)
    except MeshError as exc:
        raise MeshError(f"mesh file {exc}: {path}") from None
    if suffix in _SOUP_FORMATS:
        # Exact merge only: a tolerance could fuse distinct nearby particles.
        return TriMesh(mesh.vertices, mesh.faces)
    return mesh

"""Source topology: how a simulated mesh maps back to the mesh it was read from.

Shape matching simulates one particle per distinct position, but a mesh from a
DCC tool splits its points at UV and normal seams and has polygons, not
triangles. A :class:`SourceTopology` keeps the source's own points, face
counts, face indices and primvars beside the simulated (welded, triangulated)
mesh, so the output has exactly the source's points: source point ``p``
follows simulated vertex ``point_vertex[p]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["INTERPOLATIONS", "Primvar", "SourceTopology", "UsdPrimRef"]

INTERPOLATIONS = ("constant", "uniform", "varying", "vertex", "faceVarying")
"""USD primvar interpolations: one value, per face, per point (varying, vertex), per face corner."""


@dataclass(frozen=True, eq=False)
class Primvar:
    """A primvar of the source mesh, carried into the output as authored.

    Attributes:
        name: primvar name, e.g. ``"st"`` or ``"displayColor"``; ``"normals"``
            is the mesh's normals (recomputed per frame with this interpolation).
        type_name: USD value type, e.g. ``"texCoord2f[]"``, ``"color3f[]"``, ``"normal3f[]"``.
        values: array of values, shape [N, k] (or [N] for scalars).
        interpolation: one of :data:`INTERPOLATIONS`.
        indices: int32 [M] indices into ``values`` (an indexed primvar), or None.
    """

    name: str
    type_name: str
    values: np.ndarray
    interpolation: str
    indices: np.ndarray | None = None


@dataclass(frozen=True)
class UsdPrimRef:
    """Where a mesh came from in a USD layout (for animation layers of ``over`` opinions).

    Attributes:
        file: the layout file, absolute.
        prim: the Mesh prim's path in it.
        up_axis: the layout's up axis, ``"Y"`` or ``"Z"``.
        meters_per_unit: the layout's length unit [m].
    """

    file: str
    prim: str
    up_axis: str = "Z"
    meters_per_unit: float = 1.0


@dataclass(frozen=True, eq=False)
class SourceTopology:
    """The source mesh's points and faces, in terms of the simulated vertices.

    Attributes:
        face_vertex_counts: corners of each source face (polygons), int32 [F].
        face_vertex_indices: source point of each corner, int32 [sum of counts].
        point_vertex: the simulated vertex each source point follows, int32 [P].
        primvars: the source's primvars to carry (UVs, colours, normals).
        usd: the source prim, for meshes read from USD; else None.
    """

    face_vertex_counts: np.ndarray
    face_vertex_indices: np.ndarray
    point_vertex: np.ndarray
    primvars: tuple[Primvar, ...] = ()
    usd: UsdPrimRef | None = None

    @property
    def point_count(self) -> int:
        """Number of source points (what the output has)."""
        return len(self.point_vertex)

    def primvar(self, name: str) -> Primvar | None:
        """The primvar called ``name``, or None."""
        return next((p for p in self.primvars if p.name == name), None)

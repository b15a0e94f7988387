"""Signed distance grids of rest meshes, for object-object contact in rest frames.

Object-object contact works in each object's rest frame: a vertex of object A
near object B is mapped into B's rest coordinates by B's current
shape-matching transform and looked up in a grid precomputed here from B's
rest mesh. :func:`build_sdf` samples the signed distance and the closest rest
face at the nodes of a regular grid; :func:`pack_grids` concatenates the
grids of many objects for one kernel; :func:`sdf_funcs` gives the Warp
function that interpolates a (packed) grid inside a kernel.

Grid layout: node ``(i, j, k)`` sits at ``origin + cell * (i, j, k)`` and has
flat index ``i + nx * (j + ny * k)`` (x fastest), plus the grid's offset in a
packed array.
"""

import itertools
import math
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import warp as wp

from .kernels.sdf import FAR, sdf_build_kernel, sdf_funcs

__all__ = ["FAR", "PackedGrids", "SdfGrid", "build_sdf", "grid_layout", "pack_grids", "sdf_funcs"]

# Default margin around the mesh bounding box, as a fraction of its largest
# extent: a physical band (not a number of cells) so that the contact range
# does not shrink when the resolution is raised.
DEFAULT_MARGIN_FRACTION = 0.1


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class SdfGrid:
    """Signed distance to a closed rest mesh on a regular grid, with the closest rest face per node.

    The constructor copies its inputs into fresh read-only arrays of the
    documented dtypes and checks their shapes.

    Attributes:
        origin: (3,) float64, position of the lower corner node (0, 0, 0) [m].
        cell: node spacing [m], the same along all axes (cubic cells).
        dims: (nx, ny, nz) node counts, each >= 2.
        distance: float32 array [nx*ny*nz], index ``i + nx*(j + ny*k)``: signed
            distance from the node to the surface [m], negative inside.
        face: int32 array [nx*ny*nz, 3], same index: the three vertex indices
            of the mesh face closest to the node (ties: any one of them).
    """

    origin: np.ndarray
    cell: float
    dims: tuple[int, int, int]
    distance: np.ndarray
    face: np.ndarray

    def __post_init__(self) -> None:
        origin = np.array(self.origin, dtype=np.float64).reshape(3)
        dims = tuple(int(n) for n in self.dims)
        cell = float(self.cell)
        if len(dims) != 3 or min(dims) < 2:
            raise ValueError(f"SdfGrid dims must be three node counts >= 2, got {self.dims}")
        if not (math.isfinite(cell) and cell > 0.0):
            raise ValueError(f"SdfGrid cell must be a positive finite length [m], got {self.cell!r}")
        n = dims[0] * dims[1] * dims[2]
        distance = np.array(self.distance, dtype=np.float32).reshape(-1)
        face = np.array(self.face, dtype=np.int32).reshape(-1, 3)
        if distance.size != n or face.shape[0] != n:
            raise ValueError(
                f"SdfGrid with dims {dims} needs {n} distances and closest faces, "
                f"got {distance.size} and {face.shape[0]}"
            )
        # Frozen dataclass: the one place the fields are set.
        object.__setattr__(self, "origin", _read_only(origin))
        object.__setattr__(self, "cell", cell)
        object.__setattr__(self, "dims", dims)
        object.__setattr__(self, "distance", _read_only(distance))
        object.__setattr__(self, "face", _read_only(face))

    @property
    def n_nodes(self) -> int:
        """Number of grid nodes, nx * ny * nz."""
        return self.dims[0] * self.dims[1] * self.dims[2]

    @property
    def upper(self) -> np.ndarray:
        """(3,) float64, position of the upper corner node (nx-1, ny-1, nz-1) [m]."""
        return self.origin + self.cell * (np.array(self.dims, dtype=np.float64) - 1.0)

    def node_positions(self) -> np.ndarray:
        """(nx*ny*nz, 3) float64 node positions [m], in flat-index order."""
        nx, ny, nz = self.dims
        k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
        ijk = np.column_stack([i.ravel(), j.ravel(), k.ravel()]).astype(np.float64)
        return self.origin + self.cell * ijk


def _chunks(n: int, parts: int) -> list[tuple[int, int]]:
    """(first, count) of ``parts`` nearly equal, non-empty ranges covering range(n)."""
    parts = max(1, min(parts, n))
    bounds = [n * p // parts for p in range(parts + 1)]
    return [(a, b - a) for a, b in itertools.pairwise(bounds)]


def grid_layout(
    lower: np.ndarray, upper: np.ndarray, resolution: int, margin: float
) -> tuple[np.ndarray, float, tuple[int, int, int]]:
    """Origin [m], cell [m] and node counts of a grid around the box [lower, upper].

    The longest axis of the box grown by ``margin`` on every side gets exactly
    ``resolution`` nodes; the others get the fewest cubic cells that still
    cover their side (so their margin is at least ``margin``), with at least 2
    nodes, and are centred on the box.

    Args:
        lower: (3,) lower box corner [m].
        upper: (3,) upper box corner [m].
        resolution: nodes along the longest axis, >= 2.
        margin: padding on every side [m], >= 0.

    Returns:
        (origin, cell, dims).
    """
    size = (np.asarray(upper, np.float64) - np.asarray(lower, np.float64)) + 2.0 * margin
    longest = float(size.max())
    if not longest > 0.0:
        raise ValueError("the mesh has zero extent and margin 0: no grid to build")
    cell = longest / (resolution - 1)
    # The small tolerance keeps an axis as long as the longest one (up to
    # round-off) at exactly `resolution` nodes instead of one more.
    counts = np.maximum(2, np.ceil(size / cell - 1e-9).astype(np.int64) + 1)
    counts[int(np.argmax(size))] = resolution
    center = 0.5 * (np.asarray(lower, np.float64) + np.asarray(upper, np.float64))
    origin = center - 0.5 * cell * (counts - 1)
    return origin, cell, (int(counts[0]), int(counts[1]), int(counts[2]))


def build_sdf(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    resolution: int = 32,
    margin: float | None = None,
    device: str = "cpu",
) -> SdfGrid:
    """Samples the signed distance to a rest mesh, and its closest face, on a regular grid.

    The grid covers the mesh bounding box plus ``margin`` on every side (see
    :func:`grid_layout`). Per node, on the Warp ``device``:

    - distance: ``|p - c|`` with ``c`` the closest point of the surface
      (``wp.mesh_query_point_sign_winding_number`` on a ``wp.Mesh``), negative
      where the generalised winding number is above 1/2. For a closed,
      consistently wound mesh that is exactly "inside"; for a mesh with small
      holes or cracks the winding number still varies smoothly and gives a
      usable inside/outside away from the gaps; an open sheet has no inside
      and gets an arbitrary sign near its rim.
    - closest face: the face of that closest point (its three vertex
      indices), so that a contact at a point near the node can be shared
      among the face's vertices by the point's barycentric weights.

    Computed in float32 (what ``wp.Mesh`` holds) about the bounding-box centre,
    so a mesh far from the origin loses no precision.

    Args:
        vertices: (n, 3) rest vertex positions [m].
        faces: (F, 3) vertex indices per triangle, F >= 1, wound
            counter-clockwise seen from outside (clockwise flips the sign).
        resolution: nodes along the longest axis of the grid, >= 2; cells are
            cubic, so shorter axes get proportionally fewer (at least 2).
        margin: padding around the bounding box on every side [m], >= 0.
            Default: 10% of the largest bounding-box extent. Outside the grid
            :func:`sdf_funcs`' ``sample`` reports no contact, so this is the
            farthest a point outside the surface is seen.
        device: Warp device to compute on.

    Returns:
        The :class:`SdfGrid`, in the coordinates of ``vertices``.

    Raises:
        ValueError: on malformed input (shapes, non-finite values, indices out
            of range, resolution < 2, negative margin, zero extent with zero margin).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices must have shape (n, 3) with n >= 1, got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices must be finite")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integers of shape (F, 3) with F >= 1, got {f.dtype} {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces reference vertices outside [0, {len(v)}): min {f.min()}, max {f.max()}")
    if isinstance(resolution, bool) or int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution!r}")
    resolution = int(resolution)
    lower, upper = v.min(axis=0), v.max(axis=0)
    if margin is None:
        margin = DEFAULT_MARGIN_FRACTION * float((upper - lower).max())
    margin = float(margin)
    if not (math.isfinite(margin) and margin >= 0.0):
        raise ValueError(f"margin must be a finite length >= 0 [m], got {margin!r}")

    origin, cell, dims = grid_layout(lower, upper, resolution, margin)
    n_nodes = dims[0] * dims[1] * dims[2]
    if n_nodes >= 2**31:
        raise ValueError(f"grid of {dims} nodes is too large for int32 indices")

    # Shift to the box centre in float64 before rounding to float32.
    center = 0.5 * (lower + upper)
    with wp.ScopedDevice(device):
        points = wp.array((v - center).astype(np.float32), dtype=wp.vec3)
        indices = wp.array(f.astype(np.int32).reshape(-1), dtype=wp.int32)
        mesh = wp.Mesh(points=points, indices=indices, support_winding_number=True)
        distance = wp.empty(n_nodes, dtype=wp.float32)
        face = wp.empty(n_nodes, dtype=wp.vec3i)
        diagonal = cell * float(np.linalg.norm(np.array(dims) - 1.0))
        inputs = [
            mesh.id,
            indices,
            wp.vec3(*(origin - center)),
            cell,
            dims[0],
            dims[1],
            # Beyond the farthest node-to-surface distance, so every node gets a result.
            2.0 * diagonal + 1.0,
        ]
        # A CPU launch runs on one core; split the nodes into one chunk per
        # core, recorded here and run from threads (Warp releases the GIL
        # while a CPU kernel runs), as the solver does with its shards.
        chunks = _chunks(n_nodes, (os.cpu_count() or 1) if wp.get_device().is_cpu else 1)
        launches = [
            wp.launch(
                sdf_build_kernel,
                dim=count,
                inputs=[*inputs, first],
                outputs=[distance, face],
                record_cmd=True,
            )
            for first, count in chunks
        ]
        if len(launches) > 1:
            with ThreadPoolExecutor(len(launches) - 1) as pool:
                futures = [pool.submit(launch.launch) for launch in launches[1:]]
                launches[0].launch()
                for future in futures:
                    future.result()
        else:
            launches[0].launch()
        distance_np = distance.numpy()
        face_np = face.numpy()
    if np.any(face_np < 0):
        # Only if every face is degenerate (Warp's query skips those).
        raise ValueError("no closest face found: the mesh has only degenerate triangles")
    return SdfGrid(origin, cell, dims, distance_np, face_np)


@dataclass(frozen=True, eq=False)
class PackedGrids:
    """Several :class:`SdfGrid` concatenated into flat arrays for one kernel.

    Grid g owns the flat entries ``offset[g] : offset[g] + count[g]`` of
    ``distance`` and ``face``; within them, node (i, j, k) is at
    ``offset[g] + i + nx*(j + ny*k)`` with ``(nx, ny, nz) = dims[g]``. The
    ``face`` entries are vertex indices local to each grid's mesh: add the
    object's first particle index to address a model's particles. Arrays are
    numpy, read-only; the solver makes the ``wp.array`` s (``origin`` as vec3,
    ``dims`` as ``wp.vec3i``).

    Attributes:
        origin: (G, 3) float64 lower corner node per grid [m].
        cell: (G,) float64 node spacing per grid [m].
        dims: (G, 3) int32 node counts per grid.
        offset: (G,) int32 flat index of each grid's node (0, 0, 0).
        count: (G,) int32 nodes per grid, nx*ny*nz.
        distance: (N,) float32 signed distances of all grids [m], N = sum(count).
        face: (N, 3) int32 vertices of the closest mesh face of all grids' nodes.
    """

    origin: np.ndarray
    cell: np.ndarray
    dims: np.ndarray
    offset: np.ndarray
    count: np.ndarray
    distance: np.ndarray
    face: np.ndarray

    @property
    def n_grids(self) -> int:
        """Number of grids G."""
        return int(self.cell.shape[0])


def pack_grids(grids: Sequence[SdfGrid]) -> PackedGrids:
    """Concatenates grids into flat arrays, in the given order (grid g is entry g).

    Args:
        grids: the grids; may be empty (zero-length arrays).

    Returns:
        The :class:`PackedGrids`.

    Raises:
        ValueError: if the total node count does not fit int32 indices.
    """
    count = np.array([g.n_nodes for g in grids], dtype=np.int64)
    total = int(count.sum())
    if total >= 2**31:
        raise ValueError(f"packed grids have {total} nodes, too many for int32 indices")
    offset = np.concatenate([[0], np.cumsum(count)[:-1]]) if len(grids) else np.zeros(0, np.int64)
    return PackedGrids(
        origin=_read_only(np.array([g.origin for g in grids], dtype=np.float64).reshape(-1, 3)),
        cell=_read_only(np.array([g.cell for g in grids], dtype=np.float64)),
        dims=_read_only(np.array([g.dims for g in grids], dtype=np.int32).reshape(-1, 3)),
        offset=_read_only(offset.astype(np.int32)),
        count=_read_only(count.astype(np.int32)),
        distance=_read_only(
            np.concatenate([g.distance for g in grids]) if grids else np.zeros(0, np.float32)
        ),
        face=_read_only(np.concatenate([g.face for g in grids]) if grids else np.zeros((0, 3), np.int32)),
    )

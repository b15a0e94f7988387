"""What a run will need, known before anything is built: memory and output size.

:func:`estimate` looks only at the loaded :class:`~shapematch_warp.scene.Scene`
(object counts, mesh sizes, clusters, collisions) and the run's settings, so
it takes well under a second even for a scene of a million objects, and
``shapematch run`` can refuse a scene that would not fit before building it.

The memory figures are a linear model (bytes per object, per vertex, per
distinct mesh, per group membership, per written sample) fitted to the peak
resident memory of real runs on Warp's CPU device, rounded up: they are meant
to be an upper bound within about 1.5x, not an exact count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .scene import OutputSettings, Scene

__all__ = ["Estimate", "estimate", "format_bytes"]

_MB = 1_000_000

# Host memory [B] of a run beyond the loaded scene: what building, the
# solver's kernels (loaded from Warp's cache) and the first frames take.
_BASE = 14 * _MB
_PER_OBJECT = 2_500
_PER_VERTEX = 220
# Rest-shape work is done once per distinct mesh (copies share it).
_PER_SHAPE_VERTEX = 400
# Clusters: each vertex is a member of several groups.
_PER_MEMBER = 120
# Collisions: contact scratch per vertex, and one signed distance grid per
# distinct mesh (resolution³ nodes, built with temporaries).
_PER_VERTEX_COLLISIONS = 300
_PER_GRID_NODE = 64
# The USD writer: its stage, prims and attributes per object, and the samples it holds
# between incremental saves (see shapematch_warp.usd: at least 64 MiB, more for
# many small meshes, at most 512 MiB), about 1.3x their size while held and
# a second copy while a save runs.
_WRITER_BASE = 10 * _MB
_WRITER_PER_OBJECT = 18_000
_FLUSH_MIN = 64 * 2**20
_FLUSH_MAX = 512 * 2**20
_HELD_FACTOR = 1.3

# Bytes in the USD file: float32 vec3 per point per written frame (points,
# and velocities and normals where written), an extent and sample references
# per object per frame, and the topology once (crate compresses integers: ~8 B a triangle).
_POINT_BYTES = 12
_EXTENT_BYTES = 24 + 8 * 2
_FACE_BYTES = 8
_PER_OBJECT_FILE = 600
# A text layer (.usda) prints each float with up to 9 digits.
_USDA_FACTOR = 3.0


@dataclass(frozen=True)
class Estimate:
    """What a run of a scene will take, estimated before building.

    Attributes:
        objects: simulated objects.
        vertices: simulated vertices (particles) of all objects.
        groups: match groups (one per object, more with clusters; an upper bound there).
        frames: frames simulated after frame 0.
        frames_written: frames written to the USD file (frame 0 included), 0 if none is written.
        output_points: points per written frame (the source meshes' points).
        host_bytes: peak host memory the run adds to the loaded scene [B]; on
            the CPU device this includes the model, state and solver arrays.
        device_bytes: the model, state and solver arrays on the device [B]
            (inside ``host_bytes`` on the CPU device).
        file_bytes: size of the USD file [B], 0 if none is written.
    """

    objects: int
    vertices: int
    groups: int
    frames: int
    frames_written: int
    output_points: int
    host_bytes: int
    device_bytes: int
    file_bytes: int

    def line(self, device: str = "cpu") -> str:
        """One line for people, e.g. ``3 objects, 2 012 vertices, 181 frames: ~40 MB memory, ~8.7 MB of USD``.

        Args:
            device: the Warp device name; other than CPU, the device memory is shown too.
        """
        memory = f"~{format_bytes(self.host_bytes)} memory"
        if not str(device).startswith("cpu"):
            memory += f" + ~{format_bytes(self.device_bytes)} on {device}"
        usd = f"~{format_bytes(self.file_bytes)} of USD" if self.frames_written else "no USD written"
        return (
            f"{_count(self.objects)} objects, {_count(self.vertices)} vertices, "
            f"{_count(self.frames + 1)} frames: {memory}, {usd}"
        )

    def counts(self) -> str:
        """The scene's size in words, e.g. ``900 000 objects, 10 800 000 vertices``."""
        return f"{_count(self.objects)} objects, {_count(self.vertices)} vertices"


def _count(n: int) -> str:
    return f"{n:,}".replace(",", " ")


def format_bytes(n: float) -> str:
    """``n`` bytes in decimal units, two digits or more: ``8.7 MB``, ``40 MB``, ``31 GB``."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            x = n / size
            return f"{x:.1f} {unit}" if x < 10 else f"{x:.0f} {unit}"
    return f"{int(n)} B"


def _group_count(obj) -> tuple[int, int]:
    """(groups, group memberships) of one object; for clusters an upper bound of both."""
    n = obj.mesh.n_vertices
    c = obj.clusters
    if c is None:
        return 1, n
    if c.count is not None:
        cells = math.prod(c.count)
    else:
        lo, hi = obj.mesh.bounds if n else ((0, 0, 0), (0, 0, 0))
        cells = 1
        for axis in range(3):
            extent = abs(float(hi[axis] - lo[axis]) * obj.scale[axis])
            cells *= max(1, math.ceil(extent / c.cell))
    # Groups of fewer than 4 vertices are merged away.
    groups = max(1, min(cells, n // 4))
    # Each cell grows by `overlap` widths on every side: a vertex is in about
    # (1 + 2 overlap)³ regions, and never in more regions than there are.
    per_vertex = min(groups, math.ceil((1.0 + 2.0 * c.overlap) ** 3))
    return groups, n * per_vertex


def estimate(
    scene: Scene,
    *,
    frames: int | None = None,
    precision: str | None = None,
    output_settings: OutputSettings | None = None,
    write: bool = True,
    usda: bool = False,
) -> Estimate:
    """Estimates what running ``scene`` takes, without building anything.

    Args:
        scene: the loaded scene.
        frames: frames after frame 0; default the scene's ``simulation.frames``.
        precision: ``"float32"`` or ``"float64"``; default the scene's.
        output_settings: how the USD is written; default the scene's ``[output]``.
        write: False where no file is written.
        usda: True where the output is a text layer (``.usda``).
    """
    frames = scene.simulation.frames if frames is None else frames
    precision = precision or scene.simulation.precision
    out = output_settings if output_settings is not None else scene.output
    wide = precision == "float64"

    vertices = groups = members = points = topology = 0
    shape_vertices = shape_members = grid_nodes = 0
    seen: set = set()
    resolution = scene.collisions.resolution if scene.collisions is not None else 0
    # Copies share one mesh object: per distinct (mesh, scale, clusters) the work is done once.
    per_shape: dict = {}
    for obj in scene.objects:
        key = (id(obj.mesh), obj.scale, obj.clusters)
        info = per_shape.get(key)
        if info is None:
            mesh = obj.mesh
            g, m = _group_count(obj)
            src = mesh.source
            p = src.point_count if src is not None else mesh.n_vertices
            if src is not None:
                f = 4 * (len(src.face_vertex_counts) + len(src.face_vertex_indices))
            else:
                f = _FACE_BYTES * mesh.n_faces
            info = per_shape[key] = (mesh.n_vertices, g, m, p, f)
            shape_vertices += mesh.n_vertices
            shape_members += m if obj.clusters is not None else 0
            if resolution and id(mesh) not in seen:
                seen.add(id(mesh))
                grid_nodes += resolution**3
        n, g, m, p, f = info
        vertices += n
        groups += g
        members += m if obj.clusters is not None else 0
        points += p
        topology += f
    objects = len(scene.objects)

    # Device arrays: per vertex rest offset, positions, velocities, solver scratch
    # (about 20 scalars and a few indices); per group the fits (3x3 and 3x9
    # matrices, 9x9 for quadratic); per membership an index and a goal.
    scalar = 8 if wide else 4
    device_bytes = (
        vertices * (24 * scalar + 16)
        + groups * (130 * scalar + 16)
        + members * (3 * scalar + 8)
        + objects * (40 * scalar + 16)
        + (vertices * 16 * scalar + grid_nodes * 16 if resolution else 0)
    )

    host = (
        _BASE
        + objects * _PER_OBJECT
        + vertices * _PER_VERTEX
        + shape_vertices * _PER_SHAPE_VERTEX
        + (members + shape_members) * _PER_MEMBER
    )
    if resolution:
        host += vertices * _PER_VERTEX_COLLISIONS + grid_nodes * _PER_GRID_NODE
    if wide:
        # The float64 arrays are twice the float32 ones.
        host += device_bytes // 2

    frames_written = frames // out.frame_step + 1 if write else 0
    file_bytes = 0
    if write:
        per_point = _POINT_BYTES * (1 + bool(out.velocities) + bool(out.normals))
        sample = points * per_point + objects * _EXTENT_BYTES
        samples = sample * frames_written
        # The writer holds samples until they outweigh 8x its sample-reference tables.
        flush = max(_FLUSH_MIN, min(8 * 8 * 3 * objects * frames_written, _FLUSH_MAX))
        held = _HELD_FACTOR * min(samples, flush) + (flush if samples > flush else 0)
        host += _WRITER_BASE + objects * _WRITER_PER_OBJECT + int(held)
        file_bytes = samples + topology + objects * _PER_OBJECT_FILE
        if usda:
            file_bytes = int(file_bytes * _USDA_FACTOR)
    return Estimate(
        objects=objects,
        vertices=vertices,
        groups=groups,
        frames=frames,
        frames_written=frames_written,
        output_points=points,
        host_bytes=int(host),
        device_bytes=int(device_bytes),
        file_bytes=int(file_bytes),
    )

"""Streaming USD output for batches of deforming triangle meshes.

The writer authors one component (an Xform and its ``Mesh``) per simulated
body under a ``/World`` assembly, or ``over`` opinions at the source prims of
meshes read from a USD layout, and appends ``points``, ``extent``,
``velocities`` and (where asked) ``normals`` time samples frame by frame.

Streaming strategy (measured with usd-core 26.11):

* Samples are authored straight into the root ``Sdf.Layer`` and the layer is
  saved every few tens of megabytes. Saving a crate (``.usdc``) layer that is
  already backed by its file appends only the new samples to that file and
  drops them from memory, so resident memory stays flat however long the
  animation is (300 frames of 500k points: ~140 MB RSS throughout, versus
  ~1.6 GB when saving only at the end).
* Each incremental save also rewrites every animated attribute's table of
  time-sample references (8 bytes per attribute per frame so far), leaving
  the previous copy as dead space in the file. Saves are therefore spaced so
  that the new sample data is large compared with that table, which bounds
  the dead space to about 1/8 of the sample data at worst (measured: 4 % for
  1000 meshes of 642 vertices over 300 frames, 0.3 % for one mesh of 500k).
* Text (``.usda``) layers cannot be appended to: every save rewrites the whole
  file. For ``.usda`` outputs the animation is streamed to a temporary crate
  file and exported to text once on :meth:`UsdAnimationWriter.close`. The
  export reads the samples back from the memory-mapped crate file, so memory
  stays flat there too, but text output is several times larger and slower
  than crate; use ``.usd``/``.usdc`` for anything big.

Nothing is ever written under the requested name until the animation is
complete: all data goes to hidden temporary files next to it, which are
renamed into place atomically by :meth:`UsdAnimationWriter.close` or deleted
by :meth:`UsdAnimationWriter.abort`.
"""

from __future__ import annotations

import math
import operator
import os
import secrets
import weakref
from pathlib import Path

import numpy as np
from pxr import Gf, Kind, Sdf, Tf, Usd, UsdGeom, Vt

from .errors import OutputError, SimulationError
from .topology import SourceTopology

__all__ = ["PALETTE", "UsdAnimationWriter"]

_SUFFIXES = (".usd", ".usdc", ".usda")

# Sample data allowed to accumulate in memory before an incremental save. Big
# enough that the per-save cost (rewriting the layer's structure) is small
# next to the sample data, small enough to keep memory use modest.
_DEFAULT_FLUSH_BYTES = 64 * 2**20
# Each save rewrites the sample-reference tables of all animated attributes;
# waiting for this many times their size in new data keeps that dead space
# in the file to about 1/8 of the sample data at worst...
_TABLE_FACTOR = 8
# ...unless that would hold more than this in memory (huge numbers of tiny
# meshes over many frames), where memory wins over file size.
_MAX_FLUSH_BYTES = 512 * 2**20
# Crate stores one 8-byte value reference per attribute per time sample.
_SAMPLE_REF_BYTES = 8


def _remove_quietly(paths: list[str]) -> None:
    """Deletes the given files, ignoring those already gone; empties the list."""
    while paths:
        try:
            os.remove(paths.pop())
        except FileNotFoundError:
            pass


def _create_exclusive(folder: Path, name: str, suffix: str) -> str:
    """Creates a new empty hidden file in `folder` and returns its path.

    ``tempfile.mkstemp`` would create it with mode 0600, which would make the
    final file unreadable to other users; O_EXCL with 0666 honours the umask.
    """
    while True:
        candidate = folder / f".{name}.tmp-{secrets.token_hex(4)}{suffix}"
        try:
            fd = os.open(candidate, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return str(candidate)


def _as_points(points: np.ndarray, what: str) -> np.ndarray:
    """Returns `points` as a C-contiguous, finite float32 (n, 3) array, n >= 1."""
    arr = np.ascontiguousarray(points, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
        raise ValueError(f"{what}: expected points of shape (n, 3) with n >= 1, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what}: points must be finite")
    return arr


def _extent(points: np.ndarray) -> Vt.Vec3fArray:
    """Axis-aligned bounds of `points` as a USD extent [min, max]."""
    return Vt.Vec3fArray.FromNumpy(np.stack((points.min(axis=0), points.max(axis=0))))


# Distinct, mid-saturation linear RGB colours.
PALETTE = (
    (0.80, 0.22, 0.15),
    (0.12, 0.45, 0.80),
    (0.95, 0.65, 0.10),
    (0.20, 0.62, 0.30),
    (0.55, 0.30, 0.72),
    (0.10, 0.65, 0.68),
    (0.85, 0.40, 0.60),
    (0.50, 0.50, 0.48),
)
"""Default display colours (linear RGB), cycled over the objects that give none."""

_Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation taking the simulation's Z-up frame to a Y-up one: (x, y, z) -> (x, z, -y)."""


def _is_closed(faces: np.ndarray) -> bool:
    """True if every undirected edge of the triangles is shared by exactly two of them."""
    f = np.asarray(faces, dtype=np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(len(counts) and np.all(counts == 2))


def collider_display_mesh(collider, half_size: float) -> tuple[np.ndarray, np.ndarray]:
    """World vertices [m] and triangles showing a static collider in the USD file.

    A plane is drawn as a square of half edge ``half_size`` [m] about its point.
    """
    from .kernels.static_contact import COLLIDER_BOX, COLLIDER_PLANE, COLLIDER_SPHERE
    from .meshes import make_primitive

    if collider.kind == COLLIDER_PLANE:
        u, w = collider.rotation[:, 0] * half_size, collider.rotation[:, 1] * half_size
        p = collider.position
        return np.array([p - u - w, p + u - w, p + u + w, p - u + w]), np.array([[0, 1, 2], [0, 2, 3]])
    if collider.kind == COLLIDER_SPHERE:
        m = make_primitive("icosphere", subdivisions=3, radius=float(collider.size[0]))
        return m.vertices + collider.position, m.faces
    if collider.kind == COLLIDER_BOX:
        m = make_primitive("box", extents=[float(2 * e) for e in collider.size])
        return m.vertices @ collider.rotation.T + collider.position, m.faces
    return collider.vertices, collider.faces


class _NormalPlan:
    """Per-frame normals of many polygon meshes at once, from their output points.

    Each polygon's area vector is the sum of its fan triangles' cross
    products; ``vertex``/``varying`` normals sum the area vectors of the
    polygons around each point, ``uniform`` ones are the polygons' own, and
    ``faceVarying`` ones sum them over the corners of a smoothing group (the
    corners at one point whose source normals agree), so hard edges stay hard.
    """

    def __init__(self):
        self._fan = []  # (a, b, c) output point indices of fan triangles, and their polygon
        self._fan_poly = []
        self._gather = []  # per output normal value: its group (index into the sums)
        self._group_of = []  # per contributing (polygon, group) pair
        self._group_poly = []
        self._n_poly = 0
        self._n_groups = 0
        self.slices: list[slice] = []
        self._n_values = 0

    def add(self, counts, indices, base, n_points, interpolation, corner_groups=None) -> None:
        """Registers a mesh: its polygons over `n_points` output points from `base` on."""
        counts = np.asarray(counts, dtype=np.int64)
        indices = np.asarray(indices, dtype=np.int64) + base
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        # Polygon f of c corners is the fan (first, first + j + 1, first + j + 2), j < c - 2.
        fans = np.maximum(counts - 2, 0)
        poly = np.repeat(np.arange(len(counts)), fans)
        j = np.arange(len(poly)) - np.repeat(np.cumsum(fans) - fans, fans)
        a = indices[first[poly]]
        b, c = indices[first[poly] + j + 1], indices[first[poly] + j + 2]
        self._fan.append(np.stack([a, b, c], axis=1))
        self._fan_poly.append(poly + self._n_poly)
        if interpolation == "uniform":
            groups_poly = np.arange(len(counts))
            groups = np.arange(len(counts))
            n_groups = len(counts)
            gather = np.arange(len(counts))
        elif interpolation == "faceVarying":
            corner_poly = np.repeat(np.arange(len(counts)), counts)
            groups = np.asarray(corner_groups, dtype=np.int64)
            groups_poly = corner_poly
            n_groups = int(groups.max()) + 1 if len(groups) else 0
            gather = groups
        else:  # vertex, varying: per point
            corner_poly = np.repeat(np.arange(len(counts)), counts)
            groups = indices - base
            groups_poly = corner_poly
            n_groups = n_points
            gather = np.arange(n_groups)
        self._group_of.append(groups + self._n_groups)
        self._group_poly.append(groups_poly + self._n_poly)
        self._gather.append(gather + self._n_groups)
        self.slices.append(slice(self._n_values, self._n_values + len(gather)))
        self._n_values += len(gather)
        self._n_poly += len(counts)
        self._n_groups += n_groups

    def freeze(self) -> None:
        self._fan = np.concatenate(self._fan) if self._fan else np.zeros((0, 3), np.int64)
        self._fan_poly = np.concatenate(self._fan_poly) if self._fan_poly else np.zeros(0, np.int64)
        self._group_of = np.concatenate(self._group_of) if self._group_of else np.zeros(0, np.int64)
        self._group_poly = np.concatenate(self._group_poly) if self._group_poly else np.zeros(0, np.int64)
        self._gather = np.concatenate(self._gather) if self._gather else np.zeros(0, np.int64)

    def normals(self, points: np.ndarray) -> np.ndarray:
        """Unit normals of every registered mesh, concatenated, float32 [values, 3]."""
        p = points.astype(np.float64)
        a, b, c = p[self._fan[:, 0]], p[self._fan[:, 1]], p[self._fan[:, 2]]
        tri = np.cross(b - a, c - a)
        poly = np.zeros((self._n_poly, 3))
        np.add.at(poly, self._fan_poly, tri)
        groups = np.zeros((self._n_groups, 3))
        np.add.at(groups, self._group_of, poly[self._group_poly])
        n = groups[self._gather]
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return (n / np.where(length > 0, length, 1.0)).astype(np.float32)


def _corner_groups(counts, indices, normals) -> np.ndarray:
    """Smoothing group of each face corner: corners at one point whose normals agree share one."""
    pts = np.asarray(indices, dtype=np.int64)
    n = np.asarray(normals, dtype=np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    key = np.concatenate([pts[:, None].astype(np.float64), np.round(n, 3)], axis=1)
    _, group = np.unique(key, axis=0, return_inverse=True)
    return group.reshape(-1)


class _Animated:
    """One animated mesh: its attributes, which output points are its own, and its frame.

    ``to_local`` is None where the points are written as they are (in the
    file's world space); for an ``over`` at a layout prim it gives, per time
    code, the prim's local-to-world matrix (4x4, USD's row-vector convention).
    """

    def __init__(self, points, extent, velocities, normals, rows, normal_slot, to_local=None):
        self.points = points
        self.extent = extent
        self.velocities = velocities
        self.normals = normals
        self.rows = rows
        self.normal_slot = normal_slot
        self.to_local = to_local


class _LayoutFrame:
    """World-to-local maps of a layout prim: once if its transform is static, else per time code.

    ``time_scale`` is the layout's time codes per second over the
    animation's: a shot at the animation's rate sees the layout's samples
    rescaled by it, so the layout is read at ``time * time_scale``.
    """

    def __init__(self, prim: Usd.Prim, time_scale: float = 1.0):
        self._prim = prim
        self._time_scale = time_scale
        varying = False
        p = prim
        while p and not p.IsPseudoRoot():
            xformable = UsdGeom.Xformable(p)
            if xformable and xformable.TransformMightBeTimeVarying():
                varying = True
                break
            p = p.GetParent()
        self._static = None if varying else self._at(Usd.TimeCode.Default())

    def _at(self, time) -> np.ndarray:
        world = np.asarray(UsdGeom.XformCache(time).GetLocalToWorldTransform(self._prim), dtype=np.float64)
        if abs(np.linalg.det(world[:3, :3])) < 1e-30:
            raise ValueError(f"{self._prim.GetPath()}: its world transform is singular")
        return world

    def __call__(self, time: float) -> np.ndarray:
        """The prim's local-to-world matrix at ``time`` (row vectors: world = local @ M)."""
        return self._static if self._static is not None else self._at(Usd.TimeCode(time * self._time_scale))


def _local(frame: _LayoutFrame, time: float, points, velocities, normals):
    """World-space points, velocities and normals of a layout prim as its local ones, and their extent."""
    m = frame(time)
    a_inv = np.linalg.inv(m[:3, :3])
    local = np.ascontiguousarray((points.astype(np.float64) - m[3, :3]) @ a_inv, dtype=np.float32)
    extent = np.stack((local.min(axis=0), local.max(axis=0)))
    if velocities is not None:
        velocities = np.ascontiguousarray(velocities.astype(np.float64) @ a_inv, dtype=np.float32)
    if normals is not None:
        # World normals (outward: source faces wind counter-clockwise in world
        # space) map to local ones by the transpose of the linear part.
        n = normals.astype(np.float64) @ m[:3, :3].T
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        normals = np.ascontiguousarray(n, dtype=np.float32)
    return local, extent, velocities, normals


class UsdAnimationWriter:
    """Streams a mesh animation to a USD file (crate for .usd/.usdc, text for .usda).

    Animated meshes are registered with :meth:`add_mesh` (or all objects of a
    model with :meth:`add_model`) before the first frame; :meth:`write_frame`
    then takes the simulated vertices of all of them concatenated in
    registration order (:meth:`write_state` takes a :class:`State`). Static
    geometry (:meth:`add_ground`, :meth:`add_static_mesh`) may be added at any
    time before closing.

    Layout (``layer="full"``): ``/World`` (defaultPrim, ``kind = "assembly"``),
    per animated mesh an Xform ``/World/NAME`` (``kind = "component"``) with
    the Mesh ``/World/NAME/NAME`` below it (Blender merges the two into one
    object named NAME); static meshes are Meshes under
    ``/World``. With ``layer="over"``, meshes read from a USD layout are written
    as ``over`` opinions at their source prims (time-sampled points, extent,
    velocities and normals, in each prim's own frame under the layout's
    transforms, which stay as they are), so the file sublayered over the
    layout animates it; other meshes are written as in a full layer, and
    static geometry is left out.

    Input coordinates are the simulation's (metres, Z up). ``up_axis="Y"``
    rotates everything written by (x, y, z) -> (x, z, -y); an animation layer
    writes in its layout's up axis and unit instead.

    Use as a context manager so that a failed run leaves nothing behind::

        with UsdAnimationWriter("out.usd", fps=60.0, end_frame=99) as writer:
            writer.add_model(model)
            for frame in range(100):
                solver.advance(state, substeps)
                writer.write_state(frame, state)

    Args:
        path: Output file; the extension selects the format (``.usd`` and
            ``.usdc``: binary crate, ``.usda``: text). Its folder must exist.
        fps: Frame rate [frames/s]; one time code per frame.
        start_frame: First frame number (time code) that will be written.
        end_frame: Last frame number that may be written; lowered on
            :meth:`close` to the last frame actually written.
        up_axis: ``"Z"`` or ``"Y"``.
        meters_per_unit: Length of one scene unit [m]; the simulation's metres
            are divided by it.
        velocities: write each animated mesh's ``velocities`` [scene units/s]
            with every frame given velocities.
        normals: write normals for every animated mesh (recomputed per frame);
            meshes whose source had normals get them either way.
        layer: ``"full"`` or ``"over"`` (see above).
        flush_bytes: Sample data [bytes] kept in memory before it is appended
            to the file; larger values mean fewer, bigger appends.

    Raises:
        OutputError: Unsupported extension, or the output folder does not
            exist or is not writable.
        ValueError: Invalid argument.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        fps: float,
        start_frame: int = 0,
        end_frame: int,
        up_axis: str = "Z",
        meters_per_unit: float = 1.0,
        velocities: bool = True,
        normals: bool = False,
        layer: str = "full",
        flush_bytes: int = _DEFAULT_FLUSH_BYTES,
    ) -> None:
        self._path = Path(os.fspath(path))
        suffix = self._path.suffix.lower()
        if suffix not in _SUFFIXES:
            raise OutputError(f"{self._path}: unsupported extension, expected one of {', '.join(_SUFFIXES)}")
        if not (math.isfinite(fps) and fps > 0.0):
            raise ValueError(f"fps must be positive, got {fps}")
        self._start = operator.index(start_frame)
        self._end = operator.index(end_frame)
        if self._end < self._start:
            raise ValueError(f"end_frame {self._end} is before start_frame {self._start}")
        if up_axis not in ("Y", "Z"):
            raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
        if not (math.isfinite(meters_per_unit) and meters_per_unit > 0.0):
            raise ValueError(f"meters_per_unit must be positive, got {meters_per_unit}")
        if layer not in ("full", "over"):
            raise ValueError(f"layer must be 'full' or 'over', got {layer!r}")
        folder = self._path.parent
        # Checked here so that a typo in the output path fails before any
        # simulation time is spent, not at the end of the run.
        if not folder.is_dir():
            raise OutputError(f"{self._path}: output folder {folder} does not exist")
        if self._path.is_dir():
            raise OutputError(f"{self._path}: is a folder, expected a file name")

        self._up_axis = up_axis
        self._fps = float(fps)
        self._meters_per_unit = float(meters_per_unit)
        self._velocities = bool(velocities)
        self._all_normals = bool(normals)
        self._layer_mode = layer
        self._flush_bytes = int(flush_bytes)
        self._text = suffix == ".usda"
        # Temporary files owned by this writer; the finalizer deletes them if
        # the writer is dropped without close() or abort().
        self._temp_files: list[str] = []
        self._finalizer = weakref.finalize(self, _remove_quietly, self._temp_files)

        # Text output is streamed through a crate file (see module docstring).
        try:
            self._crate_path = _create_exclusive(folder, self._path.name, ".usdc" if self._text else suffix)
        except OSError as error:
            raise OutputError(f"{self._path}: cannot write in {folder}: {error.strerror}") from error
        self._temp_files.append(self._crate_path)
        try:
            # A plain .usd would follow USD_DEFAULT_FILE_FORMAT, which may be text.
            args = {"format": "usdc"} if suffix == ".usd" else {}
            layer_obj = Sdf.Layer.CreateNew(self._crate_path, args=args)
            if layer_obj is None:
                raise OutputError(f"{self._path}: could not create USD layer {self._crate_path}")
            self._layer = layer_obj
            self._stage = Usd.Stage.Open(layer_obj)
            stage = self._stage
            stage.SetTimeCodesPerSecond(fps)
            stage.SetFramesPerSecond(fps)
            stage.SetStartTimeCode(self._start)
            stage.SetEndTimeCode(self._end)
            UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up_axis == "Z" else UsdGeom.Tokens.y)
            UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
        except BaseException:
            self._release()
            _remove_quietly(self._temp_files)
            raise

        self._world = Sdf.Path("/World")
        self._world_defined = False
        self._layouts: dict[str, Usd.Stage] = {}
        self._names: set[str] = set()
        # Per animated mesh: attribute paths, first simulated vertex, output point gather.
        self._animated: list[_Animated] = []
        self._gather: list[np.ndarray] = []
        self._out_points = 0
        self._num_vertices = 0
        self._identity_gather = True
        self._normal_plan = _NormalPlan()
        self._palette_next = 0
        # Built on the first frame, once the set of animated meshes is final.
        self._gather_array: np.ndarray | None = None
        self._out_offsets: np.ndarray | None = None
        self._last_frame: int | None = None
        self._frames_written = 0
        self._pending_bytes = 0
        self._closed = False

    # -- context manager -------------------------------------------------

    def __enter__(self) -> UsdAnimationWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False

    # -- properties ------------------------------------------------------

    @property
    def path(self) -> Path:
        """Final output path."""
        return self._path

    @property
    def num_vertices(self) -> int:
        """Total simulated vertex count of all animated meshes (rows expected by write_frame)."""
        return self._num_vertices

    @property
    def num_points(self) -> int:
        """Total point count written per frame (source points; = num_vertices without sources)."""
        return self._out_points

    # -- scene setup -----------------------------------------------------

    def add_model(self, model, *, ground_half_size: float | None = None) -> list[str]:
        """Adds every object of a :class:`~shapematch_warp.model.Model`, its ground and colliders.

        Objects keep their source topology, primvars and colours
        (``model.object_sources``, ``model.object_colors``); objects without
        a colour take the next one of :data:`PALETTE`.

        Args:
            model: the model whose states :meth:`write_state` will take.
            ground_half_size: half edge of the ground square drawn [m]; default
                one that covers the objects' start positions with room to spare.

        Returns:
            The prim paths of the objects' meshes, in object order.
        """
        x0 = model.initial_positions
        starts = model.host_object_vertex_start
        sources = model.object_sources or [None] * model.object_count
        colors = model.object_colors or [None] * model.object_count
        paths = []
        for k, (name, faces) in enumerate(zip(model.object_names, model.object_faces, strict=True)):
            paths.append(
                self.add_mesh(name, x0[starts[k] : starts[k + 1]], faces, source=sources[k], color=colors[k])
            )
        if self._layer_mode == "full":
            if model.ground is not None:
                if ground_half_size is None:
                    reach = np.abs(x0[:, :2]).max() if len(x0) else 0.0
                    ground_half_size = 1.25 * float(reach) + 1.0
                self.add_ground(model.ground.height, ground_half_size)
            for collider in model.collider_specs:
                half = ground_half_size if ground_half_size is not None else 10.0
                self.add_static_mesh(collider.name, *collider_display_mesh(collider, half))
        return paths

    def add_mesh(
        self,
        name: str,
        points: np.ndarray,
        faces: np.ndarray,
        *,
        source: SourceTopology | None = None,
        color=None,
    ) -> str:
        """Adds an animated mesh.

        Args:
            name: Desired prim name; made a valid, unique USD identifier.
            points: (n, 3) simulated vertex positions at the initial frame [m];
                authored as the default (rest) value of ``points``.
            faces: (F, 3) integer vertex indices of the simulated triangles.
            source: the source mesh's points, polygons and primvars in terms of
                these vertices (written instead of them), or None.
            color: display colour (linear RGB); None: the source's
                ``displayColor``, else the next of :data:`PALETTE`.

        Returns:
            The prim path of the new mesh.

        Raises:
            RuntimeError: Frames have already been written, or writer closed.
            ValueError: Malformed points, faces or source.
        """
        self._check_open()
        if self._last_frame is not None:
            raise RuntimeError("animated meshes must be added before the first write_frame()")
        pts = _as_points(points, f"mesh {name!r}")
        tris = self._as_faces(faces, len(pts), f"mesh {name!r}")
        if source is not None:
            gather = np.asarray(source.point_vertex, dtype=np.int64)
            if len(gather) == 0 or gather.min() < 0 or gather.max() >= len(pts):
                raise ValueError(f"mesh {name!r}: source points must follow vertices in [0, {len(pts)})")
            counts = np.asarray(source.face_vertex_counts, dtype=np.int32)
            indices = np.asarray(source.face_vertex_indices, dtype=np.int32)
            self._identity_gather = False
        else:
            gather = np.arange(len(pts), dtype=np.int64)
            counts, indices = np.full(len(tris), 3, dtype=np.int32), tris.ravel()
        out_pts = self._convert(pts[gather])
        over = source is not None and source.usd is not None and self._layer_mode == "over"
        to_local = None
        if over:
            prim = self._over_prim(source.usd.prim)
            to_local = self._layout_frame(source.usd)
        else:
            prim = self._define_component(name, out_pts, counts, indices, tris, source, color)

        normal_slot = None
        authored = source.primvar("normals") if source is not None else None
        if self._all_normals or authored is not None:
            interpolation = authored.interpolation if authored is not None else "vertex"
            groups = None
            if interpolation == "faceVarying":
                values = np.asarray(authored.values)
                corner = values[authored.indices] if authored.indices is not None else values
                groups = _corner_groups(counts, indices, corner)
            elif interpolation not in ("uniform", "vertex", "varying"):
                interpolation = "vertex"
            self._normal_plan.add(counts, indices, self._out_points, len(gather), interpolation, groups)
            normal_slot = len(self._normal_plan.slices) - 1
            normals_attr = self._normals_attr(prim, interpolation, over)
        else:
            normals_attr = None
        velocities_attr = (
            self._attr(prim, "velocities", Sdf.ValueTypeNames.Vector3fArray) if self._velocities else None
        )
        self._animated.append(
            _Animated(
                self._attr(prim, "points", Sdf.ValueTypeNames.Point3fArray).GetPath(),
                self._attr(prim, "extent", Sdf.ValueTypeNames.Float3Array).GetPath(),
                velocities_attr.GetPath() if velocities_attr is not None else None,
                normals_attr.GetPath() if normals_attr is not None else None,
                slice(self._out_points, self._out_points + len(gather)),
                normal_slot,
                to_local,
            )
        )
        self._gather.append(gather + self._num_vertices)
        self._num_vertices += len(pts)
        self._out_points += len(gather)
        return str(prim.GetPath())

    def add_static_mesh(self, name: str, points: np.ndarray, faces: np.ndarray) -> str:
        """Adds a triangle mesh that does not move (e.g. a collider).

        Args:
            name: Desired prim name; made a valid, unique USD identifier.
            points: (n, 3) vertex positions [m].
            faces: (F, 3) integer vertex indices of the triangles.

        Returns:
            The prim path of the new mesh.
        """
        self._check_open()
        pts = self._convert(_as_points(points, f"static mesh {name!r}"))
        tris = self._as_faces(faces, len(pts), f"static mesh {name!r}")
        mesh = self._define_mesh(
            self._world_path().AppendChild(self._unique_name(name)),
            pts,
            np.full(len(tris), 3, dtype=np.int32),
            tris.ravel(),
        )
        return str(mesh.GetPath())

    def add_ground(self, height: float, half_size: float) -> str:
        """Adds a static square ground quad at z = height, normal along +z (the up axis).

        Args:
            height: Height of the plane [m].
            half_size: Half the side length of the square [m].

        Returns:
            The prim path of the ground prim (``/World/Ground`` unless taken).
        """
        self._check_open()
        if not (math.isfinite(half_size) and half_size > 0.0):
            raise ValueError(f"half_size must be positive, got {half_size}")
        if not math.isfinite(height):
            raise ValueError(f"height must be finite, got {height}")
        h = float(half_size)
        # Counter-clockwise seen from +z, so the right-handed normal points up.
        pts = np.array([[-h, -h, height], [h, -h, height], [h, h, height], [-h, h, height]])
        mesh = self._define_mesh(
            self._world_path().AppendChild(self._unique_name("Ground")),
            self._convert(pts),
            np.array([4], dtype=np.int32),
            np.arange(4, dtype=np.int32),
        )
        return str(mesh.GetPath())

    # -- animation -------------------------------------------------------

    def write_state(self, frame: int, state) -> None:
        """Appends one frame from a :class:`~shapematch_warp.model.State` (positions and velocities).

        The state must belong to the model given to :meth:`add_model` (or
        hold the vertices of the meshes added, in order).
        """
        self.write_frame(frame, state.positions(), state.velocities() if self._velocities else None)

    def write_frame(self, frame: int, points: np.ndarray, velocities: np.ndarray | None = None) -> None:
        """Appends one frame of all animated meshes.

        Args:
            frame: Frame number (= USD time code); strictly increasing from
                call to call, within [start_frame, end_frame].
            points: (num_vertices, 3) simulated positions of all animated
                meshes, concatenated in add_mesh order [m].
            velocities: (num_vertices, 3) velocities [m/s], written where the
                writer writes velocities; None: none this frame.

        Raises:
            ValueError: Wrong shape, or frame out of order or range.
            SimulationError: Some position is NaN or infinite; nothing of
                this frame is written.
        """
        self._check_open()
        frame = operator.index(frame)
        if not self._start <= frame <= self._end:
            raise ValueError(f"frame {frame} outside [{self._start}, {self._end}]")
        if self._last_frame is not None and frame <= self._last_frame:
            raise ValueError(f"frame {frame} written after frame {self._last_frame}")
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if pts.shape != (self._num_vertices, 3):
            raise ValueError(f"expected points of shape ({self._num_vertices}, 3), got {pts.shape}")
        vel = None
        if velocities is not None and self._velocities:
            vel = np.asarray(velocities, dtype=np.float64)
            if vel.shape != (self._num_vertices, 3):
                raise ValueError(f"expected velocities of shape ({self._num_vertices}, 3), got {vel.shape}")

        if self._animated:
            if self._gather_array is None:
                self._freeze_layout()
            if not self._identity_gather:
                pts = pts[self._gather_array]
                vel = vel[self._gather_array] if vel is not None else None
            out = self._convert(pts)
            offsets = self._out_offsets
            extents = np.stack(
                (np.minimum.reduceat(out, offsets, axis=0), np.maximum.reduceat(out, offsets, axis=0)),
                axis=1,
            )
            # Every point enters its mesh's min and max, so a NaN or inf
            # anywhere shows up in the extents: a cheap whole-frame check.
            bad = ~np.isfinite(extents).all(axis=(1, 2))
            if bad.any():
                first = int(np.argmax(bad))
                raise SimulationError(
                    f"frame {frame}: non-finite positions in {bad.sum()} mesh(es), "
                    f"first {self._animated[first].points.GetPrimPath()}"
                )
            vout = self._convert(vel, vector=True) if vel is not None else None
            normals = self._normal_plan.normals(out) if self._normal_plan.slices else None
            layer = self._layer
            time = float(frame)
            # One change notification for the whole frame instead of one per
            # attribute (the open stage listens): ~1 ms/frame for 1000 meshes.
            with Sdf.ChangeBlock():
                for mesh, mesh_extent in zip(self._animated, extents, strict=True):
                    points = out[mesh.rows]
                    velocity = vout[mesh.rows] if vout is not None and mesh.velocities is not None else None
                    normal = None
                    if normals is not None and mesh.normals is not None:
                        normal = normals[self._normal_plan.slices[mesh.normal_slot]]
                    if mesh.to_local is not None:
                        points, mesh_extent, velocity, normal = _local(
                            mesh.to_local, time, points, velocity, normal
                        )
                    layer.SetTimeSample(mesh.points, time, Vt.Vec3fArray.FromNumpy(points))
                    layer.SetTimeSample(mesh.extent, time, Vt.Vec3fArray.FromNumpy(mesh_extent))
                    if velocity is not None:
                        layer.SetTimeSample(mesh.velocities, time, Vt.Vec3fArray.FromNumpy(velocity))
                    if normal is not None:
                        layer.SetTimeSample(mesh.normals, time, Vt.Vec3fArray.FromNumpy(normal))
            self._pending_bytes += out.nbytes + extents.nbytes
            self._pending_bytes += vout.nbytes if vout is not None else 0
            self._pending_bytes += normals.nbytes if normals is not None else 0

        self._last_frame = frame
        self._frames_written += 1
        if self._pending_bytes >= self._flush_threshold():
            self._save()

    def close(self) -> None:
        """Finishes the file and moves it to the requested path.

        Sets the stage time range (end lowered to the last frame written, if
        any), saves, and atomically replaces `path`. On failure nothing is left
        at `path` (an existing file stays as it was) and temporaries are removed.
        Calling it again is a no-op.

        Raises:
            OutputError: The file could not be written or moved into place.
        """
        if self._closed:
            return
        try:
            if self._last_frame is not None:
                self._stage.SetEndTimeCode(self._last_frame)
            if not self._stage.GetDefaultPrim():
                self._world_path()
            self._save()
            final = self._crate_path
            if self._text:
                final = _create_exclusive(self._path.parent, self._path.name, ".usda")
                self._temp_files.append(final)
                try:
                    exported = self._layer.Export(final)
                except Tf.ErrorException as error:
                    raise OutputError(f"{self._path}: could not export text to {final}: {error}") from error
                if not exported:
                    raise OutputError(f"{self._path}: could not export text to {final}")
            self._release()
            try:
                os.replace(final, self._path)
            except OSError as error:
                raise OutputError(f"{self._path}: cannot replace: {error.strerror}") from error
            self._temp_files.remove(final)
            _remove_quietly(self._temp_files)
        except BaseException:
            self.abort()
            raise
        self._closed = True

    def abort(self) -> None:
        """Discards the animation: deletes the temporary files, leaves `path` untouched.

        Calling it again, or after close(), is a no-op.
        """
        if self._closed:
            return
        self._closed = True
        self._release()
        _remove_quietly(self._temp_files)

    # -- internals -------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"writer for {self._path} is closed")

    def _release(self) -> None:
        # Dropping the last references destroys the layer, which unmaps the
        # temporary crate file before it is renamed or deleted.
        self._stage = None
        self._layer = None

    def _convert(self, values: np.ndarray, vector: bool = False) -> np.ndarray:
        """Simulation coordinates (m, Z up) as the file's float32 (up axis, unit); exact where possible."""
        v = np.asarray(values, dtype=np.float64)
        if self._up_axis == "Y":
            v = np.stack((v[:, 0], v[:, 2], -v[:, 1]), axis=1)
        if self._meters_per_unit != 1.0:
            v = v / self._meters_per_unit
        return np.ascontiguousarray(v, dtype=np.float32)

    def _world_path(self) -> Sdf.Path:
        """``/World``, defined (an Xform, the default prim; an assembly in a full layer) on first use."""
        if not self._world_defined:
            world = UsdGeom.Xform.Define(self._stage, self._world)
            if self._layer_mode == "full":
                Usd.ModelAPI(world.GetPrim()).SetKind(Kind.Tokens.assembly)
            if not self._stage.GetDefaultPrim():
                self._stage.SetDefaultPrim(world.GetPrim())
            self._world_defined = True
        return self._world

    def _over_prim(self, prim_path: str) -> Usd.Prim:
        path = Sdf.Path(prim_path)
        if not path.IsAbsolutePath() or not path.IsPrimPath():
            raise ValueError(f"source prim {prim_path!r} is not an absolute prim path")
        if self._stage.GetPrimAtPath(path):
            raise ValueError(f"source prim {prim_path} is animated twice")
        prim = self._stage.OverridePrim(path)
        if not self._stage.GetDefaultPrim():
            self._stage.SetDefaultPrim(self._stage.GetPrimAtPath(path.GetPrefixes()[0]))
        return prim

    def _layout_frame(self, ref) -> _LayoutFrame:
        """The world-to-local maps of a source prim, read from its layout (opened once per file)."""
        stage = self._layouts.get(ref.file)
        if stage is None:
            stage = Usd.Stage.Open(ref.file)
            if stage is None:
                raise OutputError(f"{self._path}: cannot open the layout {ref.file}")
            self._layouts[ref.file] = stage
        prim = stage.GetPrimAtPath(ref.prim)
        if not prim or not prim.IsA(UsdGeom.Mesh):
            raise OutputError(f"{self._path}: {ref.file} has no Mesh at {ref.prim}")
        return _LayoutFrame(prim, stage.GetTimeCodesPerSecond() / self._fps)

    @staticmethod
    def _normals_attr(prim: Usd.Prim, interpolation: str, over: bool) -> Usd.Attribute:
        if not over:
            mesh = UsdGeom.Mesh(prim)
            mesh.SetNormalsInterpolation(interpolation)
            return mesh.CreateNormalsAttr()
        # Over a layout: primvars:normals wins over normals, and the layout's
        # indices (if any) would index the recomputed, unindexed values.
        primvar = UsdGeom.PrimvarsAPI(prim).CreatePrimvar(
            "normals", Sdf.ValueTypeNames.Normal3fArray, interpolation
        )
        primvar.BlockIndices()
        return primvar.GetAttr()

    @staticmethod
    def _attr(prim: Usd.Prim, name: str, type_name) -> Usd.Attribute:
        attr = prim.GetAttribute(name)
        return (
            attr
            if attr.IsValid() and attr.HasAuthoredValue()
            else prim.CreateAttribute(name, type_name, False)
        )

    def _define_component(self, name, points, counts, indices, tris, source, color) -> Usd.Prim:
        """``/World/NAME`` (component Xform) and its Mesh ``NAME`` with the source's primvars."""
        xform = UsdGeom.Xform.Define(self._stage, self._world_path().AppendChild(self._unique_name(name)))
        Usd.ModelAPI(xform.GetPrim()).SetKind(Kind.Tokens.component)
        mesh = self._define_mesh(xform.GetPath().AppendChild(xform.GetPath().name), points, counts, indices)
        mesh.CreateDoubleSidedAttr(not _is_closed(tris))
        primvars = UsdGeom.PrimvarsAPI(mesh.GetPrim())
        authored_color = False
        for pv in source.primvars if source is not None else ():
            if pv.name == "normals" or (pv.name == "displayColor" and color is not None):
                continue
            type_name = Sdf.ValueTypeNames.Find(pv.type_name)
            if not type_name:
                continue
            primvar = primvars.CreatePrimvar(pv.name, type_name, pv.interpolation)
            primvar.Set(type_name.type.pythonClass.FromNumpy(np.ascontiguousarray(pv.values)))
            if pv.indices is not None:
                primvar.SetIndices(Vt.IntArray.FromNumpy(np.asarray(pv.indices, dtype=np.int32)))
            authored_color |= pv.name == "displayColor"
        if not authored_color:
            if color is None:
                color = PALETTE[self._palette_next % len(PALETTE)]
                self._palette_next += 1
            mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*color)]))
        return mesh.GetPrim()

    def _freeze_layout(self) -> None:
        self._gather_array = np.concatenate(self._gather)
        self._out_offsets = np.asarray([m.rows.start for m in self._animated])
        self._normal_plan.freeze()

    def _flush_threshold(self) -> int:
        per_frame = 2 + self._velocities + bool(self._normal_plan.slices)
        table_bytes = per_frame * len(self._animated) * self._frames_written * _SAMPLE_REF_BYTES
        return max(self._flush_bytes, min(_TABLE_FACTOR * table_bytes, _MAX_FLUSH_BYTES))

    def _save(self) -> None:
        try:
            saved = self._layer.Save()
        except Tf.ErrorException as error:  # e.g. disk full
            raise OutputError(f"{self._path}: could not save {self._crate_path}: {error}") from error
        if not saved:
            raise OutputError(f"{self._path}: could not save {self._crate_path}")
        self._pending_bytes = 0

    def _unique_name(self, name: str) -> str:
        base = Tf.MakeValidIdentifier(str(name))
        candidate, n = base, 0
        while candidate in self._names:
            n += 1
            candidate = f"{base}_{n}"
        self._names.add(candidate)
        return candidate

    @staticmethod
    def _as_faces(faces: np.ndarray, num_points: int, what: str) -> np.ndarray:
        arr = np.asarray(faces)
        if not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{what}: faces must be integers, got {arr.dtype}")
        if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
            raise ValueError(f"{what}: expected faces of shape (F, 3) with F >= 1, got {arr.shape}")
        if arr.min() < 0 or arr.max() >= num_points:
            raise ValueError(f"{what}: face indices must lie in [0, {num_points})")
        return arr.astype(np.int32)

    def _define_mesh(
        self, path: Sdf.Path, points: np.ndarray, counts: np.ndarray, indices: np.ndarray
    ) -> UsdGeom.Mesh:
        mesh = UsdGeom.Mesh.Define(self._stage, path)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateExtentAttr(_extent(points))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(indices, dtype=np.int32).ravel()))
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        # Simulation meshes are the final surface, not subdivision cages.
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        return mesh

"""Streaming USD output for batches of deforming triangle meshes.

The writer authors one ``Mesh`` prim per simulated body under a ``/World``
Xform and appends ``points`` and ``extent`` time samples frame by frame.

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
from pxr import Sdf, Tf, Usd, UsdGeom, Vt

from .errors import OutputError, SimulationError

__all__ = ["UsdAnimationWriter"]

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


class UsdAnimationWriter:
    """Streams a mesh animation to a USD file (crate for .usd/.usdc, text for .usda).

    Animated meshes are registered with :meth:`add_mesh` before the first
    frame; :meth:`write_frame` then takes the vertices of all of them
    concatenated in registration order. Static geometry (:meth:`add_ground`,
    :meth:`add_static_mesh`) may be added at any time before closing.

    Use as a context manager so that a failed run leaves nothing behind::

        with UsdAnimationWriter("out.usd", fps=60.0, end_frame=99) as writer:
            writer.add_mesh("ball", rest_points, faces)
            for frame in range(100):
                writer.write_frame(frame, positions)

    Geometry is written as given (no axis conversion): `up_axis` and
    `meters_per_unit` only declare how the coordinates are to be read.

    Args:
        path: Output file; the extension selects the format (``.usd`` and
            ``.usdc``: binary crate, ``.usda``: text). Its folder must exist.
        fps: Frame rate [frames/s]; one time code per frame.
        start_frame: First frame number that will be written.
        end_frame: Last frame number that may be written; lowered on
            :meth:`close` to the last frame actually written.
        up_axis: ``"Z"`` or ``"Y"``.
        meters_per_unit: Length of one scene unit [m].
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
        folder = self._path.parent
        # Checked here so that a typo in the output path fails before any
        # simulation time is spent, not at the end of the run.
        if not folder.is_dir():
            raise OutputError(f"{self._path}: output folder {folder} does not exist")
        if self._path.is_dir():
            raise OutputError(f"{self._path}: is a folder, expected a file name")

        self._up_axis = up_axis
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
            layer = Sdf.Layer.CreateNew(self._crate_path, args=args)
            if layer is None:
                raise OutputError(f"{self._path}: could not create USD layer {self._crate_path}")
            self._layer = layer
            self._stage = Usd.Stage.Open(layer)
            stage = self._stage
            world = UsdGeom.Xform.Define(stage, "/World")
            stage.SetDefaultPrim(world.GetPrim())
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
        self._names: set[str] = set()
        # Per animated mesh: attribute paths and first-vertex offsets.
        self._points_paths: list[Sdf.Path] = []
        self._extent_paths: list[Sdf.Path] = []
        self._offsets: list[int] = []
        self._num_vertices = 0
        # Built on the first frame, once the set of animated meshes is final.
        self._offsets_array: np.ndarray | None = None
        self._targets: list[tuple[Sdf.Path, Sdf.Path, slice]] | None = None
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
        """Total vertex count of all animated meshes (rows expected by write_frame)."""
        return self._num_vertices

    # -- scene setup -----------------------------------------------------

    def add_mesh(self, name: str, points: np.ndarray, faces: np.ndarray) -> str:
        """Adds an animated triangle mesh.

        Args:
            name: Desired prim name; made a valid, unique USD identifier.
            points: (n, 3) vertex positions at the initial frame [scene units];
                authored as the default (rest) value of ``points``.
            faces: (F, 3) integer vertex indices of the triangles.

        Returns:
            The prim path of the new mesh.

        Raises:
            RuntimeError: Frames have already been written, or writer closed.
            ValueError: Malformed points or faces.
        """
        self._check_open()
        if self._last_frame is not None:
            raise RuntimeError("animated meshes must be added before the first write_frame()")
        pts = _as_points(points, f"mesh {name!r}")
        tris = self._as_faces(faces, len(pts), f"mesh {name!r}")
        mesh = self._define_mesh(name, pts, np.full(len(tris), 3, dtype=np.int32), tris)
        self._points_paths.append(mesh.GetPointsAttr().GetPath())
        self._extent_paths.append(mesh.GetExtentAttr().GetPath())
        self._offsets.append(self._num_vertices)
        self._num_vertices += len(pts)
        return str(mesh.GetPath())

    def add_static_mesh(self, name: str, points: np.ndarray, faces: np.ndarray) -> str:
        """Adds a triangle mesh that does not move (e.g. a collider).

        Args:
            name: Desired prim name; made a valid, unique USD identifier.
            points: (n, 3) vertex positions [scene units].
            faces: (F, 3) integer vertex indices of the triangles.

        Returns:
            The prim path of the new mesh.
        """
        self._check_open()
        pts = _as_points(points, f"static mesh {name!r}")
        tris = self._as_faces(faces, len(pts), f"static mesh {name!r}")
        mesh = self._define_mesh(name, pts, np.full(len(tris), 3, dtype=np.int32), tris)
        return str(mesh.GetPath())

    def add_ground(self, height: float, half_size: float) -> str:
        """Adds a static square ground quad, normal along the up axis.

        Args:
            height: Position of the plane along the up axis [scene units].
            half_size: Half the side length of the square [scene units].

        Returns:
            The prim path of the ground prim (``/World/Ground`` unless taken).
        """
        self._check_open()
        if not (math.isfinite(half_size) and half_size > 0.0):
            raise ValueError(f"half_size must be positive, got {half_size}")
        if not math.isfinite(height):
            raise ValueError(f"height must be finite, got {height}")
        h = float(half_size)
        # Counter-clockwise seen from +up, so the right-handed normal points up.
        corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]], dtype=np.float32)
        pts = np.empty((4, 3), dtype=np.float32)
        if self._up_axis == "Z":
            pts[:, 0], pts[:, 1], pts[:, 2] = corners[:, 0], corners[:, 1], height
        else:
            # Y up: (x, -z) is counter-clockwise seen from +Y when (x, z) is not.
            pts[:, 0], pts[:, 1], pts[:, 2] = corners[:, 0], height, -corners[:, 1]
        mesh = self._define_mesh("Ground", pts, np.array([4], dtype=np.int32), np.arange(4, dtype=np.int32))
        return str(mesh.GetPath())

    # -- animation -------------------------------------------------------

    def write_frame(self, frame: int, points: np.ndarray) -> None:
        """Appends one frame of all animated meshes.

        Args:
            frame: Frame number (= USD time code); strictly increasing from
                call to call, within [start_frame, end_frame].
            points: (num_vertices, 3) positions of all animated meshes,
                concatenated in add_mesh order [scene units].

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
        pts = np.ascontiguousarray(points, dtype=np.float32)
        if pts.shape != (self._num_vertices, 3):
            raise ValueError(f"expected points of shape ({self._num_vertices}, 3), got {pts.shape}")

        if self._offsets:
            if self._targets is None:
                self._freeze_layout()
            offsets = self._offsets_array
            extents = np.stack(
                (np.minimum.reduceat(pts, offsets, axis=0), np.maximum.reduceat(pts, offsets, axis=0)),
                axis=1,
            )
            # Every vertex enters its mesh's min and max, so a NaN or inf
            # anywhere shows up in the extents: a cheap whole-frame check.
            bad = ~np.isfinite(extents).all(axis=(1, 2))
            if bad.any():
                first = int(np.argmax(bad))
                raise SimulationError(
                    f"frame {frame}: non-finite positions in {bad.sum()} mesh(es), "
                    f"first {self._points_paths[first].GetPrimPath()}"
                )
            layer = self._layer
            time = float(frame)
            # One change notification for the whole frame instead of one per
            # attribute (the open stage listens): ~1 ms/frame for 1000 meshes.
            with Sdf.ChangeBlock():
                for (points_path, extent_path, rows), mesh_extent in zip(self._targets, extents, strict=True):
                    layer.SetTimeSample(points_path, time, Vt.Vec3fArray.FromNumpy(pts[rows]))
                    layer.SetTimeSample(extent_path, time, Vt.Vec3fArray.FromNumpy(mesh_extent))
            self._pending_bytes += pts.nbytes + extents.nbytes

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

    def _freeze_layout(self) -> None:
        # Precomputed slices are ~5x cheaper per frame than np.split.
        ends = [*self._offsets[1:], self._num_vertices]
        self._offsets_array = np.asarray(self._offsets)
        self._targets = [
            (points_path, extent_path, slice(begin, end))
            for points_path, extent_path, begin, end in zip(
                self._points_paths, self._extent_paths, self._offsets, ends, strict=True
            )
        ]

    def _flush_threshold(self) -> int:
        table_bytes = 2 * len(self._offsets) * self._frames_written * _SAMPLE_REF_BYTES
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
        self, name: str, points: np.ndarray, counts: np.ndarray, indices: np.ndarray
    ) -> UsdGeom.Mesh:
        mesh = UsdGeom.Mesh.Define(self._stage, self._world.AppendChild(self._unique_name(name)))
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateExtentAttr(_extent(points))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(indices.ravel()))
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        # Simulation meshes are the final surface, not subdivision cages.
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        return mesh

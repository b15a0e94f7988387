"""Meshes read from USD layouts: a Mesh prim, or every Mesh below a prim.

A Mesh prim's points, face counts and indices are read at the stage's start
time code (when its root layer authors one, else at the default time; an
attribute with time samples only is then read at its first sample), put
through the prim's world transform (``UsdGeom.XformCache`` at that time) and
converted to the simulation's frame: metres (times the stage's
``metersPerUnit``, which USD takes as 0.01 where the layer does not author
it) and Z up (a Y-up stage is turned +90° about X: (x, y, z) -> (x, -z, y)).
The points are then welded and triangulated like a mesh file's
(:func:`~shapematch_warp.meshes.weld_polygons`): the simulated vertices are
in world space, and the mesh's ``source`` keeps the prim's own points, faces
and primvars, with ``source.usd`` naming the layout, the prim, its up axis
and unit. A mesh read from USD always has a source.

Faces wound clockwise in the simulation's frame (``orientation =
"leftHanded"``, or a world transform that mirrors, but not both) have their
corners reversed, so the simulated volume is positive; the source's faces
are reversed with them (first corner kept, faceVarying primvars alike), so a
source face is always counter-clockwise seen from outside in world space.
Faces listed in ``holeIndices`` stay in the source but are not simulated.

Primvars carried: ``displayColor``, every texture-coordinate or ``float2``
primvar (``st``, ``st1`` ...), and the normals (``primvars:normals``, else
the ``normals`` attribute), each with its interpolation and indices as
authored; one whose size does not fit its interpolation is left out.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .meshes import MeshError, TriMesh, weld_polygons
from .topology import Primvar, UsdPrimRef

__all__ = ["UsdMesh", "UsdSourceError", "read_usd_meshes"]

# (x, y, z) of a Y-up stage -> (x, -z, y) Z up, as a matrix acting on row vectors.
_Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

_UV_TYPES = ("texCoord2f[]", "texCoord2d[]", "texCoord2h[]", "float2[]", "double2[]", "half2[]")


class UsdSourceError(MeshError):
    """A USD source cannot be read; ``key`` says which part of its spec is at fault.

    Attributes:
        key: ``"usd"`` (the file) or ``"prim"`` (the prim or the mesh's data).
    """

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(" ".join(message.split()))


@dataclass(frozen=True, eq=False)
class UsdMesh:
    """One Mesh prim of a layout, as a simulated mesh.

    Attributes:
        name: the prim's name, made unique among the meshes of one read.
        prim: the prim's path.
        root: the prim that was asked for: ``prim`` itself, or a parent of it.
        mesh: the welded mesh in world space [m], Z up; ``mesh.source.usd`` names the prim.
        instance_proxy: the prim is an instance proxy (below an instanceable
            prim), where no layer can author opinions.
    """

    name: str
    prim: str
    root: str
    mesh: TriMesh
    instance_proxy: bool = False

    @property
    def from_parent(self) -> bool:
        """The mesh was found below the prim asked for, not named by it."""
        return self.prim != self.root


def _open_stage(file: Path, stages: dict | None):
    from pxr import Usd

    key = str(file)
    if stages is not None and key in stages:
        return stages[key]
    if not file.exists():
        raise UsdSourceError("usd", f"USD file not found: {file}")
    if not file.is_file():
        raise UsdSourceError("usd", f"USD path is not a file: {file}")
    try:
        stage = Usd.Stage.Open(key, Usd.Stage.LoadAll)
    except Exception as exc:  # pxr.Tf.ErrorException for an unreadable or non-USD file
        text = " ".join(str(exc).split())
        if len(text) > 200:
            text = text[:197] + "..."
        raise UsdSourceError("usd", f"cannot open {file} as USD: {text}") from None
    if stage is None:
        raise UsdSourceError("usd", f"cannot open {file} as USD")
    if stages is not None:
        stages[key] = stage
    return stage


def _get(attr, time):
    """An attribute's value at ``time``; at the default time, its first sample if it has no default."""
    from pxr import Usd

    if not attr or not attr.HasValue():
        return None
    value = attr.Get(time)
    if value is None and time.IsDefault() and attr.GetNumTimeSamples():
        value = attr.Get(Usd.TimeCode.EarliestTime())
    return value


def _primvar(name, type_name, values, interpolation, indices, sizes) -> Primvar | None:
    """A checked :class:`Primvar`, or None where its size does not fit its interpolation."""
    if values is None:
        return None
    vals = np.array(values)
    if vals.size == 0 or interpolation not in sizes:
        return None
    idx = None if indices is None or len(indices) == 0 else np.array(indices, dtype=np.int32)
    n = len(idx) if idx is not None else len(vals)
    if idx is not None and (idx.min() < 0 or idx.max() >= len(vals)):
        return None
    want = sizes[interpolation]
    if (want is None and n < 1) or (want is not None and n != want):
        return None
    vals.flags.writeable = False
    if idx is not None:
        idx.flags.writeable = False
    return Primvar(name, type_name, vals, interpolation, idx)


def _primvars(mesh, time, n_points: int, n_faces: int, n_corners: int) -> tuple[Primvar, ...]:
    from pxr import UsdGeom

    sizes = {
        "constant": None,
        "uniform": n_faces,
        "varying": n_points,
        "vertex": n_points,
        "faceVarying": n_corners,
    }
    out = []
    have_normals = False
    for pv in UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvarsWithValues():
        name = str(pv.GetPrimvarName())
        type_name = str(pv.GetTypeName())
        if not (name in ("displayColor", "normals") or type_name in _UV_TYPES):
            continue
        indices = pv.GetIndices(time) if pv.IsIndexed() else None
        p = _primvar(name, type_name, _get(pv.GetAttr(), time), pv.GetInterpolation(), indices, sizes)
        if p is not None:
            out.append(p)
            have_normals = have_normals or name == "normals"
    normals = mesh.GetNormalsAttr()
    if not have_normals and normals.HasAuthoredValue():
        p = _primvar(
            "normals", "normal3f[]", _get(normals, time), mesh.GetNormalsInterpolation(), None, sizes
        )
        if p is not None:
            out.append(p)
    return tuple(out)


def _read_mesh(prim, time, xform_cache, ref: UsdPrimRef, frame: np.ndarray) -> TriMesh:
    from pxr import UsdGeom

    path = str(prim.GetPath())
    mesh = UsdGeom.Mesh(prim)
    points = _get(mesh.GetPointsAttr(), time)
    counts = _get(mesh.GetFaceVertexCountsAttr(), time)
    indices = _get(mesh.GetFaceVertexIndicesAttr(), time)
    if points is None or len(points) == 0:
        raise UsdSourceError("prim", f"Mesh {path} has no points")
    if counts is None or len(counts) == 0 or indices is None or len(indices) == 0:
        raise UsdSourceError("prim", f"Mesh {path} has no faces")
    pts = np.array(points, dtype=np.float64).reshape(-1, 3)
    counts = np.array(counts, dtype=np.int64)
    indices = np.array(indices, dtype=np.int64)

    world = np.array(xform_cache.GetLocalToWorldTransform(prim), dtype=np.float64)
    linear = world[:3, :3]
    det = float(np.linalg.det(linear)) if np.isfinite(world).all() else math.nan
    scale = float(np.abs(linear).max()) if np.isfinite(world).all() else 0.0
    if not math.isfinite(det) or abs(det) <= 1e-12 * scale**3 or scale == 0.0:
        raise UsdSourceError("prim", f"Mesh {path} has a singular world transform (det {det:.3g})")
    sim_points = (pts @ linear + world[3, :3]) @ frame
    left = str(mesh.GetOrientationAttr().Get(time) or "rightHanded") == "leftHanded"
    holes = _get(mesh.GetHoleIndicesAttr(), time)
    primvars = _primvars(mesh, time, len(pts), len(counts), len(indices))
    try:
        return weld_polygons(
            sim_points,
            counts,
            indices,
            primvars=primvars,
            usd=ref,
            reverse_winding=left != (det < 0.0),
            hole_faces=None if holes is None else np.array(holes, dtype=np.int64),
        )
    except MeshError as exc:
        raise UsdSourceError("prim", f"Mesh {path} {exc}") from None


def _unique(names: list[str]) -> list[str]:
    seen: set[str] = set()
    out = []
    for n in names:
        name, k = n, 1
        while name in seen:
            name, k = f"{n}_{k}", k + 1
        seen.add(name)
        out.append(name)
    return out


def read_usd_meshes(
    file: str | os.PathLike, prim: str | None = None, *, stages: dict | None = None
) -> list[UsdMesh]:
    """The Mesh prim at ``prim``, or every Mesh below it, as simulated meshes (see the module docstring).

    Args:
        file: the USD file (any format USD opens: usda, usdc, usdz).
        prim: an absolute prim path; default the stage's defaultPrim. A
            Mesh gives one mesh; any other prim gives every Mesh below it
            (active and loaded ones, instance proxies included), in
            traversal order.
        stages: a dict that caches opened stages by absolute file name, or None.

    Returns:
        One :class:`UsdMesh` per Mesh prim, named from the prim names.

    Raises:
        UsdSourceError: missing or non-USD file (key ``"usd"``); no
            defaultPrim, an invalid path, no prim there, no Mesh at or below
            it, or a Mesh with no points or faces, non-finite used points,
            bad face indices or a singular world transform (key ``"prim"``).
            The message is one line and names the file or prim.
    """
    from pxr import Sdf, Usd, UsdGeom

    path = Path(os.fspath(file)).expanduser().resolve()
    stage = _open_stage(path, stages)
    if prim is None:
        root = stage.GetDefaultPrim()
        if not root:
            raise UsdSourceError("prim", f'{path} has no defaultPrim; give prim = "/path/to/mesh"')
    else:
        if (
            not Sdf.Path.IsValidPathString(prim)
            or not Sdf.Path(prim).IsAbsolutePath()
            or not (Sdf.Path(prim).IsPrimPath() or prim == "/")
        ):
            raise UsdSourceError("prim", f"{prim!r} is not an absolute prim path such as /World/Props/Crate")
        root = stage.GetPrimAtPath(prim)
        if not root:
            raise UsdSourceError("prim", f"no prim at {prim} in {path}")

    layer = stage.GetRootLayer()
    time = Usd.TimeCode(stage.GetStartTimeCode()) if layer.HasStartTimeCode() else Usd.TimeCode.Default()
    up_axis = str(UsdGeom.GetStageUpAxis(stage))
    meters_per_unit = float(UsdGeom.GetStageMetersPerUnit(stage))
    if not (math.isfinite(meters_per_unit) and meters_per_unit > 0.0):
        raise UsdSourceError("usd", f"{path} has metersPerUnit {meters_per_unit}; it must be > 0")
    frame = meters_per_unit * (_Y_UP_TO_Z_UP if up_axis == "Y" else np.eye(3))

    if root.IsA(UsdGeom.Mesh):
        prims = [root]
    else:
        predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
        prims = [p for p in Usd.PrimRange(root, predicate) if p.IsA(UsdGeom.Mesh)]
        if not prims:
            found = sorted({str(p.GetTypeName()) or "untyped" for p in Usd.PrimRange(root, predicate)})
            raise UsdSourceError(
                "prim", f"no Mesh at or below {root.GetPath()} in {path} (found {', '.join(found)})"
            )
    cache = UsdGeom.XformCache(time)
    meshes = []
    for p, name in zip(prims, _unique([p.GetName() for p in prims]), strict=True):
        ref = UsdPrimRef(
            file=str(path), prim=str(p.GetPath()), up_axis=up_axis, meters_per_unit=meters_per_unit
        )
        mesh = _read_mesh(p, time, cache, ref, frame)
        meshes.append(UsdMesh(name, ref.prim, str(root.GetPath()), mesh, p.IsInstanceProxy()))
    return meshes

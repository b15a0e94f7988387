"""Scene files: the TOML format of a :class:`~shapematch_warp.scene.Scene`, and its reader.

Every key, its unit and default is in ``docs/scenes.md``; an unknown key
anywhere is an error, so a typo never falls back to a default. Meshes are
built or read once per distinct primitive, file or USD prim and shared by the
objects using them, so 10 000 copies build in about a second.
"""

from __future__ import annotations

import difflib
import math
import os
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from .builder import (
    MAX_CONTACT_PROJECTIONS,
    MAX_SDF_RESOLUTION,
    PRECISIONS,
    Clusters,
    Material,
    Plasticity,
)
from .errors import SceneError
from .kernels.polar import POLAR_METHODS
from .kernels.types import FIT_NAMES, MODEL_NAMES, PIN_NAMES
from .meshes import PRIMITIVES, USD_SUFFIXES, MeshError, Param, TriMesh, load_mesh, make_primitive
from .model import Collisions, Sleep
from .scene import (
    DEFAULT_STIFFNESS,
    MAX_OBJECTS,
    ColliderSpec,
    GroundSettings,
    ObjectSpec,
    OutputSettings,
    Scene,
    SimulationSettings,
)
from .usd_source import UsdMesh, UsdSourceError, read_usd_meshes

__all__ = ["load_scene", "parse_scene", "scene_from_data"]

_MISSING = object()

_TOP_KEYS = ("simulation", "ground", "collisions", "sleep", "output", "colliders", "objects")
_SLEEP_KEYS = ("distance", "time")
_COLLISIONS_KEYS = ("thickness", "restitution", "friction", "resolution", "iterations", "max_push_speed")
_COLLIDER_KEYS = {
    "plane": ("point", "normal"),
    "sphere": ("center", "radius"),
    "box": ("center", "extents", "rotation"),
    "mesh": ("mesh", "position", "rotation", "scale", "search"),
}
_COLLIDER_COMMON = ("type", "name", "restitution", "friction")
_SIMULATION_KEYS = (
    "fps", "substeps", "frames", "gravity", "precision", "polar", "polar_iterations", "max_error",
)  # fmt: skip
_GROUND_KEYS = ("height", "restitution", "friction", "half_size")
_OBJECT_KEYS = (
    "name", "mesh", "position", "rotation", "scale", "velocity", "angular_velocity", "mass", "density",
    "model", "stiffness", "alpha", "beta", "damping", "fit", "pinned", "pin", "copies", "clusters",
    "plasticity", "color",
)  # fmt: skip
_PINNED_KEYS = ("indices", "box")
_CLUSTERS_KEYS = ("cell", "count", "overlap")
_PLASTICITY_KEYS = ("yield", "creep", "max")
_COPIES_KEYS = ("count", "spacing", "jitter", "random_rotation", "seed")
_OUTPUT_KEYS = ("start_frame", "frame_step", "up_axis", "velocities", "normals", "layer")
_USD_KEYS = ("usd", "prim")


# ---------------------------------------------------------------------------
# Loading


def load_scene(path: str | os.PathLike) -> Scene:
    """Reads and validates a scene file.

    Mesh and USD files named in it are resolved relative to the scene file's folder.

    Raises:
        SceneError: the file cannot be read, is not TOML, or holds an
            invalid value; the message names the file and the key.
    """
    file = os.fspath(path)
    try:
        data = Path(file).read_bytes()
    except OSError as exc:
        raise SceneError(file, None, f"cannot read scene file: {exc.strerror or exc}") from exc
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SceneError(file, None, f"not a UTF-8 text file ({exc.reason} at byte {exc.start})") from exc
    return parse_scene(text, file=file, base_dir=Path(file).parent)


def parse_scene(text: str, *, file: str = "<scene>", base_dir: str | os.PathLike | None = None) -> Scene:
    """Validates scene TOML given as a string (see the module docstring for the keys).

    Args:
        text: the TOML document.
        file: name used in error messages.
        base_dir: folder that relative mesh paths start from (default: the
            current folder).

    Raises:
        SceneError: invalid TOML or an invalid value.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(file, None, f"invalid TOML: {exc}") from exc
    return scene_from_data(data, file=file, base_dir=base_dir)


def scene_from_data(
    data: Mapping[str, Any], *, file: str = "<scene>", base_dir: str | os.PathLike | None = None
) -> Scene:
    """Validates a scene already parsed from TOML (a dict of TOML values, as ``tomllib`` gives).

    Args:
        data: the scene's tables; not modified.
        file: name used in error messages.
        base_dir: folder that relative mesh paths start from (default: the current folder).

    Raises:
        SceneError: an invalid value; the message names ``file`` and the key.
    """
    if not isinstance(data, Mapping):
        raise SceneError(file, None, f"must be a table of scene keys, {_got(data)}")
    reader = _Reader(file, Path(base_dir) if base_dir is not None else Path("."))
    return reader.scene(dict(data), Path(file) if file != "<scene>" else None)


# ---------------------------------------------------------------------------
# Validation helpers


def _is_int(v: Any) -> bool:
    # bool is an int subclass: `substeps = true` must not read as 1.
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _toml_type(v: Any) -> str:
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, int):
        return "integer"
    if isinstance(v, float):
        return "float"
    if isinstance(v, str):
        return "string"
    if isinstance(v, list):
        return "array"
    if isinstance(v, dict):
        return "table"
    return "date/time"


def _show(v: Any) -> str:
    """A value as it would look in the TOML file, shortened."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, str):
        text = '"' + v.replace('"', '\\"') + '"'
    elif isinstance(v, list):
        text = "[" + ", ".join(_show(x) for x in v) + "]"
    elif isinstance(v, dict):
        text = "{" + ", ".join(f"{k} = {_show(x)}" for k, x in v.items()) + "}"
    else:
        text = str(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _got(v: Any) -> str:
    return f"got {_toml_type(v)} {_show(v)}"


def _fmt(x: float) -> str:
    return f"{x:g}"


def _euler_xyz_deg(angles) -> np.ndarray:
    """R = Rz(c) Ry(b) Rx(a) for angles (a, b, c) [deg]: about fixed X, then Y, then Z."""
    a, b, c = np.radians(angles)
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    ry = np.array([[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]])
    rz = np.array([[cc, -sc, 0.0], [sc, cc, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """n uniformly distributed rotation matrices [n, 3, 3]."""
    # A normalised 4D Gaussian is a uniform unit quaternion; its sign is irrelevant.
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=1,
    )


class _Table:
    """A TOML table being validated; knows its key path and its allowed keys."""

    def __init__(self, reader: _Reader, data: Mapping[str, Any], path: str, allowed: Iterable[str]):
        self.r = reader
        self.data = data
        self.path = path
        allowed = tuple(allowed)
        for k in data:
            if k not in allowed:
                close = difflib.get_close_matches(k, allowed, n=1)
                hint = f"did you mean {close[0]!r}?" if close else f"allowed: {', '.join(allowed)}"
                reader.fail(self.key(k), f"unknown key; {hint}")

    def key(self, k: str) -> str:
        return f"{self.path}.{k}" if self.path else k

    def has(self, k: str) -> bool:
        return k in self.data

    def fail(self, k: str | None, message: str) -> NoReturn:
        self.r.fail(self.key(k) if k else self.path, message)

    def raw(self, k: str, default: Any = _MISSING) -> Any:
        if k in self.data:
            return self.data[k]
        if default is _MISSING:
            self.fail(k, "is required but missing")
        return default

    def number(self, k: str, default: Any = _MISSING, **bounds) -> float:
        return self.r.number(self.key(k), self.raw(k, default), **bounds)

    def integer(self, k: str, default: Any = _MISSING, ge: int | None = None, le: int | None = None) -> int:
        v = self.raw(k, default)
        if not _is_int(v):
            self.fail(k, f"must be an integer, {_got(v)}")
        if ge is not None and v < ge:
            self.fail(k, f"must be >= {ge}, got {v}")
        if le is not None and v > le:
            self.fail(k, f"must be <= {le}, got {v}")
        return int(v)

    def string(self, k: str, default: Any = _MISSING, choices: Iterable[str] | None = None) -> str:
        v = self.raw(k, default)
        if not isinstance(v, str):
            self.fail(k, f"must be a string, {_got(v)}")
        if choices is not None and v not in choices:
            self.fail(k, f"must be one of {', '.join(_show(c) for c in choices)}, got {_show(v)}")
        return v

    def boolean(self, k: str, default: Any = _MISSING) -> bool:
        v = self.raw(k, default)
        if not isinstance(v, bool):
            self.fail(k, f"must be true or false, {_got(v)}")
        return v

    def vec3(self, k: str, default: Any = _MISSING, scalar_ok: bool = False, **bounds) -> tuple:
        """Three numbers (or, with ``scalar_ok``, one number for all three)."""
        v = self.raw(k, default)
        if scalar_ok and _is_number(v):
            x = self.r.number(self.key(k), v, **bounds)
            return (x, x, x)
        if not isinstance(v, list) or len(v) != 3:
            what = "a number or an array of 3 numbers" if scalar_ok else "an array of 3 numbers"
            self.fail(k, f"must be {what}, {_got(v)}")
        return tuple(self.r.number(f"{self.key(k)}[{i}]", x, **bounds) for i, x in enumerate(v))

    def table(self, k: str, allowed: Iterable[str]) -> _Table | None:
        if k not in self.data:
            return None
        v = self.data[k]
        if not isinstance(v, dict):
            self.fail(k, f"must be a table, {_got(v)}")
        return _Table(self.r, v, self.key(k), allowed)


class _Reader:
    """Validates one scene document; caches its meshes."""

    def __init__(self, file: str, base_dir: Path):
        self.file = file
        self.base_dir = base_dir
        self.meshes: dict[tuple, TriMesh] = {}
        self.usd_meshes: dict[tuple, list[UsdMesh]] = {}
        self.stages: dict = {}
        # Per object from USD, in order: (object name, table key, its UsdMesh).
        self.usd_objects: list[tuple[str, str, UsdMesh]] = []

    def fail(self, key: str | None, message: str) -> NoReturn:
        raise SceneError(self.file, key, message)

    def number(
        self,
        key: str,
        v: Any,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
        unit: str = "",
    ) -> float:
        u = f" [{unit}]" if unit else ""
        if not _is_number(v):
            self.fail(key, f"must be a number{u}, {_got(v)}")
        x = float(v)
        if not math.isfinite(x):
            self.fail(key, f"must be finite, got {_show(x)}")
        if gt is not None and not x > gt:
            self.fail(key, f"must be > {_fmt(gt)}{u}, got {_show(v)}")
        if ge is not None and le is not None and not ge <= x <= le:
            self.fail(key, f"must be in [{_fmt(ge)}, {_fmt(le)}], got {_show(v)}")
        if ge is not None and not x >= ge:
            self.fail(key, f"must be >= {_fmt(ge)}{u}, got {_show(v)}")
        if le is not None and not x <= le:
            self.fail(key, f"must be <= {_fmt(le)}{u}, got {_show(v)}")
        return x

    # -- tables ----------------------------------------------------------

    def scene(self, data: dict, path: Path | None) -> Scene:
        top = _Table(self, data, "", _TOP_KEYS)
        sim_table = top.table("simulation", _SIMULATION_KEYS)
        simulation = self.simulation(sim_table) if sim_table is not None else SimulationSettings()
        ground_table = top.table("ground", _GROUND_KEYS)
        ground = self.ground(ground_table) if ground_table is not None else None
        collisions_table = top.table("collisions", _COLLISIONS_KEYS)
        collisions = self.collisions(collisions_table) if collisions_table is not None else None
        sleep_table = top.table("sleep", _SLEEP_KEYS)
        sleep = self.sleep(sleep_table) if sleep_table is not None else None
        colliders = self.colliders(data.get("colliders", []))
        output_table = top.table("output", _OUTPUT_KEYS)

        entries = data.get("objects", _MISSING)
        if entries is _MISSING:
            self.fail("objects", "the scene has no objects; add at least one [[objects]] table")
        if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
            self.fail("objects", f"must be an array of tables ([[objects]]), {_got(entries)}")
        if not entries:
            self.fail("objects", "the scene has no objects; add at least one [[objects]] table")
        objects: list[ObjectSpec] = []
        for index, entry in enumerate(entries):
            objects.extend(self.objects(_Table(self, entry, f"objects[{index}]", _OBJECT_KEYS), index))
            if len(objects) > MAX_OBJECTS:
                self.fail(f"objects[{index}]", f"the scene has more than {MAX_OBJECTS} objects")
        output = self.output(output_table) if output_table is not None else OutputSettings()
        return Scene(
            file=self.file, path=path, simulation=simulation, ground=ground, objects=objects,
            collisions=collisions, colliders=colliders, sleep=sleep, output=output,
        )  # fmt: skip

    def output(self, t: _Table) -> OutputSettings:
        d = OutputSettings()
        try:
            out = OutputSettings(
                start_frame=t.integer("start_frame", d.start_frame),
                frame_step=t.integer("frame_step", d.frame_step, ge=1),
                up_axis=t.string("up_axis", d.up_axis, choices=("Z", "Y")),
                velocities=t.boolean("velocities", d.velocities),
                normals=t.boolean("normals", d.normals),
                layer=t.string("layer", d.layer, choices=("full", "over")),
            )
        except ValueError as exc:
            t.fail(None, str(exc))
        if out.layer == "over":
            self.check_over(t)
        return out

    def check_over(self, t: _Table) -> None:
        """``layer = "over"``: objects read from USD, one per prim, from layouts of one frame."""
        if not self.usd_objects:
            t.fail(
                "layer",
                '"over" writes opinions on prims read from USD; no object here has mesh = { usd = ... }',
            )
        frames = {
            (u.mesh.source.usd.up_axis, u.mesh.source.usd.meters_per_unit) for _, _, u in self.usd_objects
        }
        if len(frames) > 1:
            shown = ", ".join(f"{a} up at {_fmt(m)} m per unit" for a, m in sorted(frames))
            t.fail("layer", f'"over" needs layouts of one up axis and unit; the objects come from {shown}')
        seen: dict[tuple[str, str], str] = {}
        for _, key, u in self.usd_objects:
            ref = (u.mesh.source.usd.file, u.prim)
            if ref in seen:
                where = f"{key} has copies of" if seen[ref] == key else f"{seen[ref]} and {key} both read"
                t.fail("layer", f'"over" writes each object at its source prim; {where} {u.prim}')
            seen[ref] = key
            if u.instance_proxy:
                t.fail("layer", f'"over" cannot write {u.prim} ({key}): it is an instance proxy')

    def collisions(self, t: _Table) -> Collisions:
        d = Collisions()
        return Collisions(
            thickness=t.number("thickness", d.thickness, ge=0.0, unit="m"),
            restitution=t.number("restitution", d.restitution, ge=0.0, le=1.0),
            friction=t.number("friction", d.friction, ge=0.0),
            resolution=t.integer("resolution", d.resolution, ge=4, le=MAX_SDF_RESOLUTION),
            iterations=t.integer("iterations", d.iterations, ge=1, le=MAX_CONTACT_PROJECTIONS),
            max_push_speed=t.number("max_push_speed", d.max_push_speed, gt=0.0, unit="m/s"),
        )

    def sleep(self, t: _Table) -> Sleep:
        d = Sleep()
        return Sleep(
            distance=t.number("distance", d.distance, gt=0.0, unit="m"),
            time=t.number("time", d.time, gt=0.0, unit="s"),
        )

    def colliders(self, entries: Any) -> list[ColliderSpec]:
        if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
            self.fail("colliders", f"must be an array of tables ([[colliders]]), {_got(entries)}")
        out = []
        for index, entry in enumerate(entries):
            key = f"colliders[{index}]"
            kind = entry.get("type", _MISSING)
            if kind is _MISSING:
                self.fail(key, f"needs type = one of {', '.join(_show(k) for k in _COLLIDER_KEYS)}")
            if not isinstance(kind, str) or kind not in _COLLIDER_KEYS:
                self.fail(
                    f"{key}.type",
                    f"must be one of {', '.join(_show(k) for k in _COLLIDER_KEYS)}, got {_show(kind)}",
                )
            t = _Table(self, entry, key, _COLLIDER_COMMON + _COLLIDER_KEYS[kind])
            name = t.string("name", f"{kind}_{index}")
            params = {
                "restitution": t.number("restitution", 0.4, ge=0.0, le=1.0),
                "friction": t.number("friction", 0.5, ge=0.0),
            }
            if kind == "plane":
                params["point"] = t.vec3("point", [0.0, 0.0, 0.0], unit="m")
                params["normal"] = t.vec3("normal")
            elif kind == "sphere":
                params["center"] = t.vec3("center", unit="m")
                params["radius"] = t.number("radius", gt=0.0, unit="m")
            elif kind == "box":
                params["center"] = t.vec3("center", unit="m")
                params["half_extents"] = tuple(
                    0.5 * e for e in t.vec3("extents", scalar_ok=True, gt=0.0, unit="m")
                )
                params["rotation"] = _euler_xyz_deg(t.vec3("rotation", [0.0, 0.0, 0.0], unit="deg"))
            else:
                mesh, _ = self.mesh(t)
                params.update(
                    vertices=mesh.vertices,
                    faces=mesh.faces,
                    position=t.vec3("position", [0.0, 0.0, 0.0], unit="m"),
                    rotation=_euler_xyz_deg(t.vec3("rotation", [0.0, 0.0, 0.0], unit="deg")),
                    scale=t.vec3("scale", 1.0, scalar_ok=True, gt=0.0),
                    search=t.number("search", 0.1, gt=0.0, unit="m"),
                )
            out.append(ColliderSpec(kind, name, params, key))
        return out

    def simulation(self, t: _Table) -> SimulationSettings:
        d = SimulationSettings()
        max_error = None
        if t.has("max_error"):
            max_error = t.number("max_error", gt=0.0)
            if not max_error < 1.0:
                shown = _show(t.raw("max_error"))
                t.fail("max_error", f"must be in (0, 1) (a fraction of the object's size), got {shown}")
        return SimulationSettings(
            fps=t.number("fps", d.fps, gt=0.0, unit="1/s"),
            substeps=t.integer("substeps", d.substeps, ge=1),
            frames=t.integer("frames", d.frames, ge=0),
            gravity=t.vec3("gravity", list(d.gravity), unit="m/s²"),
            precision=t.string("precision", d.precision, choices=tuple(PRECISIONS)),
            polar=t.string("polar", d.polar, choices=POLAR_METHODS),
            polar_iterations=t.integer("polar_iterations", d.polar_iterations, ge=1),
            max_error=max_error,
        )

    def ground(self, t: _Table) -> GroundSettings:
        d = GroundSettings()
        half = t.number("half_size", gt=0.0, unit="m") if t.has("half_size") else None
        return GroundSettings(
            height=t.number("height", d.height, unit="m"),
            restitution=t.number("restitution", d.restitution, ge=0.0, le=1.0),
            friction=t.number("friction", d.friction, ge=0.0),
            half_size=half,
        )

    def objects(self, t: _Table, index: int) -> list[ObjectSpec]:
        """The object(s) of one [[objects]] table: one, a grid of copies, or one per USD Mesh."""
        sources = self.object_meshes(t)
        parent = sources[0][2] is not None and sources[0][2].from_parent
        if parent:
            prefix = t.string("name") if t.has("name") else None
            names = [f"{prefix}_{n}" if prefix else n for _, n, _ in sources]
        else:
            names = [t.string("name", sources[0][1])]
        for n in names:
            if not n.strip():
                t.fail("name", "must not be empty")
        position = t.vec3("position", [0.0, 0.0, 0.0], unit="m")
        rotation = _euler_xyz_deg(t.vec3("rotation", [0.0, 0.0, 0.0], unit="deg"))
        scale = t.vec3("scale", 1.0, scalar_ok=True, gt=0.0)
        velocity = t.vec3("velocity", [0.0, 0.0, 0.0], unit="m/s")
        angular_velocity = t.vec3("angular_velocity", [0.0, 0.0, 0.0], unit="rad/s")
        colors = self.colors(t)

        if t.has("mass") and t.has("density"):
            t.fail("density", "give mass or density, not both")
        density = t.number("density", gt=0.0, unit="kg/m³") if t.has("density") else None
        mass = None if density is not None else t.number("mass", 1.0, gt=0.0, unit="kg")
        material = self.material(t)
        pin = t.string("pin", "clamp", choices=tuple(PIN_NAMES))
        if t.has("pin") and not t.has("pinned"):
            t.fail("pin", "says how pinned vertices weigh in the fit: give pinned = { ... } too")
        clusters = self.clusters(t)
        plasticity = self.plasticity(t)
        copies = t.table("copies", _COPIES_KEYS)
        if copies is not None and parent:
            copies.fail(
                None,
                f"needs a single mesh; {sources[0][2].root} is a parent of {len(sources)} Mesh prims "
                "(give the path of one Mesh as prim)",
            )

        out: list[ObjectSpec] = []
        for m, (mesh, _, usd) in enumerate(sources):
            if density is not None and not (mesh.is_watertight and mesh.volume > 0.0):
                what = f"the mesh {usd.prim}" if usd is not None and parent else "this one"
                t.fail(
                    "density",
                    f"needs a closed, outward-wound mesh to have a volume; {what} is not, give mass instead",
                )
            base = {
                "key": t.path,
                "mesh": mesh,
                "material": material,
                "scale": scale,
                "velocity": velocity,
                "angular_velocity": angular_velocity,
                "mass": mass,
                "density": density,
                "pinned": self.pinned(t, mesh, scale),
                "pin": pin,
                "clusters": clusters,
                "plasticity": plasticity,
            }
            if copies is None:
                color = colors[m % len(colors)] if colors else None
                out.append(
                    ObjectSpec(name=names[m], position=position, rotation=rotation, color=color, **base)
                )
            else:
                out.extend(self.copies(copies, index, names[m], position, rotation, colors, base))
        for obj, (_, _, usd) in zip(out, sources * (len(out) // len(sources)), strict=True):
            if usd is not None:
                self.usd_objects.append((obj.name, t.path, usd))
        return out

    def copies(
        self, copies: _Table, index: int, name: str, position, rotation, colors, base: dict
    ) -> list[ObjectSpec]:
        """The grid of copies of one object."""
        count = copies.raw("count")
        if not (isinstance(count, list) and len(count) == 3):
            copies.fail("count", f"must be an array of 3 integers [nx, ny, nz], {_got(count)}")
        for i, c in enumerate(count):
            if not _is_int(c) or c < 1:
                self.fail(f"{copies.key('count')}[{i}]", f"must be an integer >= 1, {_got(c)}")
        nx, ny, nz = count
        n = nx * ny * nz
        if n > MAX_OBJECTS:
            copies.fail("count", f"{nx} x {ny} x {nz} = {n} copies is more than {MAX_OBJECTS}")
        spacing = np.array(copies.vec3("spacing", scalar_ok=True, unit="m"))
        jitter = np.array(copies.vec3("jitter", 0.0, scalar_ok=True, ge=0.0, unit="m"))
        random_rotation = copies.boolean("random_rotation", False)
        seed = copies.integer("seed", 0, ge=0)

        rng = np.random.default_rng([seed, index])
        # Both draws always happen, so that turning one feature on does not
        # change the other's numbers.
        offsets = rng.uniform(-1.0, 1.0, size=(n, 3)) * jitter
        rotations = _random_rotations(rng, n) @ rotation if random_rotation else None
        k, j, i = np.unravel_index(np.arange(n), (nz, ny, nx))
        grid = np.stack([i, j, k], axis=1) * spacing + np.asarray(position) + offsets
        width = max(4, len(str(n - 1)))
        return [
            ObjectSpec(
                name=f"{name}_{c:0{width}d}",
                position=tuple(float(p) for p in grid[c]),
                rotation=rotation if rotations is None else rotations[c],
                color=colors[c % len(colors)] if colors else None,
                **base,
            )
            for c in range(n)
        ]

    def colors(self, t: _Table) -> list[tuple[float, float, float]] | None:
        """``color``: one [r, g, b], or a list of them (cycled over copies or meshes)."""
        if not t.has("color"):
            return None
        v = t.raw("color")
        key = t.key("color")
        hint = "[r, g, b] (linear, each in [0, 1]) or an array of them"
        if not isinstance(v, list) or not v:
            self.fail(key, f"must be {hint}, {_got(v)}")
        entries = [(key, v)] if not isinstance(v[0], list) else [(f"{key}[{i}]", c) for i, c in enumerate(v)]
        out = []
        for k, c in entries:
            if not isinstance(c, list) or len(c) != 3:
                self.fail(k, f"must be {hint}, {_got(c)}")
            out.append(tuple(self.number(f"{k}[{i}]", x, ge=0.0, le=1.0) for i, x in enumerate(c)))
        return out

    def clusters(self, t: _Table) -> Clusters | None:
        c = t.table("clusters", _CLUSTERS_KEYS)
        if c is None:
            return None
        if c.has("cell") == c.has("count"):
            c.fail(None, "give cell [m] or count [nx, ny, nz], exactly one")
        overlap = c.number("overlap", 0.5, ge=0.0, le=1.0)
        if c.has("cell"):
            return Clusters(cell=c.number("cell", gt=0.0, unit="m"), overlap=overlap)
        count = c.raw("count")
        if not (isinstance(count, list) and len(count) == 3):
            c.fail("count", f"must be an array of 3 integers [nx, ny, nz], {_got(count)}")
        for i, n in enumerate(count):
            if not _is_int(n) or n < 1:
                self.fail(f"{c.key('count')}[{i}]", f"must be an integer >= 1, {_got(n)}")
        return Clusters(count=tuple(count), overlap=overlap)

    def plasticity(self, t: _Table) -> Plasticity | None:
        p = t.table("plasticity", _PLASTICITY_KEYS)
        if p is None:
            return None
        return Plasticity(
            yield_strain=p.number("yield", 0.05, ge=0.0),
            creep=p.number("creep", 10.0, ge=0.0, unit="1/s"),
            max_strain=p.number("max", 0.5, ge=0.0),
        )

    def material(self, t: _Table) -> Material:
        model = t.string("model", "linear", choices=tuple(MODEL_NAMES))
        if t.has("stiffness") and t.has("alpha"):
            t.fail("alpha", "give stiffness or alpha, not both")
        stiffness = alpha = None
        if t.has("alpha"):
            alpha = t.number("alpha", gt=0.0)
            if alpha > 1.0:
                t.fail("alpha", f"must be in (0, 1], got {_show(t.raw('alpha'))}")
        else:
            stiffness = t.number("stiffness", DEFAULT_STIFFNESS, ge=0.0, unit="1/s²")
        return Material(
            model=model,
            stiffness=stiffness,
            alpha=alpha,
            beta=t.number("beta", 0.5, ge=0.0, le=1.0),
            damping=t.number("damping", 0.0, ge=0.0, unit="1/s"),
            fit=t.string("fit", "conservative", choices=tuple(FIT_NAMES)),
        )

    def pinned(self, t: _Table, mesh: TriMesh, scale: tuple) -> np.ndarray | None:
        p = t.table("pinned", _PINNED_KEYS)
        if p is None:
            return None
        n = mesh.n_vertices
        if p.has("indices") and p.has("box"):
            p.fail("box", "give indices or box, not both")
        if p.has("indices"):
            v = p.raw("indices")
            if not isinstance(v, list) or not v:
                p.fail("indices", f"must be a non-empty array of vertex indices, {_got(v)}")
            for i, x in enumerate(v):
                key = f"{p.key('indices')}[{i}]"
                if not _is_int(x):
                    self.fail(key, f"must be an integer vertex index, {_got(x)}")
                if not 0 <= x < n:
                    self.fail(key, f"vertex index {x} out of range 0..{n - 1} (the mesh has {n} vertices)")
            return np.unique(np.asarray(v, dtype=np.int64))
        if p.has("box"):
            v = p.raw("box")
            if not (isinstance(v, list) and len(v) == 2 and all(isinstance(c, list) for c in v)):
                p.fail("box", f"must be two corners [[x0, y0, z0], [x1, y1, z1]], {_got(v)}")
            corners = []
            for c, corner in enumerate(v):
                key = f"{p.key('box')}[{c}]"
                if len(corner) != 3:
                    self.fail(key, f"must be an array of 3 numbers [m], {_got(corner)}")
                corners.append([self.number(f"{key}[{i}]", x, unit="m") for i, x in enumerate(corner)])
            lo, hi = np.array(corners)
            if np.any(lo > hi):
                p.fail("box", "the first corner must be the minimum and the second the maximum")
            local = mesh.vertices * np.asarray(scale)
            # A hair of tolerance so that a box drawn exactly on a face of the
            # mesh catches the vertices of that face despite round-off.
            tol = 1e-9 * max(1.0, float(np.abs(local).max()))
            inside = np.all((local >= lo - tol) & (local <= hi + tol), axis=1)
            if not inside.any():
                lo_v, hi_v = (
                    ", ".join(f"{c:.3g}" for c in corner) for corner in (local.min(0), local.max(0))
                )
                span = f"[[{lo_v}], [{hi_v}]]"
                p.fail("box", f"pins no vertex; the mesh (after scale, before rotation) spans {span}")
            return np.flatnonzero(inside)
        p.fail(None, "give indices = [...] or box = [[x0, y0, z0], [x1, y1, z1]]")

    def object_meshes(self, t: _Table) -> list[tuple[TriMesh, str, UsdMesh | None]]:
        """An object table's meshes with their default names: one, or one per USD Mesh below a prim."""
        spec = t.raw("mesh")
        if isinstance(spec, dict) and "usd" in spec:
            return [(u.mesh, u.name, u) for u in self.usd(spec, t.key("mesh"))]
        mesh, name = self.mesh(t)
        return [(mesh, name, None)]

    def usd(self, spec: dict, key: str) -> list[UsdMesh]:
        """``mesh = { usd = ..., prim = ... }`` (cached per file and prim)."""
        for other in ("primitive", "path"):
            if other in spec:
                self.fail(f"{key}.{other}", "give one of primitive, path or usd")
        _Table(self, spec, key, _USD_KEYS)
        raw = spec["usd"]
        if not isinstance(raw, str) or not raw:
            self.fail(f"{key}.usd", f"must be a USD file path string, {_got(raw)}")
        prim = spec.get("prim")
        if prim is not None and (not isinstance(prim, str) or not prim):
            self.fail(f"{key}.prim", f'must be a prim path string such as "/World/Props", {_got(prim)}')
        file = (self.base_dir / Path(raw).expanduser()).resolve()
        cache_key = (str(file), prim)
        if cache_key not in self.usd_meshes:
            try:
                self.usd_meshes[cache_key] = read_usd_meshes(file, prim, stages=self.stages)
            except UsdSourceError as exc:
                self.fail(f"{key}.{exc.key}", str(exc))
        return self.usd_meshes[cache_key]

    def mesh(self, t: _Table) -> tuple[TriMesh, str]:
        """The object's or collider's mesh (cached per primitive or file) and its default name.

        A USD prim with several Meshes below it gives their union (for colliders).
        """
        spec = t.raw("mesh")
        key = t.key("mesh")
        if not isinstance(spec, dict):
            self.fail(
                key, f'must be a table, e.g. {{ primitive = "icosphere" }} or {{ path = ... }}, {_got(spec)}'
            )
        if "usd" in spec:
            found = self.usd(spec, key)
            if len(found) == 1:
                return found[0].mesh, found[0].name
            offsets = np.cumsum([0] + [u.mesh.n_vertices for u in found[:-1]])
            union = TriMesh(
                np.concatenate([u.mesh.vertices for u in found]),
                np.concatenate([u.mesh.faces + o for u, o in zip(found, offsets, strict=True)]),
            )
            return union, found[0].root.rsplit("/", 1)[-1]
        if "primitive" in spec and "path" in spec:
            self.fail(f"{key}.path", "give primitive or path, not both")
        if "path" in spec:
            _Table(self, spec, key, ("path",))
            raw = spec["path"]
            if not isinstance(raw, str) or not raw:
                self.fail(f"{key}.path", f"must be a file path string, {_got(raw)}")
            if Path(raw).suffix.lower() in USD_SUFFIXES:
                self.fail(
                    f"{key}.path",
                    f'a USD file is read by prim: write mesh = {{ usd = "{raw}", prim = "/World/..." }} '
                    "(prim defaults to the stage's defaultPrim)",
                )
            file = (self.base_dir / Path(raw).expanduser()).resolve()
            cache_key = ("path", str(file))
            if cache_key not in self.meshes:
                try:
                    self.meshes[cache_key] = load_mesh(file)
                except MeshError as exc:
                    self.fail(f"{key}.path", str(exc))
            return self.meshes[cache_key], file.stem
        if "primitive" not in spec:
            self.fail(
                key,
                'give primitive = "icosphere" (or another primitive), path = "file.obj" '
                'or usd = "layout.usda" (with prim = "/World/...")',
            )
        kind = spec["primitive"]
        if not isinstance(kind, str) or kind not in PRIMITIVES:
            self.fail(
                f"{key}.primitive",
                f"must be one of {', '.join(_show(k) for k in PRIMITIVES)}, got {_show(kind)}",
            )
        params = PRIMITIVES[kind]
        _Table(self, spec, key, ("primitive", *params))
        values = {
            name: self.primitive_param(f"{key}.{name}", spec.get(name, p.default), p)
            for name, p in params.items()
        }
        cache_key = (kind, tuple(values.items()))
        if cache_key not in self.meshes:
            try:
                self.meshes[cache_key] = make_primitive(kind, **values)
            except MeshError as exc:
                self.fail(key, str(exc))
        return self.meshes[cache_key], kind

    def primitive_param(self, key: str, v: Any, p: Param) -> Any:
        """One primitive parameter, checked against its :class:`Param` (hashable result)."""

        def count(k: str, x: Any) -> int:
            bound = f"in [{p.minimum}, {p.maximum}]" if p.maximum is not None else f">= {p.minimum}"
            if not _is_int(x) or x < p.minimum or (p.maximum is not None and x > p.maximum):
                self.fail(k, f"must be an integer {bound}, {_got(x)}")
            return int(x)

        if p.kind == "length":
            return self.number(key, v, gt=0.0, unit="m")
        if p.kind == "count":
            return count(key, v)
        if p.kind == "count3" and _is_int(v):
            return (count(key, v),) * 3
        if not (isinstance(v, (list, tuple)) and len(v) == 3):
            what = (
                "an integer or an array of 3 integers" if p.kind == "count3" else "an array of 3 numbers [m]"
            )
            self.fail(key, f"must be {what}, {_got(v)}")
        if p.kind == "count3":
            return tuple(count(f"{key}[{i}]", x) for i, x in enumerate(v))
        return tuple(self.number(f"{key}[{i}]", x, gt=0.0, unit="m") for i, x in enumerate(v))

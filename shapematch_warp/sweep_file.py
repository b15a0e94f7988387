"""Sweep files: many variants of one scene, and their validation.

A sweep file is TOML::

    scene = "three_shapes.toml"     # the base scene (required), relative to the sweep file
    frames = 60                     # frames after frame 0 for every variant (default: the scene's)
    mode = "grid"                   # "grid": every combination; "random": `samples` draws
    samples = 20                    # random mode: number of variants (>= 1)
    seed = 0                        # random mode: seed of the draws (>= 0)
    device = "cpu"                  # "cpu", or "cuda": each variant's task asks Ray for one GPU

    [vary]                          # dotted keys into the scene's TOML, in file order
    "objects.sphere.stiffness" = [1.0e3, 1.0e4]     # an object by name, by index ("objects.0"), or "*"
    "simulation.substeps" = [4, 8]
    "objects.*.damping" = { uniform = [0.5, 3.0] }  # random mode only, see below

In grid mode each ``[vary]`` value is a list of values. In random mode it is
a list (drawn from with equal chances) or one distribution: ``{ uniform =
[a, b] }``, ``{ loguniform = [a, b] }`` (0 < a < b), ``{ randint = [a, b] }``
(integers a..b) or ``{ choice = [...] }``. A key's last part may be absent
from the scene (it is set); objects and colliders are picked by their
``name`` key, their default name (the primitive, the mesh file's stem, the
USD prim's name; ``TYPE_INDEX`` for colliders) or their index, and ``*``
picks all; a key has one value per variant, set at every path it picks.
Every variant is validated as a scene before anything runs; the first
invalid one refuses the sweep with one line naming the sweep file, the
``[vary]`` key and the scene key. Variants that resolve to the same scene are
one variant. A variant's id is the first 10 hex digits of the SHA-1 of its
resolved scene data as canonical JSON, so it does not depend on order.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import SceneError, SweepError
from .meshes import MeshError
from .scene_file import scene_from_data

__all__ = ["Sweep", "Variant", "load_sweep", "variant_id"]

_TOP_KEYS = ("scene", "frames", "mode", "samples", "seed", "device", "vary")
_DISTRIBUTIONS = ("uniform", "loguniform", "randint", "choice")
_LISTS = {"objects": "object", "colliders": "collider"}
MAX_VARIANTS = 100_000


@dataclass(frozen=True)
class Variant:
    """One scene of a sweep.

    Attributes:
        id: 10 hex digits, :func:`variant_id` of ``data``.
        values: the value of each ``[vary]`` key, in the sweep file's order.
        data: the resolved scene tables (TOML values), ``frames`` applied.
    """

    id: str
    values: dict[str, Any]
    data: dict


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file.

    Attributes:
        file: the sweep file as the user named it.
        scene_file: the base scene, as an absolute path.
        mode: ``"grid"`` or ``"random"``.
        keys: the ``[vary]`` keys, in file order.
        device: ``"cpu"`` or ``"cuda"``.
        variants: the distinct variants, in grid or draw order.
    """

    file: str
    scene_file: Path
    mode: str
    keys: tuple[str, ...]
    device: str
    variants: tuple[Variant, ...]

    @property
    def base_dir(self) -> Path:
        """The folder that the scene's relative mesh paths start from (absolute)."""
        return self.scene_file.parent


def variant_id(data: dict) -> str:
    """10 hex digits of the SHA-1 of ``data`` as canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def load_sweep(path: str | os.PathLike) -> Sweep:
    """Reads a sweep file, builds its variants and validates every one as a scene.

    Raises:
        SweepError: the sweep file or its base scene cannot be read, or a key
            or a variant is invalid; one line naming the file and the key.
    """
    file = os.fspath(path)
    try:
        data = tomllib.loads(Path(file).read_text(encoding="utf-8"))
    except OSError as exc:
        raise SweepError(f"{file}: cannot read sweep file: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise SweepError(f"{file}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{file}: invalid TOML: {' '.join(str(exc).split())}") from exc
    return _SweepReader(file).sweep(data)


def _fail(file: str, key: str | None, message: str):
    raise SweepError(f"{file}: {key}: {message}" if key else f"{file}: {message}")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _quoted(key: str) -> str:
    return f'vary."{key}"'


def _default_name(entry: dict, index: int, kind: str) -> str | None:
    """The name an [[objects]] or [[colliders]] entry gets without a ``name`` key."""
    if kind == "colliders":
        t = entry.get("type")
        return f"{t}_{index}" if isinstance(t, str) else None
    mesh = entry.get("mesh")
    if not isinstance(mesh, dict):
        return None
    if isinstance(mesh.get("primitive"), str):
        return mesh["primitive"]
    if isinstance(mesh.get("path"), str):
        return Path(mesh["path"]).stem
    if isinstance(mesh.get("prim"), str):
        return mesh["prim"].rstrip("/").rsplit("/", 1)[-1] or None
    return None


class _SweepReader:
    def __init__(self, file: str):
        self.file = file

    def fail(self, key: str | None, message: str):
        _fail(self.file, key, message)

    def sweep(self, data: dict) -> Sweep:
        for k in data:
            if k not in _TOP_KEYS:
                self.fail(k, f"unknown key; expected one of {', '.join(_TOP_KEYS)}")
        scene_name = data.get("scene")
        if not isinstance(scene_name, str) or not scene_name:
            self.fail("scene", "must be the base scene file's path (a string), relative to the sweep file")
        scene_file = (Path(self.file).parent / Path(scene_name).expanduser()).resolve()
        frames = data.get("frames")
        if frames is not None and (not _is_int(frames) or frames < 0):
            self.fail("frames", f"must be an integer >= 0, got {frames!r}")
        mode = data.get("mode", "grid")
        if mode not in ("grid", "random"):
            self.fail("mode", f'must be "grid" or "random", got {mode!r}')
        device = data.get("device", "cpu")
        if device not in ("cpu", "cuda"):
            self.fail("device", f'must be "cpu" or "cuda", got {device!r}')
        if mode == "random":
            samples = data.get("samples")
            if not _is_int(samples) or not 1 <= samples <= MAX_VARIANTS:
                self.fail("samples", f"random mode needs samples = N, 1..{MAX_VARIANTS}, got {samples!r}")
            seed = data.get("seed", 0)
            if not _is_int(seed) or seed < 0:
                self.fail("seed", f"must be an integer >= 0, got {seed!r}")
        else:
            for k in ("samples", "seed"):
                if k in data:
                    self.fail(k, 'is for mode = "random"')
        vary = data.get("vary")
        if not isinstance(vary, dict) or not vary:
            self.fail(
                "vary", 'needs a [vary] table of dotted scene keys, e.g. "simulation.substeps" = [4, 8]'
            )

        base = self.base_scene(scene_file, scene_name)
        if frames is not None:
            sim = base.setdefault("simulation", {})
            if not isinstance(sim, dict):
                self.fail("frames", f"{scene_name}: simulation is not a table")
            sim["frames"] = frames
        keys = tuple(vary)
        targets = {k: self.targets(base, k) for k in keys}
        if mode == "grid":
            choices = [self.grid_values(k, vary[k]) for k in keys]
            if math.prod(len(c) for c in choices) > MAX_VARIANTS:
                self.fail("vary", f"the grid has more than {MAX_VARIANTS} variants")
            draws = [
                ({k: choices[j][idx[j]] for j, k in enumerate(keys)}, dict(zip(keys, idx, strict=True)))
                for idx in itertools.product(*(range(len(c)) for c in choices))
            ]
        else:
            samplers = [self.sampler(k, vary[k]) for k in keys]
            rng = np.random.default_rng(seed)
            draws = []
            for n in range(samples):
                values = {k: s(rng) for k, s in zip(keys, samplers, strict=True)}
                draws.append((values, dict.fromkeys(keys, n)))

        variants: dict[str, Variant] = {}
        for values, where in draws:
            scene = copy.deepcopy(base)
            for k, v in values.items():
                for path in targets[k]:
                    _set(scene, path, copy.deepcopy(v))
            self.validate(scene, values, where, targets, mode, scene_file.parent)
            vid = variant_id(scene)
            variants.setdefault(vid, Variant(id=vid, values=values, data=scene))
        return Sweep(
            file=self.file, scene_file=scene_file, mode=mode, keys=keys, device=device,
            variants=tuple(variants.values()),
        )  # fmt: skip

    def base_scene(self, scene_file: Path, name: str) -> dict:
        try:
            data = tomllib.loads(scene_file.read_text(encoding="utf-8"))
        except OSError as exc:
            self.fail("scene", f"cannot read {name}: {exc.strerror or exc}")
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            self.fail("scene", f"{name}: invalid TOML: {' '.join(str(exc).split())}")
        try:
            scene_from_data(data, file=str(scene_file), base_dir=scene_file.parent)
        except SceneError as exc:
            raise SweepError(f"{self.file}: scene: {exc}") from exc
        return data

    def targets(self, base: dict, key: str) -> list[tuple]:
        """The concrete paths of one [vary] key: tuples of dict keys and list indices."""
        parts = key.split(".")
        if any(not p for p in parts) or len(parts) < 2:
            self.fail(_quoted(key), 'must be a dotted scene key such as "simulation.substeps"')
        paths: list[tuple] = [()]
        node_of = {(): base}
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            new: list[tuple] = []
            for path in paths:
                node = node_of[path]
                where = _key_text(path) or "the scene"
                if isinstance(node, list):
                    kind = path[-1] if path and path[-1] in _LISTS else None
                    for i in self.pick(node, part, key, where, kind):
                        new.append((*path, i))
                        node_of[(*path, i)] = node[i]
                elif isinstance(node, dict):
                    if part in _LISTS and not path and not isinstance(node.get(part, []), list):
                        self.fail(_quoted(key), f"{part} is not an array of tables in the scene")
                    child = node.get(part)
                    if child is None and not last:
                        child = [] if part in _LISTS and not path else {}
                    new.append((*path, part))
                    node_of[(*path, part)] = child
                else:
                    self.fail(_quoted(key), f"{where} is not a table")
            paths = new
        for path in paths:
            if isinstance(path[-1], int):
                self.fail(_quoted(key), f"names a whole {_key_text(path)}; name one of its keys")
        if not paths:
            self.fail(_quoted(key), "matches nothing in the scene")
        return paths

    def pick(self, items: list, part: str, key: str, where: str, kind: str | None) -> list[int]:
        if part == "*":
            return list(range(len(items)))
        if part.isdigit():
            i = int(part)
            if i >= len(items):
                self.fail(_quoted(key), f"{where} has {len(items)} entries, no index {i}")
            return [i]
        names = []
        for i, entry in enumerate(items):
            name = entry.get("name") if isinstance(entry, dict) else None
            if not isinstance(name, str) and isinstance(entry, dict) and kind is not None:
                name = _default_name(entry, i, kind)
            names.append(name)
        found = [i for i, n in enumerate(names) if n == part]
        if not found:
            what = _LISTS.get(kind, "entry") if kind else "entry"
            known = ", ".join(n for n in names if n) or "none named"
            self.fail(_quoted(key), f"no {what} named {part!r} in {where} ({known})")
        return found

    def grid_values(self, key: str, v: Any) -> list:
        if isinstance(v, dict):
            self.fail(_quoted(key), 'a distribution needs mode = "random"; give a list of values')
        if not isinstance(v, list) or not v:
            self.fail(_quoted(key), f"must be a non-empty list of values, got {v!r}")
        return v

    def sampler(self, key: str, v: Any):
        q = _quoted(key)
        if isinstance(v, list):
            if not v:
                self.fail(q, "must not be an empty list")
            return lambda rng: v[int(rng.integers(len(v)))]
        if not isinstance(v, dict) or len(v) != 1 or next(iter(v)) not in _DISTRIBUTIONS:
            self.fail(q, f"must be a list or one of {{ {' | '.join(_DISTRIBUTIONS)} = [...] }}, got {v!r}")
        ((kind, arg),) = v.items()
        qk = f"{q}.{kind}"
        if kind == "choice":
            if not isinstance(arg, list) or not arg:
                self.fail(qk, "must be a non-empty list of values")
            return lambda rng: arg[int(rng.integers(len(arg)))]
        ok = isinstance(arg, list) and len(arg) == 2 and all(_is_number(a) for a in arg)
        if not ok or not math.isfinite(arg[0]) or not math.isfinite(arg[1]) or not arg[0] <= arg[1]:
            self.fail(qk, f"must be [low, high] with low <= high, got {arg!r}")
        lo, hi = arg
        if kind == "uniform":
            return lambda rng: float(rng.uniform(lo, hi))
        if kind == "loguniform":
            if lo <= 0:
                self.fail(qk, f"needs 0 < low, got {arg!r}")
            return lambda rng: float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        if not (_is_int(lo) and _is_int(hi)):
            self.fail(qk, f"must be two integers [low, high], got {arg!r}")
        return lambda rng: int(rng.integers(lo, hi + 1))

    def validate(
        self, scene: dict, values: dict, where: dict, targets: dict, mode: str, base_dir: Path
    ) -> None:
        try:
            scene_from_data(scene, file="<variant>", base_dir=base_dir)
        except (SceneError, MeshError) as exc:
            scene_key = getattr(exc, "key", None)
            message = getattr(exc, "message", str(exc))
            culprit = None
            if scene_key:
                for k in values:
                    for path in targets[k]:
                        t = _key_text(path)
                        if (
                            scene_key == t
                            or scene_key.startswith((t + ".", t + "["))
                            or t.startswith(scene_key + ".")
                        ):
                            culprit = culprit or k
            if culprit is not None and mode == "grid":
                label = f"{_quoted(culprit)}[{where[culprit]}]"
            elif culprit is not None:
                label = f"{_quoted(culprit)} (sample {where[culprit]}: {values[culprit]!r})"
            else:
                label = "vary (" + ", ".join(f"{k} = {v!r}" for k, v in values.items()) + ")"
            detail = f"{scene_key}: {message}" if scene_key else message
            raise SweepError(f"{self.file}: {label}: {detail}") from exc


def _key_text(path: tuple) -> str:
    """``("objects", 0, "stiffness")`` as the scene reader names it: ``objects[0].stiffness``."""
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def _set(data: dict, path: tuple, value: Any) -> None:
    node = data
    for p in path[:-1]:
        if isinstance(p, str) and p not in node:
            node[p] = {}
        node = node[p]
    node[path[-1]] = value

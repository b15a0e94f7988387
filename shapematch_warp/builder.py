"""ModelBuilder: turns meshes, poses and materials into one batched :class:`Model`.

Also the builder's inputs (:class:`Material`, :class:`Clusters`,
:class:`Plasticity`) and the packing of static colliders and signed distance
grids into device arrays. SI units: metres, kilograms, seconds. The rest-shape
quantities come from :mod:`shapematch_warp.rest_shape` (host, float64) and are
cached here per distinct mesh and scale, so that a scene of 10 000 copies of a
few meshes builds in well under a second.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from .kernels.static_contact import (
    COLLIDER_BOX,
    COLLIDER_MESH,
    COLLIDER_PLANE,
    COLLIDER_SPHERE,
    collider_struct,
)
from .kernels.types import FIT_NAMES, MODEL_NAMES, MODEL_QUADRATIC, PIN_NAMES, types_for
from .model import Collider, Collisions, Ground, Model, Sleep
from .rest_shape import RestShape, rest_shape
from .topology import SourceTopology

PRECISIONS = {"float32": wp.float32, "float64": wp.float64}
# Most signed distance grid nodes along a rest mesh's longest axis (Collisions.resolution).
MAX_SDF_RESOLUTION = 256
# Most projections per collision substep (Collisions.iterations): each costs
# about one more substep without contacts and one more narrow phase.
MAX_CONTACT_PROJECTIONS = 16


@dataclass(frozen=True)
class Material:
    """How an object deforms.

    Attributes:
        model: ``"rigid"``, ``"linear"`` or ``"quadratic"``.
        stiffness: k [1/s²], time-step independent: alpha = min(1, k h²) per
            substep of length h. The goal pulls each vertex with an
            acceleration k (g - x), so sqrt(k) is the jiggle's angular
            frequency [rad/s].
        alpha: raw per-substep alpha in (0, 1] (Müller's form), instead of
            ``stiffness``. Time-step dependent: the same alpha is a stiffer
            material at more substeps.
        beta: blend of the linear (or quadratic) fit with the rotation, in [0, 1].
        damping: c [1/s], time-step independent: velocity kept per substep
            is exp(-c h).
        fit: the linear and quadratic goal fit. ``"conservative"`` (default):
            the volume-preserving map nearest the least-squares one, centred
            quadratic terms (its goal forces are the gradient of an energy).
            ``"mueller2005"``: the paper's equations as printed, A / cbrt(det A)
            (R where det A <= 0.01) and uncentred quadratic terms, whose goals
            may gain energy and momentum (``docs/algorithm.md``).
    """

    model: str = "linear"
    stiffness: float | None = None
    alpha: float | None = None
    beta: float = 0.5
    damping: float = 0.0
    fit: str = "conservative"

    def __post_init__(self):
        if self.model not in MODEL_NAMES:
            raise ValueError(f"model must be one of {sorted(MODEL_NAMES)}, got {self.model!r}")
        if self.stiffness is not None and self.alpha is not None:
            raise ValueError("give stiffness or alpha, not both")
        if self.stiffness is None and self.alpha is None:
            object.__setattr__(self, "stiffness", 1.0e4)
        if self.stiffness is not None and not (math.isfinite(self.stiffness) and self.stiffness >= 0.0):
            raise ValueError(f"stiffness must be finite and >= 0 [1/s²], got {self.stiffness}")
        if self.alpha is not None and not (math.isfinite(self.alpha) and 0.0 < self.alpha <= 1.0):
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not (math.isfinite(self.beta) and 0.0 <= self.beta <= 1.0):
            raise ValueError(f"beta must be in [0, 1], got {self.beta}")
        if not (math.isfinite(self.damping) and self.damping >= 0.0):
            raise ValueError(f"damping must be finite and >= 0 [1/s], got {self.damping}")
        if self.fit not in FIT_NAMES:
            raise ValueError(f"fit must be one of {sorted(FIT_NAMES)}, got {self.fit!r}")


@dataclass(frozen=True)
class Clusters:
    """Overlapping cubical match regions (Müller 2005 §4.4).

    The rest shape's bounding box is cut into a grid of cells, either
    ``count`` cells per axis or cubes of edge ``cell`` [m]; each cell grows
    by ``overlap`` cell widths on every side into a region, so that
    neighbouring regions share vertices. Each non-empty region is one match
    group; groups with fewer than 4 vertices or no volume (planar, collinear)
    are merged into their nearest neighbour. Whatever the mesh and request,
    an object's groups form one whole: every vertex is in a group, and the
    groups are connected through links, pairs sharing at least 3 vertices
    that are not collinear; where they would not be (more cells than vertex
    layers, no overlap), neighbouring groups grow towards each other.

    Attributes:
        cell: cell edge [m], or None.
        count: cells per axis (3 ints >= 1), or None.
        overlap: growth of each cell on every side, in cell widths, in [0, 1].
    """

    cell: float | None = None
    count: tuple[int, int, int] | None = None
    overlap: float = 0.5

    def __post_init__(self):
        if (self.cell is None) == (self.count is None):
            raise ValueError("clusters need exactly one of cell [m] or count")
        if self.cell is not None and not (math.isfinite(self.cell) and self.cell > 0):
            raise ValueError(f"cluster cell must be > 0 [m], got {self.cell}")
        if self.count is not None:
            c = tuple(int(n) for n in self.count)
            if len(c) != 3 or min(c) < 1:
                raise ValueError(f"cluster count must be 3 integers >= 1, got {self.count!r}")
            object.__setattr__(self, "count", c)
        if not (0.0 <= self.overlap <= 1.0):
            raise ValueError(f"cluster overlap must be in [0, 1], got {self.overlap}")


@dataclass(frozen=True)
class Plasticity:
    """Plastic flow of each match group (Müller 2005 §4.5).

    With A = R S the group's linear fit: where ‖S - I‖ > ``yield_strain``,
    S_p <- [I + h ``creep`` (S - I)] S_p; ‖S_p - I‖ is capped at
    ``max_strain``; det S_p = 1. The rest shape becomes S_p q.

    Attributes:
        yield_strain: yield threshold on ‖S - I‖ (Frobenius), >= 0.
        creep: flow rate [1/s], time-step independent, >= 0.
        max_strain: largest plastic strain ‖S_p - I‖, >= 0.
    """

    yield_strain: float = 0.05
    creep: float = 10.0
    max_strain: float = 0.5

    def __post_init__(self):
        for name in ("yield_strain", "creep", "max_strain"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"plasticity {name} must be finite and >= 0, got {value}")


def _below_ground(box: Collider, ground: Ground | None) -> tuple[np.ndarray, np.ndarray]:
    """A box collider's centre and half extents as the contact kernels see them [m].

    A box standing on the ground (an upright box whose bottom face is at the
    ground's height) is doubled downwards, into the ground, where nothing
    goes: a vertex sliding along the ground under its foot is otherwise on
    its bottom face, at distance 0, and is never pushed out. (A soft ball
    pressed into such a wall had a vertex 43 mm under it.) The USD output
    keeps the box as given.
    """
    if ground is None:
        return box.position, box.size
    for k in range(3):
        if abs(box.rotation[2, k]) > 1.0 - 1.0e-9:  # local axis k is vertical
            bottom = box.position[2] - box.size[k]
            if abs(bottom - ground.height) <= 1.0e-9 * max(1.0, abs(ground.height), box.size[k]):
                size = box.size.copy()
                size[k] *= 2.0
                return box.position - np.array([0.0, 0.0, box.size[k]]), size
    return box.position, box.size


def _rotation_matrix(rotation) -> np.ndarray:
    """3x3 rotation from None, a 3x3 matrix or a quaternion (x, y, z, w)."""
    if rotation is None:
        return np.eye(3)
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape == (3, 3):
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError("rotation matrix must be a proper rotation (orthonormal, det +1)")
        return r
    if r.shape == (4,):
        norm = np.linalg.norm(r)
        if not norm > 0:
            raise ValueError("rotation quaternion must be non-zero")
        x, y, z, w = r / norm
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
    raise ValueError("rotation must be a 3x3 matrix or a quaternion (x, y, z, w)")


def _quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) of a proper rotation matrix."""
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diagonal(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, (r[k, j] - r[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
    q = np.array(q)
    return q / np.linalg.norm(q)


def _vec3(value, what: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be 3 finite numbers, got {value!r}")
    return a


@dataclass
class _Object:
    name: str
    shape_key: tuple
    geometry_key: tuple
    faces: np.ndarray
    model: int
    material: Material
    mass: float
    rotation: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    pinned: np.ndarray | None
    plasticity: Plasticity | None
    source: SourceTopology | None = None
    color: tuple[float, float, float] | None = None


class ModelBuilder:
    """Collects objects and builds one batched :class:`Model`.

    Example:
        >>> b = ModelBuilder()
        >>> b.set_ground(height=0.0, restitution=0.3, friction=0.5)
        >>> b.add_object(vertices, faces, Material(model="quadratic"), position=(0, 0, 2))
        >>> model = b.finalize(device="cpu")
    """

    def __init__(self, gravity: Sequence[float] = (0.0, 0.0, -9.81)):
        """Args:
        gravity: gravitational acceleration [m/s²], Z up by default.
        """
        self.gravity = tuple(float(g) for g in _vec3(gravity, "gravity"))
        self.ground: Ground | None = None
        self._colliders: list[Collider] = []
        self.collisions: Collisions | None = None
        self.sleep: Sleep | None = None
        self._objects: list[_Object] = []
        self._shapes: dict[tuple, RestShape] = {}
        self._shape_vertices: dict[tuple, np.ndarray] = {}

    @property
    def object_count(self) -> int:
        """Number of objects added so far."""
        return len(self._objects)

    def set_ground(self, height: float = 0.0, restitution: float = 0.4, friction: float = 0.5) -> None:
        """Adds the ground plane z = height [m] with restitution in [0, 1] and friction >= 0."""
        if not math.isfinite(height):
            raise ValueError(f"ground height must be finite, got {height}")
        if not (0.0 <= restitution <= 1.0):
            raise ValueError(f"ground restitution must be in [0, 1], got {restitution}")
        if not (math.isfinite(friction) and friction >= 0.0):
            raise ValueError(f"ground friction must be finite and >= 0, got {friction}")
        self.ground = Ground(float(height), float(restitution), float(friction))

    def set_collisions(
        self,
        thickness: float = 0.01,
        restitution: float = 0.2,
        friction: float = 0.5,
        resolution: int = 32,
        iterations: int = 2,
        max_push_speed: float = 1.0,
    ) -> None:
        """Makes objects collide with each other (see :class:`Collisions`; closed meshes)."""
        if not (math.isfinite(thickness) and thickness >= 0.0):
            raise ValueError(f"collision thickness must be finite and >= 0 [m], got {thickness}")
        if not (0.0 <= restitution <= 1.0):
            raise ValueError(f"collision restitution must be in [0, 1], got {restitution}")
        if not (math.isfinite(friction) and friction >= 0.0):
            raise ValueError(f"collision friction must be finite and >= 0, got {friction}")
        if int(resolution) != resolution or not (4 <= resolution <= MAX_SDF_RESOLUTION):
            raise ValueError(
                f"collision resolution must be an integer in [4, {MAX_SDF_RESOLUTION}], got {resolution}"
            )
        if int(iterations) != iterations or not (1 <= iterations <= MAX_CONTACT_PROJECTIONS):
            raise ValueError(
                f"collision iterations must be an integer in [1, {MAX_CONTACT_PROJECTIONS}], got {iterations}"
            )
        if not (math.isfinite(max_push_speed) and max_push_speed > 0.0):
            raise ValueError(f"collision max_push_speed must be finite and > 0 [m/s], got {max_push_speed}")
        self.collisions = Collisions(
            float(thickness),
            float(restitution),
            float(friction),
            int(resolution),
            int(iterations),
            float(max_push_speed),
        )

    def set_sleep(self, distance: float = 0.01, time: float = 0.5) -> None:
        """Lets still objects sleep (see :class:`Sleep`): within ``distance`` [m] for ``time`` [s]."""
        if not (math.isfinite(distance) and distance > 0.0):
            raise ValueError(f"sleep distance must be finite and > 0 [m], got {distance}")
        if not (math.isfinite(time) and time > 0.0):
            raise ValueError(f"sleep time must be finite and > 0 [s], got {time}")
        self.sleep = Sleep(float(distance), float(time))

    def _add_collider(self, collider: Collider) -> int:
        if not (0.0 <= collider.restitution <= 1.0):
            raise ValueError(
                f"collider {collider.name!r}: restitution must be in [0, 1], got {collider.restitution}"
            )
        if not (math.isfinite(collider.friction) and collider.friction >= 0.0):
            raise ValueError(
                f"collider {collider.name!r}: friction must be finite and >= 0, got {collider.friction}"
            )
        self._colliders.append(collider)
        return len(self._colliders) - 1

    def add_plane(
        self,
        point: Sequence[float],
        normal: Sequence[float],
        *,
        restitution: float = 0.4,
        friction: float = 0.5,
        name: str | None = None,
    ) -> int:
        """Adds a static half-space: solid below the plane through ``point`` [m] with outward ``normal``."""
        name = name or f"plane_{len(self._colliders)}"
        n = _vec3(normal, f"collider {name!r}: normal")
        if not np.linalg.norm(n) > 0:
            raise ValueError(f"collider {name!r}: normal must be non-zero")
        n = n / np.linalg.norm(n)
        # A rotation taking +Z to n (any one: the plane has no in-plane orientation).
        helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(helper, n)
        u /= np.linalg.norm(u)
        rot = np.stack([u, np.cross(n, u), n], axis=1)
        return self._add_collider(
            Collider(name, COLLIDER_PLANE, _vec3(point, f"collider {name!r}: point"), rot, np.zeros(3),
                     restitution, friction)
        )  # fmt: skip

    def add_sphere_collider(
        self,
        center: Sequence[float],
        radius: float,
        *,
        restitution=0.4,
        friction=0.5,
        name: str | None = None,
    ) -> int:
        """Adds a static solid sphere of ``radius`` [m] at ``center`` [m]."""
        name = name or f"sphere_{len(self._colliders)}"
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"collider {name!r}: radius must be > 0 [m], got {radius}")
        return self._add_collider(
            Collider(name, COLLIDER_SPHERE, _vec3(center, f"collider {name!r}: center"), np.eye(3),
                     np.array([radius, 0.0, 0.0]), restitution, friction)
        )  # fmt: skip

    def add_box_collider(
        self,
        center: Sequence[float],
        half_extents: Sequence[float],
        *,
        rotation=None,
        restitution: float = 0.4,
        friction: float = 0.5,
        name: str | None = None,
    ) -> int:
        """Adds a static solid box of ``half_extents`` [m] at ``center`` [m], rotated by ``rotation``."""
        name = name or f"box_{len(self._colliders)}"
        half = _vec3(half_extents, f"collider {name!r}: half_extents")
        if np.any(half <= 0):
            raise ValueError(f"collider {name!r}: half extents must be > 0 [m], got {half_extents!r}")
        center = _vec3(center, f"collider {name!r}: center")
        return self._add_collider(
            Collider(name, COLLIDER_BOX, center, _rotation_matrix(rotation), half, restitution, friction)
        )

    def add_mesh_collider(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        *,
        position: Sequence[float] = (0.0, 0.0, 0.0),
        rotation=None,
        scale: float | Sequence[float] = 1.0,
        search: float = 0.1,
        restitution: float = 0.4,
        friction: float = 0.5,
        name: str | None = None,
    ) -> int:
        """Adds a static triangle mesh (a ramp, stairs, a bowl).

        The side its faces point to is outside; behind a face is solid up to
        ``search`` [m], so an open mesh works from its front side. A vertex
        is tested against the faces within ``search`` of it, so ``search``
        should exceed the deepest a vertex gets in one substep.
        """
        name = name or f"mesh_{len(self._colliders)}"
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or not len(v) or not np.all(np.isfinite(v)):
            raise ValueError(f"collider {name!r}: vertices must be finite, shape [n, 3]")
        if f.ndim != 2 or f.shape[1] != 3 or not len(f) or f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"collider {name!r}: faces must be int [F, 3] indices into the vertices")
        if not (math.isfinite(search) and search > 0):
            raise ValueError(f"collider {name!r}: search must be > 0 [m], got {search}")
        s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,))
        world = (v * s) @ _rotation_matrix(rotation).T + _vec3(position, f"collider {name!r}: position")
        return self._add_collider(
            Collider(name, COLLIDER_MESH, np.zeros(3), np.eye(3), np.array([search, 0.0, 0.0]),
                     restitution, friction, vertices=world, faces=f.astype(np.int32))
        )  # fmt: skip

    def add_object(
        self,
        vertices: np.ndarray,
        faces: np.ndarray | None,
        material: Material | None = None,
        *,
        mass: float | None = None,
        density: float | None = None,
        position: Sequence[float] = (0.0, 0.0, 0.0),
        rotation=None,
        scale: float | Sequence[float] = 1.0,
        velocity: Sequence[float] = (0.0, 0.0, 0.0),
        angular_velocity: Sequence[float] = (0.0, 0.0, 0.0),
        pinned: Sequence[int] | np.ndarray | None = None,
        pin: str = "clamp",
        vertex_weights: np.ndarray | None = None,
        clusters: Clusters | None = None,
        plasticity: Plasticity | None = None,
        name: str | None = None,
        source: SourceTopology | None = None,
        color: Sequence[float] | None = None,
    ) -> int:
        """Adds one object and returns its index.

        Args:
            vertices: mesh vertices [m], shape [n, 3] (n >= 1). Every vertex is a particle.
            faces: triangles, int [F, 3], or None for a point set (equal masses).
            material: deformation model and parameters (default: ``Material()``).
            mass: total mass [kg] (default 1 kg unless ``density`` is given).
            density: [kg/m³], times the enclosed volume of the (closed) mesh.
            position: translation of the mesh origin [m].
            rotation: None, a 3x3 rotation matrix or a quaternion (x, y, z, w),
                about the mesh origin.
            scale: uniform or per-axis scale of the rest shape, applied first.
            velocity: initial linear velocity [m/s].
            angular_velocity: initial angular velocity about the centre of mass [rad/s].
            pinned: indices of kinematic vertices (they never move).
            pin: how the pinned vertices weigh in the fits of their groups:
                ``"clamp"`` (default) as kinematic points the fit follows (their
                masses times :func:`~shapematch_warp.rest_shape.pin_weight`: a
                pinned end face holds a cantilever), ``"point"`` with their own
                mass (a pinned region is a hinge).
            vertex_weights: relative vertex masses instead of area lumping, [n].
            clusters: overlapping match regions (default: the whole object is one group).
            plasticity: plastic flow of each group (default: elastic).
            name: object name (for USD); default ``object_<index>``.
            source: how the output maps back to the source mesh's points and
                faces (``TriMesh.source``); None: write these vertices and triangles.
            color: display colour, linear RGB in [0, 1]; None: the source's
                ``displayColor`` or the writer's palette.

        Vertex masses default to area lumping,
        m_i = M · (Σ_{t ∋ i} area_t / 3) / total area.
        """
        material = material or Material()
        index = len(self._objects)
        name = name if name is not None else f"object_{index}"
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"object {name!r}: vertices must have shape [n, 3] with n >= 1, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"object {name!r}: vertices must be finite")
        f = np.zeros((0, 3), np.int32) if faces is None else np.asarray(faces)
        if f.size and (f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"object {name!r}: faces must be int [F, 3] indices into the vertices")
        f = f.reshape(-1, 3).astype(np.int32)
        s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,))
        if not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError(f"object {name!r}: scale must be > 0, got {scale!r}")

        if vertex_weights is not None:
            vw = np.asarray(vertex_weights, dtype=np.float64)
            if vw.shape != (len(v),) or not np.all(np.isfinite(vw)) or np.any(vw <= 0):
                raise ValueError(f"object {name!r}: vertex_weights must be {len(v)} positive numbers")
            weights_key = vw.tobytes()
        else:
            vw, weights_key = None, None
        if pin not in PIN_NAMES:
            raise ValueError(f"object {name!r}: pin must be one of {sorted(PIN_NAMES)}, got {pin!r}")
        pins = None
        if pinned is not None:
            pins = np.unique(np.asarray(pinned, dtype=np.int64).ravel())
            if pins.size and (pins.min() < 0 or pins.max() >= len(v)):
                raise ValueError(f"object {name!r}: pinned vertex index out of range 0..{len(v) - 1}")
            pins = pins if pins.size else None
        # Copies share one array (and faces): key on identity, but keep the
        # array alive so the id is not reused while the builder exists. The
        # signed distance grid depends on the geometry only.
        geometry = (id(vertices), id(faces), tuple(s))
        clamp = pin == "clamp" and pins is not None
        uncentred = material.fit == "mueller2005" and material.model == "quadratic"
        key = (*geometry, weights_key, clusters, pins.tobytes() if clamp else None, uncentred)
        if key not in self._shapes:
            self._shapes[key] = rest_shape(v * s, f, vw, clusters, pins if clamp else None, True, uncentred)
            self._shape_vertices[key] = (vertices, faces)
        shape = self._shapes[key]

        if mass is not None and density is not None:
            raise ValueError(f"object {name!r}: give mass or density, not both")
        if density is not None:
            if not (math.isfinite(density) and density > 0):
                raise ValueError(f"object {name!r}: density must be > 0 [kg/m³], got {density}")
            if not (shape.volume > 0):
                raise ValueError(
                    f"object {name!r}: density needs a closed, outward-wound mesh (its volume is "
                    f"{shape.volume:.3g} m³); give a mass instead"
                )
            m = density * shape.volume
        else:
            m = 1.0 if mass is None else mass
            if not (math.isfinite(m) and m > 0):
                raise ValueError(f"object {name!r}: mass must be > 0 [kg], got {m}")

        if source is not None and len(source.point_vertex) and source.point_vertex.max() >= len(v):
            raise ValueError(f"object {name!r}: source points follow vertices outside 0..{len(v) - 1}")
        rgb = None
        if color is not None:
            rgb = tuple(float(c) for c in np.asarray(color, dtype=np.float64).ravel())
            if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):
                raise ValueError(f"object {name!r}: color must be 3 numbers in [0, 1], got {color!r}")
        self._objects.append(
            _Object(
                name=name,
                source=source,
                color=rgb,
                shape_key=key,
                geometry_key=(*geometry, weights_key),
                faces=f,
                model=MODEL_NAMES[material.model],
                material=material,
                mass=float(m),
                rotation=_rotation_matrix(rotation),
                position=_vec3(position, f"object {name!r}: position"),
                velocity=_vec3(velocity, f"object {name!r}: velocity"),
                angular_velocity=_vec3(angular_velocity, f"object {name!r}: angular_velocity"),
                pinned=pins,
                plasticity=plasticity,
            )
        )
        return index

    def _grid_arrays(self, scalar, device) -> dict:
        """Signed distance grids of the objects' rest meshes (one per distinct shape), packed."""
        from .sdf import build_sdf, pack_grids

        t = types_for(scalar)
        index: dict[tuple, int] = {}
        grids = []
        object_grid = np.empty(len(self._objects), np.int32)
        for k, o in enumerate(self._objects):
            if o.geometry_key not in index:
                if len(o.faces) == 0:
                    raise ValueError(
                        f"object {o.name!r}: collisions need a closed triangle mesh, it has no faces"
                    )
                index[o.geometry_key] = len(grids)
                grids.append(
                    build_sdf(self._shapes[o.shape_key].rest, o.faces, resolution=self.collisions.resolution)
                )
            object_grid[k] = index[o.geometry_key]
        packed = pack_grids(grids)
        return {
            "object_grid": wp.array(object_grid, dtype=wp.int32, device=device),
            "grid_origin": wp.array(packed.origin, dtype=t.vec3, device=device),
            "grid_cell": wp.array(packed.cell, dtype=scalar, device=device),
            "grid_dims": wp.array(packed.dims, dtype=wp.vec3i, device=device),
            "grid_offset": wp.array(packed.offset, dtype=wp.int32, device=device),
            "grid_distance": wp.array(packed.distance, dtype=wp.float32, device=device),
            "grid_face": wp.array(packed.face, dtype=wp.vec3i, device=device),
        }

    def _collider_arrays(self, scalar, device):
        """The colliders as the kernel's struct, and the wp.Mesh objects it refers to."""
        t = types_for(scalar)
        cs = self._colliders
        meshes = []
        kind, pos, rot, size, ids, mat, lower, upper = [], [], [], [], [], [], [], []
        big = 1.0e30
        for c in cs:
            position, half = _below_ground(c, self.ground) if c.kind == COLLIDER_BOX else (c.position, c.size)
            kind.append(c.kind)
            pos.append(position)
            rot.append(c.rotation)
            size.append(half)
            mat.append((c.restitution, c.friction, 0.0))
            mesh_id = 0
            if c.kind == COLLIDER_PLANE:
                lo, hi = np.full(3, -big), np.full(3, big)
            elif c.kind == COLLIDER_SPHERE:
                lo, hi = c.position - c.size[0], c.position + c.size[0]
            elif c.kind == COLLIDER_BOX:
                reach = np.abs(c.rotation) @ half
                lo, hi = position - reach, position + reach
            else:
                mesh = wp.Mesh(
                    points=wp.array(c.vertices, dtype=wp.vec3f, device=device),
                    indices=wp.array(c.faces.ravel(), dtype=wp.int32, device=device),
                )
                meshes.append(mesh)
                mesh_id = mesh.id
                lo, hi = c.vertices.min(axis=0) - c.size[0], c.vertices.max(axis=0) + c.size[0]
            ids.append(mesh_id)
            lower.append(lo)
            upper.append(hi)
        struct = collider_struct(scalar)()

        def arr(a, dtype, shape):
            a = np.asarray(a, dtype=np.float64 if dtype is not wp.int32 else np.int32).reshape(shape)
            return wp.array(a, dtype=dtype, device=device)

        n = len(cs)
        struct.kind = wp.array(np.asarray(kind, np.int32), dtype=wp.int32, device=device)
        struct.position = arr(pos, t.vec3, (n, 3))
        struct.rotation = arr(rot, t.mat33, (n, 3, 3))
        struct.size = arr(size, t.vec3, (n, 3))
        struct.mesh = wp.array(np.asarray(ids, np.uint64), dtype=wp.uint64, device=device)
        struct.material = arr(mat, t.vec3, (n, 3))
        struct.lower = arr(lower, t.vec3, (n, 3))
        struct.upper = arr(upper, t.vec3, (n, 3))
        return struct, meshes

    def object_rest_shape(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Rest offsets q [m] and vertex masses [kg] of object ``index`` (float64, host)."""
        obj = self._objects[index]
        shape = self._shapes[obj.shape_key]
        return shape.rest, shape.weights * obj.mass

    def object_groups(self, index: int) -> list[np.ndarray]:
        """Vertex indices (local to the object) of each match group of object ``index``."""
        obj = self._objects[index]
        shape = self._shapes[obj.shape_key]
        return [np.arange(len(shape.rest)) if g.members is None else g.members for g in shape.groups]

    def finalize(self, device=None, precision: str = "float32") -> Model:
        """Builds the :class:`Model` on ``device`` (default: Warp's default device).

        Args:
            device: Warp device, e.g. ``"cpu"`` or ``"cuda:0"``.
            precision: ``"float32"`` or ``"float64"`` for the whole run.
        """
        if not self._objects:
            raise ValueError("the model has no objects")
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        scalar = PRECISIONS[precision]
        t = types_for(scalar)
        device = wp.get_device(device)
        objs = self._objects
        shapes = [self._shapes[o.shape_key] for o in objs]
        counts = np.array([len(s.rest) for s in shapes], dtype=np.int64)
        start = np.zeros(len(objs) + 1, dtype=np.int64)
        np.cumsum(counts, out=start[1:])
        if start[-1] >= 2**31:
            raise ValueError(f"too many vertices for int32 offsets: {start[-1]}")
        masses = np.array([o.mass for o in objs])

        rest = np.concatenate([s.rest for s in shapes])
        vmass = np.concatenate([s.weights * o.mass for s, o in zip(shapes, objs, strict=True)])
        x0 = np.empty_like(rest)
        v0 = np.empty_like(rest)
        rot0 = np.empty((len(objs), 4))
        for k, (o, s) in enumerate(zip(objs, shapes, strict=True)):
            sl = slice(start[k], start[k + 1])
            rq = s.rest @ o.rotation.T
            # The mesh origin goes to `position`; the centre of mass is rotated with it.
            x0[sl] = o.position + o.rotation @ s.com + rq
            v0[sl] = o.velocity + np.cross(o.angular_velocity, rq)
            rot0[k] = _quat_from_matrix(o.rotation)
        pinned = np.zeros(int(start[-1]), dtype=np.uint8)
        has_pins = False
        for k, o in enumerate(objs):
            if o.pinned is not None:
                pinned[start[k] + o.pinned] = 1
                has_pins = True

        stiffness = np.array([np.nan if o.material.stiffness is None else o.material.stiffness for o in objs])
        alpha_raw = np.array([np.nan if o.material.alpha is None else o.material.alpha for o in objs])
        model_ids = np.array([o.model for o in objs], dtype=np.int32)
        has_quad = bool(np.any(model_ids == MODEL_QUADRATIC))
        # The fit matters only for deformable objects (rigid is R either way).
        fit_ids = np.array(
            [FIT_NAMES[o.material.fit] if o.material.model != "rigid" else 0 for o in objs], dtype=np.int32
        )
        plastic = np.array(
            [
                (0.0, 0.0, 0.0)
                if o.plasticity is None
                else (o.plasticity.yield_strain, o.plasticity.creep, o.plasticity.max_strain)
                for o in objs
            ]
        )
        has_plasticity = bool(np.any(plastic[:, 1] > 0))

        # Match groups, flat over all objects (CSR per object, members CSR per group).
        group_counts = np.array([len(s.groups) for s in shapes], dtype=np.int64)
        group_start = np.zeros(len(objs) + 1, dtype=np.int64)
        np.cumsum(group_counts, out=group_start[1:])
        has_clusters = bool(np.any(group_counts > 1))
        groups = [(g, k) for k, s in enumerate(shapes) for g in s.groups]
        members = [(np.arange(counts[k]) if g.members is None else g.members) + start[k] for g, k in groups]
        member_start = np.zeros(len(groups) + 1, dtype=np.int64)
        np.cumsum([len(m) for m in members], out=member_start[1:])
        if member_start[-1] >= 2**31:
            raise ValueError(f"too many cluster memberships for int32 offsets: {member_start[-1]}")
        # Group data are per unit object mass (weights are object mass fractions).
        gobj = np.array([objs[k].mass for _, k in groups])
        gmass = np.array([g.mass for g, _ in groups]) * gobj
        inv_count = (
            np.concatenate(
                [
                    np.ones(counts[k]) if s.inv_group_count is None else s.inv_group_count
                    for k, s in enumerate(shapes)
                ]
            )
            if has_clusters
            else np.ones(1)
        )
        rot_groups = np.repeat(rot0, group_counts, axis=0)

        def arr(a, dtype):
            return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device)

        colliders, collider_meshes = self._collider_arrays(scalar, device)
        grids = self._grid_arrays(scalar, device) if self.collisions is not None else {}
        n_quad = len(groups) if has_quad else 1
        return Model(
            device=device,
            precision=precision,
            scalar=scalar,
            gravity=self.gravity,
            ground=self.ground,
            object_count=len(objs),
            group_count=len(groups),
            vertex_count=int(start[-1]),
            object_vertex_start=arr(start.astype(np.int32), wp.int32),
            object_group_start=arr(group_start.astype(np.int32), wp.int32),
            object_model=arr(model_ids, wp.int32),
            object_mass=arr(masses, scalar),
            object_beta=arr([o.material.beta for o in objs], scalar),
            object_stiffness=arr(stiffness, scalar),
            object_alpha_raw=arr(alpha_raw, scalar),
            object_damping=arr([o.material.damping for o in objs], scalar),
            object_plastic=arr(plastic, t.vec3),
            group_member_start=arr(member_start.astype(np.int32), wp.int32),
            group_members=arr(
                np.concatenate(members).astype(np.int32) if has_clusters else np.zeros(1, np.int32), wp.int32
            ),
            group_rest_center=arr(np.stack([g.center for g, _ in groups]), t.vec3),
            group_mass=arr(gmass, scalar),
            group_aqq_inv=arr(np.stack([g.aqq_inv for g, _ in groups]) / gobj[:, None, None], t.mat33),
            group_aqq_inv_sqrt=arr(
                np.stack([g.aqq_inv_sqrt for g, _ in groups]) / np.sqrt(gobj)[:, None, None], t.mat33
            ),
            group_aqq_inv_quad=arr(
                np.stack([g.aqq_inv_quad for g, _ in groups]) / gobj[:, None, None]
                if has_quad
                else np.zeros((n_quad, 9, 9)),
                t.mat99,
            ),
            group_quad_inv_size=arr([1.0 / g.size for g, _ in groups], scalar),
            group_pin_weight=arr([g.pin_weight for g, _ in groups] if has_pins else np.ones(1), scalar),
            group_quad_mean=arr(
                np.stack([g.quad_mean for g, _ in groups]) if has_quad else np.zeros((n_quad, 9)), t.vec9
            ),
            vertex_rest=arr(rest, t.vec3),
            vertex_mass=arr(vmass, scalar),
            vertex_pinned=arr(pinned if has_pins else np.zeros(1, np.uint8), wp.uint8),
            vertex_inv_group_count=arr(inv_count, scalar),
            initial_positions=x0,
            initial_velocities=v0,
            initial_rotations=rot_groups,
            object_names=[o.name for o in objs],
            object_faces=[o.faces for o in objs],
            object_sources=[o.source for o in objs],
            object_colors=[o.color for o in objs],
            host_object_vertex_start=start,
            host_object_model=model_ids,
            host_object_group_start=group_start,
            has_pins=has_pins,
            has_clusters=has_clusters,
            has_plasticity=has_plasticity,
            object_fit=arr(fit_ids, wp.int32),
            host_object_fit=fit_ids,
            colliders=colliders,
            collider_specs=list(self._colliders),
            collider_meshes=collider_meshes,
            collisions=self.collisions,
            sleep=self.sleep,
            **grids,
        )

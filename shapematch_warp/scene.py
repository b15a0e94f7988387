"""The scene schema: what a validated scene is, and how it becomes a :class:`Model`.

A :class:`Scene` holds the ``[simulation]`` settings, the ground, the
collision and sleep settings, the static colliders and the flat list of
objects (copies expanded), each value already checked, in SI units (m, kg,
s). :meth:`Scene.build` makes the batched :class:`Model` of it and
:meth:`Scene.make_solver` its :class:`Solver`. Scene files (TOML), their
reader and every key they may hold: :mod:`shapematch_warp.scene_file`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .builder import PRECISIONS, Clusters, Material, ModelBuilder, Plasticity
from .errors import SceneError
from .meshes import TriMesh
from .model import Collisions, Model, Sleep

__all__ = [
    "DEFAULT_STIFFNESS",
    "GroundSettings",
    "ObjectSpec",
    "OutputSettings",
    "Scene",
    "SimulationSettings",
]

# Measured (60 fps, 8 substeps, quadratic, beta 0.5): at k = 400 1/s² a
# 642-vertex sphere resting on the ground is squashed to 75% of its height;
# at 1e4 it keeps ~93% and still jiggles visibly on impact.
DEFAULT_STIFFNESS = 1.0e4
"""Default k [1/s²] when a scene gives neither ``stiffness`` nor ``alpha``."""

# A scene this big would take minutes just to build; beyond it a typo in
# ``copies.count`` is far more likely than intent.
MAX_OBJECTS = 1_000_000


@dataclass(frozen=True)
class SimulationSettings:
    """The ``[simulation]`` table.

    Attributes:
        fps: frames per second of the animation [1/s].
        substeps: solver substeps per frame.
        frames: frames simulated and written after frame 0 (the initial state).
        gravity: gravitational acceleration [m/s²].
        precision: ``"float32"`` or ``"float64"``.
        polar: polar decomposition method of the solver.
        polar_iterations: iterations of the ``"iterative"`` method.
        max_error: an error budget in (0, 1), or None: RMS vertex error over the
            run / the object's RMS rest radius, worst object; where set, a pilot
            picks substeps, precision and polar (:mod:`shapematch_warp.error_budget`).
    """

    fps: float = 60.0
    substeps: int = 8
    frames: int = 180
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    precision: str = "float32"
    polar: str = "svd64"
    polar_iterations: int = 4
    max_error: float | None = None

    @property
    def dt(self) -> float:
        """Substep length h = 1 / (fps · substeps) [s]."""
        return 1.0 / (self.fps * self.substeps)


@dataclass(frozen=True)
class GroundSettings:
    """The ``[ground]`` table: the plane z = height.

    Attributes:
        height: plane height [m].
        restitution: normal velocity kept after a bounce, in [0, 1].
        friction: Coulomb friction coefficient, >= 0.
        half_size: half edge length of the square drawn in USD [m], or None
            to fit the objects (display only: the plane is infinite).
    """

    height: float = 0.0
    restitution: float = 0.4
    friction: float = 0.5
    half_size: float | None = None


@dataclass(frozen=True, eq=False)
class ColliderSpec:
    """One ``[[colliders]]`` table: a static collider.

    Attributes:
        type: ``"plane"``, ``"sphere"``, ``"box"`` or ``"mesh"``.
        name: USD prim name.
        params: the builder's arguments for this type (see ``ModelBuilder.add_*``).
        key: where it came from in the file, e.g. ``"colliders[1]"``.
    """

    type: str
    name: str
    params: dict
    key: str


@dataclass(frozen=True, eq=False)
class ObjectSpec:
    """One object of a scene, after ``copies`` are expanded.

    Attributes:
        name: object (USD prim) name; copies carry a ``_0000`` suffix.
        key: where it came from in the file, e.g. ``"objects[2]"``.
        mesh: rest mesh in its own frame, unscaled; shared between objects
            using the same primitive or file.
        material: deformation model and parameters.
        position: where the mesh origin goes [m].
        rotation: 3x3 rotation about the mesh origin.
        scale: per-axis scale applied to the mesh first.
        velocity: initial velocity [m/s].
        angular_velocity: initial angular velocity about the centre of mass [rad/s].
        mass: total mass [kg], or None when ``density`` is given.
        density: [kg/m³], or None.
        pinned: sorted indices of vertices that never move, or None.
        pin: ``"clamp"`` or ``"point"``: how the pinned vertices weigh in the fits.
        clusters: overlapping match regions, or None (the whole object is one group).
        plasticity: plastic flow, or None (elastic).
        color: display colour (linear RGB in [0, 1]), or None for the source's or the palette's.
    """

    name: str
    key: str
    mesh: TriMesh
    material: Material
    position: tuple[float, float, float]
    rotation: np.ndarray
    scale: tuple[float, float, float]
    velocity: tuple[float, float, float]
    angular_velocity: tuple[float, float, float]
    mass: float | None
    density: float | None
    pinned: np.ndarray | None
    pin: str = "clamp"
    clusters: Clusters | None = None
    plasticity: Plasticity | None = None
    color: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class OutputSettings:
    """The ``[output]`` table: how the USD animation is written.

    Attributes:
        start_frame: time code of frame 0 (1001 for shots).
        frame_step: write every Nth simulated frame (>= 1); time codes stay frame numbers.
        up_axis: ``"Z"`` or ``"Y"``: the whole result is rotated for Y up; metres either way.
        velocities: write per-point ``velocities`` [m/s] for motion blur.
        normals: write normals recomputed per frame (also where the source mesh had none).
        layer: ``"full"`` (a stage of its own) or ``"over"`` (for objects read from USD, only
            ``over`` opinions at their source prims, to sublayer over the layout).
    """

    start_frame: int = 0
    frame_step: int = 1
    up_axis: str = "Z"
    velocities: bool = True
    normals: bool = False
    layer: str = "full"

    def __post_init__(self):
        if isinstance(self.start_frame, bool) or not isinstance(self.start_frame, int):
            raise ValueError(f"start_frame must be an integer, got {self.start_frame!r}")
        if isinstance(self.frame_step, bool) or not isinstance(self.frame_step, int) or self.frame_step < 1:
            raise ValueError(f"frame_step must be an integer >= 1, got {self.frame_step!r}")
        if self.up_axis not in ("Y", "Z"):
            raise ValueError(f"up_axis must be 'Y' or 'Z', got {self.up_axis!r}")
        if self.layer not in ("full", "over"):
            raise ValueError(f"layer must be 'full' or 'over', got {self.layer!r}")


@dataclass(eq=False)
class Scene:
    """A validated scene: settings and the flat list of objects.

    Attributes:
        file: the scene file as named by the user (for messages), or ``"<scene>"``.
        path: the scene file, or None for a scene parsed from a string.
        simulation: the ``[simulation]`` settings.
        ground: the ``[ground]`` settings, or None for no ground.
        objects: every object, copies expanded, in file order.
        collisions: the ``[collisions]`` settings (objects collide), or None.
        sleep: the ``[sleep]`` settings (still objects sleep), or None.
        colliders: the static colliders, in file order.
        output: the ``[output]`` settings.
    """

    file: str
    path: Path | None
    simulation: SimulationSettings
    ground: GroundSettings | None
    objects: list[ObjectSpec]
    collisions: Collisions | None = None
    colliders: list[ColliderSpec] = field(default_factory=list)
    sleep: Sleep | None = None
    output: OutputSettings = field(default_factory=OutputSettings)

    @property
    def vertex_count(self) -> int:
        """Total number of vertices (particles) of all objects."""
        return sum(o.mesh.n_vertices for o in self.objects)

    def build(self, device=None, precision: str | None = None) -> Model:
        """Builds the batched :class:`Model`.

        Args:
            device: Warp device, e.g. ``"cpu"`` or ``"cuda:0"`` (default: Warp's default).
            precision: ``"float32"`` or ``"float64"``; default the scene's.

        Raises:
            SceneError: the builder rejected an object (naming it).
            ValueError: unknown precision.
        """
        precision = precision or self.simulation.precision
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        builder = ModelBuilder(gravity=self.simulation.gravity)
        if self.ground is not None:
            g = self.ground
            builder.set_ground(g.height, g.restitution, g.friction)
        if self.collisions is not None:
            # By field name: set_collisions takes the Collisions fields, so a new one
            # cannot be dropped or shifted here.
            builder.set_collisions(**dataclasses.asdict(self.collisions))
        if self.sleep is not None:
            builder.set_sleep(self.sleep.distance, self.sleep.time)
        add = {
            "plane": builder.add_plane,
            "sphere": builder.add_sphere_collider,
            "box": builder.add_box_collider,
            "mesh": builder.add_mesh_collider,
        }
        for col in self.colliders:
            try:
                add[col.type](**col.params, name=col.name)
            except ValueError as exc:
                raise SceneError(self.file, col.key, str(exc)) from exc
        for obj in self.objects:
            try:
                builder.add_object(
                    obj.mesh.vertices,
                    obj.mesh.faces,
                    obj.material,
                    mass=obj.mass,
                    density=obj.density,
                    position=obj.position,
                    rotation=obj.rotation,
                    scale=obj.scale,
                    velocity=obj.velocity,
                    angular_velocity=obj.angular_velocity,
                    pinned=obj.pinned,
                    pin=obj.pin,
                    clusters=obj.clusters,
                    plasticity=obj.plasticity,
                    name=obj.name,
                    source=obj.mesh.source,
                    color=obj.color,
                )
            except ValueError as exc:
                raise SceneError(self.file, obj.key, str(exc)) from exc
        try:
            return builder.finalize(device=device, precision=precision)
        except ValueError as exc:
            raise SceneError(self.file, None, str(exc)) from exc

    def make_solver(self, model: Model, **kwargs):
        """A :class:`Solver` for ``model`` with this scene's substep and polar settings.

        Args:
            model: the model from :meth:`build`.
            **kwargs: passed on to :class:`Solver` (e.g. ``threads``).
        """
        from .solver import Solver

        s = self.simulation
        kwargs.setdefault("polar", s.polar)
        kwargs.setdefault("polar_iterations", s.polar_iterations)
        return Solver(model, s.dt, **kwargs)

    def ground_half_size(self) -> float:
        """Half edge of the ground square to draw [m]: the given one, or one that fits the objects.

        The fit covers every object's bounding sphere at its start position,
        with room for bounces and slides.
        """
        if self.ground is not None and self.ground.half_size is not None:
            return self.ground.half_size
        radius: dict[tuple, float] = {}
        reach = 0.0
        for o in self.objects:
            k = (id(o.mesh), o.scale)
            if k not in radius:
                radius[k] = float(np.linalg.norm(o.mesh.vertices * o.scale, axis=1).max())
            reach = max(reach, abs(o.position[0]) + radius[k], abs(o.position[1]) + radius[k])
        return 1.25 * reach + 1.0

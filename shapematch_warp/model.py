"""Model (static, built once) and State (what a step changes) of a batch.

Arrays are flat over all vertices of all objects (structure of arrays), with
CSR offsets per object and per match group. An object without clusters is
one group; a clustered object has several overlapping ones. Shapes use
V = vertex count, O = object count, G = group count (G = O without clusters),
K = total group memberships.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .kernels.collide import IMPULSE_FIELDS, make_impulses
from .kernels.types import FIT_MUELLER2005, MODEL_LINEAR, MODEL_QUADRATIC, compute_scalar, types_for


@dataclass
class Ground:
    """Ground plane z = height.

    Attributes:
        height: plane height [m].
        restitution: normal velocity kept after a bounce, in [0, 1].
        friction: Coulomb friction coefficient, >= 0.
    """

    height: float = 0.0
    restitution: float = 0.4
    friction: float = 0.5


@dataclass
class Collisions:
    """Object-object contact settings.

    Attributes:
        thickness: contact distance [m]: vertices closer than this to another
            object's surface are pushed out to it.
        restitution: normal velocity kept after a bounce, in [0, 1].
        friction: Coulomb coefficient, >= 0.
        resolution: signed distance grid nodes along a rest mesh's longest axis.
        iterations: projections per substep: each matches the shapes to the
            positions and then resolves the contacts again
            (``kernels/project.py``). 1 is the cheapest; 2 lets a stack of
            stiff boxes rest at 2 substeps per frame.
        max_push_speed: the most a contact pass pushes a vertex out, as a
            speed [m/s]: depth <= max_push_speed x h per pass (a push is
            motion of the substep, so its depth / h becomes velocity; soft
            objects that sink deep into each other would be shot apart).
            Deeper contacts come out over the next passes.
    """

    thickness: float = 0.01
    restitution: float = 0.2
    friction: float = 0.5
    resolution: int = 32
    iterations: int = 2
    max_push_speed: float = 1.0


@dataclass
class Sleep:
    """Sleeping: objects that have stayed still stop being simulated until something wakes them.

    An object none of whose vertices has moved farther than ``distance``
    for ``time`` seconds falls asleep (unless a moving neighbour is within
    reach): its velocity is zeroed, its substeps are skipped (no shape
    match, no motion), and in contacts it is as anchored as a pinned
    object. It wakes when a neighbour that moves farther than ``distance``
    comes within reach (``kernels/sleep.py``).
    A displacement over a window, not a speed: a vertex that flickers in
    place for a substep does not keep an object awake, a slow creep does.

    Attributes:
        distance: how far a still object's vertices may move within ``time`` [m].
        time: how long an object must stay still before it sleeps [s].
    """

    distance: float = 0.01
    time: float = 0.5


@dataclass
class Collider:
    """A static collider (host description; the kernel reads ``Model.colliders``).

    Attributes:
        name: prim name in the USD output.
        kind: ``kernels.static_contact.COLLIDER_*`` (plane, sphere, box, mesh).
        position: plane point, sphere or box centre [m] (zero for meshes).
        rotation: world from local; a plane's normal is its +Z.
        size: sphere radius in x, box half extents, mesh search distance in x [m].
        restitution: normal velocity kept after a bounce, in [0, 1].
        friction: Coulomb coefficient, >= 0.
        vertices: a mesh collider's world vertices [m], else None.
        faces: a mesh collider's triangles, else None.
    """

    name: str
    kind: int
    position: np.ndarray
    rotation: np.ndarray
    size: np.ndarray
    restitution: float
    friction: float
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None


@dataclass
class Model:
    """Static description of a batch of objects, on one device, in one precision.

    Device arrays (``wp.array``):
        object_vertex_start: first vertex of each object, shape [O + 1], int32 (CSR).
        object_group_start: first match group of each object, shape [O + 1], int32 (CSR).
        object_model: 0 rigid, 1 linear, 2 quadratic, shape [O], int32.
        object_mass: total mass [kg], shape [O].
        object_beta: linear/quadratic blend β, shape [O].
        object_stiffness: k [1/s²], shape [O]; alpha = min(1, k h²). NaN where a raw alpha is given.
        object_alpha_raw: per-step alpha (time-step dependent), shape [O]; NaN where stiffness is given.
        object_damping: c [1/s], shape [O]; velocity kept per step exp(-c h).
        object_plastic: (yield, creep [1/s], max) of plastic flow, zeros where elastic, shape [O], vec3.
        object_fit: the goal fit, ``kernels.types.FIT_*`` (0 conservative, 1 mueller2005), shape [O], int32.
        group_member_start: first membership of each group, shape [G + 1], int32 (CSR into group_members).
        group_members: vertex index of each membership, shape [K], int32 (size 1 without clusters:
            a single group is its object's contiguous vertex range).
        group_rest_center: rest centre of mass of the group relative to its object's [m], shape [G], vec3.
        group_mass: group mass [kg] (a vertex counts fully in each of its groups), shape [G].
        group_aqq_inv: (Σ m q qᵀ)⁻¹ [1/(kg m²)] over the group, pseudo-inverse, shape [G], mat33.
        group_aqq_inv_sqrt: (Σ m q qᵀ)^(-1/2) [1/(kg^½ m)], symmetric, for the volume-preserving fit;
            zero where the rest shape has no volume (planar, collinear, a point), shape [G], mat33.
        group_aqq_inv_quad: (Σ m (q~ - q~̄)(q~ - q~̄)ᵀ)⁻¹, the centred quadratic moment, pseudo-inverse,
            shape [G], 9x9 (size 1 without quadratic objects).
        group_quad_inv_size: 1/L [1/m], L the group's RMS rest radius; the quadratic coordinates
            are q~ = [x, y, z, x²/L, y²/L, z²/L, xy/L, yz/L, zx/L], all in metres, so that
            Ã_qq stays well conditioned at any size, shape [G].
        group_quad_mean: q~̄ = Σ m q~ / Σ m [m], shape [G], vec9 (size 1 without quadratic objects).
        group_pin_weight: the factor of the group's pinned vertices' masses in its fits (1 for
            ``pin = "point"``), shape [G] (size 1 without pins). The group moments above are
            taken with these fit weights.
        vertex_rest: rest offset q from the object's rest centre of mass [m], shape [V], vec3.
        vertex_mass: vertex masses [kg], shape [V].
        vertex_pinned: 1 for kinematic (pinned) vertices, shape [V], uint8 (size 1 if none).
        vertex_inv_group_count: 1 / number of groups of each vertex, shape [V] (size 1 without clusters).

    Static colliders: ``colliders`` (the kernel's struct, see
    ``kernels.static_contact.collider_struct``), ``collider_specs`` (a
    :class:`Collider` each, for output) and ``collider_meshes`` (the
    ``wp.Mesh`` objects the struct refers to, kept alive here).

    Object-object contact (``collisions`` set, else None): ``object_grid``
    [O] (the signed distance grid of each object's rest mesh, in rest
    offsets q), and the packed grids ``grid_origin`` [m], ``grid_cell`` [m],
    ``grid_dims``, ``grid_offset``, ``grid_distance`` [m] and ``grid_face``
    (see ``shapematch_warp.sdf.PackedGrids``).

    Host data:
        object_names, object_faces (int32 [F, 3] per object, shared between
        copies of one mesh), object_sources (a ``topology.SourceTopology``
        per object, or None: the output is the vertices and triangles),
        object_colors (linear RGB per object, or None), ground (or None), gravity [m/s²], precision,
        sleep (a :class:`Sleep`, or None: objects never sleep).
    """

    device: wp.context.Device
    precision: str
    scalar: type
    gravity: tuple[float, float, float]
    ground: Ground | None
    object_count: int
    group_count: int
    vertex_count: int

    object_vertex_start: wp.array
    object_group_start: wp.array
    object_model: wp.array
    object_mass: wp.array
    object_beta: wp.array
    object_stiffness: wp.array
    object_alpha_raw: wp.array
    object_damping: wp.array
    object_plastic: wp.array
    group_member_start: wp.array
    group_members: wp.array
    group_rest_center: wp.array
    group_mass: wp.array
    group_aqq_inv: wp.array
    group_aqq_inv_sqrt: wp.array
    group_aqq_inv_quad: wp.array
    group_quad_inv_size: wp.array
    group_quad_mean: wp.array
    vertex_rest: wp.array
    vertex_mass: wp.array
    vertex_pinned: wp.array
    vertex_inv_group_count: wp.array

    # Initial state (host, float64) and host-side descriptions.
    initial_positions: np.ndarray
    initial_velocities: np.ndarray
    initial_rotations: np.ndarray
    object_names: list[str]
    object_faces: list[np.ndarray]
    host_object_vertex_start: np.ndarray
    host_object_model: np.ndarray
    host_object_group_start: np.ndarray
    has_pins: bool
    has_clusters: bool
    has_plasticity: bool
    object_fit: wp.array = None
    host_object_fit: np.ndarray = None
    group_pin_weight: wp.array = None
    colliders: object = None
    collider_specs: list = field(default_factory=list)
    collider_meshes: list = field(default_factory=list)
    collisions: Collisions | None = None
    object_grid: wp.array | None = None
    grid_origin: wp.array | None = None
    grid_cell: wp.array | None = None
    grid_dims: wp.array | None = None
    grid_offset: wp.array | None = None
    grid_distance: wp.array | None = None
    grid_face: wp.array | None = None
    sleep: Sleep | None = None
    object_sources: list = field(default_factory=list)
    object_colors: list = field(default_factory=list)

    @property
    def local_frames(self) -> bool:
        """True if positions are stored relative to a per-object float64 origin (float32 storage).

        float32 rounds a position to eps |x|: 0.5 mm at 10 km from the world
        origin, every substep, and nothing removes that noise (a resting
        object random-walks, elastic modes pick it up). Relative to an origin
        near the object the stored numbers are of the object's size; the
        step kernel moves the origin along when the object has travelled
        away from it (:data:`REBASE_DISTANCE`). float64 storage keeps world
        positions (origins stay zero).
        """
        return self.scalar == wp.float32

    @property
    def has_linear(self) -> bool:
        """True if any object uses the linear model."""
        return bool(np.any(self.host_object_model == MODEL_LINEAR))

    @property
    def has_mueller2005(self) -> bool:
        """True if any deformable object uses the paper's fit (``Material(fit="mueller2005")``)."""
        return self.host_object_fit is not None and bool(np.any(self.host_object_fit == FIT_MUELLER2005))

    @property
    def has_quadratic(self) -> bool:
        """True if any object uses the quadratic model."""
        return bool(np.any(self.host_object_model == MODEL_QUADRATIC))

    def contacts(self, accumulate64: bool = True) -> Contacts:
        """Returns new :class:`Contacts` for a State of this model (nothing in contact yet).

        Args:
            accumulate64: as the :class:`~shapematch_warp.solver.Solver` that steps them
                (the impulses are in the precision of its arithmetic).
        """
        compute = compute_scalar(self.scalar, bool(accumulate64) and self.scalar == wp.float32)
        st = types_for(self.scalar)
        n = self.object_count if self.collisions is not None else 1
        with wp.ScopedDevice(self.device):
            if self.collisions is not None:
                starts = self.host_object_vertex_start
                x0 = self.initial_positions
                lower = wp.array(np.minimum.reduceat(x0, starts[:-1], axis=0), dtype=wp.vec3f)
                upper = wp.array(np.maximum.reduceat(x0, starts[:-1], axis=0), dtype=wp.vec3f)
                impulses = make_impulses(compute, self.vertex_count, self.object_count)
                bvh = wp.Bvh(lower, upper)
            else:
                lower = wp.zeros(1, dtype=wp.vec3f)
                upper = wp.zeros(1, dtype=wp.vec3f)
                impulses = make_impulses(compute, 1, 1)
                bvh = None
            return Contacts(
                object_lower=lower,
                object_upper=upper,
                object_center=wp.zeros(n, dtype=st.vec3),
                object_frame=wp.zeros(n, dtype=st.mat33),
                impulses=impulses,
                bvh=bvh,
                compute=compute,
            )

    def state(self) -> State:
        """Returns a new State at the model's initial positions and velocities."""
        t = types_for(self.scalar)
        with wp.ScopedDevice(self.device):
            eye = np.broadcast_to(np.eye(3), (self.group_count if self.has_plasticity else 1, 3, 3))
            state = State(
                x=wp.zeros(self.vertex_count, dtype=t.vec3),
                v=wp.array(self.initial_velocities, dtype=t.vec3),
                group_rotation=wp.array(self.initial_rotations, dtype=t.quat),
                group_plastic=wp.array(np.ascontiguousarray(eye), dtype=t.mat33),
                origin=wp.zeros(self.object_count, dtype=wp.vec3d),
                asleep=wp.zeros(self.object_count if self.sleep else 1, dtype=wp.int32),
                still_time=wp.zeros(self.object_count if self.sleep else 1, dtype=wp.float32),
                still_from=wp.zeros(self.vertex_count if self.sleep else 1, dtype=t.vec3),
                local_frames=self.local_frames,
                vertex_start=self.host_object_vertex_start,
            )
        state.set_positions(self.initial_positions)
        return state


@dataclass
class State:
    """What a substep changes.

    Attributes:
        x: vertex positions [m] relative to their object's ``origin``, shape [V], vec3
            (world positions where origins are zero: float64 storage). Read and write
            world positions with :meth:`positions` and :meth:`set_positions`.
        v: vertex velocities [m/s], shape [V], vec3.
        group_rotation: rotation of each group's match (quaternion x, y, z, w),
            shape [G]; the warm start of the iterative polar decomposition.
        group_plastic: plastic deformation S_p of each group's rest shape (symmetric,
            det 1), shape [G] (size 1 when no object is plastic), mat33.
        origin: world position [m] of each object's local frame, shape [O], float64 vec3
            (see :attr:`Model.local_frames`).
        asleep: 1 for a sleeping object (see :class:`Sleep`), shape [O] (size 1 without sleep), int32.
        still_time: how long each awake object has been still [s], shape [O] (size 1 without
            sleep), float32.
        still_from: the vertex positions (as ``x``) where each object's still time began,
            shape [V] (size 1 without sleep), vec3.
        local_frames: whether ``x`` is relative to ``origin`` (else origins stay zero).
        vertex_start: host copy of the model's first vertex of each object, [O + 1].
    """

    x: wp.array
    v: wp.array
    group_rotation: wp.array
    group_plastic: wp.array
    origin: wp.array
    asleep: wp.array
    still_time: wp.array
    still_from: wp.array
    local_frames: bool
    vertex_start: np.ndarray

    def positions(self) -> np.ndarray:
        """World vertex positions [m], float64, shape [V, 3] (waits for the device)."""
        x = self.x.numpy().astype(np.float64)
        if self.local_frames:
            x += np.repeat(self.origin.numpy(), np.diff(self.vertex_start), axis=0)
        return x

    def velocities(self) -> np.ndarray:
        """World vertex velocities [m/s], float64, shape [V, 3] (waits for the device)."""
        return self.v.numpy().astype(np.float64)

    def sleeping(self) -> np.ndarray:
        """Which objects are asleep, bool, shape [O] (all False without sleep; waits for the device)."""
        n = len(self.vertex_start) - 1
        asleep = self.asleep.numpy()
        return asleep.astype(bool) if len(asleep) == n else np.zeros(n, dtype=bool)

    def set_positions(self, x: np.ndarray) -> None:
        """Sets the world vertex positions [m], shape [V, 3]; origins move to each object's first vertex."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        if self.local_frames:
            origin = x[self.vertex_start[:-1]]
            self.origin.assign(origin)
            x = x - np.repeat(origin, np.diff(self.vertex_start), axis=0)
        self.x.assign(x.astype(np.float32 if self.x.dtype == wp.vec3f else np.float64))

    def assign(self, other: State) -> None:
        """Copies ``other`` into this state (no allocation)."""
        self.x.assign(other.x)
        self.v.assign(other.v)
        self.group_rotation.assign(other.group_rotation)
        self.group_plastic.assign(other.group_plastic)
        self.origin.assign(other.origin)
        self.asleep.assign(other.asleep)
        self.still_time.assign(other.still_time)
        self.still_from.assign(other.still_from)


@dataclass
class Contacts:
    """Object-object contact state that lasts from one substep to the next.

    Made for a :class:`State` by :meth:`Model.contacts` and passed with it to
    ``Solver.step`` and ``Solver.advance``. Like the State it is the solver's
    input and output, never kept inside a solver: copy both
    (:meth:`State.assign`, :meth:`assign`) to save a run, and step them with
    any solver of the model to resume it. Without ``[collisions]`` it holds
    placeholders of size 1.

    Attributes:
        object_lower, object_upper: each object's world bounds after its last
            projection [m], shape [O], vec3f (a sleeping object keeps its last).
        object_center: each object's centre of mass after its last projection [m],
            relative to its origin (``State.origin``), shape [O].
        object_frame: each object's linear goal map of its last projection (a
            clustered object's: its first group's rotation), rest frame to world,
            shape [O], mat33.
        impulses: the pairs' accumulated rigid-body impulses, warm starts and
            static-friction anchors, per vertex (``kernels.collide.impulse_struct``).
        bvh: the broad phase's ``wp.Bvh`` over the bounds (None without collisions).
        compute: scalar type of the impulses (the solver's arithmetic).
    """

    object_lower: wp.array
    object_upper: wp.array
    object_center: wp.array
    object_frame: wp.array
    impulses: object
    bvh: wp.Bvh | None
    compute: type

    def assign(self, other: Contacts) -> None:
        """Copies ``other`` into these contacts (no allocation)."""
        for name in ("object_lower", "object_upper", "object_center", "object_frame"):
            getattr(self, name).assign(getattr(other, name))
        for name in IMPULSE_FIELDS:
            getattr(self.impulses, name).assign(getattr(other.impulses, name))
        if self.bvh is not None:
            self.bvh.refit()

"""Solver: advances a State (and its Contacts) by substeps of one fixed length, in place.

A substep is a short list of stages, each a host function in ``kernels/``
that launches its kernel over one shard of objects:

- without object-object contacts, Müller's substep: ``shape_match`` (fit,
  goals, vertex update, ground and colliders), then the two ``sleep`` stages
  where the scene sleeps;
- with ``[collisions]``: ``collide.carry_impulses`` and ``project.predict``,
  then per projection ``shape_match`` and ``collide.resolve`` (broad phase,
  pair count, relaxation passes), ``project.finish_velocity``, then sleep.

On Warp's CPU device a launch runs on one thread, so the batch is split into
contiguous shards of objects of about equal cost, and each shard is launched
from its own Python thread (the native call drops the GIL). Without contacts
objects do not interact: each shard's substeps are captured once per state
as a graph (CPU graphs replay in C++; on CUDA one CUDA graph). With contacts
the shards meet after every stage, and each stage's launches are recorded
once per (state, contacts) and replayed.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import warp as wp

from .kernels import collide, project, sleep
from .kernels.collide import ContactFeatures, ContactScratch, contact_scratch
from .kernels.lanes import SUM_COLUMNS
from .kernels.polar import POLAR_METHODS
from .kernels.shape_match import MASK_GROUPS, StepFeatures, shape_match, uses_lanes
from .kernels.sleep import SleepFeatures
from .kernels.types import compute_scalar, types_for
from .model import Contacts, Model, State

# A shard's cost model: per-object work (the polar decomposition and the goal
# map) is worth about this many vertices (one float64 SVD ~ 1.5 µs against
# ~12 ns per vertex).
_OBJECT_COST_IN_VERTICES = 100


@dataclass
class Diagnostics:
    """Per-group and per-vertex intermediate results of the last substep.

    Written only by a solver made with ``diagnostics=True`` (tests, tools).
    Groups are objects for objects without clusters.

    Attributes:
        centroid: centre of mass [m], shape [G], vec3.
        apq: A_pq = Σ m (x - c) qᵀ [kg m²] (3x3 block), or for quadratic
            objects Ã_pq = Σ m (x - c) q~ᵀ (3x9; q~ as in ``Model.group_quad_inv_size``), shape [G], 3x9.
        rotation: polar rotation R of A_pq, shape [G], mat33.
        transform: goal map T (3x9: linear block first; zero quadratic blocks
            for rigid and linear objects), shape [G].
        goal: goal position g of each vertex [m] (mean over its groups), shape [V], vec3.
    """

    centroid: wp.array
    apq: wp.array
    rotation: wp.array
    transform: wp.array
    goal: wp.array


class Shard(NamedTuple):
    """A contiguous range of objects launched together: ``first`` object, ``count`` objects, ``index``."""

    first: int
    count: int
    index: int


@dataclass
class StepData:
    """What a solver derives from its model at its substep length, and its scratch, allocated once.

    Scalars are of the kernels' arithmetic precision (``compute``).

    Attributes:
        compute: scalar type of the arithmetic (float64 with ``accumulate64``).
        step_features, contact_features, sleep_features: the kernel variants.
        h: substep length [s].
        gravity: [m/s²].
        ground: (height [m], restitution, friction) of the ground (zeros without one).
        bounce_speed: a contact slower than this [m/s] does not bounce: 2 |g| h
            (resting vertices gain |g| h per substep and would otherwise chatter).
        plastic_h: time the plastic flow advances per shape match [s]: h / projections.
        object_alpha: alpha of one shape match, min(1, k h²) (or the raw alpha)
            spread over the projections, 1 - (1 - alpha)^(1/projections), shape [O].
        object_keep: velocity kept per substep, exp(-c h), shape [O].
        vertex_group_mask: bit j set where the vertex is in group j of its object, for
            clustered objects of at most ``MASK_GROUPS`` groups with lanes, shape [V] (or 1).
        vertex_goal_sum: clustered objects' goal sums, shape [V] (size 1 without clusters).
        x_old: positions at the start of a collision substep (as ``State.x``), shape [V].
        v_extra: velocity of a bounce the motion does not show [m/s], shape [V].
        static_held: what a vertex's static contacts held so far in the substep
            (depth [m], friction budget [m]), shape [V].
        lane_sums: each group's vertex sums from ``kernels/lanes.py`` (a clustered
            object's bounce moments in its first group's row), shape
            [G, SUM_COLUMNS] (one row where the step kernel does not use them).
        near_list: each object's vertices that the lanes left to the kernel's own
            update (near the ground), from its first vertex's index, shape [V] (or 1).
        woken: objects a moving neighbour marked this substep, shape [O] (size 1 without sleep).
        contact: the contact passes' buffers, or None without collisions.
        diagnostics: :class:`Diagnostics` (size 1 unless the solver writes them).
    """

    compute: type
    step_features: StepFeatures
    contact_features: ContactFeatures
    sleep_features: SleepFeatures
    h: float
    gravity: object
    ground: tuple
    bounce_speed: float
    plastic_h: float
    object_alpha: wp.array
    object_keep: wp.array
    vertex_group_mask: wp.array
    vertex_goal_sum: wp.array
    x_old: wp.array
    v_extra: wp.array
    static_held: wp.array
    lane_sums: wp.array
    near_list: wp.array
    woken: wp.array
    contact: ContactScratch | None
    diagnostics: Diagnostics


def _split_shards(model: Model, n: int) -> list[Shard]:
    """Contiguous object ranges of about equal cost."""
    groups = np.diff(model.host_object_group_start)
    counts = (
        np.diff(model.host_object_vertex_start) * np.where(groups > 1, 2, 1)
        + _OBJECT_COST_IN_VERTICES * groups
    )
    cum = np.cumsum(counts)
    bounds = [0]
    for k in range(1, n):
        bounds.append(int(np.searchsorted(cum, cum[-1] * k / n)))
    bounds.append(model.object_count)
    bounds = sorted(set(bounds))
    ranges = [(a, b - a) for a, b in itertools.pairwise(bounds) if b > a]
    return [Shard(first, count, k) for k, (first, count) in enumerate(ranges)]


def _group_masks(m: Model) -> np.ndarray:
    """Per vertex, bit j set where it is in group j of its object (objects of <= MASK_GROUPS groups)."""
    group_start = np.asarray(m.host_object_group_start, dtype=np.int64)
    member_start = m.group_member_start.numpy().astype(np.int64)
    counts = np.diff(group_start)
    group_object = np.repeat(np.arange(m.object_count), counts)
    local = np.arange(m.group_count) - group_start[group_object]
    eligible = (counts[group_object] > 1) & (counts[group_object] <= MASK_GROUPS)
    bits = np.where(eligible, np.left_shift(np.uint64(1), local.astype(np.uint64)), np.uint64(0))
    member_group = np.repeat(np.arange(m.group_count), np.diff(member_start))
    mask = np.zeros(m.vertex_count, dtype=np.uint64)
    np.bitwise_or.at(mask, m.group_members.numpy(), bits[member_group])
    return mask.astype(np.uint32).view(np.int32)


def _step_data(model: Model, dt: float, features: StepFeatures, shards: int, diagnostics: bool) -> StepData:
    """The per-step parameters of ``model`` at substep ``dt`` [s], and the scratch buffers."""
    m = model
    compute = compute_scalar(m.scalar, features.accumulate64)
    st, ct = types_for(m.scalar), types_for(compute)
    projections = m.collisions.iterations if m.collisions is not None else 1
    stiffness = m.object_stiffness.numpy().astype(np.float64)
    alpha_raw = m.object_alpha_raw.numpy().astype(np.float64)
    alpha = np.where(np.isnan(alpha_raw), np.minimum(1.0, stiffness * dt * dt), alpha_raw)
    # The projections together restore one substep's alpha: the material does not
    # stiffen with their number.
    alpha = 1.0 - (1.0 - alpha) ** (1.0 / projections) if m.collisions is not None else alpha
    keep = np.exp(-m.object_damping.numpy().astype(np.float64) * dt)
    g = m.gravity
    ground = (m.ground.height, m.ground.restitution, m.ground.friction) if m.ground else (0.0, 0.0, 0.0)
    colliding = m.collisions is not None
    nv = m.vertex_count if colliding else 1
    lanes = uses_lanes(features)
    with wp.ScopedDevice(m.device):
        nd, gd = (m.vertex_count, m.group_count) if diagnostics else (1, 1)
        return StepData(
            compute=compute,
            step_features=features,
            contact_features=ContactFeatures(
                shards=shards,
                pins=m.has_pins,
                sleep=m.sleep is not None,
                ground=m.ground is not None,
                colliders=len(m.collider_specs) > 0,
                accumulate64=features.accumulate64,
            ),
            sleep_features=SleepFeatures(collisions=colliding, accumulate64=features.accumulate64),
            h=compute(dt),
            gravity=ct.vec3(*g),
            ground=tuple(compute(value) for value in ground),
            bounce_speed=compute(2.0 * math.sqrt(g[0] ** 2 + g[1] ** 2 + g[2] ** 2) * dt),
            plastic_h=compute(dt / projections),
            object_alpha=wp.array(alpha, dtype=m.scalar),
            object_keep=wp.array(keep, dtype=m.scalar),
            vertex_group_mask=wp.array(_group_masks(m) if lanes and m.has_clusters else [0], dtype=wp.int32),
            vertex_goal_sum=wp.zeros(m.vertex_count if m.has_clusters else 1, dtype=ct.vec3),
            x_old=wp.zeros(nv, dtype=st.vec3),
            v_extra=wp.zeros(nv, dtype=ct.vec3),
            static_held=wp.zeros(nv, dtype=ct.vec2),
            lane_sums=wp.zeros((m.group_count if lanes else 1, SUM_COLUMNS), dtype=compute),
            near_list=wp.zeros(m.vertex_count if lanes else 1, dtype=wp.int32),
            woken=wp.zeros(m.object_count if m.sleep else 1, dtype=wp.int32),
            contact=contact_scratch(m, compute, shards) if colliding else None,
            diagnostics=Diagnostics(
                centroid=wp.zeros(gd, dtype=st.vec3),
                apq=wp.zeros(gd, dtype=st.mat39),
                rotation=wp.zeros(gd, dtype=st.mat33),
                transform=wp.zeros(gd, dtype=st.mat39),
                goal=wp.zeros(nd, dtype=st.vec3),
            ),
        )


class Solver:
    """Advances a :class:`State` of a :class:`Model` by substeps of length ``dt``.

    Stepping is in place: ``step(state, contacts)`` overwrites both. All
    scratch is allocated here, none per step; the state and its contacts are
    the only data a substep carries to the next.

    Args:
        model: the batch.
        dt: substep length h [s].
        polar: polar decomposition, one of ``"svd"``, ``"svd64"``, ``"iterative"``.
        polar_iterations: iterations of ``"iterative"``.
        threads: CPU shards launched in parallel (default: the CPU count);
            ignored on CUDA.
        diagnostics: also write :class:`Diagnostics` (slower; for tests).
        accumulate64: for float32 models, do the arithmetic of a substep in
            float64 and store float32 (default; a resting float32 object
            drifts otherwise). False is pure float32.
        reassociate: compile the step kernel at -O3 with floating-point sums
            that clang may reorder (``StepFeatures.reassociate``). Off by
            default: it is not faster on the CPU (``shapematch bench
            --reassociate`` measures it).
        lanes: on the CPU, the vertex passes as vectorised native loops
            (``StepFeatures.lanes``; the same sums in another order). False
            runs Warp's scalar loops everywhere.
    """

    def __init__(
        self,
        model: Model,
        dt: float,
        *,
        polar: str = "svd64",
        polar_iterations: int = 4,
        threads: int | None = None,
        diagnostics: bool = False,
        accumulate64: bool = True,
        reassociate: bool = False,
        lanes: bool = True,
    ):
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"substep length must be > 0 [s], got {dt}")
        if polar not in POLAR_METHODS:
            raise ValueError(f"polar must be one of {POLAR_METHODS}, got {polar!r}")
        if polar == "iterative" and polar_iterations < 1:
            raise ValueError(f"polar_iterations must be >= 1, got {polar_iterations}")
        self.model = model
        self.dt = float(dt)
        self.device = model.device
        self.features = StepFeatures(
            linear=model.has_linear,
            quadratic=model.has_quadratic,
            ground=model.ground is not None,
            colliders=len(model.collider_specs) > 0,
            collisions=model.collisions is not None,
            pins=model.has_pins,
            clusters=model.has_clusters,
            plasticity=model.has_plasticity,
            mueller2005=model.has_mueller2005,
            sleep=model.sleep is not None,
            accumulate64=bool(accumulate64) and model.scalar == wp.float32,
            polar=polar,
            polar_iterations=int(polar_iterations) if polar == "iterative" else 0,
            diagnostics=diagnostics,
            reassociate=bool(reassociate),
            lanes=bool(lanes) and model.device.is_cpu,
        )
        self.colliding = model.collisions is not None
        self.iterations = model.collisions.iterations if self.colliding else 1
        if self.device.is_cpu:
            n = threads if threads is not None else (os.cpu_count() or 1)
            self.shards = _split_shards(model, max(1, min(n, model.object_count)))
        else:
            self.shards = [Shard(0, model.object_count, 0)]
        # A collision substep's shape match is the projection variant (kernels/project.py).
        features = replace(self.features, project=self.colliding)
        self.data = _step_data(model, self.dt, features, len(self.shards), diagnostics)
        self.diagnostics = self.data.diagnostics
        self._placeholder = model.contacts(accumulate64) if not self.colliding else None
        self._pool = ThreadPoolExecutor(len(self.shards) - 1) if len(self.shards) > 1 else None
        self._launches: dict[tuple, dict] = {}
        self._graphs: dict[tuple, list] = {}
        # Wall time [s] of the substep stages, with object-object contacts (CPU launches are synchronous).
        self.phase_seconds = {"step": 0.0, "contacts": 0.0}
        # Compile (or load from the kernel cache) now, before any thread launches.
        for kernel in self.substep_kernels:
            wp.load_module(kernel.module, device=self.device)

    @property
    def substep_kernels(self) -> list:
        """Every kernel a substep launches (the step kernel first)."""
        from .kernels.shape_match import step_kernel

        m, d = self.model, self.data
        kernels = [step_kernel(m.scalar, d.step_features)]
        if self.colliding:
            f = d.contact_features
            kernels += [
                project.predict_kernel(m.scalar, d.step_features),
                project.velocity_kernel(m.scalar, f),
                collide.carry_impulses_kernel(d.compute),
                collide.object_motion_kernel(m.scalar, f),
                collide.narrow_phase_kernel(m.scalar, f, True),
                collide.narrow_phase_kernel(m.scalar, f, False),
                collide.apply_kernel(m.scalar, f),
            ]
        if m.sleep is not None:
            kernels += [sleep.measure_kernel(m.scalar, d.sleep_features), sleep.update_kernel(m.scalar)]
        return kernels

    # -- the substeps ----------------------------------------------------------------------------------

    def _muller_substep(self, state: State, contacts: Contacts, shard: Shard) -> None:
        """One substep of one shard's objects, without object-object contacts (captured in a graph)."""
        m, d = self.model, self.data
        shape_match(m, state, contacts, d, shard)
        if m.sleep is not None:
            sleep.measure_stillness(m, state, contacts, d, shard)
            sleep.update_sleep(m, state, contacts, d, shard)

    def _collision_substep(self, state: State, contacts: Contacts) -> None:
        """One substep with object-object contacts: predict, then project onto shapes and contacts."""
        run = self._runner(state, contacts)
        t0 = time.perf_counter()
        in_contacts = 0.0
        sleeping = self.model.sleep is not None
        for k in range(self.iterations):
            # The first projection starts the substep: the impulses carried, the positions predicted.
            start = (collide.carry_impulses, project.predict) if k == 0 else ()
            run(*start, shape_match)
            t1 = time.perf_counter()
            collide.resolve(run, contacts, self.data, projection=k, projections=self.iterations)
            in_contacts += time.perf_counter() - t1
        if sleeping:
            run(project.finish_velocity, sleep.measure_stillness)
            run(sleep.update_sleep)
        else:
            run(project.finish_velocity)
        self.phase_seconds["step"] += (time.perf_counter() - t0) - in_contacts
        self.phase_seconds["contacts"] += in_contacts

    def _runner(self, state: State, contacts: Contacts):
        """``run(*stages, **kwargs)``: stages on every shard in parallel, from launches recorded on first use.

        The shards meet after each call; the stages of one call run shard by
        shard without meeting in between (each reads and writes only its own
        objects). Launches are recorded per (state, contacts): a recorded
        launch replays without packing its arguments again.
        """
        key = (*self._state_key(state), id(contacts))
        entry = self._launches.get(key)
        if entry is None:
            # The state and contacts stay alive with their launches, so that their ids are not reused.
            entry = self._launches[key] = {"bound": (state, contacts)}
        m, d = self.model, self.data

        def run(*stages, **kwargs) -> None:
            key = (stages, *kwargs.items())
            launches = entry.get(key)
            if launches is None:
                launches = [
                    [stage(m, state, contacts, d, shard, record=True, **kwargs) for stage in stages]
                    for shard in self.shards
                ]
                entry[key] = launches
            self._run_shards(_launch_all, launches)

        return run

    def _run_shards(self, fn, items) -> None:
        if self._pool is None:
            fn(items[0])
            return
        futures = [self._pool.submit(fn, it) for it in items[1:]]
        fn(items[0])
        for fut in futures:
            fut.result()

    @staticmethod
    def _state_key(state: State) -> tuple:
        return (id(state.x), id(state.v), id(state.group_rotation), id(state.group_plastic))

    def _contacts_for(self, contacts: Contacts | None) -> Contacts:
        if not self.colliding:
            return self._placeholder
        if contacts is None:
            raise ValueError(
                "this model has object-object collisions: pass the state's contacts, "
                "e.g. contacts = model.contacts(), then solver.advance(state, n, contacts)"
            )
        if contacts.compute != self.data.compute:
            raise ValueError(
                f"the contacts hold {contacts.compute.__name__} impulses, the solver computes in "
                f"{self.data.compute.__name__}: make them with model.contacts(accumulate64=...) as the solver"
            )
        return contacts

    def step(self, state: State, contacts: Contacts | None = None) -> None:
        """Advances ``state`` (and, with collisions, its ``contacts``) by one substep, in place."""
        self.advance(state, 1, contacts)

    def advance(self, state: State, substeps: int, contacts: Contacts | None = None) -> None:
        """Advances ``state`` (and its ``contacts``) by ``substeps`` substeps, in place.

        ``contacts`` (from :meth:`Model.contacts`) is required where the model
        has object-object collisions and ignored otherwise. Without them, each
        shard's substeps are captured into a graph the first time a (state,
        substeps) pair is seen, then replayed.
        """
        if substeps < 1:
            return
        contacts = self._contacts_for(contacts)
        if self.colliding:
            # The broad phase's BVH is refitted on the host between launches.
            for _ in range(substeps):
                self._collision_substep(state, contacts)
            return
        key = (*self._state_key(state), substeps)
        entry = self._graphs.get(key)
        if entry is None:
            graphs = []
            for shard in self.shards:
                with wp.ScopedCapture(device=self.device) as capture:
                    for _ in range(substeps):
                        self._muller_substep(state, contacts, shard)
                graphs.append(capture.graph)
            # The state stays alive with its graphs, so that its ids are not reused.
            entry = self._graphs[key] = (state, graphs)
        self._run_shards(wp.capture_launch, entry[1])

    def close(self) -> None:
        """Stops the solver's worker threads."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


def _launch_all(launches) -> None:
    for launch in launches:
        launch.launch()

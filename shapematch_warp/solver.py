"""Solver: advances a State by substeps of one fixed length, in place.

On Warp's CPU device a launch runs on one thread, so the batch is split
into contiguous shards of objects of about equal cost, and each shard is
launched from its own Python thread (the native call drops the GIL).
Without object-object contacts objects do not interact, so shards only meet
at the end of :meth:`Solver.advance`: each shard's substeps are captured
once per state as a graph (CPU graphs replay in C++; on CUDA one CUDA
graph), so a frame costs one replay per shard, not one Python launch per
substep. With contacts (``kernels/project.py``), the shards meet after each
stage of a substep: per projection the step kernel (the first one also
predicting), the broad phase (refitted on the host) and the contact
relaxation; last, the velocity of what the contacts moved. With
``[sleep]``, every substep ends with the two sleep stages
(``kernels/sleep.py``; without contacts, within each shard's graph).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import warp as wp

from .kernels.collide import (
    REACH,
    apply_kernel,
    carry_impulses_kernel,
    collide_kernel,
    make_impulses,
    object_motion_kernel,
)
from .kernels.polar import POLAR_METHODS
from .kernels.project import velocity_kernel
from .kernels.shape_match import StepFeatures, compute_scalar, step_kernel
from .kernels.sleep import measure_kernel, update_kernel
from .kernels.types import types_for
from .model import Model, State

# A shard's cost model: per-object work (the polar decomposition and the
# goal map) is worth about this many vertices (measured: one float64-promoted
# SVD ~ 1.5 µs against ~12 ns per vertex).
_OBJECT_COST_IN_VERTICES = 100
# Relaxation iterations of the object-object contacts per projection (Jacobi,
# see kernels/collide.py; a substep makes Collisions.iterations projections).
# Measured before the projections, with one Müller substep: head-on spheres
# pass at 2-4; 4 brought the 16-substep sphere pile's vmax from 0.03-0.13
# to 0.01-0.06 m/s (4 seeds), but its creep stayed 4-11 mm in the third
# second and the 2-substep cases gained nothing, for two more narrow phases.
CONTACT_ITERATIONS = 2
# Relaxation iterations of the first projection (on the prediction, after the
# restart from the last substep's impulses) where more projections follow.
# Measured over 128 drops of each sphere pile at 2 substeps (rest in the third
# second; BENCHMARKS.md, "Rest stability"): 2 (CONTACT_ITERATIONS): 167 of 256;
# 1: 205 (the stack of 5 boxes still rests: 2.9 mm, 0.9 with 2), and a narrow
# phase less (bench --pile, 1000 objects: 22.9-25.0 against 29.2-30.8 µs per
# object-step). Over seeds 1-64 alone (82 of 128 with 2, 99 with 1): 1 in
# every projection 90, but the stack crept 29.9 mm; 3 in every projection 42.
FIRST_PROJECTION_ITERATIONS = 1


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


class _Recorded(NamedTuple):
    """A state's recorded launches (:meth:`Solver._recorded`)."""

    steps: list  # step-kernel launches of every shard (a collision substep's first projection)
    state: State  # kept alive with its launches, so that its ids are not reused
    contact: dict | None  # the collision substep's other stages (Solver._contact_launches)
    sleep: list  # [measure, update] launches of every shard, [] without sleep
    per_shard: list  # each shard's substep without contacts: step, then its sleep stages


def _split_shards(model: Model, n: int) -> list[tuple[int, int]]:
    """Contiguous (first object, object count) ranges of about equal cost."""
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
    return [(a, b - a) for a, b in itertools.pairwise(bounds) if b > a]


class Solver:
    """Advances a :class:`State` of a :class:`Model` by substeps of length ``dt``.

    Stepping is in place: ``step(state)`` overwrites ``state``. All scratch
    is allocated here, none per step.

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
        scalar = model.scalar
        t = types_for(scalar)
        self.features = StepFeatures(
            linear=model.has_linear,
            quadratic=model.has_quadratic,
            ground=model.ground is not None,
            colliders=len(model.collider_specs) > 0,
            collisions=model.collisions is not None,
            pins=model.has_pins,
            clusters=model.has_clusters,
            plasticity=model.has_plasticity,
            sleep=model.sleep is not None,
            accumulate64=bool(accumulate64) and model.scalar == wp.float32,
            polar=polar,
            polar_iterations=int(polar_iterations) if polar == "iterative" else 0,
            diagnostics=diagnostics,
        )
        self._compute = compute_scalar(scalar, self.features)
        # A collision substep predicts, then projects (kernels/project.py): its
        # shape-matching kernel is the projection variant.
        projecting = model.collisions is not None
        self.iterations = model.collisions.iterations if projecting else 1
        self.kernel = step_kernel(scalar, dataclasses.replace(self.features, project=projecting))

        # Material parameters at this step length: physical k and c become
        # the per-step alpha and velocity factor.
        h = self.dt
        stiffness = model.object_stiffness.numpy().astype(np.float64)
        alpha_raw = model.object_alpha_raw.numpy().astype(np.float64)
        alpha = np.where(np.isnan(alpha_raw), np.minimum(1.0, stiffness * h * h), alpha_raw)
        keep = np.exp(-model.object_damping.numpy().astype(np.float64) * h)
        if projecting:
            # Each of the substep's projections restores alpha_k, together
            # 1 - (1 - alpha_k)^iterations = alpha (the material does not
            # stiffen with the iterations).
            alpha = 1.0 - (1.0 - alpha) ** (1.0 / self.iterations)
        with wp.ScopedDevice(self.device):
            self.object_alpha = wp.array(alpha, dtype=scalar)
            self.object_keep = wp.array(keep, dtype=scalar)
            nv = model.vertex_count if diagnostics else 1
            no = model.group_count if diagnostics else 1
            self.vertex_goal_sum = wp.zeros(
                model.vertex_count if model.has_clusters else 1, dtype=types_for(self._compute).vec3
            )
            self.diagnostics = Diagnostics(
                centroid=wp.zeros(no, dtype=t.vec3),
                apq=wp.zeros(no, dtype=t.mat39),
                rotation=wp.zeros(no, dtype=t.mat33),
                transform=wp.zeros(no, dtype=t.mat39),
                goal=wp.zeros(nv, dtype=t.vec3),
            )
        g = model.gravity
        # Contacts slower than two substeps of free fall do not bounce: resting
        # vertices gain |g| h per substep and would otherwise chatter.
        self.bounce_speed = 2.0 * math.sqrt(g[0] ** 2 + g[1] ** 2 + g[2] ** 2) * h
        ground = model.ground
        self._ground = (ground.height, ground.restitution, ground.friction) if ground else (0.0, 0.0, 0.0)

        if self.device.is_cpu:
            n = threads if threads is not None else (os.cpu_count() or 1)
            self.shards = _split_shards(model, max(1, min(n, model.object_count)))
        else:
            self.shards = [(0, model.object_count)]
        self._pool = ThreadPoolExecutor(len(self.shards) - 1) if len(self.shards) > 1 else None
        self._launches: dict[tuple, _Recorded] = {}
        # Wall time [s] of the substep stages, with object-object contacts (CPU launches are synchronous).
        self.phase_seconds = {"step": 0.0, "contacts": 0.0}
        self._graphs: dict[tuple, list] = {}
        self._setup_contacts()
        with wp.ScopedDevice(self.device):
            # Objects marked this substep by a moving neighbour (kernels/sleep.py).
            self._woken = wp.zeros(model.object_count if model.sleep else 1, dtype=wp.int32)
        if model.sleep is not None:
            self._measure = measure_kernel(scalar, self._compute, projecting)
            self._update = update_kernel(scalar)
        # Compile (or load from the kernel cache) now, before any thread launches.
        for kernel in self.substep_kernels:
            wp.load_module(kernel.module, device=self.device)

    def _setup_contacts(self) -> None:
        """Object-object contact buffers, the broad-phase BVH and kernels (collisions only)."""
        m = self.model
        st = types_for(m.scalar)
        ct = types_for(self._compute)
        with wp.ScopedDevice(self.device):
            if m.collisions is None:
                self._contacts = None
                self._x_old = wp.zeros(1, dtype=st.vec3)
                self._v_extra = wp.zeros(1, dtype=ct.vec3)
                self._static_held = wp.zeros(1, dtype=ct.vec2)
                self._frame_out = [
                    wp.zeros(1, dtype=wp.vec3f), wp.zeros(1, dtype=wp.vec3f),
                    wp.zeros(1, dtype=st.vec3), wp.zeros(1, dtype=st.mat33),
                ]  # fmt: skip
                return
            starts = m.host_object_vertex_start
            x0 = m.initial_positions
            lo = np.minimum.reduceat(x0, starts[:-1], axis=0)
            hi = np.maximum.reduceat(x0, starts[:-1], axis=0)
            lower = wp.array(lo, dtype=wp.vec3f)
            upper = wp.array(hi, dtype=wp.vec3f)
            self._frame_out = [
                lower,
                upper,
                wp.zeros(m.object_count, dtype=st.vec3),
                wp.zeros(m.object_count, dtype=st.mat33),
            ]
            self._bvh = wp.Bvh(lower, upper)
            k = len(self.shards)
            self._contact_dx = wp.zeros((k, m.vertex_count), dtype=ct.vec3)
            self._contact_dv = wp.zeros((k, m.vertex_count), dtype=ct.vec3)
            self._contact_n = wp.zeros((k, m.vertex_count), dtype=self._compute)
            self._object_dv = wp.zeros((k, m.object_count), dtype=ct.vec3)
            self._object_n = wp.zeros((k, m.object_count), dtype=self._compute)
            self._object_velocity = wp.zeros(m.object_count, dtype=ct.vec3)
            self._object_omega = wp.zeros(m.object_count, dtype=ct.vec3)
            self._object_com = wp.zeros(m.object_count, dtype=ct.vec3)
            self._object_inertia_inv = wp.zeros(m.object_count, dtype=ct.mat33)
            self._object_dw = wp.zeros((k, m.object_count), dtype=ct.vec3)
            self._impulses = make_impulses(self._compute, m.vertex_count, m.object_count)
            # The objects' inverse masses for the rigid-body contact impulses: an
            # object with pinned vertices is anchored (0), its pins hold it.
            pinned = np.zeros(m.object_count, dtype=bool)
            if m.has_pins:
                pinned = np.add.reduceat(m.vertex_pinned.numpy().astype(np.int64), starts[:-1]) > 0
            mass = m.object_mass.numpy().astype(np.float64)
            self._object_inv_mass = wp.array(np.where(pinned, 0.0, 1.0 / mass), dtype=self._compute)
            self._x_old = wp.zeros(m.vertex_count, dtype=st.vec3)
            self._v_extra = wp.zeros(m.vertex_count, dtype=ct.vec3)
            # What each vertex's static contacts held in the substep so far (kernels/contact.py).
            self._static_held = wp.zeros(m.vertex_count, dtype=ct.vec2)
            self._contacts = m.collisions
        ground, colliders = m.ground is not None, len(m.collider_specs) > 0
        sleep = m.sleep is not None
        self._final_velocity = velocity_kernel(m.scalar, self._compute, len(self.shards), sleep)
        self._motion = object_motion_kernel(m.scalar, self._compute, len(self.shards))
        self._count = collide_kernel(m.scalar, self._compute, m.has_pins, True, len(self.shards), sleep)
        self._collide = collide_kernel(m.scalar, self._compute, m.has_pins, False, len(self.shards), sleep)
        self._apply = apply_kernel(m.scalar, self._compute, len(self.shards), ground, colliders)
        self._carry = carry_impulses_kernel(self._compute)

    @property
    def substep_kernels(self) -> list:
        """Every kernel a substep launches (the step kernel first)."""
        sleep = [self._measure, self._update] if self.model.sleep is not None else []
        if self._contacts is None:
            return [self.kernel, *sleep]
        stages = [self._final_velocity, self._count, self._collide, self._apply, self._motion, self._carry]
        return [self.kernel, *stages, *sleep]

    @staticmethod
    def _state_key(state: State) -> tuple:
        return (id(state.x), id(state.v), id(state.group_rotation), id(state.group_plastic))

    def _recorded(self, state: State) -> _Recorded:
        """The recorded launches of a substep bound to ``state`` (cached per state).

        The step launches are, for a collision substep, the first projection's
        (with the prediction); the other stages are :meth:`_contact_launches`';
        the sleep stages :meth:`_sleep_launches`' (empty without sleep).
        """
        key = self._state_key(state)
        entry = self._launches.get(key)
        if entry is None:
            projecting = self._contacts is not None
            steps = self._step_launches(state, predicting=1 if projecting else 0)
            contact = self._contact_launches(state) if projecting else None
            if self.model.sleep is not None:
                # A sleeping object keeps the bounds and frame of its last substep in
                # this solver's buffers: a state new to the solver starts awake.
                state.asleep.zero_()
                state.still_time.zero_()
            sleep = self._sleep_launches(state)
            # Without contacts a shard's objects meet no other's, so its sleep
            # stages follow its step within the shard.
            per_shard = [[step, *(stage[k] for stage in sleep)] for k, step in enumerate(steps)]
            self._launches[key] = entry = _Recorded(steps, state, contact, sleep, per_shard)
        return entry

    def _shard_launches(self, state: State) -> list:
        """Each shard's launches of a substep without contacts (step, then sleep) for ``state`` (cached)."""
        return self._recorded(state).per_shard

    def _sleep_launches(self, state: State) -> list:
        """[measure, update] launches of every shard (``kernels/sleep.py``), or [] without sleep."""
        sleep = self.model.sleep
        if sleep is None:
            return []
        m, s = self.model, self._compute
        c = self._contacts
        reach = REACH * c.thickness if c is not None else 0.0
        bvh = self._bvh.id if c is not None else 0
        lower, upper = self._frame_out[:2]
        measure = [
            self._record(self._measure, count, [
                m.object_vertex_start, first, s(self.dt), s(sleep.distance), s(reach),
                bvh, lower, upper, state.x, state.v, state.asleep, state.still_time, state.still_from,
                self._woken,
            ])
            for first, count in self.shards
        ]  # fmt: skip
        update = [
            self._record(self._update, count, [
                m.object_vertex_start, first, wp.float32(sleep.time), state.x, state.v, state.asleep,
                state.still_time, state.still_from, self._woken,
            ])
            for first, count in self.shards
        ]  # fmt: skip
        return [measure, update]

    def _step_launches(self, state: State, predicting: int) -> list:
        """Recorded step-kernel launches of every shard (``predicting``: with the collision prediction)."""
        m, d, s = self.model, self.diagnostics, self._compute
        # A collision substep's plastic flow adds up to h over its projections.
        plastic_h = self.dt / self.iterations
        out = []
        for start, count in self.shards:
            inputs = [
                m.object_vertex_start, m.object_group_start, m.object_model, m.object_beta,
                m.object_plastic, m.group_member_start, m.group_members, m.group_rest_center,
                m.group_aqq_inv, m.group_aqq_inv_sqrt, m.group_aqq_inv_quad, m.group_quad_inv_size,
                m.group_quad_mean,
                m.vertex_rest, m.vertex_mass, m.vertex_pinned, m.vertex_inv_group_count,
                types_for(s).vec3(*m.gravity), s(self._ground[0]), s(self._ground[1]), s(self._ground[2]),
                m.colliders,
                start, s(self.dt), self.object_alpha, self.object_keep, s(self.bounce_speed), s(plastic_h),
                predicting,
                state.x, state.v, state.group_rotation, state.group_plastic, state.origin, state.asleep,
                self.vertex_goal_sum, self._x_old, self._v_extra, self._static_held, *self._frame_out,
                d.centroid, d.apq, d.rotation, d.transform, d.goal,
            ]  # fmt: skip
            out.append(self._record(self.kernel, count, inputs))
        return out

    def _contact_launches(self, state: State) -> dict:
        """Recorded launches of every shard, bound to ``state``, of a collision substep's other stages.

        Returns a dict: ``project`` (the step kernel of the projections after
        the first) and ``final`` (the velocity of the objects the contacts
        moved), each a list over the shards, and ``iterations``: per
        projection, (count pass, [(object motions, narrow phase, apply)] per
        relaxation iteration), each a list over the shards.
        """
        m, s, c = self.model, self._compute, self._contacts
        lower, upper, center, frame = self._frame_out
        gh, ge, gf = (s(value) for value in self._ground)
        launch = self._record
        # Per projection: the step kernel (the prediction in the first, recorded by
        # _shard_launches), then the contacts; last, the velocity of what they moved.
        out = {"project": self._step_launches(state, predicting=0), "final": [], "iterations": []}
        for start, count in self.shards:
            inputs = [m.object_vertex_start, start, s(self.dt), self._object_n, state.x, state.v,
                      self._x_old, self._v_extra, state.asleep]  # fmt: skip
            out["final"].append(launch(self._final_velocity, count, inputs))
        out["carry"] = [
            launch(self._carry, count, [m.object_vertex_start, first, self._impulses])
            for first, count in self.shards
        ]
        for projection in range(self.iterations):
            # The first projection's relaxation restarts from the last substep's
            # impulses (a pass that only applies them), then relaxes.
            relaxations = CONTACT_ITERATIONS
            if projection == 0 and self.iterations > 1:
                relaxations = FIRST_PROJECTION_ITERATIONS
            passes = ([True] if projection == 0 else []) + [False] * relaxations
            count_pass, relaxation = [], []
            for p, restart in enumerate(passes):
                motion, collide, apply = [], [], []
                # Bounces only in the first relaxation of the first projection (the
                # approach they reflect is the prediction's).
                bounce = int(projection == 0 and p == 1)
                for k, (first, count) in enumerate(self.shards):
                    inputs = [
                        m.object_vertex_start, m.object_grid, m.grid_origin, m.grid_cell, m.grid_dims,
                        m.grid_offset, m.grid_distance, m.grid_face, self._object_inv_mass, m.vertex_mass,
                        m.vertex_pinned, m.vertex_rest,
                        s(c.thickness), s(c.restitution), s(c.friction), s(c.max_push_speed),
                        first, s(self.dt), s(self.bounce_speed), bounce, self._bvh.id,
                        state.x, state.v, state.origin, lower, upper, center, frame, self._object_velocity,
                        self._object_omega, self._object_com, self._object_inertia_inv,
                        k, self._contact_dx, self._contact_dv, self._contact_n, self._object_dv,
                        self._object_dw, self._object_n, int(restart), self._impulses, state.asleep,
                    ]  # fmt: skip
                    if p == 0:
                        count_pass.append(launch(self._count, count, inputs))
                    # The objects' motions afresh each pass (the last one's exchange moved
                    # them); their inertia once per projection.
                    per_object = [
                        m.object_vertex_start, m.vertex_mass, self._object_inv_mass, first, self._object_n,
                        int(p == 0),
                        state.x, state.v,
                        self._object_velocity, self._object_omega, self._object_com, self._object_inertia_inv,
                    ]  # fmt: skip
                    motion.append(launch(self._motion, count, per_object))
                    collide.append(launch(self._collide, count, inputs))
                    inputs = [
                        gh, ge, gf, m.colliders,
                        first, s(self.dt), int(p == len(passes) - 1),
                        m.object_vertex_start,
                        self._contact_dx, self._contact_dv, self._contact_n, self._object_dv, self._object_dw,
                        self._object_n, self._object_com,
                        state.x, state.v, state.origin, self._static_held,
                    ]  # fmt: skip
                    apply.append(launch(self._apply, count, inputs))
                relaxation.append((motion, collide, apply))
            out["iterations"].append((count_pass, relaxation))
        return out

    def _record(self, kernel, dim: int, inputs: list):
        return wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, record_cmd=True)

    def _substep_with_contacts(self, state: State) -> None:
        recorded = self._recorded(state)
        steps, stages, sleep = recorded.steps, recorded.contact, recorded.sleep
        run = self._run_shards
        go = self._go
        contacts = 0.0
        t0 = time.perf_counter()
        run(go, stages["carry"])
        for k, (count_pass, relaxation) in enumerate(stages["iterations"]):
            run(go, steps if k == 0 else stages["project"])
            t1 = time.perf_counter()
            self._bvh.refit()
            self._object_n.zero_()
            run(go, count_pass)
            for motion, collide, apply in relaxation:
                run(go, motion)
                run(go, collide)
                run(go, apply)
            contacts += time.perf_counter() - t1
        run(go, stages["final"])
        for stage in sleep:
            run(go, stage)
        self.phase_seconds["step"] += (time.perf_counter() - t0) - contacts
        self.phase_seconds["contacts"] += contacts

    @staticmethod
    def _go(launch) -> None:
        launch.launch()

    @staticmethod
    def _go_all(launches) -> None:
        for launch in launches:
            launch.launch()

    def _run_shards(self, fn, items) -> None:
        if self._pool is None:
            fn(items[0])
            return
        futures = [self._pool.submit(fn, it) for it in items[1:]]
        fn(items[0])
        for fut in futures:
            fut.result()

    def step(self, state: State) -> None:
        """Advances ``state`` by one substep of length ``dt``, in place."""
        if self._contacts is not None:
            self._substep_with_contacts(state)
            return
        self._run_shards(self._go_all, self._shard_launches(state))

    def advance(self, state: State, substeps: int) -> None:
        """Advances ``state`` by ``substeps`` substeps, in place.

        The substeps of each shard are captured into a graph the first time a
        (state, substeps) pair is seen, then replayed.
        """
        if substeps < 1:
            return
        if self._contacts is not None:
            # The broad phase's BVH is refitted on the host between launches,
            # so contact substeps are launched one by one, not captured.
            for _ in range(substeps):
                self._substep_with_contacts(state)
            return
        key = (*self._state_key(state), substeps)
        graphs = self._graphs.get(key)
        if graphs is None:
            graphs = []
            for launches in self._shard_launches(state):
                with wp.ScopedCapture(device=self.device) as capture:
                    for _ in range(substeps):
                        self._go_all(launches)
                graphs.append(capture.graph)
            self._graphs[key] = graphs
        self._run_shards(wp.capture_launch, graphs)

    def close(self) -> None:
        """Stops the solver's worker threads."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

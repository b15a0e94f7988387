"""Shared fixtures: a quiet Warp on the CPU, and scenes built twice.

A test describes its objects once, as :class:`reference.ObjectSpec` records;
:func:`make_scene` builds the same scene as a ``shapematch_warp`` model and
as the NumPy reference model, and :class:`Scene` moves states between them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest
import reference as ref
import warp as wp

from shapematch_warp import Ground, Model, ModelBuilder, Solver, State

wp.config.log_level = wp.LOG_WARNING
wp.init()

DEVICE = "cpu"

# Numpy dtype of each model precision.
NP_DTYPE = {"float32": np.float32, "float64": np.float64}


@dataclass
class Scene:
    """One scene as a library model and a reference model.

    Attributes:
        specs: the objects.
        builder: the ``ModelBuilder`` the model was finalised from.
        model: the library model.
        ref: the NumPy reference model.
        precision: ``"float32"`` or ``"float64"``.
    """

    specs: list[ref.ObjectSpec]
    builder: ModelBuilder
    model: Model
    ref: ref.RefModel
    precision: str
    solvers: list[Solver] = field(default_factory=list)

    @property
    def dtype(self):
        """Numpy dtype of the model's precision."""
        return NP_DTYPE[self.precision]

    def solver(self, dt: float, **kwargs) -> Solver:
        """A solver of this scene (closed at the end of the test by the fixture)."""
        solver = Solver(self.model, dt, **kwargs)
        self.solvers.append(solver)
        return solver

    def representable(self, a: np.ndarray) -> np.ndarray:
        """``a`` rounded to the model's precision, back in float64 (what the device holds)."""
        return np.asarray(a, dtype=np.float64).astype(self.dtype).astype(np.float64)

    def set_state(self, state: State, x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Writes x, v into ``state`` and returns them as the device holds them (float64)."""
        x, v = self.representable(x), self.representable(v)
        state.set_positions(x)
        state.v.assign(v.astype(self.dtype))
        return state.positions(), v

    @staticmethod
    def get_state(state: State) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities of ``state`` as float64 [V, 3]."""
        return state.positions(), state.v.numpy().astype(np.float64)

    @staticmethod
    def rotations(state: State) -> wp.array:
        """The state's per-match rotations (quaternions x, y, z, w; one per object without clusters).

        Named ``group_rotation`` since match groups (clusters), ``object_rotation`` before.
        """
        return state.group_rotation if hasattr(state, "group_rotation") else state.object_rotation

    def quad_inv_size(self) -> np.ndarray:
        """1/L [1/m] of each object's quadratic coordinates (``group_`` or ``object_quad_inv_size``)."""
        m = self.model
        a = m.group_quad_inv_size if hasattr(m, "group_quad_inv_size") else m.object_quad_inv_size
        return a.numpy().astype(np.float64)

    @staticmethod
    def poison(solver: Solver) -> None:
        """Fills every diagnostics output with +inf, so that an unwritten entry fails."""
        d = solver.diagnostics
        for arr in (d.centroid, d.apq, d.rotation, d.transform, d.goal):
            arr.fill_(float("inf"))

    @staticmethod
    def diagnostics(solver: Solver) -> dict[str, np.ndarray]:
        """The solver's diagnostics as float64 arrays (apq, transform [O, 3, 9])."""
        d = solver.diagnostics
        return {
            "centroid": d.centroid.numpy().astype(np.float64),
            "apq": d.apq.numpy().astype(np.float64).reshape(-1, 3, 9),
            "rotation": d.rotation.numpy().astype(np.float64).reshape(-1, 3, 3),
            "transform": d.transform.numpy().astype(np.float64).reshape(-1, 3, 9),
            "goal": d.goal.numpy().astype(np.float64),
        }

    def step_diagnostics(self, solver: Solver, state: State) -> dict[str, np.ndarray]:
        """Poisons the diagnostics, steps ``state`` once and returns them."""
        self.poison(solver)
        solver.step(state)
        return self.diagnostics(solver)


def build_scene(
    specs: list[ref.ObjectSpec],
    *,
    gravity=(0.0, 0.0, -9.81),
    ground: Ground | None = None,
    precision: str = "float32",
) -> Scene:
    """Builds ``specs`` as a library model on the CPU and as the reference model."""
    builder = ModelBuilder(gravity=gravity)
    if ground is not None:
        builder.set_ground(ground.height, ground.restitution, ground.friction)
    for s in specs:
        builder.add_object(s.vertices, s.faces, s.material, **s.builder_kwargs())
    model = builder.finalize(device=DEVICE, precision=precision)
    g = None if ground is None else (ground.height, ground.restitution, ground.friction)
    return Scene(specs, builder, model, ref.ref_model(specs, gravity, g), precision)


def _scene_factory():
    scenes: list[Scene] = []

    def make(specs, **kwargs) -> Scene:
        scene = build_scene(specs, **kwargs)
        scenes.append(scene)
        return scene

    yield make
    for scene in scenes:
        for solver in scene.solvers:
            solver.close()


@pytest.fixture
def make_scene() -> Iterator[Callable[..., Scene]]:
    """Factory of :class:`Scene` (see :func:`build_scene`); closes the scenes' solvers afterwards."""
    yield from _scene_factory()


@pytest.fixture(scope="module")
def make_module_scene() -> Iterator[Callable[..., Scene]]:
    """:func:`make_scene` for module-scoped fixtures."""
    yield from _scene_factory()

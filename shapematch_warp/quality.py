"""Quality presets: solver settings for preview, production and reference runs.

``shapematch run --quality NAME`` (or ``run_scene(..., quality=NAME)``)
replaces a scene's ``[simulation]`` substeps, precision and polar settings
with a preset's, and sets the solver's ``accumulate64``; an explicit
precision (``--precision``) still wins. The numbers come from
``shapematch tradeoff`` (docs/tradeoff.md); see the comment above
:data:`QUALITY_PRESETS`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

__all__ = ["QUALITY_PRESETS", "apply_quality", "preset_substeps"]

# Substep counts below are per frame at this frame rate; other rates get the
# same substep length h (accuracy and the alpha = k h² limit depend on h, not
# on the frame rate).
PRESET_FPS = 60.0

# From `shapematch tradeoff` (docs/tradeoff.md): the substep count is the knob
# that matters (first order: the error at the first contact halves with every
# doubling); preview's 4 substeps are the fewest that do not saturate
# alpha = min(1, k h²) up to k = 5.8e4 1/s²; 2 warm-started iterations of the
# iterative rotation give the float64 SVD's error to three digits at about half
# its cost on small objects; reference takes float64 and the exact SVD.
QUALITY_PRESETS: dict[str, dict[str, Any]] = {
    "preview": {
        "substeps": 4,
        "precision": "float32",
        "polar": "iterative",
        "polar_iterations": 2,
        "accumulate64": True,
    },
    "production": {
        "substeps": 8,
        "precision": "float32",
        "polar": "iterative",
        "polar_iterations": 2,
        "accumulate64": True,
    },
    "reference": {
        "substeps": 64,
        "precision": "float64",
        "polar": "svd64",
        "polar_iterations": 4,
        "accumulate64": True,
    },
}
"""name -> settings: ``substeps`` (per frame at 60 fps), ``precision``, ``polar``,
``polar_iterations`` (used by ``"iterative"``) and ``accumulate64`` (Solver)."""


def preset_substeps(preset: dict[str, Any], fps: float) -> int:
    """Substeps per frame at ``fps`` [1/s] that give the preset's substep length.

    Args:
        preset: one of :data:`QUALITY_PRESETS`.
        fps: the scene's frame rate [1/s].

    Returns:
        ``ceil(substeps * 60 / fps)`` (at least 1), so that h <= 1 / (60 substeps) s.
    """
    # The tiny slack keeps 60 fps exact against float rounding of the ratio.
    return max(1, math.ceil(preset["substeps"] * PRESET_FPS / fps - 1e-9))


def apply_quality(scene, name: str):
    """A copy of ``scene`` with the preset's simulation settings, and the Solver keywords it needs.

    Args:
        scene: a :class:`~shapematch_warp.scene.Scene`.
        name: a key of :data:`QUALITY_PRESETS`.

    Returns:
        ``(scene, solver_kwargs)``: the scene with substeps, precision, polar
        and polar_iterations replaced, and ``{"accumulate64": ...}`` for
        :meth:`Scene.make_solver`.

    Raises:
        ValueError: an unknown preset name.
    """
    if name not in QUALITY_PRESETS:
        raise ValueError(f"quality must be one of {', '.join(QUALITY_PRESETS)}, got {name!r}")
    preset = QUALITY_PRESETS[name]
    sim = dataclasses.replace(
        scene.simulation,
        substeps=preset_substeps(preset, scene.simulation.fps),
        precision=preset["precision"],
        polar=preset["polar"],
        polar_iterations=preset["polar_iterations"],
    )
    return dataclasses.replace(scene, simulation=sim), {"accumulate64": preset["accumulate64"]}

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

# Measured by `shapematch tradeoff` (docs/tradeoff.md) on scenes/three_shapes.toml
# (3 quadratic objects, 2012 vertices) and 96 objects of scenes/many_bouncing.toml
# (4848 vertices), 90 frames at 60 fps, one CPU thread, against a float64 reference
# at 4096 substeps per frame. Errors: RMS vertex distance over all frames / RMS rest
# radius, for three_shapes as is (friction 0 in brackets), and at the first ground
# contact; cost: wall time per simulated second.
# - The substep count is the knob that matters: the error halves with each doubling
#   (first order; at the first contact 0.085 L / substeps on three_shapes, 0.19 L /
#   substeps on many_bouncing). At 8 substeps the arithmetic knobs change it by
#   under 1% (svd and svd64 agree to 4 digits), except pure float32 (accumulate64
#   False: 0.021 against 0.017, and 1.3x to 2.2x slower on quadratic objects, whose
#   float32 products go denormal) and the iterative polar decomposition (its lag
#   brakes every spin: 0.16 at 4 iterations, 0.53 at 1).
# - 1 and 2 substeps saturate alpha = min(1, k h²) for these stiffnesses (k = 2e4
#   and 3e4 1/s²; k h² = 5.6 and 1.4): a softer material, not only a coarser one.
# - preview, 4 substeps: the coarsest without saturation up to k = 5.8e4 1/s²;
#   three_shapes RMS 0.037 (0.023), 0.021 at contact, 0.0125 s per simulated second.
# - production, 8 substeps: RMS 0.017 (0.011), 0.011 at contact, 0.025 s/s (16
#   substeps: 0.011 (0.005) for twice the cost). float32 storage: float64 was 14-29%
#   faster on these cache-sized scenes but 7-19% slower on 1000 x 642 vertices, where
#   memory traffic rules, and float32 is what a GPU runs fast.
# - reference, 64 substeps in float64: RMS 0.0034 (0.0013), 0.0013 at contact,
#   0.16 s/s. Ground friction keeps the RMS of scenes with sliding contact scattered
#   around ~0.01 L however fine the step (the contact response does not converge in
#   h; 0.011 at 16 and 32 substeps, 0.0034 at 64), which no setting here removes.
# - polar: after the iterative rotation took Newton steps, it was measured again on
#   three_shapes (90 frames, against a 1024-substep float64 reference): at 8
#   substeps RMS 0.0149 for svd64 and for 2 and 4 iterations (0.0150 for 1), at 4
#   substeps 0.0355 for both svd64 and 2 iterations, the same error at the first
#   contact; and it is about 2x faster than the float64 SVD on small objects
#   (10 000 x 42 vertices: 116 against 57 M vertex-steps/s, BENCHMARKS.md). So preview
#   and production use 2 warm-started iterations; reference keeps the exact SVD.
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

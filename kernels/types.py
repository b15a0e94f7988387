"""Warp vector and matrix types of one scalar precision.

Every kernel factory takes a scalar type (``wp.float32`` or ``wp.float64``) and
builds its kernels from the :class:`Types` of that precision, so that a whole
run is in one precision without duplicated kernel source.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import warp as wp

# Object models, as stored in ``Model.object_model``.
MODEL_RIGID = 0
MODEL_LINEAR = 1
MODEL_QUADRATIC = 2

MODEL_NAMES = {"rigid": MODEL_RIGID, "linear": MODEL_LINEAR, "quadratic": MODEL_QUADRATIC}

# Goal fits of the linear and quadratic models, as stored in ``Model.object_fit``:
# the volume-preserving map nearest the least-squares one (conservative), or
# Müller et al. 2005's equations as printed (A / cbrt(det A), uncentred quadratic terms).
FIT_CONSERVATIVE = 0
FIT_MUELLER2005 = 1

FIT_NAMES = {"conservative": FIT_CONSERVATIVE, "mueller2005": FIT_MUELLER2005}

# How pinned vertices weigh in the fits, per object: as kinematic points that the
# fit follows (clamp), or with their own mass (point: a pinned region is a hinge).
PIN_CLAMP = 0
PIN_POINT = 1

PIN_NAMES = {"clamp": PIN_CLAMP, "point": PIN_POINT}


@dataclass(frozen=True)
class Types:
    """Warp types of one precision.

    Attributes:
        scalar: ``wp.float32`` or ``wp.float64``.
        vec2: 2-vector.
        vec3: 3-vector.
        vec9: 9-vector, the quadratic rest coordinates q~ = [x, y, z, x², y², z², xy, yz, zx].
        mat33: 3x3 matrix.
        mat39: 3x9 matrix, the quadratic deformation map.
        mat99: 9x9 matrix, the quadratic rest moment inverse.
        quat: unit quaternion (x, y, z, w).
    """

    scalar: type
    vec2: type
    vec3: type
    vec9: type
    mat33: type
    mat39: type
    mat99: type
    quat: type


def compute_scalar(storage, accumulate64: bool):
    """Scalar type of a kernel's arithmetic: float64 where float32 storage is computed in float64."""
    return wp.float64 if accumulate64 else storage


# The flags Warp passes to clang's cc1 for a CPU module that may reassociate
# floating-point arithmetic: sums in any order (vectorised reductions), zeros of
# either sign. NaN and inf still propagate (no finite-math assumption).
REASSOCIATE_FLAGS = "-mreassociate -fno-signed-zeros"


def cpu_module_options(reassociate: bool) -> dict | None:
    """Warp ``module_options`` of a kernel: -O3 with :data:`REASSOCIATE_FLAGS` on the CPU, or None.

    The flags extend ``wp.config.cpu_compiler_flags`` (the host CPU's features
    and Warp's inlining thresholds); CUDA modules ignore them.
    """
    if not reassociate:
        return None
    base = wp.config.cpu_compiler_flags if wp.config.cpu_compiler_flags is not None else "-march=native"
    return {"optimization_level": 3, "cpu_compiler_flags": f"{base} {REASSOCIATE_FLAGS}".strip()}


def restricted(features, *names: str):
    """``features`` (a frozen dataclass) with every field but ``names`` at its default.

    A kernel factory that reads only ``names`` caches on this, so that scenes
    differing in other features share one compiled variant.
    """
    return type(features)(**{name: getattr(features, name) for name in names})


@functools.cache
def types_for(scalar) -> Types:
    """Returns the :class:`Types` of the precision ``scalar`` (``wp.float32`` or ``wp.float64``)."""
    if scalar not in (wp.float32, wp.float64):
        raise ValueError(f"unsupported scalar type {scalar!r}")
    f32 = scalar == wp.float32
    return Types(
        scalar=scalar,
        vec2=wp.vec2f if f32 else wp.vec2d,
        vec3=wp.vec3f if f32 else wp.vec3d,
        vec9=wp.types.vector(9, scalar),
        mat33=wp.mat33f if f32 else wp.mat33d,
        mat39=wp.types.matrix((3, 9), scalar),
        mat99=wp.types.matrix((9, 9), scalar),
        quat=wp.quatf if f32 else wp.quatd,
    )

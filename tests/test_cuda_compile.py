"""The CUDA path compiles on a machine without a GPU (NVRTC, ahead of time).

The default run compiles a representative set in float32 for sm_90 (Hopper):
the step kernel with no feature, with each feature alone and with all of them,
its projection variant, and every other kernel of a substep with its features
on. ``-m aot`` compiles the full matrix in both precisions for sm_75 (Turing)
and sm_90: the step kernel with every pair of features for each polar method
(all 2^9 x 3 combinations would take about 90 minutes here) and every other
kernel with its features off and on. The cubins go to a folder under Warp's
kernel cache, so a second run only checks that they are there. The variants
are compiled in one worker process per CPU core.
"""

import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import pytest
import warp as wp

from shapematch_warp.kernels import collide, project, sleep
from shapematch_warp.kernels.shape_match import (
    FEATURE_FLAGS,
    StepFeatures,
    all_step_features,
    pairwise_step_features,
    step_kernel,
)
from shapematch_warp.kernels.stream import stream_kernel

ARCHS = [75, 90]
DEFAULT_ARCHS = [90]
PRECISIONS = {"float32": wp.float32, "float64": wp.float64}


def representative_step_features() -> list[StepFeatures]:
    """The step kernel with no feature, each feature alone, and all features (``svd64``)."""
    out = [StepFeatures(**dict.fromkeys(FEATURE_FLAGS, False))]
    out += [StepFeatures(**{name: name == flag for name in FEATURE_FLAGS}) for flag in FEATURE_FLAGS]
    out.append(StepFeatures(**dict.fromkeys(FEATURE_FLAGS, True)))
    return out


def _contact_features(on: bool) -> collide.ContactFeatures:
    return collide.ContactFeatures(shards=2, pins=on, sleep=on, ground=on, colliders=on, accumulate64=True)


def _kernel(kind: str, scalar, index: int, matrix: str):
    """One job's kernel: a step variant of ``matrix`` by index, or another kernel with features on/off."""
    on = bool(index)
    if kind == "step":
        variants = pairwise_step_features() if matrix == "pairwise" else representative_step_features()
        return step_kernel(scalar, variants[index])
    if kind == "projection":
        every = StepFeatures(**dict.fromkeys(FEATURE_FLAGS, True), project=True)
        return step_kernel(scalar, every)
    if kind == "predict":
        return project.predict_kernel(scalar, StepFeatures(ground=on, colliders=on, pins=on, sleep=on))
    if kind == "velocity":
        return project.velocity_kernel(scalar, _contact_features(on))
    if kind == "count":
        return collide.narrow_phase_kernel(scalar, _contact_features(on), True)
    if kind == "solve":
        return collide.narrow_phase_kernel(scalar, _contact_features(on), False)
    if kind == "apply":
        return collide.apply_kernel(scalar, _contact_features(on))
    if kind == "motion":
        return collide.object_motion_kernel(scalar, _contact_features(on))
    if kind == "carry":
        return collide.carry_impulses_kernel(wp.float64 if on else scalar)
    if kind == "measure":
        return sleep.measure_kernel(scalar, sleep.SleepFeatures(collisions=on))
    if kind == "update":
        return sleep.update_kernel(scalar)
    if kind == "stream":
        return stream_kernel(scalar)
    raise ValueError(kind)


def _aot_dir() -> str:
    return os.path.join(wp.config.kernel_cache_dir or os.path.expanduser("~/.cache/warp"), "shapematch-aot")


def _compile_chunk(jobs, archs) -> list[str]:
    """Compiles (kind, precision, index, matrix) jobs for ``archs``; returns the artifact paths."""
    wp.config.quiet = True
    out = []
    for kind, precision, index, matrix in jobs:
        kernel = _kernel(kind, PRECISIONS[precision], index, matrix)
        paths = wp.compile_aot_module(kernel.module, arch=archs, module_dir=_aot_dir())
        assert len(paths) == len(archs), (kind, precision, index, paths)
        out += [str(p) for p in paths]
    return out


def _compile(jobs, archs) -> None:
    workers = max(1, min(os.cpu_count() or 1, 4))
    chunks = [jobs[k::workers] for k in range(workers)]
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        paths = [p for chunk in pool.map(_compile_chunk, chunks, [archs] * workers) for p in chunk]
    assert len(paths) == len(jobs) * len(archs)
    for p in paths:
        assert os.path.getsize(p) > 0, p


OTHER_KERNELS = ("predict", "velocity", "count", "solve", "apply", "motion", "carry", "measure", "stream")


def test_representative_kernels_compile_for_cuda():
    variants = representative_step_features()
    assert len(set(variants)) == len(variants) == 2 + len(FEATURE_FLAGS)
    for flag in FEATURE_FLAGS:
        assert sum(getattr(f, flag) for f in variants) == 2, flag  # alone, and with all the others
    jobs = [("step", "float32", i, "representative") for i in range(len(variants))]
    jobs += [(kind, "float32", 1, "") for kind in (*OTHER_KERNELS, "projection", "update")]
    _compile(jobs, DEFAULT_ARCHS)


@pytest.mark.aot
def test_every_kernel_variant_compiles_for_cuda():
    n = len(FEATURE_FLAGS)
    assert len(set(all_step_features())) == 2**n * 3
    variants = pairwise_step_features()
    assert len(set(variants)) == len(variants) == (1 + n + n * (n - 1) // 2 + 1) * 3
    for a in FEATURE_FLAGS:
        for b in FEATURE_FLAGS:
            assert any(getattr(f, a) and getattr(f, b) for f in variants), (a, b)
    jobs = [("step", p, i, "pairwise") for p in PRECISIONS for i in range(len(variants))]
    jobs += [(kind, p, on, "") for kind in OTHER_KERNELS for p in PRECISIONS for on in (0, 1)]
    jobs += [(kind, p, 0, "") for kind in ("projection", "update") for p in PRECISIONS]
    _compile(jobs, ARCHS)

"""The CUDA path compiles on a machine without a GPU (NVRTC, ahead of time).

Every kernel in both precisions, for sm_75 (Turing) and sm_90 (Hopper): the
step kernel with no feature, each feature alone, every pair of features and
all of them, for each polar method (all 2^9 x 3 combinations would take
about 90 minutes here), the projection variant of a collision substep, and
the contact, velocity, sleep and streaming kernels. The cubins go to a folder under Warp's kernel
cache, so a second run only checks that they are there. The variants are
compiled in one worker process per CPU core.
"""

import dataclasses
import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import warp as wp

from shapematch_warp.kernels.collide import apply_kernel, collide_kernel, object_motion_kernel
from shapematch_warp.kernels.project import velocity_kernel
from shapematch_warp.kernels.shape_match import (
    FEATURE_FLAGS,
    all_step_features,
    pairwise_step_features,
    step_kernel,
)
from shapematch_warp.kernels.sleep import measure_kernel, update_kernel
from shapematch_warp.kernels.stream import stream_kernel

ARCHS = [75, 90]
PRECISIONS = {"float32": wp.float32, "float64": wp.float64}


def _aot_dir() -> str:
    return os.path.join(wp.config.kernel_cache_dir or os.path.expanduser("~/.cache/warp"), "shapematch-aot")


def _compile_chunk(jobs) -> list[str]:
    """Compiles (kind, precision, features index) jobs; returns the artifact paths."""
    wp.config.quiet = True
    variants = pairwise_step_features()
    out = []
    for kind, precision, index in jobs:
        scalar = PRECISIONS[precision]
        if kind == "stream":
            kernel = stream_kernel(scalar)
        elif kind == "collide":
            kernel = collide_kernel(scalar, wp.float64, bool(index), bool(index), 2, bool(index))
        elif kind == "apply":
            kernel = apply_kernel(scalar, wp.float64, 2, bool(index), bool(index))
        elif kind == "motion":
            kernel = object_motion_kernel(scalar, wp.float64, 2)
        elif kind == "velocity":
            kernel = velocity_kernel(scalar, wp.float64, 2, bool(index))
        elif kind == "measure":
            kernel = measure_kernel(scalar, wp.float64, bool(index))
        elif kind == "update":
            kernel = update_kernel(scalar)
        elif kind == "projection":
            # A collision substep's projection, with every feature.
            kernel = step_kernel(scalar, dataclasses.replace(variants[-1], project=True))
        else:
            kernel = step_kernel(scalar, variants[index])
        paths = wp.compile_aot_module(kernel.module, arch=ARCHS, module_dir=_aot_dir())
        assert len(paths) == len(ARCHS), (kind, precision, index, paths)
        out += [str(p) for p in paths]
    return out


def test_every_kernel_variant_compiles_for_cuda():
    n = len(FEATURE_FLAGS)
    assert len(set(all_step_features())) == 2**n * 3
    variants = pairwise_step_features()
    assert len(set(variants)) == len(variants) == (1 + n + n * (n - 1) // 2 + 1) * 3
    for a in FEATURE_FLAGS:
        for b in FEATURE_FLAGS:
            assert any(getattr(f, a) and getattr(f, b) for f in variants), (a, b)
    jobs = [("step", p, i) for p in PRECISIONS for i in range(len(variants))]
    two = ("stream", "collide", "apply", "velocity", "measure")
    jobs += [(kind, p, on) for kind in two for p in PRECISIONS for on in (0, 1)]
    jobs += [(kind, p, 0) for kind in ("motion", "projection", "update") for p in PRECISIONS]
    workers = max(1, min(os.cpu_count() or 1, 4))
    chunks = [jobs[k::workers] for k in range(workers)]
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        paths = [p for chunk in pool.map(_compile_chunk, chunks) for p in chunk]
    assert len(paths) == len(jobs) * len(ARCHS)
    for p in paths:
        assert os.path.getsize(p) > 0, p

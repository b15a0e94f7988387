"""The CUDA path compiles on a machine without a GPU (NVRTC, ahead of time).

Every production variant of every kernel, in both precisions, for sm_75
(Turing) and sm_90 (Hopper). The cubins go to a folder under Warp's kernel
cache, so a second run only checks that they are there.
"""

import os

import pytest
import warp as wp

from shapematch_warp.kernels.shape_match import all_step_features, step_kernel
from shapematch_warp.kernels.stream import stream_kernel

ARCHS = [75, 90]


def _aot_dir() -> str:
    return os.path.join(wp.config.kernel_cache_dir or os.path.expanduser("~/.cache/warp"), "shapematch-aot")


def _compile(kernel):
    paths = wp.compile_aot_module(kernel.module, arch=ARCHS, module_dir=_aot_dir())
    assert len(paths) == len(ARCHS)
    for p in paths:
        assert os.path.getsize(p) > 0, p


@pytest.mark.parametrize("precision", [wp.float32, wp.float64], ids=["float32", "float64"])
def test_step_kernel_variants_compile_for_cuda(precision):
    variants = all_step_features()
    assert len(variants) == 48
    for features in variants:
        _compile(step_kernel(precision, features))


@pytest.mark.parametrize("precision", [wp.float32, wp.float64], ids=["float32", "float64"])
def test_stream_kernel_compiles_for_cuda(precision):
    _compile(stream_kernel(precision))

"""The volume-preserving fit (kernels/volume.py) against the NumPy reference.

The kernel finds A* = argmin over det A = 1 of tr((A - A0) A_qq (A - A0)ᵀ)
by a Newton iteration on one branch or two; the reference scans every
stationary point on a fine grid and keeps the nearest. Fits near a rotation
take the kernel's fixed-point path (no SVD), the others its SVD path. Cases: random rest
moments (condition numbers to ~1e3) and fits that shrink, stretch up to 4x,
invert (det A0 < 0) or crush; isotropic rest shapes scaled uniformly, where
past s ≈ 1.9 the nearest fit squashes one axis and the minimiser is not
unique (compared by the residual, not by the matrix); tiny and huge scales.
"""

import numpy as np
import pytest
import reference as ref
import warp as wp

from shapematch_warp.kernels.types import types_for
from shapematch_warp.kernels.volume import nearest_volume_preserving_func

# Residual excess over the reference's minimum, relative to tr(A_qq)
# (float64: Newton to 1e-13 in log det; float32: 1e-6, and A_qq^(-1/2)
# stored in float32). Matrices, where the minimiser is unique, relative to
# their largest entry and per unit condition number of A_qq: float32 inputs
# (A_pq and G rounded to float32) make A0 = A_pq GᵀG good to ~cond eps only
# (the fit itself is computed in float64 for both precisions).
RESIDUAL_TOL = {"float32": 1e-5, "float64": 1e-11}
MATRIX_TOL = {"float32": 64 * 1.2e-7, "float64": 1e-9}
DET_TOL = {"float32": 1e-5, "float64": 1e-10}


@pytest.fixture(scope="module")
def nearest_kernel():
    kernels = {}

    def get(precision):
        if precision not in kernels:
            scalar = wp.float32 if precision == "float32" else wp.float64
            mat33 = types_for(scalar).mat33
            nearest = nearest_volume_preserving_func(scalar)

            @wp.kernel(module="unique")
            def fit(
                apq: wp.array(dtype=mat33),
                g: wp.array(dtype=mat33),
                out: wp.array(dtype=mat33),
                out0: wp.array(dtype=mat33),
                ok: wp.array(dtype=wp.int32),
            ):
                i = wp.tid()
                a, a0, good = nearest(apq[i], g[i], wp.identity(3, dtype=scalar))
                out[i] = a
                out0[i] = a0
                ok[i] = wp.where(good, 1, 0)

            kernels[precision] = (fit, mat33)
        return kernels[precision]

    return get


def run(nearest_kernel, precision, aqq, a0):
    """Kernel results (A*, A0, ok) for rest moments aqq [n, 3, 3] and fits a0 [n, 3, 3]."""
    fit, mat33 = nearest_kernel(precision)
    g = np.zeros_like(aqq)
    for i, a in enumerate(aqq):
        lam, vec = np.linalg.eigh(a)
        if lam[0] > ref.PINV_RCOND * lam[-1]:
            g[i] = (vec / np.sqrt(lam)) @ vec.T
    apq = a0 @ aqq
    n = len(aqq)
    out, out0, ok = wp.zeros(n, dtype=mat33), wp.zeros(n, dtype=mat33), wp.zeros(n, dtype=wp.int32)
    wp.launch(fit, n, inputs=[wp.array(apq, dtype=mat33), wp.array(g, dtype=mat33), out, out0, ok])
    return out.numpy().astype(np.float64), out0.numpy().astype(np.float64), ok.numpy()


def random_cases(rng, scale=1.0, mass=1.0):
    aqq, a0 = [], []
    for i in range(240):
        x = rng.normal(size=(3, 3))
        aqq.append(mass * scale**2 * (x @ x.T + 0.02 * np.eye(3)))
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        stretch = np.diag(rng.uniform(0.2, 4.0, 3)) if i % 2 else np.eye(3) + rng.normal(0, 0.2, (3, 3))
        m = stretch @ q
        if i % 5 == 0:
            m = np.diag([-1.0, 1.0, 1.0]) @ m  # inverted
        if i % 7 == 0:
            m[:, 2] *= 1e-3  # crushed
        a0.append(m)
    return np.array(aqq), np.array(a0)


def near_rest_cases(rng):
    """Fits within ~1% of a rotation (volume change up to ~3%): the kernel's fixed-point path, no SVD."""
    aqq, a0 = [], []
    for _ in range(120):
        x = rng.normal(size=(3, 3))
        aqq.append(x @ x.T + 0.1 * np.eye(3))
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        a0.append((np.eye(3) + rng.normal(0, 0.01, (3, 3))) @ q * np.sign(np.linalg.det(q)))
    return np.array(aqq), np.array(a0)


def uniform_cases():
    aqq, a0 = [], []
    for s in np.linspace(0.3, 4.0, 38):
        for aniso in (1.0, 1.0 + 1e-4, 1.3):
            aqq.append(np.diag([1.0, aniso, 1.0 / aniso]))
            a0.append(s * np.eye(3))
    return np.array(aqq), np.array(a0)


def residual(a, a0, aqq):
    return np.trace((a - a0) @ aqq @ (a - a0).T)


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize(
    "which",
    ["random", "near-rest", "uniform", "tiny", "huge"],
    ids=["random", "near-rest", "uniform-scale", "1mm-1g", "1km-1e9kg"],
)
def test_nearest_volume_preserving_matches_reference(nearest_kernel, precision, which):
    rng = np.random.default_rng(3)
    if which == "uniform":
        aqq, a0 = uniform_cases()
    elif which == "near-rest":
        aqq, a0 = near_rest_cases(rng)
    else:
        scale, mass = {"random": (1.0, 1.0), "tiny": (1e-3, 1e-3), "huge": (1e3, 1e9)}[which]
        aqq, a0 = random_cases(rng, scale, mass)
    a, a0_kernel, ok = run(nearest_kernel, precision, aqq, a0)
    assert ok.all()
    for i in range(len(aqq)):
        expected = ref.nearest_volume_preserving(a0[i], aqq[i])
        what = f"case {i}: singular values of A0 {np.linalg.svd(a0[i], compute_uv=False)}"
        assert np.all(np.isfinite(a[i])), what
        assert abs(np.linalg.det(a[i]) - 1.0) <= DET_TOL[precision] * max(1.0, np.abs(a[i]).max() ** 3), what
        cond = np.linalg.cond(aqq[i]) if precision == "float32" else 1.0
        atol = MATRIX_TOL[precision] * cond * np.abs(a0[i]).max()
        np.testing.assert_allclose(a0_kernel[i], a0[i], atol=atol)
        excess = (residual(a[i], a0[i], aqq[i]) - residual(expected, a0[i], aqq[i])) / np.trace(aqq[i])
        assert excess <= RESIDUAL_TOL[precision], what
        # Where the reference's minimiser is unique (distinct singular values of
        # A0 F), the matrices agree too.
        lam, vec = np.linalg.eigh(aqq[i])
        sv = np.linalg.svd(a0[i] @ (vec * np.sqrt(lam)) @ vec.T, compute_uv=False)
        if np.min(np.abs(np.diff(sv))) > 1e-2 * sv[0]:
            err = np.abs(a[i] - expected).max() / np.abs(expected).max()
            tol = MATRIX_TOL[precision] * (np.linalg.cond(aqq[i]) if precision == "float32" else 1.0)
            assert err <= tol, f"{what}: A* off by {err:.3g} > {tol:.3g}"


def test_reference_is_a_local_minimum():
    """The reference's A* has det 1 and no det-1 neighbour has a smaller residual."""
    rng = np.random.default_rng(4)
    aqq, a0 = random_cases(rng)
    for i in range(0, len(aqq), 8):
        a = ref.nearest_volume_preserving(a0[i], aqq[i])
        assert abs(np.linalg.det(a) - 1.0) < 1e-10
        best = residual(a, a0[i], aqq[i])
        for _ in range(50):
            b = a + 1e-3 * rng.normal(size=(3, 3))
            b /= np.cbrt(np.linalg.det(b))
            assert residual(b, a0[i], aqq[i]) >= best - 1e-12


def test_shape_without_volume_gives_rotation(nearest_kernel):
    """A planar rest shape (the builder stores G = 0) returns R and ok = False."""
    fit, mat33 = nearest_kernel("float64")
    out, out0, ok = wp.zeros(1, dtype=mat33), wp.zeros(1, dtype=mat33), wp.zeros(1, dtype=wp.int32)
    apq = wp.array(np.eye(3)[None] * 2, dtype=mat33)
    wp.launch(fit, 1, inputs=[apq, wp.zeros(1, dtype=mat33), out, out0, ok])
    assert ok.numpy()[0] == 0
    np.testing.assert_array_equal(out.numpy()[0], np.eye(3))

"""The throughput benchmark: its NumPy baseline is the solver's substep, and its tables run."""

from __future__ import annotations

import numpy as np
import pytest

from shapematch_warp import bench
from shapematch_warp.cli import main as cli_main
from shapematch_warp.solver import Solver


def _five_substeps(model_name: str, fit: str) -> tuple[np.ndarray, np.ndarray]:
    """(solver, NumPy baseline) positions [m] after 5 substeps from the same perturbed start."""
    model = bench.build_icospheres(4, 1, model_name, precision="float64", fit=fit)
    dt = 1.0 / 480
    ref = bench.NumpyStep(model, dt, model_name, 1.0e4, 1.0, 0.5)
    x0 = model.initial_positions + 0.05 * np.random.default_rng(0).standard_normal((model.vertex_count, 3))
    ref.x = x0.reshape(ref.x.shape).astype(np.float32)
    solver = Solver(model, dt, threads=1)
    try:
        state = model.state()
        state.set_positions(x0)
        solver.advance(state, 5, model.contacts())
        x = state.positions()
    finally:
        solver.close()
    for _ in range(5):
        ref.step()
    return x, ref.x.reshape(-1, 3).astype(np.float64)


@pytest.mark.parametrize("model_name", ["rigid", "linear", "quadratic"])
def test_numpy_baseline_is_the_papers_substep(model_name):
    """The baseline computes what the solver does with fit = "mueller2005", to float32 rounding."""
    x, ref = _five_substeps(model_name, "mueller2005")
    assert np.abs(x - ref).max() < 2.0e-6


@pytest.mark.parametrize("model_name", ["linear", "quadratic"])
def test_conservative_fit_differs_from_the_baseline(model_name):
    """The default fit is another map: 5 substeps of a 5 cm perturbation differ by well above rounding."""
    x, ref = _five_substeps(model_name, "conservative")
    assert np.abs(x - ref).max() > 2.0e-5


def test_fits_table(capsys):
    """``shapematch bench --fits`` measures both fits of both deformable models."""
    argv = ["bench", "--fits", "--quick", "--only", "small", "--repeats", "1", "--substeps", "2"]
    assert cli_main(argv) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| many small")]
    assert [r.split("|")[3].strip() for r in rows] == ["linear", "quadratic"]
    for r in rows:
        conservative, paper, ratio = (float(c) for c in r.split("|")[4:7])
        assert conservative > 0 and paper > 0 and ratio > 0

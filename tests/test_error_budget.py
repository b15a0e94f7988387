"""The error budget (``shapematch run --max-error``): its picks against an independent reference.

One small quadratic ball dropped onto the ground, 24 frames: the pilot's
window covers the whole run, so the estimate is a measurement and the
achieved error can be checked against it. float32 and float64 with svd64
(kernel variants other tests compile too) and, through the command line,
the iterative rotation; the reference is 4 times finer than the pilot's own.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from shapematch_warp import error_budget as eb
from shapematch_warp import tradeoff
from shapematch_warp.cli import main as cli_main
from shapematch_warp.errors import SceneError
from shapematch_warp.run import run_scene
from shapematch_warp.scene_file import parse_scene

FRAMES = 24
ARITHMETIC = (("float32", "svd64", 4), ("float64", "svd64", 4))


def _scene_text(friction: float = 0.0, budget: float | None = None) -> str:
    extra = f"max_error = {budget!r}\n" if budget is not None else ""
    return f"""
[simulation]
frames = {FRAMES}
{extra}[ground]
friction = {friction}
[[objects]]
mesh = {{ primitive = "icosphere", subdivisions = 1, radius = 0.2 }}
position = [0, 0, 0.45]
rotation = [20, 10, 0]
velocity = [1.0, 0, 0]
model = "quadratic"
stiffness = 2.0e4
"""


def _worst_rms(scene, x, ref) -> float:
    e = tradeoff.object_errors(
        x[1:], ref[1:], tradeoff.object_sizes(scene), tradeoff.object_vertex_starts(scene)
    )
    return float(np.sqrt(np.mean(e * e, axis=0)).max())


@pytest.fixture(scope="module")
def frictionless():
    scene = parse_scene(_scene_text())
    reference = tradeoff.simulate(scene, tradeoff.Knobs(1024, "float64", "svd64"), FRAMES).x
    return scene, reference


def test_picks_meet_the_budget_against_an_independent_reference(frictionless):
    """The picked setting's error against a 1024-substep float64 run is at most E; a smaller E costs more."""
    scene, reference = frictionless
    picked = {}
    for budget in (0.05, 0.01):
        configured, report = eb.choose_settings(scene, budget, arithmetic=ARITHMETIC)
        k = report.knobs
        sim = configured.simulation
        assert (sim.substeps, sim.precision, sim.polar, sim.polar_iterations) == (
            k.substeps,
            k.precision,
            k.polar,
            k.polar_iterations,
        )
        assert sim.max_error is None and configured.objects is scene.objects
        assert report.pilot_frames == FRAMES and report.floor is None
        achieved = _worst_rms(scene, tradeoff.simulate(scene, k, FRAMES).x, reference)
        assert achieved <= budget
        assert report.estimate * eb.SAFETY <= budget
        # The window is the whole run here: the estimate is a measurement.
        assert 0.7 * achieved <= report.estimate <= 1.4 * achieved
        assert 0.8 <= report.order <= 1.2  # first order without friction
        assert report.residual < 0.1 * report.estimate  # and the fine steps converge as C n^-p says
        assert report.line().startswith(
            f"max-error {budget:g}: picked {k.substeps} substeps, {k.precision}, {k.polar} (estimated "
        )
        picked[budget] = k.substeps
    # 4 substeps are already good to about 0.017 here; 0.01 needs more.
    assert picked[0.01] > picked[0.05]


def test_friction_floor_is_refused():
    """A ball sliding with Coulomb friction: the error stops falling with the step, E below it is refused."""
    scene = parse_scene(_scene_text(friction=0.5), file="slide.toml")
    with pytest.raises(eb.ErrorBudgetError, match="stops falling with the step at about") as exc:
        eb.choose_settings(scene, 0.01, arithmetic=ARITHMETIC)
    assert str(exc.value).startswith(
        "slide.toml: simulation.max_error: 0.01 is below what this scene reaches"
    )


def test_run_scene_max_error(frictionless):
    """run_scene(max_error=...) runs the pick, of the precision asked for; quality excludes it."""
    scene, _ = frictionless
    summary = run_scene(scene, write=False, max_error=0.05, precision="float32", threads=1)
    assert summary.budget is not None and summary.budget.knobs.precision == "float32"
    assert summary.substeps == summary.budget.knobs.substeps and summary.precision == "float32"
    with pytest.raises(ValueError, match="exclude each other"):
        run_scene(scene, write=False, max_error=0.05, quality="preview")


def test_cli_picks_prints_and_runs(tmp_path, capsys):
    """``[simulation] max_error`` in the file: one line with the pick and the estimate, then the run."""
    path, out = tmp_path / "drop.toml", tmp_path / "drop.usd"
    path.write_text(_scene_text(budget=0.05))
    assert cli_main(["run", str(path), "-o", str(out), "--precision", "float32"]) == 0
    err = capsys.readouterr().err
    line = next(s for s in err.splitlines() if s.startswith("max-error"))
    assert line.startswith("max-error 0.05: picked ") and ", float32, " in line and "(estimated 0.0" in line
    assert out.exists()


def test_cli_unreachable_exits_2_with_nothing_written(tmp_path, capsys):
    """An E below the scene's reach: exit 2 and one line before the run; the flag wins over the file."""
    path, out = tmp_path / "drop.toml", tmp_path / "drop.usd"
    path.write_text(_scene_text(budget=1e-6))
    assert cli_main(["run", str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err
    assert err.startswith(
        f"shapematch: error: {path}: simulation.max_error: 1e-06 is below what this scene reaches"
    )
    path.write_text(_scene_text(budget=0.5))
    assert cli_main(["run", str(path), "-o", str(out), "--max-error", "1e-6"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"{path}: --max-error: 1e-06 is below" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drop.toml"]


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("1.5", "must be in (0, 1) (a fraction of the object's size), got 1.5"),
        ("1", "must be in (0, 1) (a fraction of the object's size), got 1"),
        ("0.0", "must be > 0, got 0.0"),
        ('"1%"', 'must be a number, got string "1%"'),
    ],
)
def test_scene_key_is_validated(value, message):
    with pytest.raises(SceneError) as exc:
        parse_scene(
            _scene_text().replace("[simulation]", f"[simulation]\nmax_error = {value}"), file="s.toml"
        )
    assert str(exc.value) == f"s.toml: simulation.max_error: {message}"


def test_cli_bad_key_and_flag(tmp_path, capsys):
    path, out = tmp_path / "s.toml", tmp_path / "s.usd"
    path.write_text(_scene_text(budget=2.0))
    assert cli_main(["run", str(path), "-o", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"shapematch: error: {path}: simulation.max_error: "
        "must be in (0, 1) (a fraction of the object's size), got 2.0"
    )
    for argv in (["--max-error", "1.5"], ["--max-error", "0.1", "--quality", "preview"]):
        with pytest.raises(SystemExit) as exc:
            cli_main(["run", str(path), "-o", str(out), *argv])
        assert exc.value.code == 2
    assert not out.exists()


def test_extrapolation_beyond_the_window():
    """Linear growth after the first contact goes on linearly; a falling error stays at its end value."""
    w, n = 20, 50
    t = np.arange(1, w + 1, dtype=float)
    e = np.stack([0.01 * t, np.where(t < 10, 0.0, 0.3 - 0.01 * t)], axis=1)
    est = eb._run_estimates(e, n, np.array([1, 10]))
    assert est[0] == pytest.approx(math.sqrt(np.mean((0.01 * np.arange(1, n + 1)) ** 2)))
    kept = np.concatenate([e[:, 1], np.full(n - w, 0.1)])
    assert est[1] == pytest.approx(math.sqrt(np.mean(kept**2)))
    assert eb._run_estimates(e, w, np.array([1, 10])) == pytest.approx(np.sqrt(np.mean(e * e, axis=0)))


@pytest.mark.parametrize("p", [0.7, 1.0, 1.6])
def test_order_from_errors_against_a_finite_reference(p):
    c, mid, fine, ref = 3.0, 8, 16, 256
    err = {n: c * (n**-p - ref**-p) for n in (mid, fine)}
    assert eb._order(err[mid], err[fine], mid, fine, ref) == pytest.approx(p, abs=1e-9)
    assert eb._order(1.0, 1.0, mid, fine, ref) == eb.ORDER_RANGE[0]

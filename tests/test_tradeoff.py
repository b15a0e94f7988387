"""The trade-off tool (a quick smoke run) and the quality presets it chose."""

from __future__ import annotations

import csv
import importlib.util
import math

import pytest

from shapematch_warp import tradeoff
from shapematch_warp.cli import main as cli_main
from shapematch_warp.quality import QUALITY_PRESETS, apply_quality, preset_substeps
from shapematch_warp.run import run_scene
from shapematch_warp.scene_file import parse_scene

SCENE = """
[simulation]
fps = 60
substeps = 3
frames = 4
precision = "float64"
polar = "iterative"
[ground]
[[objects]]
name = "ball"
mesh = { primitive = "icosphere", subdivisions = 1, radius = 0.3 }
position = [0, 0, 0.5]
model = "linear"
copies = { count = [3, 1, 1], spacing = 1.0 }
[[objects]]
name = "cube"
mesh = { primitive = "box", subdivisions = 1 }
position = [0, 2, 0.8]
model = "quadratic"
copies = { count = [2, 1, 1], spacing = 1.5 }
"""


def test_quick_run_writes_table_csv_and_plot(tmp_path, capsys):
    """``shapematch tradeoff --quick`` measures a few runs against a reference and writes the report."""
    out = tmp_path / "report"
    assert cli_main(["tradeoff", "--quick", "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "tradeoff.csv")))
    assert len(rows) == 4
    for r in rows:
        assert r["scene"] == "three_shapes"
        assert float(r["seconds_per_simulated_second"]) > 0
        # Coarser than the reference, so never exactly equal to it.
        assert 0 < float(r["rms_error"]) <= float(r["max_error"]) < 1
    # One substep per frame at k = 2e4 1/s² saturates alpha; four do not.
    assert {r["substeps"]: r["alpha_saturated"] for r in rows} == {"1": "True", "4": "False"}
    assert any(r["pareto"] == "True" for r in rows)
    text = (out / "tradeoff.md").read_text()
    assert (
        "| substeps | arithmetic |" in text
        and "reference (scene models): float64, svd64, 32 substeps" in text
    )
    has_mpl = importlib.util.find_spec("matplotlib") is not None
    assert (out / "tradeoff.png").exists() == has_mpl


def _result(cost, err):
    return tradeoff.RunResult("s", tradeoff.Knobs(1), 1, cost, 1.0, err, err, err, err, 0.0)


def test_pareto_front():
    """A run is on the front when no cheaper run is at least as accurate."""
    runs = [_result(1, 0.5), _result(2, 0.6), _result(3, 0.1), _result(4, 0.1), _result(5, 0.01)]
    runs.append(_result(0.5, math.inf))  # diverged: never on the front
    assert [(r.seconds_per_second, r.rms_error) for r in tradeoff.pareto_front(runs)] == [
        (1, 0.5),
        (3, 0.1),
        (5, 0.01),
    ]


def test_subset_scene_takes_evenly_from_each_table():
    scene = parse_scene(SCENE)
    small = tradeoff.subset_scene(scene, 2)
    assert [o.name for o in small.objects] == ["ball_0000", "cube_0000"]
    assert tradeoff.subset_scene(scene, 10) is scene


def test_with_model_overrides_every_object():
    scene = tradeoff.with_model(parse_scene(SCENE), "rigid")
    assert {o.material.model for o in scene.objects} == {"rigid"}
    paper = tradeoff.with_model(parse_scene(SCENE), None, "mueller2005")
    assert {o.material.fit for o in paper.objects} == {"mueller2005"}
    assert [o.material.model for o in paper.objects] == [o.material.model for o in parse_scene(SCENE).objects]


def test_plan_measures_the_other_fit_against_its_own_reference():
    """Every substep count once more with the fit the scene does not use; each fit its own variant."""
    plan = tradeoff._plan(parse_scene(SCENE), quick=False)
    paper = [k for k in plan if k.fit == "mueller2005"]
    assert [k.substeps for k in paper] == list(tradeoff.SUBSTEPS)
    assert {k.variant for k in paper} == {(None, "mueller2005")}
    assert not any(k.fit == "conservative" for k in plan)
    only = tradeoff._plan(parse_scene(SCENE), quick=False, families=("fit",))
    assert [k for k in only if k.fit is None] == [tradeoff.Knobs(n) for n in tradeoff.SUBSTEPS]
    assert [k for k in only if k.fit] == paper


def test_presets_are_complete_and_ordered():
    """Every preset sets every knob; finer quality never takes fewer substeps or less precision."""
    keys = {"substeps", "precision", "polar", "polar_iterations", "accumulate64"}
    assert list(QUALITY_PRESETS) == ["preview", "production", "reference"]
    for p in QUALITY_PRESETS.values():
        assert set(p) == keys
    sub = [QUALITY_PRESETS[k]["substeps"] for k in QUALITY_PRESETS]
    assert sub == sorted(sub)
    assert QUALITY_PRESETS["reference"]["precision"] == "float64"


def test_apply_quality_replaces_simulation_settings():
    scene = parse_scene(SCENE)
    for name, p in QUALITY_PRESETS.items():
        sc, kwargs = apply_quality(scene, name)
        s = sc.simulation
        assert (s.substeps, s.precision, s.polar, s.polar_iterations) == (
            p["substeps"],
            p["precision"],
            p["polar"],
            p["polar_iterations"],
        )
        assert kwargs == {"accumulate64": p["accumulate64"]}
        assert s.frames == 4 and s.fps == 60 and sc.objects is scene.objects
    assert scene.simulation.substeps == 3  # the original is untouched
    with pytest.raises(ValueError, match="quality must be one of"):
        apply_quality(scene, "draft")


def test_preset_substeps_keep_the_substep_length():
    p = {"substeps": 4}
    assert preset_substeps(p, 60.0) == 4
    assert preset_substeps(p, 30.0) == 8
    assert preset_substeps(p, 24.0) == 10
    assert preset_substeps(p, 240.0) == 1
    assert preset_substeps(p, 1000.0) == 1


def test_run_scene_quality_and_explicit_precision(monkeypatch):
    """run_scene(quality=...) runs with the preset; an explicit precision wins over it."""
    from shapematch_warp import solver as solver_module

    seen = []
    real = solver_module.Solver.__init__

    def spy(self, model, dt, **kwargs):
        seen.append((model.precision, dt, kwargs.get("polar"), kwargs.get("accumulate64")))
        real(self, model, dt, **kwargs)

    monkeypatch.setattr(solver_module.Solver, "__init__", spy)
    scene = parse_scene(SCENE)
    p = QUALITY_PRESETS["preview"]
    summary = run_scene(scene, write=False, frames=1, quality="preview", threads=1)
    assert summary.substeps == p["substeps"] and summary.precision == p["precision"]
    assert seen[-1] == (
        p["precision"],
        pytest.approx(1 / (60 * p["substeps"])),
        p["polar"],
        p["accumulate64"],
    )
    summary = run_scene(scene, write=False, frames=1, quality="preview", precision="float64", threads=1)
    assert summary.precision == "float64" and summary.substeps == p["substeps"]
    # Without a preset the scene's own settings hold.
    summary = run_scene(scene, write=False, frames=1, threads=1)
    assert summary.substeps == 3 and summary.precision == "float64" and seen[-1][2] == "iterative"


def test_cli_quality_flag(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text(SCENE)
    p = QUALITY_PRESETS["production"]
    assert cli_main(["run", str(path), "--quality", "production", "--no-write", "--frames", "1"]) == 0
    assert f"1 frames x {p['substeps']} substeps" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        cli_main(["run", str(path), "--quality", "draft", "--no-write"])
    assert exc.value.code == 2


BALL = """
[simulation]
frames = 2
[ground]
[[objects]]
mesh = { primitive = "icosphere", subdivisions = 1, radius = 0.3 }
position = [0, 0, 0.5]
model = "quadratic"
"""


def test_csv_rows_are_on_disk_as_each_run_finishes(tmp_path, monkeypatch):
    """A run interrupted after two measurements leaves the header and those two rows."""
    path, out = tmp_path / "ball.toml", tmp_path / "report"
    path.write_text(BALL)
    on_disk = []
    real = tradeoff.measure

    def measure(*args, **kwargs):
        on_disk.append(len(list(csv.reader(open(out / "tradeoff.csv")))))
        if len(on_disk) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(tradeoff, "measure", measure)
    with pytest.raises(KeyboardInterrupt):
        tradeoff.main([str(path), "--quick", "--frames", "2", "--out", str(out)])
    assert on_disk == [1, 2, 3]  # the header, then a row per finished run
    rows = list(csv.DictReader(open(out / "tradeoff.csv")))
    assert [r["substeps"] for r in rows] == ["1", "1"] and all(r["pareto"] == "" for r in rows)
    assert float(rows[0]["rms_error"]) > 0
    assert not (out / "tradeoff.md").exists()

"""Tests for ``shapematch sweep``: sweep files, their validation, and runs on a local Ray of 2 CPUs."""

from __future__ import annotations

import csv
import importlib.util
import logging
import math
from pathlib import Path

import numpy as np
import pytest

from shapematch_warp import sweep as sweep_module
from shapematch_warp.cli import main as cli_main
from shapematch_warp.errors import SweepError
from shapematch_warp.run import run_scene
from shapematch_warp.scene_file import parse_scene, scene_from_data
from shapematch_warp.sweep import REST_SPEED as REST
from shapematch_warp.sweep import Outcome, run_sweep
from shapematch_warp.sweep_file import load_sweep

SCENE = """
[simulation]
substeps = 2
frames = 4
[ground]
[[objects]]
name = "ball"
mesh = { primitive = "icosphere", subdivisions = 1, radius = 0.3 }
position = [0.0, 0.0, 0.5]
"""

GRID = """
scene = "tiny.toml"
[vary]
"objects.ball.stiffness" = [1.0e3, 1.0e4]
"objects.ball.damping" = [0.0, 1.0]
"""


def write(tmp_path: Path, sweep_text: str, name: str = "sweep.toml") -> Path:
    (tmp_path / "tiny.toml").write_text(SCENE)
    path = tmp_path / name
    path.write_text(sweep_text)
    return path


def rows(out: Path) -> list[dict]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray", reason="ray is not installed: pip install 'shapematch-warp[sweep]'")
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    yield ray
    ray.shutdown()


# ---------------------------------------------------------------------------
# Sweep files (no Ray)


def test_grid_variants_ids_and_overrides(tmp_path):
    sweep = load_sweep(write(tmp_path, GRID + '"objects.*.beta" = [0.25]\n'))
    assert len(sweep.variants) == 4
    assert len({v.id for v in sweep.variants}) == 4
    assert all(len(v.id) == 10 and int(v.id, 16) >= 0 for v in sweep.variants)
    first = sweep.variants[0]
    assert first.values == {
        "objects.ball.stiffness": 1.0e3,
        "objects.ball.damping": 0.0,
        "objects.*.beta": 0.25,
    }
    assert first.data["objects"][0]["stiffness"] == 1.0e3
    assert first.data["objects"][0]["beta"] == 0.25
    # The same scene in another order gives the same id; a different value another.
    again = load_sweep(
        write(tmp_path, 'scene = "tiny.toml"\n[vary]\n"objects.0.damping" = [1.0, 0.0]\n', "b.toml")
    )
    by_damping = {v.values["objects.0.damping"]: v.id for v in again.variants}
    assert by_damping[0.0] != by_damping[1.0]


def test_shipped_sweeps_load():
    shipped = sorted((Path(__file__).resolve().parent.parent / "scenes").glob("sweep_*.toml"))
    assert shipped
    for path in shipped:
        sweep = load_sweep(path)
        assert sweep.scene_file.is_file() and len(sweep.variants) >= 2, path
    three = load_sweep(shipped[0].parent / "sweep_three_shapes.toml")
    assert len(three.variants) == 6
    assert {o["stiffness"] for o in three.variants[0].data["objects"]} == {5.0e3}
    assert three.variants[0].data["simulation"]["frames"] == 60


def test_frames_override_and_random_mode(tmp_path):
    text = """
scene = "tiny.toml"
frames = 2
mode = "random"
samples = 5
seed = 3
[vary]
"objects.ball.stiffness" = { loguniform = [1.0e2, 1.0e4] }
"simulation.substeps" = { randint = [1, 3] }
"""
    sweep = load_sweep(write(tmp_path, text))
    again = load_sweep(tmp_path / "sweep.toml")
    assert [v.id for v in sweep.variants] == [v.id for v in again.variants]
    for v in sweep.variants:
        assert v.data["simulation"]["frames"] == 2
        assert 1e2 <= v.values["objects.ball.stiffness"] <= 1e4
        assert v.values["simulation.substeps"] in (1, 2, 3)


@pytest.mark.parametrize(
    ("vary", "expected"),
    [
        ('"objects.bal.stiffness" = [1.0]', "vary.\"objects.bal.stiffness\": no object named 'bal'"),
        (
            '"objects.ball.stiffness" = [1.0, 2.0, -5.0]',
            'vary."objects.ball.stiffness"[2]: objects[0].stiffness: must be >= 0',
        ),
        ('"simulation.substep" = [4]', 'vary."simulation.substep"[0]: simulation.substep: unknown key'),
        ('"objects.ball.damping" = { uniform = [0.0, 1.0] }', 'a distribution needs mode = "random"'),
    ],
)
def test_invalid_sweep_is_refused_with_one_line(tmp_path, capsys, vary, expected):
    path = write(tmp_path, f'scene = "tiny.toml"\n[vary]\n{vary}\n')
    out = tmp_path / "out"
    assert cli_main(["sweep", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(f"shapematch: error: {path}: ")
    assert expected in err[0]
    assert not out.exists()


def test_bad_random_value_names_the_sample(tmp_path):
    text = 'scene = "tiny.toml"\nmode = "random"\nsamples = 4\n[vary]\n'
    text += '"objects.ball.beta" = { uniform = [0.5, 9.0] }\n'
    with pytest.raises(SweepError, match=r'vary\."objects\.ball\.beta" \(sample \d: .*objects\[0\]\.beta'):
        load_sweep(write(tmp_path, text))


def test_scene_from_data_matches_parse_scene():
    import tomllib

    a = parse_scene(SCENE)
    b = scene_from_data(tomllib.loads(SCENE))
    assert [o.name for o in a.objects] == [o.name for o in b.objects] == ["ball"]
    assert a.simulation == b.simulation


class _Stub:
    """A state and model of two vertices of masses 1 and 3 kg, with positions and velocities set per frame."""

    def __init__(self):
        self.vertex_mass = type("A", (), {"numpy": lambda _: np.array([1.0, 3.0], dtype=np.float32)})()
        self.x = np.zeros((2, 3))
        self.v = np.zeros((2, 3))

    def positions(self):
        return self.x.copy()

    def velocities(self):
        return self.v.copy()


def test_outcome_arithmetic():
    s = _Stub()
    outcome = Outcome(fps=10.0, ground_height=0.5)
    # frame: (lowest z, speeds of the two vertices [m/s])
    for frame, (z, speeds) in enumerate(
        [(1.0, (2.0, 0.0)), (0.45, (0.0, 1.0)), (0.5, (0.01, 0.0)), (0.6, (0.0, 0.02))]
    ):
        s.x[:, 2] = (z, z + 0.1)
        s.v[:, 0] = speeds
        outcome(frame, s, s)
    assert outcome.max_penetration == pytest.approx(0.05)
    assert outcome.kinetic_energy == pytest.approx(0.5 * 3.0 * 0.02**2)
    assert outcome.time_to_rest == pytest.approx(0.2)  # at rest from frame 2 on, at 10 fps
    s.v[0, 0] = 0.06
    outcome(4, s, s)
    assert math.isnan(outcome.time_to_rest)
    assert Outcome(fps=10.0, ground_height=None).max_penetration == 0.0


def test_outcome_of_a_drop_through_run_scene():
    # A damped ball dropped 0.2 m onto the ground: it lands (its lowest point reaches the ground,
    # which the contact keeps it above) and is at rest well before the end of 3 s.
    scene = parse_scene(SCENE.replace("frames = 4", "frames = 180") + "damping = 4.0\n")
    outcome = Outcome(scene.simulation.fps, scene.ground.height)
    seen, lowest = [], []

    def observe(frame, state, model):
        seen.append(frame)
        lowest.append(state.positions()[:, 2].min())
        outcome(frame, state, model)

    run_scene(scene, write=False, observer=observe)
    assert seen == list(range(181))
    assert min(lowest) < 1e-3
    assert 0.0 <= outcome.max_penetration < 1e-3
    assert math.isfinite(outcome.time_to_rest) and 0.2 < outcome.time_to_rest < 2.5
    assert outcome.kinetic_energy < 0.5 * 1.0 * REST**2
    # Five frames of undamped free fall: not at rest, kinetic energy ½ m (g t)².
    scene = parse_scene(SCENE)
    short = Outcome(scene.simulation.fps, scene.ground.height)
    run_scene(scene, write=False, frames=5, observer=short)
    assert math.isnan(short.time_to_rest)
    assert short.max_penetration == 0.0
    assert short.kinetic_energy == pytest.approx(0.5 * 1.0 * (9.81 * 5 / 60) ** 2, rel=0.05)


# ---------------------------------------------------------------------------
# Runs on Ray


def test_grid_writes_files_and_rows_then_a_rerun_runs_nothing(tmp_path, ray_local):
    sweep = load_sweep(write(tmp_path, GRID))
    out = tmp_path / "out"
    summary = run_sweep(sweep, out, progress=False)
    assert (summary.ran, summary.ok, summary.failed, summary.skipped) == (4, 4, 0, 0)
    assert sorted(p.name for p in out.glob("*.usd")) == sorted(f"{v.id}.usd" for v in sweep.variants)
    table = rows(out)
    assert [r["id"] for r in table] == [v.id for v in sweep.variants]
    assert {r["status"] for r in table} == {"ok"}
    assert [float(r["objects.ball.stiffness"]) for r in table] == [1e3, 1e3, 1e4, 1e4]
    assert all(float(r["vertex_steps_per_s"]) > 0 and float(r["wall_s"]) > 0 for r in table)
    assert all(float(r["final_kinetic_energy_J"]) > 0 for r in table)
    assert (out / "sweep.md").read_text().count("| ok |") == 4
    if importlib.util.find_spec("pyarrow") is not None:
        import pyarrow.parquet as pq

        parquet = pq.read_table(out / "results.parquet").to_pydict()
        assert parquet["id"] == [r["id"] for r in table]
        assert parquet["objects.ball.stiffness"] == [1e3, 1e3, 1e4, 1e4]
    else:
        assert not (out / "results.parquet").exists()
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.usd")}

    again = run_sweep(sweep, out, progress=False)
    assert (again.ran, again.skipped, again.ok) == (0, 4, 4)
    assert len(rows(out)) == 4
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.usd")} == stamps

    # A lost file is run again, the others are not.
    (out / f"{sweep.variants[1].id}.usd").unlink()
    third = run_sweep(sweep, out, progress=False)
    assert (third.ran, third.skipped, third.ok) == (1, 3, 4)


def test_failing_variant_is_recorded_and_the_others_go_on(tmp_path, ray_local, capsys):
    # 1e39 m/s is finite in the file and infinite in float32: the positions become non-finite.
    text = 'scene = "tiny.toml"\n[vary]\n'
    text += '"objects.ball.velocity" = [[0.0, 0.0, 0.0], [1.0e39, 0.0, 0.0], [0.0, 1.0, 0.0]]\n'
    path = write(tmp_path, text)
    out = tmp_path / "out"
    assert cli_main(["sweep", str(path), "--out", str(out), "-q"]) == 1
    table = rows(out)
    assert [r["status"] for r in table] == ["ok", "failed", "ok"]
    assert "became non-finite (the simulation diverged)" in table[1]["error"]
    assert table[1]["final_kinetic_energy_J"] == ""
    ids = [r["id"] for r in table]
    assert (out / f"{ids[0]}.usd").is_file() and not (out / f"{ids[1]}.usd").exists()
    assert "diverged" in (out / "sweep.md").read_text()
    # A rerun runs only the failed variant (and it fails again).
    summary = run_sweep(load_sweep(path), out, progress=False)
    assert (summary.ran, summary.skipped, summary.failed) == (1, 2, 1)


def test_killed_worker_is_retried_and_the_sweep_completes(tmp_path, ray_local, monkeypatch):
    marker = tmp_path / "killed"
    monkeypatch.setenv(sweep_module.KILL_MARKER_ENV, str(marker))
    sweep = load_sweep(write(tmp_path, GRID))
    summary = run_sweep(sweep, tmp_path / "out", progress=False)
    assert marker.exists()  # a worker did SIGKILL itself
    assert (summary.ran, summary.ok, summary.failed) == (4, 4, 0)
    assert [r["status"] for r in rows(tmp_path / "out")] == ["ok"] * 4


def test_killed_worker_without_retries_is_a_failed_row(tmp_path, ray_local, monkeypatch):
    monkeypatch.setenv(sweep_module.KILL_MARKER_ENV, str(tmp_path / "killed"))
    sweep = load_sweep(write(tmp_path, 'scene = "tiny.toml"\n[vary]\n"objects.ball.damping" = [0.0]\n'))
    summary = run_sweep(sweep, tmp_path / "out", retries=0, progress=False)
    assert (summary.ok, summary.failed) == (0, 1)
    assert rows(tmp_path / "out")[0]["error"].startswith("WorkerCrashedError: The worker died")


def test_readme_sweep_example_is_the_shipped_file():
    import tomllib

    root = Path(__file__).resolve().parent.parent
    section = (root / "README.md").read_text().split("## Sweeps", 1)[1].split("\n## ", 1)[0]
    block = section.split("```toml\n", 1)[1].split("```", 1)[0]
    shipped = tomllib.loads((root / "scenes" / "sweep_three_shapes.toml").read_text())
    example = tomllib.loads(block)
    assert {k: shipped[k] for k in example} == example
    assert "shapematch sweep scenes/sweep_three_shapes.toml --out" in section


def test_progress_lines_off_a_terminal():
    import io

    stream = io.StringIO()
    progress = sweep_module.SweepProgress(4, stream=stream, interval=3600.0)
    progress(0, 2, 0)
    progress(1, 2, 0)  # within the interval: no line
    progress(4, 0, 1, final=True)
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("sweep: 0/4 done, 2 running, 0 failed") and lines[0].endswith("ETA ?")
    assert len(lines) == 2 and lines[1].startswith("sweep: 4/4 done, 0 running, 1 failed")
    assert "\r" not in stream.getvalue()


def test_without_ray_the_sweep_is_refused(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    path = write(tmp_path, GRID)
    assert cli_main(["sweep", str(path), "--out", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["shapematch: error: sweep needs Ray: pip install 'shapematch-warp[sweep]'"]


def test_cuda_sweep_on_a_cluster_without_gpus_is_refused(tmp_path, ray_local, capsys):
    path = write(tmp_path, 'scene = "tiny.toml"\ndevice = "cuda"\n' + GRID.split("\n", 2)[2])
    assert cli_main(["sweep", str(path), "--out", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f'shapematch: error: {path}: device = "cuda", but the Ray cluster has no GPU']


@pytest.mark.slow
def test_sigterm_stops_the_sweep_with_143(tmp_path):
    import subprocess
    import sys
    import time

    pytest.importorskip("ray", reason="ray is not installed: pip install 'shapematch-warp[sweep]'")
    path = write(tmp_path, 'scene = "tiny.toml"\nframes = 200000\n' + GRID.split("\n", 2)[2])
    proc = subprocess.Popen(
        [sys.executable, "-m", "shapematch_warp", "sweep", str(path), "--out", str(tmp_path / "out")],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # Off a terminal the first progress line comes once the tasks are submitted.
        while not proc.stderr.readline().startswith("sweep: 0/4 done"):
            assert proc.poll() is None
        time.sleep(1.0)
        proc.terminate()
        rc = proc.wait(timeout=30)
        err = proc.stderr.read()
    finally:
        proc.kill()
    assert rc == 143
    assert "shapematch: error: terminated" in err
    assert not list((tmp_path / "out").glob("*.usd"))

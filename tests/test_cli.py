"""Tests for the ``shapematch`` command line (in-process ``main`` and one subprocess each way)."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shapematch_warp import solver as solver_module
from shapematch_warp.cli import ProgressBar, build_parser, main
from shapematch_warp.run import run_scene
from shapematch_warp.scene_file import load_scene

SCENE = """
[simulation]
frames = 5
[ground]
[[objects]]
name = "cube"
mesh = { primitive = "box", subdivisions = 2 }
position = [0, 0, 0.6]
model = "quadratic"
stiffness = 2e4
"""


@pytest.fixture
def scene_file(tmp_path):
    path = tmp_path / "drop.toml"
    path.write_text(SCENE)
    return path


def files_in(folder: Path) -> set[str]:
    """Every entry of ``folder``, hidden temporary files included."""
    return {p.name for p in folder.iterdir()}


def test_run_writes_file_and_one_summary_line(tmp_path, scene_file, capsys):
    out = tmp_path / "out.usda"
    assert main(["run", str(scene_file), "-o", str(out), "--frames", "3"]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert len(lines) == 1
    line = lines[0]
    for part in ("1 objects", "26 vertices", "3 frames x 8 substeps", "vertex-steps/s", f"-> {out}"):
        assert part in line
    # Not a terminal: no progress bar.
    assert captured.err == ""
    assert files_in(tmp_path) == {"drop.toml", "out.usda"}
    text = out.read_text()
    assert "endTimeCode = 3" in text and 'def Mesh "cube"' in text and 'def Mesh "Ground"' in text


def test_default_output_is_scene_stem_in_current_folder(tmp_path, scene_file, monkeypatch, capsys):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["run", str(scene_file), "--frames", "1", "--precision", "float64", "--device", "cpu"]) == 0
    assert files_in(work) == {"drop.usd"}
    assert capsys.readouterr().out.rstrip().endswith("-> drop.usd")


def test_no_write_writes_nothing(tmp_path, scene_file, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(scene_file), "--frames", "2", "--no-write", "--threads", "1"]) == 0
    assert "(not written)" in capsys.readouterr().out
    assert files_in(tmp_path) == {"drop.toml"}


BAD_RUNS = [
    (
        "scene-error",
        "[[objects]]\nmesh = { primitive = 'box' }\nmass = -1\n",
        [],
        "objects[0].mass: must be > 0 [kg]",
    ),
    ("malformed", "[[objects]\n", [], "invalid TOML"),
    ("unknown-key", SCENE + "colour = 'red'\n", [], "objects[0].colour: unknown key"),
    ("nan", SCENE.replace("[0, 0, 0.6]", "[0, 0, nan]"), [], "objects[0].position[2]: must be finite"),
    ("missing-mesh-file", "[[objects]]\nmesh = { path = 'gone.obj' }\n", [], "mesh file not found"),
    ("no-output-folder", SCENE, ["-o", "{tmp}/nowhere/x.usd"], "does not exist"),
    ("bad-extension", SCENE, ["-o", "{tmp}/x.abc"], "must end in .usd"),
    ("output-is-folder", SCENE, ["-o", "{tmp}/sub.usd"], "is a folder"),
    ("bad-device", SCENE, ["--device", "tpu:7"], "--device tpu:7"),
]


@pytest.mark.parametrize(
    ("text", "extra", "fragment"), [c[1:] for c in BAD_RUNS], ids=[c[0] for c in BAD_RUNS]
)
def test_errors_are_one_line_exit_2_and_leave_no_file(tmp_path, monkeypatch, capsys, text, extra, fragment):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub.usd").mkdir()
    scene = tmp_path / "bad.toml"
    scene.write_text(text)
    args = ["run", str(scene), *(a.format(tmp=tmp_path) for a in extra)]
    assert main(args) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("shapematch: error: ")
    assert fragment in lines[0]
    assert files_in(tmp_path) == {"bad.toml", "sub.usd"}


def test_scene_errors_name_the_file(tmp_path, capsys):
    scene = tmp_path / "bad.toml"
    scene.write_text("[simulation]\nsubsteps = 0\n[[objects]]\nmesh = { primitive = 'box' }\n")
    assert main(["run", str(scene), "--no-write"]) == 2
    assert (
        capsys.readouterr().err == f"shapematch: error: {scene}: simulation.substeps: must be >= 1, got 0\n"
    )


def _fail_on_second_advance(monkeypatch, exc):
    calls = []
    original = solver_module.Solver.advance

    def advance(self, state, substeps, contacts=None):
        calls.append(1)
        if len(calls) == 2:
            raise exc
        original(self, state, substeps, contacts)

    monkeypatch.setattr(solver_module.Solver, "advance", advance)


def test_failure_mid_run_removes_the_partial_file(tmp_path, scene_file, monkeypatch):
    _fail_on_second_advance(monkeypatch, RuntimeError("device lost"))
    with pytest.raises(RuntimeError, match="device lost"):
        run_scene(load_scene(scene_file), tmp_path / "out.usd", device="cpu")
    assert files_in(tmp_path) == {"drop.toml"}


def test_interrupt_exits_130_and_removes_the_partial_file(tmp_path, scene_file, monkeypatch, capsys):
    _fail_on_second_advance(monkeypatch, KeyboardInterrupt())
    assert main(["run", str(scene_file), "-o", str(tmp_path / "out.usd")]) == 130
    assert capsys.readouterr().err == "shapematch: error: interrupted\n"
    assert files_in(tmp_path) == {"drop.toml"}


def test_diverged_simulation_exits_1_without_file(tmp_path, scene_file, monkeypatch, capsys):
    def explode(self, state, substeps, contacts=None):
        state.x.fill_(float("nan"))

    monkeypatch.setattr(solver_module.Solver, "advance", explode)
    assert main(["run", str(scene_file), "-o", str(tmp_path / "out.usd")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("shapematch: error: frame 1: positions of object 'cube' became non-finite")
    assert err.count("\n") == 1
    assert files_in(tmp_path) == {"drop.toml"}


def test_bad_frames_argument_is_a_usage_error(scene_file, capsys):
    with pytest.raises(SystemExit) as info:
        main(["run", str(scene_file), "--frames", "-1"])
    assert info.value.code == 2
    assert "--frames: must be an integer >= 0" in capsys.readouterr().err


def test_help_lists_subcommands():
    text = build_parser().format_help()
    assert "run" in text and "bench" in text


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_draws_only_on_a_terminal():
    tty = _Terminal()
    bar = ProgressBar(tty, width=10)
    for frame in range(4):
        bar(frame, 3)
    bar.close()
    text = tty.getvalue()
    assert text.startswith("\r[") and "3/3 frames" in text and "fps" in text and text.endswith("\n")
    assert "[##########]" in text
    plain = io.StringIO()
    quiet = ProgressBar(plain)
    quiet(0, 3)
    quiet(3, 3)
    quiet.close()
    assert plain.getvalue() == ""


def _run_module(*args, cwd):
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.run(
        [sys.executable, "-m", "shapematch_warp", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )


def test_subprocess_error_has_no_traceback(tmp_path):
    (tmp_path / "bad.toml").write_text("[[objects]]\nmesh = { primitive = 'box' }\nbeta = 2\n")
    proc = _run_module("run", "bad.toml", cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr == "shapematch: error: bad.toml: objects[0].beta: must be in [0, 1], got 2\n"
    assert files_in(tmp_path) == {"bad.toml"}


def test_subprocess_run_prints_the_summary(tmp_path, scene_file):
    proc = _run_module("run", scene_file.name, "--frames", "2", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    (line,) = proc.stdout.splitlines()
    assert line.startswith("drop.toml: 1 objects, 26 vertices, 2 frames") and line.endswith("-> drop.usd")
    assert "Traceback" not in proc.stderr
    assert (tmp_path / "drop.usd").stat().st_size > 0
    assert np.isfinite(float(line.split("(simulation ")[1].split(" s")[0]))

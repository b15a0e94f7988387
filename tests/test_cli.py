"""Tests for the ``shapematch`` command line (in-process ``main`` and one subprocess each way)."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import shapematch_warp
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
    # Not a terminal: no progress bar, but the estimate and a plain progress line for the last frame.
    err = captured.err.splitlines()
    assert err[0] == "1 objects, 26 vertices, 4 frames: ~24 MB memory, ~11 kB of USD", err
    assert err[-1].startswith("progress: 3/3 frames (100%), ") and err[-1].endswith(" fps, ETA 0 s")
    assert all(line.startswith(("compiling kernels ...", "progress: ")) for line in err[1:]), err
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
    args = ["run", str(scene), "--quiet", *(a.format(tmp=tmp_path) for a in extra)]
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
    assert main(["run", str(scene_file), "-q", "-o", str(tmp_path / "out.usd")]) == 130
    assert capsys.readouterr().err == "shapematch: error: interrupted\n"
    assert files_in(tmp_path) == {"drop.toml"}


def test_diverged_simulation_exits_1_without_file(tmp_path, scene_file, monkeypatch, capsys):
    def explode(self, state, substeps, contacts=None):
        state.x.fill_(float("nan"))

    monkeypatch.setattr(solver_module.Solver, "advance", explode)
    assert main(["run", str(scene_file), "-q", "-o", str(tmp_path / "out.usd")]) == 1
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


LONG_SCENE = SCENE.replace("frames = 5", "frames = 1000000")


def _start_module(*args, cwd):
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.Popen(
        [sys.executable, "-m", "shapematch_warp", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


@pytest.mark.parametrize(
    ("signum", "status", "word"), [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")]
)
def test_signal_removes_the_temporary_file(tmp_path, signum, status, word):
    scenes, out = tmp_path / "scenes", tmp_path / "out"
    scenes.mkdir()
    out.mkdir()
    (scenes / "long.toml").write_text(LONG_SCENE)
    proc = _start_module("run", str(scenes / "long.toml"), "-o", str(out / "long.usd"), cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        while not any(out.iterdir()):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr
            time.sleep(0.05)
        assert any(".tmp-" in name for name in files_in(out))
        time.sleep(0.3)  # well inside the frame loop
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == status
    assert err.splitlines()[-1] == f"shapematch: error: {word}"
    assert files_in(out) == set()


def test_version(tmp_path):
    from importlib import metadata

    proc = _run_module("--version", cwd=tmp_path)
    assert proc.returncode == 0
    assert proc.stdout == (
        f"shapematch-warp {shapematch_warp.__version__} (warp {metadata.version('warp-lang')}, "
        f"usd-core {metadata.version('usd-core')})\n"
    )


def test_subprocess_run_off_a_terminal(tmp_path, scene_file):
    """No CUDA-driver warning, the estimate first, progress lines as it goes, errors only with --quiet."""
    args = ["--frames", "400", "--progress-interval", "0.005", "--device", "cpu"]
    proc = _run_module("run", scene_file.name, *args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "CUDA" not in proc.stderr and "Warp" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert lines[0].startswith("1 objects, 26 vertices, 401 frames: ~")
    progress = [line for line in lines if line.startswith("progress: ")]
    assert len(progress) >= 2, proc.stderr  # one every 0.005 s and one for the last frame
    assert progress[-1].startswith("progress: 400/400 frames (100%), ")
    assert all(line.startswith(("progress: ", "compiling kernels ... ")) for line in lines[1:]), lines
    quiet = _run_module("run", scene_file.name, "--frames", "2", "--quiet", cwd=tmp_path)
    assert quiet.returncode == 0 and quiet.stdout == "" and quiet.stderr == ""


def test_verbose_lets_warp_talk(tmp_path, scene_file):
    proc = _run_module("run", scene_file.name, "--frames", "1", "--verbose", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "Warp " in proc.stdout + proc.stderr


def test_compiling_line_when_the_solver_takes_over_a_second(tmp_path, scene_file, monkeypatch, capsys):
    original = solver_module.Solver.__init__

    def slow(self, *a, **k):
        time.sleep(1.5)
        original(self, *a, **k)

    monkeypatch.setattr(solver_module.Solver, "__init__", slow)
    assert main(["run", str(scene_file), "--frames", "1", "--no-write"]) == 0
    err = capsys.readouterr().err.splitlines()
    compiling = [line for line in err if line.startswith("compiling kernels ...")]
    assert len(compiling) == 1, err
    assert compiling[0].endswith(" s") and float(compiling[0].split()[-2]) >= 1.5


def test_no_compiling_line_when_it_is_quick(tmp_path, scene_file, capsys):
    assert main(["run", str(scene_file), "--frames", "1", "--no-write"]) == 0  # kernels cached
    assert main(["run", str(scene_file), "--frames", "1", "--no-write"]) == 0
    assert "compiling" not in capsys.readouterr().err.split("\n", 3)[-1]


def test_output_flags_reach_run_scene(tmp_path, scene_file, monkeypatch, capsys):
    import shapematch_warp.run as run_module

    seen = {}

    def fake(scene, output, **kwargs):
        seen.update(kwargs)
        raise SystemExit(0)

    monkeypatch.setattr(run_module, "run_scene", fake)
    flags = ["--start-frame", "1001", "--frame-step", "2", "--up-axis", "y", "--no-velocities"]
    with pytest.raises(SystemExit):
        main(["run", str(scene_file), "-q", *flags, "--normals", "--layer", "over"])
    s = seen["output_settings"]
    assert (s.start_frame, s.frame_step, s.up_axis, s.velocities, s.normals, s.layer) == (
        1001,
        2,
        "Y",
        False,
        True,
        "over",
    )
    with pytest.raises(SystemExit):
        main(["run", str(scene_file), "-q"])
    assert seen["output_settings"] == load_scene(scene_file).output


def test_output_flag_error_is_one_line(tmp_path, scene_file, monkeypatch, capsys):
    import shapematch_warp.scene as scene_module

    monkeypatch.chdir(tmp_path)
    real = scene_module.OutputSettings.__post_init__

    def strict(self):
        real(self)
        if self.start_frame < 0:
            raise ValueError(f"start_frame must be >= 0, got {self.start_frame}")

    monkeypatch.setattr(scene_module.OutputSettings, "__post_init__", strict)
    assert main(["run", str(scene_file), "--start-frame", "-5"]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"shapematch: error: {scene_file}: start_frame must be >= 0, got -5\n"
    assert files_in(tmp_path) == {"drop.toml"}


HUGE_SCENE = """
[simulation]
frames = 10
[[objects]]
name = "grain"
mesh = { primitive = "icosphere", subdivisions = 0, radius = 0.05 }
position = [0, 0, 1]
copies = { count = [100, 100, 90], spacing = 0.2 }
"""


@pytest.mark.slow  # loading 900 000 objects takes about 10 s
def test_a_scene_over_max_memory_is_refused_before_building(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "huge.toml").write_text(HUGE_SCENE)
    built = []
    monkeypatch.setattr("shapematch_warp.scene.Scene.build", lambda *a, **k: built.append(1))
    assert main(["run", "huge.toml", "--max-memory", "1G"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    (line,) = captured.err.splitlines()
    assert line.startswith("shapematch: error: huge.toml: needs ~")
    assert "GB of memory (900 000 objects, 10 800 000 vertices), more than --max-memory 1.0 GB" in line
    assert not built and files_in(tmp_path) == {"huge.toml"}


def test_max_memory_accepts_sizes():
    p = build_parser()
    for text, n in (("8G", 8 * 10**9), ("512M", 512 * 10**6), ("2GiB", 2 * 2**30), ("12345", 12345)):
        assert p.parse_args(["run", "x.toml", "--max-memory", text]).max_memory == n
    with pytest.raises(SystemExit):
        p.parse_args(["run", "x.toml", "--max-memory", "lots"])

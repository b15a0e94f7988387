"""The README's Python example runs as written and writes its files."""

import re
from pathlib import Path

from pxr import Usd

ROOT = Path(__file__).resolve().parent.parent


def _python_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Python API", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "no python block in the README's Python API section"
    return match.group(1)


def test_readme_python_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scenes").symlink_to(ROOT / "scenes")
    exec(compile(_python_example(), "README.md", "exec"), {"__name__": "readme"})
    for name, frames in [("three_shapes.usd", 30), ("balls.usd", 30)]:
        stage = Usd.Stage.Open(str(tmp_path / name))
        assert stage.GetEndTimeCode() == frames
        meshes = [p for p in Usd.PrimRange(stage.GetPrimAtPath("/World")) if p.GetTypeName() == "Mesh"]
        assert len(meshes) >= 3


def test_readme_round_trip_composes(tmp_path, monkeypatch):
    """The README's USD round trip: its command, then its shot file over the layout."""
    from shapematch_warp.cli import main

    text = (ROOT / "README.md").read_text()
    section = text[text.index("## USD round trip") :]
    command = re.search(r"```bash\n(shapematch run [^\n#]+)", section).group(1).split()
    shot = re.search(r"```usda\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scenes").symlink_to(ROOT / "scenes")
    assert main([*command[1:], "--frames", "6"]) == 0
    (tmp_path / "shot.usda").write_text(shot)
    stage = Usd.Stage.Open(str(tmp_path / "shot.usda"))
    crate = stage.GetPrimAtPath("/World/Props/Crate")
    points = crate.GetAttribute("points")
    assert points.GetTimeSamples() == [float(t) for t in range(1001, 1008)]
    assert points.Get(1001) != points.Get(1007)
    assert crate.GetRelationship("material:binding").GetTargets()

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
        meshes = [p for p in stage.GetPrimAtPath("/World").GetChildren() if p.GetTypeName() == "Mesh"]
        assert len(meshes) >= 3

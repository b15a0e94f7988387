"""The rest-stability measure (``python -m tools.rest``): it tells rest from motion, and its command line."""

import math

import numpy as np
import pytest

from tools import rest


@pytest.mark.parametrize("substeps", [2, 16])
def test_the_measure_tells_a_resting_object_from_a_moving_one(substeps):
    # A sphere on one of its faces on level ground, and a cube on a 40° slope with
    # friction 1 (it tips and slides only beyond 45°), rest.
    for model in (rest.ball_on_slope(0.0), rest.box_on_slope(40.0)):
        r = rest.measure(model, substeps, settle=1.0, window=1.0)
        assert r.rests, r
    # The same sphere on 20° (it tips over an edge beyond 9.0°) rolls away, and the
    # cube on 50° slides (friction 1 < tan 50°): a metre or more in the window.
    for model in (rest.ball_on_slope(20.0), rest.box_on_slope(50.0)):
        r = rest.measure(model, substeps, settle=1.0, window=1.0)
        assert not r.rests and r.creep > 0.3, r


def test_a_slope_case_sits_on_a_face_at_the_ground():
    model = rest.ball_on_slope(0.0)
    x = model.state().positions()
    z = x[:, 2]
    # Exactly one face's three vertices on the ground, nothing below it.
    assert abs(z.min()) < 1e-9
    assert (z < 1e-6).sum() == 3
    g = model.gravity
    assert math.isclose(math.atan2(g[0], -g[2]), 0.0, abs_tol=1e-12)
    g = rest.box_on_slope(40.0).gravity
    assert math.isclose(math.degrees(math.atan2(g[0], -g[2])), 40.0, rel_tol=1e-9)


def test_rest_command_writes_its_table(tmp_path, capsys):
    out = tmp_path / "rest.md"
    args = ["--cases", "box_on_slope", "--substeps", "2", "--settle", "0.2", "--window", "0.2"]
    status = rest.main([*args, "--markdown", str(out)])
    assert status == 0
    lines = out.read_text().splitlines()
    assert lines[0].startswith("| case | substeps | at rest |")
    cells = [c.strip() for c in lines[2].strip("|").split("|")]
    assert len(lines) == 3 and cells[:2] == ["box_on_slope", "2"] and cells[2] in ("0 of 1", "1 of 1"), lines
    assert float(cells[3]) >= 0.0 and float(cells[4]) >= 0.0
    assert lines[2] in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, message",
    [
        (["--cases", "stack,tower"], "unknown case 'tower'"),
        (["--seeds", "0"], "--seeds must be >= 1"),
        (["--window", "0"], "--window > 0"),
        (["--markdown", "/no/such/folder/rest.md"], "does not exist"),
    ],
)
def test_rest_command_rejects_bad_arguments(args, message, capsys, tmp_path):
    assert rest.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("python -m tools.rest: error:") and message in err and err.count("\n") == 1, err


def test_rest_command_rejects_a_bad_substep_list(capsys):
    assert rest.main(["--substeps", "2,x"]) == 2
    assert "expected integers" in capsys.readouterr().err


def test_the_turned_pile_drops_the_same_spheres_turned():
    pole = rest.sphere_pile(3).state().positions()
    turned = rest.sphere_pile(3, turned=True).state().positions()
    again = rest.sphere_pile(3, turned=True).state().positions()
    n = len(pole) // 16
    for k in range(16):
        a, b = pole[k * n : (k + 1) * n], turned[k * n : (k + 1) * n]
        # The same drop point (centroid) and the same sphere (distances to it), turned.
        np.testing.assert_allclose(a.mean(0), b.mean(0), atol=1e-6)
        np.testing.assert_allclose(
            np.linalg.norm(a - a.mean(0), axis=1), np.linalg.norm(b - b.mean(0), axis=1), atol=1e-6
        )
        assert np.abs(a - b).max() > 1e-3
    np.testing.assert_array_equal(turned, again)  # seeded
    assert "pile_turned" in rest.CASES and rest.CASES["pile_turned"].seeded

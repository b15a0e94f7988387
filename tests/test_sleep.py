"""Sleeping ([sleep], kernels/sleep.py): still objects stop, moving ones wake them."""

import numpy as np
import pytest
import warp as wp
from penetration import penetration_depths

from shapematch_warp import Material, ModelBuilder, Solver
from shapematch_warp.kernels.sleep import SleepFeatures, measure_kernel, update_kernel
from shapematch_warp.meshes import make_primitive

BOX = make_primitive("box", extents=[0.4, 0.4, 0.4], subdivisions=2)
BALL = make_primitive("icosphere", subdivisions=2, radius=0.12)
SOFT = Material(model="quadratic", stiffness=3e4, beta=0.3, damping=2.0)
THICKNESS = 0.01
FPS, SUBSTEPS = 60, 4


def _frames(model, seconds: float, threads: int = 1):
    """Per frame: (world positions, velocities, which objects sleep), over ``seconds``."""
    state, contacts = model.state(), model.contacts()
    solver = Solver(model, 1.0 / (FPS * SUBSTEPS), threads=threads)
    out = []
    for _ in range(round(seconds * FPS)):
        solver.advance(state, SUBSTEPS, contacts)
        out.append((state.positions(), state.v.numpy().astype(np.float64), state.sleeping()))
    solver.close()
    return out


def test_a_bouncing_ball_sleeps_only_once_it_is_still():
    # Without object-object contacts: a ball dropped from 1 m bounces (restitution
    # 0.5), so its velocity passes through zero at the top of every bounce. It
    # must not fall asleep there, only once it rests; asleep, nothing moves.
    b = ModelBuilder()
    b.set_ground(0.0, restitution=0.5, friction=0.5)
    b.set_sleep(distance=0.005, time=0.3)
    b.add_object(BALL.vertices, BALL.faces, SOFT, position=(0.0, 0.0, 1.0))
    frames = _frames(b.finalize("cpu"), 4.0)
    lowest = np.array([x[:, 2].min() for x, _, _ in frames])
    asleep = np.array([s[0] for _, _, s in frames])
    assert (lowest > 0.05).sum() > 30  # it did bounce
    assert not asleep[lowest > 0.005].any(), lowest[asleep].max()
    first = int(np.argmax(asleep))
    assert asleep[-1] and asleep[first:].all()
    # Asleep: the positions do not change by a bit, and the velocities are zero.
    x_first = frames[first][0]
    assert all(np.array_equal(x, x_first) for x, _, _ in frames[first:])
    assert all(not v.any() for _, v, _ in frames[first:])


@pytest.mark.parametrize("threads", [1, 2])
def test_a_sleeping_box_wakes_when_a_ball_lands_on_it(threads):
    # A box rests on the ground and falls asleep; a ball dropped from 2.5 m onto
    # its edge must wake it (it is pushed and tips), and never sinks into it,
    # asleep or awake. With two threads the box and the ball are on different
    # CPU shards, so the ball's mark crosses shards.
    b = ModelBuilder()
    b.set_ground(0.0, restitution=0.0, friction=0.8)
    b.set_collisions(thickness=THICKNESS, restitution=0.0, friction=0.5)
    b.set_sleep(distance=0.005, time=0.25)
    b.add_object(BOX.vertices, BOX.faces, SOFT, position=(0.0, 0.0, 0.2 + THICKNESS))
    b.add_object(BALL.vertices, BALL.faces, SOFT, position=(0.15, 0.0, 2.5), mass=3.0)
    model = b.finalize("cpu")
    s = model.host_object_vertex_start
    box, ball = slice(s[0], s[1]), slice(s[1], s[2])
    frames = _frames(model, 2.5, threads)
    asleep = np.array([a for _, _, a in frames])
    # The ball reaches the box after about 0.6 s (2.5 m - 0.56 m of free fall).
    gap = np.array([x[ball, 2].min() - x[box, 2].max() for x, _, _ in frames])
    landed = int(np.argmax(gap < 2 * THICKNESS))
    assert landed > 30
    assert asleep[landed - 1, 0], "the box slept before the ball came"
    assert not asleep[landed:landed + 10, 0].all(), "the ball's landing did not wake the box"  # fmt: skip
    # Woken, the box was pushed: it tipped or slid by more than the sleep distance.
    before = frames[landed - 1][0][box]
    assert max(np.abs(x[box] - before).max() for x, _, _ in frames[landed:]) > 0.01
    # Never through each other (the box's faces are the same at every frame).
    for x, _, _ in frames:
        assert penetration_depths(x[ball], x[box], BOX.faces).max() <= THICKNESS
        assert penetration_depths(x[box], x[ball], BALL.faces).max() <= THICKNESS


def test_pile_benchmark_times_sleep_against_no_sleep(capsys):
    # `python -m tools.pile --sleep` at a tiny size: one row each, the sleep row
    # with its ratio to the row without.
    from tools.pile import main

    assert main(["--sizes", "12", "--settle", "2", "--frames", "1", "--sleep"]) == 0
    rows = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines()[2:]]
    assert [(r[0].strip(), r[2].strip()) for r in rows] == [("12", "off"), ("12", "on")]
    assert rows[0][7].strip() == "1.00" and float(rows[1][7]) > 0


def test_run_summary_counts_the_sleeping_objects(tmp_path):
    # A scene with [sleep]: a box that starts at rest on the ground is asleep
    # after a second, and the run's summary line says so; without [sleep], no count.
    from shapematch_warp.run import run_scene
    from shapematch_warp.scene_file import parse_scene

    text = """
        [simulation]
        substeps = 2
        frames = 60
        [ground]
        [OPTIONAL]
        [[objects]]
        mesh = { primitive = "box", extents = [0.4, 0.4, 0.4] }
        position = [0, 0, 0.2]
        model = "rigid"
    """
    asleep = run_scene(parse_scene(text.replace("[OPTIONAL]", "[sleep]")), write=False)
    assert asleep.asleep == 1 and "1 objects, 1 asleep at the end" in asleep.line()
    awake = run_scene(parse_scene(text.replace("[OPTIONAL]", "")), write=False)
    assert awake.asleep is None and "asleep" not in awake.line()


def test_a_woken_object_measures_its_stillness_from_where_it_woke():
    # The sleep stages on their own: one object of 4 vertices, which has crept
    # 9 mm (under the sleep distance of 10 mm) when a moving neighbour marks it.
    # Its still time restarts, and so must the place it is measured from:
    # measured from where it was before, 2 mm more made it "moving" at once,
    # and in a pile each such object marked its own neighbours in turn. The
    # 1000-object scenes/pile.toml with [sleep] had 220 objects asleep at 10 s
    # that way, and all 1000 from 9 s on once marks restart the place too.
    h, distance = 1.0 / 240, 0.01
    start = np.zeros((4, 3), np.float32)
    start[:, 0] = np.arange(4)
    crept, on = np.array([0.009, 0.0, 0.0], np.float32), np.array([0.011, 0.0, 0.0], np.float32)
    vertex_start = wp.array([0, 4], dtype=wp.int32)
    x = wp.array(start + crept, dtype=wp.vec3)
    v = wp.zeros(4, dtype=wp.vec3)
    still_from = wp.array(start, dtype=wp.vec3)
    asleep = wp.zeros(1, dtype=wp.int32)
    still_time = wp.array([0.3], dtype=wp.float32)
    woken = wp.array([1], dtype=wp.int32)
    update = update_kernel(wp.float32)
    wp.launch(update, 1, [vertex_start, 0.5, 0, x, v, asleep, still_time, still_from, woken])
    assert still_time.numpy()[0] == 0.0 and woken.numpy()[0] == 0
    np.testing.assert_array_equal(still_from.numpy(), x.numpy())
    # 2 mm on from where it was marked (11 mm from where it was still before): still.
    x = wp.array(start + on, dtype=wp.vec3)
    lower = wp.zeros(1, dtype=wp.vec3f)
    measure = measure_kernel(wp.float32, SleepFeatures(collisions=False, accumulate64=True))
    inputs = [vertex_start, distance, 0.0, 0, h, x, v, asleep, 0, lower, lower, still_time, still_from, woken]
    wp.launch(measure, 1, inputs)
    assert still_time.numpy()[0] == pytest.approx(h), still_time.numpy()
    np.testing.assert_allclose(still_from.numpy(), start + crept, atol=1e-7)

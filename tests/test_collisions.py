"""Objects that touch: object-object contact and static colliders together."""

import itertools
from pathlib import Path

import numpy as np
import pytest
import reference as ref
import warp as wp
from penetration import penetration_depths

from shapematch_warp import Material, ModelBuilder, Solver
from shapematch_warp.meshes import make_primitive
from shapematch_warp.scene_file import parse_scene
from tools import rest

wp.config.log_level = wp.LOG_WARNING

SCENES = Path(__file__).resolve().parent.parent / "scenes"
THICKNESS = 0.01


def _slices(model):
    s = model.host_object_vertex_start
    return [slice(s[k], s[k + 1]) for k in range(model.object_count)]


@pytest.mark.parametrize("substeps", [8, 2])
def test_head_on_spheres_do_not_interpenetrate_and_keep_momentum(substeps):
    ball = make_primitive("icosphere", subdivisions=3, radius=0.5)
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    b.set_collisions(thickness=THICKNESS, restitution=1.0, friction=0.0)
    for sign in (-1.0, 1.0):
        b.add_object(ball.vertices, ball.faces, Material(model="quadratic", stiffness=2e4, beta=0.3),
                     position=(0.7 * sign, 0.0, 1.0), velocity=(-10.0 * sign, 0.0, 0.0))  # fmt: skip
    model = b.finalize("cpu")
    state, contacts = model.state(), model.contacts()
    solver = Solver(model, 1.0 / (60 * substeps))
    sa, sb = _slices(model)
    m = model.vertex_mass.numpy().astype(np.float64)
    worst = 0.0
    for _ in range(30 * substeps):  # 0.5 s
        solver.step(state, contacts)
        x = state.positions()
        worst = max(
            worst,
            penetration_depths(x[sa], x[sb], ball.faces).max(),
            penetration_depths(x[sb], x[sa], ball.faces).max(),
        )
    v = state.v.numpy().astype(np.float64)
    pa, pb = (m[sa] @ v[sa])[0], (m[sb] @ v[sb])[0]
    assert worst <= THICKNESS, worst
    # They bounced back (restitution 1): measured 9.5 of 10 kg m/s at 8
    # substeps, 7.6 at 2; the rest of the energy stays in the wobble.
    assert pa < -5.0 and pb > 5.0, (pa, pb)
    assert abs(pa + pb) <= 0.01 * 10.0, (pa, pb)  # momentum along the line of centres


def _small_pile(objects_per_kind=(3, 3, 2)):
    text = (SCENES / "pile.toml").read_text()
    for kind, n in zip(("ball", "cube", "pill"), objects_per_kind, strict=True):
        start = text.index(f'name = "{kind}"')
        a = text.index("count = [", start)
        b = text.index("]", a)
        text = text[:a] + f"count = [{n}, {n}, 2" + text[b:]
    return parse_scene(text, file="pile-small.toml", base_dir=SCENES)


def test_pile_stays_apart_at_every_frame():
    scene = _small_pile()
    assert 30 <= len(scene.objects) <= 60
    model = scene.build(device="cpu")
    solver = scene.make_solver(model)
    state, contacts = model.state(), model.contacts()
    slices = _slices(model)
    faces = model.object_faces
    boxes = [(c.position, c.size) for c in model.collider_specs]
    worst_share = 0.0
    for _frame in range(120):  # 2 s
        solver.advance(state, scene.simulation.substeps, contacts)
        x = state.positions()
        assert np.all(np.isfinite(x))
        deep = np.zeros(len(x), bool)
        lo = np.array([x[s].min(axis=0) for s in slices])
        hi = np.array([x[s].max(axis=0) for s in slices])
        for a, sa in enumerate(slices):
            for b, sb in enumerate(slices):
                if a != b and np.all(lo[a] <= hi[b]) and np.all(lo[b] <= hi[a]):
                    deep[sa] |= penetration_depths(x[sa], x[sb], faces[b]) > THICKNESS
        for center, half in boxes:
            deep |= np.min(half - np.abs(x - center), axis=1) > THICKNESS
        worst_share = max(worst_share, deep.mean())
    assert worst_share < 1e-3, worst_share
    # They piled up inside the container, on its floor.
    assert x[:, 2].min() > -THICKNESS
    assert np.abs(x[:, :2]).max() < 3.0 + THICKNESS


def _assert_still(x1, x2, v):
    """At rest: no creeping (positions moved < 5 mm over the watched second), no jitter (< 0.05 m/s)."""
    assert np.abs(x2 - x1).max() < rest.CREEP_LIMIT, np.abs(x2 - x1).max()
    assert np.abs(v).max() < rest.SPEED_LIMIT, np.abs(v).max()


@pytest.mark.parametrize("substeps", [2, 16])
def test_stack_of_boxes_comes_to_rest(substeps):
    _check_stack_at_rest(rest.box_stack(), substeps)


def test_jittered_stacks_come_to_rest_at_16_substeps():
    # Each box set off by up to 2 mm in x and y (python -m tools.rest: stack_jittered).
    for seed in (1, 2):
        _check_stack_at_rest(rest.box_stack(seed=seed, jitter=0.002), 16)


@pytest.mark.xfail(
    strict=True,
    reason="known: at 2 substeps 19 of 24 jittered stacks rest in the third second "
    "(seed 6: 31.7 mm, its soft upper boxes leaning up to 2 degrees after their landing and "
    "straightening slowly; docs/contact.md): the contact solver alone; with [sleep] "
    "all 8 rest (test_every_jittered_stack_sleeps_at_rest)",
)
def test_every_jittered_stack_comes_to_rest_at_2_substeps():
    for seed in range(1, 9):
        _check_stack_at_rest(rest.box_stack(seed=seed, jitter=0.002), 2)


@pytest.mark.parametrize("substeps", [2, 16])
def test_every_jittered_stack_sleeps_at_rest(substeps):
    # The same 8 stacks with [sleep] (kernels/sleep.py, the defaults): every box
    # still within 10 mm for half a second sleeps, so each stack rests, seed 6
    # at 2 substeps too, and stays a stack (measured: all asleep at 3 s, creep
    # 0.0 mm in the third second in all 16 runs).
    for seed in range(1, 9):
        state = _check_stack_at_rest(rest.box_stack(sleep=True, seed=seed, jitter=0.002), substeps)
        assert state.sleeping().all(), (seed, state.sleeping())


def _check_stack_at_rest(model, substeps: int):
    """Settles the stack (``tools/rest.py``); checks it at rest, still a stack, none sunk in.

    Returns the state at 3 s.
    """
    box = make_primitive("box", extents=[0.4, 0.4, 0.4], subdivisions=2)
    x1, x2, v, state = rest.settle_and_watch(model, substeps, threads=1)
    slices = _slices(model)
    _assert_still(x1, x2, v)
    # Still a stack: each box above the one below, none sunk into another.
    tops = [x2[s][:, 2].max() for s in slices]
    assert all(b > a + 0.3 for a, b in itertools.pairwise(tops)), tops
    for a in range(4):
        assert penetration_depths(x2[slices[a + 1]], x2[slices[a]], box.faces).max() <= THICKNESS
    return state


@pytest.mark.parametrize("substeps", [2, 16])
def test_pyramid_of_spheres_comes_to_rest(substeps):
    # 3 spheres free on the ground, each on a face, and one on top: with friction
    # 0.6 at their contacts it stands (rigid spheres need tan(β/2) = 0.33). With
    # the whole penetration pushed out in every pass (no PUSH_RELAXATION), it
    # crept 8.6 mm in the third second at 16 substeps, vmax 0.137 m/s.
    model = rest.sphere_pyramid()
    x1, x2, v, _ = rest.settle_and_watch(model, substeps)
    _assert_still(x1, x2, v)
    # Still a pyramid: the top sphere on the three, none sunk into another.
    slices = _slices(model)
    ball = rest.ball_mesh()
    centres = np.array([x2[s].mean(axis=0) for s in slices])
    assert centres[3, 2] > centres[:3, 2].max() + 0.2, centres
    for a in range(3):
        assert penetration_depths(x2[slices[3]], x2[slices[a]], ball.faces).max() <= THICKNESS
        assert penetration_depths(x2[slices[a]], x2[slices[3]], ball.faces).max() <= THICKNESS


@pytest.mark.parametrize("substeps", [2, 16])
def test_ball_on_a_pinned_slab_rolls_only_beyond_its_tipping_angle(substeps):
    # The 42-vertex sphere resting on a face tips over an edge of it beyond
    # 9.0-10.8 degrees. On a pinned slab the contact is an object pair's, with
    # rigid-body impulses through each contact point: it holds at 8 degrees and
    # rolls at 12 (measured: 0.0 / 0.0 mm in the third second at 2 / 16
    # substeps, and 349.5 / 133.9 mm). On the ground it rolls from 6 degrees
    # (docs/contact.md, known limits; `ball_on_slope` in python -m tools.rest).
    x1, x2, v, _ = rest.settle_and_watch(rest.ball_on_slab(8.0), substeps, threads=1)
    _assert_still(x1, x2, v)
    x1, x2, _v, _ = rest.settle_and_watch(rest.ball_on_slab(12.0), substeps, threads=1)
    assert np.abs(x2 - x1).max() > 0.05, np.abs(x2 - x1).max()


_ROCKS_ON_THE_GROUND = pytest.mark.xfail(
    strict=True,
    reason="known: the ground holds only the touching vertices, and an undamped sphere rocks on it "
    "(4.1 / 3.5 mm in the third second at 2 / 16 substeps, vmax 0.017 m/s; docs/contact.md, known limits)",
)


@pytest.mark.parametrize(
    "case", ["ball_undamped_slab", pytest.param("ball_undamped", marks=_ROCKS_ON_THE_GROUND)]
)
@pytest.mark.parametrize("substeps", [2, 16])
def test_a_lone_undamped_sphere_stays_still(case, substeps):
    # No damping: only the contact dissipates. On a face on a pinned slab (an object
    # pair's contact, with rigid-body impulses) the sphere stays put (measured 0.004 /
    # 0.012 mm in the third second at 2 / 16 substeps, vmax < 0.0001 m/s). On the
    # ground, whose contacts push and hold only the touching vertices, the fit spreads
    # each push over the sphere and nothing at the object level holds its rocking
    # (docs/contact.md, known limits); supported as a rigid body there (a warm-started
    # impulse per object through its ground contacts, docs/contact.md)
    # it measured 0.00 mm at both.
    x1, x2, v, _ = rest.settle_and_watch(rest.CASES[case].build(1, False), substeps, threads=1)
    assert np.abs(x2 - x1).max() < 1.0e-4, np.abs(x2 - x1).max()
    assert np.abs(v).max() < 1.0e-3, np.abs(v).max()


@pytest.mark.parametrize("substeps", [2, 16])
def test_pile_of_spheres_comes_to_rest(substeps):
    # 16 soft spheres in two and a half layers, each turned at random, dropped
    # into a 1 m x 1 m box of four static walls on the ground. One drop of a
    # chaotic pile (seed 1): 1.3 / 1.1 mm in the third second at 2 / 16
    # substeps, vmax 0.002 / 0.002 m/s. Not every drop rests (below).
    # Turned, not pole down: a sphere dropped on its pole vertex is balanced
    # on a point and tips onto a face when rounding sets it off. Pole down,
    # seed 1 at 16 substeps had a bottom sphere tip in the third second (a
    # 15° turn, 52.9 mm), which is that balance, not contact creep (now it
    # creeps 6.3 mm there, vmax 0.059 m/s; not traced).
    _check_pile_at_rest(rest.sphere_pile(turned=True), substeps)


@pytest.mark.xfail(
    strict=True,
    reason="known: at 2 substeps 5 of 8 drops of the pile rest in the third second "
    "(1.2-9.7 mm, python -m tools.rest; 80% over 256 drops): the contact solver alone; with [sleep] "
    "every drop rests (test_every_drop_of_the_pile_sleeps_at_rest)",
)
def test_every_drop_of_the_pile_comes_to_rest_at_2_substeps():
    # Seeds 1-8 of the pile above (jittered drop points), each within both limits.
    for seed in range(1, 9):
        _check_pile_at_rest(rest.sphere_pile(seed), 2)


@pytest.mark.parametrize("turned", [False, True], ids=["pole_down", "turned"])
@pytest.mark.parametrize("substeps", [2, pytest.param(16, marks=pytest.mark.slow)])
def test_every_drop_of_the_pile_sleeps_at_rest(substeps, turned):
    # The same 8 drops of each pile with [sleep] (kernels/sleep.py, the defaults):
    # every sphere that stays within 10 mm for half a second sleeps, and every
    # drop rests at 2 substeps as well, apart and inside its box (measured: all
    # asleep at 3 s in all 32 runs, creep 0.0-2.3 mm in the third second while
    # the last spheres fell asleep).
    for seed in range(1, 9):
        state = _check_pile_at_rest(rest.sphere_pile(seed, sleep=True, turned=turned), substeps)
        assert state.sleeping().all(), (seed, state.sleeping())


def _check_pile_at_rest(model, substeps: int):
    """Settles the pile (``tools/rest.py``); checks it apart, inside its box and at rest.

    Returns the state at 3 s.
    """
    ball = rest.ball_mesh()
    x1, x2, v, state = rest.settle_and_watch(model, substeps, threads=1)
    slices = _slices(model)
    # Apart, on the ground and inside the box.
    for a, b_ in itertools.permutations(range(len(slices)), 2):
        assert penetration_depths(x2[slices[a]], x2[slices[b_]], ball.faces).max() <= THICKNESS
    assert x2[:, 2].min() > -THICKNESS
    assert np.abs(x2[:, :2]).max() < 0.5 + THICKNESS
    _assert_still(x1, x2, v)
    return state


def test_projections_do_not_stiffen_the_material():
    # A collision substep makes `iterations` projections of alpha_k each,
    # 1 - (1 - alpha_k)^N = alpha: a stretched box released alone (nothing to
    # touch) springs back as with one projection. Measured at 8 substeps over
    # 40 substeps: 0.8 mm apart at 4 projections, against 39 mm with alpha in
    # every projection, for a swing of 85 mm.
    box = make_primitive("box", extents=[0.4, 0.4, 0.4], subdivisions=2)

    def extent(iterations):
        b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
        b.set_collisions(thickness=THICKNESS, iterations=iterations)
        b.add_object(box.vertices, box.faces, Material(model="linear", stiffness=3e4, beta=0.3, damping=0.0))
        model = b.finalize("cpu", precision="float64")
        state, contacts = model.state(), model.contacts()
        state.set_positions(state.positions() * np.array([1.3, 1.0, 1.0]))
        solver = Solver(model, 1.0 / 480)
        out = []
        for _ in range(40):
            solver.step(state, contacts)
            out.append(state.positions()[:, 0].max())
        return np.array(out)

    one, four = extent(1), extent(4)
    swing = one.max() - one.min()
    assert swing > 0.05, swing
    assert np.abs(four - one).max() < 0.05 * swing, (np.abs(four - one).max(), swing)


def _box_on_pinned_slab(tilt: float):
    """A soft 0.3 m box on a 2 m slab with every vertex pinned, both tilted by ``tilt`` [rad] about x.

    Friction 0.8. Returns the model (slab first) and the slab's unit normal.
    """
    slab = make_primitive("box", extents=[2.0, 2.0, 0.2], subdivisions=20)
    box = make_primitive("box", extents=[0.3, 0.3, 0.3], subdivisions=2)
    b = ModelBuilder()
    b.set_collisions(thickness=THICKNESS, restitution=0.0, friction=0.8)
    q = (np.sin(tilt / 2), 0.0, 0.0, np.cos(tilt / 2))
    b.add_object(slab.vertices, slab.faces, Material(model="rigid", stiffness=3e4), rotation=q,
                 pinned=np.arange(len(slab.vertices)))  # fmt: skip
    normal = np.array([0.0, -np.sin(tilt), np.cos(tilt)])
    b.add_object(box.vertices, box.faces, Material(model="linear", stiffness=3e4, beta=0.3, damping=3.0),
                 position=tuple(normal * (0.1 + 0.15 + 0.012)), rotation=q)  # fmt: skip
    return b.finalize("cpu"), normal


def test_pinned_object_holds_what_rests_on_it():
    # A slab with every vertex pinned is anchored: the contacts' rigid-body
    # impulses must not move it (they did: treated as a free body of its mass,
    # a pinned slab under a resting box sank at 67 mm/s at 2 substeps, the box
    # with it), and a box resting on it tilted by 20 degrees with friction 0.8
    # (> tan 20 degrees) stays put.
    model, normal = _box_on_pinned_slab(np.radians(20.0))
    slab_x, box_x = _slices(model)
    state, contacts = model.state(), model.contacts()
    x0 = state.positions()
    solver = Solver(model, 1.0 / 120)
    solver.advance(state, 120, contacts)  # 1 s to settle
    x1 = state.positions()
    solver.advance(state, 120, contacts)  # 1 s more
    x2 = state.positions()
    assert np.array_equal(x2[slab_x], x0[slab_x])
    # Resting on the slab, not through it, and not sliding (measured: 0.2 mm in the second second).
    height = (x2[box_x].mean(0) - x0[slab_x].mean(0)) @ normal
    assert 0.23 < height < 0.27, height
    assert np.abs(x2[box_x] - x1[box_x]).max() < 1e-3, np.abs(x2[box_x] - x1[box_x]).max()


def _landing_on_a_shared_slab(others: int) -> np.ndarray:
    """A rigid ball landing at 1 m/s on a pinned slab with ``others`` balls resting on it 0.1 m apart.

    Returns the landing ball's mean velocity after each of its first 3 substeps (2 a frame).
    """
    ball = rest.ball_mesh()
    q, height = rest._resting_on_face(ball.vertices, ball.faces)
    b = ModelBuilder()
    b.set_collisions(thickness=THICKNESS, restitution=0.0, friction=0.6)
    rigid = Material(model="rigid", stiffness=3e4)
    slab = make_primitive("box", extents=[3.6, 0.4, 0.2], subdivisions=8)
    b.add_object(slab.vertices, slab.faces, rigid, position=(1.6, 0.0, -0.1),
                 pinned=np.arange(len(slab.vertices)))  # fmt: skip
    b.add_object(ball.vertices, ball.faces, rigid, position=(0.0, 0.0, height + 1.2 * THICKNESS),
                 rotation=tuple(q), velocity=(0.3, 0.0, -1.0))  # fmt: skip
    for k in range(others):
        position = (0.4 * (k + 1), 0.0, height + 0.9 * THICKNESS)
        b.add_object(ball.vertices, ball.faces, rigid, position=position, rotation=tuple(q))
    model = b.finalize("cpu")
    state, contacts = model.state(), model.contacts()
    solver = Solver(model, 1.0 / 120, threads=1)
    landing = _slices(model)[1]
    out = []
    for _ in range(3):
        solver.step(state, contacts)
        out.append(state.v.numpy()[landing].astype(np.float64).mean(0))
    return np.array(out)


def test_a_pinned_object_shares_no_contact_between_its_pairs():
    # A pinned slab takes no rigid-body impulse, so its pairs with other objects
    # must not divide the impulses of a ball landing on it (they did: with 8
    # balls resting on the slab, 0.1 m away, the ball still approached at 0.69
    # m/s after its first substep, against 0.06 m/s with the slab to itself).
    # Measured now: at most 0.012 m/s apart over the 3 substeps (the vertices'
    # pushes still share the slab's long faces with the other balls' pairs).
    alone, shared = _landing_on_a_shared_slab(0), _landing_on_a_shared_slab(8)
    assert alone[0, 2] > -0.2, alone  # stopped (from -1 m/s)
    np.testing.assert_allclose(shared, alone, atol=0.03)


@pytest.mark.parametrize("substeps", [2, 16])
def test_contact_impulses_carry_a_resting_load(substeps):
    # A box at rest on an anchored slab tilted by 20 degrees (friction 0.8 >
    # tan 20 degrees). Over a substep the pairs' accumulated rigid-body
    # impulses must carry the box's weight: the normal ones its component
    # across the slope, the friction ones most of its pull down the slope,
    # pointing up it, every one within Coulomb's cone. Measured: normal 0.95 /
    # 1.01 of M g h cos 20 at 2 / 16 substeps, friction 0.86 / 0.79 of
    # M g h sin 20 (the vertices' own friction carries the rest).
    tilt = np.radians(20.0)
    model, _normal = _box_on_pinned_slab(tilt)
    uphill = np.array([0.0, np.cos(tilt), np.sin(tilt)])
    h = 1.0 / (60 * substeps)
    solver = Solver(model, h, threads=1)
    contacts = model.contacts()
    solver.advance(model.state(), 60 * substeps, contacts)  # 1 s to settle
    slab_x, box_x = _slices(model)
    weight = model.vertex_mass.numpy()[box_x].astype(np.float64).sum() * 9.81 * h
    imp = contacts.impulses
    n = imp.normal.numpy().astype(np.float64)
    t = imp.tangent.numpy().astype(np.float64)
    partner = imp.partner.numpy()
    on_box = np.zeros(len(n), dtype=bool)
    on_box[box_x] = partner[box_x] == 0  # the box's vertices in the slab
    on_slab = np.zeros(len(n), dtype=bool)
    on_slab[slab_x] = partner[slab_x] == 1  # the slab's vertices in the box (impulses on the slab)
    assert on_box.sum() > 0 and on_slab.sum() > 0
    across = n[on_box].sum() + n[on_slab].sum()
    along = t[on_box].sum(0) - t[on_slab].sum(0)
    assert abs(across / (weight * np.cos(tilt)) - 1.0) < 0.1, across / (weight * np.cos(tilt))
    assert along @ uphill > 0.5 * weight * np.sin(tilt), (along @ uphill) / (weight * np.sin(tilt))
    # Up the slope, not across it; out of the slope's plane only by the tilt of
    # the rims' two-sided normals (kernels/collide.py, TWO_SIDED). Measured: across
    # 0.001 / 0.034 of the total at 2 / 16 substeps, out of the plane 0.187 / 0.010.
    slab_normal = np.array([0.0, -np.sin(tilt), np.cos(tilt)])
    assert abs(along[0]) < 0.1 * np.linalg.norm(along), along
    assert abs(along @ slab_normal) < 0.25 * np.linalg.norm(along), along
    kept = partner >= 0
    assert np.all(np.linalg.norm(t[kept], axis=1) <= 0.8 * n[kept] * (1 + 1e-5) + 1e-12)


@pytest.mark.parametrize("substeps", [2, 8])
def test_an_inelastic_impact_does_not_bounce(substeps):
    # A rigid ball dropped from 2 to 20 cm onto an anchored slab with
    # restitution 0 lands, does not rise again and rests at the contact
    # thickness. When a pair restarted from its impact's impulses, the ball
    # rebounded 6.9 mm (8 substeps) and 7.7 mm (2), or hovered on the
    # re-applied impulse 5.6-6.3 mm above the contact band and never landed
    # (the 5.1 cm drop at 8 substeps, the 20.1 cm one at 2). Measured now:
    # rises <= 0.3 mm while it settles, rest within 0.5 mm of the thickness.
    ball = make_primitive("icosphere", subdivisions=2, radius=0.2)
    slab = make_primitive("box", extents=[1.0, 1.0, 0.2], subdivisions=4)
    for drop in (0.02, 0.051, 0.1, 0.201):
        b = ModelBuilder()
        b.set_collisions(thickness=THICKNESS, restitution=0.0, friction=0.5)
        b.add_object(slab.vertices, slab.faces, Material(model="rigid", stiffness=1e5),
                     position=(0.0, 0.0, 0.1), pinned=np.arange(len(slab.vertices)))  # fmt: skip
        b.add_object(ball.vertices, ball.faces, Material(model="rigid", stiffness=1e5),
                     position=(0.0, 0.0, 0.4 + THICKNESS + drop))  # fmt: skip
        model = b.finalize("cpu")
        state, contacts = model.state(), model.contacts()
        solver = Solver(model, 1.0 / (60 * substeps))
        ball_x = _slices(model)[1]
        low = []
        for _ in range(60 * substeps):  # 1 s
            solver.step(state, contacts)
            low.append(state.positions()[ball_x][:, 2].min())
        low = np.array(low)
        band = low < 0.2 + 1.5 * THICKNESS  # within the pairs' reach of the slab's top
        assert band.any(), (drop, low.min())
        after = low[int(np.argmax(band)) :]
        rise = (after - np.minimum.accumulate(after)).max()
        assert rise < 1e-3, (drop, rise)
        assert abs(low[-1] - (0.2 + THICKNESS)) < 1.5e-3, (drop, low[-1])


def test_impulses_restart_only_from_the_last_substep():
    # carry_impulses_kernel: an object whose pairs wrote impulses moves them to
    # the warm fields and clears its own; one whose warm entries are from the
    # substep before the last forgets them (a pair that let go and touches
    # again starts from zero, not from an old bounce).
    from shapematch_warp.kernels.collide import carry_impulses_kernel, make_impulses

    start = wp.array([0, 2, 3], dtype=wp.int32, device="cpu")
    imp = make_impulses(wp.float32, 3, 2, device="cpu")
    imp.normal.assign(np.array([1.0, 2.0, 3.0], dtype=np.float32))
    imp.tangent.assign(np.array([[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.3]], dtype=np.float32))
    imp.partner.assign(np.array([1, -1, 0], dtype=np.int32))
    imp.written.assign(np.array([1, 0], dtype=np.int32))  # object 1's entry was never written

    def carry():
        wp.launch(carry_impulses_kernel(wp.float32), dim=2, inputs=[start, 0, imp], device="cpu")

    carry()
    assert imp.warm_normal.numpy()[:2].tolist() == [1.0, 2.0]
    assert imp.warm_partner.numpy().tolist() == [1, -1, -1]
    assert np.allclose(imp.warm_tangent.numpy()[0], [0.1, 0.0, 0.0])
    assert imp.normal.numpy()[:2].tolist() == [0.0, 0.0] and imp.partner.numpy()[:2].tolist() == [-1, -1]
    assert imp.written.numpy().tolist() == [0, 0] and imp.warm.numpy().tolist() == [1, 0]
    carry()  # a substep without pairs: the warm entries are now too old
    assert imp.warm_partner.numpy().tolist() == [-1, -1, -1]
    assert imp.warm.numpy().tolist() == [0, 0]


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_object_motion_matches_numpy(precision):
    # The rigid motion the object-level contact response works with: centre of
    # mass, its velocity, ω = I⁻¹ L and I⁻¹, against NumPy, for a box spinning
    # away from the origin (float32 keeps offsets from a float64 origin).
    from shapematch_warp.kernels.collide import ContactFeatures, object_motion_kernel

    box = make_primitive("box", extents=[0.5, 0.3, 0.15], subdivisions=1)
    b = ModelBuilder()
    b.set_collisions(thickness=THICKNESS)
    b.add_object(box.vertices, box.faces, Material(model="linear"), position=(30.0, -20.0, 5.0),
                 rotation=(0.9, 0.1, -0.3, 0.2))  # fmt: skip
    model = b.finalize("cpu", precision=precision)
    state = model.state()
    m = model.vertex_mass.numpy().astype(np.float64)
    x = state.positions()
    c = m @ x / m.sum()
    V, w = np.array([0.3, -1.2, 2.0]), np.array([4.0, -1.5, 0.7])
    state.v.assign((V + np.cross(w, x - c)).astype(state.v.numpy().dtype))
    inertia = ref.inertia_about(m, x - c)

    kernel = object_motion_kernel(model.scalar, ContactFeatures(shards=1, accumulate64=True))
    out = [wp.zeros(1, dtype=wp.vec3d), wp.zeros(1, dtype=wp.vec3d), wp.zeros(1, dtype=wp.vec3d),
           wp.zeros(1, dtype=wp.mat33d)]  # fmt: skip
    count = wp.ones((1, 1), dtype=wp.float64)

    def launch(inv_mass):
        w = wp.array([inv_mass], dtype=wp.float64)
        inputs = [model.object_vertex_start, model.vertex_mass, 0, 1, w, count, state.x, state.v, *out]
        wp.launch(kernel, dim=1, inputs=inputs)
        return (a.numpy()[0] for a in out)

    # An anchored object (pinned vertices: inverse mass 0) neither moves nor turns under the impulses.
    _v, got_w, _c, got_iinv = launch(0.0)
    assert not np.any(got_iinv) and not np.any(got_w)
    got_v, got_w, got_c, got_iinv = launch(1.0 / m.sum())
    com = got_c + (state.origin.numpy()[0] if precision == "float32" else 0.0)
    # The kernel regularises I by 1e-6 of its trace: ω is the rigid one to 1e-5.
    reg = inertia + 1e-6 * np.trace(inertia) * np.eye(3)
    tol = 1e-5 if precision == "float32" else 1e-9
    np.testing.assert_allclose(com, c, atol=tol * 40)
    np.testing.assert_allclose(got_v, V, atol=tol * 10)
    np.testing.assert_allclose(got_iinv @ reg, np.eye(3), atol=tol)
    np.testing.assert_allclose(got_w, np.linalg.solve(reg, inertia @ w), rtol=tol * 10)
    np.testing.assert_allclose(got_w, w, rtol=1e-5)


@pytest.mark.parametrize("model", ["linear", "quadratic"])
def test_a_pile_of_very_soft_spheres_is_not_shot_apart(model):
    # Stiffness 300: the spheres sink deep into each other as they land. A push
    # is motion of the substep, so each is capped at max_push_speed x h
    # (kernels/collide.py). Uncapped, this pile reached 1330 m/s (linear) and
    # 1120 m/s (quadratic) within 0.72 s; capped at the default 1 m/s, 4.3 and
    # 4.2 m/s in 1 s (free fall onto the pile: about 2.1 m/s).
    soft = Material(model=model, stiffness=300.0, beta=0.3, damping=3.0)
    m = rest.sphere_pile(material=soft)
    state, contacts = m.state(), m.contacts()
    solver = Solver(m, 1.0 / (60 * 16), threads=1)
    for _ in range(60):
        solver.advance(state, 16, contacts)
        v = state.v.numpy()
        assert np.isfinite(v).all()
        assert np.abs(v).max() < 10.0, np.abs(v).max()
    # Above the ground, and none deeper than the thickness in a wall (the walls leave
    # their corners open: the softest spheres squeeze into those slots).
    x = state.positions()
    assert x[:, 2].min() > -THICKNESS
    for wall in m.collider_specs:  # axis-aligned boxes
        inside = np.all(np.abs(x - wall.position) < wall.size - THICKNESS, axis=1)
        assert not inside.any(), x[inside]


@pytest.mark.parametrize("speed", [0.0, -1.0, float("inf"), float("nan")])
def test_max_push_speed_must_be_positive_and_finite(speed):
    with pytest.raises(ValueError, match="max_push_speed"):
        ModelBuilder().set_collisions(max_push_speed=speed)


def test_a_state_and_its_contacts_resume_bit_for_bit_in_another_solver():
    # Contacts hold what object-object contact and sleep carry from one substep to
    # the next (the pairs' impulses and anchors, a sleeping object's bounds and
    # frame). A pile with [sleep] is stepped 140 substeps (6 of its 16 spheres
    # asleep, 14 with pairs), saved, and stepped 60 more (all fall asleep); the
    # saved copy, stepped by a new solver, ends where the first did, bit for bit.
    # Resumed with fresh contacts instead (the warm starts lost), it does not.
    model = rest.sphere_pile(1, sleep=True)
    h = 1.0 / 120
    first = Solver(model, h, threads=1)
    state, contacts = model.state(), model.contacts()
    first.advance(state, 140, contacts)
    saved, saved_contacts = model.state(), model.contacts()
    saved.assign(state)
    saved_contacts.assign(contacts)
    assert 0 < state.sleeping().sum() < 16 and saved_contacts.impulses.warm.numpy().any()
    first.advance(state, 60, contacts)
    first.close()

    second = Solver(model, h, threads=1)
    resumed = model.state()
    resumed.assign(saved)
    second.advance(resumed, 60, saved_contacts)
    np.testing.assert_array_equal(resumed.positions(), state.positions())
    np.testing.assert_array_equal(resumed.sleeping(), state.sleeping())

    fresh = model.state()
    fresh.assign(saved)
    second.advance(fresh, 60, model.contacts())
    assert not np.array_equal(fresh.positions(), state.positions())
    second.close()


def test_a_collision_model_needs_its_contacts():
    model = rest.box_stack()
    solver = Solver(model, 1.0 / 120, threads=1)
    with pytest.raises(ValueError, match=r"model\.contacts\(\)"):
        solver.advance(model.state(), 1)
    with pytest.raises(ValueError, match="accumulate64"):
        solver.advance(model.state(), 1, model.contacts(accumulate64=False))
    solver.close()

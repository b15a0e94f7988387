"""Rest stability: do resting contacts stay at rest? (``python -m tools.rest``)

Each case is built, settled for ``settle`` seconds and then watched for
``window`` seconds: its creep is the largest vertex displacement over the
window [m], its vmax the largest vertex speed at the end [m/s]. A case rests
when creep < 5 mm and vmax < 0.05 m/s, the limits of the rest tests in
``tests/test_collisions.py``, which build their scenes here. Creep of a pile
depends on how it fell, so the pile is dropped with ``seeds`` jitters.

Cases (SI units; collisions with thickness 10 mm, restitution 0):

- ``stack``: 5 soft boxes (0.4 m, linear, k 3e4, friction 0.8) on the ground;
  ``stack_jittered``: the same with each box set off at random by up to
  2 mm in x and y (seeded);
- ``pile``: 16 soft spheres (42-vertex icospheres of radius 0.15 m,
  quadratic, k 3e4, friction 0.6) dropped pole down in two and a half
  layers into a 1 m x 1 m box of four static walls; ``pile_turned``: the
  same, each sphere turned at random (seed 1 is the rest test's drop; the
  sleep tests drop ``pile`` seed 1);
- ``pyramid``: 4 such spheres, 3 free on the ground in a triangle, each set
  on a face (on its pole vertex, as ``make_primitive`` makes it, a lone
  sphere tips), and one on top. Rigid perfect spheres stand still if
  friction >= tan(β / 2) = 0.33 at the sphere contacts (β = 36.6°, the
  top-base line's angle from the vertical), and the case has 0.6;
- ``ball_on_slope``: one sphere resting on a face, gravity tilted by 6° (a
  6° slope, friction 0.6). The 42-vertex polyhedron tips over an edge of
  its face only beyond 9.0°, so it should stay put;
- ``ball_on_slab``: the same on a pinned rigid slab instead of the ground
  (an object pair's contact);
- ``box_on_slope``: a cube (0.3 m) on a 40° slope with friction 1: it tips
  at 45° and slides beyond tan⁻¹ 1 = 45°, so it should stay put;
- ``ball_undamped``: the sphere on a face on level ground with no material
  damping (only the contacts dissipate), ``ball_undamped_slab`` the same on
  the pinned slab: both should stay put.

A slope is a tilted gravity over the level ground: the same contact, with
no mesh ramp's own discretization in the way.
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shapematch_warp.args import int_at_least, int_list
from shapematch_warp.bench import provenance
from shapematch_warp.builder import Material, ModelBuilder, _rotation_matrix
from shapematch_warp.meshes import make_primitive
from shapematch_warp.model import Model
from shapematch_warp.solver import Solver

PROG = "python -m tools.rest"
THICKNESS = 0.01  # [m]
CREEP_LIMIT = 5.0e-3  # [m] over the window
SPEED_LIMIT = 0.05  # [m/s] at its end
BALL_RADIUS = 0.15  # [m]


def ball_mesh():
    """The rest cases' sphere: a 42-vertex icosphere of radius :data:`BALL_RADIUS`."""
    return make_primitive("icosphere", subdivisions=1, radius=BALL_RADIUS)


def _soft(model: str = "quadratic", damping: float = 3.0) -> Material:
    return Material(model=model, stiffness=3e4, beta=0.3, damping=damping)


def box_stack(sleep: bool = False, seed: int = 1, jitter: float = 0.0) -> Model:
    """5 soft boxes of 0.4 m stacked on the ground, a 2 x thickness gap between each.

    ``jitter`` [m]: each box is set off by up to that much in x and y, at random (seeded by ``seed``).
    """
    box = make_primitive("box", extents=[0.4, 0.4, 0.4], subdivisions=2)
    b = ModelBuilder()
    b.set_ground(0.0, 0.0, 0.8)
    b.set_collisions(thickness=THICKNESS, restitution=0.0, friction=0.8)
    if sleep:
        b.set_sleep()
    rng = np.random.default_rng(seed)
    for k in range(5):
        dx, dy = rng.uniform(-jitter, jitter, 2) if jitter > 0.0 else (0.0, 0.0)
        b.add_object(
            box.vertices, box.faces, _soft("linear"), position=(dx, dy, 0.2 + k * (0.4 + 2 * THICKNESS))
        )
    return b.finalize("cpu")


def sphere_pile(
    seed: int = 1,
    sleep: bool = False,
    material: Material | None = None,
    max_push_speed: float = 1.0,
    turned: bool = False,
) -> Model:
    """16 soft spheres in two and a half layers over a 1 m x 1 m box of four static walls on the ground.

    ``seed`` jitters each sphere's drop point by up to 2 cm in x and y; ``material`` replaces the
    spheres' (quadratic, k 3e4); ``max_push_speed``: see :class:`~shapematch_warp.model.Collisions`.
    The spheres fall pole down (as ``make_primitive`` makes them: on a vertex, a balance that
    tips), or with ``turned`` each turned at random (uniform rotations, seeded by ``seed``).
    """
    ball = ball_mesh()
    b = ModelBuilder()
    b.set_ground(0.0, 0.0, 0.6)
    b.set_collisions(thickness=THICKNESS, restitution=0.0, friction=0.6, max_push_speed=max_push_speed)
    if sleep:
        b.set_sleep(distance=0.01, time=0.5)
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            center, half = [0.0, 0.0, 0.5], [0.5, 0.5, 0.5]
            center[axis], half[axis] = 0.6 * sign, 0.1
            b.add_box_collider(center, half, restitution=0.0, friction=0.6)
    rng = np.random.default_rng(seed)
    positions = []
    for layer, (n, offset) in enumerate([(3, 0.0), (2, 0.16), (3, 0.0), (2, 0.16)]):
        for i, j in itertools.product(range(n), range(n)):
            jitter = rng.uniform(-0.02, 0.02, 2)
            positions.append((-0.33 + offset + 0.33 * i + jitter[0], -0.33 + offset + 0.33 * j + jitter[1],
                              0.17 + 0.32 * layer))  # fmt: skip
    turns = np.random.default_rng(1000 + seed)
    for p in positions[:16]:
        rotation = None
        if turned:
            q = turns.normal(size=4)
            rotation = tuple(q / np.linalg.norm(q))
        b.add_object(ball.vertices, ball.faces, material or _soft(), position=p, rotation=rotation)
    return b.finalize("cpu")


def sphere_pyramid(sleep: bool = False) -> Model:
    """3 soft spheres free on the ground, each on a face (centres 0.32 m apart), and a fourth on top."""
    ball = ball_mesh()
    b = ModelBuilder()
    b.set_ground(0.0, 0.0, 0.6)
    b.set_collisions(thickness=THICKNESS, restitution=0.0, friction=0.6)
    if sleep:
        b.set_sleep()
    spacing = 2 * BALL_RADIUS + 2 * THICKNESS
    ring = spacing / math.sqrt(3.0)
    # On a face: a sphere on its pole vertex is balanced on a point and tips.
    q, height = _resting_on_face(ball.vertices, ball.faces)
    for k in range(3):
        a = 2.0 * math.pi * k / 3.0
        position = (ring * math.cos(a), ring * math.sin(a), height)
        b.add_object(ball.vertices, ball.faces, _soft(), position=position, rotation=tuple(q))
    top = 0.15 + spacing * math.sqrt(2.0 / 3.0) + 0.02
    b.add_object(ball.vertices, ball.faces, _soft(), position=(0.0, 0.0, top))
    return b.finalize("cpu")


def _resting_on_face(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, float]:
    """(rotation (x, y, z, w), height): the lowest face of a convex mesh turned to face -z, set on z = 0."""
    v = np.asarray(vertices, dtype=np.float64)
    normals = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    n = normals[np.argmin(normals[:, 2])]
    down = np.array([0.0, 0.0, -1.0])
    axis = np.cross(n, down)
    s, c = np.linalg.norm(axis), float(np.dot(n, down))
    if s < 1e-12:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    else:
        half = 0.5 * math.atan2(s, c)
        q = np.array([*(math.sin(half) * axis / s), math.cos(half)])
    return q, float(-(v @ _rotation_matrix(q).T)[:, 2].min())


def on_slope(
    mesh,
    angle_deg: float,
    friction: float,
    model: str = "quadratic",
    sleep: bool = False,
    slab: bool = False,
    damping: float = 3.0,
) -> Model:
    """``mesh`` resting on a face on the level ground, gravity tilted by ``angle_deg`` about y (a slope).

    With ``slab``, on a pinned rigid slab (1.6 m x 1 m x 0.2 m, top at z = 0) instead of the
    ground: the contact is then an object pair's, and the mesh starts a thickness above it.
    ``damping`` [1/s]: the mesh's material damping (see :class:`~shapematch_warp.builder.Material`).
    """
    t = math.radians(angle_deg)
    b = ModelBuilder(gravity=(9.81 * math.sin(t), 0.0, -9.81 * math.cos(t)))
    lift = 0.0
    if slab:
        board = make_primitive("box", extents=[1.6, 1.0, 0.2], subdivisions=8)
        b.add_object(board.vertices, board.faces, Material(model="rigid", stiffness=3e4),
                     position=(0.4, 0.0, -0.1), pinned=np.arange(len(board.vertices)))  # fmt: skip
        lift = THICKNESS
    else:
        b.set_ground(0.0, 0.0, friction)
    b.set_collisions(thickness=THICKNESS, restitution=0.0, friction=friction)
    if sleep:
        b.set_sleep()
    q, height = _resting_on_face(mesh.vertices, mesh.faces)
    material = _soft(model, damping)
    b.add_object(mesh.vertices, mesh.faces, material, position=(0.0, 0.0, height + lift), rotation=tuple(q))
    return b.finalize("cpu")


def ball_on_slope(angle_deg: float = 6.0, sleep: bool = False, damping: float = 3.0) -> Model:
    """One soft sphere on one of its faces on a slope of ``angle_deg`` (friction 0.6; ``damping`` [1/s])."""
    return on_slope(ball_mesh(), angle_deg, 0.6, sleep=sleep, damping=damping)


def ball_on_slab(angle_deg: float = 6.0, sleep: bool = False, damping: float = 3.0) -> Model:
    """``ball_on_slope`` on a pinned rigid slab instead of the ground (``on_slope`` with ``slab``).

    The contact is then an object pair's: rigid-body impulses through each
    contact point, which resist the roll that the ground's vertex contacts
    do not (docs/contact.md, known limits).
    """
    return on_slope(ball_mesh(), angle_deg, 0.6, sleep=sleep, slab=True, damping=damping)


def box_on_slope(angle_deg: float = 40.0, sleep: bool = False) -> Model:
    """A soft cube of 0.3 m on a slope of ``angle_deg`` (friction 1)."""
    return on_slope(
        make_primitive("box", extents=[0.3, 0.3, 0.3], subdivisions=2), angle_deg, 1.0, "linear", sleep
    )


@dataclass(frozen=True)
class Case:
    """A rest case: ``build(seed, sleep)`` makes its model; ``seeded`` cases are run once per seed."""

    build: Callable[[int, bool], Model]
    seeded: bool = False


CASES: dict[str, Case] = {
    "stack": Case(lambda seed, sleep: box_stack(sleep)),
    "stack_jittered": Case(lambda seed, sleep: box_stack(sleep, seed, jitter=0.002), seeded=True),
    "pile": Case(lambda seed, sleep: sphere_pile(seed, sleep), seeded=True),
    "pile_turned": Case(lambda seed, sleep: sphere_pile(seed, sleep, turned=True), seeded=True),
    "pyramid": Case(lambda seed, sleep: sphere_pyramid(sleep)),
    "ball_on_slope": Case(lambda seed, sleep: ball_on_slope(sleep=sleep)),
    "ball_on_slab": Case(lambda seed, sleep: ball_on_slab(sleep=sleep)),
    "box_on_slope": Case(lambda seed, sleep: box_on_slope(sleep=sleep)),
    "ball_undamped": Case(lambda seed, sleep: ball_on_slope(0.0, sleep, damping=0.0)),
    "ball_undamped_slab": Case(lambda seed, sleep: ball_on_slab(0.0, sleep, damping=0.0)),
}


@dataclass(frozen=True)
class Rest:
    """One run: creep [m] over the window, vmax [m/s] at its end, the share of objects asleep at the end."""

    creep: float
    vmax: float
    asleep: float

    @property
    def rests(self) -> bool:
        return self.creep < CREEP_LIMIT and self.vmax < SPEED_LIMIT


def settle_and_watch(
    model: Model, substeps: int, settle: float = 2.0, window: float = 1.0, threads: int | None = None
):
    """Advances ``model`` at ``substeps`` per 60 Hz frame: ``settle`` seconds, then ``window`` more.

    Returns (positions after settling, positions at the end, velocities at the end, state), float64.
    """
    state, contacts = model.state(), model.contacts()
    solver = Solver(model, 1.0 / (60 * substeps), threads=threads)
    try:
        solver.advance(state, round(settle * 60 * substeps), contacts)
        x1 = state.positions()
        solver.advance(state, round(window * 60 * substeps), contacts)
    finally:
        solver.close()
    return x1, state.positions(), state.v.numpy().astype(np.float64), state


def measure(
    model: Model, substeps: int, settle: float = 2.0, window: float = 1.0, threads: int | None = None
) -> Rest:
    """Creep over the window, vmax at its end and the share asleep (see :func:`settle_and_watch`)."""
    x1, x2, v, state = settle_and_watch(model, substeps, settle, window, threads)
    asleep = float(state.sleeping().mean()) if model.sleep is not None else 0.0
    return Rest(float(np.abs(x2 - x1).max()), float(np.abs(v).max()), asleep)


@dataclass
class Row:
    """All runs of one case at one substep count."""

    case: str
    substeps: int
    runs: list[Rest]

    def cells(self, sleep: bool) -> list[str]:
        creep = [r.creep * 1e3 for r in self.runs]
        spread = f"{min(creep):.1f}"
        if len(creep) > 1:
            spread = f"{min(creep):.1f}–{max(creep):.1f} ({statistics.median(creep):.1f})"
        out = [
            self.case,
            str(self.substeps),
            f"{sum(r.rests for r in self.runs)} of {len(self.runs)}",
            spread,
            f"{max(r.vmax for r in self.runs):.3f}",
        ]
        if sleep:
            out.append(f"{min(r.asleep for r in self.runs):.0%}")
        return out


def markdown(rows: Sequence[Row], sleep: bool) -> str:
    head = ["case", "substeps", "at rest", "creep [mm] (median)", "vmax [m/s]"] + (
        ["asleep (least)"] if sleep else []
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row.cells(sleep)) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument(
        "--cases", default=",".join(CASES), help=f"comma-separated, of: {', '.join(CASES)} (default all)"
    )
    p.add_argument(
        "--substeps", type=int_list(), default=[2, 16], help="substeps per 60 Hz frame (default 2,16)"
    )
    p.add_argument(
        "--seeds", type=int, default=8, help="drops of the seeded cases (the pile), seeds 1..N (default 8)"
    )
    p.add_argument("--settle", type=float, default=2.0, help="seconds before the window (default 2)")
    p.add_argument("--window", type=float, default=1.0, help="seconds watched (default 1)")
    p.add_argument(
        "--sleep", action="store_true", help="run with [sleep] (defaults) and report the share asleep"
    )
    p.add_argument("--threads", type=int_at_least(1), default=1, help="CPU threads per run (default 1)")
    p.add_argument("--markdown", type=Path, help="also write the table to this file")
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    problems = [f"unknown case {c!r} (known: {', '.join(CASES)})" for c in unknown]
    if args.seeds < 1:
        problems.append(f"--seeds must be >= 1, got {args.seeds}")
    if not (args.settle >= 0 and args.window > 0 and math.isfinite(args.settle + args.window)):
        problems.append("--settle must be >= 0 and --window > 0")
    if args.markdown is not None and not args.markdown.resolve().parent.is_dir():
        problems.append(f"--markdown: folder {str(args.markdown.parent)!r} does not exist")
    if problems:
        print(f"{PROG}: error: {problems[0]}", file=sys.stderr)
        return 2
    rows = []
    for name in cases:
        case = CASES[name]
        seeds = range(1, args.seeds + 1) if case.seeded else [1]
        for n in args.substeps:
            runs = [
                measure(case.build(seed, args.sleep), n, args.settle, args.window, args.threads)
                for seed in seeds
            ]
            rows.append(Row(name, n, runs))
            print("| " + " | ".join(rows[-1].cells(args.sleep)) + " |", flush=True)
    table = markdown(rows, args.sleep)
    print()
    print(provenance(" ".join(["python -m tools.rest", *(argv if argv is not None else sys.argv[1:])])))
    print()
    print(table, end="")
    if args.markdown is not None:
        # Whole or not at all: written beside the target, then moved onto it.
        partial = args.markdown.with_name(args.markdown.name + ".partial")
        partial.write_text(table)
        partial.replace(args.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Pinned vertices: clamps by default (the fit follows them), points on request."""

import itertools

import numpy as np
import pytest

from shapematch_warp import Clusters, Material, ModelBuilder, Solver
from shapematch_warp.meshes import make_primitive
from shapematch_warp.rest_shape import PIN_DOMINANCE, pin_weight

BAR = make_primitive("box", extents=[2.0, 0.2, 0.2], subdivisions=[20, 2, 2])
END_FACE = np.flatnonzero(BAR.vertices[:, 0] < -0.99)  # the 9 vertices of one end face
TIP = BAR.vertices[:, 0] > 0.99


def _tip_sag(counts, pin: str, seconds: float = 3.0) -> list[float]:
    """Drop [m] of the free end face of 2 m bars pinned at the other end face, per cluster count."""
    b = ModelBuilder()
    for k, n in enumerate(counts):
        b.add_object(
            BAR.vertices, BAR.faces, Material(model="linear", stiffness=5e4, beta=0.0, damping=5.0),
            position=(0.0, 0.6 * k, 2.0), pinned=END_FACE, pin=pin,
            clusters=Clusters(count=(n, 1, 1)) if n > 1 else None,
        )  # fmt: skip
    model = b.finalize("cpu")
    solver = Solver(model, 1.0 / 480)
    state, contacts = model.state(), model.contacts()
    x0 = state.positions()
    solver.advance(state, round(seconds * 480), contacts)
    solver.close()
    x, starts = state.positions(), model.host_object_vertex_start
    return [float((x0[a:b][TIP, 2] - x[a:b][TIP, 2]).mean()) for a, b in itertools.pairwise(starts)]


def test_a_clamped_end_face_holds_a_cantilever_that_bends_more_with_more_clusters():
    # Each cluster is rigid (beta 0): the bar bends only where clusters overlap. Measured:
    # tip sag 0.000 / 0.002 / 0.023 / 1.22 m with 1 / 2 / 3 / 8 clusters; with point pins
    # the end face is a hinge and every bar swings down 1.1 to 1.8 m.
    clamp = _tip_sag([1, 2, 3, 8], "clamp")
    assert clamp[0] < 0.02, clamp
    assert all(b > a for a, b in itertools.pairwise(clamp)), clamp
    point = _tip_sag([1], "point")
    assert point[0] > 0.5, point


def test_the_pin_weight_makes_pins_outweigh_their_group():
    # An end face of 9 of the bar's 170 vertices: λ makes the pins PIN_DOMINANCE times the
    # free vertices in mass and in moment about the pins.
    q = BAR.vertices - BAR.vertices.mean(axis=0)
    m = np.ones(len(q))
    pins = np.zeros(len(q), dtype=bool)
    pins[END_FACE] = True
    lam = pin_weight(q, m, pins)
    qp = q[pins].mean(axis=0)
    moment = np.sum((q - qp) ** 2, axis=1)
    assert lam * pins.sum() >= PIN_DOMINANCE * (~pins).sum()
    assert lam * moment[pins].sum() >= PIN_DOMINANCE * moment[~pins].sum() * (1 - 1e-12)
    # One pin: a pivot, outweighing the rest in mass only; no pin, or all pinned: 1.
    one = np.zeros(len(q), dtype=bool)
    one[0] = True
    assert pin_weight(q, m, one) == pytest.approx(PIN_DOMINANCE * (len(q) - 1))
    assert pin_weight(q, m, np.zeros(len(q), dtype=bool)) == 1.0
    assert pin_weight(q, m, np.ones(len(q), dtype=bool)) == 1.0


def test_pin_mode_must_be_clamp_or_point():
    with pytest.raises(ValueError, match="pin must be one of"):
        ModelBuilder().add_object(BAR.vertices, BAR.faces, pinned=END_FACE, pin="hinge")

"""Stability at the extremes: every case of tools/extremes.py as a test.

Each case runs without NaN or inf, stays bounded, keeps every vertex on or
above the ground, and gains no energy beyond its start budget (see the
invariants in tools/extremes.py). Cases that fail because of a known engine
limitation are marked ``xfail(strict=True)`` with the measured figure, so
the suite documents the limitation and flags the day it is fixed. Every case
runs with both goal fits: the default and the paper's (``mueller2005``),
whose failures are the measured reason the default differs.
"""

from __future__ import annotations

import pytest

from tools import extremes


def _param(case, fit):
    issue = case.known_issue if fit == "conservative" else case.paper_issue
    marks = [pytest.mark.xfail(strict=True, reason=issue)] if issue else []
    return pytest.param(case, fit, id=f"{case.name}-{fit}", marks=marks)


@pytest.mark.parametrize(
    ("case", "fit"), [_param(c, fit) for fit in ("conservative", "mueller2005") for c in extremes.CASES]
)
def test_extreme_case(case, fit):
    """The case keeps every invariant (finite, bounded, above ground, no energy gain, no drift)."""
    result = extremes.run_case(case, fit)
    assert result.passed, f"{case.name} ({case.what}, fit {fit}): " + "; ".join(result.failures)

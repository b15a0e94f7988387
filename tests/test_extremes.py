"""Stability at the extremes: every case of tools/extremes.py as a test.

Each case runs without NaN or inf, stays bounded, keeps every vertex on or
above the ground, and gains no energy beyond its start budget (see the
invariants in tools/extremes.py). Cases that fail because of a known engine
limitation are marked ``xfail(strict=True)`` with the measured figure, so
the suite documents the limitation and flags the day it is fixed.
"""

from __future__ import annotations

import pytest

from tools import extremes


def _param(case):
    marks = []
    if case.known_issue:
        marks.append(pytest.mark.xfail(strict=True, reason=case.known_issue))
    return pytest.param(case, id=case.name, marks=marks)


@pytest.mark.parametrize("case", [_param(c) for c in extremes.CASES])
def test_extreme_case(case):
    """The case keeps every invariant (finite, bounded, above ground, no energy gain, no drift)."""
    result = extremes.run_case(case)
    assert result.passed, f"{case.name} ({case.what}): " + "; ".join(result.failures)

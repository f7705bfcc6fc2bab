"""aifnav/models/efe.py: the precision schedule (eq. precision), G and argmin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aifnav.models.efe import MODES, combine, iteration, precision, select


def test_precision_values():
    assert precision(0) == pytest.approx(0.08 + 2.92 / (1 + math.exp(6.0)), abs=1e-12)
    assert precision(0) == pytest.approx(0.0872, abs=1e-3)
    assert precision(10) == pytest.approx(0.08 + 2.92 / 2)
    assert precision(1000) == pytest.approx(3.0)
    assert precision(-1e6) == pytest.approx(0.08)
    vals = [precision(n) for n in range(30)]
    assert all(a < b for a, b in zip(vals[:-1], vals[1:], strict=True))


def test_the_schedule_keeps_its_pace_in_steps():
    # the paper: n + 1 every T_a = 32 steps; plans of 16 steps reach it in twice the decisions
    assert iteration(7, 32) == 7
    assert iteration(14, 16) == 7 and iteration(3, 16) == 1.5
    assert precision(iteration(14, 16)) == precision(7)


def test_combine_modes():
    ep = np.array([[1.0, 3.0], [0.0, 0.0]])  # candidate 0 is informative
    ex = np.array([[2.0, 2.0], [1.0, 1.0]])  # candidate 1 is closer to the goal
    g0 = combine(ep, ex, 0, "full")
    np.testing.assert_allclose(g0, [-2 + precision(0) * 2, precision(0) * 1], rtol=1e-6)
    assert select(g0) == 0  # early: epistemic dominates
    assert select(combine(ep, ex, 30, "full")) == 1  # late: extrinsic dominates
    np.testing.assert_allclose(combine(ep, ex, 5, "only-extrinsic"),
                               [precision(5) * 2, precision(5)], rtol=1e-6)
    np.testing.assert_allclose(combine(ep, ex, 5, "only-epistemic"), [-2.0, 0.0])
    assert select(combine(ep, ex, 0, "only-extrinsic")) == 1
    assert select(combine(ep, ex, 30, "only-epistemic")) == 0
    assert set(MODES) == {"full", "only-extrinsic", "only-epistemic"}


def test_combine_and_select_errors():
    with pytest.raises(ValueError, match="mode"):
        combine(np.zeros((2, 3)), np.zeros((2, 3)), 0, "greedy")
    with pytest.raises(ValueError, match="extrinsic"):
        combine(np.zeros((2, 3)), np.zeros((3, 3)), 0)
    assert select([np.nan, 2.0, 1.0]) == 2
    with pytest.raises(ValueError, match="G"):
        select([np.nan])

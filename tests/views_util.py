"""Thumbnail distances between a pose's view and its twins' views, for the aliased rooms' tests."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from aifnav.eval import belief as bl
from aifnav.sim import patterns as pt


def view_distances(room, twins: Callable) -> Callable:
    """A function of a pose: ``(len(twins(pose)),)`` ‖Δ‖² between its thumbnail
    (``eval.belief.thumbnail``) and each twin's, every pose rendered once."""
    cache: dict = {}

    def thumb(p):
        key = tuple(round(v, 6) for v in p)
        if key not in cache:
            cache[key] = bl.thumbnail(room.render(p))
        return cache[key]

    return lambda p: np.array([((thumb(p) - thumb(q)) ** 2).sum() for q in twins(p)])


def starts(setting: str, exploration: bool) -> list:
    """The start patterns of ``setting``'s Exp (or NoExp) cases, each once."""
    return [pt.pattern(c.start) for c in pt.CASE_SETS[setting][::3]
            if c.exploration == exploration]


def check_case_structure(setting: str, patterns: dict, first_pattern: int, first_case: int):
    """``setting`` keeps the paper's case structure: 9 patterns, 18 cases (3 starts × Exp/NoExp
    × 3 goals), half of them Exp, in its own room variant."""
    cases = pt.CASE_SETS[setting]
    assert sorted(patterns) == list(range(first_pattern, first_pattern + 9))
    assert [c.case_id for c in cases] == list(range(first_case, first_case + 18))
    assert pt.CASE_VARIANTS[setting] == setting
    assert sum(c.exploration for c in cases) == 9
    assert len({c.goal for c in cases}) == 3

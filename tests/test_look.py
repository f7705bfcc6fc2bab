"""aifnav.eval.look: the candidates go where they say, and the goal preference's twin distances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from worldmodel_util import tiny_engine

from aifnav.eval import look
from aifnav.eval.truth import rollout
from aifnav.sim import patterns as pt
from aifnav.sim.room import Room


@pytest.fixture(scope="module")
def room():
    with Room("aliased-square") as r:
        yield r


def test_the_look_ends_facing_into_the_nearest_signpost_niche_and_the_others_stay_out(room):
    start = pt.pattern(38).pose  # Aq-open: the nearest look is the south one
    cands = look.candidates(start, 64)
    assert {k: v.shape for k, v in cands.items()} == {k: (64, 2) for k in ("look", "turn",
                                                                           "wander")}
    end = rollout(room, start, cands["look"]).poses[-1]
    assert math.dist(end[:2], (2.35, look.LOOK_Y)) < 0.06
    assert abs(math.remainder(end[2] + math.pi / 2, 2 * math.pi)) < 0.1
    spin = rollout(room, start, cands["turn"]).poses
    assert np.allclose(spin[:, :2], start[:2], atol=0.02)  # in place, all the way round
    assert abs(math.remainder(spin[-1, 2] - start[2], 2 * math.pi)) < 0.1
    wander = rollout(room, start, cands["wander"])
    assert wander.onsets.sum() == 0 and wander.poses[:, 1].min() > 1.4  # > 0.8 m off the kerbs


def test_goal_twin_distances_compare_each_goal_with_its_three_twins(room):
    d = look.goal_twin_distances(room, tiny_engine())
    assert sorted(d) == list(pt.GOAL_PATTERNS_SQUARE)
    assert all(len(v) == 3 and all(x >= 0 for x in v) for v in d.values())

"""The signpost setting (issue 21, ``aliased-sign``): what makes exploring pay there, measured.

Thumbnail distances ‖Δ‖² (``eval.belief``, 12 × 16 × 3 in [0, 1]) between a pose's view and its
twin's (turned 180° about the room's centre). The belief bound weighs a frame by
exp(−‖Δ‖² / 2σ²), σ = 1: under 0.2 a view tells the halves apart by less than 0.1 nats, over 2
by a nat or more.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aifnav.eval import belief as bl
from aifnav.sim import patterns as pt
from aifnav.sim.layout import RECESS_X, ROOM_L, ROOM_W
from aifnav.sim.room import Room
from tests import views_util
from tests.views_util import view_distances

ALIKE = 0.2  # ‖Δ‖² under which two views count as the same to the bound
APART = 2.0  # ‖Δ‖² over which a view names its half


def twin(p):
    return (ROOM_W - p[0], ROOM_L - p[1], p[2] + math.pi)


@pytest.fixture(scope="module")
def room():
    with Room("aliased-sign", camera_hw=bl.RENDER_HW) as r:
        yield r


@pytest.fixture(scope="module")
def d2(room):
    """‖Δ‖² between a pose's view and its twin's."""
    dist = view_distances(room, lambda p: [twin(p)])
    return lambda p: float(dist(p)[0])


def starts(exploration: bool):
    return views_util.starts("aliased-sign", exploration)


def test_the_cases_keep_the_papers_structure():
    views_util.check_case_structure("aliased-sign", pt.PATTERNS_SIGN, 28, 55)
    assert {p.x for p in starts(True)} == {RECESS_X}  # every Exp start on the recesses' axis


def test_the_exp_starts_split_between_the_two_answers():
    """Two Exp starts are each other's twin (the same view): the goal recess (south) behind the
    one and ahead of the other, so a choice made on the view is wrong from one of them."""
    a, c, _ = starts(True)
    assert np.allclose(twin(a.pose)[:2], c.pose[:2])
    assert math.isclose(math.cos(twin(a.pose)[2] - c.yaw), 1.0)
    ahead = [math.cos(p.yaw - (-math.pi / 2)) for p in starts(True)]
    assert min(ahead) < -0.9 and max(ahead) > 0.9, ahead


def test_the_path_distance_cannot_choose_between_the_hypotheses(room):
    """From every Exp start the expected path distance to each goal (the bound's extrinsic
    term, heading folded in) is the same, within 0.15 m, whether the robot is where it is or at
    its twin."""
    free = room.free_grid(0.1, 0.04)  # the belief bound's floor (bounds.BeliefBound)
    for gid in pt.GOAL_PATTERNS_SIGN:
        cost = bl.GoalCost(free, 0.1, pt.pattern(gid).pose)
        for pat in starts(True):
            here, there = cost(np.array([pat.pose, twin(pat.pose)]))
            assert abs(here - there) < 0.15, (gid, pat.name, here, there)


def test_exp_starts_are_alike_to_their_twins_to_camera_and_lidar(room, d2):
    for pat in starts(True):
        assert d2(pat.pose) < ALIKE, (pat.name, d2(pat.pose))
        ranges = []
        for p in (pat.pose, twin(pat.pose)):
            room.reset(p)
            room.seed_lidar(3)
            ranges.append(room.scan().ranges)
        finite = np.isfinite(ranges[0]) & np.isfinite(ranges[1])
        assert finite.mean() > 0.5, pat.name
        assert np.abs(ranges[0] - ranges[1])[finite].max() < 0.01, pat.name


def test_the_signpost_is_seen_from_noexp_starts_and_from_no_exp_start_turning(d2):
    """The NoExp starts look into a niche from 1.2 m: the signpost, or the bare niche whose twin
    shows it. From an Exp start no turn in place shows it (nor the goal cue): the robot must
    go and look. The belief sums the evidence of every frame, so a turn's frames must say
    next to nothing: the niches' kerbs hide the mat (without them 0.14 a frame, 0.35 at
    most)."""
    for pat in starts(False):
        assert d2(pat.pose) > APART, (pat.name, d2(pat.pose))
    for pat in starts(True):
        turning = [d2((pat.x, pat.y, 2 * math.pi * k / 24)) for k in range(24)]
        assert max(turning) < 0.15 and np.mean(turning) < 0.03, (pat.name, np.round(turning, 2))


def test_the_recess_ahead_shows_which_it_is_only_up_close(d2):
    """Driving from an Exp start at the bare recess ahead, the view is its twin's (who drives at
    the goal recess) for the first metre; at the recess the goal cue, or its absence, shows."""
    mouth = (RECESS_X, 5.4)
    for pat in starts(True):
        yaw = math.atan2(mouth[1] - pat.y, mouth[0] - pat.x)
        for t in (0.15, 0.3, 0.45):
            p = (pat.x + t * (mouth[0] - pat.x), pat.y + t * (mouth[1] - pat.y), yaw)
            assert d2(p) < ALIKE, (pat.name, t, d2(p))
    assert d2((*mouth, math.pi / 2)) > APART  # looking into it


def test_every_goal_view_names_its_half(d2):
    for gid in pt.GOAL_PATTERNS_SIGN:
        assert d2(pt.pattern(gid).pose) > APART, (gid, d2(pt.pattern(gid).pose))

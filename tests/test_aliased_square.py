"""The square setting (issue 21, ``aliased-square``): four places alike, measured.

Thumbnail distances ‖Δ‖² (``eval.belief``, 12 × 16 × 3 in [0, 1]) between a pose's view and the
views of its three twins (turned by 90°, 180° and 270° about the square's centre). The belief
bound weighs a frame by exp(−‖Δ‖² / 2σ²), σ = 1, and sums the evidence of every frame: a view
under 0.05 from its twins' tells them apart by less than 0.03 nats, one over 2 by a nat or more.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aifnav.eval import belief as bl
from aifnav.sim import patterns as pt
from aifnav.sim.geodesic import GoalDistance
from aifnav.sim.layout import SQUARE, SQUARE_CENTRE, SQUARE_SIGN_X, items_for, turn, turn_pose
from aifnav.sim.room import Room
from tests import views_util
from tests.views_util import view_distances

ALIKE = 0.05  # ‖Δ‖² under which views count as the same to the bound (summed over 100 frames
# of a wandering robot, 2.5 nats at most)
APART = 2.0  # ‖Δ‖² over which a view names its place


def twins(p, k=(1, 2, 3)):
    return [turn_pose(p, n) for n in k]


@pytest.fixture(scope="module")
def room():
    with Room("aliased-square", camera_hw=bl.RENDER_HW) as r:
        yield r


@pytest.fixture(scope="module")
def d2(room):
    """(3,) ‖Δ‖² between a pose's view and each of its twins' views."""
    return view_distances(room, twins)


def starts(exploration: bool):
    return views_util.starts("aliased-square", exploration)


def test_the_cases_keep_the_papers_structure():
    views_util.check_case_structure("aliased-square", pt.PATTERNS_SQUARE, 37, 73)


def test_the_room_is_its_own_twin_turned_a_quarter():
    """Every colliding item has a twin a quarter turn away (the mats, the partition aside)."""
    items = [it for it in items_for("aliased-square") if it.kind not in ("sign", "partition")]
    have = {(it.kind, round(it.x, 6), round(it.y, 6)) for it in items}
    for it in items:
        t = turn(it, 1)
        assert (t.kind, round(t.x, 6), round(t.y, 6)) in have, it.name
    assert SQUARE == 4.7 and SQUARE_CENTRE == (2.35, 2.35)


def test_exp_starts_are_alike_to_their_three_twins_to_camera_and_lidar(room, d2):
    for pat in starts(True):
        assert d2(pat.pose).max() < ALIKE, (pat.name, d2(pat.pose))
        ranges = []
        for p in (pat.pose, *twins(pat.pose)):
            room.reset(p)
            room.seed_lidar(3)
            ranges.append(room.scan().ranges)
        assert np.isfinite(ranges).all(), pat.name  # walls all round within 12 m
        assert np.abs(np.asarray(ranges[1:]) - ranges[0]).max() < 0.01, pat.name


def test_no_turn_in_place_at_an_exp_start_shows_a_mat(d2):
    """The kerbs hide every mat from the middle of the square: a robot that does not go and
    look gathers nothing, however long it turns there."""
    for pat in starts(True):
        turning = np.array([d2((pat.x, pat.y, 2 * math.pi * k / 24)) for k in range(24)])
        assert turning.max() < ALIKE, (pat.name, turning.max())


def test_a_look_into_a_signpost_niche_names_the_place_only_up_close(d2):
    """Driving at a signpost niche from the centre, its mat shows only from within 0.8 m of the
    kerb (robot centre at y ≤ 1.5; the kerb's face at 0.66), and names the place at y = 1.0."""
    for y in (2.35, 2.0, 1.75):
        assert d2((SQUARE_SIGN_X, y, -math.pi / 2)).max() < ALIKE, y
    assert d2((SQUARE_SIGN_X, 1.0, -math.pi / 2)).min() > APART


def test_noexp_starts_and_goals_name_their_place(d2):
    for pat in starts(False):
        assert d2(pat.pose).min() > APART, (pat.name, d2(pat.pose))
    for gid in pt.GOAL_PATTERNS_SQUARE:
        assert d2(pt.pattern(gid).pose).min() > APART, (gid, d2(pt.pattern(gid).pose))


def test_a_look_is_a_short_detour_and_a_wrong_guess_a_long_one(room):
    """From every Exp start the nearest signpost look is 1.0–1.4 m away; via it the goal is at
    most 2.6 m further than directly. A blind guess drives to a goal niche (where a goal image
    was taken): wrong three times in four, and from a wrong goal niche the right one is at
    least 2.6 m further."""
    free = room.free_grid(0.1, 0.04)  # the belief bound's floor (bounds.BeliefBound)

    def path(a, b):
        return float(GoalDistance(free, 0.1, b).field[int(a[1] / 0.1), int(a[0] / 0.1)])

    looks = [(SQUARE_SIGN_X, 1.05, -math.pi / 2), *twins((SQUARE_SIGN_X, 1.05, -math.pi / 2))]
    niches = [pt.pattern(43).pose, *twins(pt.pattern(43).pose)]
    for pat in starts(True):
        near = min(path(pat.pose, look) for look in looks)
        assert 1.0 < near < 1.4, (pat.name, near)
        for gid in pt.GOAL_PATTERNS_SQUARE:
            goal = pt.pattern(gid).pose
            detour = min(path(pat.pose, look) + path(look, goal) for look in looks)
            assert detour - path(pat.pose, goal) < 2.65, (pat.name, gid)
            wrong = [path(n, goal) for n in niches if path(n, goal) > 0.5]
            assert len(wrong) == 3 and min(wrong) > 2.6, (pat.name, gid, wrong)


def test_the_setting_has_its_own_step_limit():
    """Only the square setting has its own step limit; --max-steps overrides every setting's."""
    from aifnav.eval.nav import MAX_STEPS, SETTINGS, max_steps_of

    assert "aliased-square" in SETTINGS
    assert max_steps_of("aliased-square") == 500
    assert {max_steps_of(s) for s in SETTINGS if s != "aliased-square"} == {MAX_STEPS}
    assert max_steps_of("aliased-square", 1000) == 1000 and max_steps_of("main", 400) == 400
    with pytest.raises(ValueError, match="max_steps must be ≥ 1, got 0"):
        max_steps_of("main", 0)

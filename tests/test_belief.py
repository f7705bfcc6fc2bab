"""The exploration bound (issue 21): the aliased room, the pose belief and its information gain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aifnav.eval import belief as bl
from aifnav.sim import patterns as pt
from aifnav.sim.layout import ROOM_L, ROOM_W
from aifnav.sim.room import Room


def twin(p):
    return (ROOM_W - p[0], ROOM_L - p[1], p[2] + math.pi)


def d2(a, b) -> float:
    return float(((bl.thumbnail(a) - bl.thumbnail(b)) ** 2).sum())


@pytest.fixture(scope="module")
def aliased():
    with Room("aliased") as room:
        yield room


def test_the_aliased_room_is_alike_from_twin_poses_but_for_the_cue(aliased):
    """Every aliased start sees what its twin (turned 180° about the centre) sees, to the camera
    and the LiDAR; every goal and every recess-facing start sees the cue, which its twin lacks."""
    room = aliased
    for pid, pat in pt.PATTERNS_ALIASED.items():
        a, b = room.render(pat.pose), room.render(twin(pat.pose))
        if pat.role == "wall":
            assert d2(a, b) < 0.5, (pid, d2(a, b))
            room.reset(pat.pose)
            room.seed_lidar(3)
            sa = room.scan().ranges
            room.reset(twin(pat.pose))
            room.seed_lidar(3)
            sb = room.scan().ranges
            finite = np.isfinite(sa) & np.isfinite(sb)
            assert finite.mean() > 0.5 and np.abs(sa - sb)[finite].max() < 0.01, pid
        else:
            assert d2(a, b) > 2.0, (pid, d2(a, b))
    # the main room is not symmetric: its twin poses look different
    with Room("main") as main:
        p = pt.PATTERNS[2].pose
        assert d2(main.render(p), main.render(twin(p))) > 2.0


def test_information_gain_counts_places_not_the_fine_pose():
    rng = np.random.default_rng(0)
    s, d = 4, 10
    same = np.tile(rng.random((1, s, d)), (8, 1, 1)).astype(np.float32)
    ok = np.ones((8, s), bool)
    two_places = np.array([0] * 4 + [1] * 4)
    # two places that predict the same views: nothing to learn
    assert np.allclose(bl.information_gain(same, ok, 0.5, two_places), 0.0, atol=1e-6)
    # the places' views part at the third step: log 2 from there on, nothing before
    apart = same.copy()
    apart[4:, 2:] += 3.0
    gain = bl.information_gain(apart, ok, 0.5, two_places)
    assert np.allclose(gain[:2], 0.0, atol=1e-6) and np.allclose(gain[2:], math.log(2), atol=1e-3)
    # one place whose particles see slightly different views: the fine pose is not a place
    fine = same + rng.normal(0, 0.3, same.shape).astype(np.float32)
    assert np.allclose(bl.information_gain(fine, ok, 0.5, np.zeros(8, int)), 0.0, atol=1e-6)
    # places are chained by proximity: a near twin joins, one across the room does not
    poses = np.array([[1.0, 1.0, 0.0], [1.3, 1.0, 0.1], [3.7, 5.3, math.pi]])
    assert bl.places(poses).tolist() == [0, 0, 2]


@pytest.fixture(scope="module")
def lattice(tmp_path_factory):
    # a band across the room's middle that holds the aliased start and its twin, symmetric
    # about the centre, at 0.1 m (the only spacing whose grid is its own twin in a 4.7 × 6.3 m
    # room: a coarser one favours one half of a twin pair); five rows, 0.15 m or more either
    # side of both poses (y 3.1 and 3.2), as every cell is 12 renders: the setup's whole cost
    return bl.ViewLattice.build("aliased", res=0.1, n_yaw=12, region=(0.9, 2.9, 3.8, 3.4),
                                cache=tmp_path_factory.mktemp("lattice"))


def _mass(belief, xy) -> float:
    p, w = belief.particles, belief.weights
    return float(w[np.hypot(p[:, 0] - xy[0], p[:, 1] - xy[1]) < 0.5].sum())


def test_an_aliased_start_holds_both_halves_until_a_recess_is_seen(aliased, lattice):
    """From an aliased start the belief keeps the robot's half and its twin; turning to see a
    recess settles it, and that turn is what the information gain values most."""
    room = aliased
    start = pt.PATTERNS_ALIASED[20].pose  # Aa-west: facing the west desks
    room.reset(start)
    belief = bl.PoseBelief(lattice, n=2000, seed=0)
    for _ in range(3):
        belief.observe(room.odom, room.render())
    truth, other = _mass(belief, start), _mass(belief, twin(start))
    assert truth > 0.1 and other > 0.1 and truth + other > 0.9, (truth, other)
    still = np.zeros((64, 2))
    turn = np.tile([0.0, -0.5], (64, 1))  # clockwise: to face north, the bare recess
    cost = bl.GoalCost(room.free_grid(0.1), 0.1, pt.PATTERNS_ALIASED[25].pose)
    epi, ext = bl.candidate_terms(belief, np.stack([still, turn]), 0, cost, k=32)
    assert epi.shape == ext.shape == (2, 64)
    # seeing the bare recess settles which half; standing still shows only the view the
    # belief has already seen: nothing
    assert epi[1, -1] > 0.15 and epi[0].max() < 0.02, (epi[0].max(), epi[1, -1])
    for _ in range(20):
        room.step(0.0, -0.5)
        belief.observe(room.odom, room.render())
    assert _mass(belief, room.pose) > 0.9
    pose, mass = belief.mode()
    assert math.hypot(pose[0] - room.pose[0], pose[1] - room.pose[1]) < 0.3 and mass > 0.9

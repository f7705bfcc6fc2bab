"""The turn-then-drive candidates (aifnav/models/policy/repertoire.py) and their method field."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aifnav import presets
from aifnav.method import resolve
from aifnav.models import clearance
from aifnav.models.policy.repertoire import DRIVE_SPEED, turn_then_drive


@pytest.mark.parametrize("deg", [10.0, -45.0, 90.0, -135.0, 180.0])
def test_each_turns_in_place_to_its_heading_then_drives_straight(deg):
    past = np.array([[0.1, 0.2], [0.2, -0.1]], np.float32)
    (c,) = turn_then_drive(past, [deg], presets.T_F)
    assert c.shape == (2 + presets.T_F, 2) and np.array_equal(c[:2], past)
    fut = c[2:]
    assert (np.abs(fut[:, 0]) <= presets.MAX_LINEAR).all()
    assert (np.abs(fut[:, 1]) <= presets.MAX_ANGULAR).all()
    turning = fut[:, 1] != 0
    assert not (turning & (fut[:, 0] != 0)).any()  # in place: no translation while it turns
    last_turn = np.flatnonzero(turning).max()
    assert (fut[last_turn + 1:, 0] == np.float32(DRIVE_SPEED)).all()
    pose = clearance.rollout(fut[None])[0]
    assert math.degrees(pose[last_turn, 2]) == pytest.approx(deg, abs=1e-4)
    end = pose[-1]  # straight on along the new heading
    off = math.atan2(end[1], end[0]) - math.radians(deg)
    assert abs(math.remainder(off, 2 * math.pi)) < 1e-5


@pytest.mark.parametrize("bad", [0.0, 181.0, -400.0, float("nan"), float("inf")])
def test_a_turn_out_of_range_is_refused_naming_the_field(bad):
    with pytest.raises(ValueError, match=r"turns"):
        resolve("outcome-range", overrides={"sampling": {"turns": [90.0, bad]}})


def test_no_turns_leaves_every_recorded_method_digest_as_it_was():
    # the digests results/ recorded before the field existed (results/fleet-default,
    # results/nav/honest): a field at its default must not rename them
    assert resolve("outcome-higher-kl").label() == "outcome-higher-kl@38a3444e"
    turned = resolve("outcome-higher-kl", overrides={"sampling": {"turns": [180.0]}})
    assert turned.digest() != resolve("outcome-higher-kl").digest()

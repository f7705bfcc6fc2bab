"""A plan a fault cut is resumed when everything is back (services/selector/resume.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from test_selector import _img, _wait, net  # noqa: F401 - net is the fixture

from aifnav import protocol
from services.selector import resume
from services.selector.service import Selector, SelectorConfig


def test_the_rest_of_a_plan_only_where_it_was_cut_and_soon():
    a = np.arange(64, dtype=np.float32).reshape(32, 2)
    here = (1.0, 2.0, 0.5)
    rest, _ = resume.remainder(a, 4, 14, 1.0, here, here)  # 10 of its actions ran
    assert np.array_equal(rest, a[10:])
    assert resume.remainder(a, 4, 14, resume.RESUME_S + 0.1, here, here)[0] is None
    b = np.zeros((32, 2), np.float32)  # a plan standing still: any motion was not its own
    assert resume.remainder(b, 4, 14, 1.0, here, (1.03, 2.0, 0.5))[0] is None  # pushed 3 cm
    assert resume.remainder(b, 4, 14, 1.0, here, (1.0, 2.0, 0.55))[0] is None  # turned
    c = np.tile(np.float32([0.3, 0.5]), (32, 1))  # on it went along the plan, then stopped
    ahead = resume._along(c[10:], here, 0.2)[10]  # 2.5 steps on: the base's 0.5 s timeout
    rest, _ = resume.remainder(c, 4, 14, 1.0, here, tuple(ahead))
    assert len(rest) == 22 - 3  # from the first step after where it stands
    assert resume.remainder(c, 4, 14, 1.0, here, (1.1, 2.0, 0.5))[0] is None  # off the path
    assert resume.remainder(a, 4, 14, 1.0, here, (1.0, 2.0, 0.5 + 2 * np.pi))[0] is not None
    assert resume.remainder(a, 4, 35, 1.0, here, here)[0] is None  # one step left
    assert resume.remainder(a, None, None, 1.0, None, here)[0] is None  # it never ran


def _obs(b, step, plan_id="", x=0.5, lockstep=False):
    b.put(protocol.key_obs(), protocol.Observation(
        episode=0, step=step, stamp=time.time(), image=_img(step),
        odom=protocol.Pose2D(x=x, y=0.0, yaw=0.0), action=(0.1, 0.0), plan_id=plan_id,
        lockstep=lockstep).encode())


def _cut_by_a_lost_world_model(b, stand, plans, lockstep=False, moved=0.0):
    """The first plan runs 10 steps, the world model vanishes (the selector stops the robot),
    the robot stands (or was pushed ``moved`` m), the world model comes back."""
    stand.start_policy()
    stand.start_worldmodel()
    time.sleep(0.3)
    b.put(protocol.key_goal(), protocol.Goal(image=_img(5)).encode())
    _obs(b, 0, lockstep=lockstep)
    first = _wait(lambda: plans and plans[0])
    for k in range(1, 11):
        _obs(b, k, first.plan_id, lockstep=lockstep)
    stand.stop_worldmodel()
    stop = _wait(lambda: len(plans) > 1 and plans[1])
    assert stop.plan_id.startswith("stop")
    _obs(b, 11, stop.plan_id, x=0.5 + moved, lockstep=lockstep)
    asked = len(stand.efe_requests)
    t0 = time.monotonic()
    stand.start_worldmodel()
    third = _wait(lambda: len(plans) > 2 and plans[2])
    return first, third, asked, time.monotonic() - t0


def test_a_plan_cut_by_a_lost_service_goes_on_at_once_when_it_is_back(net):  # noqa: F811
    a, b, stand, plans = net
    sel = Selector(a, SelectorConfig()).start()
    try:
        first, third, asked, took = _cut_by_a_lost_world_model(b, stand, plans)
        assert len(third.actions) == 22, (len(third.actions), [p.plan_id for p in plans])
        assert np.array_equal(third.actions, first.actions[10:])  # 10 of 32 ran
        assert third.after == "" and len(stand.efe_requests) == asked  # no decision for it
        assert took < 1.0
        assert "resumed" in _wait(lambda: "resumed" in (r := sel.report).reason and r).reason
    finally:
        sel.close()


@pytest.mark.parametrize("lockstep, moved", [(False, 0.1), (True, 0.0)],
                         ids=["pushed", "lockstep"])
def test_no_resume_when_the_robot_moved_or_in_lockstep(net, lockstep, moved):  # noqa: F811
    a, b, stand, plans = net
    sel = Selector(a, SelectorConfig()).start()
    try:
        first, third, asked, _ = _cut_by_a_lost_world_model(b, stand, plans, lockstep, moved)
        assert len(third.actions) == 32 and len(stand.efe_requests) > asked  # decided afresh
    finally:
        sel.close()

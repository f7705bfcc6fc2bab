"""Issue 23 item 6: the heartbeat vouches for the plan it names, not for any plan of the episode;
a plan nobody sent stops within 0.3 s, and no plan drives longer than twice the method's plan."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
import test_bridge_sim
from conftest import Heartbeats
from test_bridge_ros2 import _first_zero_after, _moving, _ready, _stopped, robot_and_bridge
from test_bridge_sim import FREE, _put, _reset, _state

from aifnav import presets, protocol
from services.robot_bridge.player import PlanPlayer

sim_net = test_bridge_sim.sim_net  # the sim bridge fixture, lockstep and real time


def _steps(n: int, v: float = 0.1, w: float = 0.0) -> np.ndarray:
    return np.tile([[v, w]], (n, 1)).astype(np.float32)


def test_a_plan_plays_only_while_the_heartbeat_names_it_or_the_plan_queued_behind_it():
    """The player's rule, on two clocks: this player's (arrival) and the selector's (stamps)."""
    p = PlanPlayer(lease_s=0.3)
    assert p.load("a", _steps(50), 0.2, start=10.0, stamp=100.0) is False
    assert p.renew(10.05, "a", 100.05) == "" and p.due(10.1)[0] == "a"
    # b planned while a runs, queued behind it: a heartbeat naming b vouches for a too
    assert p.load("b", _steps(5), 0.2, start=10.2, after="a", stamp=100.2) is True
    assert p.renew(10.25, "b", 100.25) == "" and p.due(10.3)[0] == "a"
    # the heartbeat (express) overtakes its plan: a name not here yet is waited for
    assert p.renew(10.35, "c", 100.35) == "" and p.plan_id == "a"
    assert p.load("c", _steps(50), 0.2, start=10.4, stamp=100.3) is False
    assert p.due(10.4)[0] == "c"
    # a plan the selector never sent: it may play until a heartbeat made after it comes
    assert p.load("forged", _steps(50, 0.3), 0.2, start=10.5, stamp=100.5) is False
    assert p.renew(10.52, "c", 100.52) == ""  # made a moment after it: may not know it yet
    assert p.renew(10.6, "c", 100.6) == "forged" and p.due(10.6) is None
    assert p.disowned == 1 and p.lapsed == 0
    # one stamped before the latest heartbeat (a replay) is refused: what plays goes on
    p.load("d", _steps(50), 0.2, start=10.7, stamp=100.7)
    assert p.renew(10.75, "d", 100.75) == ""
    assert p.load("old", _steps(50, 0.3), 0.2, start=10.8, stamp=50.0) is None
    assert p.plan_id == "d" and p.disowned == 2
    # one stamped in the future plays one lease at most
    assert p.load("future", _steps(50, 0.3), 0.2, start=10.9, stamp=1e12) is False
    assert p.renew(11.0, "d", 101.0) == "" and p.check(11.19) == ""
    assert p.check(11.21) == "future" and not p.active
    # a name that never arrives: what plays stops a lease after it was first named
    p.load("e", _steps(50), 0.2, start=12.0, stamp=102.0)
    assert p.renew(12.05, "e", 102.05) == "" and p.renew(12.1, "z", 102.1) == ""
    assert p.renew(12.35, "z", 102.35) == "" and p.renew(12.45, "z", 102.45) == "e"
    # the selector has no plan ('', its stop plan sent): nothing plays
    p.load("f", _steps(50), 0.2, start=13.0, stamp=103.0)
    assert p.renew(13.1, "", 103.1) == "f"
    # no heartbeat at all: the lease alone rules (lockstep freezes, the plan is kept)
    q = PlanPlayer(lease_s=0.3, lockstep=True)
    q.load("x", _steps(5), 0.2, start=0.0, stamp=1.0)
    assert q.check(5.0) == "" and q.plan_id == "x" and not q.leased(5.0)


def test_no_legitimate_plan_is_longer_than_the_cap_and_the_cap_is_twice_the_plan():
    assert protocol.MAX_PLAN_S == pytest.approx(2 * presets.T_A * presets.DT) == 12.8
    # the longest a method may execute (planning.execute <= T_F) fits exactly
    protocol.Plan(plan_id="p", actions=np.zeros((presets.T_F, 2)), dt=presets.DT)
    with pytest.raises(ValueError, match=r"actions: 65 steps x dt 0.2 s = 13.0 s exceeds the cap"):
        protocol.Plan(plan_id="p", actions=np.zeros((presets.T_F + 1, 2)), dt=presets.DT)


def test_a_plan_the_heartbeat_does_not_name_stops_within_0_3_s_in_the_sim(sim_net, caplog):
    bridge, b, obs, lockstep = sim_net
    if lockstep:
        pytest.skip("lockstep plays plans as fast as it can: wall time is no measure there")
    _reset(b, FREE)
    with Heartbeats(b, episode=1, plan_id="legit"):  # the selector's last plan is "legit"
        _put(b, protocol.Plan(plan_id="legit", episode=1, actions=_steps(50)))
        _until(lambda: bridge.player.plan_id == "legit",
               what=lambda: f"legit playing (lapsed {bridge.player.lapsed}, disowned "
                            f"{bridge.player.disowned}, named {bridge.player.named!r})")
        # a replay (stamped before the latest heartbeat) is refused; the selector's plan goes on
        b.put(protocol.key_plan(), protocol.Plan(plan_id="replayed", episode=1,
                                                 actions=_steps(50, 0.3, 1.0),
                                                 stamp=time.time() - 5).encode())
        time.sleep(0.3)
        assert bridge.player.plan_id == "legit"
        assert any("refused plan replayed" in r.message and "'legit'" in r.message
                   for r in caplog.records)
        # a forged plan stamped now replaces it, and is dropped at the next heartbeat
        t0 = time.monotonic()
        b.put(protocol.key_plan(), protocol.Plan(plan_id="forged", episode=1,
                                                 actions=_steps(50, 0.3, 1.0),
                                                 stamp=time.time()).encode())
        seen = False
        while time.monotonic() - t0 < 2.0:
            pid = bridge.player.plan_id
            seen = seen or pid == "forged"
            if seen and pid != "forged":
                break
            time.sleep(0.002)
        t_drop = time.monotonic() - t0
        assert seen and t_drop < 0.3, f"forged plan played {t_drop:.2f} s"
        _until(lambda: _state(b).last_cmd == (0.0, 0.0), 0.5)
        assert not _state(b).plan_active
    ran = [o for o in obs if o.plan_id == "forged"]
    assert len(ran) <= 2  # at most the 0.2 s steps begun within 0.3 s
    assert any("plan forged dropped" in r.message and "'legit'" in r.message
               for r in caplog.records)


def test_a_plan_over_the_cap_is_refused_naming_the_field(sim_net, caplog):
    bridge, b, obs, lockstep = sim_net
    _reset(b, FREE)
    raw = msgpack.unpackb(protocol.Plan(plan_id="long", episode=1, actions=_steps(1)).encode())
    raw["actions"] = protocol._array_out(_steps(presets.T_F + 1))  # 13 s of plan
    with Heartbeats(b, episode=1):
        b.put(protocol.key_plan(), msgpack.packb(raw))
        time.sleep(0.5)
    assert not _state(b).plan_active
    bad = [r.message for r in caplog.records if "dropped malformed plan" in r.message]
    assert bad and "actions" in bad[0] and "exceeds the cap 12.8 s" in bad[0]


def test_a_plan_the_heartbeat_does_not_name_stops_the_robot_within_0_3_s(endpoint, caplog):
    """On the robot: cmd_vel at 20 Hz, so the stop reaches the base, not a sim step."""
    with robot_and_bridge(endpoint) as (bot, bridge, user):
        _ready(bot, user)
        with Heartbeats(user, episode=0, plan_id="p1"):  # the selector's plan is p1
            _moving(bot, user, 0.25)  # p1
            t0 = time.monotonic()
            user.put(protocol.key_plan(), protocol.Plan(
                plan_id="forged", actions=_steps(50, 0.2, 0.5), stamp=time.time()).encode())
            _stopped(bot, t0)
            assert _first_zero_after(bot, t0) < 0.3
        assert bridge.player.disowned == 1 and bridge.player.lapsed == 0
        assert any("plan forged dropped" in r.message and "'p1'" in r.message
                   for r in caplog.records)


def _until(pred, timeout: float = 5.0, what=lambda: "") -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out: {what()}"
        time.sleep(0.01)

"""Issue 23 item 1: one stray observation never stops planning; the episode is the bridge's.

A real sim bridge and a real selector on one peer, stand-in policy and world model (the ones of
``test_selector``) on the other, over real Zenoh on 127.0.0.1."""

from __future__ import annotations

import logging
import threading
import time

import pytest
import test_selector
from test_bridge_sim import FREE
from test_selector import StandIns, _img, _obs, _report, _wait

from aifnav import presets, protocol
from aifnav.method import resolve
from services.robot_bridge.service import Bridge, BridgeConfig
from services.robot_bridge.sim import SimBackend
from services.selector.service import Selector, SelectorConfig

net = test_selector.net  # the selector's fixture: stand-ins and a bridge token on the other peer


@pytest.fixture(params=[True, False], ids=["lockstep", "realtime"])
def stack(request, zenoh_pair):
    """(bridge, selector, b, played): ``played`` lists (monotonic time, observation) of the
    bridge's stream as ``b`` receives it."""
    a, b, _ = zenoh_pair
    stand = StandIns(b)
    stand.start_policy()
    # decisions of 0.3 s: in lockstep the bridge's time stands still while one is made
    stand.start_worldmodel(delay=0.3)
    played: list[tuple[float, protocol.Observation]] = []
    lock = threading.Lock()

    def on_obs(s):
        o = protocol.decode(protocol.Observation, s.payload.to_bytes())
        with lock:
            played.append((time.monotonic(), o))

    b.declare_subscriber(protocol.key_obs(), on_obs)
    # short plans (0.8 s on a running clock), so a new one is due well within 2 s
    method = resolve(overrides={"planning": {"execute": 4}})
    sel = Selector(a, SelectorConfig(method=method)).start()
    backend = SimBackend(start=FREE, render=False)
    bridge = Bridge(a, backend, BridgeConfig(backend="sim", lockstep=request.param,
                                             monitor=False)).start()
    b.put(protocol.key_goal(), protocol.Goal(image=_img(5)).encode())
    try:
        _wait(lambda: len(_plans(played)) >= 2, timeout=20.0)  # planning runs
        yield bridge, sel, b, played
    finally:
        bridge.close()
        sel.close()
        backend.close()


def _plans(played, since: float = 0.0) -> list[str]:
    """The plans the bridge played (in the order it began them) after ``since``."""
    out: list[str] = []
    for t, o in list(played):
        if t >= since and o.episode == 0 and o.plan_id and o.plan_id not in out:
            out.append(o.plan_id)
    return out


def _stray(b, episode: int, step: int, lockstep: bool) -> None:
    b.put(protocol.key_obs(), protocol.Observation(
        episode=episode, step=step, stamp=time.time(), image=_img(1),
        odom=protocol.Pose2D(x=0, y=0, yaw=0), lockstep=lockstep).encode())


def test_one_stray_observation_leaves_the_episode_and_planning_going(stack):
    bridge, sel, b, played = stack
    before = set(_plans(played))
    t0 = time.monotonic()
    _stray(b, 99, 500, bridge.lockstep)
    _wait(lambda: set(_plans(played, t0)) - before, timeout=2.0)  # a new plan played
    assert time.monotonic() - t0 < 2.0
    assert sel.episode == 0 and sel.gate.current == 0 and bridge.episode == 0
    time.sleep(1.0)  # and it goes on
    assert set(_plans(played, time.monotonic() - 1.0)) - before
    assert _report(b).episode == 0


def test_a_switch_the_bridges_stream_contradicts_is_undone(stack, caplog):
    """EPISODE_CONFIRM forged observations in a row do switch the selector (no single message
    can); the bridge's stream brings it back: by itself while it flows (real time, or a plan
    still running in lockstep), else (lockstep, time frozen) by the bridge sending its latest
    observation again once the selector's heartbeat names another episode for a while."""
    bridge, sel, b, played = stack
    caplog.set_level(logging.INFO, logger="aifnav.selector")

    def switched() -> bool:
        return any("episode 99: n and plans cleared" in r.message for r in caplog.records)

    for attempt in range(5):  # an observation of the bridge's between them breaks the run
        for k in range(presets.EPISODE_CONFIRM):
            _stray(b, 99, 500 + 10 * attempt + k, bridge.lockstep)
        time.sleep(0.3)
        if switched():
            break
    assert switched()  # the selector followed them (maybe for a moment only)
    t0 = time.monotonic()
    _wait(lambda: sel.episode == 0, timeout=presets.EPISODE_REANNOUNCE_S + 2.0)
    _wait(lambda: _plans(played, t0), timeout=3.0)  # planning again in the bridge's episode
    assert bridge.episode == 0


def test_the_first_observation_of_an_episode_may_come_before_its_message(net):
    """The race the gate exists for (lockstep: after a reset the bridge sends one frame, then
    time stands still): the frame is held, and folded in when the episode message comes."""
    a, b, stand, plans = net
    stand.start_policy()
    stand.start_worldmodel()
    sel = Selector(a, SelectorConfig()).start()
    try:
        time.sleep(0.3)
        b.put(protocol.key_goal(), protocol.Goal(image=_img(5)).encode())
        _obs(b, 0, episode=3)
        time.sleep(0.5)
        assert not plans and sel.episode == 0  # one observation: no switch
        b.put(protocol.key_episode(), protocol.Episode(episode=3).encode())
        rep = _wait(lambda: (r := _report(b)).status == "ok" and r)
        assert rep.episode == 3 and rep.step == 0
        assert _wait(lambda: plans)[-1].episode == 3
    finally:
        sel.close()

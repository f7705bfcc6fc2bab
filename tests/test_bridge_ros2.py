"""A fake TurtleBot 4 behind a zenoh router (standing in for zenoh-bridge-ros2dds), speaking CDR
encoded and decoded with rosbags, against the real bridge service."""

from __future__ import annotations

import contextlib
import json
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import Heartbeats, wait_alive

from aifnav import protocol, ros_msgs, transport
from services.robot_bridge.ros2 import Ros2Backend
from services.robot_bridge.service import Bridge, BridgeConfig


def _config(**kw) -> zenoh.Config:
    """``transport.local_config`` without zenoh's scouting delay (500 ms at every router or peer
    open, waiting for multicast scouting, which these configs turn off)."""
    conf = transport.local_config(**kw)
    conf.insert_json5("scouting/delay", json.dumps(0))
    return conf


def _until(pred, timeout: float = 5.0, what: str = "the condition") -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not hold within {timeout} s")
        time.sleep(0.01)


def _ready(bot, user, obs=None) -> None:
    """Every link of the net is up: the user sees the bridge's token (declared after its
    subscribers), the robot gets the bridge's zero commands and, if given, ``obs`` the bridge's
    observations (camera and odom reached the bridge, its observations the user)."""
    wait_alive(user, protocol.key_alive(protocol.DEFAULT_ROBOT, "bridge", "ros2"))
    _until(lambda: bot.cmds, what="a command at the robot")
    if obs is not None:
        _until(lambda: obs, what="an observation")


class FakeTurtleBot:
    """Publishes camera + odom (+ hazards) as CDR; records every cmd_vel Twist it receives."""

    def __init__(self, endpoint: str) -> None:
        self.session = zenoh.open(_config(connect=endpoint, mode="client"))
        self.cmds: list[tuple[float, float, float]] = []  # (time, v, w)
        self.lock = threading.Lock()
        self.sub = self.session.declare_subscriber(protocol.ROS_CMD_VEL, self._on_cmd)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._stream, daemon=True)

    def _on_cmd(self, sample):
        v, w = ros_msgs.decode_twist(sample.payload.to_bytes())
        with self.lock:
            self.cmds.append((time.monotonic(), v, w))

    def _stream(self):
        k = 0
        while not self.stop.is_set():
            rgb = np.full((250, 250, 3), (k * 7) % 255, np.uint8)  # OAK-D preview is square
            self.session.put(protocol.ROS_IMAGE, ros_msgs.encode_image(rgb, stamp=time.time()))
            self.session.put(protocol.ROS_ODOM, ros_msgs.encode_odometry(0.1 * k, 0.0, 0.2,
                                                                         stamp=time.time()))
            k += 1
            self.stop.wait(1 / 15)

    def bump(self, on: bool) -> None:
        hazards = [ros_msgs.BUMP] if on else []
        self.session.put(protocol.ROS_HAZARD, ros_msgs.encode_hazards(hazards))

    def commands_since(self, t0: float):
        with self.lock:
            return [c for c in self.cmds if c[0] >= t0]

    def close(self):
        self.stop.set()
        self.thread.join()
        self.sub.undeclare()
        self.session.close()


@contextlib.contextmanager
def robot_and_bridge(endpoint, make_bot=None, backend=None, cfg=None):
    """A router, a stand-in robot (``make_bot(endpoint)``, started; default FakeTurtleBot, whose
    session needs the router up first), the ros2 bridge on
    ``backend`` (default Ros2Backend) with ``cfg`` and a user session: (bot, bridge, user), all
    closed after. The default stand-in has no LiDAR (tests/test_scan.py gives it one), so the
    default config has the monitor off."""
    router = zenoh.open(_config(listen=endpoint, mode="router"))
    if make_bot is None:
        bot = FakeTurtleBot(endpoint)
        bot.thread.start()
    else:
        bot = make_bot(endpoint)
    session = zenoh.open(_config(connect=endpoint))
    bridge = Bridge(session, backend or Ros2Backend(),
                    cfg or BridgeConfig(backend="ros2", monitor=False)).start()
    user = zenoh.open(_config(connect=endpoint, mode="client"))
    try:
        yield bot, bridge, user
    finally:
        bridge.close()
        for s in (user, session):
            s.close()
        bot.close()
        router.close()


@pytest.fixture
def robot_net(endpoint):
    with robot_and_bridge(endpoint) as (bot, bridge, user):
        obs = []
        user.declare_subscriber(protocol.key_obs(), lambda s: obs.append(
            protocol.decode(protocol.Observation, s.payload.to_bytes())))
        _ready(bot, user, obs)
        beats = Heartbeats(user, episode=0)
        yield bot, bridge, user, obs
        beats.stop()


def _plan(v, w, steps, dt=0.2, pid="p1"):
    # stamped now, as the selector's (the heartbeat that follows plans names it from then on)
    return protocol.Plan(plan_id=pid, actions=np.tile([[v, w]], (steps, 1)), dt=dt,
                         stamp=time.time()).encode()


def test_camera_and_odom_become_observations(robot_net):
    bot, bridge, user, obs = robot_net
    _until(lambda: len(obs) >= 2, what="two observations")
    o = obs[-1]
    img = o.image.to_array()
    assert img.shape == (240, 320, 3)  # resized from the 250x250 preview
    assert o.odom.x > 0 and abs(o.odom.yaw - 0.2) < 1e-6
    assert [x.step for x in obs] == sorted(x.step for x in obs)


def test_plan_becomes_twist_at_10hz_then_zero_within_half_a_second(robot_net):
    bot, bridge, user, obs = robot_net
    t0 = time.monotonic()
    user.put(protocol.key_plan(), _plan(0.2, -0.5, steps=5))  # 1.0 s of plan

    def stopped_after_moving():
        cmds = bot.commands_since(t0)
        moved = [k for k, c in enumerate(cmds) if c[1] != 0.0]
        return moved and any(c[1] == 0.0 for c in cmds[moved[-1]:])

    _until(stopped_after_moving, what="a zero command after the plan")
    time.sleep(0.3)  # and zero it stays
    cmds = bot.commands_since(t0)
    moving = [c for c in cmds if abs(c[1] - 0.2) < 1e-6 and abs(c[2] + 0.5) < 1e-6]
    assert len(moving) >= 10, cmds  # >= 10 Hz over 1 s
    gaps = np.diff([c[0] for c in moving])
    assert gaps.max() < 0.15
    t_end = moving[-1][0]
    zeros = [c for c in cmds if c[0] > t_end]
    assert zeros and all(c[1] == 0.0 and c[2] == 0.0 for c in zeros)
    assert zeros[0][0] - t_end < 0.5
    assert t_end - moving[0][0] == pytest.approx(1.0, abs=0.2)


def test_selector_vanishing_stops_the_robot_within_half_a_second(robot_net):
    bot, bridge, user, obs = robot_net
    token = transport.declare_alive(user, protocol.DEFAULT_ROBOT, "selector", "full")
    _until(lambda: "full" in bridge.producers["selector"], what="the selector's token")
    _moving(bot, user, 0.25)
    t_gone = time.monotonic()
    token.undeclare()
    _stopped(bot, t_gone)
    after = [c for c in bot.commands_since(t_gone) if c[1] == 0.0 and c[2] == 0.0]
    assert after and after[0][0] - t_gone < 0.5
    assert all(c[1] == 0.0 for c in bot.commands_since(after[0][0]))


def test_bumps_count_once_per_onset(robot_net):
    bot, bridge, user, obs = robot_net
    for on in (True, True, False, True, False):
        bot.bump(on)
        time.sleep(0.05)
    time.sleep(0.4)
    state = transport.request(user, protocol.key_bridge_state(), protocol.BridgeStateRequest(),
                              protocol.BridgeState, 2.0)
    assert state.collisions == 2 and state.backend == "ros2"
    assert any(o.collision for o in obs)


@pytest.mark.parametrize("key", [protocol.key_plan(), protocol.key_episode(), protocol.ROS_IMAGE,
                                 protocol.ROS_ODOM, protocol.ROS_HAZARD])
def test_malformed_payloads_are_dropped_and_the_robot_stays_stopped(robot_net, key, caplog):
    bot, bridge, user, obs = robot_net
    t0 = time.monotonic()
    junks = (b"", b"\x00\x01garbage", msgpack.packb({"plan_id": 3}))
    for junk in junks:
        user.put(key, junk)
    # the bridge handles one key's samples in order: the last one logged, all were handled
    _until(lambda: sum("malformed" in r.message for r in caplog.records) >= len(junks),
           what="every junk payload dropped as malformed")
    time.sleep(0.15)  # three control ticks: a junk plan that played would show by now
    assert all(c[1] == 0.0 and c[2] == 0.0 for c in bot.commands_since(t0))
    state = transport.request(user, protocol.key_bridge_state(), protocol.BridgeStateRequest(),
                              protocol.BridgeState, 2.0)
    assert not state.plan_active
    # still serving: a good plan after the junk is played
    user.put(protocol.key_plan(), _plan(0.1, 0.1, steps=3))
    _until(lambda: any(c[1] == pytest.approx(0.1) for c in bot.commands_since(t0)), 2.0,
           "the good plan at the robot")


def test_malformed_state_query_is_answered_with_an_error(robot_net):
    bot, bridge, user, obs = robot_net
    replies = list(user.get(protocol.key_bridge_state(), payload=b"\x93junk", timeout=2.0))
    assert replies and replies[0].err is not None
    assert b"BridgeStateRequest" in replies[0].err.payload.to_bytes()


def _moving(bot, user, v: float) -> None:
    """A 10 s plan at ``v`` is being played: the robot got it as its latest command."""
    t0 = time.monotonic()
    user.put(protocol.key_plan(), _plan(v, 0.0, steps=50))
    _until(lambda: any(c[1] == pytest.approx(v) for c in bot.commands_since(t0)),
           what=f"v = {v} at the robot")
    time.sleep(0.1)
    assert bot.commands_since(time.monotonic() - 0.2)[-1][1] == pytest.approx(v)


def _stopped(bot, t0: float, hold: float = 0.3) -> None:
    """Wait (at most 2 s) for a zero command after ``t0``, then ``hold`` s more: what the
    assertions after it check is that the robot stopped in time and stayed stopped."""
    _until(lambda: any(c[1] == 0.0 and c[2] == 0.0 for c in bot.commands_since(t0)), 2.0,
           "a zero command")
    time.sleep(hold)


def _first_zero_after(bot, t0):
    zeros = [c for c in bot.commands_since(t0) if c[1] == 0.0 and c[2] == 0.0]
    assert zeros, "no zero velocity was sent"
    assert all(c[1] == 0.0 for c in bot.commands_since(zeros[0][0]))
    return zeros[0][0] - t0


def test_no_heartbeat_stops_the_robot_within_half_a_second(endpoint):
    """The dead-man on its own: a producer that goes silent (dead, frozen, cut off) stops it."""
    with robot_and_bridge(endpoint) as (bot, bridge, user):
        _ready(bot, user)
        with Heartbeats(user, episode=0):
            _moving(bot, user, 0.25)
            time.sleep(0.4)  # longer than the lease: the heartbeats keep it playing
            assert bot.commands_since(time.monotonic() - 0.2)[-1][1] == pytest.approx(0.25)
        t_silent = time.monotonic()
        _stopped(bot, t_silent)
        assert _first_zero_after(bot, t_silent) < 0.5
        assert bridge.player.lapsed == 1


@pytest.mark.parametrize("service", ["worldmodel", "policy"])
def test_a_producer_vanishing_stops_the_robot_within_half_a_second(robot_net, service):
    bot, bridge, user, obs = robot_net
    token = transport.declare_alive(user, protocol.DEFAULT_ROBOT, service, "x")
    _until(lambda: "x" in bridge.producers[service], what=f"the {service}'s token")
    _moving(bot, user, 0.25)
    t_gone = time.monotonic()
    token.undeclare()
    _stopped(bot, t_gone)
    assert _first_zero_after(bot, t_gone) < 0.5

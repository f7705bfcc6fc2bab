"""A kidnap (issue 25): a TurtleBot 4 stand-in lifted and put down again (the Create 3's
``/kidnap_status`` as CDR, encoded with rosbags) against the real bridge and the real selector
over Zenoh, and the sim's kidnap (``bridge/kidnap``): the robot stops in the air, a new episode
begins where it is put down, and planning resumes there."""

from __future__ import annotations

import contextlib
import math
import threading
import time

import numpy as np
import pytest
import zenoh
from conftest import Heartbeats
from test_bridge_ros2 import FakeTurtleBot, _config, _ready, _until, robot_and_bridge
from test_bridge_sim import FREE, _put, _reset, _run_plan, _state

from aifnav import protocol, ros_msgs, transport
from aifnav.client import Client
from aifnav.method import resolve
from services.robot_bridge.service import Bridge, BridgeConfig
from services.robot_bridge.sim import SimBackend
from services.selector.service import Selector, SelectorConfig

V = 0.2  # every stand-in candidate drives straight at V: any plan the robot plays moves it


class Create3(FakeTurtleBot):
    """The TurtleBot 4 stand-in with its Create 3 base's status topics, written from their
    message definitions: ``/kidnap_status`` (irobot_create_msgs/KidnapStatus: header,
    is_kidnapped), ``/battery_state`` (sensor_msgs/BatteryState) and ``/dock_status``
    (irobot_create_msgs/DockStatus: header, dock_visible, is_docked), each re-sent every 0.1 s
    whether it changed or not, so the bridge must act on a change, not on a message; ``battery``
    None sends none."""

    def __init__(self, endpoint: str, battery: float | None = None) -> None:
        super().__init__(endpoint)
        self.lifted = False
        self.battery = battery
        self.dock = (True, False)
        self.status_thread = threading.Thread(target=self._status, daemon=True)

    def _status(self) -> None:
        while not self.stop.is_set():
            self.session.put(protocol.ROS_KIDNAP, ros_msgs.encode_kidnap(self.lifted))
            if self.battery is not None:
                self.session.put(protocol.ROS_BATTERY,
                                 ros_msgs.encode_battery(self.battery, voltage=14.2))
            self.session.put(protocol.ROS_DOCK, ros_msgs.encode_dock(*self.dock))
            self.stop.wait(0.1)

    def kidnap(self, lifted: bool) -> float:
        """Lift (or put down) now: sent at once, then with the status; returns when (monotonic)."""
        self.lifted = lifted
        self.session.put(protocol.ROS_KIDNAP, ros_msgs.encode_kidnap(lifted))
        return time.monotonic()

    def close(self) -> None:
        self.stop.set()
        self.status_thread.join()
        super().close()


def create3(battery: float | None = None):
    def make(endpoint: str) -> Create3:
        bot = Create3(endpoint, battery)
        bot.thread.start()
        bot.status_thread.start()
        return bot
    return make


class StandIns:
    """A policy whose candidates all drive at V and a world model that scores them evenly,
    through the real messages, on ``session``."""

    def __init__(self, session: zenoh.Session) -> None:
        def propose(q):
            req = protocol.decode(protocol.ProposeRequest, transport.payload_bytes(q))
            cand = np.zeros((req.num_candidates, 2 + 64, 2), np.float32)
            cand[:, :, 0] = V
            q.reply(q.key_expr, protocol.ProposeReply(candidates=cand, policy_kind="stand-in",
                                                      infer_ms=0.1).encode())

        def efe(q):
            req = protocol.decode(protocol.EfeRequest, transport.payload_bytes(q))
            zeros = np.zeros(req.candidates.shape[:2], np.float32)
            q.reply(q.key_expr, protocol.EfeReply(epistemic=zeros, extrinsic=zeros,
                                                  world_model="stand-in", belief_step=-1,
                                                  infer_ms=0.1).encode())

        self.decls = [session.declare_queryable(protocol.key_propose(), propose),
                      session.declare_queryable(protocol.key_efe(), efe),
                      transport.declare_alive(session, protocol.DEFAULT_ROBOT, "policy", "x"),
                      transport.declare_alive(session, protocol.DEFAULT_ROBOT, "worldmodel", "x")]

    def close(self) -> None:
        for d in reversed(self.decls):
            d.undeclare()


@contextlib.contextmanager
def robot_stack(endpoint, battery: float | None = None, **selector_kw):
    """The Create 3 stand-in, the ros2 bridge, the real selector beside stand-in policy and
    world model (on a session of their own, the GPU host's), and a user's client, the bridge's
    observations and episode messages recorded: (bot, bridge, selector, client, obs, episodes).
    """
    with robot_and_bridge(endpoint, make_bot=create3(battery)) as (bot, bridge, user):
        obs: list[protocol.Observation] = []
        episodes: list[protocol.Episode] = []
        user.declare_subscriber(protocol.key_obs(), lambda s: obs.append(
            protocol.decode(protocol.Observation, s.payload.to_bytes())))
        user.declare_subscriber(protocol.key_episode(), lambda s: episodes.append(
            protocol.decode(protocol.Episode, s.payload.to_bytes())))
        _ready(bot, user, obs)
        gpu = zenoh.open(_config(connect=endpoint, mode="client"))
        stand = StandIns(gpu)
        method = resolve(overrides={"sampling": {"M": 1, "N": 1, "candidates": 2}})
        selector = Selector(gpu, SelectorConfig(method=method, **selector_kw)).start()
        client = Client(user)
        try:
            client.wait_for(["selector", "policy", "worldmodel", "bridge"], timeout=5.0)
            _until(lambda: not selector.alive.missing(), what="the selector seeing every service")
            yield bot, bridge, selector, client, obs, episodes
        finally:
            client.close()
            selector.close()
            stand.close()
            gpu.close()


def _goal() -> np.ndarray:
    return np.full((240, 320, 3), 90, np.uint8)


def _driving(bot, since: float) -> bool:
    return any(c[1] == pytest.approx(V) for c in bot.commands_since(since))


def test_lifted_stops_within_half_a_second_and_put_down_starts_a_new_episode(endpoint):
    with robot_stack(endpoint) as (bot, bridge, selector, client, obs, episodes):
        client.set_goal(_goal(), "the door")
        t_goal = time.monotonic()
        _until(lambda: _driving(bot, t_goal), what="the selector's plan driving the robot")
        assert bridge.episode == 0 and not bridge.kidnapped

        # 1. lifted: zero within 0.5 s, the plan dropped, nothing played in the air
        t_lift = bot.kidnap(True)
        _until(lambda: any(c[1] == 0.0 and c[2] == 0.0 for c in bot.commands_since(t_lift)),
               2.0, "a zero command after the lift")
        zeros = [c for c in bot.commands_since(t_lift) if c[1] == 0.0 and c[2] == 0.0]
        assert zeros[0][0] - t_lift < 0.5
        assert bridge.kidnapped and not bridge.player.active
        _until(lambda: any(o.kidnapped for o in obs), what="an observation saying kidnapped")
        rep = None

        def waiting():
            nonlocal rep
            rep = client.plan_report()
            return rep.kidnapped and rep.status == "waiting" and "kidnapped" in rep.reason
        _until(waiting, 2.0, "the selector's report: waiting, kidnapped")
        time.sleep(0.6)  # the selector plans nothing, the bridge plays nothing, in the air
        assert all(c[1] == 0.0 and c[2] == 0.0 for c in bot.commands_since(zeros[0][0]))
        assert not bridge.player.active and selector.n == rep.n
        assert bridge.episode == 0 and not episodes  # still the episode it was lifted in

        # 2. put down: a new episode, announced by the bridge; the selector follows it
        t_down = bot.kidnap(False)
        _until(lambda: episodes, 2.0, "an episode message after the put-down")
        (ep,) = episodes
        assert ep.episode > 2**31  # the bridge's own id: ms, above the ids people choose
        assert bridge.episode == ep.episode and bridge.kidnaps == 1 and not bridge.kidnapped
        _until(lambda: selector.episode == ep.episode, 2.0, "the selector in the new episode")

        # 3. planning resumes there, from n = 0
        _until(lambda: _driving(bot, t_down), 3.0, "a plan driving the robot after the put-down")
        rep = client.plan_report()
        assert rep.episode == ep.episode and not rep.kidnapped
        assert rep.status == "ok" and rep.plan.episode == ep.episode and rep.n <= 1
        new = [o for o in obs if o.episode == ep.episode]
        assert new and not any(o.kidnapped for o in new)
        state = client.bridge_state()
        assert state.kidnaps == 1 and not state.kidnapped and state.episode == ep.episode


def test_a_plan_sent_while_lifted_is_refused(endpoint, caplog):
    """No selector here: a plan published straight at a lifted robot, heartbeat and all."""
    with robot_and_bridge(endpoint, make_bot=create3()) as (bot, bridge, user):
        _ready(bot, user)
        bot.kidnap(True)
        _until(lambda: bridge.kidnapped, 2.0, "the bridge hearing the lift")
        t0 = time.monotonic()
        with Heartbeats(user, episode=0):
            user.put(protocol.key_plan(), protocol.Plan(
                plan_id="air", actions=np.tile([[V, 0.0]], (10, 1)), stamp=time.time()).encode())
            _until(lambda: any("refused plan air" in r.message for r in caplog.records), 2.0,
                   "the plan refused")
            time.sleep(0.3)
        assert all(c[1] == 0.0 for c in bot.commands_since(t0)) and not bridge.player.active


def test_kidnap_status_repeated_is_one_lift(endpoint):
    """The base repeats its status: a lift is one edge, not one per message."""
    with robot_and_bridge(endpoint, make_bot=create3()) as (bot, bridge, user):
        _ready(bot, user)
        bot.kidnap(True)
        time.sleep(0.5)  # five status messages, all lifted
        bot.kidnap(False)
        _until(lambda: bridge.kidnaps == 1, 2.0, "one put-down")
        time.sleep(0.3)
        assert bridge.kidnaps == 1 and not bridge.kidnapped


# ------------------------------------------------------------------ the sim's kidnap


@pytest.fixture
def sim_net(zenoh_pair):
    a, b, _ = zenoh_pair
    backend = SimBackend(start=FREE)
    bridge = Bridge(a, backend, BridgeConfig(backend="sim", monitor=False)).start()
    obs: list[protocol.Observation] = []
    episodes: list[protocol.Episode] = []
    b.declare_subscriber(protocol.key_obs(), lambda s: obs.append(
        protocol.decode(protocol.Observation, s.payload.to_bytes())))
    b.declare_subscriber(protocol.key_episode(), lambda s: episodes.append(
        protocol.decode(protocol.Episode, s.payload.to_bytes())))
    time.sleep(0.3)
    yield bridge, backend, Client(b), b, obs, episodes
    bridge.close()
    backend.close()


def test_sim_kidnap_moves_the_robot_mid_run_into_a_new_episode(sim_net):
    bridge, backend, client, b, obs, episodes = sim_net
    _reset(b, FREE, episode=1)
    _run_plan(b, [[V, 0.0]] * 5, episode=1)  # 0.2 m forward: a full backward budget
    assert backend.room.backup_budget == pytest.approx(0.2)
    # a plan loaded but frozen (lockstep, no heartbeat: once the lease its arrival gave it
    # lapsed, time stands still) is dropped by the kidnap
    _put(b, protocol.Plan(plan_id="held", episode=1, actions=np.tile([[V, 0.0]], (50, 1))))
    _until(lambda: bridge.player.active, 2.0, "the plan loaded")
    _until(lambda: not bridge.player.leased(time.monotonic()), 2.0, "the lease lapsed")
    time.sleep(0.1)  # the lockstep loop sees it and freezes
    before = _state(b)
    assert before.plan_active and before.step < 5 + 50
    odom, collisions = before.odom, before.collisions
    there = (2.35, 4.7, math.pi / 2)  # pattern 3's spot, facing the far wall
    first = client.bridge_kidnap(there)

    assert not bridge.player.active
    # the reply can overtake the publications: they travel on their own
    _until(lambda: episodes, 2.0, "an episode message after the put-down")
    _until(lambda: any(o.kidnapped for o in obs), 2.0, "the lift's observation")
    (ep,) = episodes
    assert first.episode == ep.episode == bridge.episode and ep.episode > 2**31
    assert first.step == 0 and not first.kidnapped
    # the lift was one observation of the old episode, one step on, where it stood
    lifted = [o for o in obs if o.kidnapped]
    assert len(lifted) == 1 and lifted[0].episode == 1 and lifted[0].step == before.step + 1
    state = _state(b)
    assert (state.pose.x, state.pose.y) == pytest.approx(there[:2])
    assert state.kidnaps == 1 and state.collisions == collisions
    # the run's odometry goes on (the wheels did not turn in the air) ...
    assert (first.odom.x, first.odom.y, first.odom.yaw) == (odom.x, odom.y, odom.yaw)
    # ... and the Create 3's backup limit holds at once: no backing along an unseen path
    assert backend.room.backup_budget == 0.0
    _run_plan(b, [[-0.1, 0.0]] * 3, episode=ep.episode, pid="back")
    after = _state(b)
    assert after.step == 3 and after.pose.y == pytest.approx(there[1], abs=1e-6)


def test_sim_kidnap_to_a_bad_pose_is_answered_with_an_error(sim_net):
    bridge, backend, client, b, obs, episodes = sim_net
    _reset(b, FREE, episode=1)
    with pytest.raises(transport.RemoteError, match=r"BridgeKidnapRequest\.pose: .*outside"):
        client.bridge_kidnap((-1.0, 2.0, 0.0))
    replies = list(b.get(protocol.key_bridge_kidnap(), payload=b"\x93junk", timeout=2.0))
    assert replies and b"BridgeKidnapRequest" in replies[0].err.payload.to_bytes()
    assert bridge.episode == 1 and bridge.kidnaps == 0 and not episodes
    assert not any(o.kidnapped for o in obs)
    assert (_state(b).pose.x, _state(b).pose.y) == pytest.approx(FREE[:2])


def test_kidnap_messages_round_trip():
    req = protocol.BridgeKidnapRequest(pose=protocol.Pose2D(x=1.0, y=2.0, yaw=0.5))
    assert protocol.decode(protocol.BridgeKidnapRequest, req.encode()) == req
    for lifted in (True, False):
        for distro in ros_msgs.DISTROS:
            assert ros_msgs.decode_kidnap(ros_msgs.encode_kidnap(lifted, distro=distro),
                                          distro=distro) is lifted
    with pytest.raises(protocol.ProtocolError, match="KidnapStatus"):
        ros_msgs.decode_kidnap(b"\x00\x01\x00\x00")
    assert protocol.key_bridge_kidnap("r") == "aif/r/bridge/kidnap"

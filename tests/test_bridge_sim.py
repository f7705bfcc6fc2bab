"""The sim bridge over real Zenoh: plans move the MuJoCo robot as unicycle kinematics say."""

from __future__ import annotations

import math
import threading
import time

import msgpack
import numpy as np
import pytest
from conftest import Heartbeats, wait_alive

from aifnav import protocol, transport
from services.robot_bridge.player import PlanPlayer
from services.robot_bridge.ros2 import Ros2Backend
from services.robot_bridge.service import BACKENDS, Bridge, BridgeConfig, make_backend
from services.robot_bridge.sim import SimBackend

FREE = (2.8, 1.2, 0.0)  # open floor (clearance > 0.8 m)
WALL = (1.5, 0.8, -math.pi / 2)  # 0.8 m from the entrance wall (y = 0), facing it


def unicycle(pose, v, w, dt, steps):
    """Closed-form unicycle motion under constant (v, w)."""
    x, y, th = pose
    t = dt * steps
    if abs(w) < 1e-9:
        return x + v * t * math.cos(th), y + v * t * math.sin(th), th
    return (x + v / w * (math.sin(th + w * t) - math.sin(th)),
            y - v / w * (math.cos(th + w * t) - math.cos(th)), th + w * t)


@pytest.fixture(params=[True, False], ids=["lockstep", "realtime"])
def sim_net(request, zenoh_pair):
    a, b, _ = zenoh_pair
    backend = SimBackend(start=FREE)
    bridge = Bridge(a, backend, BridgeConfig(backend="sim", lockstep=request.param,
                                                monitor=False)).start()
    obs: list[protocol.Observation] = []
    lock = threading.Lock()

    def on_obs(s):
        with lock:
            obs.append(protocol.decode(protocol.Observation, s.payload.to_bytes()))

    b.declare_subscriber(protocol.key_obs(), on_obs)
    # the bridge's token, seen from b: its declarations have reached b and b's subscriber it
    wait_alive(b, protocol.key_alive(protocol.DEFAULT_ROBOT, "bridge", "*"))
    yield bridge, b, obs, request.param
    bridge.close()
    backend.close()


def _reset(b, pose, episode=1):
    req = protocol.BridgeResetRequest(pose=protocol.Pose2D(x=pose[0], y=pose[1], yaw=pose[2]),
                                      episode=episode)
    return transport.request(b, protocol.key_bridge_reset(), req, protocol.Observation, 5.0)


def _state(b, since=-1):
    return transport.request(b, protocol.key_bridge_state(),
                             protocol.BridgeStateRequest(since_step=since), protocol.BridgeState,
                             3.0)


def _put(b, plan: protocol.Plan) -> None:
    """Publish ``plan`` stamped now, as the selector does (the heartbeat's clock): the bridge
    drops a plan that a heartbeat made after it does not name."""
    b.put(protocol.key_plan(), plan.model_copy(update={"stamp": time.time()}).encode())


def _run_plan(b, actions, episode=1, pid="p", **fields):
    """Publish a plan and vouch for it (the selector's heartbeat) until it has run."""
    plan = protocol.Plan(plan_id=pid, episode=episode, actions=np.asarray(actions), dt=0.2,
                         **fields)
    with Heartbeats(b, episode):
        _put(b, plan)
        deadline = time.monotonic() + 2 + 0.3 * len(actions)
        time.sleep(0.3)
        while _state(b).plan_active and time.monotonic() < deadline:
            time.sleep(0.05)


def test_plan_moves_the_robot_as_unicycle_kinematics_say(sim_net):
    bridge, b, obs, lockstep = sim_net
    first = _reset(b, FREE)
    assert first.step == 0 and first.image.to_array().shape == (240, 320, 3)
    steps, v, w = 10, 0.2, 0.4
    _run_plan(b, [[v, w]] * steps)
    st = _state(b, since=0)
    want = unicycle(FREE, v, w, 0.2, steps)
    if lockstep:  # exactly the plan's steps, then frozen
        assert st.step == steps
        assert st.pose.x == pytest.approx(want[0], abs=0.01)
        assert st.pose.y == pytest.approx(want[1], abs=0.01)
        assert math.remainder(st.pose.yaw - want[2], 2 * math.pi) == pytest.approx(0, abs=0.01)
        assert st.path.shape == (steps + 1, 4) and np.allclose(st.path[:, 0], np.arange(11))
        # time is frozen while no plan runs
        time.sleep(0.5)
        assert _state(b).step == steps
    else:  # the clock runs: the robot stops where the plan left it, steps keep coming
        assert math.hypot(st.pose.x - want[0], st.pose.y - want[1]) < 0.1
        s0 = _state(b).step
        time.sleep(0.6)
        assert _state(b).step >= s0 + 2
        assert _state(b).last_cmd == (0.0, 0.0)
    executed = [o.action for o in obs if o.episode == 1 and o.step > 0][:steps]
    assert np.allclose(executed[: steps - 1], [(v, w)] * (steps - 1), atol=1e-6)
    assert not any(o.collision for o in obs if o.episode == 1)


def test_plan_into_a_wall_counts_every_bump_and_stays_outside(sim_net):
    bridge, b, obs, lockstep = sim_net
    _reset(b, WALL)
    # 0.9 m towards a wall 0.8 m away: contact after about 0.63 m (step 11), then 4 steps that
    # push on (in real time each step is 0.2 s of the test: no more of them than needed)
    steps = 15
    _run_plan(b, [[0.3, 0.0]] * steps)
    st = _state(b)
    # the bump reflex backs off each bump and the plan pushes again: a new bump every step or
    # so (tests/test_reflex.py), each one observation's collision and one in the state
    assert st.collisions > 1
    assert st.pose.y >= 0.17 - 0.005  # footprint radius from the wall at y = 0
    assert sum(o.collision for o in obs if o.episode == 1) == st.collisions
    assert st.collisions <= st.pressed <= steps  # the steps from the first bump on


def test_a_plan_that_stops_on_bump_ends_at_its_first_contact(sim_net):
    bridge, b, obs, lockstep = sim_net
    _reset(b, WALL)
    _run_plan(b, [[0.3, 0.0]] * 20, stop_on_bump=True)
    deadline = time.monotonic() + 0.5  # the next control tick commands zero
    while (st := _state(b, since=0)).last_cmd != (0.0, 0.0) and time.monotonic() < deadline:
        time.sleep(0.02)
    mine = [o for o in obs if o.episode == 1 and o.step > 0]
    bumped = [o.step for o in mine if o.collision]
    assert st.collisions == 1 and len(bumped) == 1
    assert not st.plan_active and st.last_cmd == (0.0, 0.0)
    if lockstep:  # the plan's steps up to the bump, then frozen: nothing after the onset ran
        assert st.step == bumped[0] < 20 and mine[-1].step == bumped[0]


def test_stale_episode_plans_are_dropped(sim_net):
    bridge, b, obs, lockstep = sim_net
    _reset(b, FREE, episode=5)
    _run_plan(b, [[0.2, 0.0]] * 5, episode=4)
    st = _state(b)
    assert st.pose.x == pytest.approx(FREE[0], abs=0.02) and not st.plan_active


@pytest.mark.parametrize("key", ["plan", "episode", "reset", "state"])
def test_malformed_payloads_leave_the_bridge_running_and_stopped(sim_net, key, caplog):
    bridge, b, obs, lockstep = sim_net
    _reset(b, FREE)
    k = {"plan": protocol.key_plan(), "episode": protocol.key_episode(),
         "reset": protocol.key_bridge_reset(), "state": protocol.key_bridge_state()}[key]
    for junk in (b"\x00junk", msgpack.packb({"pose": {"x": "a"}}), msgpack.packb([1])):
        if key in ("reset", "state"):
            replies = list(b.get(k, payload=junk, timeout=3.0))
            assert replies and replies[0].err is not None
            assert replies[0].err.payload.to_bytes()
        else:
            b.put(k, junk)
    time.sleep(0.3)
    if key in ("plan", "episode"):
        assert any("malformed" in r.message for r in caplog.records)
    st = _state(b)
    assert not st.plan_active
    assert st.pose.x == pytest.approx(FREE[0], abs=0.02)
    # a reset into a wall is refused, naming the pose, and the old pose is kept
    bad = protocol.BridgeResetRequest(pose=protocol.Pose2D(x=-1.0, y=0.0, yaw=0.0), episode=1)
    replies = list(b.get(protocol.key_bridge_reset(), payload=bad.encode(), timeout=3.0))
    assert replies[0].err is not None and b"pose" in replies[0].err.payload.to_bytes()
    _run_plan(b, [[0.2, 0.0]] * 3)
    assert _state(b).pose.x > FREE[0] + 0.05


def test_selector_liveliness_delete_aborts_the_plan(sim_net):
    bridge, b, obs, lockstep = sim_net
    if lockstep:
        pytest.skip("in lockstep a plan runs faster than a liveliness change travels")
    _reset(b, FREE)
    token = transport.declare_alive(b, protocol.DEFAULT_ROBOT, "selector", "full")
    time.sleep(0.3)
    with Heartbeats(b, episode=1):
        _put(b, protocol.Plan(plan_id="long", episode=1, actions=np.tile([[0.1, 0.0]], (50, 1))))
        time.sleep(0.5)
        assert _state(b).plan_active
        token.undeclare()
        time.sleep(0.5)
        st = _state(b)
    assert not st.plan_active and st.last_cmd == (0.0, 0.0)


def test_silent_producer_stops_the_plan_and_lockstep_resumes_exactly(sim_net):
    """The dead-man: no heartbeat for the lease (0.3 s) and the plan stops. In real time it is
    dropped; in lockstep time freezes and the plan goes on exactly when the heartbeat is back."""
    bridge, b, obs, lockstep = sim_net
    _reset(b, FREE)
    steps = 40
    plan = protocol.Plan(plan_id="silent", episode=1, actions=np.tile([[0.1, 0.2]], (steps, 1)))
    if lockstep:  # the plan alone renews the lease once; time stops when it lapses
        bridge.player.lease_s = 1e-3  # lapse at once, so the freeze is seen mid-plan
        _put(b, plan)
        time.sleep(0.5)
        frozen = _state(b)
        assert frozen.plan_active and frozen.step < steps and frozen.last_cmd == (0.0, 0.0)
        time.sleep(0.3)
        assert _state(b).step == frozen.step  # no heartbeat: time stays frozen
        bridge.player.lease_s = 0.3
        with Heartbeats(b, episode=1, plan_id="silent"):
            deadline = time.monotonic() + 10
            while _state(b).plan_active and time.monotonic() < deadline:
                time.sleep(0.05)
        st = _state(b, since=0)
        assert st.step == steps  # every plan step, none lost or doubled
        want = unicycle(FREE, 0.1, 0.2, 0.2, steps)
        assert st.pose.x == pytest.approx(want[0], abs=0.01)
        assert st.pose.y == pytest.approx(want[1], abs=0.01)
    else:
        with Heartbeats(b, episode=1):
            _put(b, plan)
            time.sleep(0.6)
            assert _state(b).plan_active
        t_silent = time.monotonic()
        while _state(b).plan_active:
            assert time.monotonic() - t_silent < 0.5, "plan still active 0.5 s after silence"
            time.sleep(0.02)
        time.sleep(0.25)
        st = _state(b)
        assert st.last_cmd == (0.0, 0.0) and bridge.player.lapsed == 1


def test_restarted_bridge_rejoins_the_episode_the_heartbeat_names(zenoh_pair):
    a, b, _ = zenoh_pair
    backend = SimBackend(start=FREE)
    bridge = Bridge(a, backend, BridgeConfig(backend="sim", lockstep=True, monitor=False)).start()
    got = []
    b.declare_subscriber(protocol.key_obs(), lambda s: got.append(
        protocol.decode(protocol.Observation, s.payload.to_bytes())))
    try:
        time.sleep(0.3)
        with Heartbeats(b, episode=77):
            deadline = time.monotonic() + 5
            while not any(o.episode == 77 for o in got) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert bridge.episode == 77 and any(o.episode == 77 and o.step == 0 for o in got)
            _put(b, protocol.Plan(plan_id="p", episode=77, actions=[[0.1, 0.0]] * 3))
            deadline = time.monotonic() + 5
            while _state(b).step < 3 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert _state(b).step == 3 and _state(b).episode == 77
    finally:
        bridge.close()
        backend.close()




def test_a_plan_sent_early_plays_after_the_running_plan_never_cutting_it_short(sim_net):
    """``Plan.after`` names the plan playing: the new plan waits for its end, then plays at once
    (no idle step between); in lockstep too, while time is frozen mid-plan."""
    bridge, b, obs, lockstep = sim_net
    _reset(b, FREE)
    first = protocol.Plan(plan_id="first", episode=1, actions=np.tile([[0.1, 0.0]], (10, 1)))
    second = protocol.Plan(plan_id="second", episode=1, actions=np.tile([[0.0, 0.5]], (6, 1)),
                           after="first")
    if lockstep:  # freeze the first plan mid-way: the second arrives while it plays
        bridge.player.lease_s = 1e-3
        _put(b, first)
        time.sleep(0.5)
        frozen = _state(b)
        assert frozen.plan_id == "first" and frozen.step < 10
        _put(b, second)
        time.sleep(0.3)
        assert _state(b).plan_id == "first" and bridge.player.queued == "second"
        bridge.player.lease_s = 0.3
        beats = Heartbeats(b, episode=1, plan_id="second")  # the selector's last plan
    else:
        beats = Heartbeats(b, episode=1)
        _put(b, first)
        time.sleep(0.7)  # about 3 of its 10 steps
        assert _state(b).plan_id == "first"
        _put(b, second)
        time.sleep(0.3)
        assert _state(b).plan_id == "first" and bridge.player.queued == "second"
    with beats:
        deadline = time.monotonic() + 10
        while _state(b).plan_active and time.monotonic() < deadline:
            time.sleep(0.05)
    st = _state(b, since=0)
    ran = [o for o in obs if o.episode == 1 and o.step > 0]
    while ran and not ran[0].plan_id:  # real time: idle until the first plan arrived
        ran.pop(0)
    assert [o.plan_id for o in ran[:17]] == ["first"] * 10 + ["second"] * 6 + [""][: len(ran) - 16]
    assert np.allclose([o.action for o in ran[:16]], [(0.1, 0.0)] * 10 + [(0.0, 0.5)] * 6)
    assert all(o.lockstep == lockstep for o in obs)
    if lockstep:  # exactly the two plans' steps
        assert st.step == 16
        want = unicycle(unicycle(FREE, 0.1, 0.0, 0.2, 10), 0.0, 0.5, 0.2, 6)
        assert st.pose.x == pytest.approx(want[0], abs=0.01)
        assert math.remainder(st.pose.yaw - want[2], 2 * math.pi) == pytest.approx(0, abs=0.01)


def test_player_queues_a_plan_after_the_one_playing_and_starts_it_at_its_end():
    p = PlanPlayer()
    p.load("a", np.tile([[0.1, 0.0]], (3, 1)), 0.2, start=10.0)
    assert p.load("b", np.tile([[0.2, 0.0]], (2, 1)), 0.2, start=10.3, after="a")
    assert p.due(10.59)[:2] == ("a", 2)  # the running plan keeps every step
    assert p.due(10.6)[:2] == ("b", 0)  # the queued one from the running one's end time
    assert p.due(10.99)[:2] == ("b", 1) and p.due(11.0) is None
    # ``after`` not playing (ended, or never seen): replaces at once; no ``after``: a stop plan
    # replaces the plan playing and the one queued
    assert not p.load("c", np.zeros((2, 2)), 0.2, start=20.0, after="b")
    assert p.due(20.0)[:2] == ("c", 0)
    assert p.load("d", np.zeros((2, 2)), 0.2, start=20.1, after="c") and p.queued == "d"
    assert not p.load("stop", np.zeros((1, 2)), 0.2, start=20.2)
    assert p.plan_id == "stop" and p.queued == ""
    # a plan whose wall-clock time has passed is over: nothing to queue behind
    p.load("e", np.zeros((2, 2)), 0.2, start=30.0)
    assert not p.load("f", np.zeros((2, 2)), 0.2, start=30.5, after="e")
    # lockstep: a plan is over when its steps ran (finish), whatever the clock says
    q = PlanPlayer(lockstep=True)
    q.load("a", np.zeros((2, 2)), 0.2, start=0.0)
    assert q.load("b", np.zeros((3, 2)), 0.2, start=99.0, after="a")
    assert q.finish("a") and q.plan_id == "b" and q.step_at(2) is not None
    assert not q.finish("b") and not q.active
    q.load("a", np.zeros((2, 2)), 0.2, start=0.0)
    q.load("b", np.zeros((3, 2)), 0.2, start=0.0, after="a")
    assert q.abort() == "a" and q.queued == "" and not q.finish("a")


@pytest.mark.parametrize(("name", "cls"), [("sim", SimBackend), ("ros2", Ros2Backend)])
def test_make_backend_builds_each_registered_backend_from_its_fields(name, cls):
    assert set(BACKENDS) == {"sim", "ros2"}
    cfg = BridgeConfig(backend=name, variant="unseen", seed=3, stamped=True, distro="jazzy")
    backend = make_backend(cfg, start=(2.8, 1.2, 0.0))
    try:
        assert type(backend) is cls
        if name == "sim":
            assert backend.variant == "unseen" and backend.frame().pose[:2] == (2.8, 1.2)
        else:
            assert backend.stamped and backend.distro == "jazzy"
    finally:
        backend.close()


def test_an_unknown_backend_is_refused_naming_the_registered_ones():
    with pytest.raises(ValueError, match=r"one of \['sim', 'ros2'\], got 'gazebo'"):
        make_backend(BridgeConfig(backend="gazebo"))

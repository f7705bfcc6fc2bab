"""Malformed input on every key (issue 10): thousands of payloads at the running services over
real Zenoh; 0 crashes, 0 hung services, 0 motions caused.

Every service runs for real on one peer (sim bridge in real time, a ros2 bridge behind the same
session, tiny world model and policy, the selector); the other peer sends the payloads: random
bytes, random msgpack, and valid messages with one field replaced by junk, removed, or one
added. ``AIFNAV_FUZZ_N`` (default 3000) sets how many; the slow run takes 20000.
"""

from __future__ import annotations

import os
import time

import msgpack
import numpy as np
import pytest
from conftest import wait_alive
from worldmodel_util import tiny_engine

from aifnav import protocol, ros_msgs, transport
from aifnav.method import resolve
from aifnav.models.policy.config import model_config
from aifnav.models.policy.registry import POLICIES
from services.robot_bridge.ros2 import Ros2Backend
from services.robot_bridge.service import Bridge, BridgeConfig
from services.robot_bridge.sim import SimBackend
from services.selector.service import Selector, SelectorConfig
from services.worldmodel.service import WorldModelService
from tests.policy_util import serving

R2 = "r2"  # the ros2 bridge's robot id (its ROS topics are not prefixed)


def _image(rng):
    return protocol.Image.from_array(rng.integers(0, 255, (24, 32, 3), np.uint8),
                                     rng.choice(["png", "jpeg"])).model_dump()


CLASSES = {"obs": protocol.Observation, "plan": protocol.Plan, "goal": protocol.Goal,
           "episode": protocol.Episode, "heartbeat": protocol.Heartbeat,
           "propose": protocol.ProposeRequest, "efe": protocol.EfeRequest,
           "reset": protocol.BridgeResetRequest, "state": protocol.BridgeStateRequest,
           "ask": protocol.Ask, "kidnap": protocol.BridgeKidnapRequest}


def exemplars(rng) -> dict[str, dict]:
    """A valid message (as the dict msgpack carries) for every key that takes one."""
    nd = protocol._array_out
    return {
        "obs": protocol.Observation(step=3, stamp=1.0, image=protocol.Image(**_image(rng)),
                                    odom=protocol.Pose2D(x=0, y=0, yaw=0)).model_dump(),
        "plan": {"schema_version": 1, "plan_id": "p", "episode": 0, "dt": 0.2,
                 "actions": nd(np.full((4, 2), 0.2, np.float32)), "stamp": 0.0},
        "goal": {"schema_version": 1, "image": _image(rng), "name": "g", "stamp": 0.0},
        "episode": {"schema_version": 1, "episode": 5, "stamp": 0.0},
        "heartbeat": {"schema_version": 1, "episode": 0, "seq": 1, "plan_id": "", "stamp": 0.0},
        "propose": {"schema_version": 1, "images": [_image(rng), _image(rng)],
                    "past_actions": nd(np.zeros((2, 2), np.float32)), "n": 0,
                    "num_candidates": 2, "seed": 1},
        "efe": {"schema_version": 1, "candidates": nd(np.zeros((2, 8, 2), np.float32)), "M": 1,
                "N": 1, "goal": None, "seed": 1, "min_belief_step": -1, "episode": None},
        "reset": {"schema_version": 1, "pose": {"x": 2.8, "y": 1.2, "yaw": 0.0}, "episode": 0,
                  "obstacles": "main"},
        "state": {"schema_version": 1, "since_step": -1},
        "ask": {"schema_version": 1},
        "kidnap": {"schema_version": 1, "pose": {"x": 2.8, "y": 1.2, "yaw": 0.0}},
    }


def _bomb() -> bytes:
    return b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + (12000).to_bytes(4, "big") * 2 + b"\x08\x02"


def junk_value(rng):
    pool = [None, -1, 0, 2**70, -(2**70), 1e300, float("nan"), float("inf"), "", "x" * 5000,
            [], {}, b"", [1, 2, 3], {"__nd__": ["<f8", [2, 8, 2], np.full(32, 1e300).tobytes()]},
            {"__nd__": ["<f4", [3], b"\x00"]}, {"__nd__": ["|O", [1], b"\x00" * 8]},
            {"__nd__": ["<f4", [10**6, 10**6], b""]},
            {"encoding": "png", "shape": [240, 320, 3], "data": b""},
            {"encoding": "png", "shape": [240, 320, 3], "data": _bomb()},
            {"encoding": "png", "shape": [12000, 12000, 3], "data": _bomb()},
            {"encoding": "jpeg", "shape": [24, 32, 3], "data": b"\xff\xd8\xff\xc0\x00"},
            {"encoding": "gif", "shape": [1, 1, 3], "data": b"GIF89a"},
            [{"encoding": "png", "shape": [1, 1, 3], "data": b""}] * 3, True, 3.5, -0.0]
    return pool[rng.integers(len(pool))]


def mutate(rng, msg: dict, cls) -> bytes:
    """A payload that does not decode as ``cls`` (a mutation that happens to stay valid, say a
    stamp of -1, is drawn again: valid input is not what this test is about)."""
    while True:
        payload = _mutate(rng, msg)
        try:
            protocol.decode(cls, payload)
        except protocol.ProtocolError:
            return payload


def _mutate(rng, msg: dict) -> bytes:
    kind = rng.integers(6)
    if kind == 0:
        return rng.bytes(int(rng.integers(0, 300)))
    m = junk_value(rng) if kind == 1 else dict(msg)
    if kind == 1:
        return _pack(rng, m)
    keys = [k for k in m if k != "schema_version"] or ["schema_version"]
    k = keys[rng.integers(len(keys))]
    if kind == 2:
        m[k] = junk_value(rng)
    elif kind == 3:
        m.pop(k)
    elif kind == 4:
        m["extra"] = junk_value(rng)
    else:
        m["schema_version"] = int(rng.integers(2, 99))
    return _pack(rng, m)


def _pack(rng, obj) -> bytes:
    try:
        return msgpack.packb(obj, use_bin_type=True)
    except (TypeError, ValueError, OverflowError):  # 2**70 has no msgpack form: send bytes
        return rng.bytes(16)


def _engine():
    return tiny_engine()


def test_fuzz_every_key_no_crash_no_hang_no_motion(zenoh_pair):
    a, b, _ = zenoh_pair
    n_payloads = int(os.environ.get("AIFNAV_FUZZ_N", "3000"))
    _drain.answered = 0
    rng = np.random.default_rng(0)
    sim = SimBackend(start=(2.8, 1.2, 0.0))
    bridge = Bridge(a, sim, BridgeConfig(backend="sim", lockstep=False)).start()
    ros = Bridge(a, Ros2Backend(), BridgeConfig(backend="ros2", robot=R2)).start()
    engine = _engine()
    wm = WorldModelService(a, engine, ["tb4"], engine.kind).start()
    cfg = resolve(overrides={"sampling": {"M": 1, "N": 1, "candidates": 2}})
    selector = Selector(a, SelectorConfig(method=cfg)).start()
    cmds: list[tuple[float, float]] = []
    b.declare_subscriber(protocol.ROS_CMD_VEL, lambda s: cmds.append(
        ros_msgs.decode_twist(s.payload.to_bytes())))
    policy = POLICIES["gsp"](model_config("gsp", "tiny"))
    try:
        _fuzz(a, b, rng, n_payloads, bridge, ros, wm, selector, cmds, policy)
    finally:
        selector.close()
        wm.close()
        ros.close()
        bridge.close()
        sim.close()


def _fuzz(a, b, rng, n_payloads, bridge, ros, wm, selector, cmds, policy) -> None:
    with serving(a, "tb4", policy):
        for svc in ("worldmodel", "policy", "selector", "bridge"):
            wait_alive(b, protocol.key_alive("tb4", svc, "*"))
        pose0 = bridge.last_frame.pose
        ex = exemplars(rng)
        puts = {"obs": protocol.key_obs(), "plan": protocol.key_plan(),
                "goal": protocol.key_goal(), "episode": protocol.key_episode(),
                "heartbeat": protocol.key_heartbeat(),
                "plan@r2": protocol.key_plan(R2), "heartbeat@r2": protocol.key_heartbeat(R2)}
        ros_topics = {protocol.ROS_IMAGE: ros_msgs.encode_image(np.zeros((8, 8, 3), np.uint8)),
                      protocol.ROS_ODOM: ros_msgs.encode_odometry(0, 0, 0),
                      protocol.ROS_HAZARD: ros_msgs.encode_hazards([]),
                      protocol.ROS_SCAN: ros_msgs.encode_scan(np.ones(360), -np.pi, np.pi / 180),
                      protocol.ROS_IR: ros_msgs.encode_ir((15,) * 7),
                      protocol.ROS_KIDNAP: ros_msgs.encode_kidnap(False),
                      protocol.ROS_BATTERY: ros_msgs.encode_battery(0.5),
                      protocol.ROS_DOCK: ros_msgs.encode_dock(True, False)}
        queries = {"propose": protocol.key_propose(), "efe": protocol.key_efe(),
                   "reset": protocol.key_bridge_reset(), "state": protocol.key_bridge_state(),
                   "ask": protocol.key_selector_plan(), "goal-ask": protocol.key_goal(),
                   "kidnap": protocol.key_bridge_kidnap()}
        handles = []
        t0 = time.monotonic()
        for i in range(n_payloads):
            slot = i % (len(puts) + len(ros_topics) + len(queries))
            if slot < len(puts):
                name, key = list(puts.items())[slot]
                kind = name.split("@")[0]
                b.put(key, mutate(rng, ex[kind], CLASSES[kind]))
            elif slot < len(puts) + len(ros_topics):
                topic, good = list(ros_topics.items())[slot - len(puts)]
                cut = int(rng.integers(0, len(good)))
                junk = good[:cut] + rng.bytes(int(rng.integers(0, 40))) + good[cut + 4:]
                b.put(topic, junk)
            else:
                name, key = list(queries.items())[slot - len(puts) - len(ros_topics)]
                kind = name.split("-")[0] if name != "goal-ask" else "ask"
                payload = mutate(rng, ex[kind], CLASSES[kind])
                handles.append((name, b.get(key, payload=payload, timeout=20.0)))
                if len(handles) % 8 == 0:  # a caller waits for its answers now and then
                    _drain(handles)
        _drain(handles)
        elapsed = time.monotonic() - t0
        time.sleep(0.5)
        # 0 crashes: every worker is alive and every service answers a good request
        assert wm.thread.is_alive() and selector.thread.is_alive() and selector.beat.is_alive()
        assert all(t.is_alive() for t in bridge._threads + ros._threads)
        efe = protocol.EfeRequest(candidates=np.zeros((2, 8, 2), np.float32), M=1, N=1,
                                  goal=protocol.Image.from_array(np.zeros((60, 80, 3), np.uint8)))
        assert transport.request(b, protocol.key_efe(), efe, protocol.EfeReply, 10.0)
        st = transport.request(b, protocol.key_bridge_state(), protocol.BridgeStateRequest(),
                               protocol.BridgeState, 5.0)
        assert transport.request(b, protocol.key_selector_plan(), protocol.Ask(),
                                 protocol.PlanReport, 5.0).status in ("waiting", "idle", "error")
        # 0 motions: the robots never moved nor were commanded to
        assert not st.plan_active and st.last_cmd == (0.0, 0.0)
        assert np.allclose(st.pose and (st.pose.x, st.pose.y, st.pose.yaw), pose0, atol=1e-6)
        assert all(v == 0.0 and w == 0.0 for v, w in cmds)
        sent_queries = sum(1 for i in range(n_payloads)
                           if i % (len(puts) + len(ros_topics) + len(queries))
                           >= len(puts) + len(ros_topics))
        assert _drain.answered == sent_queries  # every query was answered, each one checked
        assert ros.backend.errors > 0  # the junk reached the robot-side handlers
        print(f"{n_payloads} payloads ({sent_queries} queries) in {elapsed:.1f} s")


def _drain(handles: list) -> None:
    """Every query is answered (a reply or reply_err) and finalized: none waits for its timeout."""
    for name, h in handles:
        t0 = time.monotonic()
        replies = list(h)
        took = time.monotonic() - t0
        answers = [r for r in replies if r.ok is not None
                   or r.err.payload.to_bytes() != b"Timeout"]
        assert answers and len(answers) == len(replies), (
            f"{name}: no answer ({took:.1f} s): "
            f"{[r.err.payload.to_bytes()[:200] for r in replies if r.err is not None]}")
        assert took < 10.0, f"{name}: answered but held open for {took:.1f} s"
    _drain.answered += len(handles)
    handles.clear()


_drain.answered = 0


@pytest.mark.slow
@pytest.mark.skipif("AIFNAV_FUZZ_LONG" not in os.environ, reason="set AIFNAV_FUZZ_LONG=1")
def test_fuzz_long(monkeypatch, zenoh_pair):
    monkeypatch.setenv("AIFNAV_FUZZ_N", "20000")
    test_fuzz_every_key_no_crash_no_hang_no_motion(zenoh_pair)


"""The Create 3's IR obstacle sensors as a third sense (issue 22): the twin's sensors by ray
casting, the readings on the wire and from ROS (/ir_intensity, checked with rosbags' CDR), the
collision monitor taking them beside the scan, with a stand-in TurtleBot 4 and in the sim bridge
driving at a chair's base, which stands below the LiDAR's plane."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from conftest import Heartbeats, wait_alive
from test_bridge_ros2 import _until, robot_and_bridge
from test_scan import ScanningTurtleBot, _forward, _plan, _Sample, _scan, drive_a_plan

from aifnav import protocol, proximity, ros_msgs
from aifnav.sim.room import Room
from services.robot_bridge.monitor import PASS, STOP, CollisionMonitor
from services.robot_bridge.ros2 import Ros2Backend
from services.robot_bridge.service import BridgeConfig

CLEAR = np.full(360, np.inf, np.float32)
# the front-centre sensors reading a white surface 6 cm ahead, the rest clear
AHEAD = tuple(int(proximity.value(0.06)) if "front_center" in n else 15 for n in proximity.NAMES)


def _at_a_chair_spoke(room: Room, gap: float = 0.15) -> tuple[float, float, float]:
    """A pose facing the tip of a desk chair's base spoke (2–7 cm high), ``gap`` m from the
    footprint, with room to drive at it: the LiDAR sees only the chair's pole, 0.28 m further."""
    chair = next(it for it in room.items if it.name == "chair_east_1")
    a = chair.yaw + 2 * math.pi * 3 / 5  # the spoke pointing into the room
    d = 0.28 + proximity.SENSORS[3][1] + gap
    return (chair.x + d * math.cos(a), chair.y + d * math.sin(a), a + math.pi)


@pytest.fixture(scope="module")
def room():
    r = Room()
    yield r
    r.close()


# ------------------------------------------------------------------ the twin's sensors


def test_the_ir_sensors_see_a_chair_base_the_lidar_does_not(room):
    pose = _at_a_chair_spoke(room, 0.05)
    room.reset(pose)
    d = proximity.distance(np.asarray(room.ir()))
    front = proximity.NAMES.index("ir_intensity_front_center_left")
    assert 0.03 < d[front] < 0.08  # the spoke's tip, 5 cm from the footprint (and noise)
    scan = room.scan()
    ahead = np.abs(scan.angle_min + scan.angle_increment * np.arange(len(scan.ranges))) < 0.2
    assert np.min(scan.ranges[ahead]) > 0.4  # the pole behind it, not the spoke
    room.reset((1.5, 1.5, 0.0))  # the open floor: nothing in range
    assert all(v <= proximity.FLOOR for v in room.ir())


def test_the_readings_noise_is_its_own_stream(room):
    pose = _at_a_chair_spoke(room, 0.05)
    room.reset(pose)
    room.seed_lidar(7)
    scan, first = room.scan().ranges.copy(), room.ir()
    room.seed_lidar(7)
    room.rng.random()  # an odometry draw between
    assert room.ir() == first  # the same seed, the same readings, whatever else was drawn
    room.seed_lidar(7)
    room.ir()
    assert np.array_equal(room.scan().ranges, scan)  # reading IR first shifts no scan


def test_a_reading_and_its_distance_are_inverses():
    d = np.array([0.0, 0.02, 0.1, 0.17])  # read back up to ~0.177 m (FLOOR)
    assert np.allclose(proximity.distance(proximity.value(d)), d, atol=1e-9)
    assert proximity.value(1.0) == pytest.approx(proximity.CLEAR)  # capped at the range
    assert np.isinf(proximity.distance(np.array([-1, 0, 15, proximity.FLOOR]))).all()
    pts = proximity.points(np.array(AHEAD))
    assert pts.shape == (2, 2) and np.all(pts[:, 0] > 0.2)  # two points, 6 cm ahead of the bumper


@pytest.mark.parametrize("values, match", [
    ((1, 2, 3), "must hold 7 readings"),
    ((0, 0, -2, 0, 0, 0, 0), r"values\[2\] \(ir_intensity_front_left\).*got -2"),
    ((0, 0, 0, 0, 0, 0, 40000), r"values\[6\] \(ir_intensity_right\).*got 40000"),
])
def test_bad_readings_are_refused_naming_the_field_and_value(values, match):
    with pytest.raises(ValueError, match=match):
        protocol.Proximity(values=values)


# ------------------------------------------------------------------ ROS: /ir_intensity


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_irintensityvector_cdr_round_trips_through_rosbags(distro):
    payload = ros_msgs.encode_ir([5, 6, 7], names=["robot1/ir_intensity_left",
                                                   "ir_intensity_front_left", "ir_intensity_right"],
                                 stamp=12.25, distro=distro)
    msg = ros_msgs.typestore(distro).deserialize_cdr(payload, ros_msgs.IR_INTENSITY_VECTOR)
    assert [r.value for r in msg.readings] == [5, 6, 7]  # rosbags reads what we wrote
    assert msg.readings[0].header.frame_id == "robot1/ir_intensity_left"
    ir = ros_msgs.decode_ir(payload, distro)
    assert ir.values == (-1, 5, 6, -1, -1, -1, 7) and ir.stamp == pytest.approx(12.25)


@pytest.mark.parametrize("payload, match", [
    (lambda: ros_msgs.encode_ir([5], names=["ir_intensity_rear"]), "ir_intensity_rear"),
    (lambda: ros_msgs.encode_ir([5, 6], names=["ir_intensity_left"] * 2), "read twice"),
    (lambda: ros_msgs.encode_ir([-3], names=["ir_intensity_left"]), r"value.*got -3"),
    (lambda: ros_msgs.encode_ir([1] * 15, names=list(proximity.NAMES) * 2 + ["x"]),
     "at most 14 readings"),
    (lambda: b"\x00\x01\x00\x00junk", "malformed CDR"),
])
def test_bad_irintensityvectors_are_refused_naming_what(payload, match):
    with pytest.raises(protocol.ProtocolError, match=match):
        ros_msgs.decode_ir(payload())


# ------------------------------------------------------------------ the monitor


def test_monitor_stops_forward_motion_at_an_ir_return_the_scan_lacks():
    m = CollisionMonitor()
    ir = protocol.Proximity(values=AHEAD)
    assert m.check((0.3, 0.0), _scan(CLEAR)).action == PASS  # the scan alone: clear
    v = m.check((0.3, 0.5), _scan(CLEAR), 0.0, ir, 0.05)
    assert v.action == STOP and v.cmd == (0.0, 0.5) and v.reason.endswith("ahead (IR)")
    assert m.check((-0.1, 0.0), _scan(CLEAR), 0.0, ir, 0.05).action == PASS  # backing away
    assert m.check((0.3, 0.0), _scan(CLEAR), 0.0, ir, 0.8).action == PASS  # stale: left out
    clear = protocol.Proximity(values=(15,) * 7)
    assert m.check((0.3, 0.0), _scan(CLEAR), 0.0, clear, 0.0).action == PASS
    # and with no scan the IR cannot vouch for free space
    assert m.check((0.3, 0.0), None, 0.0, clear, 0.0).reason.startswith("stop: no scan")


# ------------------------------------------------------------------ a stand-in TurtleBot 4


class IrTurtleBot(ScanningTurtleBot):
    """The scanning stand-in with the Create 3's /ir_intensity at 62 Hz; its scan stays clear."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(endpoint)
        self.ir = (15,) * 7
        self.ir_thread = threading.Thread(target=self._irs, daemon=True)

    def _irs(self):
        while not self.stop.is_set():
            self.session.put(protocol.ROS_IR, ros_msgs.encode_ir(self.ir, stamp=time.time()))
            self.stop.wait(1 / 62)

    def close(self):
        self.stop.set()
        self.ir_thread.join()
        super().close()


class IrRecordingBackend(Ros2Backend):
    def __init__(self) -> None:
        super().__init__()
        self.sent: list[tuple[float, float, float]] = []
        self.obstacle_at: float | None = None

    def on_ir(self, payload: bytes) -> None:
        super().on_ir(payload)
        if self.obstacle_at is None and max(self.latest_proximity()[0].values) > 100:
            self.obstacle_at = time.monotonic()

    def command(self, v: float, w: float) -> bytes:
        self.sent.append((time.monotonic(), v, w))
        return super().command(v, w)


def test_an_ir_return_ahead_stops_forward_motion_within_one_control_step(endpoint, caplog):
    def make(ep):
        bot = IrTurtleBot(ep)
        for t in (bot.thread, bot.scan_thread, bot.ir_thread):
            t.start()
        return bot

    cfg = BridgeConfig(backend="ros2", lease_s=None)
    with robot_and_bridge(endpoint, make, IrRecordingBackend(), cfg) as (bot, bridge, user):
        wait_alive(user, protocol.key_alive(protocol.DEFAULT_ROBOT, "bridge", "ros2"))
        _until(lambda: bridge.backend.latest_scan()[0] is not None, what="a scan at the bridge")
        _until(lambda: bridge.backend.latest_proximity()[0] is not None, what="IR at the bridge")
        with Heartbeats(user, episode=0):
            t0 = time.monotonic()
            user.put(protocol.key_plan(), _plan(0.2))
            _until(lambda: _forward(bot, t0), what="the plan driving forward")
            bot.ir = AHEAD
            _until(lambda: bridge.monitor_stops, what="the monitor's stop")
            time.sleep(0.3)
        seen = bridge.backend.obstacle_at
        after = [c for c in bridge.backend.sent if c[0] > seen]
        assert after and all(c[1] == 0.0 for c in after[1:]), after[:4]
        assert next(c[0] for c in after if c[1] == 0.0) - seen < 2 / bridge.cfg.control_hz + 0.05
        assert not bridge.player.active  # the rest of the plan is dropped, and why is logged
        assert any(r.message.endswith("ahead (IR)") for r in caplog.records)
        # bad readings through the very handler the bridge's subscriber runs change nothing
        bot.stop.set()
        bot.ir_thread.join()
        time.sleep(0.2)  # the last good reading on its way lands first
        good = bridge.backend.latest_proximity()[0]
        on_sample = bridge._ros_handler(bridge.backend.on_ir, protocol.ROS_IR)
        bad = [ros_msgs.encode_ir([-5], names=["ir_intensity_left"]),
               ros_msgs.encode_ir([9], names=["ir_rear"]), b"junk"]
        for k in range(300):
            on_sample(_Sample(bad[k % len(bad)]))
        assert bridge.backend.latest_proximity()[0] is good and bridge.backend.errors >= 300


# ------------------------------------------------------------------ the sim bridge


def _drive_at_the_spoke(zenoh_pair, ir: bool):
    probe = Room()
    start = _at_a_chair_spoke(probe)
    probe.close()
    return drive_a_plan(zenoh_pair, start, 8, "spoke", ir=ir, monitor=True)


def test_the_sim_bridges_monitor_with_ir_stops_short_of_a_chair_base(zenoh_pair):
    state, obs = _drive_at_the_spoke(zenoh_pair, ir=True)
    assert state.collisions == 0 and state.monitor_stops == 1
    assert [o.monitor for o in obs if o.monitor][0].endswith("ahead (IR)")
    assert all(o.proximity is not None for o in obs)


def test_the_sim_bridges_monitor_without_ir_drives_into_it(zenoh_pair):
    state, obs = _drive_at_the_spoke(zenoh_pair, ir=False)
    assert state.collisions >= 1
    assert all(o.proximity is None for o in obs)

"""The LiDAR as a second sense (issue 22, first half): the simulated RPLIDAR A1M8, the scan on
the wire and from ROS, and the bridge's collision monitor (pure, with a stand-in TurtleBot 4 on
/scan, and in the sim bridge driving into a wall)."""

from __future__ import annotations

import math
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import Heartbeats, wait_alive
from test_bridge_ros2 import FakeTurtleBot, _until, robot_and_bridge

from aifnav import protocol, ros_msgs, transport
from aifnav.sim import lidar as L
from aifnav.sim.room import Room
from aifnav.sim.scene import ROBOT_RADIUS
from services.robot_bridge.monitor import PASS, SLOW, STOP, CollisionMonitor, scan_points
from services.robot_bridge.ros2 import Ros2Backend
from services.robot_bridge.service import Bridge, BridgeConfig
from services.robot_bridge.sim import SimBackend

WALL = (1.5, 0.8, -math.pi / 2)  # 0.8 m from the entrance wall (y = 0), facing it
DEG = math.pi / 180


@pytest.fixture(scope="module")
def room():
    r = Room()
    r.reset(WALL)
    yield r
    r.close()


def _scan(ranges, angle_min=-math.pi, inc=DEG, origin=(0.0, 0.0), **kw) -> protocol.Scan:
    return protocol.Scan(angle_min=angle_min, angle_increment=inc, range_min=0.15,
                         range_max=12.0, ranges=np.asarray(ranges, np.float32), origin=origin,
                         **kw)


def _wall_ahead(clearance: float, n: int = 360) -> np.ndarray:
    """Ranges from the centre of a footprint ``clearance`` m from a wall across its heading."""
    a = -math.pi + 2 * math.pi / n * np.arange(n)
    d = ROBOT_RADIUS + clearance
    with np.errstate(divide="ignore"):
        r = np.where(np.cos(a) > 1e-6, d / np.cos(a), np.inf)
    return np.where(r <= 12.0, r, np.inf).astype(np.float32)


# ------------------------------------------------------------------ the simulated A1M8


def test_a_scan_sees_the_wall_ahead_from_the_mount_and_never_the_robot(room):
    s = room.scan()
    assert s.ranges.shape == (360,) and s.ranges.dtype == np.float32
    assert s.angle_increment == pytest.approx(DEG) and s.angle_min == pytest.approx(-math.pi)
    ahead = s.ranges[np.argmin(np.abs(s.angle_min + s.angle_increment * np.arange(360)))]
    assert ahead == pytest.approx(0.8 - L.MOUNT_X, rel=0.04)  # 4 cm behind the centre, 1 % σ
    finite = s.ranges[np.isfinite(s.ranges)]
    assert len(finite) == 360 and finite.min() > 0.3  # the robot's own body is never hit


def test_multiray_equals_the_ray_loop_and_noise_is_seeded(room):
    one = L.Lidar(room.model, room.data, multi=False)
    assert np.array_equal(one.cast(room.pose), room._lidar.cast(room.pose))
    a = L.Lidar(room.model, room.data, rng=np.random.default_rng(5)).scan(room.pose)
    b = L.Lidar(room.model, room.data, rng=np.random.default_rng(5)).scan(room.pose)
    c = L.Lidar(room.model, room.data, rng=np.random.default_rng(6)).scan(room.pose)
    assert np.array_equal(a.ranges, b.ranges) and not np.array_equal(a.ranges, c.ranges)
    rel = a.ranges / one.cast(room.pose) - 1
    assert 0.005 < rel.std() < 0.015  # σ = 1 % of the range


def test_the_scans_noise_leaves_the_odometrys_draws_alone(room):
    state = room.rng.bit_generator.state
    room.seed_lidar(3)
    room.scan()
    assert room.rng.bit_generator.state == state


def test_out_of_range_returns_are_rep117_infinities():
    import mujoco

    xml = """<mujoco><worldbody>
      <geom type="box" size="0.02 0.02 0.5" pos="0.1 0 0.5"/>
      <geom type="box" size="0.05 3 0.5" pos="-15 0 0.5"/>
      <body name="robot"><geom type="cylinder" size="0.17 0.3" pos="0 0 0.3"/></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    lid = L.Lidar(model, mujoco.MjData(model), num_rays=4, noise_frac=0.0)
    s = lid.scan((0.0, 0.0, 0.0))  # rays at -180°, -90°, 0°, 90°
    assert s.ranges[2] == -np.inf  # the post 0.1 m ahead of the sensor: closer than 0.15 m
    assert s.ranges[0] == np.inf  # the wall 15 m behind: beyond 12 m
    assert s.ranges[1] == s.ranges[3] == np.inf  # nothing at all


# ------------------------------------------------------------------ on the wire


def _obs(scan: dict) -> bytes:
    img = protocol.Image.from_array(np.zeros((4, 4, 3), np.uint8), "png")
    o = protocol.Observation(step=1, stamp=0.0, image=img, odom=protocol.Pose2D(x=0, y=0, yaw=0))
    raw = o.model_dump()
    raw["scan"] = scan
    return msgpack.packb(raw, use_bin_type=True)


def _raw_scan(ranges, **kw) -> dict:
    base = {"angle_min": -math.pi, "angle_increment": DEG, "range_min": 0.15, "range_max": 12.0,
            "ranges": {"__nd__": ["<f4", [len(ranges)],
                                  np.asarray(ranges, np.float32).tobytes()]}}
    return base | kw


def test_a_scan_round_trips_exactly_with_rep117_infinities():
    r = np.array([1.0, np.inf, -np.inf, 0.15, 12.0], np.float32)
    got = protocol.decode(protocol.Observation, _obs(_raw_scan(r))).scan
    assert np.array_equal(got.ranges, r) and got.ranges.dtype == np.float32
    assert got.angle_increment == DEG


@pytest.mark.parametrize("ranges, kw, match", [
    ([1.0, np.nan], {}, r"ranges\[1\]: NaN"),
    ([1.0, -0.3], {}, r"ranges\[1\]: negative, got -0.3"),
    ([0.05, 1.0], {}, r"ranges\[0\]: outside \[range_min 0.15"),
    ([13.0], {}, r"ranges\[0\]: outside"),
    (np.ones(protocol.MAX_SCAN_POINTS + 1), {}, "exceeds the cap 2048"),
    ([], {}, "at least one range"),
    (np.ones(400), {}, "more than a turn"),
    ([1.0], {"angle_increment": float("inf")}, "angle_increment"),
    ([1.0], {"angle_increment": 0.0}, "angle_increment must be nonzero"),
    ([1.0], {"range_max": float("nan")}, "range_max"),
    ([1.0], {"range_min": -1.0}, "range_min"),
])
def test_bad_scans_are_refused_naming_the_field_and_value(ranges, kw, match):
    with pytest.raises(protocol.ProtocolError, match=match):
        protocol.decode(protocol.Observation, _obs(_raw_scan(ranges, **kw)))


def test_a_scan_of_two_dimensions_is_refused():
    raw = _raw_scan([1.0, 2.0])
    raw["ranges"]["__nd__"][1] = [1, 2]
    with pytest.raises(protocol.ProtocolError, match=r"ranges must have shape \(N,\)"):
        protocol.decode(protocol.Observation, _obs(raw))


# ------------------------------------------------------------------ from ROS (rosbags CDR)


def test_laserscan_cdr_round_trip_normalises_to_rep117():
    r = np.array([1.0, 0.1, 20.0, np.inf, 0.0], np.float32)
    d = ros_msgs.decode_scan(ros_msgs.encode_scan(r, -0.5, 0.25, stamp=12.5))
    assert d["stamp"] == pytest.approx(12.5) and d["angle_increment"] == 0.25
    assert np.array_equal(d["ranges"], np.array([1.0, -np.inf, np.inf, np.inf, -np.inf],
                                                np.float32))


@pytest.mark.parametrize("make, match", [
    (lambda: ros_msgs.encode_scan([1.0, np.nan], 0, 0.1), r"ranges\[1\] is NaN"),
    (lambda: ros_msgs.encode_scan([-1.0], 0, 0.1), r"ranges\[0\] is negative"),
    (lambda: ros_msgs.encode_scan([1.0], float("inf"), 0.1), "angle_min must be finite"),
    (lambda: ros_msgs.encode_scan([1.0], 0, 0.0), "angle_increment must be nonzero"),
    (lambda: ros_msgs.encode_scan([1.0], 0, 0.1, range_min=2, range_max=1), "range_min"),
    (lambda: ros_msgs.encode_scan([1.0, 1.0], 0, 0.1, intensities=[1.0]), "intensities"),
    (lambda: _wrong_length(), "4 ranges, the angles say 10.0"),
    (lambda: b"\x00\x01\x00\x00junk", "malformed CDR"),
])
def test_bad_laserscans_are_refused_naming_the_field(make, match):
    with pytest.raises(protocol.ProtocolError, match=match):
        ros_msgs.decode_scan(make())


def _wrong_length() -> bytes:
    store = ros_msgs.typestore()
    msg = store.deserialize_cdr(ros_msgs.encode_scan(np.ones(4), 0.0, 0.1), ros_msgs.LASER_SCAN)
    msg.angle_max = 0.9  # 10 rays' worth
    return bytes(store.serialize_cdr(msg, ros_msgs.LASER_SCAN))


def test_the_ros2_backend_turns_a_scan_into_the_base_frame():
    be = Ros2Backend()
    r = np.full(360, np.inf, np.float32)
    r[0] = 1.0  # laser angle -180°: with the mount's quarter turn, -90° (the robot's right)
    be.on_scan(ros_msgs.encode_scan(r, -math.pi, DEG))
    scan, age = be.latest_scan()
    assert 0 <= age < 1.0 and scan.origin == (L.MOUNT_X, 0.0)
    (x, y), = scan_points(scan)
    assert x == pytest.approx(L.MOUNT_X, abs=1e-6) and y == pytest.approx(-1.0, abs=1e-6)


# ------------------------------------------------------------------ the monitor, pure


def test_monitor_stops_translation_into_the_stop_zone_and_keeps_rotation():
    m = CollisionMonitor()
    v = m.check((0.3, 0.5), _scan(_wall_ahead(0.08)))
    assert v.action == STOP and v.cmd == (0.0, 0.5)
    assert v.reason.startswith("stop: obstacle 0.08 m ahead")


def test_monitor_slows_in_the_slow_zone_and_passes_in_the_clear():
    m = CollisionMonitor()
    slow = m.check((0.3, 0.2), _scan(_wall_ahead(0.2)))
    assert slow.action == SLOW and slow.cmd == pytest.approx((0.15, 0.1))
    assert m.check((0.3, 0.2), _scan(_wall_ahead(0.6))).action == PASS


def test_monitor_lets_the_robot_back_away_or_turn_in_the_zone():
    m = CollisionMonitor()
    close = _scan(_wall_ahead(0.02))
    assert m.check((-0.1, 0.0), close).action == PASS  # away from the wall
    assert m.check((0.0, 1.0), close).action == PASS  # a round footprint sweeps nothing
    assert m.check((0.1, 0.0), close).action == STOP


def _wall_right(clearance: float, n: int = 360) -> np.ndarray:
    """Ranges from the centre of a footprint ``clearance`` m beside a wall on its right."""
    a = -math.pi + 2 * math.pi / n * np.arange(n)
    d = ROBOT_RADIUS + clearance
    with np.errstate(divide="ignore"):
        r = np.where(np.sin(a) < -1e-6, -d / np.sin(a), np.inf)
    return np.where(r <= 12.0, r, np.inf).astype(np.float32)


def test_monitor_lets_the_robot_drive_along_a_wall_in_the_zone_but_not_nearer():
    m = CollisionMonitor()
    beside = _scan(_wall_right(0.04))  # in the stop zone (0.05 m), parallel to the wall
    assert m.check((0.3, 0.0), beside).action != STOP  # along it: never nearer than now
    assert m.check((0.3, 0.6), beside).action != STOP  # curving away
    into = m.check((0.3, -1.5), beside)  # curving into it
    assert into.action == STOP and "right" in into.reason
    # creeping nearer by less than the tolerance a step ends at the hard margin
    assert m.check((0.3, -0.8), _scan(_wall_right(0.05))).action != STOP
    assert m.check((0.3, -0.8), _scan(_wall_right(0.022))).action == STOP


def test_monitor_ignores_the_robots_own_parts_and_one_stray_return():
    m = CollisionMonitor()
    r = np.full(360, np.inf, np.float32)
    r[170:190] = 0.16  # 0.12 m from the centre, inside the footprint: a part of the robot
    assert m.check((0.3, 0.0), _scan(r, origin=(L.MOUNT_X, 0.0))).action == PASS
    r = np.full(360, np.inf, np.float32)
    r[180] = 0.2  # one return 3 cm ahead of the footprint: below min_points
    assert m.check((0.3, 0.0), _scan(r)).action == PASS


def test_monitor_distrusts_a_stale_scan_or_none():
    m = CollisionMonitor()
    clear = _scan(np.full(360, np.inf, np.float32))
    stale = m.check((0.3, 0.4), clear, age=0.8)
    assert stale.action == STOP and stale.cmd == (0.0, 0.4) and "0.80 s old" in stale.reason
    assert m.check((0.3, 0.4), None).reason.startswith("stop: no scan")
    assert m.check((0.3, 0.4), clear, age=0.1).action == PASS
    assert m.check((0.0, 0.0), None).action == PASS  # standing still needs no scan


def test_the_scans_age_lengthens_the_projection():
    m = CollisionMonitor()
    scan = _scan(_wall_ahead(0.16))
    assert m.check((0.3, 0.0), scan, age=0.0).action == SLOW
    assert m.check((0.3, 0.0), scan, age=0.4).action == STOP  # 0.12 m more travel since


# ------------------------------------------------------------------ a stand-in TurtleBot 4


class ScanningTurtleBot(FakeTurtleBot):
    """The stand-in robot of test_bridge_ros2 with an RPLIDAR: /scan at 10 Hz, in the laser's
    frame (a quarter turn from the base, as the TurtleBot 4 mounts it)."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(endpoint)
        self.ranges = np.full(360, np.inf, np.float32)
        self.scan_thread = threading.Thread(target=self._scans, daemon=True)

    def obstacle_ahead(self, clearance: float) -> None:
        # base angle a is laser angle a - π/2: the laser's ray i points at base -π/2 + i°
        self.ranges = np.roll(_wall_ahead(clearance - L.MOUNT_X), -90)

    def _scans(self):
        while not self.stop.is_set():
            self.put_scan(ros_msgs.encode_scan(self.ranges, -math.pi, DEG, stamp=time.time()))
            self.stop.wait(0.1)

    def put_scan(self, payload: bytes) -> None:
        # BLOCK: a flood must arrive whole, not be thinned by the link
        self.session.put(protocol.ROS_SCAN, payload,
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self):
        self.stop.set()
        self.scan_thread.join()
        super().close()


class RecordingBackend(Ros2Backend):
    """Notes when the first scan with a return nearer than 1 m reached the bridge, and every
    command the bridge sent (monotonic time, v, w), on the bridge's side of the link."""

    def __init__(self) -> None:
        super().__init__()
        self.obstacle_at: float | None = None
        self.sent: list[tuple[float, float, float]] = []

    def on_scan(self, payload: bytes) -> None:
        super().on_scan(payload)
        scan, _ = self.latest_scan()
        if self.obstacle_at is None and np.nanmin(np.abs(scan.ranges)) < 1.0:
            self.obstacle_at = time.monotonic()

    def command(self, v: float, w: float) -> bytes:
        self.sent.append((time.monotonic(), v, w))
        return super().command(v, w)


@pytest.fixture
def lidar_net(endpoint):
    def scanning(ep):
        bot = ScanningTurtleBot(ep)
        bot.thread.start()
        bot.scan_thread.start()
        return bot

    # no dead-man here (test_bridge_ros2 has its tests): on loaded CPUs a lapsed lease would
    # end the plan before the monitor could
    cfg = BridgeConfig(backend="ros2", lease_s=None)
    with robot_and_bridge(endpoint, scanning, RecordingBackend(), cfg) as (bot, bridge, user):
        obs: list[protocol.Observation] = []
        user.declare_subscriber(protocol.key_obs(), lambda s: obs.append(
            protocol.decode(protocol.Observation, s.payload.to_bytes())))
        wait_alive(user, protocol.key_alive(protocol.DEFAULT_ROBOT, "bridge", "ros2"))
        _until(lambda: bridge.backend.latest_scan()[0] is not None, what="a scan at the bridge")
        beats = Heartbeats(user, episode=0)
        yield bot, bridge, user, obs
        beats.stop()


def _plan(v, steps=25, pid="fwd") -> bytes:
    return protocol.Plan(plan_id=pid, actions=np.tile([[v, 0.0]], (steps, 1)), dt=0.2,
                         stamp=time.time()).encode()  # now, as the selector stamps its plans


def _until_stopped(bridge) -> None:
    try:
        _until(lambda: bridge.monitor_stops, what="the monitor's stop")
    except AssertionError as exc:  # say what the bridge saw
        raise AssertionError(f"{exc}; plan {bridge.player.plan_id!r}, sent "
                             f"{bridge.backend.sent[-3:]}, scan age "
                             f"{bridge.backend.latest_scan()[1]:.2f} s") from exc


def _forward(bot, t0):
    return [c for c in bot.commands_since(t0) if c[1] > 0.0]


def test_an_obstacle_ahead_stops_forward_motion_within_one_control_step(lidar_net):
    bot, bridge, user, obs = lidar_net
    t0 = time.monotonic()
    user.put(protocol.key_plan(), _plan(0.2))
    try:
        _until(lambda: _forward(bot, t0), what="the plan driving forward")
    except AssertionError as exc:  # say what the monitor saw
        raise AssertionError(f"{exc}; monitor: {bridge.monitor_note!r}, scan age "
                             f"{bridge.backend.latest_scan()[1]:.2f} s") from exc
    bot.obstacle_ahead(0.08)
    _until_stopped(bridge)
    time.sleep(0.3)
    seen, sent = bridge.backend.obstacle_at, bridge.backend.sent
    after = [c for c in sent if c[0] > seen]
    # at most the one tick that read the scan before it arrived drives on; all later are zero
    assert after and all(c[1] == 0.0 for c in after[1:]), after[:4]
    first_zero = next(c[0] for c in after if c[1] == 0.0)
    assert first_zero - seen < 2 / bridge.cfg.control_hz + 0.05  # the next tick, loaded CPUs
    assert not bridge.player.active  # the rest of the plan is dropped
    stopped = [c for c in bot.commands_since(seen) if c[1] == 0.0]
    assert stopped and not _forward(bot, stopped[0][0])  # and so the robot got it, in order
    _until(lambda: any(o.monitor.startswith("stop: obstacle") for o in obs), 2.0,
           "the stop in an observation")
    assert [o.scan for o in obs if o.scan is not None][-1].ranges.shape == (360,)
    state = transport.request(user, protocol.key_bridge_state(), protocol.BridgeStateRequest(),
                              protocol.BridgeState, 2.0)
    assert state.monitor.startswith("stop: obstacle") and state.monitor_stops >= 1


def test_a_plan_into_a_seen_obstacle_never_moves_forward(lidar_net):
    bot, bridge, user, obs = lidar_net
    bot.obstacle_ahead(0.08)
    _until(lambda: bridge.backend.obstacle_at, what="the obstacle's scan at the bridge")
    time.sleep(0.15)  # and one more: the one the plan meets is that obstacle's
    t0 = time.monotonic()
    user.put(protocol.key_plan(), _plan(0.3))
    _until_stopped(bridge)
    time.sleep(0.2)
    assert not _forward(bot, t0)
    assert not [c for c in bridge.backend.sent if c[0] > t0 and c[1] != 0.0]


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = zenoh.ZBytes(data)


def test_a_flood_of_bad_scans_changes_nothing(lidar_net, caplog):
    bot, bridge, user, obs = lidar_net
    bot.obstacle_ahead(0.08)
    _until(lambda: bridge.backend.obstacle_at, what="the obstacle's scan at the bridge")
    time.sleep(0.15)  # and one more: the one the plan meets is that obstacle's
    bot.stop.set()  # the stream stops: the last good scan is the latest
    bot.scan_thread.join()
    good = bridge.backend.latest_scan()[0]
    bad = [ros_msgs.encode_scan([1.0, np.nan], 0, 0.1), ros_msgs.encode_scan([-1.0], 0, 0.1),
           ros_msgs.encode_scan([np.inf] * 3, 0, float("inf")), b"junk"]
    for k in range(1000):  # over the wire: on a loaded machine zenoh may thin a burst
        bot.put_scan(bad[k % len(bad)])
    # and exactly 1000 through the very handler the bridge's /scan subscriber runs
    on_sample = bridge._ros_handler(bridge.backend.on_scan, "scan")
    for k in range(1000):
        on_sample(_Sample(bad[k % len(bad)]))
    # counted from the log: zenoh calls the handler from several threads, and the backend's
    # ``errors += 1`` is no atomic count
    _until(lambda: sum("dropped malformed scan" in r.message for r in caplog.records) >= 1000,
           30.0, "1000 scans refused")
    assert {"NaN", "negative", "angle_max must be finite", "malformed CDR"} <= {
        w for r in caplog.records for w in ("NaN", "negative", "angle_max must be finite",
                                            "malformed CDR") if w in r.message}
    assert bridge.backend.latest_scan()[0] is good
    assert bridge.monitor.check((0.3, 0.0), good).reason.startswith("stop: obstacle")


# ------------------------------------------------------------------ the sim bridge


def drive_a_plan(zenoh_pair, start, steps: int, plan_id: str, ir: bool = True,
                 **cfg) -> tuple[protocol.BridgeState, list[protocol.Observation]]:
    """A sim bridge from ``start`` playing ``steps`` steps at 0.3 m/s straight on: its state
    when the plan is over, and every observation it sent."""
    a, b, _ = zenoh_pair
    backend = SimBackend(start=start, render=False, ir=ir)
    bridge = Bridge(a, backend, BridgeConfig(backend="sim", ir=ir, **cfg)).start()
    obs: list[protocol.Observation] = []
    b.declare_subscriber(protocol.key_obs(), lambda s: obs.append(
        protocol.decode(protocol.Observation, s.payload.to_bytes())))
    try:
        pose = protocol.Pose2D(x=start[0], y=start[1], yaw=start[2])
        # generous: the first reset makes the EGL context, seconds on a loaded machine
        transport.request(b, protocol.key_bridge_reset(),
                          protocol.BridgeResetRequest(pose=pose, episode=1), protocol.Observation,
                          30.0)
        with Heartbeats(b, 1):
            b.put(protocol.key_plan(), protocol.Plan(
                plan_id=plan_id, episode=1, actions=np.tile([[0.3, 0.0]], (steps, 1)),
                stamp=time.time()).encode())
            _until(lambda: len(obs) >= 2, what="the plan running")
            _until(lambda: not bridge.player.active, 10.0, "the plan over")
        state = transport.request(b, protocol.key_bridge_state(), protocol.BridgeStateRequest(),
                                  protocol.BridgeState, 3.0)
        return state, obs
    finally:
        bridge.close()
        backend.close()


def _drive_into_the_wall(zenoh_pair, monitor: bool):
    return drive_a_plan(zenoh_pair, WALL, 15, "wall", monitor=monitor)


def test_the_sim_bridges_monitor_stops_a_plan_before_the_wall(zenoh_pair):
    state, obs = _drive_into_the_wall(zenoh_pair, monitor=True)
    assert state.collisions == 0 and state.monitor_stops == 1
    assert state.pose.y > 0.17  # short of the wall
    cut = [o for o in obs if o.monitor.startswith("stop")]
    assert len(cut) == 1 and cut[0].monitor.startswith("stop: obstacle")
    assert cut[0].action == (0.0, 0.0) and cut[0].plan_id == "wall"
    assert all(o.scan is not None for o in obs)


def test_the_sim_bridge_without_the_monitor_drives_into_the_wall(zenoh_pair):
    state, obs = _drive_into_the_wall(zenoh_pair, monitor=False)
    assert state.collisions >= 1 and state.monitor_stops == 0
    assert not any(o.monitor for o in obs)

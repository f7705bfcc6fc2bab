"""A stand-in TurtleBot 4 on rmw_zenoh_cpp (no bridge process) against the real bridge service.

The stand-in spells rmw_zenoh's format by hand from its design document (docs/design.md in
ros2/rmw_zenoh), not through ``aifnav.rmw_zenoh``: data keys ``<domain>/<name>/<dds type>/<hash>``
with the hash from rosbags, liveliness tokens under ``@ros2_lv``, and attachments made and read
with Zenoh's own serializer (``zenoh.ext``, the one rmw_zenoh's ``AttachmentData`` uses). Every
message is CDR from rosbags. Topology as rmw_zenoh's default: a router (rmw_zenohd) and peers.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import xxhash
import zenoh
import zenoh.ext as zx
from conftest import Heartbeats, wait_alive

from aifnav import protocol, rmw_zenoh, ros_msgs, transport
from services.robot_bridge.ros2 import Ros2Backend
from services.robot_bridge.service import Bridge, BridgeConfig

STORE = ros_msgs.typestore("jazzy")
TWIST = "geometry_msgs::msg::dds_::Twist_"
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
QOS = "::,10:,:,:,,"  # reliable, volatile, keep-last 10 (design.md, "Graph Cache" examples)


def rihs(msgtype: str) -> str:
    return STORE.hash_rihs01(msgtype)


def attach(seq: int, gid: bytes) -> bytes:
    gid_u8 = [zx.UInt8(b) for b in gid]
    return zx.z_serialize((zx.Int64(seq), zx.Int64(time.time_ns()), gid_u8)).to_bytes()


class RmwZenohTurtleBot:
    """Publishes camera, odom and hazards on rmw_zenoh keys with attachments and liveliness
    tokens; subscribes ``cmd_vel`` on the exact key its own token names."""

    def __init__(self, endpoint: str, domain: int = 0, ns: str = "", cmd_hash: str = TWIST_HASH,
                 tokens: bool = True, topic_hash: str | None = None) -> None:
        self.session = zenoh.open(transport.local_config(connect=endpoint))
        zid = str(self.session.info.zid())
        self.domain, self.prefix = domain, f"{domain}/{ns + '/' if ns else ''}"
        mns = f"%{ns}" if ns else "%"
        node = f"@ros2_lv/{domain}/{zid}/0/0/NN/%/{mns}/turtlebot4_node"
        self.cmd_key = f"{self.prefix}cmd_vel/{TWIST}/{cmd_hash}"
        self.cmds: list[tuple[float, float, float, bytes]] = []  # (time, v, w, attachment)
        self.lock = threading.Lock()
        self.sub = self.session.declare_subscriber(self.cmd_key, self._on_cmd)
        self.topics = {
            "image": (f"{self.prefix}oakd/rgb/preview/image_raw/sensor_msgs::msg::dds_::Image_/"
                      f"{rihs('sensor_msgs/msg/Image')}"),
            "odom": f"{self.prefix}odom/nav_msgs::msg::dds_::Odometry_/"
                    f"{rihs('nav_msgs/msg/Odometry')}",
            "hazard": f"{self.prefix}hazard_detection/irobot_create_msgs::msg::dds_::"
                      f"HazardDetectionVector_/{rihs(ros_msgs.HAZARD_DETECTION_VECTOR)}",
        }
        if topic_hash is not None:  # e.g. Humble: every key ends in TypeHashNotSupported
            self.topics = {k: v.rsplit("/", 1)[0] + "/" + topic_hash
                           for k, v in self.topics.items()}
        self.pubs = {k: self.session.declare_publisher(v) for k, v in self.topics.items()}
        self.tokens = []
        if tokens:
            self.declare(node)
            for i, key in enumerate(self.topics.values(), start=1):
                _, *name, dds, h = key.split("/")
                self.declare(f"@ros2_lv/{domain}/{zid}/0/{i}/MP/%/{mns}/turtlebot4_node/"
                             f"%{'%'.join(name)}/{dds}/{h}/2::,5:,:,:,,")
            self.declare_cmd_sub(cmd_hash)
        self.graph: dict[str, bool] = {}  # liveliness key → alive
        self.graph_sub = self.session.liveliness().declare_subscriber(
            f"@ros2_lv/{domain}/**", self._on_graph, history=True)
        self.seq = 0
        self.k = 0  # frames streamed: the k-th odometry says x = 0.1 k
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._stream, daemon=True)

    def declare(self, key: str) -> None:
        self.tokens.append(self.session.liveliness().declare_token(key))

    def declare_cmd_sub(self, cmd_hash: str) -> None:
        zid, mns = str(self.session.info.zid()), "%" + self.prefix.split("/", 1)[1].strip("/")
        name = "%" + (self.prefix.split("/", 1)[1] + "cmd_vel").replace("/", "%")
        self.declare(f"@ros2_lv/{self.domain}/{zid}/0/9/MS/%/{mns}/turtlebot4_node/{name}/"
                     f"{TWIST}/{cmd_hash}/{QOS}")

    def _on_graph(self, sample):
        self.graph[str(sample.key_expr)] = sample.kind == zenoh.SampleKind.PUT

    def _on_cmd(self, sample):
        v, w = ros_msgs.decode_twist(sample.payload.to_bytes(), distro="jazzy")
        att = sample.attachment.to_bytes() if sample.attachment is not None else b""
        with self.lock:
            self.cmds.append((time.monotonic(), v, w, att))

    def put(self, which: str, payload: bytes) -> None:
        self.seq += 1
        self.pubs[which].put(payload, attachment=attach(self.seq, bytes(range(16))))

    def _stream(self):
        k = 0
        while not self.stop.is_set():
            rgb = np.full((250, 250, 3), (k * 7) % 255, np.uint8)
            self.put("image", ros_msgs.encode_image(rgb, stamp=time.time(), distro="jazzy"))
            self.put("odom", ros_msgs.encode_odometry(0.1 * k, 0.0, 0.2, stamp=time.time(),
                                                      distro="jazzy"))
            k += 1
            self.k = k
            self.stop.wait(1 / 15)

    def commands_since(self, t0: float):
        with self.lock:
            return [c for c in self.cmds if c[0] >= t0]

    def bridge_tokens(self) -> list[list[str]]:
        return [k.split("/") for k, alive in self.graph.items()
                if alive and "/aifnav_bridge" in k]

    def close(self):
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join()
        for d in (self.graph_sub, self.sub, *self.tokens, *self.pubs.values()):
            d.undeclare()
        self.session.close()


def until(cond, timeout: float = 5.0):
    """Poll ``cond`` until it is truthy (its value) or ``timeout`` s pass (its last value): the
    test's own assertions then say what was wrong, as after a fixed sleep, without waiting out
    a worst-case sleep every time."""
    deadline = time.monotonic() + timeout
    while not (value := cond()) and time.monotonic() < deadline:
        time.sleep(0.02)
    return value


def _bridge_seen(bot: RmwZenohTurtleBot) -> bool:
    """The robot sees the bridge's cmd_vel publisher token, its last ROS graph token."""
    return any(t[5] == "MP" for t in bot.bridge_tokens())


def _plan(v, w, steps, dt=0.2, pid="p1"):
    # stamped now, as the selector's (the heartbeat that follows plans names it from then on)
    return protocol.Plan(plan_id=pid, actions=np.tile([[v, w]], (steps, 1)), dt=dt,
                         stamp=time.time()).encode()


@pytest.fixture
def net(endpoint):
    """(start(bot kwargs, bridge cfg kwargs) → (bot, bridge), user session, observations)."""
    router = zenoh.open(transport.local_config(listen=endpoint, mode="router"))
    user = zenoh.open(transport.local_config(connect=endpoint, mode="client"))
    obs: list[protocol.Observation] = []
    user.declare_subscriber(protocol.key_obs(), lambda s: obs.append(
        protocol.decode(protocol.Observation, s.payload.to_bytes())))
    made = []

    def start(bot_kw=None, cfg_kw=None, bot_first=True):
        # this stand-in robot has no LiDAR: with the monitor on, no scan stops every plan
        cfg = BridgeConfig(**{"backend": "ros2", "ros_transport": "rmw_zenoh",
                              "distro": "jazzy", "monitor": False, **(cfg_kw or {})})
        bot = RmwZenohTurtleBot(endpoint, **(bot_kw or {})) if bot_first else None
        session = zenoh.open(transport.local_config(connect=endpoint))
        bridge = Bridge(session, Ros2Backend(distro=cfg.distro), cfg).start()
        made.append((bridge, session))
        if bot is not None:
            bot.thread.start()
            made.append(bot)
            # the graph is not the data path: the two peers also link directly, and for a
            # moment after the tokens are seen a single message (one hazard) could be lost, so
            # wait for an observation carrying odometry sent after the graph was complete
            until(lambda: _bridge_seen(bot))
            k = bot.k
            until(lambda: obs and obs[-1].odom.x > 0.1 * k + 1e-6)
        # the bridge's alive token comes after its plan and heartbeat subscribers
        wait_alive(user, protocol.key_alive(protocol.DEFAULT_ROBOT, "bridge", "ros2"))
        return bot, bridge

    yield start, user, obs, endpoint
    for m in reversed(made):
        if isinstance(m, tuple):
            m[0].close()
            m[1].close()
        else:
            m.close()
    user.close()
    router.close()


def test_observations_flow_and_a_plan_becomes_twists_on_the_exact_key(net):
    start, user, obs, _ = net
    bot, bridge = start()
    assert until(lambda: len(obs) >= 2)
    assert obs[-1].image.to_array().shape == (240, 320, 3)
    assert obs[-1].odom.x > 0 and abs(obs[-1].odom.yaw - 0.2) < 1e-6
    assert bridge.pub_cmd.cmd_key == f"0/cmd_vel/{TWIST}/{TWIST_HASH}" == bot.cmd_key
    t0 = time.monotonic()

    def moving_in(cmds):
        return [c for c in cmds if c[1] == pytest.approx(0.2) and c[2] == pytest.approx(-0.5)]

    def tail_after_plan():
        # the plan has ended and 10 commands (0.5 s at 20 Hz) have followed its last one
        cmds = bot.commands_since(t0)
        moving = moving_in(cmds)
        return moving and len([c for c in cmds if c[0] > moving[-1][0]]) >= 10

    with Heartbeats(user, episode=0):  # the selector's dead-man heartbeat keeps the plan alive
        user.put(protocol.key_plan(), _plan(0.2, -0.5, steps=5))  # 1 s of plan
        until(tail_after_plan)
    cmds = bot.commands_since(t0)
    moving = moving_in(cmds)
    assert len(moving) >= 10, cmds
    zeros = [c for c in cmds if c[0] > moving[-1][0]]
    assert zeros and all(c[1] == 0.0 and c[2] == 0.0 for c in zeros)
    # the attachment: int64 seq, int64 stamp, then the GID as a length-prefixed byte sequence
    decoded = [zx.z_deserialize(tuple[zx.Int64, zx.Int64, list[zx.UInt8]], zenoh.ZBytes(c[3]))
               for c in cmds]
    assert all(len(c[3]) == 33 for c in cmds)
    seqs = [d[0] for d in decoded]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # one publisher, counting by 1
    stamps = np.array([d[1] for d in decoded])
    assert np.all(np.diff(stamps) >= 0) and abs(stamps[-1] / 1e9 - time.time()) < 5.0
    gids = {bytes(d[2]) for d in decoded}
    assert len(gids) == 1
    mp = [t for t in bot.bridge_tokens() if t[5] == "MP"]
    assert len(mp) == 1
    token = "/".join(mp[0])
    assert gids == {xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")}


def test_the_robot_graph_sees_the_bridge_node_and_its_endpoints(net):
    start, *_ = net
    bot, bridge = start()
    tokens = bot.bridge_tokens()
    by_kind = {}
    for t in tokens:
        by_kind.setdefault(t[5], []).append(t)
    zid = str(bridge.session.info.zid())
    (node,) = by_kind["NN"]
    assert node == ["@ros2_lv", "0", zid, "0", "0", "NN", "%", "%", "aifnav_bridge"]
    (pub,) = by_kind["MP"]
    assert pub[:3] == ["@ros2_lv", "0", zid] and pub[9:] == ["%cmd_vel", TWIST, TWIST_HASH, QOS]
    subs = {t[9]: t[10:12] for t in by_kind["MS"]}
    assert subs == {
        "%oakd%rgb%preview%image_raw": ["sensor_msgs::msg::dds_::Image_",
                                        rihs("sensor_msgs/msg/Image")],
        "%odom": ["nav_msgs::msg::dds_::Odometry_", rihs("nav_msgs/msg/Odometry")],
        "%hazard_detection": ["irobot_create_msgs::msg::dds_::HazardDetectionVector_",
                              rihs(ros_msgs.HAZARD_DETECTION_VECTOR)],
        "%scan": ["sensor_msgs::msg::dds_::LaserScan_", rihs(ros_msgs.LASER_SCAN)],
        "%ir_intensity": ["irobot_create_msgs::msg::dds_::IrIntensityVector_",
                          rihs(ros_msgs.IR_INTENSITY_VECTOR)],
        "%kidnap_status": ["irobot_create_msgs::msg::dds_::KidnapStatus_",
                           rihs(ros_msgs.KIDNAP_STATUS)],
        "%battery_state": ["sensor_msgs::msg::dds_::BatteryState_",
                           rihs(ros_msgs.BATTERY_STATE)],
        "%dock_status": ["irobot_create_msgs::msg::dds_::DockStatus_",
                         rihs(ros_msgs.DOCK_STATUS)],
        "%tf": ["tf2_msgs::msg::dds_::TFMessage_", rihs(ros_msgs.TF_MESSAGE)],
        "%tf_static": ["tf2_msgs::msg::dds_::TFMessage_", rihs(ros_msgs.TF_MESSAGE)]}
    # every sensor topic is subscribed with the sensor-data QoS (KEEP_LAST 5, BEST_EFFORT), the
    # tree as tf2's listeners subscribe it (KEEP_LAST 100, RELIABLE; /tf_static TRANSIENT_LOCAL)
    qos = {t[9]: t[12] for t in by_kind["MS"]}
    assert (qos.pop("%tf"), qos.pop("%tf_static")) == (rmw_zenoh.TF_QOS.keyexpr(),
                                                       rmw_zenoh.TF_STATIC_QOS.keyexpr())
    assert set(qos.values()) == {rmw_zenoh.SENSOR_QOS.keyexpr()}
    ids = [int(t[4]) for t in tokens]
    assert len(set(ids)) == len(ids)  # one entity id each within the node


def test_cmd_vel_moves_to_the_type_hash_the_robot_declares(net):
    """A robot whose Twist hash differs (another rosidl): its token, seen after start, wins."""
    start, user, _, _ = net
    other = "RIHS01_" + "ab" * 32
    bot, bridge = start(bot_kw={"cmd_hash": other, "tokens": False})
    assert bridge.pub_cmd.cmd_key.endswith(TWIST_HASH)  # nothing declared yet: computed
    bot.declare_cmd_sub(other)
    until(lambda: bridge.pub_cmd.cmd_key.endswith(other))
    assert bridge.pub_cmd.cmd_key == f"0/cmd_vel/{TWIST}/{other}"
    t0 = time.monotonic()

    def moving():
        return [c for c in bot.commands_since(t0) if c[1] == pytest.approx(0.1)]

    with Heartbeats(user, episode=0):
        user.put(protocol.key_plan(), _plan(0.1, 0.3, steps=3))  # 0.6 s of plan
        until(lambda: len(moving()) >= 5)
    assert len(moving()) >= 5

    def mp_hashes():
        return [t[11] for t in bot.bridge_tokens() if t[5] == "MP"]

    until(lambda: mp_hashes() == [other])
    assert mp_hashes() == [other]  # the old publisher token is gone


def test_humble_namespace_and_domain(net):
    """Humble's rmw_zenoh has no type hashes; a namespace and ROS_DOMAIN_ID shape every key."""
    start, user, obs, endpoint = net
    bot = RmwZenohTurtleBot(endpoint, domain=7, ns="tb4", cmd_hash="TypeHashNotSupported",
                            tokens=False, topic_hash="TypeHashNotSupported")
    assert bot.topics["odom"] == "7/tb4/odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"
    try:
        _, bridge = start(cfg_kw={"distro": "humble", "domain_id": 7, "namespace": "tb4"},
                          bot_first=False)
        assert bridge.pub_cmd.cmd_key == f"7/tb4/cmd_vel/{TWIST}/TypeHashNotSupported"
        until(lambda: _bridge_seen(bot))

        def odom_heard():
            return obs and obs[-1].odom.x == pytest.approx(1.5)

        def send():
            # sent until heard: the peers' links may still be settling (start, above)
            bot.put("image", ros_msgs.encode_image(np.zeros((60, 80, 3), np.uint8)))
            bot.put("odom", ros_msgs.encode_odometry(1.5, 0.0, 0.0))
            return until(odom_heard, 0.3)

        until(send)
        assert obs and obs[-1].odom.x == pytest.approx(1.5)
        t0 = time.monotonic()

        def moved():
            return any(c[1] == pytest.approx(0.15) for c in bot.commands_since(t0))

        with Heartbeats(user, episode=0):
            user.put(protocol.key_plan(), _plan(0.15, 0.0, steps=2))  # 0.4 s of plan
            until(moved)
        assert moved()
        (node,) = [t for t in bot.bridge_tokens() if t[5] == "NN"]
        assert node[1] == "7" and node[7] == "%tb4"
        (pub,) = [t for t in bot.bridge_tokens() if t[5] == "MP"]
        assert pub[9] == "%tb4%cmd_vel" and pub[11] == "TypeHashNotSupported"
    finally:
        bot.close()


def test_malformed_cdr_from_the_robot_is_dropped_and_counted(net, caplog):
    start, user, _, _ = net
    bot, bridge = start()
    before = bridge.backend.errors
    bot.put("hazard", b"\x00\x01\x00\x00garbage")

    def logged():
        return any("HazardDetectionVector" in r.message for r in caplog.records)

    until(lambda: bridge.backend.errors > before and logged())  # counted, then logged
    assert bridge.backend.errors == before + 1
    assert logged()

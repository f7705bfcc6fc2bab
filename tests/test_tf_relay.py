"""The robot's own /tf and /tf_static (issue 25): a stand-in TurtleBot 4 sends ``TFMessage`` CDR
serialized by rosbags, /tf at 50 Hz and /tf_static latched as each transport latches it
(zenoh-bridge-ros2dds's PublicationCache; rmw_zenoh's AdvancedPublisher with a cache), through
the real bridge onto ``aif/<robot>/tf`` and into the view's ``/tf`` channel and its MCAP; bad
messages are refused by name. Then the deploy ACLs and zenoh-bridge-ros2dds's admin space:
measured with real mTLS routers, the grant is what lets the bridge's queries through."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import re
import threading
import time

import pytest
import zenoh
import zenoh.ext
from conftest import free_port
from test_bridge_ros2 import FakeTurtleBot, _config, _until, robot_and_bridge
from test_security import DEPLOY, _conf, _read

from aifnav import certs, protocol, rmw_zenoh, ros_graph, ros_msgs
from aifnav.view.channels import TOPICS, View
from aifnav.view.replay import read_mcap
from services.robot_bridge.ros2 import Ros2Backend
from services.robot_bridge.service import Bridge, BridgeConfig
from services.view.service import ViewService

Q = math.sin(0.25), math.cos(0.25)  # a half-radian yaw
STATIC = [("base_link", "rplidar_link", (-0.04, 0.0, 0.193), (0.0, 0.0, Q[0], Q[1])),
          ("/base_link", "oakd_link", (0.06, 0.0, 0.244), (0.0, 0.0, 0.0, 1.0))]
TF_HZ = 50.0
STATIC_EVERY_S = 0.3  # the bridge's re-send, short for the tests (the default: 1 s)


class TfBot(FakeTurtleBot):
    """The camera-and-odom stand-in plus the robot's tree: ``odom`` → ``base_link`` on /tf at
    50 Hz (at y = 1, where the odometry says y = 0, so the two are told apart), and /tf_static
    latched as zenoh-bridge-ros2dds latches a TRANSIENT_LOCAL topic (route_publisher.rs): a
    PublicationCache whose queryable is ``@ros2_pub_cache/<its id>/tf_static``, answering with
    the samples under their own key."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(endpoint)
        self.static = ros_msgs.encode_tf(STATIC, stamp=100.0)
        zid = str(self.session.info.zid())
        self.cache = self.session.declare_queryable(f"@ros2_pub_cache/{zid}/tf_static",
                                                    self._latched)
        self.session.put(protocol.ROS_TF_STATIC, self.static)  # no one hears it yet
        self.sent = 0
        self.tf_thread = threading.Thread(target=self._tf, daemon=True)

    def _latched(self, query: zenoh.Query) -> None:
        query.reply(protocol.ROS_TF_STATIC, self.static)

    def _tf(self) -> None:
        k = 0
        while not self.stop.is_set():
            self.session.put(protocol.ROS_TF, ros_msgs.encode_tf(
                [("odom", "base_link", (0.01 * k, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))]))
            self.sent += 1
            k += 1
            self.stop.wait(1.0 / TF_HZ)

    def close(self) -> None:
        self.stop.set()
        self.tf_thread.join()
        self.cache.undeclare()
        super().close()


def tf_bot(endpoint: str) -> TfBot:
    bot = TfBot(endpoint)
    bot.thread.start()
    bot.tf_thread.start()
    return bot


@contextlib.contextmanager
def tf_net(endpoint):
    """(bot, bridge, user, relayed TfMessages) with the bridge re-sending /tf_static every
    STATIC_EVERY_S."""
    cfg = BridgeConfig(backend="ros2", monitor=False, tf_static_every_s=STATIC_EVERY_S)
    with robot_and_bridge(endpoint, make_bot=tf_bot, cfg=cfg) as (bot, bridge, user):
        got: list[protocol.TfMessage] = []
        user.declare_subscriber(protocol.key_tf(), lambda s: got.append(
            protocol.decode(protocol.TfMessage, s.payload.to_bytes())))
        yield bot, bridge, user, got


def _edges(msg) -> dict[tuple[str, str], object]:
    return {(t.parent_frame_id, t.child_frame_id): t for t in msg.transforms}


def test_tf_and_tf_static_reach_the_view_and_its_mcap_rate_limited(endpoint, tmp_path):
    with tf_net(endpoint) as (bot, bridge, user, got):
        view = View()
        view.record(tmp_path / "tf.mcap")
        svc = ViewService(user, view, report_hz=50.0, timeout=0.2)  # no selector: no report
        _until(lambda: any(m.static for m in got) and view.counts["robot_tf"] >= 3, 3.0,
               "the static tree and the robot's /tf at the view")
        t0, sent0, n0 = time.monotonic(), bot.sent, sum(not m.static for m in got)
        time.sleep(1.0)
        sent, dynamic = bot.sent - sent0, sum(not m.static for m in got) - n0
        steps = (time.monotonic() - t0) / bridge.cfg.dt
        svc.close()
        view.close()
    # the latched tree was fetched from the robot's cache (it was put before the bridge came)
    static = next(m for m in got if m.static)
    assert {(t.parent, t.child) for t in static.transforms} == {
        ("base_link", "rplidar_link"), ("base_link", "oakd_link")}  # tf2's '/' stripped
    lidar = next(t for t in static.transforms if t.child == "rplidar_link")
    assert lidar.translation == pytest.approx((-0.04, 0.0, 0.193))
    assert lidar.rotation == pytest.approx((0.0, 0.0, Q[0], Q[1]))
    assert lidar.stamp == pytest.approx(100.0)
    # /tf at 50 Hz leaves the bridge at most once per model step, the latest edge each time
    assert sent >= 30 and 0 < dynamic <= steps + 1, (sent, dynamic, steps)
    assert all(len(m.transforms) == 1 for m in got if not m.static)

    rec = read_mcap(tmp_path / "tf.mcap")[TOPICS["tf"]]
    assert {r.schema for r in rec} == {"foxglove.FrameTransforms"}
    statics = [r for r in rec if ("base_link", "rplidar_link") in _edges(r.message)]
    assert len(statics) >= 2  # re-sent: a client that joins the view late gets it too
    q = _edges(statics[0].message)["base_link", "rplidar_link"].rotation
    assert (q.z, q.w) == pytest.approx(Q)
    odom = [(r.log_time, _edges(r.message)["odom", "base_link"]) for r in rec
            if ("odom", "base_link") in _edges(r.message)]
    robots = [t for t, e in odom if e.translation.y == pytest.approx(1.0)]
    assert robots
    # the robot's odom -> base_link wins: none derived from odometry (y = 0) once it came
    assert not [t for t, e in odom if e.translation.y == 0.0 and t > robots[0]]


def test_the_static_tree_reaches_a_view_started_after_it_was_sent(endpoint):
    with tf_net(endpoint) as (bot, bridge, user, got):
        _until(lambda: any(m.static for m in got), 3.0, "the static tree relayed once")
        time.sleep(0.2)
        view = View()
        late = zenoh.open(_config(connect=endpoint, mode="client"))
        try:
            svc = ViewService(late, view, report_hz=50.0, timeout=0.2)
            t0 = time.monotonic()
            _until(lambda: view.counts["robot_tf"] and any(m.static for m in got
                                                            if m.stamp > time.time() - 0.1),
                   2 * STATIC_EVERY_S + 1.0, "the static tree at the late view")
            assert time.monotonic() - t0 < 2 * STATIC_EVERY_S + 0.5
            svc.close()
        finally:
            late.close()
            view.close()


BAD = [
    ("NaN", ros_msgs.encode_tf([("odom", "base_link", (math.nan, 0.0, 0.0), (0, 0, 0, 1))]),
     r"transforms\[0\]\.transform\.translation must be finite, got \(nan, 0\.0, 0\.0\)"),
    ("zero quaternion", ros_msgs.encode_tf([("odom", "base_link", (0, 0, 0), (0, 0, 0, 0))]),
     r"transforms\[0\]\.transform\.rotation must be a unit quaternion .* of norm 0"),
    ("too many", ros_msgs.encode_tf([("map", f"f{i}", (0, 0, 0), (0, 0, 0, 1))
                                     for i in range(protocol.MAX_TF_TRANSFORMS + 1)]),
     rf"transforms: {protocol.MAX_TF_TRANSFORMS + 1} transforms exceeds the cap"),
    ("overlong frame id", ros_msgs.encode_tf([("odom", "x" * 200, (0, 0, 0), (0, 0, 0, 1))]),
     r"transforms\[0\]\.child_frame_id must be 1 to 128 printable characters, got 200"),
    ("own parent", ros_msgs.encode_tf([("odom", "/odom", (0, 0, 0), (0, 0, 0, 1))]),
     r"child_frame_id must differ from its header\.frame_id, got 'odom'"),
    ("garbage", b"\x00\x01\x00\x00\xff\xff\xff\x7fjunk", r"TFMessage: malformed CDR"),
]


def test_bad_tf_messages_are_refused_by_name_and_the_bridge_goes_on(endpoint, caplog):
    caplog.set_level(logging.ERROR)
    with tf_net(endpoint) as (bot, bridge, user, got):
        _until(lambda: any(m.static for m in got), 3.0, "the static tree relayed")
        tree = sorted((t.parent, t.child) for t in next(m for m in got if m.static).transforms)
        for name, payload, why in BAD:
            for topic in (protocol.ROS_TF, protocol.ROS_TF_STATIC):
                caplog.clear()
                errors = bridge.backend.errors
                bot.session.put(topic, payload)
                _until(lambda e=errors: bridge.backend.errors > e, 2.0, f"{name} on {topic}")
                text = " ".join(r.getMessage() for r in caplog.records)
                assert f"dropped malformed {topic} from the robot" in text, (name, text)
                assert re.search(why, text), (name, why, text)
        # nothing of them was kept: the static tree is as it was, no bad edge went out
        n = len(got)
        _until(lambda: any(m.static for m in got[n:]), 2.0, "the static tree re-sent")
        assert sorted((t.parent, t.child) for t in got[-1].transforms if got[-1].static) \
            in (tree, [])
        last_static = next(m for m in reversed(got) if m.static)
        assert sorted((t.parent, t.child) for t in last_static.transforms) == tree
        assert all(t.child in ("base_link", "rplidar_link", "oakd_link")
                   for m in got for t in m.transforms)
        # and the bridge goes on: /tf still relayed, observations still made
        m, step = len(got), bridge.step
        _until(lambda: any(not x.static for x in got[m:]), 2.0, "/tf relayed after")
        _until(lambda: bridge.step > step + 2, 2.0, "observations after")


def test_rmw_zenoh_tf_static_latched_by_an_advanced_publisher_reaches_the_bridge(endpoint):
    """rmw_zenoh publishes TRANSIENT_LOCAL with an AdvancedPublisher and a cache (publisher
    detection on): published before the bridge subscribed, the tree still arrives."""
    router = zenoh.open(_config(listen=endpoint, mode="router"))
    conf = _config(connect=endpoint, mode="client")
    conf.insert_json5("timestamping/enabled", "true")  # as rmw_zenoh's session config has it
    robot = zenoh.open(conf)
    key = rmw_zenoh.topic_key(0, "/tf_static", ros_msgs.TF_MESSAGE,
                              rmw_zenoh.type_hash(ros_msgs.TF_MESSAGE, "jazzy"))
    pub = zenoh.ext.declare_advanced_publisher(robot, key, cache=zenoh.ext.CacheConfig(1),
                                               publisher_detection=True)
    pub.put(ros_msgs.encode_tf(STATIC, stamp=7.0, distro="jazzy"))
    session = zenoh.open(_config(connect=endpoint))
    cfg = BridgeConfig(backend="ros2", monitor=False, ros_transport="rmw_zenoh", distro="jazzy",
                       tf_static_every_s=STATIC_EVERY_S)
    bridge = Bridge(session, Ros2Backend(distro="jazzy"), cfg).start()
    try:
        _until(lambda: bridge.backend.static_tf()[0], 3.0, "the latched tree at the bridge")
        edges = {(t.parent, t.child): t for t in bridge.backend.static_tf()[0]}
        assert set(edges) == {("base_link", "rplidar_link"), ("base_link", "oakd_link")}
        assert edges["base_link", "rplidar_link"].stamp == pytest.approx(7.0)
        # its subscriber token says what tf2's StaticListenerQoS says: transient local, 100
        tokens = [str(r.ok.key_expr) for r in robot.liveliness().get("@ros2_lv/0/**",
                                                                   timeout=1.0) if r.ok]
        (tok,) = [t for t in tokens if "/MS/" in t and "%tf_static/" in t]
        assert tok.endswith("/:1:,100:,:,:,,")
    finally:
        bridge.close()
        pub.undeclare()
        for s in (session, robot, router):
            s.close()


# ------------------------------------------------------------------ the ACLs and the admin space


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    root = tmp_path_factory.mktemp("tls")
    certs.make_all(root, robot_hosts=("127.0.0.2",))
    return root


def _acl_without_admin(acl: dict) -> dict:
    """``acl`` as it was before the admin-space grant: every ``ros2_admin-`` rule gone."""
    rules = [r for r in acl["rules"] if not r["id"].startswith("ros2_admin-")]
    keep = {r["id"] for r in rules}
    return acl | {"rules": rules, "policies": [p | {"rules": [r for r in p["rules"] if r in keep]}
                                               for p in acl["policies"]]}


def _route_value() -> str:
    return json.dumps({"ros2_name": "/cmd_vel", "ros2_type": ros_msgs.TWIST_STAMPED,
                       "zenoh_key_expr": "cmd_vel", "local_nodes": ["/create3_republisher"]})


def _admin(session: zenoh.Session):
    """zenoh-bridge-ros2dds's admin space, as tests/standin_robots.py answers it: one route."""
    zid = str(session.info.zid())

    def on_query(query: zenoh.Query) -> None:
        query.reply(f"@/{zid}/ros2/route/topic/sub/cmd_vel", _route_value())
    return session.declare_queryable(f"@/{zid}/ros2/**", on_query)


def _routes(session: zenoh.Session) -> list[str]:
    key = ros_graph.ros2dds_route_key(ros_graph.SUB, "cmd_vel")
    return [ros_graph.parse_ros2dds_route(str(r.ok.key_expr), r.ok.payload.to_bytes()).msgtype
            for r in session.get(key, timeout=1.0) if r.ok is not None]


@pytest.mark.parametrize("grant", [True, False], ids=["shipped ACL", "without the grant"])
@pytest.mark.parametrize("where", ["robot's router", "aifnav router"])
def test_the_admin_space_answers_the_bridge_and_the_operator_only_with_the_grant(pki, where,
                                                                                grant):
    """The robot's own router (tls-turtlebot4.json5: zenoh-bridge-ros2dds runs in it, so its
    admin queryable is the router's own) and the aifnav router (tls-router.json5, the robot a
    client of it). With the shipped ACL the bridge gets the route (and, on the aifnav router,
    the operator's doctor); the viewer, which the grant leaves out, gets none. Without the
    grant nobody does: zenoh's ACL does filter admin-space queries, so the grant matters."""
    robot_side = where == "robot's router"
    path = DEPLOY / ("tls-turtlebot4.json5" if robot_side else "tls-router.json5")
    port = free_port()
    conf = _conf(path, pki, certs.ROBOT if robot_side else certs.ROUTER,
                 f"tls/127.0.0.1:{port}", router=True)
    acl = _read(path)["access_control"]
    conf.insert_json5("access_control", json.dumps(acl if grant else _acl_without_admin(acl)))
    conf.insert_json5("scouting/delay", "0")
    if robot_side:  # the robot's certificate names the robot: reach it by that name
        conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.2:{port}"]))
    host = "127.0.0.2" if robot_side else "localhost"
    opened = []

    def client(cn: str) -> zenoh.Session:
        c = _conf(DEPLOY / "tls-operator.json5", pki, cn, f"tls/{host}:{port}")
        opened.append(zenoh.open(c))
        return opened[-1]

    with zenoh.open(conf) as router:
        decl = _admin(router if robot_side else client(certs.ROBOT))
        try:
            bridge, operator, viewer = (client("aifnav-bridge"), client("aifnav-operator"),
                                        client("aifnav-viewer"))
            time.sleep(0.3)
            got = {"bridge": _routes(bridge), "operator": _routes(operator),
                   "viewer": _routes(viewer)}
            want = {"bridge": grant, "operator": grant and not robot_side, "viewer": False}
            assert {k: bool(v) for k, v in got.items()} == want, got
            if grant:
                assert got["bridge"] == [ros_msgs.TWIST_STAMPED]
        finally:
            decl.undeclare()
            for s in opened:
                s.close()


def test_the_admin_grant_is_read_only_and_in_both_deploy_acls():
    for acl, askers in [(certs.acl_config(), {"bridge", "operator"}),
                        (certs.robot_acl_config(), {"bridge"})]:
        admin = [r for r in acl["rules"] if "@/*/ros2/**" in r["key_exprs"]]
        assert admin and all(r["key_exprs"] == ["@/*/ros2/**"] for r in admin)
        assert not any({"put", "delete"} & set(r["messages"]) for r in admin)
        ask = {r["id"] for r in admin if r["flows"] == ["ingress"] and r["messages"] == ["query"]}
        assert ask == {"ros2_admin-ask"}
        holders = {p["subjects"][0] for p in acl["policies"] if "ros2_admin-ask" in p["rules"]}
        assert holders == askers
    # the view's key: the bridge writes it, the viewer and the operator read it
    tf = {r["id"]: r for r in certs.acl_config()["rules"] if r["key_exprs"] == ["aif/*/tf"]}
    readers = {p["subjects"][0] for p in certs.acl_config()["policies"]
               if "tf-subscribe" in p["rules"]}
    assert set(tf) >= {"tf-write", "tf-subscribe"} and readers == {"operator", "viewer"}

"""How the ``ros2`` backend's topics reach the robot: ``ros2dds`` or ``rmw_zenoh`` (DESIGN §4).

- ``ros2dds``: the robot runs ``zenoh-bridge-ros2dds`` beside its DDS graph; a topic is the Zenoh
  key of its name (``cmd_vel``, under the bridge's namespace), samples are bare CDR.
- ``rmw_zenoh``: the robot's nodes run ``rmw_zenoh_cpp`` and are Zenoh sessions themselves; the
  bridge joins their graph as one more node (:mod:`aifnav.rmw_zenoh` spells every key, token and
  attachment as rmw_zenoh's design document does). Subscribers take any type hash (a robot whose
  message packages differ still delivers; the CDR decoder then judges the bytes); ``cmd_vel`` is
  published on the exact key the robot's own ``cmd_vel`` subscriber declared in its liveliness
  token, else on the one computed from the local type description, and moves to the robot's key
  when its token appears later.

The velocity topic is ``--cmd-topic`` (default ``cmd_vel``) and its type follows what the robot's
subscribers of it declare (issue 25; :mod:`aifnav.ros_graph`): their liveliness tokens on
rmw_zenoh, zenoh-bridge-ros2dds's admin-space route on ros2dds (asked at start and every
``RECHECK_S``: the admin space answers queries, it pushes nothing). A robot that declares
``TwistStamped`` where the bridge started for ``Twist`` (or the reverse) is followed, with one
INFO; one that declares a type the bridge cannot encode gets one ERROR naming the topic, the
declared type and what the bridge publishes, and on ros2dds no command (the robot's bridge would
write our bytes into a reader of the other type), never a silent mismatch.

A link is what the bridge keeps as ``pub_cmd``: ``send(v, w)`` commands the robot (encoded and
put under one lock, so a type switch never puts one type's bytes on the other's key),
``undeclare()`` leaves its graph.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable

import zenoh
import zenoh.ext

from aifnav import protocol, rmw_zenoh, ros_graph

log = logging.getLogger(__name__)

ROS_TRANSPORTS = ("ros2dds", "rmw_zenoh")

Handler = Callable[[zenoh.Sample], None]

# the robot topics published TRANSIENT_LOCAL (latched): what was sent before the bridge
# subscribed is asked for at start. ros2dds: zenoh-bridge-ros2dds keeps such a topic in a
# PublicationCache whose queryable is ``@ros2_pub_cache/<bridge id>/<key>`` (route_publisher.rs,
# ``KE_PREFIX_PUB_CACHE``: what its own remote routes fetch); rmw_zenoh: the robot's publisher is
# an AdvancedPublisher with a cache, read by an AdvancedSubscriber with history (rmw_zenoh's
# rmw_publisher_data.cpp / rmw_subscription_data.cpp for TRANSIENT_LOCAL)
LATCHED = {protocol.ROS_TF_STATIC}
ROS2DDS_PUB_CACHE = "@ros2_pub_cache"
# the QoS an rmw_zenoh subscriber token declares per topic (default: the sensor profile)
RMW_QOS = {protocol.ROS_TF: rmw_zenoh.TF_QOS, protocol.ROS_TF_STATIC: rmw_zenoh.TF_STATIC_QOS}

# how often a ros2dds link asks zenoh-bridge-ros2dds's admin space again for the velocity
# topic's subscribers (the robot's base may come up, or restart with another type, after us)
RECHECK_S = 1.0


class CmdType:
    """The velocity topic's type, following what the robot's subscribers of it declare.

    ``backend`` encodes the commands (``cmd_type``, ``set_cmd_type``). :meth:`follow` is called
    under the link's lock with every fresh view of the declared types."""

    def __init__(self, topic: str, backend, transport_: str) -> None:
        self.topic, self.backend, self.transport = topic, backend, transport_
        self.agreed = True  # False: the robot declares only types the bridge cannot encode
        self._refused: frozenset[str] | None = None  # the declared types last refused
        self._told_none = False

    def follow(self, declared: Iterable[str]) -> bool:
        """True when the type to publish changed (the caller re-declares what names it)."""
        declared = frozenset(declared)
        ours = self.backend.cmd_type
        if not declared and not self._told_none:
            self._told_none = True
            where = ("no route in zenoh-bridge-ros2dds's admin space, or no admin space answers "
                     "(an ACL, an old bridge)" if self.transport == ros_graph.ROS2DDS else
                     "no rmw_zenoh liveliness token")
            log.info("no subscriber of %s declared on the robot yet (%s): publishing %s; the "
                     "type follows the robot's subscriber once it declares one", self.topic,
                     where, ours)
        msgtype = ros_graph.agree_cmd_type(ours, declared)
        if msgtype is None:
            if self._refused != declared:  # once per view: not at every recheck or re-token
                self._refused = declared
                sent = ("no command is sent (ros2dds would write them into a reader of the "
                        "other type)" if self.transport == ros_graph.ROS2DDS else
                        f"commands go on the {ours} key, which no robot subscriber hears")
                log.error("robot's subscriber of %s declares %s; the bridge publishes %s and "
                          "can encode only %s: %s. Point --cmd-topic at a Twist or "
                          "TwistStamped input (aifnav doctor lists them)", self.topic,
                          " and ".join(sorted(declared)), ours, " or ".join(ros_graph.CMD_TYPES),
                          sent)
            self.agreed = False
            return False
        self.agreed = True
        if declared:  # a subscriber gone a moment (restarting) is not a new view when it is back
            self._refused = None
        if msgtype == ours:
            return False
        self.backend.set_cmd_type(msgtype)
        log.info("robot's subscriber of %s declares %s: publishing %s, not %s", self.topic,
                 msgtype, msgtype, ours)
        return True


class Ros2DdsLink:
    """Topics as ``zenoh-bridge-ros2dds`` maps them: ``<namespace>/<topic>``, bare CDR."""

    def __init__(self, session: zenoh.Session, handlers: dict[str, Handler], backend,
                 cmd_topic: str = protocol.ROS_CMD_VEL, namespace: str = "",
                 discover_s: float = 1.0, recheck_s: float | None = None) -> None:
        self.session, self.backend = session, backend
        self.cmd_key = protocol.ros_key(cmd_topic, namespace)
        self.cmd = CmdType("/" + self.cmd_key, backend, ros_graph.ROS2DDS)
        self._route_key = ros_graph.ros2dds_route_key(ros_graph.SUB, self.cmd_key)
        self._odd: set[str] = set()  # routes not as the plugin writes them, warned of once
        self._lock = threading.Lock()
        # a stop must not queue behind anything else on the link
        self._pub = session.declare_publisher(self.cmd_key, priority=zenoh.Priority.REAL_TIME,
                                              express=True)
        self._subs = [session.declare_subscriber(protocol.ros_key(topic, namespace), handler)
                      for topic, handler in handlers.items()]
        for topic in LATCHED & handlers.keys():  # what the robot latched before we subscribed
            self._fetch(protocol.ros_key(topic, namespace), handlers[topic], discover_s)
        self._check(discover_s)
        self._stop = threading.Event()
        self._recheck_s = RECHECK_S if recheck_s is None else recheck_s
        self._watcher = threading.Thread(target=self._watch, name="ros2dds-cmd-type",
                                         daemon=True)
        self._watcher.start()

    def _fetch(self, key: str, handler: Handler, timeout: float) -> None:
        """Every sample zenoh-bridge-ros2dds's PublicationCache of ``key`` holds, to ``handler``
        (none answers: nothing latched yet, or an older bridge; live samples come anyway)."""
        # the cache answers with each sample's own key (``key``), disjoint from the query's
        for reply in self.session.get(f"{ROS2DDS_PUB_CACHE}/*/{key}", timeout=timeout,
                                      accept_replies=zenoh.ReplyKeyExpr.ANY):
            if reply.ok is not None:
                handler(reply.ok)

    def _declared(self, timeout: float) -> set[str]:
        """The types the robot's subscribers of the velocity topic declare, from every
        zenoh-bridge-ros2dds's admin space (empty: none, or no admin space answers)."""
        types = set()
        for reply in self.session.get(self._route_key, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                route = ros_graph.parse_ros2dds_route(str(reply.ok.key_expr),
                                                      reply.ok.payload.to_bytes())
            except protocol.ProtocolError as exc:
                if str(reply.ok.key_expr) not in self._odd:  # once, not at every recheck
                    self._odd.add(str(reply.ok.key_expr))
                    log.warning("ignored zenoh-bridge-ros2dds route: %s", exc)
                continue
            if route.nodes:  # a route serving only a remote bridge is no robot subscriber
                types.add(route.msgtype)
        return types

    def _check(self, timeout: float) -> None:
        declared = self._declared(timeout)
        with self._lock:
            self.cmd.follow(declared)

    def _watch(self) -> None:
        while not self._stop.wait(self._recheck_s):
            try:
                self._check(self._recheck_s)
            except zenoh.ZError as exc:  # the session closing under us: nothing left to follow
                log.debug("cmd type watcher stopped: %s", exc)
                return

    @property
    def cmd_type(self) -> str:
        return self.backend.cmd_type

    def send(self, v: float, w: float) -> None:
        with self._lock:
            if self.cmd.agreed:
                self._pub.put(self.backend.command(v, w))

    def put(self, payload: bytes) -> None:
        """A payload as it is (no type check: :meth:`send` is what the bridge uses)."""
        self._pub.put(payload)

    def undeclare(self) -> None:
        self._stop.set()
        self._watcher.join(timeout=2.0 * self._recheck_s + 1.0)
        for d in (*self._subs, self._pub):
            d.undeclare()


class RmwZenohLink:
    """The bridge as an rmw_zenoh node: one ``NN`` token, an ``MS`` token and subscriber per
    robot topic, an ``MP`` token and publisher for ``cmd_vel`` with rmw_zenoh's attachment."""

    def __init__(self, session: zenoh.Session, handlers: dict[str, Handler], backend,
                 cmd_topic: str = protocol.ROS_CMD_VEL, namespace: str = "", domain_id: int = 0,
                 node_name: str = "aifnav_bridge", discover_s: float = 1.0) -> None:
        self.session, self.domain_id, self.distro = session, domain_id, backend.distro
        self.backend = backend
        topic_types = backend.topic_types()
        self.ns = rmw_zenoh.node_namespace(namespace)
        self.node = rmw_zenoh.Entity(domain_id, str(session.info.zid()), 0, 0, rmw_zenoh.NODE,
                                     namespace=self.ns, node_name=node_name)
        self.cmd_name = rmw_zenoh.fully_qualified(cmd_topic, namespace)
        self.cmd = CmdType(self.cmd_name, backend, ros_graph.RMW_ZENOH)
        self._lock = threading.Lock()
        self._robot_hashes: dict[tuple[str, str], str] = {}  # (name, type) → robot's hash
        self._cmd_subs: dict[str, str] = {}  # the robot's cmd subscribers: token → type
        self._seq = 0
        self._decls: list = []
        self._pub = self._pub_token = None
        self.cmd_key = ""
        self.cmd_entity: rmw_zenoh.Entity | None = None
        # 1. the robot's graph first: its cmd_vel subscriber's type hash decides our key
        for reply in session.liveliness().get(rmw_zenoh.graph_keyexpr(domain_id),
                                              timeout=discover_s):
            if reply.ok is not None:
                self._learn(str(reply.ok.key_expr), True)
        # with history: a token the first look missed (a session just opened may ask before
        # the router has told it the graph) still arrives, as a PUT
        self._graph_sub = session.liveliness().declare_subscriber(
            rmw_zenoh.graph_keyexpr(domain_id), self._on_graph, history=True)
        # 2. this node and its endpoints, each with the token `ros2 topic list` reads
        self._decls.append(session.liveliness().declare_token(self.node.token()))
        for entity_id, (topic, handler) in enumerate(handlers.items(), start=1):
            name, msgtype = rmw_zenoh.fully_qualified(topic, namespace), topic_types[topic]
            any_hash = rmw_zenoh.topic_key(domain_id, name, msgtype, "*")
            qos = RMW_QOS.get(topic, rmw_zenoh.SENSOR_QOS)
            if topic in LATCHED:  # the robot's cache answers what it latched before we came
                self._decls.append(zenoh.ext.declare_advanced_subscriber(
                    session, any_hash, handler, history=zenoh.ext.HistoryConfig(
                        detect_late_publishers=True, max_samples=qos.depth)))
            else:
                self._decls.append(session.declare_subscriber(any_hash, handler))
            sub = self._endpoint(entity_id, rmw_zenoh.SUBSCRIPTION, name, msgtype,
                                 self._hash_for(name, msgtype), qos)
            self._decls.append(session.liveliness().declare_token(sub.token()))
        self._cmd_id = len(handlers) + 1
        with self._lock:
            self.cmd.follow(self._cmd_subs.values())
            self._declare_cmd()

    @property
    def cmd_type(self) -> str:
        return self.backend.cmd_type

    # ------------------------------------------------------------------ graph

    def _hash_for(self, name: str, msgtype: str) -> str:
        return self._robot_hashes.get((name, msgtype)) or rmw_zenoh.type_hash(msgtype,
                                                                              self.distro)

    def _learn(self, key: str, alive: bool) -> bool:
        """Record a robot endpoint token (its type hash; a subscriber of the cmd topic, coming
        or going, and its type); True when that changed anything."""
        try:
            entity = rmw_zenoh.parse_token(key)
        except protocol.ProtocolError as exc:
            log.debug("ignored liveliness token: %s", exc)
            return False
        if entity.kind == rmw_zenoh.NODE or entity.zid == self.node.zid:
            return False
        slot = (entity.topic, entity.msgtype)
        is_cmd_sub = entity.kind == rmw_zenoh.SUBSCRIPTION and entity.topic == self.cmd_name
        with self._lock:
            new = False
            if alive:
                new = self._robot_hashes.get(slot) != entity.type_hash
                self._robot_hashes[slot] = entity.type_hash
            if is_cmd_sub and alive:
                new |= self._cmd_subs.get(key) != entity.msgtype
                self._cmd_subs[key] = entity.msgtype
            elif is_cmd_sub:
                new |= self._cmd_subs.pop(key, None) is not None
        return new

    def _on_graph(self, sample: zenoh.Sample) -> None:
        if not self._learn(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT):
            return
        with self._lock:
            if self.cmd_entity is None:  # still starting: _declare_cmd will use what was learnt
                return
            if self.cmd.follow(self._cmd_subs.values()):
                self._declare_cmd()
            elif self._hash_for(self.cmd_name, self.cmd_type) != self.cmd_entity.type_hash:
                log.info("robot's %s uses type hash %s: moving cmd_vel there", self.cmd_name,
                         self._hash_for(self.cmd_name, self.cmd_type))
                self._declare_cmd()

    def _endpoint(self, entity_id: int, kind: str, name: str, msgtype: str, hash_: str,
                  qos: rmw_zenoh.Qos) -> rmw_zenoh.Entity:
        n = self.node
        return rmw_zenoh.Entity(n.domain_id, n.zid, n.node_id, entity_id, kind, n.namespace,
                                n.node_name, n.enclave, name, msgtype, hash_, qos.keyexpr())

    def _declare_cmd(self) -> None:
        """(Re)declare the cmd_vel publisher and its MP token on the current type hash; the
        caller holds the lock. A new key is a new entity: its own id and GID, seq from 1."""
        for d in (self._pub_token, self._pub):
            if d is not None:
                d.undeclare()
        hash_ = self._hash_for(self.cmd_name, self.cmd_type)
        self.cmd_entity = self._endpoint(self._cmd_id, rmw_zenoh.PUBLISHER, self.cmd_name,
                                         self.cmd_type, hash_, rmw_zenoh.COMMAND_QOS)
        self._cmd_id += 1
        self._gid = self.cmd_entity.gid()
        self._seq = 0
        self.cmd_key = rmw_zenoh.topic_key(self.domain_id, self.cmd_name, self.cmd_type, hash_)
        # RELIABLE, KEEP_LAST → reliable transport, congestion DROP (rmw_publisher_data.cpp)
        self._pub = self.session.declare_publisher(
            self.cmd_key, reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.DROP)
        self._pub_token = self.session.liveliness().declare_token(self.cmd_entity.token())

    # ------------------------------------------------------------------ link

    def send(self, v: float, w: float) -> None:
        # on rmw_zenoh the key names the type: a refused type only goes unheard, so still sent
        with self._lock:
            self._put(self.backend.command(v, w))

    def put(self, payload: bytes) -> None:
        """A payload as it is (no type check: :meth:`send` is what the bridge uses)."""
        with self._lock:
            self._put(payload)

    def _put(self, payload: bytes) -> None:
        self._seq += 1
        att = rmw_zenoh.Attachment(self._seq, time.time_ns(), self._gid)
        self._pub.put(payload, attachment=att.encode())

    def undeclare(self) -> None:
        with self._lock:
            self._graph_sub.undeclare()
            for d in (self._pub_token, self._pub, *reversed(self._decls)):
                d.undeclare()
            self._decls.clear()


def open_link(session: zenoh.Session, backend, handlers: dict[str, Handler], transport_: str,
              namespace: str = "", domain_id: int = 0, cmd_topic: str = protocol.ROS_CMD_VEL):
    """The link of ``transport_`` (``ROS_TRANSPORTS``) for a ``ros2`` backend's topics."""
    if transport_ == "ros2dds":
        return Ros2DdsLink(session, handlers, backend, cmd_topic, namespace)
    if transport_ == "rmw_zenoh":
        return RmwZenohLink(session, handlers, backend, cmd_topic, namespace, domain_id)
    raise ValueError(f"ros transport must be one of {ROS_TRANSPORTS}, got {transport_!r}")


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

A link is what the bridge keeps as ``pub_cmd``: ``put(payload)`` commands the robot,
``undeclare()`` leaves its graph.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh

from aifnav import protocol, rmw_zenoh

log = logging.getLogger(__name__)

ROS_TRANSPORTS = ("ros2dds", "rmw_zenoh")

Handler = Callable[[zenoh.Sample], None]


class Ros2DdsLink:
    """Topics as ``zenoh-bridge-ros2dds`` maps them: ``<namespace>/<topic>``, bare CDR."""

    def __init__(self, session: zenoh.Session, handlers: dict[str, Handler], cmd_topic: str,
                 namespace: str = "") -> None:
        self.cmd_key = protocol.ros_key(cmd_topic, namespace)
        # a stop must not queue behind anything else on the link
        self._pub = session.declare_publisher(self.cmd_key, priority=zenoh.Priority.REAL_TIME,
                                              express=True)
        self._subs = [session.declare_subscriber(protocol.ros_key(topic, namespace), handler)
                      for topic, handler in handlers.items()]

    def put(self, payload: bytes) -> None:
        self._pub.put(payload)

    def undeclare(self) -> None:
        for d in (*self._subs, self._pub):
            d.undeclare()


class RmwZenohLink:
    """The bridge as an rmw_zenoh node: one ``NN`` token, an ``MS`` token and subscriber per
    robot topic, an ``MP`` token and publisher for ``cmd_vel`` with rmw_zenoh's attachment."""

    def __init__(self, session: zenoh.Session, handlers: dict[str, Handler],
                 topic_types: dict[str, str], cmd_topic: str, cmd_type: str,
                 namespace: str = "", domain_id: int = 0, distro: str = "jazzy",
                 node_name: str = "aifnav_bridge", discover_s: float = 1.0) -> None:
        self.session, self.domain_id, self.distro = session, domain_id, distro
        self.ns = rmw_zenoh.node_namespace(namespace)
        self.node = rmw_zenoh.Entity(domain_id, str(session.info.zid()), 0, 0, rmw_zenoh.NODE,
                                     namespace=self.ns, node_name=node_name)
        self.cmd_name = rmw_zenoh.fully_qualified(cmd_topic, namespace)
        self.cmd_type = cmd_type
        self._lock = threading.Lock()
        self._robot_hashes: dict[tuple[str, str], str] = {}  # (name, type) → robot's hash
        self._seq = 0
        self._decls: list = []
        self._pub = self._pub_token = None
        self.cmd_key = ""
        self.cmd_entity: rmw_zenoh.Entity | None = None
        # 1. the robot's graph first: its cmd_vel subscriber's type hash decides our key
        for reply in session.liveliness().get(rmw_zenoh.graph_keyexpr(domain_id),
                                              timeout=discover_s):
            if reply.ok is not None:
                self._learn(str(reply.ok.key_expr))
        self._graph_sub = session.liveliness().declare_subscriber(
            rmw_zenoh.graph_keyexpr(domain_id), self._on_graph)
        # 2. this node and its endpoints, each with the token `ros2 topic list` reads
        self._decls.append(session.liveliness().declare_token(self.node.token()))
        for entity_id, (topic, handler) in enumerate(handlers.items(), start=1):
            name, msgtype = rmw_zenoh.fully_qualified(topic, namespace), topic_types[topic]
            any_hash = rmw_zenoh.topic_key(domain_id, name, msgtype, "*")
            self._decls.append(session.declare_subscriber(any_hash, handler))
            sub = self._endpoint(entity_id, rmw_zenoh.SUBSCRIPTION, name, msgtype,
                                 self._hash_for(name, msgtype), rmw_zenoh.SENSOR_QOS)
            self._decls.append(session.liveliness().declare_token(sub.token()))
        self._cmd_id = len(handlers) + 1
        with self._lock:
            self._declare_cmd()

    # ------------------------------------------------------------------ graph

    def _hash_for(self, name: str, msgtype: str) -> str:
        return self._robot_hashes.get((name, msgtype)) or rmw_zenoh.type_hash(msgtype,
                                                                              self.distro)

    def _learn(self, key: str) -> bool:
        """Record the type hash of a robot endpoint token; True when it is new."""
        try:
            entity = rmw_zenoh.parse_token(key)
        except protocol.ProtocolError as exc:
            log.debug("ignored liveliness token: %s", exc)
            return False
        if entity.kind == rmw_zenoh.NODE or entity.zid == self.node.zid:
            return False
        slot = (entity.topic, entity.msgtype)
        with self._lock:
            new = self._robot_hashes.get(slot) != entity.type_hash
            self._robot_hashes[slot] = entity.type_hash
        return new

    def _on_graph(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT or not self._learn(str(sample.key_expr)):
            return
        with self._lock:
            if self.cmd_entity is None:  # still starting: _declare_cmd will use the hash learnt
                return
            if self._hash_for(self.cmd_name, self.cmd_type) != self.cmd_entity.type_hash:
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

    def put(self, payload: bytes) -> None:
        with self._lock:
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
              namespace: str = "", domain_id: int = 0):
    """The link of ``transport_`` (``ROS_TRANSPORTS``) for a ``ros2`` backend's topics."""
    if transport_ == "ros2dds":
        return Ros2DdsLink(session, handlers, protocol.ROS_CMD_VEL, namespace)
    if transport_ == "rmw_zenoh":
        return RmwZenohLink(session, handlers, backend.topic_types(), protocol.ROS_CMD_VEL,
                            backend.cmd_type, namespace, domain_id, backend.distro)
    raise ValueError(f"ros transport must be one of {ROS_TRANSPORTS}, got {transport_!r}")


"""ROS 2 over ``rmw_zenoh_cpp`` spelled exactly as rmw_zenoh spells it, with no ROS install.

With ``rmw_zenoh`` (ROS 2 Jazzy and later; a Humble build exists too) the robot's own nodes are
Zenoh sessions behind a Zenoh router on the robot, so aifnav can talk to them with no bridge
process. Everything here follows rmw_zenoh's design document (``docs/design.md`` in
ros2/rmw_zenoh, cited below by section title) and its source where the document is terse
(``liveliness_utils.cpp``, ``qos.cpp``, ``attachment_helpers.cpp``, ``rmw_publisher_data.cpp``):

- **data keys** ("Topic and Service name mapping to Zenoh key expressions"):
  ``<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>``, the name without its leading
  slash, the type as DDS names it (``geometry_msgs::msg::dds_::Twist_``), the hash REP-2016's
  ``RIHS01_<sha256>`` (Humble has no type hashes: ``TypeHashNotSupported``);
- **liveliness tokens** ("Graph Cache"): ``@ros2_lv/<domain_id>/<session_id>/<node_id>/<node_id>/
  NN/<enclave>/<namespace>/<node_name>`` for a node, and for an endpoint ``.../<entity_id>/<MP|MS>
  /<enclave>/<namespace>/<node_name>/<name>/<type_name>/<type_hash>/<qos>``, each name *mangled*
  (``/`` → ``%``), the empty namespace and enclave as ``%`` ("Namespaces"); ``ros2 topic list``
  on the robot builds its graph from these;
- **the attachment** on every published sample ("Publishers"): 8-byte little-endian int64 sequence
  number (from 1), 8-byte little-endian int64 source timestamp (ns since the UNIX epoch), one
  byte with the GID's length (16), the 16-byte GID. The GID is the 128-bit XXH3 of the entity's
  liveliness key expression, low 64 bits then high 64 bits, little-endian (``Entity::Entity``);
- **QoS in tokens** (``qos_to_keyexpr``): ``<reliability>:<durability>:<history>,<depth>:
  <deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``, each field empty when it
  equals rmw_zenoh's default (RELIABLE, VOLATILE, KEEP_LAST 42, infinite durations, AUTOMATIC;
  "Quality of Service").

No Zenoh here (DESIGN §2): these are strings and bytes; ``services/robot_bridge/ros_link.py``
declares them. Malformed input from the network raises :class:`aifnav.protocol.ProtocolError`
naming the field and the value; bad arguments raise ValueError the same way.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import xxhash

from aifnav import ros_msgs
from aifnav.protocol import ProtocolError

ADMIN_SPACE = "@ros2_lv"  # a hermetic namespace chunk: * and ** never match it ("Graph Cache")
NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT = "NN", "MP", "MS", "SS", "SC"
ENTITY_KINDS = (NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT)
TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"  # distributions before Iron have no type hash
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE since Iron; "currently always 16" ("Publishers")
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE

# rmw_qos_*_policy_e values (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2

_NAME_RE = re.compile(r"^[A-Za-z0-9_/]+$")
_HASH_RE = re.compile(rf"^(RIHS01_[0-9a-f]{{64}}|{TYPE_HASH_NOT_SUPPORTED})$")


# --------------------------------------------------------------------------- names


def fully_qualified(topic: str, namespace: str = "") -> str:
    """``topic`` under ``namespace`` as ROS writes a fully qualified name: ``/ns/topic``."""
    parts = []
    for field, value in (("namespace", namespace), ("topic", topic)):
        value = value.strip("/")
        if value and (not _NAME_RE.match(value) or "//" in value):
            raise ValueError(f"ROS {field} may hold letters, digits, '_' and single '/', "
                             f"got {value!r}")
        if value:
            parts.append(value)
    if not topic.strip("/"):
        raise ValueError(f"ROS topic must not be empty, got {topic!r}")
    return "/" + "/".join(parts)


def node_namespace(namespace: str = "") -> str:
    """A node's namespace as rcl hands it to the RMW: ``/`` when empty, else ``/ns``."""
    ns = namespace.strip("/")
    return "/" + ns if ns else "/"


def mangle(name: str) -> str:
    """Every ``/`` → ``%`` ("Graph Cache": a mangled name)."""
    return name.replace("/", "%")


def demangle(name: str) -> str:
    return name.replace("%", "/")


def dds_type_name(msgtype: str) -> str:
    """``pkg/msg/Name`` → ``pkg::msg::dds_::Name_``, the type name as declared in DDS."""
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts) or parts[1] not in ("msg", "srv"):
        raise ValueError(f"ROS type must be 'package/msg/Name', got {msgtype!r}")
    return f"{parts[0]}::{parts[1]}::dds_::{parts[2]}_"


def ros_type_name(dds: str) -> str:
    """``pkg::msg::dds_::Name_`` → ``pkg/msg/Name`` (ProtocolError when it is not of that form)."""
    parts = dds.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or len(parts[3]) < 2:
        raise ProtocolError(f"type_name: expected 'pkg::msg::dds_::Name_', got {dds!r}")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def type_hash(msgtype: str, distro: str = ros_msgs.DEFAULT_DISTRO) -> str:
    """REP-2016 ``RIHS01_…`` of ``msgtype`` in ``distro``'s typestore (rosbags computes it from the
    type description, as rosidl does); ``TypeHashNotSupported`` on Humble, which has none."""
    if distro == "humble":
        ros_msgs.typestore(distro)  # validates the distro
        return TYPE_HASH_NOT_SUPPORTED
    store = ros_msgs.typestore(distro)
    if msgtype not in store.fielddefs:
        raise ValueError(f"ROS type {msgtype!r} is not in the {distro} typestore")
    return store.hash_rihs01(msgtype)


def topic_key(domain_id: int, name: str, msgtype: str, hash_: str) -> str:
    """``<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>`` ("Topic and Service name
    mapping to Zenoh key expressions"); ``hash_`` may be ``*`` to match any type hash."""
    _check_domain(domain_id)
    if hash_ != "*":
        _check_hash(hash_, ValueError)
    return f"{domain_id}/{name.strip('/')}/{dds_type_name(msgtype)}/{hash_}"


def _check_domain(domain_id: int) -> None:
    if not isinstance(domain_id, int) or not 0 <= domain_id <= 232:
        raise ValueError(f"ROS_DOMAIN_ID must be an integer in [0, 232], got {domain_id!r}")


def _check_hash(hash_: str, exc: type[Exception]) -> str:
    if not _HASH_RE.match(hash_):
        raise exc(f"type_hash: expected 'RIHS01_<64 hex>' or '{TYPE_HASH_NOT_SUPPORTED}', "
                  f"got {hash_!r}")
    return hash_


# --------------------------------------------------------------------------- QoS


@dataclass(frozen=True)
class Qos:
    """The QoS fields an endpoint token encodes (deadline, lifespan, liveliness are left at
    rmw_zenoh's defaults: infinite, AUTOMATIC — the fields this bridge never sets)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42

    def keyexpr(self) -> str:
        """``qos_to_keyexpr``: a field is written only when it differs from the default."""
        d = Qos()

        def f(value: int, default: int) -> str:
            return "" if value == default else str(value)

        return (f"{f(self.reliability, d.reliability)}:{f(self.durability, d.durability)}:"
                f"{f(self.history, d.history)},{f(self.depth, d.depth)}:,:,:,,")


# rclcpp's default publisher profile (KEEP_LAST 10, RELIABLE, VOLATILE): what teleop uses
COMMAND_QOS = Qos(depth=10)
# rmw_qos_profile_sensor_data (KEEP_LAST 5, BEST_EFFORT): what camera, odom and hazard
# subscribers on a TurtleBot 4 use
SENSOR_QOS = Qos(reliability=BEST_EFFORT, depth=5)
# tf2_ros's listeners (qos.hpp): DynamicListenerQoS for /tf (KEEP_LAST 100, RELIABLE, VOLATILE),
# StaticListenerQoS for /tf_static (the same, TRANSIENT_LOCAL: the robot's static broadcasters
# latch their tree for subscribers that come later)
TF_QOS = Qos(depth=100)
TF_STATIC_QOS = Qos(durability=TRANSIENT_LOCAL, depth=100)


# --------------------------------------------------------------------------- liveliness tokens


@dataclass(frozen=True)
class Entity:
    """One entity of the ROS graph as its liveliness token describes it ("Graph Cache")."""

    domain_id: int
    zid: str  # the Zenoh session id as Zenoh prints it (lowercase hex)
    node_id: int
    entity_id: int
    kind: str  # NN | MP | MS | SS | SC
    namespace: str = "/"  # the node's namespace, "/" when empty
    node_name: str = "aifnav_bridge"
    enclave: str = "/"
    topic: str = ""  # fully qualified name (endpoints only)
    msgtype: str = ""  # pkg/msg/Name (endpoints only)
    type_hash: str = ""
    qos: str = ""  # the token's QoS field as written

    def token(self) -> str:
        """The liveliness key expression (``Entity::Entity`` in liveliness_utils.cpp)."""
        _check_domain(self.domain_id)
        if self.kind not in ENTITY_KINDS:
            raise ValueError(f"entity kind must be one of {ENTITY_KINDS}, got {self.kind!r}")
        if not self.zid or not re.match(r"^[0-9a-f]+$", self.zid):
            raise ValueError(f"zid must be a Zenoh id in lowercase hex, got {self.zid!r}")
        parts = [ADMIN_SPACE, str(self.domain_id), self.zid, str(self.node_id),
                 str(self.entity_id), self.kind, mangle(self.enclave), mangle(self.namespace),
                 mangle(self.node_name)]
        if self.kind != NODE:
            _check_hash(self.type_hash, ValueError)
            parts += [mangle(self.topic), dds_type_name(self.msgtype), self.type_hash, self.qos]
        return "/".join(parts)

    def gid(self) -> bytes:
        """The 16-byte GID rmw_zenoh gives this entity: XXH3-128 of its liveliness key
        expression, ``low64`` then ``high64``, each little-endian (a memcpy on x86/ARM)."""
        return xxhash.xxh3_128_intdigest(self.token().encode()).to_bytes(GID_SIZE, "little")


def parse_token(key: str) -> Entity:
    """A liveliness key expression → :class:`Entity`; ProtocolError names what is wrong."""
    parts = str(key).split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE:
        raise ProtocolError(f"liveliness token: expected '{ADMIN_SPACE}/<domain>/<zid>/<nid>/<id>"
                            f"/<kind>/<enclave>/<ns>/<node>[/...]', got {key!r}")
    if any(not p for p in parts):
        raise ProtocolError(f"liveliness token: empty part in {key!r}")
    kind = parts[5]
    if kind not in ENTITY_KINDS:
        raise ProtocolError(f"liveliness token.entity_kind: expected one of {ENTITY_KINDS}, "
                            f"got {kind!r}")
    try:
        domain_id, node_id, entity_id = int(parts[1]), int(parts[3]), int(parts[4])
    except ValueError as exc:
        raise ProtocolError(f"liveliness token: domain, node and entity ids must be integers, "
                            f"got {parts[1]!r}, {parts[3]!r}, {parts[4]!r}") from exc
    common = dict(domain_id=domain_id, zid=parts[2], node_id=node_id, entity_id=entity_id,
                  kind=kind, enclave=demangle(parts[6]), namespace=demangle(parts[7]),
                  node_name=demangle(parts[8]))
    if kind == NODE:
        if len(parts) != 9:
            raise ProtocolError(f"liveliness token: a node token has 9 parts, got {len(parts)} "
                                f"in {key!r}")
        return Entity(**common)
    if len(parts) != 13:
        raise ProtocolError(f"liveliness token: an endpoint token has 13 parts, got "
                            f"{len(parts)} in {key!r}")
    return Entity(**common, topic=demangle(parts[9]), msgtype=ros_type_name(parts[10]),
                  type_hash=_check_hash(parts[11], ProtocolError), qos=parts[12])


def graph_keyexpr(domain_id: int) -> str:
    """Every liveliness token of ``domain_id``'s graph (``subscription_token``)."""
    _check_domain(domain_id)
    return f"{ADMIN_SPACE}/{domain_id}/**"


# --------------------------------------------------------------------------- attachment

_ATTACHMENT = struct.Struct("<qqB")


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to every sample it publishes ("Publishers")."""

    sequence_number: int  # int64, the publisher's count from 1
    source_timestamp: int  # int64 ns since the UNIX epoch
    source_gid: bytes  # 16 bytes: the publisher's GID

    def encode(self) -> bytes:
        if len(self.source_gid) != GID_SIZE:
            raise ValueError(f"source_gid must be {GID_SIZE} bytes, got {len(self.source_gid)}")
        for field in ("sequence_number", "source_timestamp"):
            value = getattr(self, field)
            if not -(2**63) <= value < 2**63:
                raise ValueError(f"{field} must fit int64, got {value!r}")
        return (_ATTACHMENT.pack(self.sequence_number, self.source_timestamp, GID_SIZE)
                + bytes(self.source_gid))

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview | None) -> Attachment:
        data = b"" if data is None else bytes(data)
        if len(data) < _ATTACHMENT.size:
            raise ProtocolError(f"attachment: expected {ATTACHMENT_SIZE} bytes (seq, stamp, "
                                f"gid length, gid), got {len(data)}: {data[:24]!r}")
        seq, stamp, n = _ATTACHMENT.unpack_from(data)
        if n != GID_SIZE or len(data) != _ATTACHMENT.size + n:
            raise ProtocolError(f"attachment.source_gid: length byte {n} with "
                                f"{len(data) - _ATTACHMENT.size} bytes after it, expected "
                                f"{GID_SIZE}")
        return cls(seq, stamp, data[_ATTACHMENT.size:])

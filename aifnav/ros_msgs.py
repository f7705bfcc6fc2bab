"""ROS 2 messages as CDR bytes, with no ROS install and no network (DESIGN §4).

``zenoh-bridge-ros2dds`` carries each ROS 2 sample over Zenoh as its raw CDR serialization
(4-byte encapsulation header + payload); rosbag2 stores the same bytes. This module turns those
bytes into plain Python / numpy values and back, through the ``rosbags`` typestore of a ROS 2
distribution (Humble or Jazzy: the messages used here have the same layout in both).

The TurtleBot 4's ``irobot_create_msgs`` are not in the stock typestores; :func:`typestore`
registers ``HazardDetection``, ``HazardDetectionVector``, ``KidnapStatus``, ``DockStatus``,
``IrIntensity`` and ``IrIntensityVector`` from their ``.msg`` text (the layouts of iRobot's
irobot_create_msgs).

Stamps are float seconds here and ``builtin_interfaces/msg/Time`` on the wire. Decoding anything
malformed raises :class:`aifnav.protocol.ProtocolError` naming the message type and what was wrong.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from functools import cache

import cv2
import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from aifnav import proximity
from aifnav.image import resize
from aifnav.protocol import (
    MAX_FRAME_ID_CHARS,
    MAX_TF_TRANSFORMS,
    Battery,
    Dock,
    ProtocolError,
    Proximity,
    Scan,
    Transform,
)

DISTROS: dict[str, Stores] = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY}
DEFAULT_DISTRO = "humble"

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
ODOMETRY = "nav_msgs/msg/Odometry"
LASER_SCAN = "sensor_msgs/msg/LaserScan"
HAZARD_DETECTION = "irobot_create_msgs/msg/HazardDetection"
HAZARD_DETECTION_VECTOR = "irobot_create_msgs/msg/HazardDetectionVector"
KIDNAP_STATUS = "irobot_create_msgs/msg/KidnapStatus"
DOCK_STATUS = "irobot_create_msgs/msg/DockStatus"
IR_INTENSITY = "irobot_create_msgs/msg/IrIntensity"
IR_INTENSITY_VECTOR = "irobot_create_msgs/msg/IrIntensityVector"
BATTERY_STATE = "sensor_msgs/msg/BatteryState"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

# HazardDetection.type values (irobot_create_msgs/msg/HazardDetection.msg)
BACKUP_LIMIT = 0
BUMP = 1
CLIFF = 2
STALL = 3
WHEEL_DROP = 4
OBJECT_PROXIMITY = 5

HAZARD_DETECTION_MSG = """\
uint8 BACKUP_LIMIT=0
uint8 BUMP=1
uint8 CLIFF=2
uint8 STALL=3
uint8 WHEEL_DROP=4
uint8 OBJECT_PROXIMITY=5
std_msgs/Header header
uint8 type
"""

HAZARD_DETECTION_VECTOR_MSG = """\
std_msgs/Header header
HazardDetection[] detections
"""

KIDNAP_STATUS_MSG = """\
std_msgs/Header header
bool is_kidnapped
"""

DOCK_STATUS_MSG = """\
std_msgs/Header header
bool dock_visible
bool is_docked
"""

IR_INTENSITY_MSG = """\
std_msgs/Header header
int16 value
"""

IR_INTENSITY_VECTOR_MSG = """\
std_msgs/Header header
IrIntensity[] readings
"""

# BatteryState.power_supply_status values (sensor_msgs/msg/BatteryState.msg) by the names
# protocol.Battery.status uses
POWER_SUPPLY_STATUS = {0: "unknown", 1: "charging", 2: "discharging", 3: "not_charging",
                       4: "full"}

# channel order of the 8-bit encodings decode_image accepts → (channels, cv2 conversion to RGB)
_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
}


@cache
def typestore(distro: str = DEFAULT_DISTRO) -> Typestore:
    """The ``distro`` ('humble' | 'jazzy') typestore with the irobot_create_msgs hazards added."""
    if distro not in DISTROS:
        raise ValueError(f"distro must be one of {sorted(DISTROS)}, got {distro!r}")
    store = get_typestore(DISTROS[distro])
    types = {}
    types.update(get_types_from_msg(HAZARD_DETECTION_MSG, HAZARD_DETECTION))
    types.update(get_types_from_msg(HAZARD_DETECTION_VECTOR_MSG, HAZARD_DETECTION_VECTOR))
    types.update(get_types_from_msg(KIDNAP_STATUS_MSG, KIDNAP_STATUS))
    types.update(get_types_from_msg(DOCK_STATUS_MSG, DOCK_STATUS))
    types.update(get_types_from_msg(IR_INTENSITY_MSG, IR_INTENSITY))
    types.update(get_types_from_msg(IR_INTENSITY_VECTOR_MSG, IR_INTENSITY_VECTOR))
    store.register(types)
    return store


# --------------------------------------------------------------------------- helpers


def to_time(stamp: float, distro: str = DEFAULT_DISTRO):
    """Float seconds → ``builtin_interfaces/msg/Time`` (sec, nanosec with 0 ≤ nanosec < 1e9)."""
    if not math.isfinite(stamp):
        raise ValueError(f"stamp must be finite, got {stamp!r}")
    sec = math.floor(stamp)
    nanosec = int(round((stamp - sec) * 1e9))
    if nanosec >= 1_000_000_000:  # rounding up to the next second
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return typestore(distro).types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=nanosec)


def from_time(t) -> float:
    """``builtin_interfaces/msg/Time`` → float seconds."""
    return float(t.sec) + float(t.nanosec) * 1e-9


def _header(stamp: float | None, frame_id: str, distro: str):
    t = to_time(time.time() if stamp is None else stamp, distro)
    return typestore(distro).types["std_msgs/msg/Header"](stamp=t, frame_id=frame_id)


def _encode(msg, msgtype: str, distro: str) -> bytes:
    return bytes(typestore(distro).serialize_cdr(msg, msgtype))


def _decode(data: bytes | bytearray | memoryview, msgtype: str, distro: str):
    """CDR → message object; any failure becomes a ProtocolError naming ``msgtype``."""
    if data is None or len(data) == 0:
        raise ProtocolError(f"{msgtype}: empty payload")
    try:
        return typestore(distro).deserialize_cdr(bytes(data), msgtype)
    except Exception as exc:  # noqa: BLE001 - SerdeError, struct.error, IndexError … all one kind
        raise ProtocolError(f"{msgtype}: malformed CDR ({len(data)} bytes starting "
                            f"{bytes(data[:8])!r}): {exc}") from exc


def header_stamp(data: bytes | bytearray | memoryview, msgtype: str,
                 distro: str = DEFAULT_DISTRO) -> float:
    """``header.stamp`` in seconds of any message type that has a header."""
    msg = _decode(data, msgtype, distro)
    if not hasattr(msg, "header"):
        raise ProtocolError(f"{msgtype}: has no header")
    return from_time(msg.header.stamp)


def _check_rgb(rgb: np.ndarray, msgtype: str) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"{msgtype}: image must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    return np.ascontiguousarray(rgb)


# --------------------------------------------------------------------------- cmd_vel


def encode_twist(v: float, w: float, stamped: bool = False, frame_id: str = "base_link",
                 stamp: float | None = None, distro: str = DEFAULT_DISTRO) -> bytes:
    """(linear.x m/s, angular.z rad/s) → ``Twist`` CDR, or ``TwistStamped`` (stamp None: now)."""
    types = typestore(distro).types
    vec = types["geometry_msgs/msg/Vector3"]
    twist = types[TWIST](linear=vec(x=float(v), y=0.0, z=0.0),
                         angular=vec(x=0.0, y=0.0, z=float(w)))
    if not stamped:
        return _encode(twist, TWIST, distro)
    msg = types[TWIST_STAMPED](header=_header(stamp, frame_id, distro), twist=twist)
    return _encode(msg, TWIST_STAMPED, distro)


def decode_twist(data: bytes, stamped: bool = False,
                 distro: str = DEFAULT_DISTRO) -> tuple[float, float]:
    """``Twist`` (or ``TwistStamped``) CDR → (linear.x, angular.z)."""
    msg = _decode(data, TWIST_STAMPED if stamped else TWIST, distro)
    twist = msg.twist if stamped else msg
    return float(twist.linear.x), float(twist.angular.z)


# --------------------------------------------------------------------------- camera


def encode_image(rgb: np.ndarray, encoding: str = "rgb8", stamp: float | None = None,
                 frame_id: str = "oakd_rgb_camera_optical_frame", row_padding: int = 0,
                 distro: str = DEFAULT_DISTRO) -> bytes:
    """(H, W, 3) uint8 RGB → ``sensor_msgs/msg/Image`` CDR as ``rgb8`` or ``bgr8``.

    ``row_padding`` extra bytes per row (``step > width * 3``) imitate drivers that align rows.
    """
    rgb = _check_rgb(rgb, IMAGE)
    if encoding == "rgb8":
        pix = rgb
    elif encoding == "bgr8":
        pix = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    else:
        raise ValueError(f"{IMAGE}: encoding must be 'rgb8' or 'bgr8', got {encoding!r}")
    h, w, _ = pix.shape
    rows = pix.reshape(h, w * 3)
    if row_padding:
        rows = np.concatenate([rows, np.zeros((h, int(row_padding)), np.uint8)], axis=1)
    types = typestore(distro).types
    msg = types[IMAGE](header=_header(stamp, frame_id, distro), height=h, width=w,
                       encoding=encoding, is_bigendian=0, step=rows.shape[1],
                       data=np.ascontiguousarray(rows).reshape(-1))
    return _encode(msg, IMAGE, distro)


def decode_image(data: bytes, distro: str = DEFAULT_DISTRO) -> np.ndarray:
    """``sensor_msgs/msg/Image`` CDR → (H, W, 3) uint8 RGB (rgb8, bgr8, rgba8, bgra8, mono8;
    rows may be padded: ``step ≥ width × channels``)."""
    msg = _decode(data, IMAGE, distro)
    enc = str(msg.encoding).lower()
    if enc not in _ENCODINGS:
        raise ProtocolError(f"{IMAGE}.encoding: unsupported {msg.encoding!r}, "
                            f"expected one of {sorted(_ENCODINGS)}")
    ch, conversion = _ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ProtocolError(f"{IMAGE}: height and width must be positive, got {h}×{w}")
    if step < w * ch:
        raise ProtocolError(f"{IMAGE}.step: {step} is less than width × channels = {w * ch}")
    if len(msg.data) < h * step:
        raise ProtocolError(f"{IMAGE}.data: {len(msg.data)} bytes, height × step needs {h * step}")
    pix = np.asarray(msg.data[: h * step], np.uint8).reshape(h, step)[:, : w * ch]
    pix = np.ascontiguousarray(pix).reshape(h, w, ch)
    if conversion is None:
        return pix.copy()
    return cv2.cvtColor(pix if ch > 1 else pix[:, :, 0], conversion)


def encode_compressed_image(rgb: np.ndarray, fmt: str = "jpeg", stamp: float | None = None,
                            frame_id: str = "oakd_rgb_camera_optical_frame", quality: int = 90,
                            distro: str = DEFAULT_DISTRO) -> bytes:
    """(H, W, 3) uint8 RGB → ``sensor_msgs/msg/CompressedImage`` CDR (``jpeg`` or ``png``)."""
    bgr = cv2.cvtColor(_check_rgb(rgb, COMPRESSED_IMAGE), cv2.COLOR_RGB2BGR)
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", bgr)
    else:
        raise ValueError(f"{COMPRESSED_IMAGE}: fmt must be 'jpeg' or 'png', got {fmt!r}")
    if not ok:
        raise ValueError(f"{COMPRESSED_IMAGE}: cv2 could not encode {rgb.shape} as {fmt}")
    # image_transport writes "<encoding>; <fmt> compressed <encoding>"; decoders only need the codec
    msg = typestore(distro).types[COMPRESSED_IMAGE](
        header=_header(stamp, frame_id, distro), format=f"rgb8; {fmt} compressed bgr8",
        data=buf.reshape(-1))
    return _encode(msg, COMPRESSED_IMAGE, distro)


def decode_compressed_image(data: bytes, distro: str = DEFAULT_DISTRO) -> np.ndarray:
    """``sensor_msgs/msg/CompressedImage`` CDR (jpeg/png; codec sniffed from bytes) → RGB."""
    msg = _decode(data, COMPRESSED_IMAGE, distro)
    buf = np.asarray(msg.data, np.uint8)
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if len(buf) else None
    if bgr is None:
        raise ProtocolError(f"{COMPRESSED_IMAGE}.data: not a decodable image (format "
                            f"{msg.format!r}, {len(buf)} bytes starting {bytes(buf[:8])!r})")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def fit_camera(rgb: np.ndarray, hw: tuple[int, int] = (240, 320), mode: str = "stretch"):
    """Camera frame → (hw[0], hw[1], 3), the model's camera size (DESIGN §6: 240×320).

    ``stretch`` resizes whole (keeps the full field of view, changes aspect; the OAK-D preview
    is square); ``crop`` centre-crops to the target aspect first. The bridge and the bag importer
    must use the same mode, or training and deployment images differ.
    """
    if mode == "crop":
        h, w = rgb.shape[:2]
        target = hw[1] / hw[0]
        if w / h > target:
            cw = int(round(h * target))
            rgb = rgb[:, (w - cw) // 2: (w - cw) // 2 + cw]
        else:
            ch = int(round(w / target))
            rgb = rgb[(h - ch) // 2: (h - ch) // 2 + ch]
    elif mode != "stretch":
        raise ValueError(f"fit mode must be 'stretch' or 'crop', got {mode!r}")
    return resize(np.ascontiguousarray(rgb), hw)


# --------------------------------------------------------------------------- odometry


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading (rotation about z) of a unit quaternion, in (−π, π]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def encode_odometry(x: float, y: float, yaw: float, v: float = 0.0, w: float = 0.0,
                    stamp: float | None = None, frame_id: str = "odom",
                    child_frame_id: str = "base_link", distro: str = DEFAULT_DISTRO) -> bytes:
    """Planar pose (x, y, yaw) and body velocity (v, w) → ``nav_msgs/msg/Odometry`` CDR."""
    t = typestore(distro).types
    vec, cov = t["geometry_msgs/msg/Vector3"], np.zeros(36, np.float64)
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
        orientation=t["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0)))
    twist = t[TWIST](linear=vec(x=float(v), y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=float(w)))
    msg = t[ODOMETRY](
        header=_header(stamp, frame_id, distro), child_frame_id=child_frame_id,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov.copy()))
    return _encode(msg, ODOMETRY, distro)


def decode_odometry(data: bytes, distro: str = DEFAULT_DISTRO) -> tuple[float, float, float, float]:
    """``nav_msgs/msg/Odometry`` CDR → (x, y, yaw, stamp seconds)."""
    msg = _decode(data, ODOMETRY, distro)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if not math.isfinite(norm) or norm < 1e-6:
        raise ProtocolError(f"{ODOMETRY}.pose.pose.orientation: not a rotation, got "
                            f"({q.x}, {q.y}, {q.z}, {q.w})")
    yaw = yaw_from_quaternion(q.x / norm, q.y / norm, q.z / norm, q.w / norm)
    return float(p.x), float(p.y), yaw, from_time(msg.header.stamp)


# --------------------------------------------------------------------------- hazards


def encode_hazards(types: Iterable[int], stamp: float | None = None, frame_id: str = "base_link",
                   distro: str = DEFAULT_DISTRO) -> bytes:
    """Hazard types (``BUMP`` …) → ``irobot_create_msgs/msg/HazardDetectionVector`` CDR."""
    t = typestore(distro).types
    dets = []
    for kind in types:
        if not 0 <= int(kind) <= 255:
            raise ValueError(f"{HAZARD_DETECTION}.type must fit uint8, got {kind!r}")
        dets.append(t[HAZARD_DETECTION](header=_header(stamp, frame_id, distro), type=int(kind)))
    msg = t[HAZARD_DETECTION_VECTOR](header=_header(stamp, frame_id, distro), detections=dets)
    return _encode(msg, HAZARD_DETECTION_VECTOR, distro)


def decode_hazards(data: bytes, distro: str = DEFAULT_DISTRO) -> list[int]:
    """``HazardDetectionVector`` CDR → the detections' types, in message order."""
    msg = _decode(data, HAZARD_DETECTION_VECTOR, distro)
    return [int(d.type) for d in msg.detections]


def count_bumps(types: Iterable[int]) -> int:
    """How many of the hazard ``types`` are bumper contacts (the collisions of DESIGN §4)."""
    return sum(1 for kind in types if int(kind) == BUMP)


# --------------------------------------------------------------------------- IR obstacle sensors


def encode_ir(values: Iterable[int], names: Iterable[str] = proximity.NAMES,
              stamp: float | None = None, distro: str = DEFAULT_DISTRO) -> bytes:
    """Readings, one per sensor frame in ``names`` → ``irobot_create_msgs/msg/IrIntensityVector``
    CDR (each reading's header names its sensor, as the Create 3 sends them)."""
    t = typestore(distro).types
    readings = []
    for name, v in zip(names, values, strict=True):
        if not -(1 << 15) <= int(v) < (1 << 15):
            raise ValueError(f"{IR_INTENSITY}.value must fit int16, got {v!r}")
        readings.append(t[IR_INTENSITY](header=_header(stamp, name, distro), value=int(v)))
    msg = t[IR_INTENSITY_VECTOR](header=_header(stamp, "base_link", distro), readings=readings)
    return _encode(msg, IR_INTENSITY_VECTOR, distro)


def decode_ir(data: bytes, distro: str = DEFAULT_DISTRO) -> Proximity:
    """``IrIntensityVector`` CDR → :class:`aifnav.protocol.Proximity`: each reading placed by
    its header's sensor frame (a namespace prefix such as ``robot1/`` is allowed), -1 for a
    sensor the message leaves out. An unknown or repeated sensor, or a value outside
    [0, int16 max], is a ProtocolError naming it."""
    msg = _decode(data, IR_INTENSITY_VECTOR, distro)
    if len(msg.readings) > 2 * len(proximity.NAMES):
        raise ProtocolError(f"{IR_INTENSITY_VECTOR}.readings: at most {2 * len(proximity.NAMES)} "
                            f"readings, got {len(msg.readings)}")
    values = [-1] * len(proximity.NAMES)
    for i, r in enumerate(msg.readings):
        frame = r.header.frame_id.rpartition("/")[2]
        if frame not in proximity.NAMES:
            raise ProtocolError(f"{IR_INTENSITY_VECTOR}.readings[{i}].header.frame_id: not one "
                                f"of the Create 3's IR sensors, got {r.header.frame_id[:64]!r}")
        k = proximity.NAMES.index(frame)
        if values[k] != -1:
            raise ProtocolError(f"{IR_INTENSITY_VECTOR}.readings[{i}]: {frame} read twice")
        if r.value < 0:
            raise ProtocolError(f"{IR_INTENSITY_VECTOR}.readings[{i}].value ({frame}) must be "
                                f">= 0, got {int(r.value)}")
        values[k] = int(r.value)
    try:
        return Proximity(values=tuple(values), stamp=from_time(msg.header.stamp))
    except ValueError as exc:  # pydantic's ValidationError is one
        raise ProtocolError(f"{IR_INTENSITY_VECTOR}: {exc}") from exc


# --------------------------------------------------------------------------- the base's status


def encode_kidnap(is_kidnapped: bool, stamp: float | None = None, frame_id: str = "base_link",
                  distro: str = DEFAULT_DISTRO) -> bytes:
    """Lifted or not → ``irobot_create_msgs/msg/KidnapStatus`` CDR."""
    msg = typestore(distro).types[KIDNAP_STATUS](header=_header(stamp, frame_id, distro),
                                                 is_kidnapped=bool(is_kidnapped))
    return _encode(msg, KIDNAP_STATUS, distro)


def decode_kidnap(data: bytes, distro: str = DEFAULT_DISTRO) -> bool:
    """``KidnapStatus`` CDR → ``is_kidnapped``."""
    return bool(_decode(data, KIDNAP_STATUS, distro).is_kidnapped)


def encode_dock(dock_visible: bool, is_docked: bool, stamp: float | None = None,
                frame_id: str = "base_link", distro: str = DEFAULT_DISTRO) -> bytes:
    """→ ``irobot_create_msgs/msg/DockStatus`` CDR."""
    msg = typestore(distro).types[DOCK_STATUS](header=_header(stamp, frame_id, distro),
                                               dock_visible=bool(dock_visible),
                                               is_docked=bool(is_docked))
    return _encode(msg, DOCK_STATUS, distro)


def decode_dock(data: bytes, distro: str = DEFAULT_DISTRO) -> Dock:
    """``DockStatus`` CDR → :class:`aifnav.protocol.Dock`."""
    msg = _decode(data, DOCK_STATUS, distro)
    return Dock(visible=bool(msg.dock_visible), docked=bool(msg.is_docked),
                stamp=from_time(msg.header.stamp))


def encode_battery(percentage: float, voltage: float = float("nan"), status: int = 2,
                   stamp: float | None = None, frame_id: str = "", present: bool = True,
                   distro: str = DEFAULT_DISTRO) -> bytes:
    """Charge in [0, 1] (NaN: unmeasured), voltage V and ``power_supply_status`` (2:
    discharging) → ``sensor_msgs/msg/BatteryState`` CDR; the fields a base without them leaves
    unmeasured are NaN, as the message asks."""
    nan = float("nan")
    msg = typestore(distro).types[BATTERY_STATE](
        header=_header(stamp, frame_id, distro), voltage=float(voltage), temperature=nan,
        current=nan, charge=nan, capacity=nan, design_capacity=nan,
        percentage=float(percentage), power_supply_status=int(status), power_supply_health=0,
        power_supply_technology=0, present=bool(present),
        cell_voltage=np.zeros(0, np.float32), cell_temperature=np.zeros(0, np.float32),
        location="", serial_number="")
    return _encode(msg, BATTERY_STATE, distro)


def decode_battery(data: bytes, distro: str = DEFAULT_DISTRO) -> Battery | None:
    """``sensor_msgs/msg/BatteryState`` CDR → :class:`aifnav.protocol.Battery`; None when the
    message says no charge is known (``percentage`` NaN, or the battery not ``present``).

    A percentage outside [0, 1] is refused with a ProtocolError naming it: the message's range
    is 0 to 1, and a driver that sends 0 to 100 would otherwise read as a full battery at 1 %."""
    msg = _decode(data, BATTERY_STATE, distro)
    pct, volt = float(msg.percentage), float(msg.voltage)
    if not msg.present or math.isnan(pct):
        return None
    if not 0.0 <= pct <= 1.0:
        raise ProtocolError(f"{BATTERY_STATE}.percentage must be in [0, 1] (NaN: unmeasured), "
                            f"got {pct!r}")
    status = POWER_SUPPLY_STATUS.get(int(msg.power_supply_status))
    if status is None:
        raise ProtocolError(f"{BATTERY_STATE}.power_supply_status must be one of "
                            f"{sorted(POWER_SUPPLY_STATUS)}, got {msg.power_supply_status!r}")
    return Battery(percentage=pct, voltage=volt if math.isfinite(volt) else None, status=status,
                   stamp=from_time(msg.header.stamp))


# --------------------------------------------------------------------------- LiDAR


def encode_scan(ranges, angle_min: float, angle_increment: float, range_min: float = 0.15,
                range_max: float = 12.0, stamp: float | None = None,
                frame_id: str = "rplidar_link", scan_time: float = 1 / 5.5,
                intensities=None, distro: str = DEFAULT_DISTRO) -> bytes:
    """Ranges (m) → ``sensor_msgs/msg/LaserScan`` CDR (``angle_max`` from the count, as
    ``rplidar_ros`` fills it); ``intensities`` None: empty, as a driver without them sends."""
    r = np.asarray(ranges, np.float32).reshape(-1)
    inten = np.zeros(0, np.float32) if intensities is None else np.asarray(intensities,
                                                                         np.float32)
    msg = typestore(distro).types[LASER_SCAN](
        header=_header(stamp, frame_id, distro), angle_min=float(angle_min),
        angle_max=float(angle_min + angle_increment * max(len(r) - 1, 0)),
        angle_increment=float(angle_increment), time_increment=float(scan_time / max(len(r), 1)),
        scan_time=float(scan_time), range_min=float(range_min), range_max=float(range_max),
        ranges=r, intensities=inten)
    return _encode(msg, LASER_SCAN, distro)


def decode_scan(data: bytes, distro: str = DEFAULT_DISTRO) -> dict:
    """``sensor_msgs/msg/LaserScan`` CDR → ``angle_min``, ``angle_increment``, ``range_min``,
    ``range_max``, ``ranges`` ((N,) float32) and ``stamp``, in the sensor's frame.

    Ranges come out in REP 117's form: a finite reading beyond ``range_max`` becomes ``+inf``,
    one in [0, ``range_min``) ``-inf`` (drivers differ there; ``rplidar_ros`` writes inf for no
    return). Refused with a ProtocolError naming the field and the value: non-finite or
    inconsistent angles and limits, a range count that does not match
    ``(angle_max - angle_min) / angle_increment + 1`` (±1, drivers round either way),
    intensities of another length, NaN (REP 117's erroneous reading: the monitor cannot tell
    what it hides) and negative ranges."""
    msg = _decode(data, LASER_SCAN, distro)
    head = {k: float(getattr(msg, k)) for k in
            ("angle_min", "angle_max", "angle_increment", "range_min", "range_max")}
    for k, v in head.items():
        if not math.isfinite(v):
            raise ProtocolError(f"{LASER_SCAN}.{k} must be finite, got {v!r}")
    if head["angle_increment"] == 0.0:
        raise ProtocolError(f"{LASER_SCAN}.angle_increment must be nonzero, got 0.0")
    if not 0.0 <= head["range_min"] < head["range_max"]:
        raise ProtocolError(f"{LASER_SCAN}.range_min, range_max must satisfy 0 <= min < max, "
                            f"got {head['range_min']}, {head['range_max']}")
    ranges = np.asarray(msg.ranges, np.float32).reshape(-1)
    count = (head["angle_max"] - head["angle_min"]) / head["angle_increment"] + 1
    if not len(ranges) or abs(count - len(ranges)) > 1.0 + 1e-3:
        raise ProtocolError(f"{LASER_SCAN}.ranges: {len(ranges)} ranges, the angles say "
                            f"{count:.1f} (angle_min {head['angle_min']}, angle_max "
                            f"{head['angle_max']}, angle_increment {head['angle_increment']})")
    if len(msg.intensities) not in (0, len(ranges)):
        raise ProtocolError(f"{LASER_SCAN}.intensities: {len(msg.intensities)} values for "
                            f"{len(ranges)} ranges (must be 0 or as many)")
    bad = np.isnan(ranges) | (ranges < 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        what = "NaN (REP 117's erroneous reading)" if np.isnan(ranges[i]) else "negative"
        raise ProtocolError(f"{LASER_SCAN}.ranges[{i}] is {what}, got {float(ranges[i])!r}")
    finite = np.isfinite(ranges)
    ranges = ranges.copy()
    ranges[finite & (ranges > head["range_max"])] = np.inf
    ranges[finite & (ranges < head["range_min"])] = -np.inf
    return {"angle_min": head["angle_min"], "angle_increment": head["angle_increment"],
            "range_min": head["range_min"], "range_max": head["range_max"], "ranges": ranges,
            "stamp": from_time(msg.header.stamp)}


def decode_scan_in_base(data: bytes, mount: tuple[float, float, float],
                        distro: str = DEFAULT_DISTRO) -> Scan:
    """``sensor_msgs/msg/LaserScan`` CDR → :class:`aifnav.protocol.Scan` in the base frame of a
    LiDAR at ``mount`` = (x, y, yaw) there (the TurtleBot 4's ``rplidar_link``: 4 cm behind the
    centre, a quarter turn): the mount's yaw added to the angles, its (x, y) the origin. The one
    conversion of the ros2 backend and the bag importer; a bad scan is a ProtocolError."""
    d = decode_scan(data, distro=distro)
    x, y, yaw = mount
    angle = math.remainder(d["angle_min"] + yaw, 2 * math.pi)
    try:
        return Scan(angle_min=angle, angle_increment=d["angle_increment"],
                    range_min=d["range_min"], range_max=d["range_max"], ranges=d["ranges"],
                    origin=(x, y), stamp=d["stamp"])
    except ValueError as exc:  # pydantic's ValidationError is one
        raise ProtocolError(f"{LASER_SCAN}: {exc}") from exc


# --------------------------------------------------------------------------- transforms

# a rotation is normalised when its quaternion's norm is within this of 1 (float32 drivers,
# launch files with 0.7071), refused farther: tf2 itself drops denormalised quaternions
TF_NORM_SLACK = 0.1


def encode_tf(transforms: Iterable[tuple], stamp: float | None = None,
              distro: str = DEFAULT_DISTRO) -> bytes:
    """(parent, child, (x, y, z), (qx, qy, qz, qw)) edges → ``tf2_msgs/msg/TFMessage`` CDR, each
    stamped ``stamp`` (None: now). No checks: a stand-in robot may send what a broken one would."""
    t = typestore(distro).types
    edges = []
    for parent, child, (x, y, z), (qx, qy, qz, qw) in transforms:
        edges.append(t["geometry_msgs/msg/TransformStamped"](
            header=_header(stamp, parent, distro), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z)),
                rotation=t["geometry_msgs/msg/Quaternion"](x=float(qx), y=float(qy), z=float(qz),
                                                           w=float(qw)))))
    return _encode(t[TF_MESSAGE](transforms=edges), TF_MESSAGE, distro)


def _frame_id(field: str, value: str) -> str:
    frame = str(value).lstrip("/")  # tf2 strips a leading '/' too
    if not frame or len(frame) > MAX_FRAME_ID_CHARS or not frame.isprintable():
        raise ProtocolError(f"{TF_MESSAGE}.{field} must be 1 to {MAX_FRAME_ID_CHARS} printable "
                            f"characters, got {len(frame)}: {frame[:40]!r}")
    return frame


def decode_tf(data: bytes, distro: str = DEFAULT_DISTRO) -> list[Transform]:
    """``tf2_msgs/msg/TFMessage`` CDR (``/tf`` or ``/tf_static``) → its edges as
    :class:`aifnav.protocol.Transform`, quaternions normalised.

    Refused whole, with a ProtocolError naming the field and the value (nothing of a bad message
    is kept): more than ``MAX_TF_TRANSFORMS`` transforms, a frame id empty, longer than
    ``MAX_FRAME_ID_CHARS`` or unprintable, a child that is its own parent, a translation or
    rotation not finite, a quaternion whose norm is farther than ``TF_NORM_SLACK`` from 1."""
    msg = _decode(data, TF_MESSAGE, distro)
    if len(msg.transforms) > MAX_TF_TRANSFORMS:
        raise ProtocolError(f"{TF_MESSAGE}.transforms: {len(msg.transforms)} transforms exceeds "
                            f"the cap {MAX_TF_TRANSFORMS}")
    out = []
    for i, ts in enumerate(msg.transforms):
        at = f"transforms[{i}]"
        parent = _frame_id(f"{at}.header.frame_id", ts.header.frame_id)
        child = _frame_id(f"{at}.child_frame_id", ts.child_frame_id)
        if child == parent:
            raise ProtocolError(f"{TF_MESSAGE}.{at}.child_frame_id must differ from its "
                                f"header.frame_id, got {child!r} for both")
        p, q = ts.transform.translation, ts.transform.rotation
        xyz, quat = (float(p.x), float(p.y), float(p.z)), (float(q.x), float(q.y), float(q.z),
                                                            float(q.w))
        if not all(math.isfinite(v) for v in xyz):
            raise ProtocolError(f"{TF_MESSAGE}.{at}.transform.translation must be finite, "
                                f"got {xyz}")
        norm = math.sqrt(sum(v * v for v in quat)) if all(map(math.isfinite, quat)) else math.nan
        if not abs(norm - 1.0) <= TF_NORM_SLACK:  # NaN fails too
            raise ProtocolError(f"{TF_MESSAGE}.{at}.transform.rotation must be a unit "
                                f"quaternion (norm within {TF_NORM_SLACK} of 1), got {quat} of "
                                f"norm {norm:.6g}")
        out.append(Transform(parent=parent, child=child, translation=xyz,
                             rotation=tuple(v / norm for v in quat),
                             stamp=from_time(ts.header.stamp)))
    return out

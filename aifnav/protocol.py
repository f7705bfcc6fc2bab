"""Every key expression and every message of the aifnav wire protocol (DESIGN §3).

Bytes on the wire are msgpack. Numpy arrays travel as ``{"__nd__": [dtype, shape, raw bytes]}``,
images as JPEG or PNG bytes plus their shape. Nothing is ever pickled.

Decoding anything malformed raises :class:`ProtocolError`, whose message names the field and what
it got, so a service can answer ``reply_err`` with it and keep serving.
"""

from __future__ import annotations

import struct
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import cv2
import msgpack
import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    ValidationError,
    field_validator,
    model_validator,
)

from aifnav import presets, proximity

SCHEMA_VERSION = 1
DEFAULT_ROBOT = "tb4"

# Caps: every message is bounded before anything costly happens to it (issue 10). A payload or
# field past a cap is refused with a ProtocolError naming the cap, the field and the value.
MAX_PAYLOAD_BYTES = 8 << 20  # a whole message on the wire
MAX_IMAGE_BYTES = 4 << 20  # one compressed image
MAX_IMAGE_SIDE = 4096  # px, height or width
MAX_IMAGE_PIXELS = 1920 * 1080  # checked from the declared shape and the PNG/JPEG header
MAX_PLAN_STEPS = 256  # T_a = 32
# one plan drives at most this long (steps × dt): twice the method's plan (T_a × dt = 6.4 s),
# which is also the longest a method may execute (planning.execute ≤ T_F = 2 T_a); a forged or
# stray plan cannot drive for a minute (issue 23)
MAX_PLAN_S = 2 * presets.T_A * presets.DT
MAX_CANDIDATES = 256  # candidates in one EFE request (CEM: 50)
MAX_PROPOSALS = 64  # candidates asked of the policy at once (8)
MAX_T_F = 256  # future steps of a candidate (64)
MAX_SAMPLES = 16  # M and N each (5 × 5)
MAX_EFE_ROLLOUT_STEPS = 1 << 17  # candidates × T_F × M × N of one request (paper: 12,800)
MAX_ID_CHARS = 64
MAX_SEED = 2**62  # a trial's seed: room for 1000 · seed + n in an int64
MAX_METHOD_JSON = 8192  # a resolved method's JSON (about 900 characters)
MAX_TEXT_CHARS = 512
MAX_SCAN_POINTS = 2048  # ranges of one LiDAR scan (the A1M8: 360 at 1°; ~1450 at 8 kHz, 5.5 Hz)
MAX_SCAN_RANGE = 100.0  # m, a scan's range_max (the A1M8: 12 m)
# imagined frames the world model returns when asked (EfeRequest.imagined, issue 25): per
# candidate, in one request (candidates × frames), and their JPEG strips' bytes in one reply
MAX_IMAGINED_FRAMES = 16
MAX_IMAGINED_TOTAL = 1024  # 64 candidates × 16 frames
MAX_IMAGINED_BYTES = 2 << 20
# the robot's own transform tree (/tf, /tf_static, issue 25): transforms in one message (a
# TurtleBot 4's whole tree is ~30 frames; tf2 itself has no cap) and a frame id's characters
MAX_TF_TRANSFORMS = 256
MAX_FRAME_ID_CHARS = 128
# a rotation whose quaternion norm is this far from 1 is refused, not normalised (a ROS driver's
# float32 rounding is ~1e-7; anything farther is a bug, not rounding)
TF_QUAT_NORM_TOL = 1e-3


class ProtocolError(ValueError):
    """A payload that does not decode to the expected message; the text names field and value."""


# --------------------------------------------------------------------------- key expressions


def _check_robot(robot: str) -> str:
    if not robot or any(c in robot for c in "/*$#?") or robot.strip() != robot:
        raise ProtocolError(f"robot id must be one plain key chunk, got {robot!r}")
    return robot


def prefix(robot: str = DEFAULT_ROBOT) -> str:
    return f"aif/{_check_robot(robot)}"


def key_obs(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/obs"


def key_plan(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/plan"


def key_goal(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/goal"


def key_episode(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/episode"


def key_propose(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/policy/propose"


def key_efe(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/worldmodel/efe"


def key_selector_plan(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/selector/plan"


def key_bridge_reset(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/bridge/reset"


def key_bridge_state(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/bridge/state"


def key_bridge_kidnap(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/bridge/kidnap"


def key_heartbeat(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/selector/heartbeat"


def key_tf(robot: str = DEFAULT_ROBOT) -> str:
    """The robot's own /tf and /tf_static, relayed by the bridge (:class:`TfMessage`)."""
    return f"{prefix(robot)}/tf"


def key_alive(robot: str = DEFAULT_ROBOT, service: str = "*", kind: str = "*") -> str:
    """Liveliness token of one service (``aif/<robot>/alive/<service>/<kind>``); '*' matches any."""
    return f"{prefix(robot)}/alive/{service}/{kind}"


def key_alive_any(robot: str = DEFAULT_ROBOT) -> str:
    return f"{prefix(robot)}/alive/**"


def parse_alive(key: str) -> tuple[str, str, str]:
    """``aif/<robot>/alive/<service>/<kind>`` → (robot, service, kind)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != "aif" or parts[2] != "alive":
        raise ProtocolError(f"not a liveliness key: {key!r}")
    return parts[1], parts[3], parts[4]


class Presence:
    """Which of some services hold a liveliness token, kept from the token PUTs and DELETEs."""

    def __init__(self, services: tuple[str, ...]) -> None:
        self.kinds: dict[str, set[str]] = {s: set() for s in services}

    def update(self, key: str, present: bool) -> tuple[str, bool] | None:
        """One token change → (service, whether that service is now absent altogether), or None
        for a key that is no token of a watched service."""
        try:
            _, service, kind = parse_alive(key)
        except ProtocolError:
            return None
        if service not in self.kinds:
            return None
        (self.kinds[service].add if present else self.kinds[service].discard)(kind)
        return service, not self.kinds[service]

    def __getitem__(self, service: str) -> set[str]:
        return self.kinds[service]

    def missing(self) -> list[str]:
        return [s for s, kinds in self.kinds.items() if not kinds]

    def resync(self, keys: list[str]) -> list[str]:
        """Every watched service's kinds set to the tokens ``keys`` (a liveliness query's answer:
        the router's view now); returns the services that were missing and are back. A stream
        of PUTs and DELETEs can end wrong after a lease lapse and reconnect (a DELETE of the old
        link delivered after the PUT of the new one), so a service missing for long is checked."""
        found: dict[str, set[str]] = {s: set() for s in self.kinds}
        for key in keys:
            try:
                _, service, kind = parse_alive(key)
            except ProtocolError:
                continue
            if service in found:
                found[service].add(kind)
        back = [s for s in self.missing() if found[s]]
        self.kinds = found
        return back


# ROS 2 topics as zenoh-bridge-ros2dds maps them (DESIGN §4): the topic name without its leading
# slash, under the bridge's namespace if it has one.
ROS_CMD_VEL = "cmd_vel"
ROS_IMAGE = "oakd/rgb/preview/image_raw"
ROS_ODOM = "odom"
ROS_HAZARD = "hazard_detection"
ROS_SCAN = "scan"
ROS_IR = "ir_intensity"  # the Create 3's IR obstacle sensors
# the Create 3 base's own status topics (issue 25)
ROS_KIDNAP = "kidnap_status"
ROS_BATTERY = "battery_state"
ROS_DOCK = "dock_status"
# the robot's transform tree (tf2_msgs/TFMessage): /tf_static is transient-local
ROS_TF = "tf"
ROS_TF_STATIC = "tf_static"


def ros_key(topic: str, namespace: str = "") -> str:
    topic = topic.strip("/")
    namespace = namespace.strip("/")
    if not topic:
        raise ProtocolError(f"ROS topic must not be empty, got {topic!r}")
    return f"{namespace}/{topic}" if namespace else topic


# --------------------------------------------------------------------------- numpy arrays


def _array_in(value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, dict) and "__nd__" in value:
        try:
            dtype, shape, raw = value["__nd__"]
            dt = np.dtype(str(dtype))
            if dt.hasobject:
                raise ValueError(f"object dtype {dtype!r} is not allowed")
            return np.frombuffer(raw, dtype=dt).reshape([int(s) for s in shape]).copy()
        except Exception as exc:  # noqa: BLE001 - any malformed triple is one kind of error
            raise ValueError(f"malformed array {str(value)[:80]}: {exc}") from exc
    if isinstance(value, (list, tuple)):
        try:
            return np.asarray(value, dtype=np.float32)
        except (TypeError, ValueError) as exc:  # ragged, or not numbers
            raise ValueError(f"expected a numeric array, got {str(value)[:80]}: {exc}") from exc
    raise ValueError(f"expected an array, got {type(value).__name__} {str(value)[:80]}")


def _array_out(arr: np.ndarray) -> dict:
    arr = np.ascontiguousarray(arr)
    return {"__nd__": [arr.dtype.str, list(arr.shape), arr.tobytes()]}


NDArray = Annotated[
    Any,
    BeforeValidator(_array_in),
    PlainSerializer(_array_out, when_used="always"),
]


def _check_shape(field: str, arr: np.ndarray, shape: tuple[int | None, ...]) -> np.ndarray:
    """Shape, numeric dtype, then float32 and finite *after* the conversion (float64 1e300 is inf
    as float32)."""
    if arr.ndim != len(shape) or any(s is not None and s != a
                                          for s, a in zip(shape, arr.shape, strict=True)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{field} must have shape {want}, got {tuple(arr.shape)}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"{field} must be integer or float, got dtype {arr.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = arr.astype(np.float32)
    if not np.isfinite(out).all():
        bad = arr.reshape(-1)[~np.isfinite(out.reshape(-1))][0]
        raise ValueError(f"{field} must be finite as float32, got {bad!r}")
    return out


def _cap(field: str, value: int, cap: int, what: str = "") -> None:
    if value > cap:
        raise ValueError(f"{field}: {what or 'value'} {value} exceeds the cap {cap}")


# --------------------------------------------------------------------------- messages


class Message(BaseModel):
    """Base of every message: a schema version and strict fields."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, allow_inf_nan=False)
    schema_version: int = SCHEMA_VERSION
    kind: ClassVar[str] = "message"

    def encode(self) -> bytes:
        return msgpack.packb(self.model_dump(), use_bin_type=True)


class Image(BaseModel):
    """An RGB image as compressed bytes; ``shape`` is (H, W, 3) of the decoded array."""

    model_config = ConfigDict(extra="forbid")
    encoding: Literal["jpeg", "png"]
    shape: tuple[int, int, int]
    data: bytes = Field(max_length=MAX_IMAGE_BYTES)

    @field_validator("shape")
    @classmethod
    def _shape_capped(cls, shape: tuple[int, int, int]) -> tuple[int, int, int]:
        h, w, c = shape
        if c != 3 or not (0 < h <= MAX_IMAGE_SIDE and 0 < w <= MAX_IMAGE_SIDE):
            raise ValueError(f"must be (H, W, 3) with 0 < H, W <= {MAX_IMAGE_SIDE}, got {shape}")
        _cap("shape", h * w, MAX_IMAGE_PIXELS, "pixel count")
        return shape

    @classmethod
    def from_array(cls, rgb: np.ndarray, encoding: str = "jpeg", quality: int = 90) -> Image:
        """(H, W, 3) uint8 RGB → compressed image."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ProtocolError(f"image must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
        if encoding == "jpeg":
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
        elif encoding == "png":
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        else:
            raise ProtocolError(f"image.encoding must be 'jpeg' or 'png', got {encoding!r}")
        if not ok:
            raise ProtocolError("image could not be encoded")
        return cls(encoding=encoding, shape=tuple(rgb.shape), data=buf.tobytes())

    def to_array(self, field: str = "image") -> np.ndarray:
        """→ (H, W, 3) uint8 RGB; raises ProtocolError naming ``field`` on bad bytes.

        The size in the PNG/JPEG header is checked against ``shape`` before decoding, so a small
        file that inflates to gigabytes is refused for the cost of reading its header."""
        if not self.data:
            raise ProtocolError(f"{field}.data is empty (0 bytes of {self.encoding})")
        if len(self.data) > MAX_IMAGE_BYTES:
            raise ProtocolError(f"{field}.data: {len(self.data)} bytes exceeds the cap "
                                f"{MAX_IMAGE_BYTES}")
        hw = image_header_size(self.data, self.encoding)
        if hw is None:
            raise ProtocolError(f"{field}.data has no {self.encoding} header with a size, got "
                                f"{len(self.data)} bytes starting {self.data[:8]!r}")
        if hw != tuple(self.shape[:2]):
            raise ProtocolError(f"{field}.shape says {tuple(self.shape)}, the {self.encoding} "
                                f"header says {hw[0]}x{hw[1]}")
        try:
            bgr = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error as exc:
            raise ProtocolError(f"{field}.data: {self.encoding} decoder failed: "
                                f"{str(exc).strip()[:120]}") from exc
        if bgr is None:
            raise ProtocolError(f"{field}.data is not a decodable {self.encoding}, got "
                                f"{len(self.data)} bytes starting {self.data[:8]!r}")
        if tuple(bgr.shape) != tuple(self.shape):
            raise ProtocolError(f"{field}.shape says {tuple(self.shape)}, bytes decode to "
                                f"{tuple(bgr.shape)}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_header_size(data: bytes, encoding: str) -> tuple[int, int] | None:
    """(H, W) from a PNG's IHDR or a JPEG's SOF marker, without decoding; None if absent."""
    if encoding == "png":
        if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
            return None
        w, h = struct.unpack(">II", data[16:24])
        return h, w
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xDA)):  # standalone markers carry no length
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        if marker in _JPEG_SOF:
            if i + 9 > len(data):
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return h, w
        i += 2 + length
    return None


class Pose2D(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    x: float
    y: float
    yaw: float


class Scan(BaseModel):
    """The latest 2D LiDAR scan, as ``sensor_msgs/LaserScan`` holds it but in the robot's base
    frame: ``angle_min`` and ``angle_increment`` from the robot's heading (counter-clockwise
    positive, the mount's yaw already added), ranges from the sensor at ``origin`` (x, y in the
    base frame, m: the TurtleBot 4's is 4 cm behind the centre).

    Ranges follow REP 117: a finite range lies in [range_min, range_max]; ``+inf`` is no return
    within range_max, ``-inf`` a return too close to measure. NaN (REP 117's erroneous reading)
    and negative finite ranges are refused here, so every scan on the wire is one the collision
    monitor may trust: whoever reads a robot's scan turns it into this form or drops it."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, allow_inf_nan=False)
    angle_min: float = Field(ge=-2 * np.pi, le=2 * np.pi)
    angle_increment: float
    range_min: float = Field(ge=0.0)
    range_max: float = Field(gt=0.0, le=MAX_SCAN_RANGE)
    ranges: NDArray  # (N,) float32, m
    origin: tuple[float, float] = (0.0, 0.0)
    stamp: float = 0.0  # when the scan was taken (s; the sim: the step's stamp)

    @model_validator(mode="after")
    def _check(self) -> Scan:
        if self.angle_increment == 0 or abs(self.angle_increment) > np.pi:
            raise ValueError(f"angle_increment must be nonzero and at most pi in size, got "
                             f"{self.angle_increment}")
        if self.range_max <= self.range_min:
            raise ValueError(f"range_max must exceed range_min {self.range_min}, got "
                             f"{self.range_max}")
        if any(abs(v) > 1.0 for v in self.origin):
            raise ValueError(f"origin must lie within 1 m of the robot centre, got {self.origin}")
        self.ranges = check_ranges("ranges", self.ranges, self.range_min, self.range_max)
        span = (len(self.ranges) - 1) * abs(self.angle_increment)
        if span > 2 * np.pi + 1e-3:
            raise ValueError(f"ranges: {len(self.ranges)} points x angle_increment "
                             f"{self.angle_increment} span {span:.3f} rad, more than a turn")
        return self


def check_ranges(field: str, ranges: np.ndarray, range_min: float, range_max: float) -> np.ndarray:
    """(N,) ranges in REP 117's form (see :class:`Scan`) as float32, else a ValueError naming
    ``field``, the first bad index and its value."""
    arr = np.asarray(ranges)
    if arr.ndim != 1:
        raise ValueError(f"{field} must have shape (N,), got {tuple(arr.shape)}")
    if len(arr) == 0:
        raise ValueError(f"{field} must hold at least one range, got 0")
    _cap(field, len(arr), MAX_SCAN_POINTS, "points")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{field} must be float, got dtype {arr.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = arr.astype(np.float32)
    finite = np.isfinite(out)
    bad = np.isnan(out) | (finite & ((out < np.float32(range_min)) | (out > np.float32(range_max))))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        v = arr[i]
        why = ("NaN (REP 117's erroneous reading) is not allowed" if np.isnan(v) else
               "negative" if v < 0 else
               f"outside [range_min {range_min}, range_max {range_max}] (REP 117: -inf too "
               f"close, +inf no return)")
        raise ValueError(f"{field}[{i}]: {why}, got {float(v)!r}")
    return out


class Proximity(BaseModel):
    """The Create 3's IR obstacle sensors (``/ir_intensity``, ``irobot_create_msgs/
    IrIntensityVector``): one reading per sensor of :data:`aifnav.proximity.NAMES`, in that
    order, ``-1`` for a sensor the robot did not report; ``stamp`` when they were read (s).
    What a reading means and where each sensor sits: :mod:`aifnav.proximity`."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    values: tuple[int, ...]
    stamp: float = 0.0

    @field_validator("values")
    @classmethod
    def _check_values(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        n = len(proximity.NAMES)
        if len(v) != n:
            raise ValueError(f"must hold {n} readings ({', '.join(proximity.NAMES)}), got {len(v)}")
        for i, x in enumerate(v):
            if not -1 <= x <= proximity.MAX_VALUE:
                raise ValueError(f"values[{i}] ({proximity.NAMES[i]}) must be in [-1, "
                                 f"{proximity.MAX_VALUE}] (-1: not reported), got {x}")
        return v


class Battery(BaseModel):
    """The robot's battery as ``sensor_msgs/BatteryState`` reports it (the Create 3's
    ``/battery_state``): ``percentage`` the charge in [0, 1] (the message's own range),
    ``voltage`` in V (None: unmeasured, the message's NaN), ``status`` its
    ``power_supply_status`` by name, ``stamp`` its header's (s)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    percentage: float = Field(ge=0.0, le=1.0)
    voltage: float | None = None
    status: Literal["unknown", "charging", "discharging", "not_charging", "full"] = "unknown"
    stamp: float = 0.0


class Dock(BaseModel):
    """``irobot_create_msgs/DockStatus``: the dock seen by the sensors the base docks with, and
    whether it is docked; ``stamp`` its header's (s)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    visible: bool = False
    docked: bool = False
    stamp: float = 0.0


class Transform(BaseModel):
    """One edge of the robot's transform tree, as ``geometry_msgs/TransformStamped`` holds it:
    ``child`` in ``parent``, ``translation`` (x, y, z) m, ``rotation`` a unit quaternion
    (x, y, z, w), ``stamp`` its header's (s). Frame ids without tf2's leading '/'."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    parent: str = Field(min_length=1, max_length=MAX_FRAME_ID_CHARS)
    child: str = Field(min_length=1, max_length=MAX_FRAME_ID_CHARS)
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]
    stamp: float = 0.0

    @field_validator("rotation")
    @classmethod
    def _unit(cls, q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        norm = sum(c * c for c in q) ** 0.5
        if abs(norm - 1.0) > TF_QUAT_NORM_TOL:
            raise ValueError(f"must be a unit quaternion (x, y, z, w), got {q} of norm {norm:.6g}")
        return q

    @model_validator(mode="after")
    def _edge(self) -> Transform:
        if self.parent == self.child:
            raise ValueError(f"parent and child must differ, got {self.parent!r} for both")
        return self


class TfMessage(Message):
    """``aif/<robot>/tf``: the robot's own ``/tf`` (``static`` False: the latest transform of
    each edge since the last message, sent at most at the observation rate) or ``/tf_static``
    (True: the whole static tree, sent when it changes and again every
    ``presets.TF_STATIC_EVERY_S``, so a view or recording started later has it within that).
    ``stamp``: when the bridge sent it (its clock, as ``Observation.stamp``)."""

    kind: ClassVar[str] = "tf"
    robot: str = Field(default=DEFAULT_ROBOT, max_length=MAX_ID_CHARS)
    static: bool = False
    transforms: list[Transform] = Field(max_length=MAX_TF_TRANSFORMS)
    stamp: float = 0.0


class Observation(Message):
    """``aif/<robot>/obs``: one camera frame per model step with what the robot did.

    Only the bridge sends them, and its episode is the one they carry: the selector and the world
    model take a new ``episode`` from an episode message, or from ``presets.EPISODE_CONFIRM`` of
    them in a row, never from one (``aifnav/episodes.py``)."""

    kind: ClassVar[str] = "obs"
    robot: str = Field(default=DEFAULT_ROBOT, max_length=MAX_ID_CHARS)
    episode: int = Field(default=0, ge=0)
    step: int = Field(ge=0)
    stamp: float
    image: Image
    odom: Pose2D
    # (v m/s, w rad/s) executed during the step that ended with this frame: a_{t-1} for frame o_t,
    # which is what the world model's transition d^l_t = f(z_{t-1}, s^h_t, a_{t-1}) consumes.
    action: tuple[float, float] = (0.0, 0.0)
    collision: bool = False
    # the plan whose step ran during the step that ended with this frame ('' = none: idle)
    plan_id: str = Field(default="", max_length=MAX_ID_CHARS)
    # the bridge's clock stands still while no plan runs (the sim in lockstep, for evaluation):
    # a decision then costs the robot no time, so the selector need not plan ahead of the plan end
    lockstep: bool = False
    # the seed of the episode's trial (BridgeResetRequest.seed); None on a real robot. The world
    # model's posterior samples and the selector's proposal and EFE seeds derive from it, so a
    # trial run again (a retry, another run) draws the same numbers under a new episode id
    seed: int | None = Field(default=None, ge=0, le=MAX_SEED)
    # the latest LiDAR scan at this step (None: no LiDAR, or none yet)
    scan: Scan | None = None
    # the latest reading of the Create 3's IR obstacle sensors (None: none yet, or a sim without)
    proximity: Proximity | None = None
    # what the bridge's collision monitor did to the step that ended with this frame ('': it
    # passed the plan's command unchanged), e.g. "stop: obstacle 0.21 m ahead"
    monitor: str = Field(default="", max_length=MAX_TEXT_CHARS)
    # the robot is lifted off the floor (the Create 3's /kidnap_status; the sim's bridge/kidnap):
    # the bridge commands zero and plays no plan until it is put down, then starts a new episode
    kidnapped: bool = False
    # the robot's latest battery and dock status (None: the robot does not report it, the sim)
    battery: Battery | None = None
    dock: Dock | None = None


class Plan(Message):
    """``aif/<robot>/plan``: the first T_a steps of the chosen sequence.

    ``stamp`` is when the selector made it, on the clock of its heartbeat's stamps: the bridge
    plays it only while the selector's heartbeat names it (or the plan queued behind it), and
    drops it at the first heartbeat made after it that names another (``Heartbeat``)."""

    kind: ClassVar[str] = "plan"
    plan_id: str = Field(max_length=MAX_ID_CHARS)
    episode: int = Field(default=0, ge=0)
    actions: NDArray  # (T_a, 2) linear m/s, angular rad/s
    dt: float = Field(default=0.2, gt=0.0, le=5.0)
    stamp: float = 0.0
    # The plan this one follows (planned while it ran, scored from where it ends): while the
    # bridge still plays that plan, this one is queued and starts at its end, never cutting it
    # short; when that plan is over (or ''), this one replaces whatever plays at once.
    after: str = Field(default="", max_length=MAX_ID_CHARS)
    # the plan ends at the first contact onset while it plays (the bridge drops it and any plan
    # queued behind it; the selector, seeing the onset, plans again from there): a plan made for
    # a world without the obstacle it hit is not driven on into it
    stop_on_bump: bool = False

    def model_post_init(self, __context: Any) -> None:
        self.actions = _check_shape("actions", self.actions, (None, 2))
        if len(self.actions) == 0:
            raise ValueError("actions must hold at least one step, got 0")
        _cap("actions", len(self.actions), MAX_PLAN_STEPS, "steps")
        if len(self.actions) * self.dt > MAX_PLAN_S + 1e-9:  # 64 × 0.2 is 12.8 in floats too
            raise ValueError(f"actions: {len(self.actions)} steps x dt {self.dt} s = "
                             f"{len(self.actions) * self.dt:.1f} s exceeds the cap {MAX_PLAN_S} s")


class Heartbeat(Message):
    """``aif/<robot>/selector/heartbeat``: the selector vouches for its plans (the dead-man).

    The bridge plays a plan of ``episode`` only while the last heartbeat is younger than its
    lease (``presets.PLAN_LEASE_S``); a selector, router or link that fails stops the robot.
    ``plan_id`` names the last plan the selector sent ('' none), ``stamp`` when the heartbeat
    was made (the clock of ``Plan.stamp``): a plan it does not name, nor the plan queued behind
    it, is one the selector does not stand behind, and the bridge drops it (issue 23)."""

    kind: ClassVar[str] = "heartbeat"
    episode: int = Field(ge=0)
    seq: int = Field(default=0, ge=0)
    plan_id: str = Field(default="", max_length=MAX_ID_CHARS)
    stamp: float = 0.0


class GoalTruth(BaseModel):
    """Sim only, for the bounds and never read by a method: where the goal image was taken and
    which room the trial drives in. ``aifnav eval nav`` fills it; the ``oracle`` and ``render``
    bounds (``services/worldmodel/scorer.py``) score candidates with it."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    pose: Pose2D  # the goal area is GOAL_RADIUS and GOAL_YAW_TOL around it (sim/patterns.py)
    room: str = Field(default="main", max_length=MAX_ID_CHARS)  # the robot's room variant


class Goal(Message):
    """``aif/<robot>/goal``: the goal image o_g (and where it came from, for people)."""

    kind: ClassVar[str] = "goal"
    image: Image
    name: str = Field(default="", max_length=MAX_TEXT_CHARS)
    stamp: float = 0.0
    # sim only, for the bounds (never read by a method): the goal's true pose and the trial's room
    truth: GoalTruth | None = None


class Episode(Message):
    """``aif/<robot>/episode``: start a new episode; belief, n and plans are cleared.

    An operator's word (and the reset of eval nav): every service switches at once, and the
    observations of the episode left are stale from then on."""

    kind: ClassVar[str] = "episode"
    episode: int = Field(ge=0)
    stamp: float = 0.0


class ProposeRequest(Message):
    """``aif/<robot>/policy/propose`` request: the two latest images o_{t-1:t} and actions."""

    kind: ClassVar[str] = "propose_request"
    images: list[Image] = Field(min_length=2, max_length=2)  # [o_{t-1}, o_t]
    past_actions: NDArray  # (2, 2) a_{t-2}, a_{t-1}
    n: int = Field(default=0, ge=0)
    num_candidates: int = Field(default=8, ge=1, le=MAX_PROPOSALS)
    seed: int | None = None

    def model_post_init(self, __context: Any) -> None:
        self.past_actions = _check_shape("past_actions", self.past_actions, (2, 2))


class ProposeReply(Message):
    kind: ClassVar[str] = "propose_reply"
    candidates: NDArray  # (n, 2 + T_F, 2)
    policy_kind: str
    infer_ms: float
    method: str = Field(default="", max_length=MAX_ID_CHARS)  # the policy's, name@digest

    def model_post_init(self, __context: Any) -> None:
        self.candidates = _check_shape("candidates", self.candidates, (None, None, 2))
        _check_candidates("candidates", self.candidates, 2 + MAX_T_F)


def _check_candidates(field: str, c: np.ndarray, max_t: int) -> None:
    if c.shape[0] == 0 or c.shape[1] == 0:
        raise ValueError(f"{field} must be non-empty, got {c.shape}")
    _cap(field, c.shape[0], MAX_CANDIDATES, "candidate count")
    _cap(field, c.shape[1], max_t, "steps (T_F)")


class EfeRequest(Message):
    """``aif/<robot>/worldmodel/efe`` request: candidate futures to imagine from the belief."""

    kind: ClassVar[str] = "efe_request"
    candidates: NDArray  # (n, T_F, 2)
    M: int = Field(default=5, ge=1, le=MAX_SAMPLES)
    N: int = Field(default=5, ge=1, le=MAX_SAMPLES)
    goal: Image | None = None  # None: the goal the world model holds
    seed: int | None = None
    # Wait (up to the query's timeout) until the belief has folded in this observation step, so a
    # decision is never made on a belief that lags the robot (-1: answer at once).
    min_belief_step: int = -1
    episode: int | None = None  # when set, the belief must belong to this episode
    # (P, 2) actions the robot executes before the candidates start (the rest of the running
    # plan, a_s … with s = min_belief_step): imagined first, not scored, so a decision made while
    # a plan runs is scored from where that plan will leave the robot. The world model skips
    # those its belief has already folded in.
    prefix: NDArray | None = None
    # > 0: also return this many imagined frames ô of each candidate, evenly spaced over T_F and
    # ending at its last step, as one JPEG strip per candidate (EfeReply.imagined); for a view
    # (issue 25), never read by a decision. 0: none, and no extra work.
    imagined: int = Field(default=0, ge=0, le=MAX_IMAGINED_FRAMES)

    def model_post_init(self, __context: Any) -> None:
        self.candidates = _check_shape("candidates", self.candidates, (None, None, 2))
        _check_candidates("candidates", self.candidates, MAX_T_F)
        n, t_f = self.candidates.shape[:2]
        if self.imagined > t_f:
            raise ValueError(f"imagined: {self.imagined} frames of a {t_f}-step horizon")
        _cap("imagined", n * self.imagined, MAX_IMAGINED_TOTAL,
             f"frames {n} candidates x {self.imagined} =")
        p = 0
        if self.prefix is not None:
            self.prefix = _check_shape("prefix", self.prefix, (None, 2))
            p = len(self.prefix)
            _cap("prefix", p, MAX_T_F, "steps")
            if p and self.min_belief_step < 0:
                raise ValueError(f"prefix needs min_belief_step (the step its first action "
                                 f"follows), got {self.min_belief_step}")
        _cap("candidates", n * (p + t_f) * self.M * self.N, MAX_EFE_ROLLOUT_STEPS,
             f"rollout steps {n} x (prefix {p} + T_F {t_f}) x M {self.M} x N {self.N} =")


class EfeReply(Message):
    kind: ClassVar[str] = "efe_reply"
    epistemic: NDArray  # (n, T_F) KL[q(s^l|d^l, ô) || p(s^l|d^l)], mean over M x N
    extrinsic: NDArray  # (n, T_F) MSE(f(ô), f(o_g)), mean over M x N
    world_model: str
    belief_step: int  # the last observation step folded into the belief (-1: none)
    infer_ms: float
    # (n, T_F) expected surprise of the bump modality under the preference for not bumping
    # (aifnav/models/worldmodel/bump.py); None from a world model without a bump head
    bump: NDArray | None = None
    method: str = Field(default="", max_length=MAX_ID_CHARS)  # the world model's, name@digest
    # one JPEG strip per candidate when the request asked (EfeRequest.imagined): its imagined
    # frames ô (the first sample of M × N, as scored) left to right; None when not asked
    imagined: list[Image] | None = None

    def model_post_init(self, __context: Any) -> None:
        self.epistemic = _check_shape("epistemic", self.epistemic, (None, None))
        self.extrinsic = _check_shape("extrinsic", self.extrinsic, (None, None))
        if self.extrinsic.shape != self.epistemic.shape:
            raise ValueError(f"extrinsic must have the shape of epistemic "
                             f"{self.epistemic.shape}, got {self.extrinsic.shape}")
        if self.bump is not None:
            self.bump = _check_shape("bump", self.bump, self.epistemic.shape)
        if self.imagined is not None:
            if len(self.imagined) != len(self.epistemic):
                raise ValueError(f"imagined: one strip per candidate ({len(self.epistemic)}), "
                                 f"got {len(self.imagined)}")
            _cap("imagined", sum(len(i.data) for i in self.imagined), MAX_IMAGINED_BYTES,
                 "bytes")


class GoalRefusal(BaseModel):
    """A goal the selector did not take: which (its ``Goal.stamp`` and name) and why, e.g. the
    battery below ``presets.MIN_GOAL_CHARGE``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    stamp: float
    name: str = Field(default="", max_length=MAX_TEXT_CHARS)
    reason: str = Field(max_length=MAX_TEXT_CHARS)


class PlanReport(Message):
    """``aif/<robot>/selector/plan``: what was decided last and why (the paper's Figs. 7–9)."""

    kind: ClassVar[str] = "plan_report"
    status: Literal["ok", "waiting", "error", "idle"]
    reason: str = ""
    mode: str = "full"
    episode: int = 0
    n: int = 0
    step: int = -1
    precision: float = 0.0
    plan: Plan | None = None
    candidates: NDArray | None = None  # (n, 2 + T_F, 2)
    epistemic: NDArray | None = None  # (n, T_F)
    extrinsic: NDArray | None = None  # (n, T_F)
    bump: NDArray | None = None  # (n, T_F) the bump modality's term, when it entered G
    range: NDArray | None = None  # (n, T_F) the range modality's term, when it entered G
    G: NDArray | None = None  # (n,)
    chosen: int = -1
    policy_kind: str = ""
    world_model: str = ""
    # the method the selector runs (aifnav/method.py): name@digest, and its resolved value as
    # JSON; the methods the policy and world model said they run, where they differ from it
    method: str = Field(default="", max_length=MAX_ID_CHARS)
    method_json: str = Field(default="", max_length=MAX_METHOD_JSON)
    method_mismatch: dict[str, str] = Field(default_factory=dict)
    timings_ms: dict[str, float] = Field(default_factory=dict)
    # the bridge's collision monitor verdict on the observation this report was made on (an
    # ``ok`` report: the one its decision began from), '' none: why the bridge cut the last plan
    monitor: str = Field(default="", max_length=MAX_TEXT_CHARS)
    # the robot as the latest observation tells it: lifted (no plan until it is put down), its
    # battery and dock (None: not reported)
    kidnapped: bool = False
    battery: Battery | None = None
    dock: Dock | None = None
    # the latest goal this selector refused (None: it took every goal it was sent)
    goal_refused: GoalRefusal | None = None
    stamp: float = 0.0
    # the chosen candidate's imagined frames as one JPEG strip (EfeReply.imagined[chosen]), when
    # the selector asked for them (--imagined K); None otherwise
    imagined: Image | None = None


class BridgeKidnapRequest(Message):
    """``aif/<robot>/bridge/kidnap`` (sim only): lift the robot, carry it to ``pose`` and put it
    down mid-run, as a person kidnaps a real one; the reply is the first observation of the
    episode the bridge then starts."""

    kind: ClassVar[str] = "bridge_kidnap"
    pose: Pose2D


class BridgeResetRequest(Message):
    """``aif/<robot>/bridge/reset`` (sim only): teleport to a pose; the reply is the first obs."""

    kind: ClassVar[str] = "bridge_reset"
    pose: Pose2D
    episode: int = Field(default=0, ge=0)
    # "main" | "unseen": which room variant to load
    obstacles: str = Field(default="main", max_length=MAX_ID_CHARS)
    # the trial's seed (eval nav: a function of --seed, case and trial): the sim's noise and,
    # through the observations, every service's draws in this episode come from it
    seed: int | None = Field(default=None, ge=0, le=MAX_SEED)


class Ask(Message):
    """An empty request (``selector/plan``, the selector's ``goal`` queryable)."""

    kind: ClassVar[str] = "ask"


class BridgeStateRequest(Message):
    kind: ClassVar[str] = "bridge_state_request"
    since_step: int = -1  # sim: also return the ground-truth path from this step on (-1: none)


class BridgeState(Message):
    kind: ClassVar[str] = "bridge_state"
    backend: str
    step: int
    collisions: int
    plan_active: bool
    pressed: int = 0  # steps spent against an obstacle or under the bump reflex (sim)
    plan_id: str = ""
    pose: Pose2D | None = None  # ground truth, sim only
    odom: Pose2D | None = None
    last_cmd: tuple[float, float] = (0.0, 0.0)
    episode: int = 0
    path: NDArray | None = None  # (k, 4) step, x, y, yaw ground truth since since_step (sim)
    # (k, 2) per row of path: a contact began in that step, the step was pressed (sim); a
    # trial counts both up to the step it ended at, however late it polled
    events: NDArray | None = None
    # the collision monitor's last verdict that changed a command ('' none since the episode
    # began), and how many steps it stopped and slowed (services/robot_bridge/monitor.py)
    monitor: str = Field(default="", max_length=MAX_TEXT_CHARS)
    monitor_stops: int = 0
    monitor_slows: int = 0
    # lifted now, and how many times the robot was put down since the bridge started (each
    # began an episode); the robot's latest battery and dock (None: not reported)
    kidnapped: bool = False
    kidnaps: int = 0
    battery: Battery | None = None
    dock: Dock | None = None
    # plans dropped with the robot stopped since the bridge started, by cause: "lapsed" (the
    # dead-man: no heartbeat for the lease), "gone" (a producer's presence token lost),
    # "disowned" (the selector's heartbeat names another plan)
    safety_stops: dict[str, int] = Field(default_factory=dict)
    stamp: float = 0.0

    def model_post_init(self, __context: Any) -> None:
        if self.path is not None:
            self.path = _check_shape("path", self.path, (None, 4))
        if self.events is not None:
            rows = None if self.path is None else len(self.path)
            self.events = _check_shape("events", self.events, (rows, 2))


M = TypeVar("M", bound=BaseModel)


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def decode(cls: type[M], payload: bytes | bytearray | memoryview | None) -> M:
    """Bytes → message ``cls``; every failure is a ProtocolError naming the field and value."""
    if payload is None or len(payload) == 0:
        raise ProtocolError(f"{cls.__name__}: empty payload")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"{cls.__name__}: payload of {len(payload)} bytes exceeds the cap "
                            f"{MAX_PAYLOAD_BYTES}")
    try:
        raw = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types for garbage
        raise ProtocolError(f"{cls.__name__}: payload is not msgpack "
                            f"({type(exc).__name__}: {exc})") from exc
    if not isinstance(raw, dict):
        raise ProtocolError(f"{cls.__name__}: expected a map, got {type(raw).__name__}")
    version = raw.get("schema_version", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise ProtocolError(
            f"{cls.__name__}.schema_version: expected {SCHEMA_VERSION}, got {version!r}"
        )
    try:
        return cls.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "<root>"
        msg = first["msg"]
        raise ProtocolError(
            f"{cls.__name__}.{loc}: {msg}; got {_describe(first.get('input'))}"
        ) from exc
    except (ValueError, TypeError, OverflowError, MemoryError) as exc:
        raise ProtocolError(f"{cls.__name__}: {type(exc).__name__}: {exc}") from exc


def encode(msg: BaseModel) -> bytes:
    return msgpack.packb(msg.model_dump(), use_bin_type=True)

"""Every key expression and every message of the aifnav wire protocol (DESIGN §3).

Bytes on the wire are msgpack. Numpy arrays travel as ``{"__nd__": [dtype, shape, raw bytes]}``,
images as JPEG or PNG bytes plus their shape. Nothing is ever pickled.

Decoding anything malformed raises :class:`ProtocolError`, whose message names the field and what
it got, so a service can answer ``reply_err`` with it and keep serving.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal, TypeVar

import cv2
import msgpack
import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, PlainSerializer, ValidationError

SCHEMA_VERSION = 1
DEFAULT_ROBOT = "tb4"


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


# ROS 2 topics as zenoh-bridge-ros2dds maps them (DESIGN §4): the topic name without its leading
# slash, under the bridge's namespace if it has one.
ROS_CMD_VEL = "cmd_vel"
ROS_IMAGE = "oakd/rgb/preview/image_raw"
ROS_ODOM = "odom"
ROS_HAZARD = "hazard_detection"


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
        return np.asarray(value, dtype=np.float32)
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
    if arr.ndim != len(shape) or any(s is not None and s != a
                                          for s, a in zip(shape, arr.shape, strict=True)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{field} must have shape {want}, got {tuple(arr.shape)}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{field} must be numeric, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
        raise ValueError(f"{field} must be finite, got NaN or inf")
    return arr.astype(np.float32)


# --------------------------------------------------------------------------- messages


class Message(BaseModel):
    """Base of every message: a schema version and strict fields."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)
    schema_version: int = SCHEMA_VERSION
    kind: ClassVar[str] = "message"

    def encode(self) -> bytes:
        return msgpack.packb(self.model_dump(), use_bin_type=True)


class Image(BaseModel):
    """An RGB image as compressed bytes; ``shape`` is (H, W, 3) of the decoded array."""

    model_config = ConfigDict(extra="forbid")
    encoding: Literal["jpeg", "png"]
    shape: tuple[int, int, int]
    data: bytes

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
        """→ (H, W, 3) uint8 RGB; raises ProtocolError naming ``field`` on bad bytes."""
        bgr = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ProtocolError(f"{field}.data is not a decodable {self.encoding}, got "
                                f"{len(self.data)} bytes starting {self.data[:8]!r}")
        if tuple(bgr.shape) != tuple(self.shape):
            raise ProtocolError(f"{field}.shape says {tuple(self.shape)}, bytes decode to "
                                f"{tuple(bgr.shape)}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class Pose2D(BaseModel):
    model_config = ConfigDict(extra="forbid")
    x: float
    y: float
    yaw: float


class Observation(Message):
    """``aif/<robot>/obs``: one camera frame per model step with what the robot did."""

    kind: ClassVar[str] = "obs"
    robot: str = DEFAULT_ROBOT
    episode: int = 0
    step: int = Field(ge=0)
    stamp: float
    image: Image
    odom: Pose2D
    # (v m/s, w rad/s) executed during the step that ended with this frame: a_{t-1} for frame o_t,
    # which is what the world model's transition d^l_t = f(z_{t-1}, s^h_t, a_{t-1}) consumes.
    action: tuple[float, float] = (0.0, 0.0)
    collision: bool = False
    plan_id: str = ""


class Plan(Message):
    """``aif/<robot>/plan``: the first T_a steps of the chosen sequence."""

    kind: ClassVar[str] = "plan"
    plan_id: str
    episode: int = 0
    actions: NDArray  # (T_a, 2) linear m/s, angular rad/s
    dt: float = Field(default=0.2, gt=0.0, le=5.0)
    stamp: float = 0.0

    def model_post_init(self, __context: Any) -> None:
        self.actions = _check_shape("actions", self.actions, (None, 2))
        if len(self.actions) == 0:
            raise ValueError("actions must hold at least one step, got 0")


class Goal(Message):
    """``aif/<robot>/goal``: the goal image o_g (and where it came from, for people)."""

    kind: ClassVar[str] = "goal"
    image: Image
    name: str = ""
    stamp: float = 0.0


class Episode(Message):
    """``aif/<robot>/episode``: start a new episode; belief, n and plans are cleared."""

    kind: ClassVar[str] = "episode"
    episode: int = Field(ge=0)
    stamp: float = 0.0


class ProposeRequest(Message):
    """``aif/<robot>/policy/propose`` request: the two latest images o_{t-1:t} and actions."""

    kind: ClassVar[str] = "propose_request"
    images: list[Image] = Field(min_length=2, max_length=2)  # [o_{t-1}, o_t]
    past_actions: NDArray  # (2, 2) a_{t-2}, a_{t-1}
    n: int = Field(default=0, ge=0)
    num_candidates: int = Field(default=8, ge=1, le=256)
    seed: int | None = None

    def model_post_init(self, __context: Any) -> None:
        self.past_actions = _check_shape("past_actions", self.past_actions, (2, 2))


class ProposeReply(Message):
    kind: ClassVar[str] = "propose_reply"
    candidates: NDArray  # (n, 2 + T_F, 2)
    policy_kind: str
    infer_ms: float

    def model_post_init(self, __context: Any) -> None:
        self.candidates = _check_shape("candidates", self.candidates, (None, None, 2))


class EfeRequest(Message):
    """``aif/<robot>/worldmodel/efe`` request: candidate futures to imagine from the belief."""

    kind: ClassVar[str] = "efe_request"
    candidates: NDArray  # (n, T_F, 2)
    M: int = Field(default=5, ge=1, le=64)
    N: int = Field(default=5, ge=1, le=64)
    goal: Image | None = None  # None: the goal the world model holds
    seed: int | None = None
    # Wait (up to the query's timeout) until the belief has folded in this observation step, so a
    # decision is never made on a belief that lags the robot (-1: answer at once).
    min_belief_step: int = -1
    episode: int | None = None  # when set, the belief must belong to this episode

    def model_post_init(self, __context: Any) -> None:
        self.candidates = _check_shape("candidates", self.candidates, (None, None, 2))
        if self.candidates.shape[0] == 0 or self.candidates.shape[1] == 0:
            raise ValueError(f"candidates must be non-empty, got {self.candidates.shape}")


class EfeReply(Message):
    kind: ClassVar[str] = "efe_reply"
    epistemic: NDArray  # (n, T_F) KL[q(s^l|d^l, ô) || p(s^l|d^l)], mean over M x N
    extrinsic: NDArray  # (n, T_F) MSE(f(ô), f(o_g)), mean over M x N
    world_model: str
    belief_step: int  # the last observation step folded into the belief (-1: none)
    infer_ms: float

    def model_post_init(self, __context: Any) -> None:
        self.epistemic = _check_shape("epistemic", self.epistemic, (None, None))
        self.extrinsic = _check_shape("extrinsic", self.extrinsic, (None, None))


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
    G: NDArray | None = None  # (n,)
    chosen: int = -1
    policy_kind: str = ""
    world_model: str = ""
    timings_ms: dict[str, float] = Field(default_factory=dict)
    stamp: float = 0.0


class BridgeResetRequest(Message):
    """``aif/<robot>/bridge/reset`` (sim only): teleport to a pose; the reply is the first obs."""

    kind: ClassVar[str] = "bridge_reset"
    pose: Pose2D
    episode: int = 0
    obstacles: str = "main"  # "main" | "unseen": which room variant to load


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
    plan_id: str = ""
    pose: Pose2D | None = None  # ground truth, sim only
    odom: Pose2D | None = None
    last_cmd: tuple[float, float] = (0.0, 0.0)
    episode: int = 0
    path: NDArray | None = None  # (k, 4) step, x, y, yaw ground truth since since_step (sim)
    stamp: float = 0.0


M = TypeVar("M", bound=BaseModel)


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def decode(cls: type[M], payload: bytes | bytearray | memoryview | None) -> M:
    """Bytes → message ``cls``; every failure is a ProtocolError naming the field and value."""
    if payload is None or len(payload) == 0:
        raise ProtocolError(f"{cls.__name__}: empty payload")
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
    except ValueError as exc:
        raise ProtocolError(f"{cls.__name__}: {exc}") from exc


def encode(msg: BaseModel) -> bytes:
    return msgpack.packb(msg.model_dump(), use_bin_type=True)

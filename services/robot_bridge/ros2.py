"""The ``ros2`` backend: a TurtleBot 4 behind ``zenoh-bridge-ros2dds`` or on ``rmw_zenoh``
(DESIGN §4).

No ROS install: messages are CDR, encoded and decoded with rosbags (``aifnav.ros_msgs``). This
module holds the robot-side state and the codecs; ``ros_link.py`` wires its handlers to the Zenoh
keys of the chosen ROS transport (the type names it reports go into rmw_zenoh's keys).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from aifnav import presets, protocol, ros_msgs
from aifnav.sim.lidar import MOUNT_X, MOUNT_YAW
from services.robot_bridge.frame import Frame

log = logging.getLogger(__name__)


class Ros2Backend:
    """Latest camera frame, odometry, bump onsets and LiDAR scan from the robot, and the Create 3
    base's kidnap, battery and dock status; the robot's own transform tree (``/tf``: the latest
    transform of each edge since :meth:`take_tf`; ``/tf_static``: the whole static tree, kept);
    Twist payloads to it.

    A ``backend.StreamingBackend``: the robot runs on its own clock."""

    name = "ros2"

    def __init__(self, compressed: bool = False, stamped: bool = False,
                 camera_hw: tuple[int, int] = presets.CAMERA_HW, distro: str = "humble",
                 image_topic: str = protocol.ROS_IMAGE,
                 scan_mount: tuple[float, float, float] = (MOUNT_X, 0.0, MOUNT_YAW)) -> None:
        """``scan_mount``: the LiDAR's (x, y, yaw) in the base frame (the TurtleBot 4's
        ``rplidar_link``: 4 cm behind the centre, a quarter turn), applied to every scan."""
        self.scan_mount = tuple(float(v) for v in scan_mount)
        self.image_topic = image_topic
        self.compressed = compressed
        self.stamped = stamped
        self.camera_hw = camera_hw
        self.distro = distro
        self._lock = threading.Lock()
        self._image = None
        self._image_stamp = 0.0
        self._odom: tuple[float, float, float] | None = None
        self._bumps_since_frame = 0
        self._bumping = False
        self._scan: protocol.Scan | None = None
        self._scan_at = 0.0  # monotonic receipt time (the robot's clock may differ from ours)
        self._ir: protocol.Proximity | None = None  # the Create 3's IR obstacle sensors
        self._ir_at = 0.0
        self.collisions = 0
        self.errors = 0
        # the base's status (issue 25), each replaced whole by its handler: the bridge reads
        # ``kidnapped`` after every sample and acts on a change (lifted: stop; put down: a new
        # episode), ``battery`` and ``dock`` go into every observation (None: not heard yet)
        self.kidnapped = False
        self.battery: protocol.Battery | None = None
        self.dock: protocol.Dock | None = None
        # the robot's tree (issue 25), by (parent, child): /tf since the last take_tf, and
        # /tf_static as tf2's static buffer keeps it (every edge ever latched, the latest wins);
        # each at most MAX_TF_TRANSFORMS edges, so one TfMessage always carries it
        self._tf: dict[tuple[str, str], protocol.Transform] = {}
        self._tf_static: dict[tuple[str, str], protocol.Transform] = {}
        self._tf_static_changed = False

    # ---- robot → bridge (handlers for subscribers; each raises ProtocolError on bad bytes)

    def subscriptions(self) -> dict[str, Callable[[bytes], None]]:
        return {self.image_topic: self.on_image, protocol.ROS_ODOM: self.on_odom,
                protocol.ROS_HAZARD: self.on_hazard, protocol.ROS_SCAN: self.on_scan,
                protocol.ROS_IR: self.on_ir,
                protocol.ROS_KIDNAP: self.on_kidnap, protocol.ROS_BATTERY: self.on_battery,
                protocol.ROS_DOCK: self.on_dock, protocol.ROS_TF: self.on_tf,
                protocol.ROS_TF_STATIC: self.on_tf_static}

    def topic_types(self) -> dict[str, str]:
        """ROS type of each topic in :meth:`subscriptions` (``pkg/msg/Name``)."""
        image = ros_msgs.COMPRESSED_IMAGE if self.compressed else ros_msgs.IMAGE
        return {self.image_topic: image, protocol.ROS_ODOM: ros_msgs.ODOMETRY,
                protocol.ROS_HAZARD: ros_msgs.HAZARD_DETECTION_VECTOR,
                protocol.ROS_SCAN: ros_msgs.LASER_SCAN,
                protocol.ROS_IR: ros_msgs.IR_INTENSITY_VECTOR,
                protocol.ROS_KIDNAP: ros_msgs.KIDNAP_STATUS,
                protocol.ROS_BATTERY: ros_msgs.BATTERY_STATE,
                protocol.ROS_DOCK: ros_msgs.DOCK_STATUS, protocol.ROS_TF: ros_msgs.TF_MESSAGE,
                protocol.ROS_TF_STATIC: ros_msgs.TF_MESSAGE}

    @property
    def cmd_type(self) -> str:
        """ROS type of what :meth:`command` encodes."""
        return ros_msgs.TWIST_STAMPED if self.stamped else ros_msgs.TWIST

    def set_cmd_type(self, msgtype: str) -> None:
        """Encode commands as ``msgtype`` from now on: the link follows the type the robot's
        velocity subscriber declares (``ros_link.CmdType``)."""
        if msgtype not in (ros_msgs.TWIST, ros_msgs.TWIST_STAMPED):
            raise ValueError(f"cmd type must be {ros_msgs.TWIST!r} or {ros_msgs.TWIST_STAMPED!r}, "
                             f"got {msgtype!r}")
        self.stamped = msgtype == ros_msgs.TWIST_STAMPED

    def on_image(self, payload: bytes) -> None:
        if self.compressed:
            rgb = ros_msgs.decode_compressed_image(payload, distro=self.distro)
        else:
            rgb = ros_msgs.decode_image(payload, distro=self.distro)
        rgb = ros_msgs.fit_camera(rgb, self.camera_hw)  # the bag importer's mode too
        with self._lock:
            self._image, self._image_stamp = rgb, time.time()

    def on_odom(self, payload: bytes) -> None:
        x, y, yaw, _ = ros_msgs.decode_odometry(payload, distro=self.distro)
        with self._lock:
            self._odom = (x, y, yaw)

    def on_hazard(self, payload: bytes) -> None:
        """A bump counts once per onset: a vector with a BUMP after one without."""
        bumping = ros_msgs.BUMP in ros_msgs.decode_hazards(payload, distro=self.distro)
        with self._lock:
            if bumping and not self._bumping:
                self.collisions += 1
                self._bumps_since_frame += 1
            self._bumping = bumping

    def on_scan(self, payload: bytes) -> None:
        """The latest scan, turned into the base frame; a bad one leaves the last one as it
        was (its age then tells the monitor how far to trust it)."""
        scan = ros_msgs.decode_scan_in_base(payload, self.scan_mount, self.distro)
        with self._lock:
            self._scan, self._scan_at = scan, time.monotonic()

    def on_ir(self, payload: bytes) -> None:
        """The latest IR obstacle readings; a bad message leaves the last ones as they were."""
        ir = ros_msgs.decode_ir(payload, self.distro)
        with self._lock:
            self._ir, self._ir_at = ir, time.monotonic()

    def on_kidnap(self, payload: bytes) -> None:
        """``/kidnap_status``: the base says it is lifted (wheel drop and cliff sensors) or
        back on the floor; a bad message leaves the state as it was."""
        self.kidnapped = ros_msgs.decode_kidnap(payload, distro=self.distro)

    def on_battery(self, payload: bytes) -> None:
        """``/battery_state``: a message with no charge known (NaN) leaves the last one."""
        battery = ros_msgs.decode_battery(payload, distro=self.distro)
        if battery is not None:
            self.battery = battery

    def on_dock(self, payload: bytes) -> None:
        self.dock = ros_msgs.decode_dock(payload, distro=self.distro)

    def on_tf(self, payload: bytes) -> None:
        """``/tf``: each edge's latest transform, until :meth:`take_tf` (a bad message, or one
        that would hold more edges than a message may carry, changes nothing)."""
        self._keep(self._tf, ros_msgs.decode_tf(payload, distro=self.distro), "/tf")

    def on_tf_static(self, payload: bytes) -> None:
        """``/tf_static``: its edges join the static tree (a publisher latches only its own)."""
        edges = ros_msgs.decode_tf(payload, distro=self.distro)
        if self._keep(self._tf_static, edges, "/tf_static"):
            with self._lock:
                self._tf_static_changed = True

    def _keep(self, tree: dict, edges: list[protocol.Transform], topic: str) -> bool:
        """``edges`` into ``tree``, the latest of an edge winning; whether any edge changed."""
        with self._lock:
            new = {(e.parent, e.child) for e in edges} - tree.keys()
            if len(tree) + len(new) > protocol.MAX_TF_TRANSFORMS:
                raise protocol.ProtocolError(
                    f"{topic}: {len(tree) + len(new)} edges exceeds the cap "
                    f"{protocol.MAX_TF_TRANSFORMS} (new: {sorted(new)[:3]}...)")
            changed = False
            for e in edges:
                changed |= tree.get((e.parent, e.child)) != e
                tree[e.parent, e.child] = e
            return changed

    def take_tf(self) -> list[protocol.Transform]:
        """The latest ``/tf`` transform of each edge heard since the last call."""
        with self._lock:
            edges, self._tf = list(self._tf.values()), {}
        return edges

    def static_tf(self) -> tuple[list[protocol.Transform], bool]:
        """(the whole ``/tf_static`` tree, whether it changed since the last call)."""
        with self._lock:
            changed, self._tf_static_changed = self._tf_static_changed, False
            return list(self._tf_static.values()), changed

    def latest_scan(self) -> tuple[protocol.Scan | None, float]:
        """(the latest scan or None, its age in s from its receipt)."""
        with self._lock:
            if self._scan is None:
                return None, float("inf")
            return self._scan, time.monotonic() - self._scan_at

    def latest_proximity(self) -> tuple[protocol.Proximity | None, float]:
        """(the latest IR obstacle readings or None, their age in s from their receipt)."""
        with self._lock:
            if self._ir is None:
                return None, float("inf")
            return self._ir, time.monotonic() - self._ir_at

    # ---- bridge → robot

    def command(self, v: float, w: float) -> bytes:
        return ros_msgs.encode_twist(v, w, stamped=self.stamped, distro=self.distro,
                                     stamp=time.time())

    def frame(self) -> Frame | None:
        """The newest frame since the last call (None until camera and odometry have spoken)."""
        with self._lock:
            if self._image is None:
                return None
            collision = self._bumps_since_frame > 0
            self._bumps_since_frame = 0
            odom = self._odom if self._odom is not None else (0.0, 0.0, 0.0)
            return Frame(self._image, odom, collision, None, self._image_stamp, self._scan,
                         self._ir)

    def close(self) -> None:
        """Nothing to release: the robot's topics belong to the bridge's session."""

    @property
    def camera_age(self) -> float:
        with self._lock:
            return float("inf") if self._image is None else time.time() - self._image_stamp

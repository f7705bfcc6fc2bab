"""The LiDAR scan and the bridge's collision monitor as Foxglove messages (issue 22).

- :func:`laser_scan`: ``protocol.Scan`` → ``foxglove.LaserScan`` in ``base_link``. The scan's
  angles are already in the base frame (the mount's yaw added) and its ranges start at the laser
  (``Scan.origin``), so the message's ``pose`` is that origin with no rotation: no laser frame
  (and no transform of it on ``/tf``) is needed.
- :func:`ir_rays`: the Create 3's IR obstacle sensors (``protocol.Proximity``) as one line per
  sensor in ``base_link``, at their height, from the sensor to its return (red, with the distance
  read back) or faint to the end of its range where it reads nothing.
- :func:`monitor_zones`: the stop and slow-down zones (``services/robot_bridge/monitor.py``) as
  rings round the footprint in ``base_link``, coloured by the step's verdict, with its text.

Ranges keep REP 117's ``+inf`` (no return within range_max) and ``-inf`` (too close to measure)
as they are: protobuf's float64 carries them exactly, so a recording says what the sensor said.
``foxglove.LaserScan`` has no range_min / range_max and its docs say nothing of invalid ranges;
the app's 3D panel (its LaserScans renderer) bounds this schema's ranges by -Infinity and
+Infinity only. So a stand-in such as 0 or range_max would be drawn as a return that is not
there, while a non-finite range gives a non-finite vertex, which is clipped: no point is drawn
for it, and the raw message view shows ``Infinity``. NaN never reaches here (``protocol.Scan``
refuses it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from foxglove.messages import (
    Color,
    KeyValuePair,
    LaserScan,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from aifnav import presets, protocol, proximity

PASS, SLOW, STOP = "pass", "slow", "stop"  # the monitor's actions (its Verdict.action)
# (r, g, b) of each verdict (the SDK's Color is write-only from Python)
VERDICT_COLORS = {PASS: (0.2, 0.8, 0.3), SLOW: (1.0, 0.65, 0.0), STOP: (0.95, 0.15, 0.1)}
_FOOTPRINT = Color(r=0.6, g=0.6, b=0.6, a=0.8)
_RING_POINTS = 48  # 7.5° apart: a 0.32 m ring is off a true circle by < 0.7 mm


@dataclass(frozen=True)
class MonitorZones:
    """The monitor's zones, m: by default the bridge's (both read them from ``presets``)."""

    radius: float = presets.ROBOT_RADIUS  # the round footprint
    stop_margin: float = presets.MONITOR_STOP_MARGIN  # beyond the footprint: the stop zone
    slow_margin: float = presets.MONITOR_SLOW_MARGIN  # beyond the footprint: the slow-down zone

    def __post_init__(self) -> None:
        if not 0 < self.radius:
            raise ValueError(f"radius must be positive, got {self.radius!r}")
        if not 0 <= self.stop_margin <= self.slow_margin:
            raise ValueError(f"margins must satisfy 0 <= stop_margin <= slow_margin, got "
                             f"stop_margin {self.stop_margin!r}, slow_margin {self.slow_margin!r}")


def verdict_of(monitor: str) -> str:
    """``Observation.monitor`` → PASS, SLOW or STOP ('' is a command passed unchanged, also by a
    bridge whose monitor is off)."""
    for action in (STOP, SLOW):
        if monitor.startswith(action):
            return action
    return PASS


def _origin_pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z),
                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def laser_scan(scan: protocol.Scan, stamp: Timestamp, frame_id: str) -> LaserScan:
    """One scan in ``frame_id`` (the base frame), stamped ``stamp``: the observation's, so the
    app places it with the ``/tf`` of the step it rode with, the pose the monitor judged it from
    (a robot's scan header may keep another clock than the bridge's odometry)."""
    n = len(scan.ranges)
    return LaserScan(timestamp=stamp, frame_id=frame_id,
                     pose=_origin_pose(float(scan.origin[0]), float(scan.origin[1])),
                     start_angle=float(scan.angle_min),
                     end_angle=float(scan.angle_min + (n - 1) * scan.angle_increment),
                     ranges=scan.ranges.astype(float).tolist())


_IR_HIT = Color(r=0.95, g=0.15, b=0.1, a=1.0)
_IR_CLEAR = Color(r=0.6, g=0.6, b=0.6, a=0.3)


def ir_rays(ir: protocol.Proximity, stamp: Timestamp, frame_id: str) -> SceneUpdate:
    """Each IR sensor's ray in ``frame_id`` (following the robot): to its return where it reads
    something (the distance a white surface would be at, as the monitor reads it), else faint
    to the end of its range; the readings as metadata."""
    dist = proximity.distance(np.asarray(ir.values))
    lines = []
    for (_, x, y, yaw), d in zip(proximity.SENSORS, dist, strict=True):
        hit = bool(np.isfinite(d))
        r = float(d) if hit else proximity.RANGE
        ends = [Point3(x=x, y=y, z=proximity.HEIGHT),
                Point3(x=x + r * math.cos(yaw), y=y + r * math.sin(yaw), z=proximity.HEIGHT)]
        lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_origin_pose(),
                                   thickness=0.012 if hit else 0.005, scale_invariant=False,
                                   color=_IR_HIT if hit else _IR_CLEAR, points=ends))
    meta = [KeyValuePair(key=name, value=str(v)) for name, v in zip(proximity.NAMES, ir.values,
                                                                    strict=True)]
    return SceneUpdate(entities=[SceneEntity(timestamp=stamp, frame_id=frame_id, id="ir",
                                             frame_locked=True, lines=lines, metadata=meta)])


def _ring(radius: float, color: Color, thickness: float) -> LinePrimitive:
    points = [Point3(x=radius * math.cos(a), y=radius * math.sin(a), z=0.01)
              for a in (2 * math.pi * k / _RING_POINTS for k in range(_RING_POINTS))]
    return LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=_origin_pose(),
                         thickness=thickness, scale_invariant=False, color=color, points=points)


def monitor_zones(monitor: str, stamp: Timestamp, frame_id: str,
                  zones: MonitorZones | None = None) -> SceneUpdate:
    """The footprint, the stop and the slow-down zone in ``frame_id`` (following the robot),
    both zones in the colour of the step's verdict, the zone that acted drawn thick, and the
    verdict's text; the verdict and its reason also as metadata."""
    zones = zones or MonitorZones()
    action = verdict_of(monitor)
    r, g, b = VERDICT_COLORS[action]
    color, faint = Color(r=r, g=g, b=b, a=1.0), Color(r=r, g=g, b=b, a=0.45)
    thick, thin = 0.025, 0.008
    lines = [_ring(zones.radius, _FOOTPRINT, thin)]
    for zone, margin in ((STOP, zones.stop_margin), (SLOW, zones.slow_margin)):
        acted = action == zone
        lines.append(_ring(zones.radius + margin, color if acted else faint,
                           thick if acted else thin))
    text = TextPrimitive(pose=_origin_pose(z=0.35), billboard=True, font_size=13.0,
                         scale_invariant=True, color=color, text=monitor or PASS)
    return SceneUpdate(entities=[SceneEntity(
        timestamp=stamp, frame_id=frame_id, id="monitor", frame_locked=True, lines=lines,
        texts=[text], metadata=[KeyValuePair(key="verdict", value=action),
                                KeyValuePair(key="reason", value=monitor)])])

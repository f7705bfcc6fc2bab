"""The collision monitor: the bridge's last line before contact, with no I/O (issue 22).

As Nav2's ``collision_monitor``: zones around the footprint checked against the latest scan at
every control step, here projected along the command, as its ``approach`` mode projects the
footprint, for ``horizon_s`` (one model step) plus the scan's age (the robot has moved on the
command since the scan was taken):

- **stop zone**: the round footprint (``ROBOT_RADIUS``) grown by ``stop_margin``. A command whose
  projected motion would bring ``min_points`` scan points into it, closer than they are now and
  closer than the nearest point is now (by ``tolerance``), has its translation cut to zero; a
  robot already in the zone may so drive along a wall or away from it, but not nearer to
  anything (Nav2's approach check, judged per point, would hold a robot 5 cm beside a wall
  there: every point ahead along the wall comes nearer, and the method's plans, all cut at their
  first step, never got it out in the twin). Nearer than ``hard_margin`` nothing may come.
  The rotation is kept, since a round footprint turning about its centre sweeps nothing new
  (the rotation is checked all the same, for any footprint to come).
  The bridge then drops the rest of the plan (in lockstep: the plan step is cut there).
- **slow-down zone**: the footprint grown by ``slow_margin``: the command (v and w together, so
  the arc the plan drew is kept, as Nav2 scales the whole twist) is scaled by ``slow_ratio``.

Only motion *towards* a point is judged, so a robot in the zone can still back or turn away
(Nav2's static stop polygon would hold it there for good). Points within ``self_margin`` inside
the footprint are the robot's own parts (a real obstacle cannot be there: the bumper stops it
first) and are ignored, as are non-finite ranges (REP 117: ``+inf`` nothing there, ``-inf``
within the A1M8's 0.15 m, which from 4 cm behind the centre lies inside the footprint but for a
2 cm sliver behind it).

**The IR obstacle sensors** (the Create 3's seven, :mod:`aifnav.proximity`) see what stands
below the scan's plane, 0.193 m up: a chair's base. Each sensor that reads something is one more
obstacle point, at its distance along its heading, judged as the scan's points are. One such
point counts as ``min_points`` scan points: a reading is already the sensor's whole cone, where
one LiDAR return is one ray. Readings older than ``max_age_s`` are left out (the Create 3 sends
62 a second); no readings at all change nothing, since the scan is what vouches for free space.

A stale scan (older than ``max_age_s``) or none at all is not trusted as clear: translation
stops, rotation passes. Stopping is the choice because the scan is the only evidence of free
space the monitor has, and a driver that dies or a link that drops /scan would otherwise turn
the monitor off silently while the robot drives on; rotating in place stays allowed, as it cannot
sweep into anything. The sim's scan comes with the step and is never stale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aifnav import proximity
from aifnav.presets import MONITOR_SLOW_MARGIN, MONITOR_STOP_MARGIN, ROBOT_RADIUS
from aifnav.protocol import Proximity, Scan

PASS, SLOW, STOP = "pass", "slow", "stop"


@dataclass(frozen=True)
class MonitorConfig:
    radius: float = ROBOT_RADIUS  # m, the TurtleBot 4's round footprint
    stop_margin: float = MONITOR_STOP_MARGIN  # m beyond the footprint (presets: why)
    slow_margin: float = MONITOR_SLOW_MARGIN  # m beyond the footprint
    slow_ratio: float = 0.5  # the command's scale in the slow-down zone
    horizon_s: float = 0.2  # s of motion projected: one model step (and 4 control ticks)
    substeps: int = 8  # poses along the horizon (≤ 1 cm apart at 0.3 m/s)
    min_points: int = 2  # points in a zone that count (one stray return stops nothing)
    max_age_s: float = 0.5  # s: an older scan is not trusted (a 5.5 Hz scan is ≤ 0.18 s old)
    self_margin: float = 0.03  # m inside the footprint: the robot's own parts
    tolerance: float = 0.005  # m a stop-zone approach must undercut the nearest point by (noise)
    hard_margin: float = 0.02  # m beyond the footprint nothing may come nearer within


@dataclass(frozen=True)
class Verdict:
    cmd: tuple[float, float]  # the command to send
    action: str  # PASS | SLOW | STOP
    reason: str = ""  # '' for PASS, e.g. "stop: obstacle 0.04 m ahead"


def scan_points(scan: Scan) -> np.ndarray:
    """(K, 2) the scan's finite returns in the base frame (x forward, y left), m."""
    r = np.asarray(scan.ranges, np.float64)
    ok = np.isfinite(r)
    a = scan.angle_min + scan.angle_increment * np.flatnonzero(ok)
    return np.stack([scan.origin[0] + r[ok] * np.cos(a), scan.origin[1] + r[ok] * np.sin(a)],
                    axis=1)


def _path(v: float, w: float, t: float, n: int) -> np.ndarray:
    """(n, 2) centre positions along (v, w) for ``t`` s from the origin, heading +x."""
    s = t * np.arange(1, n + 1) / n
    if abs(w) < 1e-9:
        return np.stack([v * s, np.zeros(n)], axis=1)
    return np.stack([v / w * np.sin(w * s), v / w * (1.0 - np.cos(w * s))], axis=1)


def _where(p: np.ndarray) -> str:
    bearing = math.degrees(math.atan2(p[1], p[0]))
    if abs(bearing) <= 45:
        return "ahead"
    if abs(bearing) >= 135:
        return "behind"
    return "left" if bearing > 0 else "right"


class CollisionMonitor:
    """``check(cmd, scan, age)`` → the command to send and why."""

    def __init__(self, cfg: MonitorConfig | None = None) -> None:
        self.cfg = cfg or MonitorConfig()

    def _approach(self, pts: np.ndarray, now: np.ndarray, cmd: tuple[float, float],
                  t: float) -> np.ndarray:
        """(K,) the least clearance each point would have along ``cmd`` for ``t`` s, where that
        is less than it has now (+inf for points the motion does not approach)."""
        if len(pts) == 0 or cmd == (0.0, 0.0):
            return np.full(len(pts), np.inf)
        path = _path(cmd[0], cmd[1], t, self.cfg.substeps)
        d = np.linalg.norm(pts[:, None, :] - path[None, :, :], axis=2).min(axis=1)
        least = d - self.cfg.radius
        return np.where(least < now - 1e-4, least, np.inf)

    def _into_stop(self, least: np.ndarray, nearest: float) -> np.ndarray:
        """(K,) which approaches count in the stop zone: into the hard margin, or into the zone
        and nearer than the nearest point is now."""
        c = self.cfg
        return (least < c.hard_margin) | ((least < c.stop_margin) & (least < nearest - c.tolerance))

    def check(self, cmd: tuple[float, float], scan: Scan | None, age: float = 0.0,
              ir: Proximity | None = None, ir_age: float = float("inf")) -> Verdict:
        """The verdict on ``cmd`` (v m/s, w rad/s) given the latest ``scan`` taken ``age`` s ago
        (None: no scan yet) and the latest IR readings ``ir``, ``ir_age`` s old (None: none)."""
        c = self.cfg
        v, w = float(cmd[0]), float(cmd[1])
        if v == 0.0 and w == 0.0:
            return Verdict((0.0, 0.0), PASS)
        if scan is None or not age <= c.max_age_s:  # NaN age is stale too
            why = "no scan" if scan is None else f"scan {age:.2f} s old"
            return Verdict((0.0, w), STOP, f"stop: {why} (max {c.max_age_s} s)")
        pts = scan_points(scan)
        by_ir = np.zeros(len(pts), bool)
        if ir is not None and ir_age <= c.max_age_s:
            more = proximity.points(np.asarray(ir.values))
            pts = np.concatenate([pts, more])
            by_ir = np.concatenate([by_ir, np.ones(len(more), bool)])
        weight = np.where(by_ir, float(c.min_points), 1.0)
        now = np.linalg.norm(pts, axis=1) - c.radius
        keep = now >= -c.self_margin
        pts, now, weight, by_ir = pts[keep], now[keep], weight[keep], by_ir[keep]
        t = c.horizon_s + max(0.0, age)
        nearest = float(now.min()) if len(now) else np.inf
        least = self._approach(pts, now, (v, w), t)
        into_stop = self._into_stop(least, nearest)
        if weight[into_stop].sum() >= c.min_points:
            i = int(np.argmin(np.where(into_stop, now, np.inf)))
            turning = self._into_stop(self._approach(pts, now, (0.0, w), t), nearest)
            turn = w if weight[turning].sum() < c.min_points else 0.0
            seen = " (IR)" if by_ir[i] else ""
            return Verdict((0.0, turn), STOP,
                           f"stop: obstacle {now[i]:.2f} m {_where(pts[i])}{seen}")
        into_slow = least < c.slow_margin
        if weight[into_slow].sum() >= c.min_points:
            i = int(np.argmin(np.where(into_slow, now, np.inf)))
            seen = " (IR)" if by_ir[i] else ""
            return Verdict((v * c.slow_ratio, w * c.slow_ratio), SLOW,
                           f"slow: obstacle {now[i]:.2f} m {_where(pts[i])}{seen}")
        return Verdict((v, w), PASS)

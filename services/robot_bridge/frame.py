"""What a backend hands the bridge once per model step."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aifnav.protocol import Proximity, Scan


@dataclass
class Frame:
    image: np.ndarray  # (240, 320, 3) uint8 RGB
    odom: tuple[float, float, float]  # (x, y, yaw) odometry estimate
    collision: bool  # a contact began since the previous frame
    pose: tuple[float, float, float] | None = None  # ground truth, sim only
    stamp: float = 0.0
    scan: Scan | None = None  # the latest LiDAR scan (sim: taken at the frame's pose)
    proximity: Proximity | None = None  # the latest IR obstacle readings (sim: at the pose)

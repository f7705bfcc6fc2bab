"""One-off camera views (goal images): a fresh room of the asked variant, one frame, closed."""

from __future__ import annotations

import numpy as np

from aifnav.presets import CAMERA_HW
from aifnav.sim.patterns import pattern
from aifnav.sim.robot import Pose


def render_pose(pose: Pose, variant: str = "main",
                hw: tuple[int, int] = CAMERA_HW) -> np.ndarray:
    """(H, W, 3) uint8 RGB seen from ``pose`` (room frame) in room ``variant``."""
    from aifnav.sim.room import Room

    with Room(variant, camera_hw=hw) as room:
        room.reset(pose)  # validates the pose (ValueError names it)
        return room.render()


def render_pattern(pattern_id: int, variant: str = "main",
                   hw: tuple[int, int] = CAMERA_HW) -> np.ndarray:
    """(H, W, 3) uint8 RGB of pattern 1..9 (paper Fig. 5c) in room ``variant``."""
    return render_pose(pattern(pattern_id).pose, variant, hw)

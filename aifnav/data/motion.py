"""The motion the robot achieved between two frames, from odometry (not the command).

``Observation.action`` and the dataset's ``actions`` are the *commanded* velocities, also while
the robot is blocked and does not move; a world model trained on them must learn that the same
command sometimes moves the view and sometimes not. The achieved (v, w) of step t is read from
odometry t → t+1 in the robot frame of t: v = forward displacement / dt, w = wrap(Δyaw) / dt.
Odometry is what a real robot also has (wheel encoders), so this needs no ground truth.
"""

from __future__ import annotations

import numpy as np


def achieved_actions(odom: np.ndarray, episodes: np.ndarray, commands: np.ndarray,
                     dt: float) -> np.ndarray:
    """(N, 2) float32 achieved (v, w) for odometry (N, 3) (x, y, yaw) and episodes [[s, e), …].

    The last step of an episode has no next frame: it keeps its command.
    """
    odom = np.asarray(odom, np.float64)
    out = np.asarray(commands, np.float32).copy()
    for s, e in np.asarray(episodes).reshape(-1, 2):
        if e - s < 2:
            continue
        a, b = odom[s:e - 1], odom[s + 1:e]
        dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        forward = dx * np.cos(a[:, 2]) + dy * np.sin(a[:, 2])
        dyaw = np.angle(np.exp(1j * (b[:, 2] - a[:, 2])))
        out[s:e - 1, 0] = forward / dt
        out[s:e - 1, 1] = dyaw / dt
    return out

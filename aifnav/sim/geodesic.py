"""Shortest-path distances on the room's free floor (ground truth, sim only).

Used by the roaming tele-operator (progress towards its target cell) and by the evaluations that
score candidates by where they really lead (``aifnav eval rank``): the path length around the
furniture, not the straight line through it.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from aifnav.sim.robot import Pose, wrap


def distance_field(free: np.ndarray, goal: tuple[int, int], res: float,
                   blocked_cost: float = 20.0) -> np.ndarray:
    """Shortest-path length (m) from every grid cell to ``goal`` (8-connected Dijkstra). Blocked
    cells are allowed at ``blocked_cost`` times the price so the field is finite everywhere
    (the robot can stand in a cell the clearance-inflated grid calls blocked)."""
    ny, nx = free.shape
    dist = np.full((ny, nx), np.inf)
    dist[goal] = 0.0
    heap = [(0.0, goal)]
    steps = [(dj, di, math.hypot(dj, di)) for dj in (-1, 0, 1) for di in (-1, 0, 1) if dj or di]
    while heap:
        d, (j, i) = heapq.heappop(heap)
        if d > dist[j, i]:
            continue
        for dj, di, length in steps:
            jj, ii = j + dj, i + di
            if 0 <= jj < ny and 0 <= ii < nx:
                nd = d + length * res * (1.0 if free[jj, ii] else blocked_cost)
                if nd < dist[jj, ii]:
                    dist[jj, ii] = nd
                    heapq.heappush(heap, (nd, (jj, ii)))
    return dist


def cell(pose, res: float, shape: tuple[int, int]) -> tuple[int, int]:
    """The (j, i) grid cell holding ``pose``'s position, clamped to the grid."""
    ny, nx = shape
    return (min(max(int(pose[1] / res), 0), ny - 1), min(max(int(pose[0] / res), 0), nx - 1))


class GoalDistance:
    """Distance of a pose to a goal pose: path length on the free floor, heading folded in like
    the feature encoder's odometric distance, sqrt(path² + (r · wrap(Δyaw))²) [m]."""

    def __init__(self, free: np.ndarray, res: float, goal: Pose,
                 heading_m_per_rad: float = 0.5) -> None:
        self.res, self.goal, self.r = res, goal, heading_m_per_rad
        fj, fi = np.nonzero(free)
        if fj.size == 0:
            raise ValueError("free grid has no free cell")
        # the goal cell itself may be inside the clearance margin: start from the nearest free one
        d2 = ((fi + 0.5) * res - goal[0]) ** 2 + ((fj + 0.5) * res - goal[1]) ** 2
        k = int(np.argmin(d2))
        self.field = distance_field(free, (int(fj[k]), int(fi[k])), res)

    def __call__(self, pose: Pose) -> float:
        path = float(self.field[cell(pose, self.res, self.field.shape)])
        return math.hypot(path, self.r * wrap(pose[2] - self.goal[2]))

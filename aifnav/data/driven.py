"""Driven distances: how far the robot had to drive between two frames of one recording.

The paper's f regresses the odometric distance between two frames: a straight line, through the
table and its chairs. Near a goal beside the table that line points the robot into the furniture
(``results/nav/stuck``: the goal's pull loses 0.4–1.0 m along the free floor). What a goal
preference needs is the way around. A robot knows it for the places it has driven: its own
odometry within one recording is a path, and where the path comes back within ``link_m`` of
itself the two poses are joined (the robot's footprint fits between them, so no obstacle does).
The shortest way over that graph is an upper bound on the free-floor distance that never goes
through an obstacle; with a recording that roams the whole room it is close to the truth.

Only odometry (never ``pose_gt``): a real robot gathers these distances by itself. Odometry
drifts, so the graph is built per episode, as f's pairs are drawn per episode.
"""

from __future__ import annotations

import numpy as np

# a link shorter than the robot's diameter (2 × 0.17 m) cannot pass an obstacle: the robot stood
# at both ends, so anything between them would be narrower than the gap its body leaves
LINK_M = 0.25


def driven_positions(odom: np.ndarray, link_m: float = LINK_M) -> np.ndarray:
    """All-pairs shortest path length (m) over the positions of one episode's odometry
    (L, 3) x, y, yaw: consecutive frames joined, and any two within ``link_m``. (L, L) float32;
    inf between frames the graph does not connect."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    xy = np.asarray(odom, np.float64)[:, :2]
    n = len(xy)
    if n < 2:
        return np.zeros((n, n), np.float32)
    pairs = cKDTree(xy).query_pairs(link_m, output_type="ndarray")
    chain = np.stack([np.arange(n - 1), np.arange(1, n)], 1)
    ij = np.concatenate([chain, pairs.reshape(-1, 2)])
    # a zero-length edge would vanish from the sparse matrix: a robot at rest still links
    w = np.maximum(np.hypot(*(xy[ij[:, 0]] - xy[ij[:, 1]]).T), 1e-6)
    graph = coo_matrix((w, (ij[:, 0], ij[:, 1])), shape=(n, n)).tocsr()
    return dijkstra(graph, directed=False).astype(np.float32)


def driven_distance(geo: np.ndarray, yaw_a: np.ndarray, yaw_b: np.ndarray,
                    heading_m_per_rad: float) -> np.ndarray:
    """The driven position distance ``geo`` with the heading change folded in as f's target
    folds it (``feature.odom_distance``): sqrt(geo² + (k · Δψ)²)."""
    dpsi = np.angle(np.exp(1j * (np.asarray(yaw_a) - np.asarray(yaw_b))))
    return np.sqrt(np.asarray(geo, np.float64) ** 2 + (heading_m_per_rad * dpsi) ** 2)

"""How much of the room (positions and headings) a set of poses covers.

Cells are ``cell`` × ``cell`` metres (0.25 m); a cell counts as free space if the footprint fits
with ``clearance`` (5 cm) to spare with its centre somewhere in it, on a 5 cm grid, and that spot
is connected to the open floor (pockets behind chairs the robot cannot reach do not count).
Headings fall into ``headings`` bins (8 → 45° each). The two numbers reported: fraction of
free cells visited, and fraction of (free cell, heading bin) pairs visited.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from aifnav.sim.layout import ROOM_L, ROOM_W
from aifnav.sim.robot import Pose

if TYPE_CHECKING:
    from aifnav.sim.room import Room

FINE = 0.05  # m, grid on which free space is probed


class Coverage:
    """Visit counts per (cell, heading bin) over the free space of a room."""

    def __init__(self, room: Room, cell: float = 0.25, headings: int = 8,
                 clearance: float = 0.05) -> None:
        if cell <= 0 or headings <= 0:
            raise ValueError(f"cell and headings must be positive, got {cell}, {headings}")
        self.cell, self.headings = cell, headings
        self.nx, self.ny = math.ceil(ROOM_W / cell), math.ceil(ROOM_L / cell)
        fine = largest_component(room.free_grid(FINE, clearance))
        free = np.zeros((self.ny, self.nx), bool)
        jj, ii = np.nonzero(fine)
        cx = np.minimum(((ii + 0.5) * FINE / cell).astype(int), self.nx - 1)
        cy = np.minimum(((jj + 0.5) * FINE / cell).astype(int), self.ny - 1)
        free[cy, cx] = True
        self.free = free  # (ny, nx)
        self.counts = np.zeros((self.ny, self.nx, headings), np.int64)

    def index(self, pose: Pose) -> tuple[int, int, int]:
        """(row j, column i, heading bin h) of ``pose``; bin 0 is centred on yaw 0."""
        x, y, yaw = pose
        i = min(max(int(x / self.cell), 0), self.nx - 1)
        j = min(max(int(y / self.cell), 0), self.ny - 1)
        h = int(math.floor((yaw / (2 * math.pi)) * self.headings + 0.5)) % self.headings
        return j, i, h

    def add(self, pose: Pose) -> None:
        self.counts[self.index(pose)] += 1

    def add_many(self, poses: np.ndarray) -> None:
        """``poses`` (N, 3)."""
        for p in np.asarray(poses, np.float64).reshape(-1, 3):
            self.add((p[0], p[1], p[2]))

    @property
    def cell_fraction(self) -> float:
        visited = self.counts.sum(axis=2) > 0
        return float((visited & self.free).sum() / max(self.free.sum(), 1))

    @property
    def pair_fraction(self) -> float:
        visited = self.counts > 0
        pairs = self.free.sum() * self.headings
        return float((visited & self.free[..., None]).sum() / max(pairs, 1))

    def summary(self) -> dict:
        return {"cell_m": self.cell, "heading_bins": self.headings,
                "free_cells": int(self.free.sum()), "cells_visited": round(self.cell_fraction, 4),
                "cell_heading_pairs_visited": round(self.pair_fraction, 4)}


def largest_component(free: np.ndarray) -> np.ndarray:
    """The largest 4-connected component of ``free`` (ny, nx) bool."""
    label = np.zeros(free.shape, np.int32)
    best, best_size, n = 0, 0, 0
    ny, nx = free.shape
    for j0, i0 in zip(*np.nonzero(free), strict=True):
        if label[j0, i0]:
            continue
        n += 1
        label[j0, i0] = n
        stack, size = [(j0, i0)], 0
        while stack:
            j, i = stack.pop()
            size += 1
            for jj, ii in ((j + 1, i), (j - 1, i), (j, i + 1), (j, i - 1)):
                if 0 <= jj < ny and 0 <= ii < nx and free[jj, ii] and not label[jj, ii]:
                    label[jj, ii] = n
                    stack.append((jj, ii))
        if size > best_size:
            best, best_size = n, size
    return label == best

"""The ``sim`` backend: the MuJoCo room standing in for the TurtleBot 4 (DESIGN §4–5)."""

from __future__ import annotations

import time

from aifnav import presets
from services.robot_bridge.frame import Frame


class SimBackend:
    """A MuJoCo room; ``step`` advances it by one model step under one command."""

    name = "sim"

    def __init__(self, variant: str = "main", seed: int = 0,
                 camera_hw: tuple[int, int] = presets.CAMERA_HW,
                 start: tuple[float, float, float] | None = None) -> None:
        from aifnav.sim.patterns import PATTERNS
        from aifnav.sim.room import Room

        self._room_cls = Room
        self.seed = seed
        self.camera_hw = camera_hw
        self.variant = variant
        self.room = Room(variant=variant, camera_hw=camera_hw, seed=seed)
        p = PATTERNS[1] if start is None else None
        self.room.reset(start if start is not None else (p.x, p.y, p.yaw))

    def reset(self, pose: tuple[float, float, float], variant: str | None = None) -> Frame:
        """Teleport (rebuilding the room if the obstacle variant changes); raises ValueError."""
        if variant is not None and variant != self.variant:
            room = self._room_cls(variant=variant, camera_hw=self.camera_hw, seed=self.seed)
            room.reset(pose)  # validate before swapping, so a bad pose keeps the old room
            self.room.close()
            self.room, self.variant = room, variant
        else:
            self.room.reset(pose)
        return self.frame(collision=False)

    def step(self, v: float, w: float, dt: float) -> Frame:
        onsets = self.room.step(v, w, dt)
        return self.frame(collision=onsets > 0)

    def frame(self, collision: bool) -> Frame:
        return Frame(self.room.render(), tuple(self.room.odom), collision,
                     tuple(self.room.pose), time.time())

    @property
    def collisions(self) -> int:
        return int(self.room.collisions)

    def close(self) -> None:
        self.room.close()

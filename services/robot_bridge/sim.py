"""The ``sim`` backend: the MuJoCo room standing in for the TurtleBot 4 (DESIGN §4–5).

An EGL context belongs to the thread that made it current, and the bridge calls in from Zenoh
callback threads and its own loops; so one worker thread owns the room (and its renderer) and
every call runs there.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from aifnav import presets
from aifnav.protocol import Proximity, Scan
from aifnav.sim.patterns import PATTERNS
from aifnav.sim.room import DEFAULT_CONTACT, Room
from services.robot_bridge.frame import Frame


class SimBackend:
    """A MuJoCo room; ``step`` advances it by one model step under one command.

    A ``backend.SteppedBackend``: the bridge drives its clock."""

    name = "sim"

    def __init__(self, variant: str = "main", seed: int = 0,
                 camera_hw: tuple[int, int] = presets.CAMERA_HW,
                 start: tuple[float, float, float] | None = None, render: bool = True,
                 contact: str = DEFAULT_CONTACT, lidar: bool = True, ir: bool = True) -> None:
        """``lidar``: every frame carries the RPLIDAR A1M8's scan at its pose
        (:mod:`aifnav.sim.lidar`, ~1 ms a scan); ``ir``: and the Create 3's IR obstacle
        readings (:mod:`aifnav.sim.ir`, ~0.4 ms). ``render`` False: every frame repeats the view
        rendered at the last reset (physics and odometry still run): for benchmarks that
        measure the services, not what they see (``benchmarks/fleet.py``; a frame costs 4–5 ms
        to render here). ``contact``: the room's contact model
        (``aifnav.sim.room.CONTACT_MODELS``; the Create 3's reflexes by default)."""
        self.render = render
        self.lidar = lidar
        self.ir = ir
        self.contact = contact
        self._still = None  # the view at the last reset (render False)
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mujoco")
        self.seed = seed
        self.camera_hw = camera_hw
        self.variant = variant
        self.room = self._call(self._make_room, variant)
        if start is None:
            p = PATTERNS[1]
            start = (p.x, p.y, p.yaw)
        self._call(self.room.reset, start)

    def _call(self, fn, *args):
        return self._worker.submit(fn, *args).result()

    def _make_room(self, variant: str) -> Room:
        return Room(variant=variant, camera_hw=self.camera_hw, seed=self.seed,
                    contact=self.contact)

    def _reset(self, pose, variant, seed=None):
        if variant is not None and variant != self.variant:
            room = self._make_room(variant)
            try:
                room.reset(pose)  # validate before swapping, so a bad pose keeps the old room
            except ValueError:
                room.close()
                raise
            self.room.close()
            self.room, self.variant = room, variant
        if seed is not None:  # the odometry's bias and noise of this episode, from its trial
            self.room.rng = self.room.odometry.rng = np.random.default_rng(seed)
            self.room.seed_lidar(seed)
        self.room.reset(pose)
        self._still = None
        return self._frame(False)

    def _frame(self, collision: bool) -> Frame:
        image = self._still
        if self.render or image is None:
            image = self._still = self.room.render()
        stamp = time.time()
        return Frame(image, tuple(self.room.odom), collision, tuple(self.room.pose), stamp,
                     self._scan(stamp) if self.lidar else None,
                     Proximity(values=self.room.ir(), stamp=stamp) if self.ir else None)

    def _scan(self, stamp: float) -> Scan:
        s = self.room.scan(stamp=stamp)
        return Scan(angle_min=s.angle_min, angle_increment=s.angle_increment,
                    range_min=s.range_min, range_max=s.range_max, ranges=s.ranges,
                    origin=s.origin, stamp=stamp)

    def _step(self, v, w, dt) -> Frame:
        return self._frame(self.room.step(v, w, dt) > 0)

    def reset(self, pose: tuple[float, float, float], variant: str | None = None,
              seed: int | None = None) -> Frame:
        """Teleport (rebuilding the room if the obstacle variant changes; ``seed``: the
        odometry noise of the episode); raises ValueError."""
        return self._call(self._reset, pose, variant, seed)

    def kidnap(self, pose: tuple[float, float, float]) -> Frame:
        """Lift the robot and put it down at ``pose`` (``Room.kidnap``: odometry and counts go
        on, the backup limit holds at once); raises ValueError for a bad pose."""
        return self._call(self._kidnap, pose)

    def _kidnap(self, pose) -> Frame:
        self.room.kidnap(pose)
        self._still = None
        return self._frame(False)

    def step(self, v: float, w: float, dt: float) -> Frame:
        return self._call(self._step, v, w, dt)

    def frame(self) -> Frame:
        """The view now; no contact began since the last frame (``step`` reports those)."""
        return self._call(self._frame, False)

    @property
    def collisions(self) -> int:
        return int(self.room.collisions)

    @property
    def pressed(self) -> int:
        """Steps since the last reset spent in contact or under the bump reflex
        (``Room.pressed``)."""
        return int(self.room.pressed)

    def close(self) -> None:
        if self.room is not None:
            self._call(self.room.close)
            self.room = None
        self._worker.shutdown()

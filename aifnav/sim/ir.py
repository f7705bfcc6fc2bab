"""The Create 3's seven IR obstacle sensors in the twin, by MuJoCo ray casting (issue 22).

Where they sit and what a reading is: :mod:`aifnav.proximity` (the Create 3's ``/tf_static`` and
iRobot's own Gazebo model, ``A exp(−B d)`` of the nearest surface in a sensor's rays). Each
sensor casts ``RAYS`` rays across ±``HALF_CONE`` about its heading, level, at 5.2 cm; iRobot
publishes no beam width, so the cone is an assumption: wide enough that a chair's 4.4 cm spoke
between two sensors' headings is in one of them from 5 cm on. The noise is Gaussian on the value
(σ = ``NOISE_FRAC`` of it, from the reading's own stream, so the LiDAR's and the odometry's
draws never shift); a value is an integer, as ``IrIntensity.value`` is. The rays see what the
LiDAR's see (furniture and decor, not the ceiling nor the robot itself).
"""

from __future__ import annotations

import math

import numpy as np

from aifnav import proximity
from aifnav.sim.lidar import GEOM_GROUPS

RAYS = 5
HALF_CONE = math.radians(10.0)
NOISE_FRAC = 0.05


class IrSensors:
    """Casts the seven sensors' rays in a room's ``MjModel`` from a robot pose (room frame)."""

    def __init__(self, model, data, robot_body: str = "robot",
                 rng: np.random.Generator | None = None) -> None:
        import mujoco

        self._mj = mujoco
        self.model, self.data = model, data
        self.body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, robot_body)
        if self.body < 0:
            raise ValueError(f"model has no body named {robot_body!r}")
        self.rng = rng if rng is not None else np.random.default_rng(0)
        geo = proximity.GEOMETRY
        spread = np.linspace(-HALF_CONE, HALF_CONE, RAYS)
        self._origin = np.repeat(geo[:, :2], RAYS, axis=0)  # (7·RAYS, 2) base frame
        self._heading = (geo[:, 2:3] + spread[None]).reshape(-1)  # (7·RAYS,)
        self._n = len(self._heading)
        self._groups = np.asarray(GEOM_GROUPS, np.uint8)
        self._geomid = np.zeros(self._n, np.int32)
        self._dist = np.zeros(self._n, np.float64)
        mujoco.mj_kinematics(model, data)  # the furniture is static: placed for good

    def cast(self, pose: tuple[float, float, float]) -> np.ndarray:
        """(7,) true distance from each sensor to the nearest surface in its rays, capped at
        :data:`aifnav.proximity.RANGE`."""
        x, y, yaw = (float(v) for v in pose)
        c, s = math.cos(yaw), math.sin(yaw)
        ox, oy = self._origin[:, 0], self._origin[:, 1]
        pnt = np.stack([x + c * ox - s * oy, y + s * ox + c * oy,
                        np.full(self._n, proximity.HEIGHT)], axis=1)
        world = yaw + self._heading
        vec = np.stack([np.cos(world), np.sin(world), np.zeros(self._n)], axis=1)
        # mj_multiRay casts from one point; the sensors sit apart, so one call each
        for i in range(len(proximity.SENSORS)):
            sl = slice(i * RAYS, (i + 1) * RAYS)
            self._mj.mj_multiRay(self.model, self.data, pnt[sl][0], vec[sl].reshape(-1),
                                 self._groups, 1, self.body, self._geomid[sl], self._dist[sl],
                                 None, RAYS, proximity.RANGE)
        d = np.where(self._dist < 0, np.inf, self._dist).reshape(-1, RAYS).min(axis=1)
        return np.minimum(d, proximity.RANGE)

    def read(self, pose: tuple[float, float, float]) -> tuple[int, ...]:
        """The seven readings at ``pose``, as ``IrIntensityVector`` carries them."""
        v = proximity.value(self.cast(pose))
        v = v * (1.0 + NOISE_FRAC * self.rng.standard_normal(len(v)))
        return tuple(int(round(x)) for x in np.clip(v, 0.0, proximity.MAX_VALUE))

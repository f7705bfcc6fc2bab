"""The simulated room the robot bridge and the data collector drive (DESIGN §5).

``Room.step`` applies a velocity command for ``dt`` in substeps of at most ``substep`` seconds
(6 mm / 0.02 rad at the velocity limits). Before each substep is accepted its pose is checked
with a MuJoCo contact query, so the robot never passes through or ends inside an obstacle. What a
substep that would penetrate does depends on ``contact``:

- ``"create3"`` (default): like the Create 3 base of a TurtleBot 4, the bumper stops the push but
  not the wheels: the translation of that substep is dropped and its rotation kept where the
  footprint stays free (the footprint is round, so turning in place is free whenever standing
  is), and a later substep that moves away (reversing, or forward after turning off the wall) is
  taken. Odometry sees exactly that motion.
- ``"freeze"``: the whole step stops at the last free substep, rotation included (the sim of the
  first results; a robot touching anything could not turn).

Collisions are counted as contact onsets: a blocked substep counts 1 unless the robot is still
in the contact it made earlier. A contact lasts until the robot has moved out of the touching
band (clearance ≥ the contact margin, 2 cm). Staying pressed against a wall, or turning in place
there and pushing again, is one collision, not one per step.

Odometry (``Room.odom``) is :class:`aifnav.sim.robot.WheelOdometry` over the motion actually
achieved, in the odometry frame: (0, 0, 0) at reset. ``Room.pose`` is ground truth, for
evaluation and coverage only.

Importing this module imports :mod:`aifnav.sim` first, which selects EGL for MuJoCo.
"""

from __future__ import annotations

import math

import numpy as np

from aifnav.presets import CAMERA_HW, DT, MAX_ANGULAR, MAX_LINEAR, MIN_LINEAR
from aifnav.sim.layout import ROOM_L, ROOM_W, items_for
from aifnav.sim.robot import ContactQuery, Pose, WheelOdometry, unicycle_substeps, wrap
from aifnav.sim.scene import ROBOT_RADIUS, build_model

CONTACT_MODELS = ("create3", "freeze")


class Room:
    """MuJoCo twin of the paper's room with a TurtleBot 4 in it."""

    def __init__(self, variant: str = "main", camera_hw: tuple[int, int] = CAMERA_HW,
                 seed: int = 0, odom_noise: float = 0.02, substep: float = 0.02,
                 contact: str = "create3") -> None:
        import mujoco

        if substep <= 0:
            raise ValueError(f"substep must be positive, got {substep}")
        if contact not in CONTACT_MODELS:
            raise ValueError(f"contact must be one of {CONTACT_MODELS}, got {contact!r}")
        self.contact = contact
        self.variant = variant
        self.items = items_for(variant)
        self.model = build_model(self.items)
        self.data = mujoco.MjData(self.model)
        self.query = ContactQuery(self.model, self.data)
        self.camera_hw = tuple(int(v) for v in camera_hw)
        self.substep = substep
        self.rng = np.random.default_rng(seed)
        self.odometry = WheelOdometry(self.rng, odom_noise)
        self._camera = None
        self._in_contact = False
        self._free_grids: dict[tuple[float, float], np.ndarray] = {}
        self.pose: Pose | None = None
        self.collisions = 0
        self.steps = 0
        self.last_command: tuple[float, float] = (0.0, 0.0)
        self.last_blocked = False

    # --- state -------------------------------------------------------------------------------
    @property
    def odom(self) -> Pose:
        return self.odometry.pose

    def reset(self, pose: Pose, in_contact: bool = False) -> None:
        """Place the robot at ``pose`` (room frame); odometry restarts at (0, 0, 0).
        ``in_contact``: the robot is still in a contact it made before (pushing on counts no new
        collision until it has left the touching band), as when a logged pose is re-driven."""
        x, y, yaw = _pose3(pose, "pose")
        r = ROBOT_RADIUS
        if not (r <= x <= ROOM_W - r and r <= y <= ROOM_L - r):
            raise ValueError(f"pose ({x:.3f}, {y:.3f}, {yaw:.3f}) is outside the room "
                             f"(x in [{r}, {ROOM_W - r}], y in [{r}, {ROOM_L - r}])")
        hits = self.query.colliders((x, y, yaw))
        if hits:
            raise ValueError(f"pose ({x:.3f}, {y:.3f}, {yaw:.3f}) is in collision with "
                             f"{sorted(set(h.split('/')[0] for h in hits))}")
        self.pose = (x, y, wrap(yaw))
        self.odometry.reset()
        self._in_contact = bool(in_contact)
        self.collisions = 0
        self.steps = 0
        self.last_command = (0.0, 0.0)
        self.last_blocked = False

    def step(self, v: float, w: float, dt: float = DT) -> int:
        """Drive (v, w) for ``dt`` s; returns the collision onsets in this step (0 or 1)."""
        if self.pose is None:
            raise RuntimeError("Room.step called before Room.reset")
        v, w, dt = float(v), float(w), float(dt)
        for name, val in (("v", v), ("w", w), ("dt", dt)):
            if not math.isfinite(val):
                raise ValueError(f"{name} must be finite, got {val}")
        if dt <= 0:
            raise ValueError(f"dt must be positive, got {dt}")
        v = min(max(v, MIN_LINEAR), MAX_LINEAR)
        w = min(max(w, -MAX_ANGULAR), MAX_ANGULAR)
        n = max(1, math.ceil(dt / self.substep - 1e-9))
        h = dt / n
        pose, moved, turned, onsets = self.pose, 0, 0, 0
        for _ in range(n):
            p = unicycle_substeps(pose, v, w, h, 1)[0]
            d = self.query.min_dist(p)
            if d < 0.0:
                if not self._in_contact:
                    onsets = 1
                self._in_contact = True
                if self.contact == "freeze":
                    break
                # the bumper stops the push; the wheels still turn the robot in place
                q = (pose[0], pose[1], pose[2] + w * h)
                if w != 0.0 and self.query.min_dist(q) >= 0.0:
                    pose, turned = q, turned + 1
                continue
            pose, moved, turned = p, moved + 1, turned + 1
            if d >= self.query.margin:
                self._in_contact = False
        self.pose = (pose[0], pose[1], wrap(pose[2]))
        if turned:
            # translation over ``moved`` of the ``turned`` substeps the robot rotated in
            self.odometry.update(v * moved / turned, w, h * turned, turned)
        self.last_command = (v, w)
        self.last_blocked = moved < n
        self.collisions += onsets
        self.steps += 1
        return onsets

    # --- sensing -----------------------------------------------------------------------------
    def render(self, pose: Pose | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB camera view at the current pose (or at ``pose``, state untouched)."""
        import mujoco

        pose = self.pose if pose is None else _pose3(pose, "pose")
        if pose is None:
            raise RuntimeError("Room.render called before Room.reset")
        if self._camera is None:
            from aifnav.sim.camera import Camera

            self._camera = Camera(self.model, self.camera_hw)
        self.data.qpos[:3] = pose
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        return self._camera.render(self.data)

    # --- geometry ----------------------------------------------------------------------------
    def is_free(self, pose: Pose, clearance: float = 0.0) -> bool:
        """Whether the footprint at ``pose`` keeps ``clearance`` metres from everything."""
        x, y, yaw = pose
        if clearance <= self.query.margin:
            return self.query.min_dist((x, y, yaw)) >= clearance
        return self.query.distance((x, y, yaw), clearance + 1e-3) >= clearance

    def clearance(self, pose: Pose, max_dist: float = 0.5) -> float:
        """Distance from the footprint at ``pose`` to the nearest obstacle, capped at max_dist."""
        return self.query.distance(pose, max_dist)

    def free_grid(self, res: float = 0.05, clearance: float = 0.0) -> np.ndarray:
        """(ny, nx) bool: is the footprint free with its centre at cell (j, i)'s centre
        ((i + 0.5) res, (j + 0.5) res). Cached per (res, clearance)."""
        key = (round(res, 6), round(clearance, 6))
        if key not in self._free_grids:
            nx, ny = math.ceil(ROOM_W / res), math.ceil(ROOM_L / res)
            grid = np.zeros((ny, nx), bool)
            for j in range(ny):
                for i in range(nx):
                    grid[j, i] = self.is_free(((i + 0.5) * res, (j + 0.5) * res, 0.0), clearance)
            self._free_grids[key] = grid
        return self._free_grids[key]

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None

    def __enter__(self) -> Room:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _pose3(pose, field: str) -> Pose:
    try:
        x, y, yaw = (float(v) for v in pose)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{field} must be (x, y, yaw), got {pose!r}") from e
    if not all(map(math.isfinite, (x, y, yaw))):
        raise ValueError(f"{field} must be finite, got {pose!r}")
    return x, y, yaw

"""The simulated room the robot bridge and the data collector drive (DESIGN §5).

``Room.step`` applies a velocity command for ``dt`` in substeps of at most ``substep`` seconds
(6 mm / 0.02 rad at the velocity limits). Before each substep is accepted its pose is checked
with a MuJoCo contact query, so the robot never passes through or ends inside an obstacle. What a
substep that would penetrate does depends on ``contact`` (:data:`CONTACT_MODELS`):

- ``"reflex"`` (default): the Create 3 base of a TurtleBot 4 as iRobot documents it
  (https://iroboteducation.github.io/create3_docs/api/reflexes, .../api/safety):

  * the bumper stops the push (the translation of that substep is dropped, its rotation kept
    where the footprint stays free), and a BUMP hazard is reported for the step;
  * on a contact onset the **bump reflex** takes over ("will move the robot away from it ...
    until the robot has cleared the bump"; reflexes "temporarily override any user-provided
    command"): the user's (v, w) is ignored and the base drives straight along its heading at
    :data:`REFLEX_SPEED`, backward when the contact point is in front of the wheel axis, forward
    when behind (``ContactQuery.contact_offset``), until the footprint has left the touching band
    (clearance ≥ the contact margin, the same test that ends a contact) or
    :data:`REFLEX_MAX_S` has passed (the real base then hands over to its other reflexes; here
    the user's command resumes);
  * the **backup limit** (``safety_override`` none, the default: cliff sensors only at the front):
    a backward budget that forward travel refills up to :data:`BACKUP_CAP` and backward travel
    spends, 0 after a reset (a kidnap "immediately" triggers it). Backward motion beyond the
    budget, the user's or the reflex's ("all safety features" hold during built-in behaviours),
    is refused: its translation dropped, its rotation kept, and a BACKUP_LIMIT hazard reported.

- ``"create3"``: the bumper stops the push but not the wheels, and nothing else: the translation
  of that substep is dropped and its rotation kept where the footprint stays free (the footprint
  is round, so turning in place is free whenever standing is), and a later substep that moves
  away (reversing, or forward after turning off the wall) is taken. No reflex, no backup limit:
  an open-loop plan runs on undisturbed (the twin of issues ≤ 19).
- ``"freeze"``: the whole step stops at the last free substep, rotation included (the sim of the
  first results; a robot touching anything could not turn).

Collisions are counted as contact onsets: a blocked substep counts 1 unless the robot is still
in the contact it made earlier. A contact lasts until the robot has moved out of the touching
band (clearance ≥ the contact margin, 2 cm). Staying pressed against a wall, or turning in place
there and pushing again, is one collision, not one per step. Under ``"reflex"`` the reflex ends
exactly where a contact ends, so a plan that pushes on after it has backed off bumps again, and
that is a new onset each time, as a real Create 3 publishes a new BUMP hazard (and the ros2
backend counts one): at full speed into a wall, about one per model step.

Contact time is counted beside the onsets (``Room.pressed``, every model): a step is *pressed*
when the bumper was pressed in it (some substep's push was stopped by contact: ``"bump"`` in
``Room.hazards``, ``Room.last_blocked``) or the bump reflex overrode the command in any of its
substeps. It is a sensor-side count a real base can make too (BUMP hazards and reflex time), a
little wider than the audit's "under half the commanded translation achieved" (issue 20): a step
that only ends in contact counts.

Odometry (``Room.odom``) is :class:`aifnav.sim.robot.WheelOdometry` over the motion actually
achieved, in the odometry frame: (0, 0, 0) at reset. ``Room.pose`` is ground truth, for
evaluation and coverage only.

Importing this module imports :mod:`aifnav.sim` first, which selects EGL for MuJoCo.
"""

from __future__ import annotations

import math

import numpy as np

from aifnav.presets import CAMERA_HW, DT, MAX_ANGULAR, MAX_LINEAR, MIN_LINEAR
from aifnav.sim.ir import IrSensors
from aifnav.sim.layout import ROOM_L, ROOM_W, finish_for, items_for
from aifnav.sim.lidar import Lidar, LidarScan
from aifnav.sim.robot import ContactQuery, Pose, WheelOdometry, unicycle_substeps, wrap
from aifnav.sim.scene import ROBOT_RADIUS, build_model

CONTACT_MODELS = ("reflex", "create3", "freeze")
DEFAULT_CONTACT = "reflex"

# The bump reflex's speed, m/s: the sim's reversing limit (|MIN_LINEAR|, the slowest the teleop
# data backs up), a modest speed for a base backing up blind (no rear sensors); it clears the
# 2 cm touching band of a head-on contact in 0.2 s (one model step). iRobot gives no number.
REFLEX_SPEED = 0.1
# The longest the reflex overrides the user, s: 10 cm of backing at REFLEX_SPEED, enough to
# clear the band (2 cm / cos θ) for contacts up to ~78° off the heading; a shallower scrape, or a
# reflex stopped by the backup limit or by something behind, gives up then (the real base hands
# over to its panic / stuck reflexes), so the user loses at most 5 model steps to one bump.
REFLEX_MAX_S = 1.0
# The backward budget's cap, m (iRobot gives no number: "briefly move backward only if it has
# first traveled forward"). Backing up is safe only over floor the front cliff sensors have seen,
# i.e. about the path just driven; beyond a robot radius or so that path is no longer the straight
# line behind the robot (any turn bends it). 0.2 m (≈ 0.6 of the 0.34 m diameter) keeps the
# short reversals out of contact the planner makes (a few steps at -0.1 m/s) and the reflex's
# 2–10 cm, and refuses plans that back across the room.
BACKUP_CAP = 0.2

# the LiDAR noise's stream of a seed: np.random.default_rng([seed, LIDAR_STREAM])
LIDAR_STREAM = 22
IR_STREAM = 23  # ... and the IR obstacle sensors'

HAZARD_BUMP = "bump"  # /hazard_detection BUMP: the bumper pressed in the step
HAZARD_BACKUP_LIMIT = "backup_limit"  # /hazard_detection BACKUP_LIMIT: a backward motion refused


# free_grid's grids by (variant, res, clearance): a grid of the room costs 0.5 s and a room's
# geometry is a function of its variant (items_for, finish_for)
_FREE_GRIDS: dict[tuple[str, float, float], np.ndarray] = {}


class Room:
    """MuJoCo twin of the paper's room with a TurtleBot 4 in it."""

    def __init__(self, variant: str = "main", camera_hw: tuple[int, int] = CAMERA_HW,
                 seed: int = 0, odom_noise: float = 0.02, substep: float = 0.02,
                 contact: str = DEFAULT_CONTACT) -> None:
        import mujoco

        if substep <= 0:
            raise ValueError(f"substep must be positive, got {substep}")
        if contact not in CONTACT_MODELS:
            raise ValueError(f"contact must be one of {CONTACT_MODELS}, got {contact!r}")
        self.contact = contact
        self.variant = variant
        self.items = items_for(variant)
        self.model = build_model(self.items, finish=finish_for(variant))
        self.data = mujoco.MjData(self.model)
        self.query = ContactQuery(self.model, self.data)
        self.camera_hw = tuple(int(v) for v in camera_hw)
        self.substep = substep
        self.rng = np.random.default_rng(seed)
        self.odometry = WheelOdometry(self.rng, odom_noise)
        # the LiDAR's noise has its own stream, so a scan never shifts the odometry's draws (and
        # with them every lockstep trial recorded before the LiDAR)
        self.lidar_rng = np.random.default_rng([seed, LIDAR_STREAM])
        self.ir_rng = np.random.default_rng([seed, IR_STREAM])
        self._camera = None
        self._lidar = None
        self._ir = None
        self._in_contact = False
        self._free_grids: dict[tuple[float, float], np.ndarray] = {}
        self.pose: Pose | None = None
        self.collisions = 0
        self.steps = 0
        self.last_command: tuple[float, float] = (0.0, 0.0)
        self.last_blocked = False
        self.pressed = 0
        self.hazards: frozenset[str] = frozenset()
        self.reflex_active = False
        self.backup_budget = 0.0
        self._reflex_dir = 0.0
        self._reflex_s = 0.0

    # --- state -------------------------------------------------------------------------------
    @property
    def odom(self) -> Pose:
        return self.odometry.pose

    def reset(self, pose: Pose, in_contact: bool = False, backup_budget: float = 0.0) -> None:
        """Place the robot at ``pose`` (room frame); odometry restarts at (0, 0, 0); the
        collision and pressed counts, the hazards and the reflex are cleared.
        ``in_contact``: the robot is still in a contact it made before (pushing on counts no new
        collision, and starts no reflex, until it has left the touching band), as when a logged
        pose is re-driven. ``backup_budget`` (reflex): the backward budget the robot arrives
        with, metres: 0 for a kidnap (the backup limit holds at once), a re-driven pose may pass
        what the robot had."""
        if not 0.0 <= backup_budget <= BACKUP_CAP:
            raise ValueError(f"backup_budget must be in [0, {BACKUP_CAP}], got {backup_budget}")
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
        self.pressed = 0
        self.hazards = frozenset()
        self.reflex_active = False
        self.backup_budget = float(backup_budget)
        self._reflex_dir = 0.0
        self._reflex_s = 0.0

    def kidnap(self, pose: Pose) -> None:
        """A person lifts the robot and puts it down at ``pose`` mid-run: :meth:`reset` with
        ``backup_budget=0`` (the backup limit holds at once: no path behind it was seen), the
        hazards and the reflex cleared; but the run goes on: the wheel odometry is where it was
        (dead reckoning from wheels that did not turn in the air knows nothing of the carry),
        and the collision, pressed and step counts and the noise generator's draws are kept, so
        a kidnap shifts no later draw."""
        odom, bias = self.odometry.pose, self.odometry.bias
        counts = self.collisions, self.pressed, self.steps
        draws = self.odometry.rng.bit_generator.state  # reset draws a new bias from it
        self.reset(pose, backup_budget=0.0)  # validates first: a bad pose changes nothing
        self.odometry.pose, self.odometry.bias = odom, bias
        self.collisions, self.pressed, self.steps = counts
        self.odometry.rng.bit_generator.state = draws

    def step(self, v: float, w: float, dt: float = DT) -> int:
        """Drive (v, w) for ``dt`` s; returns the collision onsets in this step (0 or 1 at the
        velocity limits: a reflex's cycle of backing off and pushing again takes > 0.2 s)."""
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
        if self.contact == "reflex":
            onsets, bumped, reflexed = self._step_reflex(v, w, h, n)
        else:
            onsets, bumped = self._step_stop(v, w, h, n)
            reflexed = False
        self.last_command = (v, w)
        self.last_blocked = bumped
        self.pressed += int(bumped or reflexed)
        self.collisions += onsets
        self.steps += 1
        return onsets

    def _step_stop(self, v: float, w: float, h: float, n: int) -> tuple[int, bool]:
        """``create3`` and ``freeze``: (onsets, bumped) of ``n`` substeps of ``h`` under (v, w)."""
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
        self.hazards = frozenset({HAZARD_BUMP}) if moved < n else frozenset()
        return onsets, moved < n

    def _step_reflex(self, v: float, w: float, h: float, n: int) -> tuple[int, bool, bool]:
        """``reflex``: (onsets, bumped, reflexed) of ``n`` substeps of ``h``; each substep
        drives the reflex's command while it runs, else (v, w), through the backup limit and
        then the contact query."""
        pose, onsets, bumped, limited, reflexed = self.pose, 0, False, False, False
        segments: list[list] = []  # the motion achieved, (v, w, dt, n) runs, for odometry
        for _ in range(n):
            if self.reflex_active:
                cv, cw = REFLEX_SPEED * self._reflex_dir, 0.0
                self._reflex_s += h
                reflexed = True
            else:
                cv, cw = v, w
            # 1. the backup limit: no backward travel beyond the budget (the rest is refused)
            travel = _chord(cv, cw, h)
            if travel < 0.0 and -travel > self.backup_budget:
                limited = True
                cv *= self.backup_budget / -travel
                travel = -self.backup_budget
            # 2. the bumper: a substep that would penetrate keeps only its rotation
            p = unicycle_substeps(pose, cv, cw, h, 1)[0]
            d = self.query.min_dist(p)
            if d < 0.0:
                bumped = True
                if not self._in_contact:
                    onsets += 1
                    if not self.reflex_active:
                        # 3. the bump reflex: away from the contact along the heading
                        ahead = self.query.contact_offset(p) >= 0.0
                        self.reflex_active, self._reflex_s = True, 0.0
                        self._reflex_dir = -1.0 if ahead else 1.0
                self._in_contact = True
                q = (pose[0], pose[1], pose[2] + cw * h)
                if cw != 0.0 and self.query.min_dist(q) >= 0.0:
                    pose = q
                    _append(segments, 0.0, cw, h)
            else:
                pose = p
                _append(segments, cv, cw, h)
                if travel > 0.0:
                    self.backup_budget = min(BACKUP_CAP, self.backup_budget + travel)
                else:
                    self.backup_budget = max(0.0, self.backup_budget + travel)
                if d >= self.query.margin:
                    self._in_contact = False
                    self.reflex_active = False  # the bump has cleared
            if self.reflex_active and self._reflex_s >= REFLEX_MAX_S - 1e-9:
                self.reflex_active = False  # gives up; the user's command resumes
        self.pose = (pose[0], pose[1], wrap(pose[2]))
        if segments:
            self.odometry.drive([tuple(s) for s in segments])
        self.hazards = frozenset({HAZARD_BUMP} if bumped else set()) | (
            {HAZARD_BACKUP_LIMIT} if limited else set())
        return onsets, bumped, reflexed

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

    def seed_lidar(self, seed: int) -> None:
        """The LiDAR's and the IR sensors' noise of an episode, from its trial's seed (apart
        from the odometry's and from each other's)."""
        self.lidar_rng = np.random.default_rng([int(seed), LIDAR_STREAM])
        self.ir_rng = np.random.default_rng([int(seed), IR_STREAM])
        if self._lidar is not None:
            self._lidar.rng = self.lidar_rng
        if self._ir is not None:
            self._ir.rng = self.ir_rng

    def scan(self, pose: Pose | None = None, stamp: float = 0.0) -> LidarScan:
        """The RPLIDAR A1M8's scan at the current pose (or at ``pose``), :mod:`aifnav.sim.lidar`;
        ``step`` is the room's step count."""
        pose = self.pose if pose is None else _pose3(pose, "pose")
        if pose is None:
            raise RuntimeError("Room.scan called before Room.reset")
        if self._lidar is None:
            self._lidar = Lidar(self.model, self.data, rng=self.lidar_rng)
        return self._lidar.scan(pose, self.steps, stamp)

    def ir(self, pose: Pose | None = None) -> tuple[int, ...]:
        """The Create 3's seven IR readings at the current pose (or at ``pose``),
        :mod:`aifnav.sim.ir`, in :data:`aifnav.proximity.NAMES`' order."""
        pose = self.pose if pose is None else _pose3(pose, "pose")
        if pose is None:
            raise RuntimeError("Room.ir called before Room.reset")
        if self._ir is None:
            self._ir = IrSensors(self.model, self.data, rng=self.ir_rng)
        return self._ir.read(pose)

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
        ((i + 0.5) res, (j + 0.5) res). Cached per (res, clearance), and per variant in the
        process (the room's geometry is its variant's: a second room gets a copy)."""
        key = (round(res, 6), round(clearance, 6))
        if key not in self._free_grids:
            shared = (self.variant, *key)
            if shared not in _FREE_GRIDS:
                nx, ny = math.ceil(ROOM_W / res), math.ceil(ROOM_L / res)
                grid = np.zeros((ny, nx), bool)
                for j in range(ny):
                    for i in range(nx):
                        grid[j, i] = self.is_free(((i + 0.5) * res, (j + 0.5) * res, 0.0),
                                                  clearance)
                _FREE_GRIDS[shared] = grid
            self._free_grids[key] = _FREE_GRIDS[shared].copy()
        return self._free_grids[key]

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None

    def __enter__(self) -> Room:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _chord(v: float, w: float, h: float) -> float:
    """Signed distance the centre travels in a substep of (v, w) for ``h`` (the arc's chord, as
    ``unicycle_substeps``); < 0 backward."""
    half = 0.5 * w * h
    return v * h * (math.sin(half) / half if abs(half) > 1e-9 else 1.0)


def _append(segments: list[list], v: float, w: float, h: float) -> None:
    """Add one substep of (v, w) to the odometry's runs, merging it into the last run alike."""
    if segments and segments[-1][0] == v and segments[-1][1] == w:
        segments[-1][2] += h
        segments[-1][3] += 1
    else:
        segments.append([v, w, h, 1])


def _pose3(pose, field: str) -> Pose:
    try:
        x, y, yaw = (float(v) for v in pose)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{field} must be (x, y, yaw), got {pose!r}") from e
    if not all(map(math.isfinite, (x, y, yaw))):
        raise ValueError(f"{field} must be finite, got {pose!r}")
    return x, y, yaw

"""Roaming tele-operator: unguided, joystick-like driving that covers the room (paper IV-C).

The paper's data are "unguided roaming trajectories collected to cover the experimental
environment as uniformly as possible, without specifying goal images". This operator imitates
a person with a joystick:

- it drives in *segments* (forward runs, arcs, turns in place, short pauses, rare reversals),
  each a target (v, w) held for 1–4 s; the stick output follows the target through a first-order
  low-pass (time constant ``tau_s``), so velocities are smooth, never step changes;
- before committing to a segment it imagines a handful of random ones with the unicycle model
  and probes their poses with the room's MuJoCo contact query (``Room.is_free``, ~5 µs a probe),
  discarding any that come closer than ``clearance`` to anything;
- among the safe ones it prefers those that visit rarely seen (0.25 m cell, 45° heading) pairs
  and that make progress, along a shortest path on the free-space grid, towards a target cell
  drawn with probability ∝ 1 / (1 + visits)², so the whole room and all headings get covered;
- every step it re-checks the next ``safety_s`` seconds of the current segment and re-plans if
  that would come too close (obstacle avoidance).

The operator sees the robot's ground-truth pose, as a person in the room would; only images,
commands and odometry go into the dataset the models train on.

``bump_prob`` (0 by default, as the paper's careful operator): the probability that a segment is
*careless* — driven forward at the obstacle nearest ahead with no safety check, pushing on for a
moment after contact — so the data hold bumps to learn the bump modality from
(``aifnav/models/worldmodel/bump.py``). Measured: with 0 the 40-episode dataset holds no contact
at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aifnav.presets import DT, MAX_ANGULAR, MAX_LINEAR, MIN_LINEAR
from aifnav.sim.coverage import Coverage
from aifnav.sim.geodesic import distance_field
from aifnav.sim.robot import Pose, unicycle_substeps, wrap
from aifnav.sim.room import Room


@dataclass
class TeleopConfig:
    tau_s: float = 0.5  # joystick low-pass time constant
    segment_s: tuple[float, float] = (1.0, 4.0)
    candidates: int = 12
    safety_s: float = 0.8
    clearance: float = 0.04  # m kept by planned motion
    nav_res: float = 0.1  # m, shortest-path grid
    target_reach: float = 0.35  # m
    target_timeout_s: float = 40.0
    novelty_weight: float = 1.0
    progress_weight: float = 0.8
    jitter: float = 0.35  # random score added per candidate: a person is not an optimiser
    # forward, arc, turn, pause, reverse
    mode_probs: tuple[float, float, float, float, float] = (0.36, 0.36, 0.2, 0.04, 0.04)
    bump_prob: float = 0.0  # fraction of segments driven into the nearest obstacle ahead


MODES = ("forward", "arc", "turn", "pause", "reverse")


class RoamingTeleop:
    """Call :meth:`act` once per step; it returns the (v, w) to send for the next ``dt``."""

    def __init__(self, room: Room, rng: np.random.Generator, coverage: Coverage | None = None,
                 cfg: TeleopConfig | None = None, dt: float = DT) -> None:
        self.room, self.rng, self.dt = room, rng, dt
        self.cfg = cfg or TeleopConfig()
        self.coverage = coverage or Coverage(room)
        self.alpha = 1.0 - math.exp(-dt / self.cfg.tau_s)
        self.nav_free = room.free_grid(self.cfg.nav_res, self.cfg.clearance)  # (ny, nx)
        self.reset()

    def reset(self) -> None:
        self.cmd = np.zeros(2)
        self.target_cmd = np.zeros(2)
        self.segment_left = 0
        self.target_xy: tuple[float, float] | None = None
        self.target_steps = 0
        self.dist_field: np.ndarray | None = None
        self.replans = 0
        self.careless = False  # the running segment ignores the safety check

    # --- the operator's loop -----------------------------------------------------------------
    def act(self) -> tuple[float, float]:
        pose = self.room.pose
        if pose is None:
            raise RuntimeError("RoamingTeleop.act called before Room.reset")
        self.coverage.add(pose)
        self._update_target(pose)
        pushing = self.room.last_blocked and not self.careless
        if (self.segment_left <= 0 or pushing and self.target_cmd[0] > 0) and (
                self.careless or pushing):
            # a person who has run into something backs off it first
            self.careless = False
            self.target_cmd = np.array([MIN_LINEAR, self.rng.normal(0.0, 0.5)])
            self.segment_left = round(self.rng.uniform(0.8, 1.6) / self.dt)
        elif self.segment_left <= 0 or (not self.careless and not self._safe(
                pose, self.cmd, self.target_cmd, round(self.cfg.safety_s / self.dt))):
            if self.segment_left > 0:
                self.replans += 1
            self._plan_segment(pose)
        self.cmd = self.cmd + self.alpha * (self.target_cmd - self.cmd)
        self.segment_left -= 1
        v = float(np.clip(self.cmd[0], MIN_LINEAR, MAX_LINEAR))
        w = float(np.clip(self.cmd[1], -MAX_ANGULAR, MAX_ANGULAR))
        return v, w

    # --- segments ----------------------------------------------------------------------------
    def _sample_segment(self) -> tuple[np.ndarray, int]:
        rng, cfg = self.rng, self.cfg
        mode = MODES[int(rng.choice(len(MODES), p=np.asarray(cfg.mode_probs) /
                                    sum(cfg.mode_probs)))]
        dur = float(rng.uniform(*cfg.segment_s))
        sign = 1.0 if rng.random() < 0.5 else -1.0
        if mode == "forward":
            target = (rng.uniform(0.15, MAX_LINEAR), rng.normal(0.0, 0.12))
        elif mode == "arc":
            target = (rng.uniform(0.08, 0.25), sign * rng.uniform(0.25, 0.8))
        elif mode == "turn":
            w = rng.uniform(0.4, MAX_ANGULAR)
            target = (rng.uniform(-0.02, 0.03), sign * w)
            dur = float(np.clip(rng.uniform(math.pi / 4, math.pi) / w + self.cfg.tau_s, 0.8, 5))
        elif mode == "pause":
            target, dur = (0.0, 0.0), float(rng.uniform(0.4, 1.2))
        else:  # short reversal, as an operator backs off something
            target, dur = (MIN_LINEAR, rng.normal(0.0, 0.2)), float(rng.uniform(0.6, 1.4))
        return np.asarray(target, float), max(1, round(dur / self.dt))

    def _rollout(self, pose: Pose, cmd: np.ndarray, target: np.ndarray,
                 steps: int) -> list[Pose]:
        poses, c = [], cmd.copy()
        for _ in range(steps):
            c = c + self.alpha * (target - c)
            pose = unicycle_substeps(pose, float(c[0]), float(c[1]), self.dt, 2)[-1]
            poses.append(pose)
        return poses

    def _safe(self, pose: Pose, cmd: np.ndarray, target: np.ndarray, steps: int) -> bool:
        # Only translation can hit anything (the footprint is round): skip probes that did
        # not move, and probe every step otherwise (≤ 6 cm apart).
        last = pose
        for p in self._rollout(pose, cmd, target, steps):
            if math.hypot(p[0] - last[0], p[1] - last[1]) > 1e-4:
                if not self.room.is_free(p, self.cfg.clearance):
                    return False
                last = p
        return True

    def _careless_segment(self, pose: Pose) -> tuple[np.ndarray, int] | None:
        """Forward (v, w) that meets an obstacle soonest within 4 s, held until 1–2 s after the
        contact; None when nothing is within reach."""
        best = None
        for _ in range(self.cfg.candidates):
            target = np.array([self.rng.uniform(0.15, MAX_LINEAR), self.rng.normal(0.0, 0.3)])
            poses = self._rollout(pose, self.cmd, target, round(4.0 / self.dt))
            hit = next((k for k, p in enumerate(poses) if not self.room.is_free(p, 0.0)), None)
            if hit is not None and (best is None or hit < best[1]):
                best = (target, hit)
        if best is None:
            return None
        return best[0], best[1] + round(self.rng.uniform(1.0, 2.0) / self.dt)

    def _plan_segment(self, pose: Pose) -> None:
        self.careless = False
        if self.cfg.bump_prob > 0 and self.rng.random() < self.cfg.bump_prob:
            seg = self._careless_segment(pose)
            if seg is not None:
                self.target_cmd, self.segment_left = seg
                self.careless = True
                return
        best, best_score = None, -math.inf
        for _ in range(self.cfg.candidates):
            target, steps = self._sample_segment()
            poses = self._rollout(pose, self.cmd, target, steps)
            if not self._poses_free(pose, poses):
                continue
            score = self._score(pose, poses) + self.rng.uniform(0.0, self.cfg.jitter)
            if score > best_score:
                best, best_score = (target, steps), score
        if best is None:
            # Boxed in: brake and turn in place towards the side with more room (always
            # collision-free for a round footprint), then try again.
            left = self.room.clearance(_ahead(pose, 0.25, math.pi / 3))
            right = self.room.clearance(_ahead(pose, 0.25, -math.pi / 3))
            best = (np.array([0.0, MAX_ANGULAR * (1.0 if left >= right else -1.0)]),
                    round(1.0 / self.dt))
        self.target_cmd, self.segment_left = best

    def _poses_free(self, pose: Pose, poses: list[Pose]) -> bool:
        last = pose
        for p in poses:
            if math.hypot(p[0] - last[0], p[1] - last[1]) > 1e-4:
                if not self.room.is_free(p, self.cfg.clearance):
                    return False
                last = p
        return True

    def _score(self, pose: Pose, poses: list[Pose]) -> float:
        cov = self.coverage
        novelty = float(np.mean([1.0 / math.sqrt(1.0 + cov.counts[cov.index(p)]) for p in poses]))
        progress = 0.0
        if self.dist_field is not None:
            span = MAX_LINEAR * self.dt * len(poses)
            progress = (self._dist(pose) - self._dist(poses[-1])) / max(span, 1e-6)
        return self.cfg.novelty_weight * novelty + self.cfg.progress_weight * progress

    # --- where to go next --------------------------------------------------------------------
    def _update_target(self, pose: Pose) -> None:
        self.target_steps += 1
        reached = (self.target_xy is not None and
                   math.hypot(pose[0] - self.target_xy[0], pose[1] - self.target_xy[1])
                   < self.cfg.target_reach)
        timeout = self.target_steps * self.dt > self.cfg.target_timeout_s
        if self.target_xy is None or reached or timeout:
            self._new_target()

    def _new_target(self) -> None:
        cov = self.coverage
        visits = cov.counts.sum(axis=2).astype(float)
        weights = np.where(cov.free, 1.0 / (1.0 + visits) ** 2, 0.0).ravel()
        k = int(self.rng.choice(weights.size, p=weights / weights.sum()))
        j, i = divmod(k, cov.nx)
        # the nav-grid free point nearest to the coverage cell's centre
        cx, cy = (i + 0.5) * cov.cell, (j + 0.5) * cov.cell
        res = self.cfg.nav_res
        fj, fi = np.nonzero(self.nav_free)
        if fj.size == 0:
            raise RuntimeError("the room has no free space for the robot")
        d2 = ((fi + 0.5) * res - cx) ** 2 + ((fj + 0.5) * res - cy) ** 2
        n = int(np.argmin(d2))
        self.target_xy = ((fi[n] + 0.5) * res, (fj[n] + 0.5) * res)
        self.target_steps = 0
        self.dist_field = distance_field(self.nav_free, (int(fj[n]), int(fi[n])), res)

    def _dist(self, pose: Pose) -> float:
        res, (ny, nx) = self.cfg.nav_res, self.nav_free.shape
        i = min(max(int(pose[0] / res), 0), nx - 1)
        j = min(max(int(pose[1] / res), 0), ny - 1)
        return float(self.dist_field[j, i])


def _ahead(pose: Pose, dist: float, angle: float) -> Pose:
    a = pose[2] + angle
    return (pose[0] + dist * math.cos(a), pose[1] + dist * math.sin(a), wrap(a))

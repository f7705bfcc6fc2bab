"""The bounds beside every navigation result (issue 9): the same diffusion candidates, the same
selector, only the scoring differs.

A bound answers exactly what the world model answers — per-step epistemic and extrinsic terms,
two (n, T_F) arrays — so the selector combines and picks with them unchanged
(``aifnav.models.efe``: G = −mean_τ epistemic + (1/σ²) mean_τ extrinsic, argmin).
``services/worldmodel/scorer.py`` serves them on the world model's key.

- ``random``: extrinsic u_i ~ U(0, 1), one constant per candidate, epistemic 0, drawn from the
  request's seed. Then G_i = (1/σ²) u_i with 1/σ² > 0 (mode ``full`` or ``only-extrinsic``), so
  argmin G is the argmin of n i.i.d. uniforms: each candidate with probability 1/n, a uniform pick
  (mode ``only-epistemic`` would make every G 0 and always pick candidate 0).
- ``oracle`` (sim only; a bound, never a method): each candidate is driven in the bound's own
  MuJoCo room (the default Create 3 contact model, no rendering) from the robot's true pose, the
  request's prefix first. Extrinsic at step τ = the free-floor shortest-path distance of the pose
  to the goal pose, heading folded in (``sim.geodesic.GoalDistance``), plus ``collision_m`` per
  contact onset so far; 0 from the step the goal area is first entered (the trial ends there).
  Epistemic 0, so G ranks by the mean cost over the candidate's T_F steps.
- ``render`` ("perfect imagination"): the camera rendered along each candidate's true path, and
  the paper's terms on those frames (``eval.truth.rendered_terms``, as ``eval rank`` computes
  them): extrinsic MSE(f(o_τ), f(o_g)) with the feature encoder, epistemic KL[q ‖ p] while the
  world model filters the rendered frames from its belief at the decision. The selector combines
  them with the paper's precision schedule. With ``bump``, also the bump modality's term on the
  true bumper state along each path: its expected surprise under the preference p(bump | C)
  (``models.worldmodel.bump``) with p = 1 on a step the bumper is pressed, else 0 — perfect
  imagination of the second modality, what a world model's bump head would answer at best.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from aifnav.eval.truth import rendered_terms, rollout
from aifnav.models.worldmodel.bump import expected_surprise
from aifnav.models.worldmodel.config import WorldModelConfig
from aifnav.sim import patterns
from aifnav.sim.geodesic import GoalDistance
from aifnav.sim.robot import Pose


@dataclass
class Decision:
    """One EFE request as a bound sees it, with the sim's truth beside it."""

    candidates: np.ndarray  # (n, T_F, 2) future actions
    prefix: np.ndarray  # (P, 2) executed from ``pose`` before the candidates start; not scored
    seed: int | None = None
    pose: Pose | None = None  # the robot's true pose where the prefix starts (oracle, render)
    goal: Pose | None = None  # the goal image's true pose (oracle)
    room: str = "main"  # the room variant the robot drives in (oracle, render)
    belief: object = None  # render: the world model's belief at the same step
    goal_feature: torch.Tensor | None = None  # render: f(o_g)


class Terms(NamedTuple):
    """What a bound answers, like the world model: per-step terms (n, T_F) of each candidate."""

    epistemic: np.ndarray
    extrinsic: np.ndarray
    bump: np.ndarray | None = None


def _actions(d: Decision) -> np.ndarray:
    """(n, P + T_F, 2): the prefix, then each candidate."""
    c = np.asarray(d.candidates, np.float32)
    p = np.asarray(d.prefix, np.float32).reshape(-1, 2)
    return np.concatenate([np.broadcast_to(p, (len(c), *p.shape)), c], axis=1)


class Rooms:
    """One room per variant, made on first use (on the thread that uses it: its EGL context)."""

    def __init__(self, camera_hw: tuple[int, int] | None = None,
                 contact: str | None = None) -> None:
        """``contact``: the contact model the rooms drive (None: the Room's default), the
        bridge's: a bound must drive candidates as the robot will."""
        self.camera_hw, self.contact = camera_hw, contact
        self._rooms: dict = {}

    def __call__(self, variant: str):
        if variant not in self._rooms:
            from aifnav.sim.room import Room

            kw = {} if self.camera_hw is None else {"camera_hw": self.camera_hw}
            if self.contact is not None:
                kw["contact"] = self.contact
            self._rooms[variant] = Room(variant, **kw)
        return self._rooms[variant]

    def close(self) -> None:
        for room in self._rooms.values():
            room.close()
        self._rooms.clear()


def place(room, pose: Pose) -> Pose:
    """A pose ``room.reset`` accepts at most 1 mm from ``pose``: a true pose read back as float32
    can sit a hair inside the obstacle the robot stopped against."""
    for eps in (0.0, 1e-4, 3e-4, 1e-3):
        for a in (np.arange(8) * math.pi / 4 if eps else [0.0]):
            p = (pose[0] + eps * math.cos(a), pose[1] + eps * math.sin(a), pose[2])
            if not room.query.colliders(p):
                return p
    raise ValueError(f"true pose {tuple(round(v, 4) for v in pose)} is in collision")


class RandomBound:
    kind = "random"
    needs_truth = False
    needs_belief = False
    needs_obs = False

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def score(self, d: Decision) -> Terms:
        n, t = np.asarray(d.candidates).shape[:2]
        rng = np.random.default_rng(None if d.seed is None else [self.seed, d.seed % 2**63])
        ext = np.repeat(rng.random(n)[:, None], t, axis=1).astype(np.float32)
        return Terms(np.zeros((n, t), np.float32), ext)


class OracleBound:
    kind = "oracle"
    needs_truth = True
    needs_belief = False
    needs_obs = False

    def __init__(self, collision_m: float = 1.0, res: float = 0.1,
                 clearance: float = 0.04, contact: str | None = None) -> None:
        """``res``, ``clearance``: the free-floor grid, as ``eval rank`` scores progress;
        ``contact``: the bridge's contact model."""
        self.collision_m, self.res, self.clearance = collision_m, res, clearance
        self.rooms = Rooms(contact=contact)
        self._fields: dict = {}

    def distance(self, variant: str, goal: Pose) -> GoalDistance:
        key = (variant, tuple(round(float(v), 6) for v in goal))
        if key not in self._fields:
            free = self.rooms(variant).free_grid(self.res, self.clearance)
            self._fields[key] = GoalDistance(free, self.res, goal)
        return self._fields[key]

    def cost(self, poses: np.ndarray, onsets: np.ndarray, goal: Pose, dist) -> np.ndarray:
        """(T,) cost-to-go after each step: path distance + collision_m × onsets so far, 0 from
        the first step inside the goal area."""
        reached = np.maximum.accumulate([patterns.in_pose_area(tuple(p), goal) for p in poses])
        d = np.asarray([dist(tuple(p)) for p in poses]) + self.collision_m * np.cumsum(onsets)
        return np.where(reached, 0.0, d)

    def score(self, d: Decision) -> Terms:
        if d.pose is None or d.goal is None:
            raise ValueError("the oracle needs the robot's and the goal's true poses")
        room, dist = self.rooms(d.room), self.distance(d.room, d.goal)
        start, p = place(room, d.pose), len(d.prefix)
        ext = np.stack([self.cost(r.poses, r.onsets, d.goal, dist)
                        for r in (rollout(room, start, a) for a in _actions(d))])
        n, t = np.asarray(d.candidates).shape[:2]
        return Terms(np.zeros((n, t), np.float32), ext[:, p:].astype(np.float32))

    def close(self) -> None:
        self.rooms.close()


class RenderBound:
    kind = "render"
    needs_truth = True
    needs_belief = True
    needs_obs = False

    def __init__(self, engine, bump: bool = False,
                 bump_preference: float = WorldModelConfig().bump_preference,
                 contact: str | None = None, epistemic: str = "lower-kl") -> None:
        """``engine``: the world model and f (``models.worldmodel.engine.Engine``); ``bump``:
        answer the bump modality's term on the true bumper state too; ``contact``: the
        bridge's contact model; ``epistemic``: the method's epistemic value
        (``rendered_terms``)."""
        if engine.stride != 1:
            raise ValueError(f"the render bound filters every rendered frame: it needs a world "
                             f"model of step_stride 1, got {engine.stride}")
        self.engine = engine
        self.bump, self.bump_preference = bump, bump_preference
        self.epistemic = epistemic
        self.rooms = Rooms(contact=contact)

    def score(self, d: Decision) -> Terms:
        if d.pose is None or d.belief is None or d.goal_feature is None:
            raise ValueError("the render bound needs the true pose, the belief and f(o_g)")
        room, p = self.rooms(d.room), len(d.prefix)
        start, acts = place(room, d.pose), _actions(d)
        paths = [rollout(room, start, a, self.engine.hw) for a in acts]
        frames = np.stack([r.frames for r in paths])
        with torch.inference_mode():
            epi, ext = rendered_terms(self.engine.model, self.engine.feature_net, d.belief, acts,
                                      frames, d.goal_feature, 0 if d.seed is None else d.seed,
                                      self.epistemic)
        bump = None
        if self.bump:
            pressed = np.stack([r.blocked for r in paths])[:, p:].astype(np.float64)
            bump = expected_surprise(pressed, self.bump_preference).astype(np.float32)
        return Terms(epi[:, p:].cpu().numpy().astype(np.float32),
                     ext[:, p:].cpu().numpy().astype(np.float32), bump)

    def close(self) -> None:
        self.rooms.close()


class BeliefBound:
    """``belief`` (sim only; a bound, never a method): a perfect model of the camera, not of the
    pose (``eval.belief``). The robot's pose is a particle belief filtered on its odometry and
    its frames against views rendered from a lattice of the room, uniform at the start; each
    candidate's epistemic value is the information its views would bring about where the robot
    is, its extrinsic value the expected path distance to the goal's true pose (as the oracle's,
    but over the belief, not from the true pose). Full EFE against only-extrinsic on it bounds
    what exploration is worth in a setting (issue 21)."""

    kind = "belief"
    needs_truth = True  # the goal's pose and the trial's room; never the robot's pose
    needs_belief = False
    needs_obs = True

    def __init__(self, res: float = 0.1, n_yaw: int = 24, particles: int = 3000, k: int = 64,
                 seed: int = 0, collision_m: float = 1.0, clearance: float = 0.04) -> None:
        self.res, self.n_yaw, self.particles, self.k = res, n_yaw, particles, k
        self.seed, self.collision_m, self.clearance = seed, collision_m, clearance
        self._lattices: dict = {}
        self._costs: dict = {}
        self.rooms = Rooms()  # the free floor of each variant, as the oracle's
        self.reset()

    def reset(self) -> None:
        """A new episode: the robot does not know where it is."""
        self.pending: list[tuple[tuple[float, float, float], np.ndarray]] = []
        self.belief = None
        self.variant: str | None = None

    def lattice(self, variant: str):
        from aifnav.eval.belief import ViewLattice

        if variant not in self._lattices:
            self._lattices[variant] = ViewLattice.build(variant, self.res, self.n_yaw)
        return self._lattices[variant]

    def observe(self, odom, image: np.ndarray) -> None:
        from aifnav.eval.belief import thumbnail

        self.pending.append((tuple(float(v) for v in odom), thumbnail(image)))

    def _catch_up(self, variant: str) -> None:
        """Fold the frames seen since the last decision (the trial's room is known only with
        its goal, so frames wait here until a decision names it)."""
        from aifnav.eval.belief import PoseBelief

        if self.belief is None or self.variant != variant:
            self.belief, self.variant = PoseBelief(self.lattice(variant), self.particles,
                                                   seed=self.seed), variant
        for odom, thumb in self.pending:
            self.belief.observe_thumb(odom, thumb)
        self.pending = []

    def cost(self, variant: str, goal: Pose):
        from aifnav.eval.belief import GoalCost

        key = (variant, tuple(round(float(v), 6) for v in goal))
        if key not in self._costs:
            free = self.rooms(variant).free_grid(self.res, self.clearance)
            self._costs[key] = GoalCost(free, self.res, goal)
        return self._costs[key]

    def close(self) -> None:
        self.rooms.close()

    def score(self, d: Decision) -> Terms:
        from aifnav.eval.belief import candidate_terms

        if d.goal is None:
            raise ValueError("the belief bound needs the goal's true pose")
        self._catch_up(d.room)
        if self.belief.particles is None:
            raise ValueError("the belief bound has seen no frame of this episode yet")
        if d.seed is not None:  # the particles drawn for this decision follow its seed
            self.belief.rng = np.random.default_rng([self.seed, d.seed % 2**63])
        epi, ext = candidate_terms(self.belief, _actions(d), len(d.prefix),
                                   self.cost(d.room, d.goal), self.k,
                                   collision_m=self.collision_m)
        return Terms(epi, ext)


BOUNDS = {"random": RandomBound, "oracle": OracleBound, "render": RenderBound,
          "belief": BeliefBound}


def build_bound(kind: str, engine=None, seed: int = 0, bump: bool = False,
                contact: str | None = None, belief_res: float = 0.1, belief_headings: int = 24,
                epistemic: str = "lower-kl"):
    if kind not in BOUNDS:
        raise ValueError(f"kind must be one of {tuple(BOUNDS)}, got {kind!r}")
    if bump and kind != "render":
        raise ValueError(f"bump: only the render bound answers a bump term, got kind {kind!r}")
    if kind == "render":
        if engine is None:
            raise ValueError("kind 'render' needs a world model engine")
        return RenderBound(engine, bump, contact=contact, epistemic=epistemic)
    if kind == "belief":
        return BeliefBound(belief_res, belief_headings, seed=seed)
    return RandomBound(seed) if kind == "random" else OracleBound(contact=contact)

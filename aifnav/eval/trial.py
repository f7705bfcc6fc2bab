"""One navigation trial, driven over Zenoh exactly as a user would (paper Section IV-G).

Episode reset → bridge reset to the start pose → goal set → the selector plans on its own; the
trial polls the bridge's ground-truth path until the goal area is entered or the step limit passes.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from aifnav import protocol
from aifnav.sim.room import Room
from aifnav.view.channels import View

log = logging.getLogger(__name__)


@dataclass
class TrialSpec:
    case_id: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    exploration: bool
    variant: str = "main"  # room the robot drives in
    goal_variant: str = "main"  # room the goal image was taken in
    goal_pattern: int | None = None
    trial: int = 0
    episode: int = 0


@dataclass
class TrialResult:
    spec: TrialSpec
    success: bool
    steps: int
    collisions: int
    decisions: int
    wall_s: float
    path: list[list[float]] = field(default_factory=list)  # [step, x, y, yaw]
    reports: list[dict] = field(default_factory=list)  # per decision: n, chosen, epi, ext, G
    reason: str = ""

    def row(self) -> dict:
        d = asdict(self)
        d.pop("path")
        d.pop("reports")
        return d


def render_goal(pose: tuple[float, float, float], variant: str = "main") -> np.ndarray:
    """The goal image o_g: the camera view at ``pose`` in room ``variant``. (240, 320, 3)"""
    room = Room(variant=variant)
    try:
        room.reset(pose)
        return room.render()
    finally:
        room.close()


class TrialRecorder:
    """``--record DIR``: each trial's view (``aifnav.view``: camera, path, candidates, EFE) in
    ``DIR/case_<case>_<trial>.mcap``, fed from the client as the trial runs."""

    def __init__(self, client, out: str | Path) -> None:
        self.out = Path(out)
        self._lock = threading.Lock()
        self._view: View | None = None
        self._episode = -1
        client.watch_obs(self._on_obs)

    def begin(self, spec: TrialSpec) -> Path:
        path = self.out / f"case_{spec.case_id}_{spec.trial}.mcap"
        view = View()
        view.record(path)
        with self._lock:
            self._view, self._episode = view, spec.episode
        return path

    def _on_obs(self, obs: protocol.Observation) -> None:
        with self._lock:
            if self._view is not None and obs.episode == self._episode:
                self._view.on_obs(obs)

    def on_goal(self, goal: protocol.Goal) -> None:
        with self._lock:
            if self._view is not None:
                self._view.on_goal(goal)

    def on_report(self, report: protocol.PlanReport) -> None:
        with self._lock:
            if self._view is not None and report.episode == self._episode:
                self._view.on_report(report)

    def end(self) -> None:
        with self._lock:
            view, self._view = self._view, None
        if view is not None:
            view.close()


def run_trial(client, spec: TrialSpec, goal_rgb: np.ndarray, max_steps: int = 1000,
              in_goal=None, poll_s: float = 0.05, stall_s: float = 180.0,
              recorder: TrialRecorder | None = None) -> TrialResult:
    """Drive one trial through ``client`` (services.client.service.Client); with a
    ``recorder``, the trial is recorded as MCAP too (closed whatever happens)."""
    if recorder is None:
        return _run_trial(client, spec, goal_rgb, max_steps, in_goal, poll_s, stall_s, None)
    recorder.begin(spec)
    try:
        return _run_trial(client, spec, goal_rgb, max_steps, in_goal, poll_s, stall_s, recorder)
    finally:
        recorder.end()


def _run_trial(client, spec, goal_rgb, max_steps, in_goal, poll_s, stall_s, recorder):
    t0 = time.monotonic()
    goal = client.set_goal(goal_rgb, name=f"case {spec.case_id}")
    if recorder is not None:
        recorder.on_goal(goal)
    client.reset_episode(spec.episode)
    time.sleep(0.2)  # let every service see the new episode before the bridge's first frame
    client.bridge_reset(spec.start, spec.episode, spec.variant)
    path: list[list[float]] = []
    last_progress, success, reason = time.monotonic(), False, ""
    reports: dict[int, dict] = {}
    while True:
        state = client.bridge_state(since_step=len(path))
        new = state.path.tolist() if state.path is not None else []
        if new:
            last_progress = time.monotonic()
        path.extend(new)
        try:
            rep = client.plan_report()
            if recorder is not None:
                recorder.on_report(rep)
            if rep.status == "ok" and rep.episode == spec.episode and rep.G is not None:
                reports[rep.n] = {"n": rep.n, "step": rep.step, "chosen": rep.chosen,
                                  "precision": rep.precision,
                                  "epistemic": rep.epistemic.mean(1).tolist(),
                                  "extrinsic": rep.extrinsic.mean(1).tolist(),
                                  "G": rep.G.tolist(), "timings_ms": rep.timings_ms}
            elif rep.status in ("waiting", "error"):
                reason = rep.reason
        except (TimeoutError, RuntimeError) as exc:
            reason = str(exc)
        if any(p[0] <= max_steps and in_goal(tuple(p[1:])) for p in new):
            success = True
            break
        if path and path[-1][0] >= max_steps:
            break
        if time.monotonic() - last_progress > stall_s:
            reason = f"no progress for {stall_s:.0f} s: {reason}"
            log.error("trial %s stalled: %s", spec.case_id, reason)
            break
        time.sleep(poll_s)
    client.reset_episode(spec.episode + 1)  # stops the robot: the plan belongs to the old episode
    steps = int(path[-1][0]) if path else 0
    return TrialResult(spec, success, steps, int(state.collisions), len(reports),
                       time.monotonic() - t0, path, [reports[k] for k in sorted(reports)],
                       "" if success else reason)

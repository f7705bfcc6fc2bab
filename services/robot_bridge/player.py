"""Plan playback and the watchdog rule, with no I/O (DESIGN §4).

A plan is a list of (v, w) steps of ``dt`` seconds. The player answers one question: which command
is due now? ``None`` means no plan step is due, and the bridge then commands zero velocity. That
single rule is the watchdog: a plan that ends, is aborted (selector gone, new episode), is stale or
never arrives all lead to ``None`` within one control tick.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from aifnav import presets


def clip_command(v: float, w: float) -> tuple[float, float]:
    """Clip to the TurtleBot 4 velocity limits the models were trained with."""
    return (float(np.clip(v, presets.MIN_LINEAR, presets.MAX_LINEAR)),
            float(np.clip(w, -presets.MAX_ANGULAR, presets.MAX_ANGULAR)))


@dataclass
class ActivePlan:
    plan_id: str
    actions: np.ndarray  # (T_a, 2)
    dt: float
    start: float  # clock time of step 0 (wall seconds, or step index in lockstep)


class PlanPlayer:
    """Thread-safe holder of the plan being played."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._plan: ActivePlan | None = None

    def load(self, plan_id: str, actions: np.ndarray, dt: float, start: float) -> None:
        actions = np.asarray(actions, np.float32).reshape(-1, 2)
        with self._lock:
            self._plan = ActivePlan(plan_id, actions, float(dt), float(start))

    def abort(self) -> str:
        """Drop the plan; returns the id that was dropped ('' if none)."""
        with self._lock:
            pid = self._plan.plan_id if self._plan else ""
            self._plan = None
            return pid

    def due(self, now: float) -> tuple[str, int, tuple[float, float]] | None:
        """(plan_id, step index, command) due at clock ``now`` or None when no step is due."""
        with self._lock:
            plan = self._plan
            if plan is None:
                return None
            k = int(np.floor((now - plan.start) / plan.dt + 1e-9))
            if k < 0 or k >= len(plan.actions):
                if k >= len(plan.actions):
                    self._plan = None
                return None
            v, w = plan.actions[k]
            return plan.plan_id, k, clip_command(v, w)

    def step_at(self, k: int) -> tuple[str, tuple[float, float]] | None:
        """Lockstep playback: the command of plan step ``k`` (None past the end)."""
        with self._lock:
            plan = self._plan
            if plan is None or k >= len(plan.actions):
                return None
            v, w = plan.actions[k]
            return plan.plan_id, clip_command(v, w)

    @property
    def plan_id(self) -> str:
        with self._lock:
            return self._plan.plan_id if self._plan else ""

    @property
    def active(self) -> bool:
        with self._lock:
            return self._plan is not None

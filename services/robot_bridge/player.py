"""Plan playback and the watchdog rule, with no I/O (DESIGN §4).

A plan is a list of (v, w) steps of ``dt`` seconds. The player answers one question: which command
is due now? ``None`` means no plan step is due, and the bridge then commands zero velocity. That
single rule is the watchdog: a plan that ends, is aborted (selector gone, new episode), is stale or
never arrives all lead to ``None`` within one control tick.

A plan that names the playing plan in ``after`` (planned while it ran, DESIGN §1) is queued: it
starts where the playing plan ends, at that plan's end time (or, in lockstep, at the step after its
last one), so planning ahead never cuts a running plan short. One plan waits at most; a newer one
replaces it, and a plan with no ``after`` (a stop plan) or whose ``after`` is not playing replaces
both at once.

The dead-man is a lease on top of it: with ``lease_s`` set, a step is due only while the plan's
producer renewed the lease (its heartbeat) less than ``lease_s`` ago; a lapsed lease drops the
plan, so a producer that dies, freezes or is cut off stops the robot within ``lease_s`` + a tick.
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

    def __init__(self, lease_s: float | None = None, lockstep: bool = False) -> None:
        """``lockstep``: plans are played by step index (``step_at``/``finish``), so a plan is
        over when ``finish`` says so, not when its duration has passed on the clock."""
        self.lockstep = lockstep
        self._lock = threading.Lock()
        self._plan: ActivePlan | None = None
        self._next: ActivePlan | None = None  # queued to start where _plan ends
        self.lease_s = lease_s
        self._lease_until = float("-inf")
        self.lapsed = 0  # plans dropped because the lease ran out

    def renew(self, now: float) -> None:
        """The producer is alive at clock ``now`` (a heartbeat): steps stay due until
        ``now + lease_s``."""
        with self._lock:
            self._lease_until = now + (self.lease_s or 0.0)

    def leased(self, now: float) -> bool:
        with self._lock:
            return self._leased(now)

    def _leased(self, now: float) -> bool:
        return self.lease_s is None or now <= self._lease_until

    def load(self, plan_id: str, actions: np.ndarray, dt: float, start: float,
             after: str = "") -> bool:
        """A new plan from step 0 at clock ``start``, or, when ``after`` names the plan playing
        and that plan has steps left at ``start``, from where that plan ends. A plan is itself a
        sign of life of its producer, so it renews the lease too. Returns whether it was queued."""
        actions = np.asarray(actions, np.float32).reshape(-1, 2)
        new = ActivePlan(plan_id, actions, float(dt), float(start))
        with self._lock:
            self._lease_until = max(self._lease_until, float(start) + (self.lease_s or 0.0))
            cur = self._plan
            if after and cur is not None and cur.plan_id == after and (
                    self.lockstep or start < cur.start + len(cur.actions) * cur.dt):
                self._next = new
                return True
            self._plan, self._next = new, None
            return False

    def abort(self) -> str:
        """Drop the plan and the one queued after it; returns the id dropped ('' if none)."""
        with self._lock:
            pid = self._plan.plan_id if self._plan else ""
            self._plan = self._next = None
            return pid

    def finish(self, plan_id: str) -> bool:
        """Lockstep: ``plan_id`` has run all its steps. The queued plan takes over (True), or
        no plan is left (False); in one step, so a plan queued meanwhile is never lost."""
        with self._lock:
            if self._plan is None or self._plan.plan_id != plan_id:
                return self._plan is not None  # replaced meanwhile: that one plays
            self._plan, self._next = self._next, None
            return self._plan is not None

    def _promote(self) -> None:
        """The playing plan is past its end: the queued one starts at that end time."""
        end = self._plan.start + len(self._plan.actions) * self._plan.dt
        nxt, self._next = self._next, None
        self._plan = None if nxt is None else ActivePlan(nxt.plan_id, nxt.actions, nxt.dt, end)

    def due(self, now: float) -> tuple[str, int, tuple[float, float]] | None:
        """(plan_id, step index, command) due at clock ``now`` or None when no step is due."""
        with self._lock:
            plan = self._plan
            if plan is None:
                return None
            if not self._leased(now):
                self._plan = self._next = None
                self.lapsed += 1
                return None
            k = int(np.floor((now - plan.start) / plan.dt + 1e-9))
            if k >= len(plan.actions):
                self._promote()
                if (plan := self._plan) is None:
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
    def queued(self) -> str:
        """The id of the plan waiting for the playing one to end ('' if none)."""
        with self._lock:
            return self._next.plan_id if self._next else ""

    @property
    def active(self) -> bool:
        with self._lock:
            return self._plan is not None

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

The heartbeat vouches for one plan, not for any (issue 23): it names the producer's last plan,
and a plan plays only while the latest heartbeat names it or the plan queued behind it. A plan
the heartbeat does not name is disowned (dropped with its queue, or refused when it arrives) once
the heartbeat was made after it (``Heartbeat.stamp`` past ``Plan.stamp``, both the producer's
clock), so a plan nobody sent stops at the next heartbeat. Two waits keep the producer's own
plans playing: a heartbeat naming a plan not here yet may be ahead of it (the heartbeat travels
express, plans do not), and a plan stamped after the latest heartbeat may be named by the next;
each is given one lease at most, so a plan stamped in the future plays no longer than that.
While no heartbeat comes the lease alone rules (in lockstep a lapse freezes, it does not drop).
"""

from __future__ import annotations

import collections
import dataclasses
import threading
from dataclasses import dataclass

import numpy as np

from aifnav import presets


def clip_command(v: float, w: float) -> tuple[float, float]:
    """Clip to the TurtleBot 4 velocity limits the models were trained with."""
    return (float(np.clip(v, presets.MIN_LINEAR, presets.MAX_LINEAR)),
            float(np.clip(w, -presets.MAX_ANGULAR, presets.MAX_ANGULAR)))


# A heartbeat stamped this soon after a plan may not know of it yet: a producer names its plan
# a moment after stamping it, and a slewed wall clock may step back a few milliseconds.
SENT_SLACK_S = 0.05


@dataclass
class ActivePlan:
    plan_id: str
    actions: np.ndarray  # (T_a, 2)
    dt: float
    start: float  # clock time of step 0 (wall seconds, or step index in lockstep)
    stamp: float = 0.0  # when its producer made it (Plan.stamp: the producer's clock)
    loaded: float = 0.0  # clock time it arrived here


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
        self.disowned = 0  # plans dropped or refused because the heartbeat named another
        self._named = ""  # the plan the latest heartbeat names
        self._named_sent: float | None = None  # its stamp (the producer's clock); None: none yet
        self._named_since = float("-inf")  # clock time heartbeats began to name it
        self._seen: collections.deque[str] = collections.deque(maxlen=8)  # plans loaded lately

    def renew(self, now: float, named: str, sent: float) -> str:
        """A heartbeat at clock ``now``, stamped ``sent``, naming plan ``named`` ('' none): steps
        stay due until ``now + lease_s``, for the plan it names. Returns the id of a plan it
        disowns, dropped with its queue ('' none)."""
        with self._lock:
            self._lease_until = now + (self.lease_s or 0.0)
            if named != self._named or self._named_sent is None:
                self._named, self._named_since = named, now
            self._named_sent = sent
            return self._drop_disowned(now)

    @property
    def named(self) -> str:
        """The plan the latest heartbeat named."""
        with self._lock:
            return self._named

    def check(self, now: float) -> str:
        """Drop the plan (and its queue) if the latest heartbeat disowns it at clock ``now`` (a
        wait ran out); returns the id dropped ('' none)."""
        with self._lock:
            return self._drop_disowned(now)

    def _disowns(self, plan: ActivePlan, now: float, queued: ActivePlan | None = None) -> bool:
        """Whether the latest heartbeat disowns ``plan`` (queued: the plan behind it)."""
        if self.lease_s is None or self._named_sent is None or not self._leased(now):
            return False  # no dead-man, or no heartbeat now: the lease alone rules
        named = self._named
        if named == plan.plan_id or (queued is not None and named == queued.plan_id):
            return False
        if named and named not in self._seen and now - self._named_since <= self.lease_s:
            return False  # it names a plan that may be on its way here
        if self._named_sent < plan.stamp + SENT_SLACK_S and now - plan.loaded <= self.lease_s:
            return False  # made before the plan: the next one may name it
        return True

    def _drop_disowned(self, now: float) -> str:
        if self._plan is None or not self._disowns(self._plan, now, self._next):
            return ""
        pid = self._plan.plan_id
        self._plan = self._next = None
        self.disowned += 1
        return pid

    def leased(self, now: float) -> bool:
        with self._lock:
            return self._leased(now)

    def _leased(self, now: float) -> bool:
        return self.lease_s is None or now <= self._lease_until

    def load(self, plan_id: str, actions: np.ndarray, dt: float, start: float,
             after: str = "", stamp: float = float("inf")) -> bool | None:
        """A new plan from step 0 at clock ``start``, or, when ``after`` names the plan playing
        and that plan has steps left at ``start``, from where that plan ends. A plan is itself a
        sign of life of its producer, so it renews the lease too. ``stamp``: when its producer
        made it (``Plan.stamp``; unknown: as if after every heartbeat). Returns whether it was
        queued; None when it was refused (the latest heartbeat, made after it, names another
        plan), leaving what plays as it was."""
        actions = np.asarray(actions, np.float32).reshape(-1, 2)
        new = ActivePlan(plan_id, actions, float(dt), float(start), float(stamp), float(start))
        with self._lock:
            if self._disowns(new, float(start)):
                self.disowned += 1
                return None
            self._seen.append(plan_id)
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
        self._plan = None if nxt is None else dataclasses.replace(nxt, start=end)

    def due(self, now: float) -> tuple[str, int, tuple[float, float]] | None:
        """(plan_id, step index, command) due at clock ``now`` or None when no step is due."""
        with self._lock:
            self._drop_disowned(now)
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

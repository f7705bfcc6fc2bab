"""When the next decision starts: planning while the robot drives, on purpose (issue 12).

A decision made while a plan runs must reach the bridge before that plan's last step ends, or the
robot stands still between plans. The lead L is how many steps of the running plan are still left
when the next decision starts (the selector then decides on observation ``end - L``):

    L = ceil(q(T_F + L) · (1 + margin · window / k) / dt) + margin_steps    (the least such L)

with q(w) the ``quantile`` (default 1: the slowest) of the last ``window`` decision wall times
(decision due → plan sent: the world model's wait for the observation, propose, EFE and
select), each scaled to ``w`` imagined steps per candidate from the ``T_F + P`` it imagined: a
decision made L steps ahead imagines the L-step rest of the running plan (the EFE ``prefix``)
before its T_F steps, so it costs more than one made from rest, and a lead measured on the one
must not be used for the other (scaling propose too over-estimates, on the safe side). The
bridge plays the new plan from where the running one ends (``Plan.after``).

The margin is wider while few times are known (k of the ``window``): robots that share services
and start together decide together, and a decision's time then depends on where in the batch it
falls, so the first one a robot sees may be the batch's fastest. Eight robots started at once
(``benchmarks/fleet.py``) got their only late plan so: the second decision of one robot took
1.1 s (propose 0.9 s, its place in the batch) on a lead set from its first, 0.45 s. It did not
make N = 8 safe: three runs had 0, 0 and 2 late plans in 64–68 (results/fleet-s12), each late one
a decision twice the slowest of its last ten (1.0–1.2 s against 0.5–0.6 s: where its proposal fell
in a batch of eight). Recording each decision as if it had also waited out one pass of each
service (its replies' ``infer_ms``) was tried beside it and gave 0, 1 and 1: not kept. A margin of
0.5 (was 0.25) and 2 margin steps (was 1) gave 0 late in 263 over four runs (results/fleet-s13).

In lockstep the bridge's clock stands still while no plan runs (``Observation.lockstep``), so a
decision costs the robot no time and L = 0: the next decision starts when the plan has ended, on
the observation it ended with, exactly as before. ``fixed`` (``--overlap K``) replaces the rule by
L = K on either clock (K = 0: the old default, which leaves the robot idle while it decides).

The lead covers one decision: one longer than a whole plan (T_a · dt) still leaves the robot idle
for the difference, since the next decision needs the plan before it to have started; the lead is
capped at ``cap`` (T_a), which then means: decide as soon as a plan starts.
"""

from __future__ import annotations

import collections
import math

import numpy as np
from pydantic import BaseModel, Field


class OverlapConfig(BaseModel):
    """The adaptive rule's numbers (the selector's ``lead``)."""

    # the slowest of the recent decisions: a late plan leaves the robot idle, a lead a few
    # steps longer only decides on a frame a little older. At q 0.9, 8 robots on one host
    # (benchmarks/fleet.py) left 1 plan in 65 late: p99 1.36 s against p50 0.33 s
    quantile: float = Field(default=1.0, gt=0.0, le=1.0)
    window: int = Field(default=10, ge=1)  # recent decisions the quantile is taken over
    # relative, for decisions slower than seen (× window / k while only k < window are seen):
    # in a shared batch a decision took 2× the slowest of its last ten (1.2 against 0.6 s);
    # 0.25 left 2 plans late in 265 at N = 8 (results/fleet-s12)
    margin: float = Field(default=0.5, ge=0.0)
    # the observation's way to the selector and the plan's to the bridge, one step each
    margin_steps: int = Field(default=2, ge=0)


class Overlap:
    """The lead, in plan steps, from the decision times seen (``record``), or ``fixed``."""

    def __init__(self, cfg: OverlapConfig, dt: float, fixed: int | None = None,
                 cap: int = 256) -> None:
        if fixed is not None and fixed < 0:
            raise ValueError(f"overlap must be >= 0 steps, got {fixed}")
        self.cfg, self.dt, self.fixed, self.cap = cfg, dt, fixed, cap
        self.times: collections.deque[tuple[float, int]] = collections.deque(maxlen=cfg.window)

    def record(self, seconds: float, work: int = 1) -> None:
        """One decision's wall time and the steps it imagined per candidate (T_F + prefix)."""
        self.times.append((float(seconds), max(1, int(work))))

    def expected_s(self, work: int = 1) -> float:
        """The decision time to plan for at ``work`` imagined steps (0 before any is seen)."""
        if not self.times:
            return 0.0
        scaled = [s * work / w for s, w in self.times]
        return float(np.quantile(np.asarray(scaled), self.cfg.quantile))

    def margin(self) -> float:
        """The relative margin: ``margin`` once the window is full, wider before (module doc)."""
        return self.cfg.margin * self.cfg.window / max(1, len(self.times))

    def lead(self, lockstep: bool, horizon: int = 1) -> int:
        """Steps of the running plan left when the next decision is due; ``horizon``: the
        candidates' T_F, to which the decision adds the lead as its prefix."""
        if self.fixed is not None:
            return self.fixed
        if lockstep:
            return 0
        lead = 0
        while True:  # the least fixed point: each step adds prefix work, so it only grows
            q = self.expected_s(horizon + lead) * (1.0 + self.margin())
            need = min(self.cap, math.ceil(q / self.dt - 1e-9) + self.cfg.margin_steps)
            if need <= lead:
                return lead
            lead = need

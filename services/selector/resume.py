"""Resuming a plan a fault cut (issue 23: plans again within 2 s of a service's return).

A fault upstream (a service or the router gone, a link cut, the selector frozen) stops the
robot: the bridge drops the plan (the dead-man, a producer's token lost) and the selector
replaces it by a zero step. When everything is back, the robot stands where the plan left it,
so the rest of that plan is still the plan the decision chose from there: an open-loop
unicycle sequence paused, not changed. Waiting for a fresh decision instead costs one whole
decision (1-15 s on a loaded 2-core host) with the robot idle. So the rest is sent at once, and
the next decision is made while it plays, as after any plan.

Only in real time (a lockstep evaluation has no faults, and its trials must not change), only a
plan cut by a fault (not by its own bump, ``stop_on_bump``, or the collision monitor: those
ended it for a reason), within ``RESUME_S`` of the cut, and only while the robot is where it
stopped: its odometry since the last observation of the plan within what the plan's next step
could have done before the stop cut it (the bridge plays steps at its control rate, so a step
may have run in part) plus ``MOVED_M`` / ``MOVED_RAD``. Pushed, lifted or driven by hand, the
rest no longer starts where it was planned from.
"""

from __future__ import annotations

import math

import numpy as np

RESUME_S = 10.0  # a cut older than this is not resumed: the scene may have changed
MOVED_M = 0.02
MOVED_RAD = 0.03
MIN_STEPS = 2  # fewer left than this: a decision is due anyway


def remainder(actions: np.ndarray | None, start: int | None, last_step: int | None,
              cut_age_s: float, at_cut: tuple[float, float, float] | None,
              now: tuple[float, float, float], dt: float = 0.2) -> np.ndarray | None:
    """The actions of a cut plan still to run, or None when it must not be resumed.

    ``start``: the step its first action began at; ``last_step``: the last observation that
    carried it (observation k ends step k-1 → k, so ``last_step - start`` actions ran);
    ``at_cut`` / ``now``: the odometry (x, y, yaw) then and now."""
    if actions is None or start is None or last_step is None or at_cut is None:
        return None
    if cut_age_s > RESUME_S:
        return None
    rest = actions[max(0, last_step - start):]
    if len(rest) < MIN_STEPS:
        return None
    v, w = (abs(float(c)) for c in rest[0])  # the step the cut came in, maybe run in part
    dx, dy = now[0] - at_cut[0], now[1] - at_cut[1]
    dyaw = math.remainder(now[2] - at_cut[2], 2 * math.pi)
    if math.hypot(dx, dy) > MOVED_M + v * dt or abs(dyaw) > MOVED_RAD + w * dt:
        return None
    return rest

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
stopped: on the plan's own path (``remainder``), within ``MOVED_M`` / ``MOVED_RAD``. Pushed,
lifted or driven by hand, the rest no longer starts where it was planned from.
"""

from __future__ import annotations

import math

import numpy as np

# a cut older than this is not resumed: the scene may have changed. A killed service is back
# in 15-17 s on a loaded 2-core host (imports and models: benchmarks/faults.py --busy 5)
RESUME_S = 30.0
MOVED_M = 0.02
MOVED_RAD = 0.03
MIN_STEPS = 2  # fewer left than this: a decision is due anyway


def _along(actions: np.ndarray, start: tuple[float, float, float], dt: float,
           sub: int = 4) -> np.ndarray:
    """(len(actions) * sub + 1, 3): the unicycle poses every dt / sub along ``actions`` from
    ``start`` (x, y, yaw)."""
    x, y, yaw = start
    out = [(x, y, yaw)]
    h = dt / sub
    for v, w in np.asarray(actions, np.float64):
        for _ in range(sub):
            x += v * h * math.cos(yaw + 0.5 * w * h)
            y += v * h * math.sin(yaw + 0.5 * w * h)
            yaw += w * h
            out.append((x, y, yaw))
    return np.asarray(out)


def remainder(actions: np.ndarray | None, start: int | None, last_step: int | None,
              cut_age_s: float, at_cut: tuple[float, float, float] | None,
              now: tuple[float, float, float], dt: float = 0.2) -> tuple[np.ndarray | None, str]:
    """The actions of a cut plan still to run, or (None, why it must not be resumed).

    ``start``: the step its first action began at; ``last_step``: the last observation that
    carried it (observation k ends step k-1 → k, so ``last_step - start`` actions ran);
    ``at_cut`` / ``now``: the odometry (x, y, yaw) then and now. After that observation the robot
    may have gone on along the plan before it stopped: a step in part (the bridge plays at its
    control rate), or up to the base's own timeout (0.5 s) when the bridge itself died. So the
    rest starts at the first step after the point of the plan nearest to ``now``, if that point
    is within ``MOVED_M`` / ``MOVED_RAD`` of it."""
    if actions is None or start is None or last_step is None or at_cut is None:
        return None, "it was not seen playing"
    if cut_age_s > RESUME_S:
        return None, f"cut {cut_age_s:.1f} s ago (resumed within {RESUME_S:g} s)"
    rest = actions[max(0, last_step - start):]
    sub = 4
    poses = _along(rest, at_cut, dt, sub)
    err_m = np.hypot(poses[:, 0] - now[0], poses[:, 1] - now[1])
    err_rad = np.abs(np.remainder(poses[:, 2] - now[2] + math.pi, 2 * math.pi) - math.pi)
    ok = (err_m <= MOVED_M) & (err_rad <= MOVED_RAD)
    if not ok.any():
        i = int(np.argmin(err_m / MOVED_M + err_rad / MOVED_RAD))
        return None, (f"the robot is {err_m[i]:.2f} m, {err_rad[i]:.2f} rad off the plan's "
                      f"path (pushed, lifted or driven)")
    i = int(np.flatnonzero(ok)[np.argmin((err_m / MOVED_M + err_rad / MOVED_RAD)[ok])])
    rest = rest[math.ceil(i / sub):]
    if len(rest) < MIN_STEPS:
        return None, f"{len(rest)} step(s) left"
    return rest, ""

"""Turn-then-drive candidates added to the policy's (``sampling.turns``; issue 22, beyond the
paper).

Stopped by the collision monitor a few centimetres short of an obstacle, the robot sees it close
up, and the diffusion policy, trained on roaming that seldom turns away from what it faces,
proposes driving at it again: every candidate is cut at its first steps and the trial runs out
(results/nav/range). A fixed repertoire gives the EFE a way out to weigh beside the proposals:
for each heading change θ, turn in place towards it at ``TURN_RATE``, then drive straight on at
``DRIVE_SPEED`` for the rest of the horizon. Every term of G judges them as it judges the
policy's candidates (the clearance the scan predicts, the bump and the goal view the outcome
model predicts); they win only where those say they are better.
"""

from __future__ import annotations

import math

import numpy as np

from aifnav.presets import DT, MAX_ANGULAR, MAX_LINEAR

TURN_RATE = 0.8 * MAX_ANGULAR  # rad/s, inside the limits the bridge enforces
DRIVE_SPEED = 0.5 * MAX_LINEAR  # m/s once turned: the policy's cruising pace, not its top


def turn_then_drive(past: np.ndarray, turns_deg, horizon: int, dt: float = DT) -> np.ndarray:
    """Candidates (K, 2 + horizon, 2) led by ``past`` (2, 2), a_{t−2} and a_{t−1} as every
    proposal is: for each θ of ``turns_deg`` (degrees, + to the left), turn in place by θ, the
    last step's rate trimmed so the turn ends on θ, then drive straight."""
    past = np.asarray(past, np.float32).reshape(2, 2)
    out = np.zeros((len(turns_deg), 2 + horizon, 2), np.float32)
    out[:, :2] = past
    for k, deg in enumerate(turns_deg):
        theta = math.radians(float(deg))
        steps = abs(theta) / (TURN_RATE * dt)
        full = min(int(steps), horizon)
        sign = math.copysign(1.0, theta)
        out[k, 2:2 + full, 1] = sign * TURN_RATE
        rest = 2 + full
        if full < horizon and steps > full:  # the part-step that ends the turn on θ
            out[k, rest, 1] = sign * TURN_RATE * (steps - full)
            rest += 1
        out[k, rest:, 0] = DRIVE_SPEED
    return out

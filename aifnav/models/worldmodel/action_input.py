"""How a velocity command enters the world model's transition (an option; the paper is silent).

The paper feeds a_{t-1} = (v, w) as it is. With v in [−0.1, 0.3] m/s and w in [−1, 1] rad/s the
linear velocity is a third of the angular one's scale and nearly always positive, so the
transition learns to ignore it (measured: imagined frames under "0.3 m/s forward" and "stop"
differed 10–20× less than real frames do). ``action_norm`` maps both to [−1, 1] with the robot's
fixed limits (:mod:`aifnav.presets`), the same range the policy's normaliser uses, so a checkpoint
needs no fitted statistics. Callers always pass raw velocities.
"""

from __future__ import annotations

import torch

from aifnav import presets

_LOW = (presets.MIN_LINEAR, -presets.MAX_ANGULAR)
_HIGH = (presets.MAX_LINEAR, presets.MAX_ANGULAR)


def action_input(action: torch.Tensor, normalise: bool) -> torch.Tensor:
    """(…, 2) raw (v, w) → what the transition reads: itself, or each dimension in [−1, 1]."""
    if not normalise:
        return action
    if not action.is_floating_point():  # integer limits would divide by zero
        action = action.float()
    low = action.new_tensor(_LOW)
    high = action.new_tensor(_HIGH)
    return 2.0 * (action - low) / (high - low) - 1.0

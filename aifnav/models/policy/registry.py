"""The policy interface and the registry of its implementations (DESIGN §1-2, STYLE 3).

Every policy answers ``propose(images, past_actions, num_candidates, seed, n) -> candidates``;
the service, the evaluator and the benchmark see nothing else. ``n`` (the inference iteration) is
only used by CEM, whose EFE scores need the precision schedule.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from aifnav.models.policy.actions import ProposeCall
from aifnav.models.policy.cem import CEMPolicy
from aifnav.models.policy.diffusion import DiffusionPolicy
from aifnav.models.policy.gsp import GaussianSamplingPolicy


@runtime_checkable
class Policy(Protocol):
    kind: str

    def propose(self, images, past_actions, num_candidates: int, seed: int | None = None,
                n: int = 0) -> np.ndarray:
        """images (2, H, W, 3) uint8 [o_{t-1}, o_t], past_actions (2, 2) [a_{t-2}, a_{t-1}]
        → candidates (C, 2 + T_F, 2) float32, the past actions first, inside velocity limits."""
        ...


def propose_batch(policy: Policy, calls: list[ProposeCall]) -> list[np.ndarray]:
    """Several robots' proposals: in one batched pass where the policy has one
    (``propose_batch``: diffusion, GSP), else one call after another (CEM, whose scorer asks
    each robot's world model in turn). Each result is what ``propose`` gives that call alone."""
    batched = getattr(policy, "propose_batch", None)
    if batched is not None:
        return batched(list(calls))
    return [policy.propose(*call) for call in calls]


POLICIES: dict[str, type] = {
    "diffusion": DiffusionPolicy,
    "gsp": GaussianSamplingPolicy,
    "cem": CEMPolicy,
}
TRAINABLE = ("diffusion", "gsp")

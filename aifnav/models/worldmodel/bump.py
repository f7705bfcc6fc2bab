"""The bump as a second observation modality, and the preference for not bumping (an option).

The paper's EFE has one preference, over the image (through f). Nothing in it sees a collision:
measured, 46–48 % of the diffusion candidates collide within the 32 executed steps, and EFE
picks them as often as the others. A TurtleBot 4 reports its bumper (``/hazard_detection``), and
the sim records the same event (``collision`` in the dataset: a contact began during step t), so
the bump is an observation o^b_t ∈ {0, 1} like the image.

- **Likelihood**: a head p(o^b_t = 1 | z_t) = σ(MLP([d^h, s^h, d^l, s^l])) on the state that
  step t led to, trained with the binary cross-entropy on the recorded flags (filtered states,
  and the open-loop ones when overshooting is on) — ``bump_head`` in the config.
- **Preference** C over it: p(o^b = 1 | C) = ε (``bump_preference``, 1 %). Its extrinsic term is
  the expected surprise under C, E_q[−log p(o^b | C)] = −p log ε − (1 − p) log(1 − ε) per
  imagined step, a risk term beside the image's. It enters G unscaled: the paper's precision
  schedule is the inverse variance of the Gaussian preference over f and does not apply to a
  categorical preference (``aifnav/models/efe.py``).

Off in the paper's preset; a model without the head answers no bump term and G is the paper's.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from aifnav.models.worldmodel.belief import Belief


def bump_logit(model, b: Belief) -> torch.Tensor:
    """log-odds of a bump on the step that led to each state, (…,)."""
    return model.bump_head(b.features()).squeeze(-1)


def bump_loss(model, b: Belief, target: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of the head against recorded flags (…,) in {0, 1} → (…,)."""
    return F.binary_cross_entropy_with_logits(bump_logit(model, b), target.to(b.d_l.dtype),
                                              reduction="none")


def expected_surprise(p, eps: float):
    """E[−log p(o^b | C)] of a bump with probability ``p`` (tensor or array, any shape) under
    the preference p(o^b = 1 | C) = ``eps``, nats."""
    return -p * math.log(eps) - (1.0 - p) * math.log1p(-eps)


def bump_probability(surprise, eps: float):
    """The p that :func:`expected_surprise` turned into ``surprise`` under ``eps`` (its inverse,
    linear in p), e.g. to read a logged term under another preference."""
    return (surprise + math.log1p(-eps)) / (math.log1p(-eps) - math.log(eps))


def bump_surprise(model, b: Belief) -> torch.Tensor:
    """Expected surprise of the bump modality under the preference C, (…,) nats."""
    return expected_surprise(torch.sigmoid(bump_logit(model, b)), model.cfg.bump_preference)

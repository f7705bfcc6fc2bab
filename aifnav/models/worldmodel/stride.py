"""Control steps ↔ model steps, for a world model with ``step_stride`` k > 1 (an option).

The robot acts and observes every DT; a strided world model steps every k·DT (trained on
``aifnav data stride`` data, see ``aifnav/data/stride.py``). Everything outside the world model
keeps counting control steps, so the conversion lives here, in three functions:

- :func:`chunk_actions`: a control-rate action sequence → the model's, the mean (v, w) of each k
  consecutive steps (how the training data was made); a last, shorter chunk is the mean of what
  it holds;
- :func:`to_control_steps`: per-model-step values (EFE terms, frames) → per control step, each
  control step taking the model step whose chunk holds its action, i.e. the first imagined state
  at or after it;
- :class:`StridedBelief`: the belief plus the actions executed since the last frame the model
  folded in. A frame is folded every k observations; a decision taken in between first imagines
  those executed actions (they lead the candidates' first chunk), so the imagined future starts
  at the robot's real present.

With k = 1 every function is the identity and the engine keeps the bare ``Belief``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from aifnav.models.worldmodel.belief import Belief


def stride_of(model) -> int:
    return int(getattr(model.cfg, "step_stride", 1))


def chunk_actions(actions: torch.Tensor, k: int, lead: torch.Tensor | None = None
                  ) -> torch.Tensor:
    """(…, T, 2) control-rate actions, optionally led by ``lead`` (r, 2) already executed ones,
    → (…, ceil((r + T) / k), 2) chunk means."""
    if lead is not None and len(lead):
        lead = lead.to(actions).expand(*actions.shape[:-2], *lead.shape)
        actions = torch.cat([lead, actions], dim=-2)
    if k == 1:
        return actions
    t = actions.shape[-2]
    full = t // k * k
    parts = [actions[..., :full, :].unflatten(-2, (t // k, k)).mean(-2)]
    if full < t:
        parts.append(actions[..., full:, :].mean(-2, keepdim=True))
    return torch.cat(parts, dim=-2)


def to_control_steps(values: torch.Tensor, k: int, steps: int, lead: int = 0,
                     dim: int = 1) -> torch.Tensor:
    """Per-model-step ``values`` along ``dim`` → ``steps`` control steps: control step s (its
    action a_{t+s}) takes model step (s + lead) // k."""
    if k == 1 and lead == 0:
        return values
    idx = (torch.arange(steps, device=values.device) + lead) // k
    return values.index_select(dim, idx)


class StridedBelief(NamedTuple):
    """A strided model's belief between two folded frames."""

    belief: Belief  # the posterior after the last folded frame (batch 1)
    pending: tuple[tuple[float, float], ...] = ()  # actions executed since it
    started: bool = False  # a first frame has been folded

    def lead(self, device=None) -> torch.Tensor:
        """The pending actions (r, 2)."""
        return torch.tensor(self.pending, dtype=torch.float32, device=device).view(-1, 2)


def observe_strided(model, sb: StridedBelief, action_prev, image: torch.Tensor,
                    fold) -> StridedBelief:
    """Fold o_t into ``sb`` if k actions have passed since the last folded frame (or none was
    folded yet); otherwise only remember a_{t−1}. ``fold(belief, action (1, 2), image)`` is the
    model's filtering step."""
    k = stride_of(model)
    if not sb.started:
        zero = torch.zeros(1, 2, dtype=torch.float32, device=image.device)
        return StridedBelief(fold(sb.belief, zero, image), (), True)
    pending = (*sb.pending, (float(action_prev[0]), float(action_prev[1])))
    if len(pending) < k:
        return sb._replace(pending=pending)
    mean = torch.tensor(pending, dtype=torch.float32, device=image.device).mean(0, keepdim=True)
    return StridedBelief(fold(sb.belief, mean, image), (), True)

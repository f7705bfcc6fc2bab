"""The MTRSSM's open-loop imagined step, laid out for inference (the ``higher-kl`` rollout).

Every step of the ``higher-kl`` EFE rollout (``imagine.py``) is steps (1)–(4) of Fig. 4 and
ŝ^l ~ p^l on a batch of n·M·N rows (32 at the cpu preset): about a hundred tiny ops, which on
the CPU cost their dispatch more than their sums (``model.predict`` + ``sample_st``: 1.6 ms a
step, one thread). :class:`OpenLoop` computes the same sums from the model's own modules (no
copies: a model trained further is read as it is) with less around them (1.0 ms a step; with
two threads on a loaded machine, where each op that starts an OpenMP team waits for a core,
fewer such ops a step halved the rollout; ``benchmarks/decision.py``, "default, predict"):

- the MTRNN cells and MLP heads as functional calls, in place where a value is read once, their
  constants as 0-d tensors of the weights' dtype (a Python float is wrapped anew by every op:
  12 µs in place of 5, one thread; the same float32 product, as the op casts it so);
- sampling without the straight-through term, which is exactly 0 where no gradient is taken:
  the inverse CDF's class by one ``searchsorted`` (the first class whose cdf reaches the
  uniform, i.e. the count of classes below it, as ``sample_st`` counts), its one-hot row by one
  table lookup (the table's extra last row is ``sample_st``'s clamp to the last class);
- p^h and the slow level's KL, which no later step reads, once after the rollout over all its
  steps (:meth:`OpenLoop.kl_h`).

Equal to ``model.predict`` → ``sample_st`` → ``kl_categorical`` up to float rounding (the same
kernels on the same values: bit for bit on this CPU; ``tests/test_imagine_fast.py``).
Inference only: its samples carry no gradient.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from aifnav.models.worldmodel.belief import Belief, kl_categorical


def _mlp(head: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``mtrssm.mlp``'s Linear → LayerNorm → SiLU → Linear, without the modules' dispatch."""
    first, norm, _, last = head
    h = F.layer_norm(F.linear(x, first.weight, first.bias), norm.normalized_shape, norm.weight,
                     norm.bias, norm.eps)
    return F.linear(F.silu(h, inplace=True), last.weight, last.bias)


def _cell(cell: nn.Module, alpha: tuple[torch.Tensor, torch.Tensor], x: torch.Tensor,
          u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``MTRNNCell``: u' = (1 − α) u + α (W x + b), d' = tanh(u'); ``alpha`` = (α, 1 − α)."""
    u = F.linear(x, cell.lin.weight, cell.lin.bias).mul_(alpha[0]).add_(u * alpha[1])
    return u, torch.tanh(u)


class OpenLoop:
    """Steps (1)–(4) and ŝ^l ~ p^l of one open-loop imagined step of ``model`` (an MTRSSM),
    from pre-drawn uniforms; p^h and KL[q^h ‖ p^h] later, for all steps at once."""

    def __init__(self, model: nn.Module) -> None:
        self.model = model
        (_, self.kh), (_, self.kl) = model.cfg.s_h, model.cfg.s_l
        p = next(model.parameters())
        const = lambda v: torch.tensor(v, dtype=p.dtype, device=p.device)  # noqa: E731
        self.alpha_h, self.alpha_l = ((const(c.alpha), const(1.0 - c.alpha))
                                      for c in (model.f_h, model.f_l))
        unimix = model.cfg.unimix  # probs_from_logits' mix, (1 − unimix, unimix / K)
        self.mix = {k: (const(1.0 - unimix), const(unimix / k)) if unimix > 0 else None
                    for k in (self.kh, self.kl)}
        # the one-hot of each class, the last once more for a uniform past the cdf's end
        self.hot_h, self.hot_l = (torch.eye(k, dtype=p.dtype, device=p.device)[
            torch.arange(k + 1, device=p.device).clamp_max(k - 1)] for k in (self.kh, self.kl))

    def _probs(self, logits: torch.Tensor, classes: int) -> torch.Tensor:
        """``belief.probs_from_logits``."""
        p = torch.softmax(logits.unflatten(-1, (-1, classes)), -1)
        mix = self.mix[classes]
        return p if mix is None else p.mul_(mix[0]).add_(mix[1])

    @staticmethod
    def _sample(probs: torch.Tensor, u: torch.Tensor, hot: torch.Tensor) -> torch.Tensor:
        """``belief.sample_st`` forward: probs (B, G, K), uniforms (B, G, 1) → (B, G·K)."""
        idx = torch.searchsorted(probs.cumsum(-1), u)
        return F.embedding(idx.squeeze(-1), hot).flatten(-2)

    def step(self, b: Belief, a: torch.Tensor, u_h: torch.Tensor, u_l: torch.Tensor
             ) -> tuple[Belief, torch.Tensor]:
        """b: the belief of step τ − 1; a (B, Da) = ``action_input`` of a_{τ−1}; u_h (B, Gh, 1),
        u_l (B, Gl, 1) the uniforms of s^h_τ and ŝ^l_τ. → the imagined belief of step τ and
        q^h(s^h_τ) (B, Gh, Kh), which :meth:`kl_h` reads."""
        m = self.model
        u_h_new, d_h = _cell(m.f_h, self.alpha_h, torch.cat([b.d_h, b.s_h], -1), b.u_h)   # (1)
        post_h = self._probs(_mlp(m.post_h, torch.cat([d_h, b.d_l, b.s_l], -1)), self.kh)
        s_h = self._sample(post_h, u_h, self.hot_h)                                        # (2)
        u_l_new, d_l = _cell(m.f_l, self.alpha_l, torch.cat([b.d_l, b.s_l, s_h, a], -1),
                             b.u_l)                                                        # (3)
        prior_l = self._probs(_mlp(m.prior_l, d_l), self.kl)                               # (4)
        return Belief(d_h, s_h, d_l, self._sample(prior_l, u_l, self.hot_l), u_h_new,
                      u_l_new), post_h

    def kl_h(self, d_h: torch.Tensor, post_h: torch.Tensor) -> torch.Tensor:
        """KL[q^h ‖ p^h(s^h | d^h)] of (…, Dh) slow states and their (…, Gh, Kh) posteriors."""
        return kl_categorical(post_h, self._probs(_mlp(self.model.prior_h, d_h), self.kh))

"""Admission by cost (issue 23): the world model takes only the requests it can finish in time.

The protocol's caps bound what any method may ask (``MAX_EFE_ROLLOUT_STEPS``: 131,072 rollout
steps, CEM at the paper's sizes), not what this method's world model can afford: at the cpu
preset a request at that cap took minutes and a gigabyte while no robot got a plan. So a request
is priced in imagined steps, what the rollout computes (:func:`cost`), and admitted against the
method's own decision (:func:`budget_of`):

- its cost at most ``REQUEST_FACTOR`` × the decision's, and its rollouts side by side (the
  activations' size, i.e. memory) at most the decision's;
- a robot's admitted, unanswered requests at most ``QUEUE_FACTOR`` × the decision's cost in all,
  so each one finishes within about 2× the method's decision time, however many arrive.

Everything else is refused at once with an error that names the cost and the budget.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from aifnav import method, presets, protocol

# The selector imagines the rest of the running plan before the candidates (EfeRequest.prefix);
# that rest is at most planning.execute ≤ T_F steps, so the method's largest request costs at
# most 2× its decision without a prefix.
REQUEST_FACTOR = 2
# A robot's queue: its decision and one more (one it gave up on, or CEM's beside the
# selector's), so the last admitted waits one decision at most and finishes within 2× its time.
QUEUE_FACTOR = 2


def cost(req: protocol.EfeRequest) -> int:
    """Imagined steps of ``req``: each candidate's M × N rollouts step through the prefix, then
    its T_F steps (``Engine._job`` expands the prefix per candidate)."""
    n, t_f = req.candidates.shape[:2]
    p = 0 if req.prefix is None else len(req.prefix)
    return n * (p + t_f) * req.M * req.N


def _sizes(req: protocol.EfeRequest) -> str:
    n, t_f = req.candidates.shape[:2]
    p = 0 if req.prefix is None else len(req.prefix)
    return f"{n} candidates × ({p} + {t_f}) steps × {req.M}×{req.N} samples"


@dataclass(frozen=True)
class Budget:
    """What one decision of the method costs, and what a request and a robot's queue may."""

    decision: int  # imagined steps of the method's decision (the most it asks in one request)
    width: int  # its rollouts side by side (candidates × M × N)
    label: str  # how the decision is made up, for the errors

    @property
    def request(self) -> int:
        return REQUEST_FACTOR * self.decision

    @property
    def queue(self) -> int:
        return QUEUE_FACTOR * self.decision

    def refusal(self, req: protocol.EfeRequest) -> str | None:
        """Why ``req`` alone is over the budget, or None."""
        c, width = cost(req), len(req.candidates) * req.M * req.N
        if c > self.request:
            return (f"EfeRequest: cost {c} imagined steps ({_sizes(req)}) exceeds the admission "
                    f"budget {self.request} ({REQUEST_FACTOR} × the method's decision: "
                    f"{self.label})")
        if width > self.width:
            return (f"EfeRequest: {width} rollouts side by side ({len(req.candidates)} candidates "
                    f"× {req.M}×{req.N} samples) exceed the admission budget {self.width} (the "
                    f"method's decision: {self.label})")
        return None


def budget_of(cfg: method.MethodConfig, models: str | Path | None = None) -> Budget:
    """The budget of ``cfg``'s decision: its candidates (and turns) × T_F × M × N (the sampling
    section, which the world model takes flags of), or, with a CEM policy, one of CEM's
    iterations (its samples, each scored by the world model) where that asks more; the policy
    kind is the method's own, as the method file every service reads names it. ``models``:
    where a CEM folder resolves."""
    s = cfg.sampling
    n, steps, who = s.candidates + len(s.turns), presets.T_F, f"{s.candidates} candidates"
    if s.turns:  # the selector's turn-then-drive escapes are scored beside the proposals
        who += f" + {len(s.turns)} turns"
    if cfg.policy.kind == "cem":
        cem = _cem_config(cfg, models)
        if cem.samples * cem.future_steps > n * steps:
            n, steps, who = cem.samples, cem.future_steps, f"CEM's {cem.samples} samples"
    return Budget(decision=n * steps * s.M * s.N, width=n * s.M * s.N,
                  label=f"{who} × {steps} steps × {s.M}×{s.N} samples")


def _cem_config(cfg: method.MethodConfig, models):
    """CEM's sampler sizes as the policy service reads them (its preset's, or its folder's)."""
    from aifnav.models.policy.config import CEMConfig, model_config

    if cfg.policy.checkpoint and models is not None:
        from aifnav.models import checkpoint

        folder = method.checkpoint_dir(models, cfg.policy.checkpoint)
        return CEMConfig.model_validate(checkpoint.read_meta(folder)["model"])
    return model_config("cem", cfg.preset)


def default_budget() -> Budget:
    """The default method's (what a service built without a method serves)."""
    return budget_of(method.resolve(method.DEFAULT_METHOD, method.DEFAULT_PRESET))

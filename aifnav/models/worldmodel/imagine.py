"""EFE terms by latent imagination (Section III-E, eq. EFE_sample, Fig. 4).

From the current belief every candidate is rolled forward T_F steps, all candidates × M × N rollouts
in ONE batch (B = n·M·N, rollout order (i, m, j), j fastest); only time is a Python loop. Each step:

    (1) d^h_τ          MTRNN update
    (2) s^h_τ ~ q^h(s^h | d^h_τ, z^l_{τ-1})                      M samples
    (3) d^l_τ          MTRNN update with candidate action a_{τ-1}
    (4) ŝ^l_τ ~ p^l(s^l | d^l_τ)                                 N samples per s^h
    (5) ô_τ = decoder(z^h_τ, d^l_τ, ŝ^l_τ)
    (6) q^l(s^l | d^l_τ, e(ô_τ)) from the re-encoded ô_τ
        epistemic = KL[q^l ‖ p^l],  extrinsic = MSE(f(ô_τ), f(o_g))
        propagate with s^l_τ ~ q^l.

Reading of "M × N": at every step, rollout (i, m, j) draws its own samples, but from noise that is
*shared*: the higher-level uniforms are indexed (τ, m) — the N rollouts of one m use the same
higher noise, so at τ = 1 (where they share the belief) they hold exactly the same s^h and the
batch is literally M higher samples × N lower samples each; later they stay coupled through the
common noise while their states diverge. The lower-level uniforms are indexed (τ, m, j). All noise
is common across candidates (common random numbers): candidates are compared under identical
sampling noise, so differences in G come from the actions, not from luck (two equal candidates get
equal EFE). Sampling is by inverse CDF from these uniforms (``belief.sample_st``), which is what
lets a per-candidate, per-sample loop reproduce the batch exactly (tests/test_imagine.py).

``epistemic = "higher-kl"`` (a named option of the method, ``efe.epistemic``; issues 21, 24):
the epistemic value of step τ is the slow level's KL[q^h(s^h | d^h_τ, z^l_{τ-1}) ‖ p^h(s^h |
d^h_τ)], what the fast state the candidate leads to says about the place variable beyond its own
prior, and the rollout is open loop (ŝ^l ~ p^l propagated, as ``belief.imagine_step``): steps (5)
and (6) are not computed, so no frame is decoded unless the extrinsic term reads f(ô). The
paper's term (``"lower-kl"``) needs decode → re-encode at every step: at the cpu preset nearly
all of a decision (``results/decision``).

With ``extrinsic_source = "head"`` (an option, ``overshoot.py``) the extrinsic term reads the
feature head of the imagined state, MSE(head(z_τ), f(o_g)), instead of f(ô_τ); the epistemic term
is unchanged. For a one-level RSSM, steps (1)–(2) do not exist; the higher noise is zero-width
and ignored.
The imagined image is clamped to [0, 1] before it is re-encoded and fed to f, as a real camera
image would be.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from aifnav.models.worldmodel.action_input import action_input
from aifnav.models.worldmodel.belief import Belief, kl_categorical, sample_st
from aifnav.models.worldmodel.bump import bump_surprise
from aifnav.models.worldmodel.chain import ChainFn, plain_chain
from aifnav.models.worldmodel.open_loop import OpenLoop

# the epistemic values a rollout computes (method.EfeSection.epistemic)
EPISTEMIC = ("lower-kl", "higher-kl")


def check_epistemic(model, epistemic: str) -> None:
    """Raise unless ``model`` can compute the epistemic value ``epistemic``."""
    if epistemic not in EPISTEMIC:
        raise ValueError(f"epistemic must be one of {EPISTEMIC}, got {epistemic!r}")
    if epistemic == "higher-kl" and not hasattr(model, "f_h"):
        raise ValueError(f"epistemic 'higher-kl' is the slow level's KL: world model "
                         f"{model.cfg.kind!r} has one level (use mtrssm)")


class EFENoise(NamedTuple):
    """Uniform noise of one EFE call; see the module docstring for the indexing."""

    h: torch.Tensor  # (T, M, Gh)      higher posterior sample (2)
    prior: torch.Tensor  # (T, M, N, Gl)  lower prior sample (4)
    post: torch.Tensor  # (T, M, N, Gl)   lower posterior sample (6)


def _groups(model) -> tuple[int, int]:
    gh = model.cfg.s_h[0] if hasattr(model, "f_h") else 0
    return gh, model.cfg.s_l[0]


def draw_noise(model, steps: int, m: int, n: int, generator: torch.Generator | None = None,
               dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
               ) -> EFENoise:
    """Uniforms drawn on the generator's device (a CUDA generator draws on the GPU), in the
    order h, prior, post, then moved to ``device``."""
    gh, gl = _groups(model)
    kw = {"generator": generator, "dtype": dtype,
          "device": generator.device if generator is not None else device}
    noise = EFENoise(torch.rand(steps, m, gh, **kw), torch.rand(steps, m, n, gl, **kw),
                     torch.rand(steps, m, n, gl, **kw))
    return EFENoise(*(x.to(device) for x in noise))


class EfeJob(NamedTuple):
    """One request of a batched EFE call: its own belief, candidates, goal and samples."""

    belief: Belief  # batch 1
    candidates: torch.Tensor  # (n, T, 2)
    goal_feature: torch.Tensor  # (D,)
    M: int
    N: int
    noise: EFENoise  # drawn for this job alone (draw_noise with its T, M, N)


def _check_job(model, job: EfeJob) -> None:
    if job.belief.batch != 1:
        raise ValueError(f"belief must have batch 1 (the robot's current belief), "
                         f"got {job.belief.batch}")
    c = job.candidates
    if c.dim() != 3 or c.shape[-1] != model.cfg.action_dim:
        raise ValueError(f"candidates must be (n, T_F, {model.cfg.action_dim}), "
                         f"got {tuple(c.shape)}")
    if job.M < 1 or job.N < 1:
        raise ValueError(f"M and N must be >= 1, got M={job.M}, N={job.N}")


@torch.no_grad()
def efe_terms(model, feature, belief: Belief, candidates: torch.Tensor,
              goal_feature: torch.Tensor, M: int, N: int,
              generator: torch.Generator | None = None, noise: EFENoise | None = None,
              with_bump: bool = False, epistemic: str = "lower-kl") -> tuple[torch.Tensor, ...]:
    """Epistemic and extrinsic terms of eq. EFE_sample, averaged over the M × N samples.

    belief: batch 1, the posterior after o_t; candidates (n, T_F, 2) future actions,
    candidates[:, k] = a_{t+k}, which leads to imagined step k + 1 (o_{t+k+1});
    goal_feature (D,) = f(o_g).
    Returns (epistemic (n, T_F), extrinsic (n, T_F)); ``with_bump`` adds a third, the bump
    modality's expected surprise under its preference (n, T_F) (``bump.py``), or None for a model
    without a bump head. ``epistemic``: one of :data:`EPISTEMIC` (the module docstring).
    """
    job = EfeJob(belief, candidates, goal_feature, M, N, noise)
    _check_job(model, job)
    if noise is None:
        noise = draw_noise(model, candidates.shape[1], M, N, generator, belief.d_l.dtype,
                           belief.d_l.device)
    out = efe_terms_batch(model, feature, [job._replace(noise=noise)], with_bump,
                          epistemic=epistemic)[0]
    return out if with_bump else out[:2]


def _rows(u: torch.Tensor, n: int, m: int, k: int) -> torch.Tensor:
    """Noise (T, m, k or 1, g) of one job → (T, n·m·k, g) in rollout order (i, m, j): every
    candidate i gets the same noise (common random numbers), a size-1 axis is shared by all k."""
    t, g = u.shape[0], u.shape[-1]
    return u.view(t, 1, m, u.shape[2], g).expand(t, n, m, k, g).reshape(t, n * m * k, g)


@torch.no_grad()
def efe_terms_batch(model, feature, jobs: list[EfeJob], with_bump: bool = True,
                    with_extrinsic: bool = True, chain: ChainFn | None = None,
                    keep: list[list[int]] | None = None, epistemic: str = "lower-kl",
                    lean: bool = True) -> list[tuple[torch.Tensor, ...]]:
    """The EFE terms of several requests (several robots) in one batched rollout.

    Every job keeps its own belief, goal, M × N and noise, so each result equals
    :func:`efe_terms` of that job alone (up to float rounding of a larger batch). Jobs may
    differ in T: they are stacked longest first, and at step τ only the rows of the jobs still
    running (a prefix of the batch) are stepped, so no padded step is computed.
    Returns, in the order given, (epistemic (n, T), extrinsic (n, T), bump (n, T) or None;
    None also when not ``with_bump``). ``with_extrinsic`` False: the extrinsic term is not
    computed (zeros), for a caller that reads it elsewhere (the outcome model). ``chain``: what
    computes steps (5)–(6), e(ô_τ) and f(ô_τ) (``chain.py``; the engine passes its ``Chain``),
    the modules one by one when None. ``keep`` (one list per job, [] none): the rollout steps
    whose imagined frames ô_τ (5) to return, of each candidate's first sample (m = 0, j = 0);
    each result then has a fourth element, (n, len(keep[i]), 3, H, W) in [0, 1]. The frames
    are decoded again for those rows by ``model.decode`` (a view's frames, not a term: equal to
    the chain's ô up to float rounding, and only n rows at len(keep) steps). ``epistemic``: one
    of :data:`EPISTEMIC` (the module docstring). ``lean`` (default): the open-loop
    (``higher-kl``) rollout's latent steps by :class:`open_loop.OpenLoop` (the same sums, less
    work around them); False: ``model.predict`` step by step, the reference.
    """
    check_epistemic(model, epistemic)
    if not jobs:
        return []
    for job in jobs:
        _check_job(model, job)
    order = sorted(range(len(jobs)), key=lambda i: -jobs[i].candidates.shape[1])
    first = jobs[order[0]].belief.d_l
    dtype, device = first.dtype, first.device
    steps = jobs[order[0]].candidates.shape[1]
    sizes = [jobs[i].candidates.shape[0] * jobs[i].M * jobs[i].N for i in order]
    bounds = [0, *torch.tensor(sizes).cumsum(0).tolist()]
    batch = bounds[-1]
    gh, gl = _groups(model)
    # the per-step noise and actions of every row, zero past a job's end (never read there)
    u_h = torch.zeros(steps, batch, gh, dtype=dtype, device=device)
    u_prior = torch.zeros(steps, batch, gl, dtype=dtype, device=device)
    u_post = torch.zeros(steps, batch, gl, dtype=dtype, device=device)
    acts = torch.zeros(batch, steps, model.cfg.action_dim, dtype=dtype, device=device)
    goal = torch.empty(batch, jobs[0].goal_feature.numel(), dtype=dtype, device=device)
    for k, i in enumerate(order):
        job, lo, hi = jobs[i], bounds[k], bounds[k + 1]
        n, t = job.candidates.shape[:2]
        noise = EFENoise(*(x.to(device, dtype) for x in job.noise))
        u_h[:t, lo:hi] = _rows(noise.h.unsqueeze(2), n, job.M, job.N)  # shared by the N
        u_prior[:t, lo:hi] = _rows(noise.prior, n, job.M, job.N)
        u_post[:t, lo:hi] = _rows(noise.post, n, job.M, job.N)
        acts[lo:hi, :t] = job.candidates.to(device, dtype).repeat_interleave(job.M * job.N, 0)
        goal[lo:hi] = job.goal_feature.to(device, dtype).view(1, -1)
    ends = [jobs[i].candidates.shape[1] for i in order]
    # rows stepped at t: the jobs with T > t, which come first
    active = [bounds[sum(1 for e in ends if e > t)] for t in range(steps)]
    b = Belief(*(torch.cat([jobs[i].belief.repeat(s)[f] for i, s in zip(order, sizes,
                                                                          strict=True)])
                 for f in range(len(Belief._fields))))
    from_head = model.cfg.extrinsic_source == "head"
    chain = chain or plain_chain(model, feature)
    decoded_f = with_extrinsic and not from_head
    closed = epistemic == "lower-kl"  # the rollout filters its own imagined frames
    needs = () if closed else ("prior_h",)  # of predict()'s extras, what this rollout reads
    bumps = model.bump_head is not None and with_bump
    per_row = torch.zeros(3 if bumps else 2, batch, steps, dtype=dtype, device=device)
    if keep is not None and len(keep) != len(jobs):
        raise ValueError(f"keep must hold one list per job ({len(jobs)}), got {len(keep)}")
    kept: dict[int, list[torch.Tensor | None]] = {}
    for i in range(len(jobs)) if keep is not None else ():
        bad = [s for s in keep[i] if not 0 <= s < jobs[i].candidates.shape[1]]
        if bad:
            raise ValueError(f"keep[{i}]: steps {bad} outside the rollout's "
                             f"{jobs[i].candidates.shape[1]}")
        kept[i] = [None] * len(keep[i])
    fast = OpenLoop(model) if lean and not closed else None
    if fast is not None:  # what its steps read, one view a step; what kl_h reads after them
        d_hs = torch.zeros(steps, batch, b.d_h.shape[1], dtype=dtype, device=device)
        post_hs = torch.full((steps, batch, *model.cfg.s_h), 1.0 / model.cfg.s_h[1],
                             dtype=dtype, device=device)  # finite past a job's end (unread)
        per_step = list(zip(action_input(acts.transpose(0, 1), model.cfg.action_norm)
                            .contiguous(), u_h.unsqueeze(-1), u_prior.unsqueeze(-1), d_hs,
                            post_hs, strict=True))
    for t in range(steps):
        r = active[t]
        if r < b.batch:
            b = b.index(slice(0, r))
        if fast is not None:                                                     # (1)–(4)
            a, u1, u2, d_h, post_h = (x if r == batch else x[:r] for x in per_step[t])
            imagined, q_h = fast.step(b, a, u1, u2)
            d_h.copy_(imagined.d_h)
            post_h.copy_(q_h)
        else:
            pred, prior_l, extra = model.predict(b, acts[:r, t], noise_h=u_h[t, :r],  # (1)–(4)
                                                 extras=needs)
            imagined = pred._replace(s_l=sample_st(prior_l, u_prior[t, :r]))
        if closed:
            embed, f_hat = chain(imagined, decoded_f)                            # (5)
            post_l = model.posterior(pred, embed)                                # (6)
            per_row[0, :r, t] = kl_categorical(post_l, prior_l)
        else:
            if fast is None:
                per_row[0, :r, t] = kl_categorical(extra["post_h"], extra["prior_h"])
            f_hat = chain(imagined, True)[1] if decoded_f else None
        if with_extrinsic:
            if from_head:
                f_hat = model.feature_head(imagined.features())
            per_row[1, :r, t] = feature.distance(f_hat, goal[:r])
        if bumps:
            per_row[2, :r, t] = bump_surprise(model, imagined)
        for k, i in enumerate(order if kept else ()):
            if i in kept and t in keep[i]:  # rows (c, 0, 0) of this job: c · M · N from its start
                job = jobs[i]
                rows = bounds[k] + torch.arange(job.candidates.shape[0],
                                                device=device) * (job.M * job.N)
                frame = model.decode(imagined.index(rows)).clamp(0.0, 1.0)
                for slot, s in enumerate(keep[i]):
                    if s == t:
                        kept[i][slot] = frame
        b = pred._replace(s_l=sample_st(post_l, u_post[t, :r])) if closed else imagined
    if fast is not None:
        per_row[0] = fast.kl_h(d_hs, post_hs).T
    out: list = [None] * len(jobs)
    for k, i in enumerate(order):
        job = jobs[i]
        n, t = job.candidates.shape[:2]
        terms = per_row[:, bounds[k]:bounds[k + 1], :t].reshape(-1, n, job.M * job.N, t)
        terms = terms.mean(2)
        out[i] = (terms[0], terms[1], terms[2] if bumps else None)
        if keep is not None:
            frames = kept.get(i) or []
            out[i] += (torch.stack(frames, 1) if frames else None,)
    return out

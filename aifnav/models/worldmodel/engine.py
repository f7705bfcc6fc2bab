"""The world model as the service uses it: numpy in, numpy out, one robot's belief per request
(several robots' requests in one batched rollout: ``Engine.efe_many``).

Images arrive as camera frames (240×320 RGB uint8) and are shrunk exactly as the dataset was
(``aifnav.data.dataset.resize``), so the service sees what training saw.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from aifnav import presets
from aifnav.data.dataset import resize
from aifnav.models.checkpoint import load_feature, load_outcome, load_world_model
from aifnav.models.memory import retain_freed_memory
from aifnav.models.worldmodel.belief import Belief
from aifnav.models.worldmodel.chain import Chain, bf16_chain
from aifnav.models.worldmodel.imagine import EPISTEMIC, EfeJob, draw_noise, efe_terms_batch
from aifnav.models.worldmodel.outcome import outcome_terms
from aifnav.models.worldmodel.stride import (
    StridedBelief,
    chunk_actions,
    observe_strided,
    stride_of,
    to_control_steps,
)


def image_tensor(rgb: np.ndarray, hw: tuple[int, int] = presets.WORLD_MODEL_HW,
                 device: torch.device | str = "cpu") -> torch.Tensor:
    """A camera/goal frame (H, W, 3) uint8 RGB → the models' input (1, 3, h, w) in [0, 1],
    shrunk by area averaging exactly as the dataset's frames were."""
    small = resize(rgb, hw)
    return (torch.from_numpy(np.ascontiguousarray(small)).to(device)
            .permute(2, 0, 1).unsqueeze(0).float().div_(255.0))


class EfeCall(NamedTuple):
    """One robot's EFE request as :meth:`Engine.efe` takes it."""

    belief: Belief | StridedBelief
    candidates: np.ndarray  # (n, T_F, 2)
    goal_feature: torch.Tensor  # (D,) f(o_g)
    M: int
    N: int
    seed: int | None
    prefix: np.ndarray | None = None  # (P, 2)
    # the camera frames of the belief's last two steps, oldest first: what an engine with an
    # outcome model reads the extrinsic and bump terms from (one frame stands for both)
    frames: list[np.ndarray] | None = None
    # > 0: also return this many imagined frames of each candidate (EfeRequest.imagined)
    imagined: int = 0


def imagined_steps(count: int, steps: int) -> list[int]:
    """``count`` control steps of a ``steps``-step horizon, evenly spaced and ending at its
    last: the frames a view shows of a candidate's imagination."""
    if not 0 < count <= steps:
        raise ValueError(f"imagined must be in [1, {steps}] (the horizon), got {count}")
    return [round((j + 1) * steps / count) - 1 for j in range(count)]


def pick_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available")
    return torch.device(device)


class Engine:
    """A trained world model + feature encoder f on one device.

    ``channels_last`` (default) stores the convolution weights NHWC, so the decode → re-encode →
    f chain of every imagined step runs in the layout oneDNN is fastest in (measured on this CPU:
    decode + encode + f of 32 rollouts 34 → 20 ms; equal to NCHW within 1e-8,
    ``benchmarks/decision.py``). Every call runs in ``torch.inference_mode``. ``chain`` (default)
    computes each imagined step's decode → re-encode (→ f) with :class:`chain.Chain` (the same
    sums, less work around them); False: the modules one by one. :meth:`load` (a service's
    start) also keeps freed memory in the process (``aifnav/models/memory.py``), so the
    rollout's per-step maps are not page-faulted in anew every step. ``bf16`` (an option, off):
    that chain autocast to bfloat16 (``chain.bf16_chain``), which changes the numbers.
    ``epistemic``: the rollout's epistemic value (``imagine.EPISTEMIC``, the method's
    ``efe.epistemic``); None: none is computed, for a method whose G has no epistemic term and
    whose extrinsic and bump terms the outcome model answers (the rollout is then skipped, its
    epistemic values returned as zeros, unless a call asks for imagined frames). ``lean``
    (default): the ``higher-kl`` rollout's latent steps by ``open_loop.OpenLoop`` (the same
    numbers, less work around them); False: ``model.predict`` step by step.
    """

    def __init__(self, model: torch.nn.Module, feature: torch.nn.Module,
                 device: torch.device, channels_last: bool = True,
                 outcome: torch.nn.Module | None = None, chain: bool = True,
                 bf16: bool = False, epistemic: str | None = "lower-kl",
                 lean: bool = True) -> None:
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        self.model = model.to(device, memory_format=fmt).eval()
        self.feature_net = feature.to(device, memory_format=fmt).eval()
        self.chain = Chain(self.model, self.feature_net) if chain else None
        if bf16:
            if self.chain is None:
                raise ValueError("bf16 autocasts the engine's chain: it needs chain=True")
            self.chain = bf16_chain(self.chain, device.type)
        self.device = device
        self.kind = model.cfg.kind
        self.hw = tuple(model.cfg.image_hw)
        self.stride = stride_of(model)  # control steps per model step (stride.py)
        # the outcome model (outcome.py, an option): when set, the extrinsic and bump terms are
        # read from it and the world model answers the epistemic term
        self.outcome = None if outcome is None else outcome.to(device).eval()
        if epistemic is None and self.outcome is None:
            raise ValueError("epistemic None needs an outcome model: without one the rollout "
                             "answers the extrinsic term")
        if epistemic is not None and epistemic not in EPISTEMIC:
            raise ValueError(f"epistemic must be one of {EPISTEMIC} or None, got {epistemic!r}")
        self.epistemic = epistemic
        self.lean = lean

    @classmethod
    def load(cls, checkpoint: str | Path, feature: str | Path, device: str = "auto",
             threads: int = 0, outcome: str | Path | None = None, bf16: bool = False,
             bump_preference: float | None = None,
             epistemic: str | None = "lower-kl") -> Engine:
        """``bump_preference``: p(bump | C) in place of the checkpoints' (the world model's bump
        head and the outcome model's): a preference of the agent, not a learned weight."""
        if threads > 0:
            torch.set_num_threads(threads)
        retain_freed_memory()
        dev = pick_device(device)
        f = load_feature(feature, str(dev))
        out = None
        if outcome is not None:
            out = load_outcome(outcome, str(dev))
            if out.cfg.feature_dim != f.cfg.out_dim:
                raise ValueError(f"outcome {outcome}: feature_dim {out.cfg.feature_dim} must be "
                                 f"f's out_dim {f.cfg.out_dim} ({feature})")
        model = load_world_model(checkpoint, str(dev))
        if bump_preference is not None:
            if not 0.0 < bump_preference < 1.0:
                raise ValueError(f"bump_preference must be in (0, 1), got {bump_preference}")
            for m in (model, out):
                if m is not None and hasattr(m.cfg, "bump_preference"):
                    m.cfg = m.cfg.model_copy(update={"bump_preference": bump_preference})
        return cls(model, f, dev, outcome=out, bf16=bf16, epistemic=epistemic)

    def _image(self, rgb: np.ndarray) -> torch.Tensor:
        return image_tensor(rgb, self.hw, self.device)

    def initial(self) -> Belief | StridedBelief:
        """The prior belief; a strided model's comes with its (empty) pending actions."""
        belief = self.model.initial(1)
        return belief if self.stride == 1 else StridedBelief(belief)

    @torch.inference_mode()
    def observe(self, belief: Belief | StridedBelief, action_prev, rgb: np.ndarray,
                seed: int | None = None) -> Belief | StridedBelief:
        """Fold o_t (with a_{t-1}) into the belief: the posterior filtering step (a strided
        model folds every ``stride``-th observation, with the mean of the actions between).
        ``seed``: the posterior sample s ~ q drawn from a generator seeded with it (the services
        pass ``episodes.observe_seed``, so a lockstep run repeats bit for bit); None: torch's
        own."""
        gen = None
        if seed is not None:
            gen = torch.Generator(device=self.device)
            gen.manual_seed(int(seed))

        def fold(b, a, image):
            return self.model.observe(b, a, image, gen)[0]

        if self.stride > 1:
            return observe_strided(self.model, belief, action_prev, self._image(rgb), fold)
        a = torch.tensor([action_prev], dtype=torch.float32, device=self.device)  # (1, 2)
        return fold(belief, a, self._image(rgb))

    @torch.inference_mode()
    def feature(self, rgb: np.ndarray) -> torch.Tensor:
        """f(o) of one camera frame. (D,)"""
        return self.feature_net(self._image(rgb))[0]

    @torch.inference_mode()
    def efe(self, belief, candidates: np.ndarray, goal_feature: torch.Tensor, M: int, N: int,
            seed: int | None, prefix: np.ndarray | None = None,
            frames: list[np.ndarray] | None = None, imagined: int = 0,
            with_bump: bool = False) -> tuple[np.ndarray, ...]:
        """Per-step epistemic and extrinsic terms of (n, T_F, 2) candidates → two (n, T_F).

        ``prefix`` (P, 2): actions executed before the candidates start (the rest of a running
        plan); every candidate imagines them first, and their steps are not returned.
        ``frames``: the belief's last two camera frames, which an outcome model reads.
        ``imagined``: also each candidate's imagined frames, last (:meth:`efe_many`); the
        parameters follow :class:`EfeCall`'s fields, so ``efe(*call)`` is that call alone.
        ``with_bump``: a third, the bump modality's term (n, T_F), None without a bump head.
        """
        call = EfeCall(belief, candidates, goal_feature, M, N, seed, prefix, frames, imagined)
        return self.efe_many([call], with_bump)[0]

    @torch.inference_mode()
    def efe_many(self, calls: list[EfeCall], with_bump: bool = False
                 ) -> list[tuple[np.ndarray, ...]]:
        """:meth:`efe` of several requests (several robots' beliefs) in one batched rollout
        (``imagine.efe_terms_batch``); each result equals that call alone up to float rounding.
        A call with ``imagined`` k > 0 gets one more element last: its candidates' imagined
        frames at :func:`imagined_steps` (n, k, h, w, 3) uint8 RGB."""
        jobs, spans = zip(*(self._job(c) for c in calls), strict=True) if calls else ((), ())
        keep = None
        if any(c.imagined for c in calls):  # the model steps those control steps fall in
            keep = [[(p + s + pending) // self.stride
                     for s in imagined_steps(c.imagined, steps)] if c.imagined else []
                    for c, (p, steps, pending) in zip(calls, spans, strict=True)]
        outcome = self.outcome is not None
        if outcome and any(not c.frames for c in calls):
            raise ValueError("EfeRequest: the outcome model needs an observation first, "
                             "got none this episode")
        if self.epistemic is None and keep is None:  # nothing of the rollout is read
            results = [(torch.zeros(j.candidates.shape[:2], device=self.device),) * 2 + (None,)
                       for j in jobs]
        else:
            # with an outcome model the world model answers the epistemic term only: its f and
            # bump passes would be thrown away
            results = efe_terms_batch(self.model, self.feature_net, list(jobs),
                                      with_bump=not outcome, with_extrinsic=not outcome,
                                      chain=self.chain, keep=keep,
                                      epistemic=self.epistemic or "lower-kl",
                                      lean=self.lean)
        out = []
        for call, terms, (p, steps, pending) in zip(calls, results, spans, strict=True):
            got = tuple(None if x is None else
                        to_control_steps(x, self.stride, p + steps, pending)[:, p:].cpu().numpy()
                        for x in terms[:3])
            if outcome:
                frames = call.frames[-2:] if len(call.frames) > 1 else call.frames * 2
                got = (got[0], *self.outcome_terms(frames, call.candidates, call.goal_feature,
                                                   call.prefix))
            got = got if with_bump else got[:2]
            if call.imagined:
                frames = terms[3].permute(0, 1, 3, 4, 2).mul(255.0).round()
                got += (frames.to(torch.uint8).cpu().numpy(),)
            out.append(got)
        return out

    def _job(self, call: EfeCall) -> tuple[EfeJob, tuple[int, int, int]]:
        """One call → its rollout job (own noise, prefix and a strided model's pending actions
        put first) and what maps the job's model steps back: (prefix P, T_F, pending)."""
        gen = torch.Generator(device=self.device)
        gen.manual_seed(int(call.seed) if call.seed is not None else int(torch.seed() % 2**63))
        cand = torch.as_tensor(call.candidates, dtype=torch.float32, device=self.device)
        n, steps = cand.shape[:2]
        lead = torch.zeros(0, 2, device=self.device)
        if call.prefix is not None and len(call.prefix):
            lead = torch.as_tensor(call.prefix, dtype=torch.float32,
                                   device=self.device).view(-1, 2)
        p = len(lead)
        pending, belief = 0, call.belief
        if self.stride > 1:  # imagine the executed-but-unfolded actions first, then the chunks
            done = belief.lead(self.device)
            pending, belief = len(done), belief.belief
            cand = chunk_actions(cand, self.stride, torch.cat([done, lead]))
        elif p:
            cand = torch.cat([lead.expand(n, p, 2), cand], dim=1)
        if cand.dim() != 3:
            raise ValueError(f"candidates must be (n, T_F, 2), got {tuple(cand.shape)}")
        noise = draw_noise(self.model, cand.shape[1], call.M, call.N, gen, belief.d_l.dtype,
                           self.device)
        return EfeJob(belief, cand, call.goal_feature, call.M, call.N, noise), (p, steps, pending)

    @torch.inference_mode()
    def outcome_terms(self, frames: list[np.ndarray], candidates: np.ndarray,
                      goal_feature: torch.Tensor, prefix: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Extrinsic and bump terms (n, T_F) from the outcome model: ``frames`` the two latest
        camera frames (oldest first), the rest as :meth:`efe` takes them."""
        if self.outcome is None:
            raise RuntimeError("this engine has no outcome model (Engine.load(outcome=...))")
        if len(frames) != 2:
            raise ValueError(f"frames must be the 2 latest camera frames, got {len(frames)}")
        hw = tuple(self.outcome.cfg.image_hw)
        x = torch.cat([image_tensor(f, hw, self.device) for f in frames])  # (2, 3, h, w)
        cand = torch.as_tensor(candidates, dtype=torch.float32, device=self.device)
        lead = None
        if prefix is not None and len(prefix):
            lead = torch.as_tensor(prefix, dtype=torch.float32, device=self.device).view(-1, 2)
        ext, bump = outcome_terms(self.outcome, self.feature_net, x, cand, goal_feature, lead)
        return ext.cpu().numpy(), bump.cpu().numpy()

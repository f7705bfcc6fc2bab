"""Steps (5)–(6) of an imagined step, decode → clamp → re-encode (→ f), laid out for inference.

Every step of the EFE rollout (``imagine.py``) decodes ô_τ, clamps it to [0, 1], re-encodes it
for q^l and, for the extrinsic term, reads f(ô_τ). :func:`plain_chain` is that, module by module;
:class:`Chain` (the engine's) computes the same sums from the trained modules' own weights,
arranged so the CPU does less around them:

- the decoder's 5×5 stride-5 transposed convolution touches every output pixel once: it is one
  matmul per seed pixel, written straight into the channels-last map;
- each pixel shuffle is one copy of contiguous runs: the convolution before it writes its output
  channels in (i, j, c) order rather than (c, i, j) (aten's channels-last pixel_shuffle of the
  32 × 32 × 30 × 40 map took 2.7 ms, this 0.6 ms, one thread);
- ô − 0.5, which e and f both start with, is computed once; SiLU, + 0.5 and the clamp run in
  place on maps no one reads again.

Equal to :func:`plain_chain` up to float rounding (``tests/test_chain.py``). Built once from a
model in eval mode; it holds its own copies of the reordered weights, so a model whose weights
change afterwards needs a new chain.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from aifnav.models.worldmodel.belief import Belief

# (imagined belief, also f?) → (e(ô) (B, E), f(ô) (B, D) or None)
ChainFn = Callable[[Belief, bool], tuple[torch.Tensor, torch.Tensor | None]]


def plain_chain(model, feature) -> ChainFn:
    """The paper's steps (5)–(6) as the modules compute them."""
    def run(imagined: Belief, with_feature: bool):
        o_hat = model.decode(imagined).clamp(0.0, 1.0)
        return model.encode(o_hat), (feature(o_hat) if with_feature else None)
    return run


def _shuffle_order(conv: nn.Conv2d, r: int) -> nn.Conv2d:
    """A copy of ``conv`` whose output channel c·r² + i·r + j moves to (i·r + j)·C + c."""
    c = conv.out_channels // (r * r)
    perm = torch.arange(conv.out_channels).view(c, r, r).permute(1, 2, 0).reshape(-1)
    out = copy.deepcopy(conv)
    with torch.no_grad():
        out.weight.copy_(conv.weight[perm])
        if conv.bias is not None:
            out.bias.copy_(conv.bias[perm])
    return out


def _shuffle(y: torch.Tensor, r: int) -> torch.Tensor:
    """pixel_shuffle of a map whose channels are in (i, j, c) order (see ``_shuffle_order``):
    (B, r²C, H, W) → (B, C, rH, rW), the result channels-last."""
    b, k, h, w = y.shape
    c = k // (r * r)
    nhwc = y.permute(0, 2, 3, 1).reshape(b, h, w, r, r * c)  # (b, h, w, i, (j, c))
    return nhwc.transpose(2, 3).reshape(b, r * h, r * w, c).permute(0, 3, 1, 2)


def _silu_convs(seq: nn.Sequential) -> list[nn.Conv2d]:
    """The convolutions of a [Conv2d, SiLU] × n stack (the encoders e and f)."""
    mods = list(seq)
    convs, acts = mods[0::2], mods[1::2]
    if (len(convs) != len(acts) or not all(isinstance(m, nn.Conv2d) for m in convs)
            or not all(isinstance(m, nn.SiLU) for m in acts)):
        raise ValueError(f"expected [Conv2d, SiLU] × n, got {[type(m).__name__ for m in mods]}")
    return convs


def _conv_silu(convs: list[nn.Conv2d], x: torch.Tensor) -> torch.Tensor:
    for conv in convs:
        x = F.silu(conv(x), inplace=True)
    return x


class Chain:
    """decode → clamp → e (→ f) of a world model's ``decoder``/``encoder`` and a feature encoder f,
    as :func:`plain_chain` computes it; call it as ``chain(imagined, with_feature)``."""

    def __init__(self, model, feature) -> None:
        d = model.decoder
        self.stem, self.seed = d.stem, d.seed_shape
        up = d.up0
        self.up_matmul = (up.kernel_size == up.stride and up.padding == (0, 0)
                          and up.output_padding == (0, 0) and up.groups == 1
                          and up.dilation == (1, 1))
        if self.up_matmul:  # (C0, C, kh, kw) → (C0, kh·kw·C), out channels last
            self.k = up.kernel_size
            self.up_w = up.weight.detach().permute(0, 2, 3, 1).reshape(up.in_channels, -1)
            self.up_w = self.up_w.contiguous()
            self.up_b = up.bias.detach().repeat(self.k[0] * self.k[1])
        self.up, self.blocks, self.out = up, d.blocks, d.out
        self.tail = self._tail(list(d.shuffle))
        self.enc, self.enc_convs = model.encoder, _silu_convs(model.encoder.conv)
        self.feature = feature
        self.f_convs = _silu_convs(feature.conv)

    @staticmethod
    def _tail(mods: list[nn.Module]) -> list[nn.Module | int | None]:
        """The decoder's [SiLU | Conv2d | PixelShuffle] tail as steps (a SiLU is None, a shuffle
        its factor); a convolution followed by a shuffle writes shuffle order."""
        steps: list[nn.Module | int | None] = []
        for i, m in enumerate(mods):
            nxt = mods[i + 1] if i + 1 < len(mods) else None
            if isinstance(m, nn.Conv2d):
                steps.append(_shuffle_order(m, nxt.upscale_factor)
                             if isinstance(nxt, nn.PixelShuffle) else m)
            elif isinstance(m, nn.PixelShuffle):
                steps.append(m.upscale_factor)
            elif isinstance(m, nn.SiLU):
                steps.append(None)
            else:
                raise ValueError(f"decoder tail: unexpected {type(m).__name__}")
        return steps

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """(B, F) → ô (B, 3, H, W), clamped to [0, 1], channels-last."""
        b = latent.shape[0]
        c0, sh, sw = self.seed
        x = self.stem(latent)
        if self.up_matmul:
            (kh, kw), c = self.k, self.up.out_channels
            x = torch.addmm(self.up_b, x.view(b, c0, sh * sw).transpose(1, 2).reshape(-1, c0),
                            self.up_w)  # (b·sh·sw, kh·kw·c)
            x = (x.view(b, sh, sw, kh, kw, c).permute(0, 1, 3, 2, 4, 5)
                 .reshape(b, sh * kh, sw * kw, c).permute(0, 3, 1, 2))
        else:
            x = self.up(x.view(b, c0, sh, sw))
        x = self.blocks(x)
        for step in self.tail:  # every map here is this call's own: SiLU in place
            if step is None:
                x = F.silu(x, inplace=True)
            elif isinstance(step, int):
                x = _shuffle(x, step)
            else:
                x = step(x)
        return self.out(x).add_(0.5).clamp_(0.0, 1.0)

    def __call__(self, imagined: Belief, with_feature: bool
                 ) -> tuple[torch.Tensor, torch.Tensor | None]:
        x = self.decode(imagined.features()).sub_(0.5)  # ô − 0.5: what e and f both read
        e = self.enc
        embed = e.head(e.pool(_conv_silu(self.enc_convs, x)).flatten(1))
        if not with_feature:
            return embed, None
        f = self.feature
        return embed, f.mlp(f.pool(_conv_silu(self.f_convs, x)).flatten(1))


def bf16_chain(chain: ChainFn, device_type: str) -> ChainFn:
    """``chain`` autocast to bfloat16, its outputs back in float32 (an option:
    ``Engine(bf16=True)``, ``serve worldmodel --bf16``); the transition, posteriors and KL stay
    float32.

    It changes the numbers: a sample of the categorical latents that lands near a class boundary
    flips, and the rollout goes on from there. Measured on the committed ``mtrssm`` and
    ``mtrssm-norm-head`` (8 candidates × 64 steps, 2 × 2): the per-step terms move by 7–13 % on
    average (rank correlation of the 8 candidates' sums with float32's 0.33–0.76), less than
    another seed moves them in float32 (13–22 %, −0.19–0.60): within the sampling noise of M × N
    = 2 × 2, not float rounding. On this CPU (AMX) the chain took 11.5–11.9 ms a step against
    16.8–18.6 ms in float32 (32 rollouts, one thread).
    """
    def run(imagined: Belief, with_feature: bool):
        with torch.autocast(device_type, dtype=torch.bfloat16):
            embed, f = chain(imagined, with_feature)
        return embed.float(), (None if f is None else f.float())
    return run

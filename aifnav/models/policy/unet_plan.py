"""The UNet's inference path for one DDIM reverse process on the CPU (issue 24).

The same numbers as ``ConditionalUnet1D.forward`` to float rounding, not bit for bit: ε within
3e-6, the candidates of a 10-step call within 1e-5 (``tests/test_policy_fast.py``). It is done the
way this CPU is fastest at batch 8 (measured, ``benchmarks/propose.py``):

- What the K steps of one call share is computed once: the condition cat(step embedding,
  keypoints) of every step and each block's FiLM scale and bias for all steps in one linear each;
  the convolution weights laid out for a matmul.
- Activations are (B, T, C), channels last, and every convolution is one matmul over im2col rows:
  at these sizes (17 to 68 steps, 2 to 256 channels) oneDNN's direct convolution is slower than
  MKL's GEMM on the same FLOPs.
- Mish as x · n / (n + 2) with n = eᵡ (eᵡ + 2), i.e. tanh(softplus(x)) with one exp: the fused
  ``aten::mish`` spends ~3× longer here (its log1p is not vectorised).

Inference only (in-place arithmetic, no autograd): training keeps the modules' own forward.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from aifnav.models.policy.unet1d import ConditionalUnet1D, CondResBlock1D, Conv1dBlock


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish with one exp; eᵡ is capped at x = 20, where n / (n + 2) is 1 in float32."""
    e = x.clamp(max=20.0).exp_()
    n = (e + 2.0).mul_(e)
    return n.div_(n + 2.0).mul_(x)


class _Conv:
    """A ``Conv1d`` on (B, T, C) as one matmul: each im2col row is k·C contiguous numbers of the
    padded input, so the weight is laid out (k·C_in, C_out) to match."""

    def __init__(self, conv: nn.Conv1d) -> None:
        self.k, self.stride, self.pad = conv.kernel_size[0], conv.stride[0], conv.padding[0]
        self.w = conv.weight.permute(2, 1, 0).reshape(-1, conv.out_channels).contiguous()
        self.b = conv.bias

    def __call__(self, h: torch.Tensor) -> torch.Tensor:
        b, t, c = h.shape
        if self.k == 1 and self.stride == 1:
            return torch.addmm(self.b, h.reshape(b * t, c), self.w).view(b, t, -1)
        tp = t + 2 * self.pad
        xp = F.pad(h, (0, 0, self.pad, self.pad)).contiguous()
        n = (tp - self.k) // self.stride + 1
        rows = xp.as_strided((b, n, self.k * c), (tp * c, self.stride * c, 1))
        return torch.addmm(self.b, rows.reshape(b * n, -1), self.w).view(b, n, -1)


class _UpConv:
    """The UNet's ``ConvTranspose1d(C, C, 4, 2, 1)`` on (B, T, C) as one matmul.

    Output 2m is x[m-1] W₃ + x[m] W₁ and output 2m+1 is x[m] W₂ + x[m+1] W₀; with one zero step
    padded at each end both are a window of two steps of the padded input (starting at m and
    m + 1), so one matmul of all T + 1 windows with [W₃; W₁ | W₂; W₀] gives both halves."""

    def __init__(self, up: nn.ConvTranspose1d) -> None:
        if (up.kernel_size[0], up.stride[0], up.padding[0], up.output_padding[0]) != (4, 2, 1, 0):
            raise ValueError(f"only ConvTranspose1d(kernel 4, stride 2, padding 1), got {up}")
        w = up.weight  # (C_in, C_out, 4)
        self.co = up.out_channels
        self.w = torch.cat([torch.cat([w[:, :, 3], w[:, :, 1]]),
                            torch.cat([w[:, :, 2], w[:, :, 0]])], 1)  # (2·C_in, 2·C_out)
        self.b = up.bias

    def __call__(self, h: torch.Tensor) -> torch.Tensor:
        b, t, c = h.shape
        xp = F.pad(h, (0, 0, 1, 1)).contiguous()
        rows = xp.as_strided((b, t + 1, 2 * c), ((t + 2) * c, c, 1)).reshape(b * (t + 1), -1)
        z = torch.mm(rows, self.w).view(b, t + 1, 2 * self.co)
        y = torch.stack([z[:, :t, : self.co], z[:, 1:, self.co:]], 2)  # (B, T, 2, C): even, odd
        return y.view(b, 2 * t, self.co).add_(self.b)


class _Block:
    """``Conv1dBlock``: conv → GroupNorm → Mish on (B, T, C)."""

    def __init__(self, block: Conv1dBlock) -> None:
        conv, self.gn, _ = block
        self.conv = _Conv(conv)
        # PyTorch's channels-last GroupNorm vectorises over a group's channels: with 4 a group
        # it is slower than a transpose to (B, C, T) and the plain kernel (measured)
        self.channels_last = conv.out_channels // self.gn.num_groups >= 8

    def __call__(self, h: torch.Tensor) -> torch.Tensor:
        h, gn = self.conv(h), self.gn
        if self.channels_last:  # (B, T, C) viewed as (B, C, 1, T) is channels-last memory
            h = F.group_norm(h.transpose(1, 2).unsqueeze(2), gn.num_groups, gn.weight, gn.bias,
                             gn.eps).squeeze(2)
        else:
            h = F.group_norm(h.transpose(1, 2), gn.num_groups, gn.weight, gn.bias, gn.eps)
        return mish(h.transpose(1, 2))


class _ResBlock:
    """``CondResBlock1D`` given the FiLM scale and bias (B, 1, C) of this step."""

    def __init__(self, res: CondResBlock1D) -> None:
        self.block1, self.block2 = _Block(res.block1), _Block(res.block2)
        self.residual = _Conv(res.residual) if isinstance(res.residual, nn.Conv1d) else None

    def __call__(self, x: torch.Tensor, film: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        scale, bias = film
        h = self.block2(torch.addcmul(bias, self.block1(x), scale))
        return h.add_(x if self.residual is None else self.residual(x))


class SamplingPlan:
    """``ConditionalUnet1D`` at the DDIM steps ``ks`` of one reverse process, condition fixed.

    ``plan.step(i)`` is what ``unet(x, k, global_cond, plan=...)`` runs at step ``ks[i]``. Built
    from the current weights: build a new plan after they change."""

    def __init__(self, unet: ConditionalUnet1D, ks: list[int], global_cond: torch.Tensor) -> None:
        if torch.is_grad_enabled():
            raise RuntimeError("SamplingPlan is inference-only: build and use it under no_grad")
        b, s = global_cond.shape[0], len(ks)
        emb = unet.step_encoder(torch.tensor(ks, device=global_cond.device))  # (S, E)
        cond = torch.cat([emb.repeat_interleave(b, 0), global_cond.repeat(s, 1)], -1)  # (S·B, ·)
        act = F.mish(cond)  # every block's FiLM starts with this same parameter-free Mish
        self.res: list[_ResBlock] = []
        self.films = []  # per block: (scale, bias), each (S, B, 1, C)
        for m in unet.modules():
            if isinstance(m, CondResBlock1D):
                self.res.append(_ResBlock(m))
                self.films.append(m.film[1](act).view(s, b, 1, -1).chunk(2, dim=-1))
        self.down = [None if isinstance(d, nn.Identity) else _Conv(d) for _, _, d in unet.down]
        self.up = [_UpConv(u) for _, _, u in unet.up]
        block, conv = unet.final
        self.final = (_Block(block), _Conv(conv))
        self.mid = len(unet.mid)

    def step(self, i: int) -> Callable[[torch.Tensor], torch.Tensor]:
        """Step ``ks[i]``: (B, T, 2) noisy actions → (B, T, 2) predicted ε."""
        return functools.partial(self._forward, i)

    def _forward(self, i: int, x: torch.Tensor) -> torch.Tensor:
        """``ConditionalUnet1D.forward``'s order, the blocks taken in the order of ``self.res``."""
        blocks = iter([(r, (scale[i], bias[i])) for r, (scale, bias) in zip(self.res, self.films,
                                                                            strict=True)])

        def block(h: torch.Tensor) -> torch.Tensor:
            r, film = next(blocks)
            return r(h, film)

        h, skips = x, []
        for down in self.down:
            h = block(block(h))
            skips.append(h)
            if down is not None:
                h = down(h)
        for _ in range(self.mid):
            h = block(h)
        for up in self.up:
            h = up(block(block(torch.cat([h, skips.pop()], dim=2))))
        final_block, final_conv = self.final
        return final_conv(final_block(h))

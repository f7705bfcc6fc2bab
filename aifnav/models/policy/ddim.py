"""Noise schedule, DDPM forward process and the DDIM sampler step (eqs. loss_DP, DP; Song et al.).

Training noises a_{t,0} as a_{t,k} = √ᾱ_k a_{t,0} + √(1 − ᾱ_k) ε_k with k ∈ {0, …, K−1}, K = 100.
At test time the reverse process runs K = 10 DDIM steps on the "leading" sub-sequence
k = 90, 80, …, 0 — the same arithmetic as diffusers' ``DDIMScheduler`` with ``clip_sample=True``,
``set_alpha_to_one=True``, ``steps_offset=0``, ``prediction_type="epsilon"`` (the configuration
Diffusion Policy uses); ``tests/test_policy_diffusion.py`` checks it against diffusers to 1e-5.
With η = 0 a step is deterministic; η = 1 gives the DDPM posterior variance σ_k² of eq. (DP).
"""

from __future__ import annotations

import math

import torch


def make_betas(num_steps: int, schedule: str, beta_start: float = 1e-4,
               beta_end: float = 2e-2) -> torch.Tensor:
    """(K,) betas. ``squaredcos_cap_v2``: ᾱ(s) = cos²((s + 0.008)/1.008 · π/2), β ≤ 0.999."""
    if schedule == "squaredcos_cap_v2":
        def abar(s: float) -> float:
            return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [min(1 - abar((i + 1) / num_steps) / abar(i / num_steps), 0.999)
                 for i in range(num_steps)]
        return torch.tensor(betas, dtype=torch.float32)
    if schedule == "linear":
        return torch.linspace(beta_start, beta_end, num_steps, dtype=torch.float32)
    raise ValueError(f"beta_schedule must be 'squaredcos_cap_v2' or 'linear', got {schedule!r}")


class NoiseSchedule:
    """ᾱ_k for k = 0 … K−1, the forward noising and the DDIM reverse step."""

    def __init__(self, num_train_steps: int, schedule: str = "squaredcos_cap_v2",
                 beta_start: float = 1e-4, beta_end: float = 2e-2,
                 clip_sample: bool = True, clip_range: float = 1.0) -> None:
        self.num_train_steps = num_train_steps
        self.betas = make_betas(num_train_steps, schedule, beta_start, beta_end)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, dim=0)  # (K,) ᾱ_k
        self.final_alpha_cumprod = torch.tensor(1.0)  # ᾱ_{-1} = 1: the last step lands on a_0
        self.clip_sample = clip_sample
        self.clip_range = clip_range

    def add_noise(self, x0: torch.Tensor, eps: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """a_{t,k} = √ᾱ_k a_{t,0} + √(1 − ᾱ_k) ε  (eq. loss_DP). x0, eps (B, T, D), k (B,)."""
        abar = self.alphas_cumprod.to(x0.device)[k].reshape(-1, *([1] * (x0.ndim - 1)))
        return abar.sqrt() * x0 + (1 - abar).sqrt() * eps

    def timesteps(self, num_inference_steps: int) -> list[int]:
        """DDIM's "leading" spacing: K_infer steps, ratio K // K_infer, descending from the top."""
        if not 1 <= num_inference_steps <= self.num_train_steps:
            raise ValueError(f"num_inference_steps must be in [1, {self.num_train_steps}], "
                             f"got {num_inference_steps}")
        ratio = self.num_train_steps // num_inference_steps
        return [i * ratio for i in reversed(range(num_inference_steps))]

    def _abar(self, k: int) -> torch.Tensor:
        return self.alphas_cumprod[k] if k >= 0 else self.final_alpha_cumprod

    def abar_prev(self, k: int, num_inference_steps: int) -> torch.Tensor:
        """ᾱ of the step a DDIM step from k lands on (1 after the last one)."""
        return self._abar(k - self.num_train_steps // num_inference_steps)

    def ddim_step(self, eps: torch.Tensor, k: int, x: torch.Tensor, num_inference_steps: int,
                  eta: float = 0.0, noise: torch.Tensor | None = None) -> torch.Tensor:
        """One reverse step a_{t,k} → a_{t,k_prev} given the predicted noise ε_θ (DDIM eq. 12)."""
        k_prev = k - self.num_train_steps // num_inference_steps
        a_t = self._abar(k).to(x)
        a_prev = self._abar(k_prev).to(x)
        # 1. predicted a_0 from the predicted noise, clipped to the normalised action range
        x0 = (x - (1 - a_t).sqrt() * eps) / a_t.sqrt()
        if self.clip_sample:
            x0 = x0.clamp(-self.clip_range, self.clip_range)
        # 2. σ_k(η) = η √((1 − ᾱ_prev)/(1 − ᾱ_k)) √(1 − ᾱ_k/ᾱ_prev)
        std = eta * (((1 - a_prev) / (1 - a_t)) * (1 - a_t / a_prev)).sqrt()
        # 3. direction pointing to a_{t,k_prev}, then the step itself
        x_prev = a_prev.sqrt() * x0 + (1 - a_prev - std**2).sqrt() * eps
        if eta > 0:
            if noise is None:
                raise ValueError("ddim_step with eta > 0 needs noise")
            x_prev = x_prev + std * noise
        return x_prev

"""Diffusion policy: DDIM against diffusers, training lowers the loss, determinism, limits."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aifnav import presets
from aifnav.models.policy.config import DiffusionConfig, model_config
from aifnav.models.policy.ddim import NoiseSchedule
from aifnav.models.policy.diffusion import DiffusionPolicy
from aifnav.models.policy.gsp import GaussianSamplingPolicy
from tests.policy_util import images


@pytest.mark.parametrize("schedule", ["squaredcos_cap_v2", "linear"])
@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_ddim_matches_diffusers(schedule, eta):
    from diffusers import DDIMScheduler, DDPMScheduler

    ref = DDIMScheduler(num_train_timesteps=100, beta_schedule=schedule, clip_sample=True,
                        set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")
    ref.set_timesteps(10)
    ours = NoiseSchedule(100, schedule)
    assert ours.timesteps(10) == [int(t) for t in ref.timesteps]
    torch.testing.assert_close(ours.alphas_cumprod, ref.alphas_cumprod, atol=1e-7, rtol=0)

    gen = torch.Generator().manual_seed(0)
    x_ours = torch.randn(4, 68, 2, generator=gen)
    x_ref = x_ours.clone()
    for k in ours.timesteps(10):
        # a fixed nonlinear "model", so the chain exercises clipping and accumulates error
        eps_o, eps_r = torch.tanh(3 * x_ours), torch.tanh(3 * x_ref)
        noise = torch.randn(x_ours.shape, generator=gen)
        x_ours = ours.ddim_step(eps_o, k, x_ours, 10, eta, noise)
        x_ref = ref.step(eps_r, k, x_ref, eta=eta, variance_noise=noise).prev_sample
        torch.testing.assert_close(x_ours, x_ref, atol=1e-5, rtol=0)

    ddpm = DDPMScheduler(num_train_timesteps=100, beta_schedule=schedule)
    x0, eps = torch.randn(6, 68, 2, generator=gen), torch.randn(6, 68, 2, generator=gen)
    k = torch.tensor([0, 5, 17, 50, 90, 99])
    torch.testing.assert_close(ours.add_noise(x0, eps, k), ddpm.add_noise(x0, eps, k),
                               atol=1e-5, rtol=0)


def test_horizon_padding_and_validation():
    assert DiffusionConfig().horizon == 68  # 66 padded to a multiple of 4 for 3 levels
    assert model_config("diffusion", "tiny").horizon == 66  # 2 levels: multiple of 2
    with pytest.raises(ValueError, match="down_dims"):
        DiffusionConfig(down_dims=(12, 24), n_groups=8)
    with pytest.raises(ValueError, match="infer_steps"):
        DiffusionConfig(infer_steps=200)


def _batch(b: int = 8, seed: int = 0):
    rng = np.random.default_rng(seed)
    imgs = torch.from_numpy(rng.integers(0, 255, (b, 2, 120, 160, 3), dtype=np.uint8))
    t = np.arange(66) / 10
    phase = rng.uniform(0, 6, (b, 1))
    acts = np.stack([0.1 + 0.1 * np.sin(t + phase), 0.5 * np.cos(t + phase)], -1)
    return imgs, torch.from_numpy(acts.astype(np.float32))


@pytest.mark.parametrize("cls,kind,update", [
    (DiffusionPolicy, "diffusion", {}), (DiffusionPolicy, "diffusion", {"inpaint_past": True}),
    (GaussianSamplingPolicy, "gsp", {}),
    (GaussianSamplingPolicy, "gsp", {"condition_on_past": True})])
def test_training_steps_lower_the_loss(cls, kind, update):
    torch.manual_seed(0)
    model = cls(model_config(kind, "tiny").model_copy(update=update))
    imgs, acts = _batch()
    model.normalizer.fit(acts.reshape(-1, 2).numpy())
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def fixed_loss() -> float:
        with torch.no_grad():
            return float(model.loss(imgs, acts, generator=torch.Generator().manual_seed(1)))

    before = fixed_loss()
    for _ in range(40):
        loss = model.loss(imgs, acts)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = fixed_loss()
    assert after < 0.8 * before, (before, after)


@pytest.mark.parametrize("inpaint", [False, True])
def test_same_seed_same_candidates_and_limits(inpaint):
    torch.manual_seed(0)
    cfg = model_config("diffusion", "tiny").model_copy(update={"inpaint_past": inpaint})
    model = DiffusionPolicy(cfg).eval()
    # A wide normaliser makes raw samples exceed the limits, so clipping must act.
    model.normalizer.a_min.copy_(torch.tensor([-1.0, -3.0]))
    model.normalizer.a_max.copy_(torch.tensor([1.0, 3.0]))
    past = np.array([[0.1, 0.0], [0.2, 0.3]], np.float32)
    a = model.propose(images(0), past, 8, seed=42)
    b = model.propose(images(0), past, 8, seed=42)
    c = model.propose(images(0), past, 8, seed=43)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert a.shape == (8, 2 + presets.T_F, 2)
    np.testing.assert_array_equal(a[:, :2], np.broadcast_to(past, (8, 2, 2)))
    assert a[..., 0].min() >= presets.MIN_LINEAR and a[..., 0].max() <= presets.MAX_LINEAR
    assert np.abs(a[..., 1]).max() <= presets.MAX_ANGULAR
    assert np.isclose(a[..., 1], presets.MAX_ANGULAR).any() or \
        np.isclose(a[..., 1], -presets.MAX_ANGULAR).any()
    assert a[:, 2:].std(0).mean() > 1e-3  # the candidates differ from one another


def test_candidates_are_batched_in_one_forward_per_step():
    model = DiffusionPolicy(model_config("diffusion", "tiny")).eval()
    batches = []
    model.unet.register_forward_hook(lambda m, i, o: batches.append(i[0].shape[0]))
    model.propose(images(0), np.zeros((2, 2)), 8, seed=0)
    assert batches == [8] * model.cfg.infer_steps

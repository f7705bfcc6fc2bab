"""The diffusion policy's CPU sampling plan (unet_plan.py) gives the modules' numbers (issue 24)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors import safe_open

from aifnav.models.policy.actions import ProposeCall
from aifnav.models.policy.config import model_config
from aifnav.models.policy.diffusion import DiffusionPolicy
from aifnav.models.policy.unet_plan import SamplingPlan, mish
from tests.policy_util import images

ROOT = Path(__file__).resolve().parent.parent
# How far float32 rounding may move the candidates: any other order of the sums does (oneDNN's
# convolutions against the plan's matmuls, or the modules at 1 against 2 threads), and the 10 DDIM
# steps amplify it, most on the tiny UNet with random weights. Measured over 12 weight seeds, plan
# against modules: cpu preset ≤ 5.8e-6 (modules 1 vs 2 threads ≤ 4.5e-6), tiny ≤ 1.8e-5 (≤ 1.0e-5).
# A wrong block, weight layout or FiLM is off by 1e-2 or more.
ATOL = {"cpu": 1e-5, "tiny": 4e-5}
PAST = np.array([[0.1, 0.0], [0.2, 0.3]], np.float32)


def policy(preset: str, seed: int = 0, **update) -> DiffusionPolicy:
    torch.manual_seed(seed)
    return DiffusionPolicy(model_config("diffusion", preset).model_copy(update=update)).eval()


def both(model: DiffusionPolicy, fn):
    """fn() through the plan, then through the modules."""
    model.use_plan = True
    new = fn()
    model.use_plan = False
    try:
        return new, fn()
    finally:
        model.use_plan = True


@pytest.mark.parametrize("preset,update", [("cpu", {}), ("tiny", {}),
                                           ("tiny", {"inpaint_past": True}),
                                           ("tiny", {"eta": 1.0})])
def test_propose_through_the_plan_equals_the_modules(preset, update):
    model = policy(preset, **update)
    calls = []
    model.unet.mid[0].register_forward_hook(lambda *_: calls.append(1))
    new, ref = both(model, lambda: model.propose(images(0), PAST, 8, seed=7))
    assert len(calls) == model.cfg.infer_steps  # the plan ran without the modules, then they did
    assert np.abs(new - ref).max() < ATOL[preset], np.abs(new - ref).max()
    assert np.abs(ref[:, 2:]).max() > 0.05  # not trivially equal


def test_batched_calls_through_the_plan_equal_the_modules():
    model = policy("tiny", seed=1)
    calls = [ProposeCall(images(0), PAST, 3, 5, 0), ProposeCall(images(1), PAST * 0, 5, 6, 0)]
    new, ref = both(model, lambda: model.propose_batch(calls))
    for a, b in zip(new, ref, strict=True):
        assert a.shape == b.shape and np.abs(a - b).max() < ATOL["tiny"]


@pytest.mark.parametrize("preset", ["cpu", "tiny"])
def test_every_step_of_the_plan_equals_the_forward(preset):
    """One UNet call, no chain to amplify the rounding: ε within 1e-5 (measured ≤ 3e-6)."""
    model = policy(preset, seed=2)
    unet, ks = model.unet, model.schedule.timesteps(model.cfg.infer_steps)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(6, model.cfg.horizon, 2, generator=g)
    cond = torch.randn(6, model.cfg.cond_dim, generator=g)
    with torch.inference_mode():
        plan = SamplingPlan(unet, ks, cond)
        for i, k in enumerate(ks):
            kk = torch.full((6,), k)
            ref = unet(x, kk, cond)
            got = unet(x, kk, cond, plan.step(i))
            assert got.shape == ref.shape == x.shape
            torch.testing.assert_close(got, ref, atol=1e-5, rtol=0)


def test_mish_matches_torch_over_the_float_range():
    x = torch.cat([torch.linspace(-100, 100, 200_001), torch.tensor([-1e30, -1e4, 1e4, 1e30])])
    got = mish(x)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, F.mish(x), atol=2e-6, rtol=1e-6)


def test_state_dict_is_the_committed_checkpoints_and_training_keeps_the_modules():
    model = policy("cpu")
    sd = model.state_dict()
    with safe_open(str(ROOT / "models" / "diffusion" / "ema.safetensors"), "pt") as f:
        committed = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118
    assert {k: tuple(v.shape) for k, v in sd.items()} == committed
    with pytest.raises(RuntimeError, match="inference-only"):
        SamplingPlan(model.unet, [90, 80], torch.zeros(2, model.cfg.cond_dim))
    model.train()
    rng = np.random.default_rng(0)
    imgs = torch.from_numpy(rng.integers(0, 255, (2, 2, 120, 160, 3), dtype=np.uint8))
    model.loss(imgs, torch.zeros(2, 66, 2)).backward()
    assert all(p.grad is not None for p in model.unet.parameters())

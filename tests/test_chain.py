"""The engine's decode → clamp → re-encode (→ f) chain (models/worldmodel/chain.py) computes what
the modules compute one by one: on random models of every kind and preset, in float64 to 1e-12,
and on the committed checkpoints' real weights, channels-last, in float32."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from aifnav.models.checkpoint import load_feature, load_world_model
from aifnav.models.worldmodel.belief import Belief
from aifnav.models.worldmodel.chain import Chain, plain_chain
from aifnav.models.worldmodel.config import FeatureConfig, world_model_config
from aifnav.models.worldmodel.feature import FeatureEncoder
from aifnav.models.worldmodel.registry import build_world_model
from aifnav.presets import FEATURE_PRESETS, apply_preset

ROOT = Path(__file__).resolve().parent.parent


def random_belief(model, batch: int) -> Belief:
    g = torch.Generator().manual_seed(2)
    p = next(model.parameters())
    return Belief(*(torch.randn(x.shape, generator=g, dtype=p.dtype)
                    for x in model.initial(batch)))


def both(model, feature, belief, with_feature=True):
    with torch.inference_mode():
        return (plain_chain(model, feature)(belief, with_feature),
                Chain(model, feature)(belief, with_feature))


@pytest.mark.parametrize("kind", ["mtrssm", "rssm2"])
@pytest.mark.parametrize("preset", ["tiny", "cpu", "paper"])
def test_chain_equals_the_modules(kind, preset):
    torch.manual_seed(0)
    model = build_world_model(world_model_config(kind, preset)).double().eval()
    feat = FeatureEncoder(apply_preset(FeatureConfig(), FEATURE_PRESETS, preset)).double().eval()
    (e_ref, f_ref), (e, f) = both(model, feat, random_belief(model, 3))
    assert e.shape == (3, model.cfg.embed_dim) and f.shape == (3, feat.cfg.out_dim)
    torch.testing.assert_close(e, e_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(f, f_ref, rtol=1e-12, atol=1e-12)
    (_, none), (_, none_too) = both(model, feat, random_belief(model, 3), with_feature=False)
    assert none is None and none_too is None


@pytest.mark.parametrize("name", ["mtrssm", "rssm"])
def test_chain_equals_the_modules_on_real_weights_channels_last(name):
    cl = torch.channels_last
    model = load_world_model(ROOT / "models" / name).to(memory_format=cl).eval()
    feat = load_feature(ROOT / "models" / "feature").to(memory_format=cl).eval()
    (e_ref, f_ref), (e, f) = both(model, feat, random_belief(model, 32))
    torch.testing.assert_close(e, e_ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(f, f_ref, rtol=1e-5, atol=1e-6)

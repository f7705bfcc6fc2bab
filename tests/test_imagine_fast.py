"""The open-loop rollout's lean steps (models/worldmodel/open_loop.py, issue 24) give the numbers
of ``model.predict`` step by step: the default method's higher-kl term and G at the cpu preset
(random weights), and every term the open loop computes beside it."""

from __future__ import annotations

import numpy as np
import torch

from aifnav import method, presets
from aifnav.models import efe
from aifnav.models.worldmodel.config import FeatureConfig, OutcomeConfig, world_model_config
from aifnav.models.worldmodel.engine import Engine
from aifnav.models.worldmodel.feature import FeatureEncoder
from aifnav.models.worldmodel.imagine import EfeJob, draw_noise, efe_terms_batch
from aifnav.models.worldmodel.outcome import OutcomeModel
from aifnav.models.worldmodel.registry import build_world_model


def models(preset: str, **options):
    torch.manual_seed(0)
    wm = build_world_model(world_model_config("mtrssm", preset, **options)).eval()
    feature = FeatureEncoder(presets.apply_preset(FeatureConfig(), presets.FEATURE_PRESETS,
                                                  preset)).eval()
    return wm, feature


def test_default_method_terms_and_g_equal_the_reference_at_the_cpu_preset():
    cfg = method.resolve()
    assert method.rollout_epistemic(cfg) == "higher-kl"  # what this test holds to
    wm, feature = models("cpu")
    torch.manual_seed(1)
    outcome = OutcomeModel(OutcomeConfig(feature_dim=feature.cfg.out_dim)).eval()
    engines = [Engine(wm, feature, torch.device("cpu"), outcome=outcome, epistemic="higher-kl",
                      lean=lean) for lean in (True, False)]
    rng = np.random.default_rng(0)
    frames = list(rng.integers(0, 256, (2, *presets.CAMERA_HW, 3), dtype=np.uint8))
    belief = engines[0].initial()
    for i, frame in enumerate(frames):  # a belief past the prior
        belief = engines[0].observe(belief, (0.2, 0.3 * i), frame, seed=i)
    goal = engines[0].feature(rng.integers(0, 256, (*presets.CAMERA_HW, 3), dtype=np.uint8))
    cands = np.stack([rng.uniform((-0.1, -1.0), (0.3, 1.0), (presets.T_F, 2))
                      for _ in range(presets.NUM_CANDIDATES)]).astype(np.float32)
    M, N = method.sampling_of("cpu")
    lean, ref = (e.efe(belief, cands, goal, M, N, seed=3, frames=frames, with_bump=True)
                 for e in engines)
    assert lean[0].shape == (presets.NUM_CANDIDATES, presets.T_F) and lean[0].min() > 0
    for got, want in zip(lean, ref, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    g = [efe.combine(t[0], t[1], 0, cfg.efe.mode, t[2]) for t in (lean, ref)]
    np.testing.assert_allclose(g[0], g[1], rtol=1e-5, atol=1e-5)


def test_every_open_loop_term_equals_the_reference():
    """Jobs of two lengths (the rows still running shrink), normalised actions, the head's
    extrinsic term, the bump term and kept frames (the imagined states themselves)."""
    wm, feature = models("tiny", action_norm=True, bump_head=True, feature_head=8,
                         extrinsic_source="head")
    g = torch.Generator().manual_seed(2)
    jobs = []
    for n, steps, (m, k) in ((3, 6, (2, 2)), (2, 4, (1, 3))):
        b = wm.initial(1)
        with torch.no_grad():
            for _ in range(2):
                b, _ = wm.observe(b, torch.rand(1, 2, generator=g),
                                  torch.rand(1, 3, 60, 80, generator=g), g)
        jobs.append(EfeJob(b, torch.rand(n, steps, 2, generator=g) - 0.5,
                           torch.rand(8, generator=g), m, k, draw_noise(wm, steps, m, k, g)))
    keep = [[0, 5], [3]]
    lean, ref = (efe_terms_batch(wm, feature, jobs, keep=keep, epistemic="higher-kl", lean=x)
                 for x in (True, False))
    for i, (got, want) in enumerate(zip(lean, ref, strict=True)):
        assert got[2] is not None and got[3].shape[1] == len(keep[i])
        for a, b in zip(got, want, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)

"""EFE terms by latent imagination (models/worldmodel/imagine.py): the batched rollout equals a
plain per-candidate, per-sample loop fed the same noise; determinism; shapes; input errors."""

from __future__ import annotations

import pytest
import torch

from aifnav.models.worldmodel.belief import kl_categorical, sample_st
from aifnav.models.worldmodel.config import FeatureConfig, world_model_config
from aifnav.models.worldmodel.feature import FeatureEncoder, feature_mse
from aifnav.models.worldmodel.imagine import draw_noise, efe_terms
from aifnav.models.worldmodel.registry import build_world_model
from aifnav.presets import FEATURE_PRESETS, apply_preset


def setup(kind: str):
    torch.manual_seed(0)
    model = build_world_model(world_model_config(kind, "tiny")).double().eval()
    feat = FeatureEncoder(apply_preset(FeatureConfig(), FEATURE_PRESETS, "tiny")).double().eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        b = model.initial(1)
        for _ in range(3):
            b, _ = model.observe(b, torch.rand(1, 2, dtype=torch.float64),
                                 torch.rand(1, 3, 60, 80, dtype=torch.float64), g)
        goal = feat(torch.rand(1, 3, 60, 80, dtype=torch.float64, generator=g))[0]
    cands = torch.rand(3, 4, 2, generator=g, dtype=torch.float64) - 0.5
    return model, feat, b, cands, goal


def loop_reference(model, feat, belief, cands, goal, M, N, noise, epistemic="lower-kl"):
    """One rollout at a time, batch 1: the definition the batched code must reproduce. The
    paper's term filters each imagined frame; ``higher-kl`` is the slow level's KL along an
    open-loop rollout (imagine.py)."""
    n, steps, _ = cands.shape
    epi = torch.zeros(n, steps, dtype=torch.float64)
    ext = torch.zeros(n, steps, dtype=torch.float64)
    for i in range(n):
        for m in range(M):
            for j in range(N):
                b = belief
                for t in range(steps):
                    pred, prior, extra = model.predict(b, cands[i:i + 1, t],
                                                       noise_h=noise.h[t, m][None])
                    imagined = pred._replace(s_l=sample_st(prior, noise.prior[t, m, j][None]))
                    o = model.decode(imagined).clamp(0, 1)
                    ext[i, t] += float(feature_mse(feat(o), goal[None])[0]) / (M * N)
                    if epistemic == "higher-kl":
                        kl, b = kl_categorical(extra["post_h"], extra["prior_h"]), imagined
                    else:
                        post = model.posterior(pred, model.encode(o))
                        kl = kl_categorical(post, prior)
                        b = pred._replace(s_l=sample_st(post, noise.post[t, m, j][None]))
                    epi[i, t] += float(kl[0]) / (M * N)
    return epi, ext


@pytest.mark.parametrize("kind", ["mtrssm", "rssm", "rssm2"])
def test_batched_efe_equals_the_loop(kind):
    model, feat, b, cands, goal = setup(kind)
    M, N = 2, 3
    noise = draw_noise(model, cands.shape[1], M, N, torch.Generator().manual_seed(5),
                       torch.float64)
    epi, ext = efe_terms(model, feat, b, cands, goal, M, N, noise=noise)
    with torch.no_grad():
        epi_ref, ext_ref = loop_reference(model, feat, b, cands, goal, M, N, noise)
    assert epi.shape == ext.shape == (3, 4)
    torch.testing.assert_close(epi, epi_ref, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(ext, ext_ref, rtol=1e-9, atol=1e-9)
    assert torch.all(epi >= 0) and torch.all(ext >= 0)


def test_higher_kl_equals_its_loop_and_differs_from_the_papers_term():
    model, feat, b, cands, goal = setup("mtrssm")
    M, N = 2, 3
    noise = draw_noise(model, cands.shape[1], M, N, torch.Generator().manual_seed(5),
                       torch.float64)
    epi, ext = efe_terms(model, feat, b, cands, goal, M, N, noise=noise, epistemic="higher-kl")
    with torch.no_grad():
        epi_ref, ext_ref = loop_reference(model, feat, b, cands, goal, M, N, noise,
                                          "higher-kl")
        paper, _ = loop_reference(model, feat, b, cands, goal, M, N, noise)
    torch.testing.assert_close(epi, epi_ref, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(ext, ext_ref, rtol=1e-9, atol=1e-9)
    assert torch.all(epi >= 0) and not torch.allclose(epi, paper)
    with pytest.raises(ValueError, match="one level"):
        rssm = setup("rssm")
        efe_terms(*rssm, 1, 1, epistemic="higher-kl")
    with pytest.raises(ValueError, match="epistemic must be one of"):
        efe_terms(model, feat, b, cands, goal, 1, 1, epistemic="upper")


def test_same_seed_same_terms_and_equal_candidates_equal_terms():
    model, feat, b, cands, goal = setup("mtrssm")
    cands = torch.cat([cands, cands[:1]])  # candidate 3 repeats candidate 0
    run = lambda s: efe_terms(model, feat, b, cands, goal, 2, 2,  # noqa: E731
                              generator=torch.Generator().manual_seed(s))
    e1, x1 = run(7)
    e2, x2 = run(7)
    e3, _ = run(8)
    assert torch.equal(e1, e2) and torch.equal(x1, x2)
    assert not torch.equal(e1, e3)
    # common random numbers: the same actions meet the same noise
    torch.testing.assert_close(e1[0], e1[3], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(x1[0], x1[3], rtol=1e-12, atol=1e-12)


def test_first_step_is_m_higher_samples_times_n_lower():
    """At τ = 1 the N rollouts of one m share s^h (shared higher noise, shared belief)."""
    model, _, b, cands, _ = setup("mtrssm")
    M, N = 3, 2
    noise = draw_noise(model, 1, M, N, torch.Generator().manual_seed(2), torch.float64)
    bb = b.repeat(M * N)
    u_h = noise.h[0].repeat_interleave(N, 0)
    with torch.no_grad():
        pred, _, _ = model.predict(bb, cands[0, :1].expand(M * N, 2), noise_h=u_h)
    s_h = pred.s_h.view(M, N, -1)
    assert torch.equal(s_h[:, :1].expand_as(s_h), s_h)


def test_bad_inputs_name_the_field():
    model, feat, b, cands, goal = setup("rssm")
    with pytest.raises(ValueError, match="belief must have batch 1"):
        efe_terms(model, feat, b.repeat(2), cands, goal, 1, 1)
    with pytest.raises(ValueError, match="candidates must be"):
        efe_terms(model, feat, b, cands[0], goal, 1, 1)
    with pytest.raises(ValueError, match="M and N"):
        efe_terms(model, feat, b, cands, goal, 0, 1)


def test_image_tensor_matches_dataset_frames():
    import numpy as np

    from aifnav.data.dataset import resize
    from aifnav.models.worldmodel.engine import image_tensor

    rgb = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    x = image_tensor(rgb)
    assert x.shape == (1, 3, 60, 80) and x.dtype == torch.float32
    np.testing.assert_array_equal((x[0].permute(1, 2, 0) * 255).round().byte().numpy(),
                                  resize(rgb, (60, 80)))

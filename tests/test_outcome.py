"""The outcome model (f and the bump ahead of each candidate) and the reach objective of f:
training CLIs round trip, the terms an engine reads from it, a prefix rolled first."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
import torch
from worldmodel_util import make_dataset

from aifnav.models import checkpoint
from aifnav.models.worldmodel.config import FeatureConfig, OutcomeConfig
from aifnav.models.worldmodel.engine import Engine
from aifnav.models.worldmodel.feature import FeatureEncoder, feature_mse
from aifnav.models.worldmodel.outcome import OutcomeModel, outcome_terms
from aifnav.presets import FEATURE_PRESETS, apply_preset
from aifnav.train import feature as train_feature
from aifnav.train import outcome as train_outcome

TINY = ["channels=[4,4]", "hidden=16", "action_embed=4", "pool_hw=[2,2]"]


def _feature(distance="mse"):
    torch.manual_seed(0)
    cfg = apply_preset(FeatureConfig(), FEATURE_PRESETS, "tiny").model_copy(
        update={"distance": distance})
    return FeatureEncoder(cfg).eval()


def _outcome(feature_dim):
    torch.manual_seed(1)
    return OutcomeModel(OutcomeConfig(channels=(4, 4), hidden=16, action_embed=4,
                                      pool_hw=(2, 2), feature_dim=feature_dim)).eval()


def test_feature_distance_is_the_configured_one():
    a, b = torch.randn(5, 8), torch.randn(5, 8)
    assert torch.allclose(_feature("mse").distance(a, b), feature_mse(a, b))
    assert torch.allclose(_feature("l2").distance(a, b), (a - b).norm(dim=-1), atol=1e-6)


def test_reach_objective_trains_and_needs_a_metric(tmp_path):
    data = make_dataset(tmp_path / "data", episodes=3, steps=40)
    args = argparse.Namespace(data=str(data), preset="tiny", out=str(tmp_path / "f"),
                              resume=False, updates=4, threads=1,
                              overrides=["objective=reach", "distance=l2", "reach_gap=4"])
    assert train_feature.run(args) == 0
    info = checkpoint.read_meta(tmp_path / "f")
    assert info["train"]["objective"] == "reach" and info["model"]["distance"] == "l2"
    assert checkpoint.load_feature(tmp_path / "f").cfg.distance == "l2"
    args.overrides, args.out = ["objective=reach"], str(tmp_path / "g")
    with pytest.raises(ValueError, match="distance"):
        train_feature.run(args)


def test_reach_loss_bounds_near_pairs_and_pushes_random_ones(tmp_path):
    """Bounds hold → only the push remains; a violated bound costs weight × excess²."""
    from aifnav.data.dataset import Dataset
    from aifnav.models.worldmodel.config import FeatureTrainConfig

    ds = Dataset.open(make_dataset(tmp_path / "d", episodes=2, steps=40))
    frames = ds.frames((60, 80))
    tcfg = FeatureTrainConfig(objective="reach", batch_size=16, reach_gap=4)

    class Const(torch.nn.Module):  # every frame the same feature: all distances 0
        cfg = FeatureConfig(distance="l2")

        def forward(self, x):
            return torch.zeros(len(x), 3)

        distance = FeatureEncoder.distance

    loss, logged = train_feature.reach_loss(Const(), frames, ds, [0, 1], tcfg,
                                            np.random.default_rng(0))
    assert logged["violation_steps"] == 0.0 and math.isclose(float(loss), tcfg.reach_cap_m,
                                                             rel_tol=1e-5)


def test_outcome_terms_read_f_and_bump_from_the_rollout_and_roll_a_prefix_first():
    f = _feature()
    m = _outcome(f.cfg.out_dim)
    frames = torch.rand(2, 3, 60, 80)
    cand = torch.rand(3, 6, 2) * torch.tensor([0.3, 1.0])
    prefix = torch.tensor([[0.3, 0.0], [0.1, 0.5]])
    goal = torch.randn(f.cfg.out_dim)
    ext, bump = outcome_terms(m, f, frames, cand, goal, prefix)
    assert ext.shape == bump.shape == (3, 6)
    full = torch.cat([prefix.expand(3, 2, 2), cand], 1)
    f_hat, logit = m(frames.unsqueeze(0).expand(3, -1, -1, -1, -1), full)
    assert torch.allclose(ext, f.distance(f_hat[:, 2:], goal), atol=1e-5)
    eps = m.cfg.bump_preference
    p = torch.sigmoid(logit[:, 2:])
    assert torch.allclose(bump, -p * math.log(eps) - (1 - p) * math.log1p(-eps), atol=1e-5)
    # without the prefix the rollout starts from the frames: different numbers
    ext0, _ = outcome_terms(m, f, frames, cand, goal)
    assert not torch.allclose(ext0, ext)


def _train_args(tmp_path, updates: int, *overrides: str) -> argparse.Namespace:
    """``aifnav train outcome`` on a tiny dataset and f, evaluated every 2 updates."""
    data = make_dataset(tmp_path / "data", episodes=3, steps=30)
    fdir = tmp_path / "f"
    checkpoint.save(fdir, _feature(), {"kind": "feature", "model": _feature().cfg.model_dump(
        mode="json")}, 0)
    return argparse.Namespace(data=[str(data)], feature=str(fdir), out=str(tmp_path / "outcome"),
                              resume=False, updates=updates, threads=1,
                              overrides=[*TINY, "feature_dim=8", "horizon=8", "batch_size=4",
                                         "eval_windows=8", "ckpt_every=2", *overrides])


def test_train_outcome_cli_round_trip_and_the_engine_reads_it(tmp_path):
    from worldmodel_util import tiny_engine

    args = _train_args(tmp_path, 4, "keep_best=false")
    out, fdir = tmp_path / "outcome", tmp_path / "f"
    assert train_outcome.run(args) == 0
    info = checkpoint.read_meta(out)
    assert info["kind"] == "outcome" and info["step"] == 4
    assert 0.0 <= info["eval"]["feat_ratio_8"] and (out / "loss.png").is_file()
    args.resume, args.updates = True, 6
    assert train_outcome.run(args) == 0 and checkpoint.read_meta(out)["step"] == 6

    base = tiny_engine()
    engine = Engine(base.model, checkpoint.load_feature(fdir), torch.device("cpu"),
                    outcome=checkpoint.load_outcome(out))
    rgb = [np.zeros((240, 320, 3), np.uint8), np.full((240, 320, 3), 128, np.uint8)]
    goal = engine.feature(rgb[1])
    ext, bump = engine.outcome_terms(rgb, np.zeros((2, 5, 2), np.float32), goal)
    assert ext.shape == bump.shape == (2, 5) and np.isfinite(ext).all()
    with pytest.raises(ValueError, match="2 latest"):
        engine.outcome_terms(rgb[:1], np.zeros((2, 5, 2), np.float32), goal)
    with pytest.raises(RuntimeError, match="no outcome model"):
        base.outcome_terms(rgb, np.zeros((2, 5, 2), np.float32), goal)


def test_the_kept_checkpoint_has_the_least_held_out_loss_and_training_stops_after_patience(
        tmp_path):
    """By default the trainer keeps the evaluation with the least held-out loss, not the last,
    and stops ``patience`` evaluations after it; a resumed run must beat the kept one."""
    import csv

    # a step size that cannot settle: the held-out loss soon stops falling
    args, out = _train_args(tmp_path, 200, "patience=2", "lr=3.0"), tmp_path / "outcome"
    assert train_outcome.run(args) == 0
    rows = [r for r in csv.DictReader(open(out / "loss.csv")) if r["held_loss"]]
    held = {int(r["step"]): float(r["held_loss"]) for r in rows}
    kept = min(held, key=held.get)
    meta = checkpoint.read_meta(out)
    assert meta["step"] == meta["best_step"] == kept
    assert meta["eval"]["held_loss"] == pytest.approx(held[kept], abs=1e-4)
    assert max(held) == kept + 2 * 2 < 200  # stopped two evaluations after the least
    assert all(held[s] >= held[kept] for s in held if s > kept)

    # resumed: the kept checkpoint is the one to beat, so a worse evaluation does not replace it
    args.resume, args.updates = True, 200
    assert train_outcome.run(args) == 0
    again = checkpoint.read_meta(out)
    assert again["eval"]["held_loss"] <= held[kept] + 1e-9


def test_a_stricter_bump_preference_rescores_the_same_predicted_bump():
    """``Engine.load(bump_preference=)`` changes C, not the model: the same p(bump) is read
    through the other ε, and an ε outside (0, 1) is refused by name."""
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent / "models"
    args = (root / "mtrssm", root / "feature")
    base = Engine.load(*args, device="cpu", outcome=root / "outcome")
    strict = Engine.load(*args, device="cpu", outcome=root / "outcome", bump_preference=1e-4)
    assert strict.outcome.cfg.bump_preference == 1e-4 and base.outcome.cfg.bump_preference == 0.01
    rng = np.random.default_rng(0)
    rgb = [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(2)]
    cand = rng.uniform(-0.2, 0.3, (4, 16, 2)).astype(np.float32)
    goal = base.feature(rgb[0])
    (ext_a, b_a), (ext_b, b_b) = (e.outcome_terms(rgb, cand, goal) for e in (base, strict))
    np.testing.assert_allclose(ext_a, ext_b, rtol=1e-6)

    def p_of(b, eps):
        return (b + math.log1p(-eps)) / (math.log1p(-eps) - math.log(eps))

    np.testing.assert_allclose(p_of(b_a, 0.01), p_of(b_b, 1e-4), atol=1e-5)
    assert not np.allclose(b_a, b_b)
    with pytest.raises(ValueError, match="bump_preference"):
        Engine.load(*args, device="cpu", outcome=root / "outcome", bump_preference=1.5)



def test_the_engines_epistemic_options_leave_the_outcome_terms_alone():
    """With an outcome model: ``higher-kl`` changes only the epistemic term; None (a G
    without one) skips the rollout and answers zeros there, the outcome terms unchanged."""
    from worldmodel_util import tiny_engine

    base = tiny_engine()
    f = base.feature_net
    out = _outcome(f.cfg.out_dim)
    rgb = [np.zeros((240, 320, 3), np.uint8), np.full((240, 320, 3), 128, np.uint8)]
    cands = np.random.default_rng(0).uniform(-0.3, 0.3, (3, 6, 2)).astype(np.float32)
    terms = {}
    for epi in ("lower-kl", "higher-kl", None):
        engine = Engine(base.model, f, torch.device("cpu"), outcome=out, epistemic=epi)
        terms[epi] = engine.efe(engine.initial(), cands, engine.feature(rgb[1]), 2, 2, seed=3,
                                frames=rgb, with_bump=True)
    for epi in ("higher-kl", None):
        for k in (1, 2):  # extrinsic, bump: the outcome model's, whatever the epistemic
            np.testing.assert_allclose(terms[epi][k], terms["lower-kl"][k], rtol=1e-6)
    assert not np.allclose(terms["higher-kl"][0], terms["lower-kl"][0])
    assert (terms["higher-kl"][0] >= 0).all() and not (terms["higher-kl"][0] == 0).all()
    assert (terms[None][0] == 0).all() and terms[None][0].shape == (3, 6)
    with pytest.raises(ValueError, match="needs an outcome model"):
        Engine(base.model, f, torch.device("cpu"), epistemic=None)

"""``aifnav collect outcomes`` and the outcome trainer's counterfactual data: each candidate is one
episode whose first window is the decision's question (o_{t−1}, o_t, the candidate) and answer
(what the sim showed and whether the bumper was pressed), in the real MuJoCo room."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch
from worldmodel_util import make_dataset

from aifnav.data.dataset import Dataset
from aifnav.eval.collect import collect_shard
from aifnav.eval.truth import rollout
from aifnav.models import checkpoint
from aifnav.models.policy.config import model_config
from aifnav.models.policy.registry import POLICIES
from aifnav.models.worldmodel.config import FeatureConfig, OutcomeConfig
from aifnav.models.worldmodel.feature import FeatureEncoder
from aifnav.models.worldmodel.outcome import OutcomeModel
from aifnav.presets import FEATURE_PRESETS, apply_preset
from aifnav.sim.room import Room
from aifnav.train import outcome as train_outcome


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    torch.manual_seed(0)
    policy = POLICIES["diffusion"](model_config("diffusion", "tiny")).eval()
    out = tmp_path_factory.mktemp("cf") / "cf"
    summary = collect_shard(out, policy, walks=2, decisions=2, candidates=3, horizon=8,
                            execute=4, clearance=(0.02, 0.1), seed=5, progress=False)
    return out, summary


def test_each_candidate_is_an_episode_of_its_true_outcome(shard):
    out, summary = shard
    ds = Dataset.open(out)
    assert summary["candidate_episodes"] == 12 and len(ds.episodes) == 12
    assert (np.diff(ds.episodes, axis=1) == 2 + 8).all() and ds.meta["candidates"] == 3
    assert ds.blocked is not None and 0.0 <= summary["blocked_fraction"] <= 1.0
    # Re-drive one candidate from its recorded start pose. The pose is stored as float32: the
    # sub-millimetre shift moves an edge by a fraction of a pixel, so a few edge pixels flip.
    room = Room("main", seed=5)
    try:
        s = int(ds.episodes[4, 0])
        acts = ds.actions[s + 1:s + 9]
        r = rollout(room, tuple(float(v) for v in ds.pose_gt[s + 1]), acts, (60, 80))
        diff = np.abs(ds.frames((60, 80))[s + 2:s + 10].astype(int) - r.frames.astype(int))
        assert (diff > 2).mean() < 1e-3 and diff.mean() < 0.05
        np.testing.assert_array_equal(ds.blocked[s + 1:s + 9], r.blocked)
    finally:
        room.close()
    # The candidates of one decision share their first two frames and differ after.
    f = ds.frames((60, 80))
    a, b = ds.episodes[0, 0], ds.episodes[1, 0]
    np.testing.assert_array_equal(f[a:a + 2], f[b:b + 2])


def test_collect_refuses_an_execute_longer_than_the_horizon(tmp_path):
    with pytest.raises(ValueError, match="execute"):
        collect_shard(tmp_path / "x", None, 1, 1, 2, horizon=8, execute=9, clearance=(0.1, 0.2),
                      seed=0, progress=False)


def test_trainer_mixes_counterfactual_windows_and_reports_their_ranking(shard, tmp_path):
    cf, _ = shard
    torch.manual_seed(0)
    feature = FeatureEncoder(apply_preset(FeatureConfig(), FEATURE_PRESETS, "tiny")).eval()
    fdir = tmp_path / "f"
    checkpoint.save(fdir, feature, {"kind": "feature",
                                    "model": feature.cfg.model_dump(mode="json")}, 0)
    data = make_dataset(tmp_path / "data", episodes=3, steps=30)
    tiny = ["channels=[4,4]", "hidden=16", "action_embed=4", "pool_hw=[2,2]",
            f"feature_dim={feature.cfg.out_dim}", "horizon=8", "batch_size=4",
            "eval_windows=8", "ckpt_every=2", "counterfactual_held_out=6"]
    args = argparse.Namespace(data=[str(data)], counterfactual=[str(cf)], feature=str(fdir),
                              out=str(tmp_path / "o"), resume=False, updates=2, threads=1,
                              init=None, overrides=tiny)
    assert train_outcome.run(args) == 0
    ev = checkpoint.read_meta(tmp_path / "o")["eval"]
    assert set(train_outcome.CF_METRICS) <= set(ev)
    assert ev["cf_least_blocked"] <= ev["cf_pick_blocked"] + 1e-9
    assert ev["cf_least_blocked"] <= ev["cf_random_blocked"] + 1e-9
    # --init: a fresh run from the trained weights, step count at 0.
    args.init, args.out, args.updates = str(tmp_path / "o"), str(tmp_path / "p"), 2
    assert train_outcome.run(args) == 0
    meta = checkpoint.read_meta(tmp_path / "p")
    assert meta["step"] == 2 and meta["init"] == str(tmp_path / "o")


def test_a_batch_takes_the_configured_share_of_counterfactual_windows(shard, tmp_path):
    cf, _ = shard
    torch.manual_seed(0)
    feature = FeatureEncoder(apply_preset(FeatureConfig(), FEATURE_PRESETS, "tiny")).eval()
    data = make_dataset(tmp_path / "data", episodes=3, steps=30)
    roam = train_outcome.open_sources([data], feature, (60, 80), 1)
    cfs = train_outcome.open_sources([cf], feature, (60, 80), 3)
    x, a, f, b, now = train_outcome.mixed_batch(roam, cfs, 8, 8, 0.25, np.random.default_rng(0))
    assert x.shape[0] == a.shape[0] == b.shape[0] == 8
    # The last two rows are counterfactual: each is a whole candidate of the shard, from o_t.
    ds = Dataset.open(cf)
    cand = [ds.actions[s + 1:s + 9] for s in ds.episodes[:, 0]]
    for row in a[-2:].numpy():
        assert any(np.array_equal(row, c) for c in cand)
    assert not any(np.array_equal(a[0].numpy(), c) for c in cand)
    x, *_ = train_outcome.mixed_batch(roam, [], 8, 8, 0.25, np.random.default_rng(0))
    assert x.shape[0] == 8


def test_shards_of_one_seed_hold_different_walks(tmp_path):
    torch.manual_seed(0)
    policy = POLICIES["diffusion"](model_config("diffusion", "tiny")).eval()
    kw = dict(walks=1, decisions=1, candidates=1, horizon=4, execute=2, clearance=(0.05, 0.2),
              seed=3, progress=False)
    poses = []
    for i, k in enumerate((0, 1, 0)):
        collect_shard(tmp_path / f"s{i}", policy, shard=k, **kw)
        poses.append(Dataset.open(tmp_path / f"s{i}").pose_gt[1])
    assert not np.allclose(poses[0], poses[1])
    np.testing.assert_array_equal(poses[0], poses[2])


def test_eval_outcome_tables_a_model_on_held_out_candidates(shard, tmp_path):
    from aifnav.eval import outcome as eval_outcome

    cf, _ = shard
    torch.manual_seed(0)
    feature = FeatureEncoder(apply_preset(FeatureConfig(), FEATURE_PRESETS, "tiny")).eval()
    fdir, odir = tmp_path / "f", tmp_path / "o"
    checkpoint.save(fdir, feature, {"kind": "feature",
                                    "model": feature.cfg.model_dump(mode="json")}, 0)
    model = OutcomeModel(OutcomeConfig(channels=(4, 4), hidden=16, action_embed=4,
                                       pool_hw=(2, 2), feature_dim=feature.cfg.out_dim))
    checkpoint.save(odir, model, {"kind": "outcome", "model": model.cfg.model_dump(mode="json")}, 0)
    args = argparse.Namespace(checkpoints=[str(odir)], data=[str(cf)], feature=str(fdir),
                              out=str(tmp_path / "r"), threads=1)
    assert eval_outcome.run(args) == 0
    res = json.loads((tmp_path / "r" / "outcome.json").read_text())
    assert res["decisions"] == 4
    r = res["models"][str(odir)]
    # horizon 8 → the first band only; its true rate is the shard's bumped fraction
    ds = Dataset.open(cf)
    rate = np.mean([ds.blocked[s + 1:s + 9].mean() for s in ds.episodes[:, 0]])
    assert [c["steps"] for c in r["calibration"]] == ["1–8"]
    assert abs(r["calibration"][0]["rate"] - rate) < 1e-6
    assert r["cf_least_blocked"] <= r["cf_pick_blocked"] + 1e-9
    assert "ρ bump" in (tmp_path / "r" / "outcome.md").read_text()

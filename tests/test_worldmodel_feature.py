"""Feature encoder f: shapes, distance targets, rank correlation, training CLI round trip."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from aifnav.models import checkpoint
from aifnav.models.worldmodel.config import FeatureConfig
from aifnav.models.worldmodel.feature import FeatureEncoder, feature_mse, odom_distance, spearman
from aifnav.presets import FEATURE_PRESETS, apply_preset


def test_paper_and_cpu_shapes():
    for preset in ("paper", "cpu", "tiny"):
        cfg = apply_preset(FeatureConfig(), FEATURE_PRESETS, preset)
        f = FeatureEncoder(cfg)
        out = f(torch.rand(2, 3, 60, 80))
        assert out.shape == (2, cfg.out_dim)
        assert feature_mse(out[0], out[1]).shape == ()


def test_odom_distance_wraps_heading():
    a = np.array([0.0, 0.0, np.pi - 0.1])
    b = np.array([3.0, 4.0, -np.pi + 0.1])
    assert odom_distance(a, b, 0.0) == np.float64(5.0)
    np.testing.assert_allclose(odom_distance(a, b, 1.0), np.sqrt(25 + 0.2 ** 2))


def test_spearman():
    x = np.arange(50.0)
    assert spearman(x, x ** 3) == pytest.approx(1.0)
    assert spearman(x, -np.exp(x / 10)) == pytest.approx(-1.0)
    rng = np.random.default_rng(0)
    assert abs(spearman(rng.random(5000), rng.random(5000))) < 0.05


def test_train_feature_cli_tiny(tmp_path):
    from worldmodel_util import make_dataset

    from aifnav.train import feature as train_feature

    data = make_dataset(tmp_path / "data")
    out = tmp_path / "f"
    args = argparse.Namespace(data=str(data), preset="tiny", out=str(out), resume=False,
                              updates=None, threads=1)
    assert train_feature.run(args) == 0
    info = checkpoint.read_meta(out)
    assert info["kind"] == "feature" and info["step"] == 4
    assert -1.0 <= info["eval"]["spearman_odom"] <= 1.0 and "spearman_pose_gt" in info["eval"]
    assert (out / "loss.png").is_file() and (out / "loss.csv").is_file()
    f = checkpoint.load_feature(out)
    assert f(torch.rand(1, 3, 60, 80)).shape == (1, f.cfg.out_dim)
    args.resume, args.updates = True, 6
    assert train_feature.run(args) == 0
    assert checkpoint.read_meta(out)["step"] == 6


def test_pairs_stay_inside_one_episode(tmp_path):
    from worldmodel_util import make_dataset

    from aifnav.data.dataset import Dataset
    from aifnav.train.feature import sample_pairs

    ds = Dataset.open(make_dataset(tmp_path / "x", episodes=3, steps=30))
    a, b = sample_pairs(ds, [0, 1, 2], 2000, 10, np.random.default_rng(0))
    ep = lambda i: np.searchsorted(ds.episodes[:, 1], i, side="right")  # noqa: E731
    assert np.all(ep(a) == ep(b)) and np.all(a != b) and np.all(np.abs(a - b) <= 10)

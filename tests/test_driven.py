"""Driven distances (the way the robot drove between two frames, from its odometry alone) and
f's head fit to them (``aifnav train driven``): the graph, the head's shapes, the trainer."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from aifnav.data.driven import driven_distance, driven_positions
from aifnav.models import checkpoint
from aifnav.models.worldmodel.config import FeatureConfig
from aifnav.models.worldmodel.feature import FeatureEncoder
from aifnav.presets import FEATURE_PRESETS, apply_preset


def _line(a, b, step=0.05):
    n = int(round(np.hypot(b[0] - a[0], b[1] - a[1]) / step))
    t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
    return np.asarray(a) + t * (np.asarray(b) - np.asarray(a))


def _odom(*corners):
    xy = np.concatenate([_line(corners[k], corners[k + 1]) for k in range(len(corners) - 1)]
                        + [np.asarray(corners[-1])[None]])
    return np.concatenate([xy, np.zeros((len(xy), 1))], 1)


def test_a_u_turn_around_a_wall_is_its_path_not_the_straight_line():
    # out 2 m east, 1 m north, 2 m back west: the ends are 1 m apart, the way between is 5 m
    odom = _odom((0, 0), (2, 0), (2, 1), (0, 1))
    geo = driven_positions(odom)
    assert geo.shape == (len(odom), len(odom)) and geo.dtype == np.float32
    # (links within 0.25 m cut each corner by a few centimetres, as the robot could)
    assert 4.7 < geo[0, -1] <= 5.0
    assert np.allclose(geo, geo.T) and np.all(np.diag(geo) == 0)


def test_coming_back_near_an_earlier_pose_joins_the_two():
    # the same U, then the robot drives south to within 0.2 m of its start: 0.2 m, not 5.8
    odom = _odom((0, 0), (2, 0), (2, 1), (0, 1), (0, 0.2))
    geo = driven_positions(odom, link_m=0.25)
    assert geo[0, -1] == pytest.approx(0.2, abs=1e-3)
    # a link longer than the robot's diameter could pass an obstacle: a shorter one does not join
    assert driven_positions(odom, link_m=0.15)[0, -1] > 5.0


def test_heading_folds_in_as_fs_target_and_wraps():
    d = driven_distance(np.array([3.0]), np.array([np.pi - 0.1]), np.array([-np.pi + 0.1]), 1.0)
    np.testing.assert_allclose(d, np.sqrt(9 + 0.2 ** 2))


def test_the_head_distance_broadcasts_like_the_extrinsic_term_needs():
    cfg = apply_preset(FeatureConfig(), FEATURE_PRESETS, "tiny").model_copy(
        update={"distance": "head"})
    f = FeatureEncoder(cfg)
    f_hat = torch.randn(5, 7, cfg.out_dim)
    goal = torch.randn(cfg.out_dim)
    d = f.distance(f_hat, goal.view(1, 1, -1))
    assert d.shape == (5, 7) and bool((d >= 0).all())
    assert torch.allclose(d[2, 3], f.distance(f_hat[2, 3], goal))


def test_train_driven_keeps_f_and_fits_a_head_the_loader_reads(tmp_path):
    from worldmodel_util import make_dataset

    from aifnav.train import driven
    from aifnav.train import feature as train_feature

    data = make_dataset(tmp_path / "data", episodes=3, steps=64)
    plain = tmp_path / "f"
    assert train_feature.run(argparse.Namespace(
        data=str(data), preset="tiny", out=str(plain), resume=False, updates=None,
        threads=1)) == 0
    out = tmp_path / "f-driven"
    args = argparse.Namespace(data=[str(data)], feature=str(plain), out=str(out), resume=False,
                              updates=40, threads=1,
                              overrides=["batch_size=64", "ckpt_every=20", "eval_pairs=200"])
    assert driven.run(args) == 0
    info = checkpoint.read_meta(out)
    assert info["kind"] == "feature" and info["step"] == 40
    assert info["model"]["distance"] == "head" and info["feature"] == str(plain)
    assert {"spearman", "f_spearman", "mae_m", "spearman_gt"} <= set(info["eval"])
    assert (out / "loss.png").is_file()
    f0, f1 = checkpoint.load_feature(plain), checkpoint.load_feature(out)
    x = torch.rand(3, 3, 60, 80)
    with torch.no_grad():  # f itself is frozen: the outcome model's f̂ stay f's
        assert torch.equal(f0(x), f1(x))
        assert f1.distance(f1(x[:1]), f1(x[1:])).shape == (2,)
    again = tmp_path / "f-driven-again"  # the same flags repeat the run exactly
    assert driven.run(argparse.Namespace(**{**vars(args), "out": str(again)})) == 0
    w0, w1 = checkpoint.load_state(out, "model")[1], checkpoint.load_state(again, "model")[1]
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    with pytest.raises(ValueError, match="already has a head"):
        driven.run(argparse.Namespace(**{**vars(args), "feature": str(out),
                                         "out": str(tmp_path / "again")}))

"""Policy training on a tiny dataset: sample alignment, checkpoints, resume, loading."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from aifnav.models import checkpoint
from aifnav.train.loop import EMA
from aifnav.train.policy import PolicySamples, sample_indices, train
from tests.policy_util import images, make_dataset


def test_sample_indices_alignment():
    frames, acts = sample_indices(ep_start=100, t=150, past=2, future=4)
    np.testing.assert_array_equal(frames, [149, 150])  # o_{t-1}, o_t
    np.testing.assert_array_equal(acts, [148, 149, 150, 151, 152, 153])  # a_{t-2} … a_{t+3}
    frames, acts = sample_indices(ep_start=100, t=100, past=2, future=2)
    np.testing.assert_array_equal(frames, [100, 100])  # before the episode: o_t repeated
    np.testing.assert_array_equal(acts, [-1, -1, 100, 101])  # … and standing still


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "room"
    make_dataset(root)
    return root


def test_samples_stay_in_episode(tiny_data):
    from aifnav.data.dataset import Dataset
    from aifnav.models.policy.config import model_config

    ds = Dataset.open(tiny_data)
    s = PolicySamples(ds, [1], model_config("diffusion", "tiny"))
    imgs, acts = s.batch(np.arange(len(s)), np.random.default_rng(0))
    assert imgs.shape == (len(s), 2, 120, 160, 3) and imgs.dtype == np.uint8
    assert acts.shape == (len(s), 66, 2)
    lo, hi = ds.episodes[1]
    assert (s.view.starts >= lo).all() and (s.view.starts + 128 <= hi).all()


@pytest.mark.parametrize("kind", ["diffusion", "gsp"])
def test_train_checkpoint_resume_load(tiny_data, tmp_path, kind):
    torch.set_num_threads(1)
    out = tmp_path / kind
    r1 = train(kind, tiny_data, out, preset="tiny", epochs=1, progress=False)
    meta = checkpoint.read_meta(out)
    assert meta["kind"] == kind and meta["step"] == r1["step"] > 0 and meta["epoch"] == 1
    assert np.isfinite(r1["val_loss"])
    for f in ("model.safetensors", "ema.safetensors", "optimizer.safetensors", "loss.csv",
              "loss.png"):
        assert (out / f).is_file(), f
    # normaliser from the data: v in [0.05, 0.25], w in [-0.8, 0.8]
    assert 0.04 < meta["normalizer"]["min"][0] < meta["normalizer"]["max"][0] < 0.26

    policy = checkpoint.load_policy(out)
    cand = policy.propose(images(0), np.zeros((2, 2)), 4, seed=0)
    assert cand.shape == (4, 66, 2)
    raw = checkpoint.load_policy(out, which="model")
    ema_w, raw_w = policy.state_dict(), raw.state_dict()
    assert torch.equal(ema_w["normalizer.a_min"], raw_w["normalizer.a_min"])

    r2 = train(kind, tiny_data, out, preset="tiny", resume=True, epochs=2, progress=False)
    assert r2["step"] == 2 * r1["step"] and checkpoint.read_meta(out)["epoch"] == 2
    rows = list(csv.DictReader((out / "loss.csv").open()))
    assert [int(r["step"]) for r in rows if r["split"] == "train"] == list(
        range(1, r2["step"] + 1))
    assert sum(r["split"] == "val" for r in rows) == 2


def test_state_dir_keeps_the_checkpoint_small(tiny_data, tmp_path):
    out, state = tmp_path / "ckpt", tmp_path / "state"
    r1 = train("gsp", tiny_data, out, preset="tiny", epochs=1, progress=False, state_dir=state)
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "ema.safetensors",
                                                     "loss.csv", "loss.png"]
    assert (state / "optimizer.safetensors").is_file() and (state / "model.safetensors").is_file()
    r2 = train("gsp", tiny_data, out, preset="tiny", resume=True, epochs=2, progress=False)
    assert r2["step"] == 2 * r1["step"]
    assert checkpoint.load_policy(out).kind == "gsp"


def test_interrupted_save_is_detected(tiny_data, tmp_path):
    out = tmp_path / "d"
    train("gsp", tiny_data, out, preset="tiny", epochs=1, progress=False)
    import json

    meta = json.loads((out / "config.json").read_text())
    meta["step"] += 1  # as if config.json were newer than the weights
    (out / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="interrupted"):
        checkpoint.load_policy(out)


def test_ema_warmup_and_buffers():
    from aifnav.models.policy.config import model_config
    from aifnav.models.policy.gsp import GaussianSamplingPolicy

    model = GaussianSamplingPolicy(model_config("gsp", "tiny"))
    ema = EMA(model, power=0.75, max_decay=0.9999)
    assert ema.decay() == 0.0  # the first update copies the weights
    ema.step = 1000
    assert ema.decay() == pytest.approx(1 - 1001 ** -0.75)
    ema.step = 0
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    model.normalizer.a_max.fill_(7.0)
    ema.update(model)
    for e, p in zip(ema.model.parameters(), model.parameters(), strict=True):
        assert torch.equal(e, p)
    assert ema.model.normalizer.a_max.eq(7.0).all()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    ema.update(model)  # decay(1) = 1 - 2^-0.75 ≈ 0.405
    d = 1 - 2 ** -0.75
    e0, p0 = next(ema.model.parameters()), next(model.parameters())
    torch.testing.assert_close(e0, p0 - 1.0 * (d), atol=1e-6, rtol=0)


def test_lr_schedule_warmup_cosine_and_time_limit():
    from aifnav.models.policy.config import TrainConfig
    from aifnav.train.policy import lr_at

    cfg = TrainConfig(lr=1.0, warmup_steps=10)
    assert lr_at(0, cfg, 110) == pytest.approx(0.1)
    assert lr_at(10, cfg, 110) == pytest.approx(1.0)
    assert lr_at(60, cfg, 110) == pytest.approx(0.5)
    assert lr_at(110, cfg, 110) == pytest.approx(0.0)
    assert lr_at(20, cfg, 110, time_frac=1.0) == pytest.approx(0.0)  # out of time: annealed
    assert lr_at(20, cfg, 110, time_frac=0.5) == pytest.approx(0.5)


def test_init_encoder_from_gsp(tiny_data, tmp_path):
    train("gsp", tiny_data, tmp_path / "gsp", preset="tiny", epochs=1, progress=False)
    train("diffusion", tiny_data, tmp_path / "dp", preset="tiny", epochs=1, progress=False,
          init_encoder=tmp_path / "gsp")
    assert checkpoint.read_meta(tmp_path / "dp")["init_encoder"] == str(tmp_path / "gsp")
    _, g = checkpoint.load_state(tmp_path / "gsp", "ema")
    _, d = checkpoint.load_state(tmp_path / "dp", "model")
    w = "encoder.cnn.0.weight"
    assert (d[w] - g[w]).abs().max() < 5e-3  # one Adam step (lr 1e-3) away from the GSP's

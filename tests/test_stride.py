"""A world model that steps every k control steps (``step_stride``): the strided dataset, the
control ↔ model step conversion, the engine's belief between folded frames, training, Table I."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch
from worldmodel_util import make_dataset

from aifnav.data.dataset import Dataset
from aifnav.data.stride import strided_indices, write_strided
from aifnav.models.worldmodel.config import FeatureConfig, world_model_config
from aifnav.models.worldmodel.engine import Engine
from aifnav.models.worldmodel.feature import FeatureEncoder
from aifnav.models.worldmodel.imagine import efe_terms
from aifnav.models.worldmodel.registry import build_world_model
from aifnav.models.worldmodel.stride import StridedBelief, chunk_actions, to_control_steps
from aifnav.presets import FEATURE_PRESETS, apply_preset


def test_strided_dataset_keeps_every_phase_and_averages_the_actions(tmp_path):
    src = make_dataset(tmp_path / "src", episodes=2, steps=11)
    ds = Dataset.open(src)
    out = write_strided(src, 3, tmp_path / "s3")
    st = Dataset.open(out)
    # each 11-step episode → phases 0, 1, 2, three whole chunks each
    assert st.episodes.tolist() == [[0, 3], [3, 6], [6, 9], [9, 12], [12, 15], [15, 18]]
    assert st.meta["dt"] == pytest.approx(0.6) and st.meta["stride"]["k"] == 3
    starts, _ = strided_indices(ds.episodes, 3)
    assert starts[:9].tolist() == [0, 3, 6, 1, 4, 7, 2, 5, 8]
    np.testing.assert_array_equal(st.frames((60, 80))[4], ds.frames((60, 80))[4])
    np.testing.assert_allclose(st.actions[4], ds.actions[4:7].mean(0), rtol=1e-6)
    np.testing.assert_array_equal(st.odom[10], ds.odom[14])  # episode 2 phase 0, step 1 = 11 + 3
    np.testing.assert_array_equal(st.pose_gt[10], ds.pose_gt[14])
    with pytest.raises(ValueError, match="already strided"):
        write_strided(out, 2, tmp_path / "again")
    with pytest.raises(ValueError, match="stride k must be >= 1"):
        strided_indices(ds.episodes, 0)
    assert not any(p.name.startswith(".s3") for p in tmp_path.iterdir())  # no temp left behind


def test_chunks_and_control_steps():
    acts = torch.arange(14, dtype=torch.float32).view(1, 7, 2)
    np.testing.assert_allclose(chunk_actions(acts, 3)[0],
                               [[2, 3], [8, 9], [12, 13]])  # 3 + 3 + a last 1-step chunk
    led = chunk_actions(acts, 3, torch.tensor([[100.0, 100.0]]))
    np.testing.assert_allclose(led[0, 0], [(100 + 0 + 2) / 3, (100 + 1 + 3) / 3])
    assert chunk_actions(acts, 1) is acts
    vals = torch.tensor([[10.0, 20.0, 30.0]])
    # lead 1: control steps 0, 1 share chunk 0 with the pending action, 2..4 chunk 1, 5 chunk 2
    assert to_control_steps(vals, 3, 6, lead=1).tolist() == [[10, 10, 20, 20, 20, 30]]
    assert to_control_steps(vals, 1, 3) is vals


def tiny_strided(k: int = 3):
    torch.manual_seed(0)
    wm = build_world_model(world_model_config("mtrssm", "tiny", step_stride=k)).eval()
    f = FeatureEncoder(apply_preset(FeatureConfig(), FEATURE_PRESETS, "tiny")).eval()
    return Engine(wm, f, torch.device("cpu"))


def test_engine_folds_every_kth_frame_and_imagines_the_pending_actions_first():
    eng = tiny_strided(3)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (5, 240, 320, 3), dtype=np.uint8)
    b = eng.initial()
    assert isinstance(b, StridedBelief) and not b.started
    b = eng.observe(b, (0.0, 0.0), frames[0])
    folded = b.belief
    assert b.started and b.pending == ()
    b = eng.observe(b, (0.1, 0.5), frames[1])
    b = eng.observe(b, (0.2, -0.5), frames[2])
    assert b.belief is folded and len(b.pending) == 2  # two actions remembered, nothing folded
    cand = rng.uniform(-0.1, 0.3, (4, 8, 2)).astype(np.float32)
    goal = eng.feature(frames[4])
    epi, ext = eng.efe(b, cand, goal, 1, 2, seed=3)
    assert epi.shape == ext.shape == (4, 8)
    # the same numbers from the model directly: pending actions lead the first chunk
    gen = torch.Generator().manual_seed(3)
    chunks = chunk_actions(torch.from_numpy(cand), 3, b.lead())
    assert chunks.shape == (4, 4, 2)  # (2 + 8) / 3 → 4 chunks
    e2, x2 = efe_terms(eng.model, eng.feature_net, folded, chunks, goal, 1, 2, generator=gen)
    np.testing.assert_allclose(epi, to_control_steps(e2, 3, 8, 2).numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ext, to_control_steps(x2, 3, 8, 2).numpy(), rtol=1e-5, atol=1e-6)
    b = eng.observe(b, (0.3, 0.0), frames[3])  # the third action: fold
    assert b.pending == () and b.belief is not folded


def test_trainer_needs_data_strided_like_the_model(tmp_path):
    from aifnav.models.checkpoint import load_world_model
    from aifnav.train import worldmodel as train

    src = make_dataset(tmp_path / "src", episodes=3, steps=80)
    s3 = write_strided(src, 3, tmp_path / "s3")

    def ns(data, out):
        return argparse.Namespace(model="mtrssm", data=str(data), preset="tiny", out=str(out),
                                  resume=False, updates=2, threads=1, device="cpu",
                                  set=["step_stride=3", "held_out=3"])

    with pytest.raises(ValueError, match="step_stride=3 needs data strided"):
        train.run(ns(src, tmp_path / "bad"))
    assert train.run(ns(s3, tmp_path / "wm")) == 0
    assert load_world_model(tmp_path / "wm").cfg.step_stride == 3


def test_table1_scores_a_strided_model_on_every_control_step(tmp_path):
    from aifnav.eval.imagine import rollout

    src = make_dataset(tmp_path / "src", episodes=1, steps=40)
    ds = Dataset.open(src)
    model = tiny_strided(4).model
    real, pred = rollout(model, ds.frames((60, 80)), ds.actions, [0, 10], 6, 12, 0)
    assert real.shape == pred.shape == (2, 18, 60, 80, 3)
    # first = (6 − 1) mod 4 = 1: model steps at control 1, 5, 9, 13, 17; step t shows ⌈(t−1)/4⌉
    np.testing.assert_array_equal(pred[:, 0], pred[:, 1])
    np.testing.assert_array_equal(pred[:, 2], pred[:, 5])
    assert not np.array_equal(pred[:, 5], pred[:, 6])


@pytest.mark.parametrize("k", [1, 3])
def test_a_prefix_is_imagined_first_and_not_scored(k):
    """EFE of candidates after a prefix (the rest of a running plan) = EFE of prefix+candidate
    sequences with the prefix's steps dropped; at k = 1 exactly the plain rollout's numbers."""
    from worldmodel_util import tiny_engine

    eng = tiny_engine() if k == 1 else tiny_strided(k)
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    b = eng.observe(eng.initial(), (0.0, 0.0), frame)
    cand = rng.uniform(-0.1, 0.3, (3, 9, 2)).astype(np.float32)
    prefix = rng.uniform(-0.1, 0.3, (4, 2)).astype(np.float32)
    goal = eng.feature(frame)
    epi, ext = eng.efe(b, cand, goal, 1, 2, seed=5, prefix=prefix)
    assert epi.shape == (3, 9)
    whole = np.concatenate([np.broadcast_to(prefix, (3, 4, 2)), cand], axis=1)
    e2, x2 = eng.efe(b, whole, goal, 1, 2, seed=5)
    np.testing.assert_allclose(epi, e2[:, 4:], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ext, x2[:, 4:], rtol=1e-5, atol=1e-6)


def test_efe_request_prefix_is_validated():
    from aifnav import protocol

    cand = np.zeros((2, 8, 2), np.float32)
    with pytest.raises(ValueError, match="prefix needs min_belief_step"):
        protocol.EfeRequest(candidates=cand, prefix=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="prefix must have shape"):
        protocol.EfeRequest(candidates=cand, prefix=np.zeros((3, 3)), min_belief_step=4)
    with pytest.raises(ValueError, match="prefix: steps 300 exceeds"):
        protocol.EfeRequest(candidates=cand, prefix=np.zeros((300, 2)), min_belief_step=4)
    req = protocol.EfeRequest(candidates=cand, prefix=np.ones((3, 2)), min_belief_step=4)
    back = protocol.decode(protocol.EfeRequest, req.encode())
    np.testing.assert_array_equal(back.prefix, np.ones((3, 2), np.float32))

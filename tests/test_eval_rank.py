"""``aifnav eval rank`` on random tiny models in the real sim room: the sim side tells the truth
(rendered frames along each candidate, progress), the model side reacts to what the model does."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from aifnav.eval import rank
from aifnav.models.policy.config import model_config
from aifnav.models.policy.registry import POLICIES
from aifnav.models.worldmodel.config import FeatureConfig, world_model_config
from aifnav.models.worldmodel.feature import FeatureEncoder
from aifnav.models.worldmodel.registry import build_world_model
from aifnav.presets import FEATURE_PRESETS, apply_preset


def args(**kw) -> argparse.Namespace:
    base = dict(seed=5, states=2, warmup=3, candidates=3, horizon=8, M=1, N=2, n=10,
                variant="main", threads=1)
    return argparse.Namespace(**{**base, **kw})


@pytest.fixture(scope="module")
def states():
    torch.manual_seed(0)
    policy = POLICIES["diffusion"](model_config("diffusion", "tiny")).eval()
    return rank.sample_states(policy, args())


def test_sim_truth_of_each_state(states):
    assert len(states) == 2
    for st in states:
        assert st.candidates.shape == (3, 8, 2)
        assert st.cand_frames.shape == (3, 8, 60, 80, 3) and st.cand_frames.dtype == np.uint8
        assert st.cmd_frames.shape == (len(rank.COMMANDS), 8, 60, 80, 3)
        assert st.warm_frames.shape == (4, 60, 80, 3) and st.warm_actions.shape == (3, 2)
        stop = list(rank.COMMANDS).index("stop")
        # standing still, the camera keeps seeing the decision frame
        np.testing.assert_array_equal(st.cmd_frames[stop, -1], st.warm_frames[-1])
        forward = list(rank.COMMANDS).index("forward")
        assert np.abs(st.cmd_frames[forward, -1].astype(int) - st.warm_frames[-1]).mean() > 1
        assert np.isfinite(st.cand_progress).all()


def tiny_models(zero_actions: bool):
    torch.manual_seed(1)
    model = build_world_model(world_model_config("mtrssm", "tiny")).eval()
    if zero_actions:  # a transition that cannot see the command
        with torch.no_grad():
            model.f_l.lin.weight[:, -2:] = 0.0
    feature = FeatureEncoder(apply_preset(FeatureConfig(), FEATURE_PRESETS, "tiny")).eval()
    return model, feature


def test_a_model_blind_to_actions_has_zero_sensitivity(states):
    model, feature = tiny_models(zero_actions=True)
    entry, strips = rank.evaluate_model(model, feature, states, args())
    # zero up to float round-off: the candidates' batches are summed in different orders
    assert entry["action_sensitivity"] == {"8": pytest.approx(0.0, abs=1e-9)}
    assert len(strips) == 2


def test_entry_keys_and_bounds(states, tmp_path):
    model, feature = tiny_models(zero_actions=False)
    entry, strips = rank.evaluate_model(model, feature, states, args())
    assert entry["action_sensitivity"]["8"] > 0
    assert set(entry["rank_fidelity"]) == {"extrinsic", "epistemic", "G_progress",
                                           "extrinsic_progress", "rendered_extrinsic_progress",
                                           "bump_collisions"}
    c = entry["collisions"]
    assert c["fewest"] <= c["random"] + 1e-9 and c["fewest"] <= c["efe"] + 1e-9
    p = entry["progress_m"]
    assert p["oracle"] >= p["efe"] - 1e-9 and p["oracle"] >= p["random"] - 1e-9
    rank.save_strip(tmp_path / "strip.png", strips, "tiny")
    assert (tmp_path / "strip.png").stat().st_size > 1000
    text = rank.table({"tiny": entry}, args())
    assert "| tiny |" in text and "8 steps" in text


def test_a_strided_model_is_scored_on_the_same_control_steps(states):
    """A model stepping every 4 control steps imagines 8 steps as 2 and reads every 4th
    rendered frame; its entry has the same keys and horizons as any other model's."""
    torch.manual_seed(1)
    model = build_world_model(world_model_config("mtrssm", "tiny", step_stride=4)).eval()
    _, feature = tiny_models(zero_actions=False)
    frames = rank.imagine_frames(model, model.initial(1), torch.zeros(2, 8, 2), 0)
    assert frames.shape[:2] == (2, 8)
    assert torch.equal(frames[:, 0], frames[:, 3]) and torch.equal(frames[:, 4], frames[:, 7])
    entry, _ = rank.evaluate_model(model, feature, states, args())
    assert set(entry["action_sensitivity"]) == {"8"} and entry["action_sensitivity"]["8"] > 0
    # a bump head answers a bump term; its Spearman with the true collisions is reported
    torch.manual_seed(1)
    bumpy = build_world_model(world_model_config("mtrssm", "tiny", bump_head=True)).eval()
    entry, _ = rank.evaluate_model(bumpy, feature, states, args())
    assert "bump_collisions" in entry["rank_fidelity"] and "efe" in entry["collisions"]
    assert np.isfinite(entry["progress_m"]["efe"])


def test_an_outcome_model_replaces_the_imagined_extrinsic_and_bump_terms(states):
    """With an outcome model the extrinsic term ranked is its own (from the decision's two
    latest frames), not the world model's imagination: the extrinsic fidelity changes, the
    epistemic one (still the world model's) does not."""
    from aifnav.models.worldmodel.config import OutcomeConfig
    from aifnav.models.worldmodel.outcome import OutcomeModel

    model, feature = tiny_models(zero_actions=False)
    torch.manual_seed(2)
    outcome = OutcomeModel(OutcomeConfig(channels=(4, 4), hidden=16, action_embed=4,
                                         pool_hw=(2, 2),
                                         feature_dim=feature.cfg.out_dim)).eval()
    plain, _ = rank.evaluate_model(model, feature, states, args())
    read, _ = rank.evaluate_model(model, feature, states, args(), outcome)
    assert read["rank_fidelity"]["epistemic"] == plain["rank_fidelity"]["epistemic"]
    assert read["breakdown"]["per_decision"]["extrinsic"] != \
        plain["breakdown"]["per_decision"]["extrinsic"]
    assert np.isfinite(read["rank_fidelity"]["bump_collisions"]) or \
        all(s.cand_collisions.min() == s.cand_collisions.max() for s in states)

"""Requests of several robots batched into one forward pass give each robot the numbers it would
get alone: the world model's EFE terms (``Engine.efe_many``) and the policies' proposals
(``propose_batch``), on the committed models' real weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from aifnav.models.checkpoint import load_feature, load_policy, load_world_model
from aifnav.models.worldmodel.engine import EfeCall, Engine

ROOT = Path(__file__).resolve().parent.parent


def _robots(eng: Engine, rng: np.random.Generator, k: int = 3) -> list:
    """``k`` robots, each with its own belief (its own frames and actions) and goal."""
    beliefs, goals = [], []
    for r in range(k):
        torch.manual_seed(r)  # observe samples the posterior from the global RNG
        b = eng.initial()
        for _ in range(2 + r):  # strided models: a different number of pending actions each
            frame = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
            b = eng.observe(b, tuple(rng.uniform(-0.2, 0.3, 2)), frame)
        beliefs.append(b)
        goals.append(eng.feature(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)))
    return list(zip(beliefs, goals, strict=True))


@pytest.mark.parametrize("name", ["mtrssm", "mtrssm-stride-bump"])
def test_batched_efe_of_three_robots_equals_each_alone(name):
    eng = Engine(load_world_model(ROOT / "models" / name),
                 load_feature(ROOT / "models" / "feature"), torch.device("cpu"))
    rng = np.random.default_rng(0)
    calls = []
    # different candidate counts, T_F, prefixes (the rest of a running plan) and M × N per robot
    shapes = [(4, 12, None, 2, 2), (2, 16, 5, 1, 3), (3, 12, 3, 2, 1)]
    for (belief, goal), (n, t, p, m, nn) in zip(_robots(eng, rng), shapes, strict=True):
        cand = rng.uniform(-0.1, 0.3, (n, t, 2)).astype(np.float32)
        prefix = None if p is None else rng.uniform(0, 0.2, (p, 2)).astype(np.float32)
        calls.append(EfeCall(belief, cand, goal, m, nn, int(rng.integers(1000)), prefix))
    together = eng.efe_many(calls, with_bump=True)
    for call, got in zip(calls, together, strict=True):
        alone = eng.efe(*call, with_bump=True)
        assert got[0].shape == (len(call.candidates), call.candidates.shape[1])
        assert (got[2] is None) == (alone[2] is None) == (not name.endswith("bump"))
        for a, b in zip(got, alone, strict=True):
            if a is not None:
                np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # and the batch is not trivially equal: the robots' terms differ
    assert not np.allclose(together[0][0][:2, :12], together[2][0][:2, :12])


@pytest.mark.parametrize("kind", ["diffusion", "gsp"])
def test_batched_proposals_of_three_robots_equal_each_alone(kind):
    from aifnav.models.policy.actions import ProposeCall
    from aifnav.models.policy.registry import propose_batch

    policy = load_policy(ROOT / "models" / kind, "cpu")
    rng = np.random.default_rng(1)
    calls = [ProposeCall(rng.integers(0, 255, (2, 240, 320, 3), dtype=np.uint8),
                         rng.uniform(0, 0.2, (2, 2)).astype(np.float32), k, seed, n)
             for k, seed, n in ((8, 3, 0), (2, 4, 5), (5, 9, 1))]
    together = propose_batch(policy, calls)
    for call, got in zip(calls, together, strict=True):
        alone = policy.propose(*call)
        assert got.shape == alone.shape == (call.num_candidates, 2 + 64, 2)
        np.testing.assert_allclose(got, alone, rtol=1e-4, atol=1e-5)
        past = np.broadcast_to(call.past_actions, (len(got), 2, 2))
        np.testing.assert_array_equal(got[:, :2], past)  # what was executed
    assert not np.allclose(together[0][:2], together[1][:2])

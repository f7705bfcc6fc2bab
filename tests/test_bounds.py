"""The bounds of ``eval nav`` (random pick, ground-truth oracle, perfect imagination) as the
world model's stand-in over real Zenoh, beside the sim bridge and the selector."""

from __future__ import annotations

import argparse
import json
import math
import signal
import time

import numpy as np
import pytest
from conftest import wait_alive
from worldmodel_util import tiny_engine

from aifnav import protocol, transport
from aifnav.eval import belief, nav, rank
from aifnav.eval.bounds import Decision, OracleBound, build_bound
from aifnav.eval.truth import rendered_terms, rollout
from aifnav.method import resolve
from aifnav.models import efe
from aifnav.sim.room import Room
from aifnav.stack import Stack, StackSpec
from services.robot_bridge.service import Bridge, BridgeConfig
from services.robot_bridge.sim import SimBackend
from services.selector.service import Selector, SelectorConfig
from services.worldmodel.scorer import BoundService

WALL = (1.5, 0.8, -math.pi / 2)  # 0.8 m from the entrance wall (y = 0), facing it
GOAL = (1.5, 2.0, math.pi / 2)  # behind the robot at WALL
FREE = (2.8, 1.2, 0.0)  # open floor


def _commands(*segments) -> np.ndarray:
    """(T, 2) from (steps, v, w) segments."""
    return np.concatenate([np.tile([[v, w]], (k, 1)) for k, v, w in segments]).astype(np.float32)


TOWARD = _commands((16, 0.0, 1.0), (16, 0.3, 0.0))  # turn round (3.2 rad), drive 0.96 m north
INTO_WALL = _commands((32, 0.3, 0.0))  # straight on into the entrance wall
AWAY = _commands((8, 0.0, 1.0), (24, 0.3, 0.0))  # turn to the east, drive 1.4 m east


def _goal(pose, truth_pose=None, room="main") -> protocol.Goal:
    truth_pose = truth_pose or pose
    with Room() as r:
        r.reset(pose)
        image = r.render()
    return protocol.Goal(image=protocol.Image.from_array(image, "png"), name="test",
                         stamp=time.time(), truth=protocol.GoalTruth(
                             pose=protocol.Pose2D(x=truth_pose[0], y=truth_pose[1],
                                                  yaw=truth_pose[2]), room=room))


def _efe(session, candidates, timeout=60.0, **kw) -> protocol.EfeReply:
    req = protocol.EfeRequest(candidates=np.asarray(candidates, np.float32), M=1, N=1, **kw)
    return transport.request(session, protocol.key_efe(), req, protocol.EfeReply, timeout)


def _reset(session, pose, episode):
    req = protocol.BridgeResetRequest(pose=protocol.Pose2D(x=pose[0], y=pose[1], yaw=pose[2]),
                                      episode=episode)
    return transport.request(session, protocol.key_bridge_reset(), req, protocol.Observation,
                             10.0)


def _until(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


@pytest.fixture
def bridged(zenoh_pair):
    """A lockstep sim bridge on one peer; ``start(kind, engine)`` a bound on the same peer."""
    a, b, ep = zenoh_pair
    backend = SimBackend(start=FREE)
    bridge = Bridge(a, backend, BridgeConfig(backend="sim", lockstep=True, monitor=False)).start()
    services = []

    def start(kind, engine=None, **kw):
        svc = BoundService(a, build_bound(kind, engine, **kw), engine=engine).start()
        services.append(svc)
        wait_alive(b, protocol.key_alive("tb4", "worldmodel", f"bound-{kind}"))
        return svc

    yield a, b, ep, start
    for svc in services:
        svc.close()
    bridge.close()
    backend.close()


def test_oracle_ranks_toward_the_goal_above_away_and_into_the_wall(bridged):
    a, b, _, start = bridged
    start("oracle")
    b.put(protocol.key_goal(), _goal(GOAL).encode())
    _reset(b, WALL, episode=3)
    rep = _efe(b, [AWAY, INTO_WALL, TOWARD], min_belief_step=0, episode=3)
    assert rep.world_model == "bound-oracle" and rep.extrinsic.shape == (3, 32)
    assert (rep.epistemic == 0).all()
    away, wall, toward = rep.extrinsic.mean(1)
    assert toward < away and toward < wall, rep.extrinsic.mean(1)
    assert rep.extrinsic[2, -1] == 0.0  # the goal area is entered: nothing left to go
    assert efe.select(efe.combine(rep.epistemic, rep.extrinsic, 0)) == 2


def test_oracle_collisions_cost_and_a_prefix_is_driven_first():
    bound = OracleBound()
    with Room() as room:
        ahead = rollout(room, WALL, _commands((4, 0.3, 0.0))).poses[-1]
    # the same candidates from where a 4-step prefix leaves the robot, or with the prefix
    cand = np.stack([TOWARD, INTO_WALL])
    d_prefix = Decision(cand, _commands((4, 0.3, 0.0)), pose=WALL, goal=GOAL)
    d_after = Decision(cand, np.zeros((0, 2)), pose=tuple(ahead), goal=GOAL)
    with_prefix = bound.score(d_prefix).extrinsic
    after = bound.score(d_after).extrinsic
    assert with_prefix.shape == (2, 32) and np.allclose(with_prefix, after, atol=1e-5)
    free = OracleBound(collision_m=0.0).score(d_after)[1]
    assert (after[1] - free[1] >= 0).all() and after[1, -1] - free[1, -1] >= 1.0  # one bump
    bound.close()


def test_random_is_a_uniform_pick_seeded_by_the_request(bridged):
    a, b, _, start = bridged
    start("random")
    cand = np.zeros((8, 16, 2), np.float32)
    picks = []
    for seed in range(400):
        rep = _efe(b, cand, seed=seed)
        assert (rep.epistemic == 0).all() and np.ptp(rep.extrinsic, axis=1).max() == 0
        picks.append(efe.select(efe.combine(rep.epistemic, rep.extrinsic, seed % 30)))
    counts = np.bincount(picks, minlength=8)
    assert counts.min() >= 25 and counts.max() <= 78, counts  # 50 ± 4 sd each
    again = _efe(b, cand, seed=7)
    assert efe.select(efe.combine(again.epistemic, again.extrinsic, 0)) == picks[7]


def test_render_terms_are_rank_rendered_terms_from_the_true_pose(bridged):
    a, b, _, start = bridged
    engine = tiny_engine()
    svc = start("render", engine)
    goal = _goal(GOAL)
    b.put(protocol.key_goal(), goal.encode())
    _reset(b, FREE, episode=4)
    _until(lambda: svc.gate.current == 4 and svc.step == 0)  # else it answers from the prior
    cand = np.stack([_commands((8, 0.3, 0.0)), _commands((8, 0.0, 1.0)),
                     _commands((8, 0.2, -0.5))])
    rep = _efe(b, cand, seed=5, min_belief_step=0, episode=4)
    assert rep.world_model == "bound-render" and rep.belief_step == 0
    assert rep.epistemic.shape == rep.extrinsic.shape == (3, 8)
    # eval rank's computation: drive from the pose, render, the terms on those frames
    with Room() as room:
        frames = np.stack([rank.drive(room, FREE, c, engine.hw)[0] for c in cand])
    goal_f = engine.feature(goal.image.to_array())
    epi, ext = rendered_terms(engine.model, engine.feature_net, svc.belief, cand, frames, goal_f,
                              5)
    assert np.allclose(rep.extrinsic, ext.numpy(), atol=1e-5)
    assert np.allclose(rep.epistemic, epi.numpy(), atol=1e-5)
    assert (rep.epistemic >= 0).all() and np.ptp(rep.extrinsic.mean(1)) > 0


def test_render_bump_is_the_expected_surprise_of_the_true_bumper_state():
    engine = tiny_engine()
    goal_f = engine.feature(_goal(GOAL).image.to_array())
    bound = build_bound("render", engine, bump=True)
    spin = _commands((32, 0.0, 1.0))  # turning in place touches nothing
    d = Decision(np.stack([INTO_WALL, spin]), np.zeros((0, 2)), pose=WALL,
                 belief=engine.initial(), goal_feature=goal_f)
    terms = bound.score(d)
    with Room() as room:
        pressed = rollout(room, WALL, INTO_WALL).blocked
    assert terms.bump.shape == (2, 32) and pressed.any() and not pressed[0]
    # −log ε on every step the bumper is pressed, −log(1 − ε) on every other
    hit, miss = -math.log(0.01), -math.log1p(-0.01)
    assert np.allclose(terms.bump[0], np.where(pressed, hit, miss), atol=1e-5)
    assert np.allclose(terms.bump[1], miss, atol=1e-6)
    assert efe.select(efe.combine(terms.epistemic, 0 * terms.extrinsic, 5, "only-extrinsic",
                                  terms.bump)) == 1
    assert build_bound("render", engine).score(d).bump is None
    with pytest.raises(ValueError, match="only the render bound"):
        build_bound("oracle", bump=True)
    bound.close()


def test_render_higher_kl_is_the_slow_levels_kl_while_filtering_the_rendered_frames():
    """render-higher-kl: the same frames and filter as render, the epistemic value the slow
    level's KL[q^h ‖ p^h] of every step (the default method's value, apart from imagining)."""
    import torch

    from aifnav.models.worldmodel.belief import kl_categorical

    engine = tiny_engine()
    goal_f = engine.feature(_goal(GOAL).image.to_array())
    cand = np.stack([TOWARD, AWAY])
    d = Decision(cand, np.zeros((0, 2)), pose=FREE, belief=engine.initial(), goal_feature=goal_f,
                 seed=3)
    higher = build_bound("render", engine, epistemic="higher-kl").score(d)
    lower = build_bound("render", engine).score(d)
    with Room() as room:
        frames = np.stack([rollout(room, FREE, c, engine.hw).frames for c in cand])
    gen = torch.Generator().manual_seed(3)
    b, kls = engine.initial().repeat(2), []
    images = torch.from_numpy(frames).float().div(255).movedim(-1, -3)
    with torch.no_grad():
        for k in range(cand.shape[1]):
            b, st = engine.model.observe(b, torch.from_numpy(cand[:, k]), images[:, k], gen)
            kls.append(kl_categorical(st["post_h"], st["prior_h"]))
    assert np.allclose(higher.epistemic, torch.stack(kls, 1).numpy(), atol=1e-5)
    assert np.allclose(higher.extrinsic, lower.extrinsic)
    assert not np.allclose(higher.epistemic, lower.epistemic)
    assert resolve("render-higher-kl").efe.epistemic == "higher-kl"
    with pytest.raises(ValueError, match="epistemic must be one of"):
        rendered_terms(engine.model, engine.feature_net, d.belief, cand, frames, goal_f, 0,
                       "place")


def test_bounds_refuse_without_the_goal_truth(bridged):
    a, b, _, start = bridged
    start("oracle")
    goal = _goal(GOAL).model_copy(update={"truth": None})
    b.put(protocol.key_goal(), goal.encode())
    _reset(b, WALL, episode=5)
    with pytest.raises(transport.RemoteError, match="Goal.truth"):
        _efe(b, [TOWARD], min_belief_step=0, episode=5)


def _wm_method(cmd: list[str]):
    return resolve(cmd[cmd.index("--method") + 1])


def test_the_stack_starts_a_bound_in_the_world_models_place(tmp_path):
    cmds = {k: Stack(StackSpec(method=resolve(k)), tmp_path / k).commands()["worldmodel"]
            for k in ("paper", "random", "oracle", "render")}
    assert cmds["paper"][:2] == ["serve", "worldmodel"]
    for kind in ("random", "oracle", "render"):
        assert cmds[kind][:2] == ["serve", "bound"]
        assert _wm_method(cmds[kind]).world_model.bound == kind
    leased = Stack(StackSpec(method=resolve("oracle"), lease_ms=3000), tmp_path).commands()
    assert all(cmd[-2:] == ["--lease-ms", "3000"] for cmd in leased.values())


def test_the_outcome_ablations_swap_one_part_and_keep_the_outcome_model():
    for name, section, value in (("outcome-rssm", "world_model", "rssm"),
                                 ("outcome-gsp", "policy", "gsp"),
                                 ("outcome-cem", "policy", "cem")):
        cfg = resolve(name)
        assert cfg.world_model.outcome == "outcome", name
        assert getattr(cfg, section).kind == value, name
    assert resolve("outcome-cem").policy.checkpoint is None


def test_the_selector_variants_of_the_outcome_stack():
    """nobump: the paper's two-term G on the outcome model; replan16: plans of 16 steps."""
    for name in ("outcome-nobump", "outcome-extrinsic-nobump", "outcome-replan16"):
        cfg = resolve(name)
        assert cfg.world_model.outcome == "outcome", name
        assert cfg.efe.bump_term == ("nobump" not in name), name
        assert cfg.planning.execute == (16 if "replan16" in name else 32), name
        assert (cfg.efe.mode == "only-extrinsic") == ("extrinsic" in name), name


# ------------------------------------------------------------------ one trial through eval nav


class StandInPolicy:
    """Three fixed candidates of 16 steps: forward, a left arc, a right arc."""

    def __init__(self, session):
        cand = np.zeros((3, 2 + 16, 2), np.float32)
        cand[:, 2:] = np.asarray([[0.2, 0.0], [0.15, 0.6], [0.15, -0.6]])[:, None]
        reply = protocol.ProposeReply(candidates=cand, policy_kind="stand-in", infer_ms=1.0)

        def propose(q):
            q.reply(q.key_expr, reply.encode())

        self.decls = [session.declare_queryable(protocol.key_propose(), propose),
                      transport.declare_alive(session, "tb4", "policy", "stand-in")]

    def close(self):
        for d in self.decls:
            d.undeclare()


ONE_SAMPLE = {"sampling": {"M": 1, "N": 1}, "planning": {"efe_timeout": 120}}


def _nav_args(argv):
    parser = argparse.ArgumentParser()
    nav.add_args(parser)
    return parser.parse_args(argv)


def _nav_run(a, b, ep, kind, out, world_model: dict, *flags):
    """One lockstep trial of case 1 through ``eval nav`` against a stand-in policy and a real
    selector of bound ``kind`` (its ``world_model`` fields overridden); the method it ran."""
    policy = StandInPolicy(b)
    cfg = resolve(kind, overrides={**ONE_SAMPLE, **({"world_model": world_model}
                                                    if world_model else {})})
    selector = Selector(a, SelectorConfig(method=cfg, seed=0)).start()
    old = signal.getsignal(signal.SIGTERM)
    wm = [t for k, v in world_model.items() for t in (f"--world_model.{k}", str(v))]
    try:
        args = _nav_args(["--method", kind, "--sampling.M", "1", "--sampling.N", "1",
                          "--planning.efe_timeout", "120", *wm, "--trials", "1", "--limit", "1",
                          *flags, "--out", str(out), "--connect", ep, "--mode", "client",
                          "--no-multicast-scouting"])
        assert nav.run(args) == 0
    finally:
        signal.signal(signal.SIGTERM, old)
        selector.close()
        policy.close()
    return cfg


# the belief bound on a coarse view lattice (the default one costs minutes to render; this
# test checks the trial's plumbing, not the belief, and each heading is a render a cell)
COARSE = {"belief_res": 0.5, "belief_headings": 4}


@pytest.mark.parametrize("kind", ["random", "oracle", "render", "belief"])
def test_one_lockstep_trial_per_bound_through_eval_nav(bridged, kind, tmp_path, monkeypatch):
    a, b, ep, start = bridged
    engine = tiny_engine() if kind == "render" else None
    monkeypatch.setattr(belief, "CACHE", tmp_path / "cache")
    start(kind, engine, **(COARSE if kind == "belief" else {}))
    cfg = _nav_run(a, b, ep, kind, tmp_path, COARSE if kind == "belief" else {},
                   "--max-steps", "8")
    out = tmp_path / f"{kind}-main"
    row = json.loads((out / "trials.jsonl").read_text().splitlines()[0])
    assert row["method"] == kind and row["steps"] >= 8 and row["decisions"] >= 1
    first = row["reports"][0]
    assert first["world_model"] == f"bound-{kind}" and first["step"] == 0
    assert np.allclose(first["pose"], [1.6, 3.9, -1.75], atol=1e-5)  # case 1 starts at pattern 1
    assert len(first["epistemic"]) == len(first["extrinsic"]) == len(first["G"]) == 3
    arrays = np.load(out / "decisions" / "case_1_0.npz")
    d = len(row["reports"])
    assert arrays["candidates"].shape == (d, 3, 18, 2) and arrays["extrinsic"].shape == (d, 3, 16)
    assert arrays["chosen"][0] == first["chosen"] and arrays["pose"].shape == (d, 3)
    table = (tmp_path / "table-main.md").read_text()
    assert nav.BOUNDS[kind] in table and cfg.label() in table  # the row names what it ran
    assert resolve(out / "method.json") == cfg and row["method_label"] == cfg.label()
    assert first["method"] == cfg.label()


def test_a_query_of_an_episode_that_is_over_is_refused_at_once(bridged):
    a, b, _, start = bridged
    start("random")
    _reset(b, FREE, episode=6)
    # episode 6 is over before its step 5 ever came: said by an episode message, as eval nav
    # says it (one observation of episode 7 alone is held, issue 23: aifnav/episodes.py)
    b.put(protocol.key_episode(), protocol.Episode(episode=7).encode())
    _reset(b, FREE, episode=7)
    t0 = time.monotonic()
    with pytest.raises(transport.RemoteError, match="episode 6 is over"):
        _efe(b, [TOWARD], min_belief_step=5, episode=6)
    assert time.monotonic() - t0 < 5.0


def test_a_kidnapped_trial_goes_on_in_the_bridges_new_episode(bridged, tmp_path):
    """--kidnap: at the step, the robot is put down elsewhere; the bridge begins an episode of
    its own and the trial follows it, its steps counted on, decisions of both episodes kept."""
    a, b, ep, start = bridged
    start("random")
    _nav_run(a, b, ep, "random", tmp_path, {}, "--max-steps", "40", "--kidnap", "16")
    out = tmp_path / "random-main-kidnap16"
    row = json.loads((out / "trials.jsonl").read_text().splitlines()[0])
    spec = row["spec"]
    assert spec["kidnap_step"] == 16 and len(spec["kidnap_pose"]) == 3
    assert row["steps"] >= 40 and not row["retries"]
    arrays = np.load(out / "decisions" / "case_1_0.npz")
    steps, poses = arrays["step"], arrays["pose"]
    after = steps > 16
    assert after.any() and (~after).any()  # decisions before the kidnap and after it
    # the first decision after it starts where the robot was put down, not where it was: the
    # new episode's step 0 is trial step 18 (after the step in the air), and the selector may
    # take a few steps to see the bridge's episode (on a busy machine up to 6 were seen), the
    # robot moving at most 0.06 m a step meanwhile
    first = int(np.argmax(after))
    assert 18 <= steps[first] <= 30, steps
    put, here = np.asarray(spec["kidnap_pose"][:2]), poses[first][:2]
    assert np.hypot(*(here - put)) < 0.1 + 0.06 * (steps[first] - 18)
    assert np.hypot(*(here - put)) < np.hypot(*(here - poses[first - 1][:2]))  # not the old
    assert (tmp_path / "table-main-kidnap16.md").exists()

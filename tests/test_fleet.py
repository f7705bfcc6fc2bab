"""One world-model service and one policy service serving a fleet over real Zenoh (issue 12):
requests of several robots that arrive together go into one batched pass, each robot gets the
numbers it would get alone, one robot's flood does not starve the others, and a bad request
fails alone. ``benchmarks/fleet.py`` measures the fleet as it would run (issue 24): the default
method, rendered frames, each robot's idle share."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
import zenoh
from conftest import wait_alive
from policy_util import serving
from worldmodel_util import tiny_engine

from aifnav import method, protocol, transport
from aifnav.models.policy.config import model_config
from aifnav.models.policy.registry import POLICIES
from services.worldmodel.service import WorldModelService

BLOCK = zenoh.CongestionControl.BLOCK
ROBOTS = ["r0", "r1", "r2"]


def _rgb(v):
    return np.random.default_rng(v).integers(0, 255, (240, 320, 3), dtype=np.uint8)


def _obs(robot, step):
    return protocol.Observation(robot=robot, episode=1, step=step, stamp=0.0,
                                image=protocol.Image.from_array(_rgb(100 * step + len(robot)
                                                                     + ord(robot[-1])), "png"),
                                odom=protocol.Pose2D(x=0, y=0, yaw=0),
                                action=(0.1, -0.1 * step) if step else (0.0, 0.0))


def _request(k: int, **kw) -> protocol.EfeRequest:
    """Robot k's request: its own candidates, seed and M × N."""
    rng = np.random.default_rng(k)
    return protocol.EfeRequest(candidates=rng.uniform(-0.1, 0.3, (2 + k, 8, 2)).astype(np.float32),
                               M=1 + k % 2, N=2, seed=10 + k, episode=1, **kw)


class Recording:
    """Wraps ``engine.efe_many``: records the candidate counts of each pass's calls; the first
    pass (a slow model) lasts until ``svc`` counts ``loads`` queries queued per robot, so the
    requests sent meanwhile are all there, together, when it ends (whatever the machine's load)."""

    def __init__(self, svc, loads: dict[str, int]) -> None:
        self.svc, self.loads, self.passes = svc, loads, []
        self.real = svc.engine.efe_many
        svc.engine.efe_many = self

    def __call__(self, calls, with_bump=False):
        self.passes.append([len(c.candidates) for c in calls])
        if len(self.passes) == 1:
            deadline = time.monotonic() + 20.0
            while any(self.svc._load[r] < k for r, k in self.loads.items()):
                assert time.monotonic() < deadline, (self.svc._load, self.loads)
                time.sleep(0.02)
            time.sleep(0.05)  # counted just before it is queued
        return self.real(calls, with_bump=with_bump)


@pytest.fixture
def fleet(zenoh_pair):
    a, b, _ = zenoh_pair
    engine = tiny_engine()
    svc = WorldModelService(a, engine, ROBOTS + ["r3"], engine.kind, max_batch=3).start()
    wait_alive(b, protocol.key_alive("r3", "worldmodel", "*"))
    for r in ROBOTS + ["r3"]:
        b.put(protocol.key_goal(r), protocol.Goal(image=protocol.Image.from_array(
            _rgb(ord(r[-1])), "png")).encode())
        b.put(protocol.key_episode(r), protocol.Episode(episode=1).encode())
        for step in range(3):
            b.put(protocol.key_obs(r), _obs(r, step).encode(), congestion_control=BLOCK)
    yield svc, engine, b
    svc.close()


def _ask(b, robot, req, out, timeout=20.0):
    """Send now, collect the reply (or the error text) into ``out[robot]`` on a thread."""
    handle = b.get(protocol.key_efe(robot), payload=req.encode(), timeout=timeout,
                   consolidation=zenoh.ConsolidationMode.NONE)

    def collect():
        for reply in handle:
            out.setdefault(robot, []).append(
                protocol.decode(protocol.EfeReply, reply.ok.payload.to_bytes())
                if reply.ok is not None else reply.err.payload.to_bytes().decode())
    t = threading.Thread(target=collect)
    t.start()
    return t


def test_efe_requests_that_arrive_together_are_one_batch_and_equal_each_robot_alone(fleet):
    svc, engine, b = fleet
    # the first pass (r3 alone) is slow; r0–r2 ask meanwhile and are answered by one pass
    rec = Recording(svc, {"r0": 1, "r1": 1, "r2": 1})
    got: dict = {}
    threads = [_ask(b, "r3", _request(3, min_belief_step=2), got)]
    time.sleep(0.3)
    threads += [_ask(b, r, _request(k, min_belief_step=2), got) for k, r in enumerate(ROBOTS)]
    for t in threads:
        t.join(30)
    # r0–r2 ask within microseconds of each other: one pass, in whatever order they arrived
    assert [sorted(p) for p in rec.passes] == [[5], [2, 3, 4]], rec.passes
    for k, r in enumerate(ROBOTS):
        (reply,) = got[r]
        req = _request(k)
        assert reply.belief_step == 2 and reply.epistemic.shape == (2 + k, 8)
        state = svc.robots[r]
        alone = engine.efe(state.belief, req.candidates, state.goal_feature, req.M, req.N,
                           req.seed)
        np.testing.assert_allclose(reply.epistemic, alone[0], rtol=1e-4, atol=1e-5)
        # an untrained f: extrinsic terms ~1e-8, so relative only
        np.testing.assert_allclose(reply.extrinsic, alone[1], rtol=1e-3, atol=0)
    # the robots' answers differ: each was imagined from its own belief
    assert not np.allclose(got["r0"][0].extrinsic[:2], got["r1"][0].extrinsic[:2], rtol=1e-3,
                           atol=0)


def test_a_flooding_robot_takes_one_slot_a_pass_and_starves_nobody(fleet):
    svc, engine, b = fleet
    rec = Recording(svc, {"r0": 7, "r1": 1, "r2": 1})
    got: dict = {}
    threads = [_ask(b, "r0", _request(0), got)]  # holds the worker until all have come
    time.sleep(0.3)
    threads += [_ask(b, "r0", _request(0), got) for _ in range(6)]  # r0 floods
    time.sleep(0.2)
    threads += [_ask(b, "r1", _request(1), got), _ask(b, "r2", _request(2), got)]
    for t in threads:
        t.join(30)
    assert len(got["r0"]) == 7 and len(got["r1"]) == len(got["r2"]) == 1
    # pass 2 serves r0's oldest waiting request beside r1 and r2, not r0's whole backlog first
    # (r1's and r2's asks leave together: either may arrive first)
    assert sorted(rec.passes[1]) == [2, 3, 4], rec.passes
    assert all(p == [2] for p in rec.passes[2:]) and len(rec.passes) == 7


def test_a_bad_request_in_a_batch_fails_alone_and_the_service_keeps_serving(fleet):
    svc, engine, b = fleet
    rec = Recording(svc, {"r0": 1, "r1": 1, "r2": 1})
    real = rec.real

    def fussy(calls, with_bump=False):
        if any(c.seed == 666 for c in calls):
            raise ValueError("this T_F is too long for the model (a stand-in failure)")
        return real(calls, with_bump=with_bump)

    rec.real = fussy
    got: dict = {}
    threads = [_ask(b, "r3", _request(3), got)]
    time.sleep(0.3)
    bad = _request(1).model_copy(update={"seed": 666})
    threads += [_ask(b, "r0", _request(0), got), _ask(b, "r1", bad, got),
                _ask(b, "r2", _request(2), got)]
    for t in threads:
        t.join(30)
    assert isinstance(got["r0"][0], protocol.EfeReply) and isinstance(got["r2"][0],
                                                                      protocol.EfeReply)
    assert "world model failed: ValueError: this T_F is too long" in got["r1"][0]
    assert transport.request(b, protocol.key_efe("r1"), _request(1), protocol.EfeReply,
                             10.0).epistemic.shape == (3, 8)
    deadline = time.monotonic() + 5.0  # the count drops just after the reply has gone
    while any(svc._load.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert svc.thread.is_alive() and not any(svc._load.values()), svc._load


def test_policy_serves_a_fleet_in_one_batched_pass_equal_to_each_robot_alone(zenoh_pair,
                                                                            monkeypatch):
    from services.policy import service

    a, b, _ = zenoh_pair
    torch.manual_seed(0)
    policy = POLICIES["diffusion"](model_config("diffusion", "tiny")).eval()
    real, passes, arrived = policy.propose_batch, [], []
    put = service.ProposeQueue.put
    monkeypatch.setattr(service.ProposeQueue, "put",
                        lambda self, robot, q: (put(self, robot, q), arrived.append(robot)))

    def recording(calls):
        passes.append(len(calls))
        deadline = time.monotonic() + 20.0
        while len(passes) == 1 and len(arrived) < 4:  # a slow first pass: the others come
            assert time.monotonic() < deadline, arrived
            time.sleep(0.02)
        return real(calls)

    policy.propose_batch = recording
    robots = ["r0", "r1", "r2", "r3"]

    def request(k):
        rng = np.random.default_rng(k)
        return protocol.ProposeRequest(
            images=[protocol.Image.from_array(rng.integers(0, 255, (120, 160, 3), np.uint8),
                                              "png") for _ in range(2)],
            past_actions=rng.uniform(0, 0.2, (2, 2)).astype(np.float32), num_candidates=2 + k,
            seed=k)

    got: dict = {}

    def ask(k):
        got[k] = transport.request(b, protocol.key_propose(robots[k]), request(k),
                                   protocol.ProposeReply, 20.0)

    with serving(a, robots, policy):
        wait_alive(b, protocol.key_alive("r3", "policy", "*"))
        threads = [threading.Thread(target=ask, args=(3,))]
        threads[0].start()
        time.sleep(0.3)
        for k in range(3):
            threads.append(threading.Thread(target=ask, args=(k,)))
            threads[-1].start()
        for t in threads:
            t.join(30)
        # a bad request on one robot is answered with the field it got wrong, the rest go on
        bad = request(1).model_copy(update={"past_actions": np.zeros((3, 2), np.float32)})
        with pytest.raises(transport.RemoteError, match="past_actions"):
            transport.request(b, protocol.key_propose("r1"), bad, protocol.ProposeReply, 10.0)
    assert passes[:2] == [1, 3], passes
    for k in range(4):
        req = request(k)
        alone = policy.propose([im.to_array() for im in req.images], req.past_actions,
                               req.num_candidates, req.seed)
        assert got[k].candidates.shape == (2 + k, 66, 2)
        np.testing.assert_allclose(got[k].candidates, alone, rtol=1e-4, atol=1e-5)


def test_idle_share_counts_every_step_with_no_plan_step_running():
    from benchmarks.fleet import idle_share

    # 2 idle at the window's start (cause before it), 3 waiting for a late plan, 2 after a stop,
    # 1 after plan d ended at its contact onset (its last step bumped)
    ids = ([""] * 2 + ["a"] * 32 + [""] * 3 + ["b"] * 5 + ["stop-1"] + [""] * 2 + ["c"] * 5
           + ["d"] * 4 + [""] + ["e"] * 3)
    bumps = [False] * len(ids)
    bumps[2 + 32 + 3 + 5 + 1 + 2 + 5 + 3] = True  # d's last step
    bumps[5] = True  # a contact in the middle of plan a ends nothing
    assert idle_share(ids, bumps) == {
        "steps": 58, "idle_steps": 8, "idle_share": 8 / 58, "idle_between_plans": 5 / 58,
        "idle_waiting": 3, "idle_stopped": 2, "idle_after_bump": 1}
    assert idle_share(ids)["idle_stopped"] == 3  # without the contacts: every cut plan alike
    # a window that begins inside plan a: a is still whole, the idle after it still late
    late = idle_share(ids, bumps, since=20)
    assert late["steps"] == 38 and late["idle_waiting"] == 3 and late["idle_steps"] == 6
    assert idle_share(["a"] * 10)["idle_share"] == 0.0
    assert idle_share([])["idle_share"] == 1.0  # no step in the window: it did nothing


def test_plan_arrivals_tell_a_re_plan_after_a_bump_from_a_late_plan_and_a_stop():
    from aifnav.eval.plan_runs import bump_ends, plan_arrivals, runs_of

    ids = ["a"] * 32 + [""] + ["b"] * 4 + [""] * 2 + ["c"] * 3 + [""] + ["d"] * 2 + ["e"] * 2
    bumps = [False] * len(ids)
    bumps[32 + 1 + 3] = True  # b ended at a bump
    ends = bump_ends(ids, bumps)
    assert ends == {2}
    assert plan_arrivals(runs_of(ids), ends) == {"in_time": 1, "late": 1, "after_bump": 1,
                                                 "after_stop": 1}
    # counted from step 20 on, inside plan a: a is whole, the idle after it late, as before
    assert plan_arrivals(runs_of(ids), ends, since=20) == {"in_time": 1, "late": 1,
                                                            "after_bump": 1, "after_stop": 1}
    # from step 33 on, b's start: only what follows b counts
    assert plan_arrivals(runs_of(ids), ends, since=33) == {"in_time": 1, "late": 0,
                                                            "after_bump": 1, "after_stop": 1}
    with pytest.raises(ValueError, match="one per step"):
        bump_ends(ids, bumps[:-1])


def test_late_runs_say_where_each_late_plan_came_and_which_plan_ended_the_wait():
    from aifnav.eval.plan_runs import bump_ends, late_runs, plan_arrivals, runs_of

    ids = ["a"] * 32 + [""] + ["b"] * 32 + [""] * 2 + ["c"] * 32 + [""]
    runs, ends = runs_of(ids), bump_ends(ids, [False] * len(ids))
    late = late_runs(runs)
    assert late == [{"step": 32, "idle_steps": 1, "after": "a", "next": "b"},
                    {"step": 65, "idle_steps": 2, "after": "b", "next": "c"},
                    {"step": 99, "idle_steps": 1, "after": "c", "next": ""}]  # not come yet
    assert len(late) == plan_arrivals(runs, ends)["late"]
    assert [r["step"] for r in late_runs(runs, since=40)] == [65, 99]
    # a whole plan whose last step touched something: the wait after it is late all the same,
    # as plan_arrivals counts it (a fleet run counted 1 late plan and placed none)
    bumps = [False] * 31 + [True] + [False] * (len(ids) - 32)
    ends = bump_ends(ids, bumps)
    assert ends == {0} and plan_arrivals(runs, ends)["late"] == 3
    assert [r["step"] for r in late_runs(runs)] == [32, 65, 99]


def test_random_models_write_the_outcome_model_only_where_the_method_reads_one(tmp_path):
    from aifnav.models import checkpoint
    from benchmarks.fleet import random_models

    cfg = method.resolve(method.DEFAULT_METHOD, "tiny")
    assert cfg.world_model.outcome is not None  # the default method reads an outcome model
    random_models("tiny", tmp_path / "default")
    outcome = checkpoint.load_outcome(tmp_path / "default" / cfg.world_model.outcome)
    feature = checkpoint.load_feature(tmp_path / "default" / cfg.world_model.feature)
    assert outcome.cfg.feature_dim == feature.cfg.out_dim == 8  # the tiny f's
    random_models("tiny", tmp_path / "paper", method.resolve("paper", "tiny"))
    assert sorted(p.name for p in (tmp_path / "paper").iterdir()) == ["diffusion", "feature",
                                                                      "mtrssm"]

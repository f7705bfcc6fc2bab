"""Lockstep trials repeat bit for bit (issues 19, 20): the decisions recorded with the selector of
before the method config (tests/golden), and two runs of one trial under the same seed — one
after another trial and after an attempt that failed mid-way — giving identical trials. And the
robot's own use recorded as data (``aifnav collect own``) from the observations alone.

A stack is every service in this process on two Zenoh peers: the sim bridge (lockstep), the world
model, the diffusion policy and the selector of method ``outcome`` at the cpu preset, with the
committed models. Two, one each for the module: the recorded decisions need the cpu preset's
M × N = 2 × 2; the repeated trials and the own-use recording, which compare a run with another
run, take M × N = 1 × 1 and 2 candidates in place of 8 (a sixteenth of the rollouts a decision:
what makes two runs differ does not need eight)."""

from __future__ import annotations

import contextlib
import threading
from pathlib import Path

import numpy as np
import pytest

from aifnav import paths, transport
from aifnav.eval import nav
from aifnav.eval.trial import decision_arrays, render_goal, run_trial, run_with_retries
from aifnav.method import resolve

GOLDEN = Path(__file__).parent / "golden" / "outcome-case4-seed0.npz"


@contextlib.contextmanager
def _stack(cfg, modules: bool = False):
    """``modules``: the diffusion policy samples through its UNet's modules, the code the golden
    decisions were recorded with (its faster plan, the default, equals it to float rounding only:
    tests/test_policy_fast.py)."""
    import zenoh
    from conftest import free_port

    from aifnav.client import Client
    from services.policy import service as policy_service
    from services.robot_bridge.service import Bridge, BridgeConfig
    from services.robot_bridge.sim import SimBackend
    from services.selector.service import Selector, SelectorConfig
    from services.worldmodel.service import WorldModelService, load_engine

    ep = f"tcp/127.0.0.1:{free_port()}"
    a = zenoh.open(transport.local_config(listen=ep))
    b = zenoh.open(transport.local_config(connect=ep))
    backend = SimBackend(start=(2.8, 1.2, 0.0))
    bridge = Bridge(a, backend, BridgeConfig(backend="sim", lockstep=True, monitor=False)).start()
    engine = load_engine(cfg, paths.MODELS, "cpu")
    wm = WorldModelService(a, engine, ["tb4"], engine.kind, method_label=cfg.label()).start()
    policy = policy_service.build_policy(cfg, paths.MODELS, a)
    policy.use_plan = not modules
    stop = threading.Event()
    serving = threading.Thread(target=policy_service.serve, daemon=True,
                               args=(a, "tb4", policy, stop, 16, cfg.label()))
    serving.start()
    selector = Selector(a, SelectorConfig(method=cfg, seed=0)).start()
    client = Client(b)
    try:
        client.wait_for(["bridge", "policy", "worldmodel", "selector"], timeout=30)
        yield client, cfg, ep
    finally:
        client.close()
        selector.close()
        stop.set()
        serving.join()
        wm.close()
        bridge.close()
        backend.close()
        b.close()
        a.close()


@pytest.fixture(scope="module")
def stack():
    """The cpu preset: what the golden decisions were recorded with."""
    with _stack(resolve("outcome"), modules=True) as s:
        yield s


SMALL = {"candidates": 2, "M": 1, "N": 1}


@pytest.fixture(scope="module")
def small_stack():
    """2 candidates, M × N = 1 × 1: where a run is compared with another run, not with a
    recording."""
    with _stack(resolve(overrides={"sampling": SMALL})) as s:  # the default method
        yield s


def _case(case_id: str, seed: int = 0):
    return next(s for s in nav.trial_specs("main", 1, seed) if s.case_id == case_id)


def test_a_lockstep_run_repeats_the_decisions_recorded_before_the_move(stack):
    """Case 4 (wall-facing start), method outcome at the cpu preset, selector seed 0, the
    committed models: every decision's candidates, terms, G and choice equal those the selector
    of before issue 19 made (recorded with that code, its seeds from the episode id), bit for
    bit."""
    client, cfg, _ = stack
    assert client.plan_report().method == cfg.label()
    spec = _case("4")
    assert spec.exploration
    spec.seed, spec.episode = None, 7  # as it was recorded: before trials had seeds
    result = run_trial(client, spec, render_goal(spec.goal), 66, nav.in_goal_fn(spec))
    got, want = decision_arrays(result), dict(np.load(GOLDEN))
    assert set(got) == set(want) and len(want["n"]) == 3
    for key in want:
        assert np.array_equal(got[key], want[key], equal_nan=True), key
    assert all(r["method"] == cfg.label() for r in result.reports)


class FailingOnce:
    """The client, except that the ``fail_at``-th bridge state query of the first attempt is
    refused (a query the infrastructure dropped, mid-trial: the robot has moved and decided)."""

    def __init__(self, client, fail_at: int) -> None:
        self.client, self.fail_at, self.calls = client, fail_at, 0

    def __getattr__(self, name):
        return getattr(self.client, name)

    def bridge_state(self, *a, **kw):
        self.calls += 1
        if self.calls == self.fail_at:
            raise transport.RemoteError("bridge/state: dropped (injected)")
        return self.client.bridge_state(*a, **kw)


def _trial(client, spec, ids, max_steps=33):
    """Two decisions (steps 0 and 32) by default."""
    return run_with_retries(client, spec, render_goal(spec.goal), lambda: next(ids), max_steps,
                            nav.in_goal_fn(spec), poll_s=0.02)


def test_the_same_seed_gives_the_same_trial_after_other_trials_and_a_retry(small_stack):
    client, _, _ = small_stack
    first = _trial(client, _case("2", seed=5), iter(range(100, 120, 2)))
    assert first.retries == [] and first.decisions == 2 and first.steps == 33
    # another run: other episode ids, after the first, and an attempt that fails half-way (the
    # robot has moved and decided) and is retried with the same seed
    flaky = FailingOnce(client, fail_at=8)
    again = _trial(flaky, _case("2", seed=5), iter(range(300, 320, 2)))
    assert len(again.retries) == 1 and "injected" in again.retries[0]
    assert again.spec.episode == 302 and first.spec.seed == again.spec.seed
    assert np.array_equal(np.asarray(first.path), np.asarray(again.path))
    a, b = decision_arrays(first), decision_arrays(again)
    assert set(a) == set(b)
    for key in a:
        assert np.array_equal(a[key], b[key], equal_nan=True), key
    assert (first.collisions, first.pressed) == (again.collisions, again.pressed)
    # and the seed is what made them equal: another seed, another trial
    third = _trial(client, _case("2", seed=6), iter(range(400, 420, 2)), max_steps=1)
    assert not np.array_equal(decision_arrays(third)["G"][0], a["G"][0])
    with pytest.raises(ValueError, match="advance by at least 2"):
        _trial(FailingOnce(client, fail_at=2), _case("2", seed=5), iter(range(500, 510)))


def test_collect_own_records_each_task_from_the_observations(small_stack, tmp_path):
    import argparse

    from aifnav.data.dataset import Dataset
    from aifnav.eval import own

    _, cfg, ep = small_stack
    parser = argparse.ArgumentParser()
    own.add_args(parser)
    # the running selector's method: the small stack's
    sampling = [a for k, v in SMALL.items() for a in (f"--sampling.{k}", str(v))]
    args = parser.parse_args(["--out", str(tmp_path / "own"), "--tasks", "1", "--max-steps",
                              "12", "--seed", "3", "--connect", ep, "--mode", "client",
                              "--no-multicast-scouting", *sampling])
    assert own.run(args) == 0
    ds = Dataset.open(tmp_path / "own-0")  # one shard: the one task
    (a, b), = ds.episodes  # one task, one episode: rows of frames 0 … 11
    assert (a, b) == (0, 12)
    assert ds.frames((60, 80)).shape == (12, 60, 80, 3) and ds.pose_gt is None
    assert ds.has_scan.all()  # the sim bridge's LiDAR, from each observation
    assert ds.meta["method_label"] == cfg.label() and ds.meta["source"].startswith("own use")
    # a_t is the command that followed frame t: the first plan's first steps
    assert np.abs(ds.actions).sum() > 0 and ds.actions.shape == (12, 2)
    spec = own.tasks(1, 3)[0]
    assert spec.seed == nav.trial_seed(3, spec.case_id, 0)
    rng_sets = {tuple(s.start) for s in nav.trial_specs("random", 36, 0)}
    assert tuple(spec.start) not in rng_sets  # tasks apart from the evaluation's

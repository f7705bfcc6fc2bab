"""Navigation evaluation bookkeeping: the paper's trial sets, resume, and the table."""

import argparse
import json

import numpy as np

from aifnav.eval import nav
from aifnav.eval.nav import load_done, summarize, table_markdown, trial_specs
from aifnav.method import resolve


def test_trial_sets_follow_the_paper():
    main = trial_specs("main", 2)
    assert len(main) == 36 and sum(s.exploration for s in main) == 18
    assert len({(s.case_id, s.trial) for s in main}) == 36
    cem = trial_specs("main", 1, policy_kind="cem")
    assert len(cem) == 9 and not any(s.exploration for s in cem)
    unseen = trial_specs("unseen", 2)
    assert len(unseen) == 16 and {s.variant for s in unseen} >= {"unseen", "main"}
    held_out = trial_specs("main-b", 2)
    assert len(held_out) == 36 and sum(s.exploration for s in held_out) == 18
    assert not {s.case_id for s in held_out} & {s.case_id for s in main}
    rnd = trial_specs("random", 4, seed=3)
    assert len(rnd) == 4 and rnd[0].start != rnd[1].start
    assert [s.start for s in trial_specs("random", 4, seed=3)] == [s.start for s in rnd]


def test_with_no_flags_each_setting_runs_the_papers_36_and_the_lidar_arm_its_monitor():
    parser = argparse.ArgumentParser()
    nav.add_args(parser)
    args = parser.parse_args(["--setting", "random"])
    for setting, n in (("main", 36), ("main-b", 36), ("random", 36), ("unseen", 16)):
        assert len(trial_specs(setting, nav.trials_of(setting, args.trials))) == n, setting
    assert nav.trials_of("random", 4) == 4 and nav.trials_of("main", 1) == 1
    assert args.monitor is None  # decided by the method
    assert nav.monitor_of(resolve("outcome-range-turns-driven")) is True  # reads the LiDAR
    assert nav.monitor_of(resolve()) is False  # the camera-only default
    assert nav.monitor_of(resolve("outcome-range-turns-driven"), False) is False  # --no-monitor
    assert nav.monitor_of(resolve(), True) is True


def test_a_rerun_skips_finished_trials_and_tables_use_all_rows(tmp_path):
    specs = trial_specs("main", 2)
    jsonl = tmp_path / "trials.jsonl"
    rows = []
    for i, s in enumerate(specs[:5]):
        rows.append({"spec": {"case_id": s.case_id, "trial": s.trial,
                              "exploration": s.exploration},
                     "success": i % 2 == 0, "collisions": i, "steps": 100 * i})
    jsonl.write_text("".join(json.dumps(r) + "\n" for r in rows))
    done = load_done(jsonl)
    todo = [s for s in specs if (s.case_id, s.trial) not in done]
    assert len(todo) == 31 and todo[0] == specs[5]
    summary = summarize(list(done.values()))
    assert summary["trials"] == 5 and summary["success"] == 60.0
    assert summary["collisions"] == 2.0
    cfg = resolve("paper")
    assert "| paper | 60.0 |" in table_markdown(cfg, "main", summary)
    assert table_markdown(cfg, "main", summary).rstrip().endswith(f"| {cfg.label()} |")


def test_every_table_shows_the_bounds_beside_the_methods(tmp_path):
    from aifnav.eval.nav import BOUNDS, tables_markdown

    def write(method, successes, setting="main"):
        d = tmp_path / f"{method}-{setting}"
        d.mkdir()
        rows = [{"spec": {"case_id": str(i), "trial": 0, "exploration": i % 2 == 0},
                 "success": ok, "collisions": 1, "steps": 500} for i, ok in enumerate(successes)]
        (d / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))

    write("oracle", [True, True])
    write("paper", [True, False])
    resolve("paper").write(tmp_path / "paper-main" / "method.json")
    write("random", [False, False])
    write("mine", [True, True])  # a method run from a file: a row after the named ones
    resolve("paper").write(tmp_path / "mine-main" / "method.json")
    write("paper", [False], setting="main-b")  # another setting's run is not
    resolve("paper").write(tmp_path / "paper-main-b" / "method.json")
    lines = tables_markdown(tmp_path, "main").splitlines()
    body = [ln for ln in lines if ln.startswith("| ") and "method" not in ln]
    assert [ln.split(" | ")[0] for ln in body] == [
        "| paper", "| mine", f"| {BOUNDS['random']}", f"| {BOUNDS['oracle']}"]
    assert "| 100.0 |" in body[3] and "| 50.0 |" in body[0] and "| 100.0 |" in body[1]
    # each row names the resolved method it ran; folders from before method.json say so
    assert body[0].endswith(f"| {resolve('paper').label()} |") and body[2].endswith("| – |")


def test_decision_arrays_keep_the_bump_term_when_every_decision_had_one():
    from types import SimpleNamespace

    from aifnav.eval.trial import decision_arrays

    def rep(n):
        return {"n": n, "step": 32 * n, "chosen": 1, "precision": 0.1, "G": [0.0, 1.0],
                "pose": [1.0, 2.0, 0.0]}

    def terms(bump):
        z = np.zeros((2, 4), np.float32)
        return {"candidates": np.zeros((2, 6, 2)), "epistemic": z, "extrinsic": z,
                "bump": None if bump is None else z + bump}

    with_bump = decision_arrays(SimpleNamespace(reports=[rep(0), rep(1)],
                                                terms=[terms(0.5), terms(4.6)]))
    assert with_bump["bump"].shape == (2, 2, 4) and with_bump["bump"][1, 0, 0] == np.float32(4.6)
    without = decision_arrays(SimpleNamespace(reports=[rep(0), rep(1)],
                                              terms=[terms(None), terms(0.5)]))
    assert "bump" not in without and without["extrinsic"].shape == (2, 2, 4)


def test_each_trial_draws_from_a_seed_of_its_own_seed_case_and_trial():
    from aifnav.eval.nav import trial_seed

    a, b = trial_specs("main", 2, seed=0), trial_specs("main", 2, seed=1)
    assert len({s.seed for s in a}) == 36  # every trial its own
    assert all(s.seed == trial_seed(0, s.case_id, s.trial) for s in a)
    assert not {s.seed for s in a} & {s.seed for s in b}
    # not a function of the order: the set resumed after 5 trials gives the same seeds
    assert [s.seed for s in trial_specs("main", 2, seed=0)[5:]] == [s.seed for s in a[5:]]


def test_a_launched_lockstep_stack_gets_the_long_lease_by_default():
    from aifnav import presets

    parser = argparse.ArgumentParser()
    nav.add_args(parser)
    args = parser.parse_args([])
    assert nav.launch_lease_ms(args.lease_ms) == presets.LOCKSTEP_LEASE_MS
    assert nav.launch_lease_ms(500) == 500  # one asked for is kept

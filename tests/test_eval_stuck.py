"""``aifnav eval stuck``: decisions near the goal, the preference's pull against what the
candidates truly do in the MuJoCo room, failed trials apart from the others."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from aifnav.eval import stuck
from aifnav.eval.collisions import drive_candidates
from aifnav.sim.geodesic import GoalDistance
from aifnav.sim.room import Room

START = (1.6, 3.9, -1.75)  # main case 1: its goal 2 m ahead across free floor
GOAL = (1.6, 1.9, -2.4)
FORWARD, TURN = (0.3, 0.0), (0.0, 1.0)


def candidates(*commands, steps=64):
    return np.stack([np.concatenate([np.zeros((2, 2)), np.tile(c, (steps, 1))])
                     for c in commands]).astype(np.float32)


def _run(root, name, success, chosen, bump_forward):
    run = root / name
    (run / "decisions").mkdir(parents=True)
    spec = {"case_id": "1", "trial": 0, "variant": "main", "goal": list(GOAL)}
    (run / "trials.jsonl").write_text(json.dumps({"spec": spec, "success": success}) + "\n")
    far = (0.6, 5.6, 0.0)  # 3.8 m from the goal: left out
    bump = np.zeros((2, 2, 64), np.float32)
    bump[:, 0] = bump_forward
    ext = np.stack([np.stack([np.full(64, 0.5), np.full(64, 1.5)])] * 2)  # forward is the pull
    np.savez(run / "decisions" / "case_1_0.npz", chosen=np.array([chosen, chosen]),
             pose=np.array([START, far]), candidates=np.stack([candidates(FORWARD, TURN)] * 2),
             extrinsic=ext.astype(np.float32), bump=bump, precision=np.array([2.0, 2.0]),
             G=np.zeros((2, 2)))
    return run


def test_the_pull_is_told_from_the_pick_and_driven_in_the_room(tmp_path):
    refused = _run(tmp_path, "refused", success=False, chosen=1, bump_forward=1.0)
    taken = _run(tmp_path, "taken", success=True, chosen=0, bump_forward=0.0)
    out = tmp_path / "out"
    ns = argparse.Namespace(runs=[str(refused), str(taken)], near=2.5, steps=8, out=str(out))
    assert stuck.run(ns) == 0
    a, b = json.loads((out / "stuck.json").read_text())
    room = Room("main")
    try:
        hits, progress = drive_candidates(room, START, candidates(FORWARD, TURN), 8,
                                          GoalDistance(room.free_grid(0.1, 0.04), 0.1, GOAL))
        _, line = drive_candidates(room, START, candidates(FORWARD), 8,
                                   lambda q: stuck.odometric(q, GOAL))
    finally:
        room.close()
    # forward gains on the free floor, turning in place loses heading
    assert hits.tolist() == [0, 0] and progress[0] > 0.3 and progress[1] < 0
    f = a["failed"]
    assert f["decisions"] == 1  # the far decision is left out
    assert (f["differs"], f["differs_by_bump"], f["pull_bumps"], f["chosen_bumps"]) == (1, 1, 0, 0)
    assert f["pull_free_floor_m"] == pytest.approx(progress[0])
    assert f["pull_straight_m"] == pytest.approx(line[0])
    assert f["chosen_free_floor_m"] == pytest.approx(progress[1])
    assert f["best_free_floor_m"] == pytest.approx(progress.max())
    assert f["random_free_floor_m"] == pytest.approx(progress.mean())
    assert a["succeeded"]["decisions"] == 0
    s = b["succeeded"]
    assert (s["decisions"], s["differs"], s["differs_by_bump"]) == (1, 0, 0)
    assert s["chosen_free_floor_m"] == pytest.approx(progress[0])
    md = (out / "stuck.md").read_text()
    assert "| refused | failed | 1 | 100 % | 100 % | 0 % |" in md
    assert "| taken | succeeded | 1 | 0 % | 0 % | 0 % |" in md


def test_a_near_that_is_not_positive_is_refused_by_name(tmp_path):
    ns = argparse.Namespace(runs=[], near=0.0, steps=8, out=str(tmp_path))
    with pytest.raises(SystemExit, match="--near must be > 0 m, got 0.0"):
        stuck.run(ns)

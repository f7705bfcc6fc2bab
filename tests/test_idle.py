"""benchmarks/idle.py's accounting of idle steps from the bridge's observation stream."""

from __future__ import annotations

from aifnav.eval.plan_runs import idle_causes, runs_of


def test_idle_after_a_whole_plan_is_waiting_and_after_a_cut_plan_is_a_safety_stop():
    ids = ["a"] * 32 + [""] * 3 + ["b"] * 32 + ["c"] * 10 + [""] * 4 + ["stop-1"] + [""] * 2 + \
        ["d"] * 5
    runs = runs_of(ids)
    assert runs == [("a", 32), ("", 3), ("b", 32), ("c", 10), ("", 4), ("stop-1", 1), ("", 2),
                    ("d", 5)]
    assert idle_causes(runs) == (3, 6)  # 3 steps late plan; 4 + 2 after a dropped / stop plan
    assert idle_causes(runs_of(["a"] * 32 + ["b"] * 32)) == (0, 0)

"""Navigation evaluation bookkeeping: the paper's trial sets, resume, and the table."""

import json

from aifnav.eval.nav import load_done, summarize, table_markdown, trial_specs


def test_trial_sets_follow_the_paper():
    main = trial_specs("main", 2)
    assert len(main) == 36 and sum(s.exploration for s in main) == 18
    assert len({(s.case_id, s.trial) for s in main}) == 36
    cem = trial_specs("main", 1, method="cem")
    assert len(cem) == 9 and not any(s.exploration for s in cem)
    unseen = trial_specs("unseen", 2)
    assert len(unseen) == 16 and {s.variant for s in unseen} >= {"unseen", "main"}
    rnd = trial_specs("random", 4, seed=3)
    assert len(rnd) == 4 and rnd[0].start != rnd[1].start
    assert [s.start for s in trial_specs("random", 4, seed=3)] == [s.start for s in rnd]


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
    assert "| ours | 60.0 |" in table_markdown("ours", "main", summary)

"""Plan ids per step, as the bridge stamps them on its observations ('' = no plan step ran):
run-length codes and what they say about plans that came late (issue 12; ``benchmarks/idle.py``,
``benchmarks/fleet.py``)."""

from __future__ import annotations

from aifnav import presets


def runs_of(ids: list[str]) -> list[tuple[str, int]]:
    """Run-length code of the plan id per step: [(plan id, steps), ...]."""
    runs: list[tuple[str, int]] = []
    for pid in ids:
        if runs and runs[-1][0] == pid:
            runs[-1] = (pid, runs[-1][1] + 1)
        else:
            runs.append((pid, 1))
    return runs


def complete(run: tuple[str, int]) -> bool:
    """A plan that ran all its T_a steps (not a stop plan, not cut short)."""
    pid, n = run
    return bool(pid) and not pid.startswith("stop-") and n >= presets.T_A


def _begins(runs: list[tuple[str, int]]) -> list[int]:
    """The step each run begins at (and, last, the step after the last run)."""
    out = [0]
    for _, n in runs:
        out.append(out[-1] + n)
    return out


def late_runs(runs: list[tuple[str, int]], since: int = 0) -> list[dict]:
    """Where each plan :func:`plan_arrivals` counts ``late`` came: the step its idle run began,
    the idle steps, the plan it followed and the one that ended the wait ('' when the run is the
    last: its plan had not come). As there, a whole plan makes the wait after it late even when
    its last step touched something."""
    out = []
    begins = _begins(runs)
    start = next((i for i, (pid, _) in enumerate(runs) if pid), len(runs))
    for i in range(start + 1, len(runs)):
        pid, n = runs[i]
        if begins[i] < since or pid or not complete(runs[i - 1]):
            continue
        out.append({"step": begins[i], "idle_steps": n, "after": runs[i - 1][0],
                    "next": runs[i + 1][0] if i + 1 < len(runs) else ""})
    return out


def idle_by_cause(runs: list[tuple[str, int]], bumped: set[int] = frozenset(),
                  since: int = 0) -> dict[str, int]:
    """Idle steps by what came before them: ``waiting`` (after a plan that ran all its T_a
    steps: the next plan was late), ``after_bump`` (after a plan that ended at its contact
    onset: the run indices in ``bumped``, ``bump_ends``; the re-plan needs the frame after the
    bump), ``stopped`` (after a plan cut short, the dead-man's lease lapsed or a producer's
    liveliness token went, or after a stop plan: the safety rules stopped the robot); an idle
    run before the first plan is none of them. ``since``: only the steps from this one on count
    (a measuring window), the runs before it still telling what came before."""
    out = {"waiting": 0, "after_bump": 0, "stopped": 0}
    begins = _begins(runs)
    for i, (pid, _) in enumerate(runs):
        inside = begins[i + 1] - max(begins[i], since)  # this run's steps from ``since`` on
        if pid or not i or inside <= 0:
            continue
        cause = ("waiting" if complete(runs[i - 1]) else
                 "after_bump" if i - 1 in bumped else "stopped")
        out[cause] += inside
    return out


def idle_causes(runs: list[tuple[str, int]]) -> tuple[int, int]:
    """Idle steps (waiting for a plan, stopped): :func:`idle_by_cause` with every plan cut short
    counted as stopped."""
    c = idle_by_cause(runs)
    return c["waiting"], c["stopped"]


def bump_ends(ids: list[str], bumps: list[bool]) -> set[int]:
    """The runs (indices into ``runs_of(ids)``) of plans whose last step ended with a contact
    onset: where a plan that stops on a bump (``planning.stop_on_bump``) ended."""
    if len(ids) != len(bumps):
        raise ValueError(f"bumps must be one per step ({len(ids)}), got {len(bumps)}")
    out, end = set(), 0
    for k, (pid, n) in enumerate(runs_of(ids)):
        end += n
        if pid and bumps[end - 1]:
            out.add(k)
    return out


def plan_arrivals(runs: list[tuple[str, int]], bumped: set[int] = frozenset(),
                  since: int = 0) -> dict[str, int]:
    """How each plan after the first arrived, from the runs of one robot's plan ids:
    ``in_time`` (it followed the running plan with no idle step), ``late`` (the robot stood idle
    after a whole plan: it ran out of plan; an idle run at the end counts, its plan not come),
    ``after_bump`` (it followed a plan that ended at its contact onset: the run indices in
    ``bumped``, ``bump_ends``), ``after_stop`` (it followed a plan the safety rules cut short).
    ``since``: count only the runs that begin at this step or later (a measuring window), the
    runs before it still telling what came before them: a plan the window cuts at its start is
    whole, not cut short."""
    out = {"in_time": 0, "late": 0, "after_bump": 0, "after_stop": 0}
    start = next((i for i, (pid, _) in enumerate(runs) if pid), len(runs))
    begins = _begins(runs)
    for i in range(start + 1, len(runs)):
        if begins[i] < since:
            continue
        pid = runs[i][0]
        if pid and runs[i - 1][0]:
            out["in_time"] += 1
        elif not pid:
            cause = ("late" if complete(runs[i - 1]) else
                     "after_bump" if i - 1 in bumped else "after_stop")
            out[cause] += 1
    return out

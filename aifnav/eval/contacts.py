"""``aifnav eval contacts``: what a navigation run's robot touched, part by part, and how high.

Each trial's path (``<run>/plots/path_<case>_<trial>.npy``: step, x, y, yaw of the true pose)
is replayed in a MuJoCo room of its variant with a probe footprint as tall as the room, so that
every part within the touching band shows, whatever the robot's height was when the run was
made. A contact onset is a step where the probe touches something it did not touch the step
before (a part below the robot's top, or, while none is touched, one above it); each onset's
parts are listed with their height span. Parts whose underside is above
``--robot-top`` (the TurtleBot 4's 0.36 m) are ones a real TurtleBot 4 drives under: on a twin
whose robot was taller, contacts with them are the twin's, not the method's.

    aifnav eval contacts results/nav/reflex/outcome-main --out results/nav/contacts.md
"""

from __future__ import annotations

import argparse
import collections
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aifnav.sim.layout import items_for
from aifnav.sim.robot import ContactQuery
from aifnav.sim.scene import ROBOT_TOP, build_model

TOUCH = 0.005  # m: a part this near the footprint touches it (the sim's band is 2 cm)
PROBE_TOP = 3.0  # m: the probe footprint reaches every part of the room


@dataclass
class Tally:
    onsets: int = 0
    overhead: int = 0  # onsets with only parts above the robot's top
    low_parts: collections.Counter = field(default_factory=collections.Counter)
    high_parts: collections.Counter = field(default_factory=collections.Counter)


class Probe:
    """A room of one variant with the tall probe footprint; ``touching(pose)``: the parts near."""

    def __init__(self, variant: str) -> None:
        import mujoco

        self._mj = mujoco
        self.model = build_model(items_for(variant), robot_top=PROBE_TOP)
        self.data = mujoco.MjData(self.model)
        self.query = ContactQuery(self.model, self.data)
        mujoco.mj_kinematics(self.model, self.data)
        self.span: dict[str, tuple[float, float]] = {}
        for g in range(self.model.ngeom):
            name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            # boxes: half-height size[2]; cylinders: size[1] (every part is only yawed)
            h = self.model.geom_size[g][2 if self.model.geom_type[g] == 6 else 1]
            z = float(self.data.geom_xpos[g][2])
            self.span[name] = (z - h, z + h)

    def touching(self, pose) -> set[str]:
        self.query._collide(tuple(float(v) for v in pose))
        d, q = self.data, self.query
        names = set()
        for c in d.contact[: d.ncon]:
            if c.dist < TOUCH:
                other = c.geom2 if c.geom1 == q.geom else c.geom1
                names.add(self._mj.mj_id2name(self.model, self._mj.mjtObj.mjOBJ_GEOM, other)
                          or f"geom{other}")
        return names


def tally_run(run: Path, robot_top: float, probes: dict[str, Probe]) -> Tally:
    t = Tally()
    for line in (run / "trials.jsonl").read_text().splitlines():
        spec = json.loads(line)["spec"]
        path = run / "plots" / f"path_{spec['case_id']}_{spec['trial']}.npy"
        if not path.exists():
            continue
        probe = probes.get(spec["variant"]) or probes.setdefault(spec["variant"],
                                                                  Probe(spec["variant"]))
        low_before = high_before = False
        for _, x, y, yaw in np.load(path):
            now = probe.touching((x, y, yaw))
            low = {n for n in now if probe.span[n][0] < robot_top}
            # an onset of either kind: that kind of part touched after a step without it; an
            # overhead one counts only while nothing below the top is touched
            onset = (bool(low) and not low_before) or (bool(now) and not low
                                                         and not high_before)
            if onset:
                t.onsets += 1
                t.overhead += not low
                (t.low_parts if low else t.high_parts).update(
                    n.split("/")[0].rstrip("_0123456789") + _part_kind(probe, n)
                    for n in (low or now))
            low_before, high_before = bool(low), bool(now) and not low
    return t


def _part_kind(probe: Probe, name: str) -> str:
    lo, hi = probe.span[name]
    return f" ({lo:.2f}–{hi:.2f} m)" if "/" in name else ""


def table(runs: list[Path], robot_top: float) -> str:
    probes: dict[str, Probe] = {}
    rows = ["| run | contact onsets | with parts below the robot's top | only parts above it "
            "(share) | the parts below most touched | the parts above most touched |",
            "|---|---|---|---|---|---|"]
    for run in runs:
        t = tally_run(run, robot_top, probes)
        share = f"{100 * t.overhead / t.onsets:.0f} %" if t.onsets else "–"
        low = ", ".join(f"{p} × {n}" for p, n in t.low_parts.most_common(3)) or "–"
        high = ", ".join(f"{p} × {n}" for p, n in t.high_parts.most_common(3)) or "–"
        rows.append(f"| {run} | {t.onsets} | {t.onsets - t.overhead} | {t.overhead} ({share}) "
                    f"| {low} | {high} |")
    return "\n".join([f"Parts touched (within {TOUCH * 100:.1f} cm of the footprint, at any "
                      f"height); 'above': the part's underside at or above {robot_top} m.", "",
                      *rows, ""])


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", type=Path, help="eval nav result folders")
    parser.add_argument("--robot-top", type=float, default=ROBOT_TOP,
                        help="m: parts whose underside is above this are overhead")
    parser.add_argument("--out", type=Path, default=None, help="also write the table here")


def run(args: argparse.Namespace) -> int:
    md = table(args.runs, args.robot_top)
    print(md)
    if args.out is not None:
        args.out.write_text(md)
    return 0

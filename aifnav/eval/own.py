"""``aifnav collect own``: the robot's own use recorded as training data, as a TurtleBot 4
gathers it by itself (issue 20).

The outcome model learns f(o) and the bump ahead of commands from recorded windows. The
counterfactual data (``aifnav collect outcomes``) drives every candidate from the same true pose
with the simulator's bump labels: no owner can collect that in their own room. What a robot can
record is its camera, the commands it sent and its ``/hazard_detection``: this command runs the
method on navigation tasks of its own (random free starts and goal views, drawn from seeds
apart from every evaluation set's) and writes, from the observations alone, one dataset episode
per task: frame o_t, the command a_t that followed it, the odometry, whether a bump began
during step t, and the LiDAR scan the observation carried (none where it had none). No
ground-truth pose is stored. Trained on it (``aifnav train outcome --data``,
``--init`` the model that drove), the outcome model improves over rounds of its own use.

The observations carry a_{t−1} and the bump of step t−1 → t (``protocol.Observation``); a
dataset row holds what follows its frame, so row t takes them from observation t + 1. A gap in
the steps (a lost sample) ends the episode there. Every ``--shard-tasks`` tasks are one dataset,
``OUT-0``, ``OUT-1`` …, each published atomically when its tasks are done, so a stopped run keeps
the shards it finished.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import threading
import time
from pathlib import Path

from tqdm import tqdm

from aifnav import presets, protocol, transport
from aifnav.data.collect import parse_sizes
from aifnav.data.dataset import Dataset, DatasetWriter
from aifnav.eval import nav
from aifnav.eval.trial import TrialSpec, render_goal, run_with_retries
from aifnav.method_cli import add_method_args, method_from_args
from aifnav.sim.room import CONTACT_MODELS, DEFAULT_CONTACT

log = logging.getLogger(__name__)

TASK_SEED = 60_000  # tasks drawn from seeds apart from the random setting's (10,000 + seed)


def tasks(n: int, seed: int) -> list[TrialSpec]:
    """``n`` navigation tasks: a random free start and a random goal view each."""
    specs = nav.random_specs(n, TASK_SEED + seed, f"own-{seed}")
    for s in specs:
        s.seed = nav.trial_seed(seed, s.case_id, 0)
    return specs


class EpisodeRecorder:
    """The observations of one episode id, in step order; ``rows()`` as dataset rows."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.episode: int | None = None
        self.obs: dict[int, protocol.Observation] = {}

    def begin(self, episode: int) -> None:
        with self.lock:
            self.episode, self.obs = episode, {}

    def on_obs(self, obs: protocol.Observation) -> None:
        with self.lock:
            if obs.episode == self.episode:
                self.obs[obs.step] = obs

    def rows(self, last_step: int):
        """(frame, a_t, odom_t, bump during t, scan at t or None) for t = 0 … up to the first
        gap or ``last_step`` − 1 (the last frame has no command after it)."""
        with self.lock:
            obs = dict(self.obs)
        for t in itertools.count():
            if t >= last_step or t not in obs or t + 1 not in obs:
                return
            o, nxt = obs[t], obs[t + 1]
            yield (o.image.to_array(f"obs[{t}].image"), nxt.action,
                   (o.odom.x, o.odom.y, o.odom.yaw), nxt.collision, o.scan)


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="dataset directory to write")
    parser.add_argument("--tasks", type=int, default=24, help="navigation tasks (episodes)")
    parser.add_argument("--shard-tasks", type=int, default=6,
                        help="tasks per dataset shard OUT-k (each published when done)")
    parser.add_argument("--max-steps", type=int, default=600, help="steps a task may take")
    parser.add_argument("--seed", type=int, default=0, help="which tasks (and their draws)")
    parser.add_argument("--sizes", default=f"{presets.POLICY_HW[0]}x{presets.POLICY_HW[1]},"
                                           f"{presets.WORLD_MODEL_HW[0]}x"
                                           f"{presets.WORLD_MODEL_HW[1]}",
                        help="frame sizes stored (default %(default)s)")
    parser.add_argument("--launch", action="store_true",
                        help="start the method's whole stack as processes (else use running ones)")
    parser.add_argument("--contact", default=DEFAULT_CONTACT, choices=CONTACT_MODELS,
                        help="--launch: the sim's contact model")
    parser.add_argument("--robot", default=protocol.DEFAULT_ROBOT)
    add_method_args(parser, "stack")
    transport.add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    cfg = method_from_args(args)
    out = Path(args.out)
    specs = tasks(args.tasks, args.seed)
    meta = {"source": "own use (aifnav collect own)", "method": cfg.model_dump(mode="json"),
            "method_label": cfg.label(), "seed": args.seed, "contact": args.contact,
            "dt": presets.DT}
    sizes = parse_sizes(args.sizes)
    recorder = EpisodeRecorder()
    writer, shards = None, []
    with nav.services(args, cfg, out.with_name(out.name + "-logs")) as (client, stack):
        client.watch_obs(recorder.on_obs)
        ids = itertools.count(int(time.time()) % 1_000_000 * 100, 2)

        def new_episode() -> int:
            episode = next(ids)
            recorder.begin(episode)
            return episode

        try:
            for k, spec in enumerate(tqdm(specs, desc=f"own use of {cfg.name}", unit="task")):
                if stack is not None:
                    stack.check()
                if writer is None:
                    writer = DatasetWriter(out.with_name(f"{out.name}-{len(shards)}"), sizes,
                                           meta={**meta, "shard": len(shards)})
                _record_task(args, client, spec, recorder, new_episode, writer)
                if len(writer.episodes) == args.shard_tasks or k + 1 == len(specs):
                    shards.append(writer.close())
                    writer = None
        finally:
            if writer is not None:  # a stopped run: the shard it was in is not published
                writer.abort()
    ds = [Dataset.open(p) for p in shards]
    steps = sum(len(d) for d in ds)
    bumps = sum(int(d.collision.sum()) for d in ds)
    log.info("%d shards, %d tasks, %d steps, %d bumps", len(shards), len(specs), steps, bumps)
    print(f"{' '.join(map(str, shards))}: {len(specs)} tasks, {steps} steps, {bumps} bumps")
    return 0


def _record_task(args, client, spec, recorder, new_episode, writer: DatasetWriter) -> None:
    """Drive one task and add its episode, from its observations, to ``writer``."""
    result = run_with_retries(client, spec, render_goal(spec.goal), new_episode, args.max_steps,
                              nav.in_goal_fn(spec))
    time.sleep(0.2)  # the last observations are in flight
    writer.begin_episode()
    for frame, action, odom, bump, scan in recorder.rows(result.steps):
        writer.add(frame, action, odom, collision=bump, scan=scan)
    writer.end_episode()
    log.info("task %s: %s in %d steps, %d collisions", spec.case_id,
             "reached" if result.success else "not reached", result.steps, result.collisions)

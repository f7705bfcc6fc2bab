"""The ``aifnav`` command. Thin: finds the subcommand, lets its module add flags, calls ``run``.

Each command module exposes ``add_args(parser)`` and ``run(args) -> int``. Only the chosen
command's module is imported (by name, below: the one place that names the services' modules,
as the entry point above every layer), so ``aifnav --help`` and ``aifnav plan`` start instantly
whatever torch or MuJoCo the other commands import at their top.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# command words → (module, one-line help)
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("demo",): ("aifnav.demo", "run one navigation episode with every service as a process"),
    ("router",): ("aifnav.router", "run a zenoh router in Python (no zenohd needed)"),
    ("certs",): ("aifnav.certs", "make a development CA and a certificate per host/service"),
    ("sim", "snapshot"): ("aifnav.sim.commands", "render the camera view at a pattern or pose"),
    ("sim", "map"): ("aifnav.sim.commands", "draw the top-down map with the nine patterns"),
    ("collect",): ("aifnav.data.collect", "record roaming tele-operation in the simulated room"),
    ("collect", "outcomes"): ("aifnav.eval.collect",
                              "drive the policy's candidates from sampled poses (outcome data)"),
    ("collect", "own"): ("aifnav.eval.own",
                         "the robot's own navigation recorded as outcome-model data"),
    ("data", "import-bag"): ("aifnav.data.bag", "import a TurtleBot 4 rosbag2 (sqlite3/MCAP)"),
    ("data", "stride"): ("aifnav.data.stride", "a dataset at every k-th step (step_stride)"),
    ("data", "show"): ("aifnav.data.show", "summarise a dataset, write contact sheet + coverage"),
    ("serve", "bridge"): ("services.robot_bridge.service", "robot bridge (sim or ROS 2)"),
    ("doctor",): ("aifnav.doctor",
                  "what the robot's ROS graph offers the ros2 bridge, and what is missing"),
    ("serve", "policy"): ("services.policy.service", "candidate proposals (diffusion/gsp/cem)"),
    ("serve", "worldmodel"): ("services.worldmodel.service", "belief + EFE terms"),
    ("serve", "bound"): ("services.worldmodel.scorer",
                         "a bound in the world model's place: random / oracle / render (sim)"),
    ("serve", "selector"): ("services.selector.service", "EFE action selection loop"),
    ("train", "worldmodel"): ("aifnav.train.worldmodel", "train MTRSSM / RSSM variants"),
    ("train", "feature"): ("aifnav.train.feature", "train the feature encoder f"),
    ("train", "driven"): ("aifnav.train.driven",
                          "give f a head that measures the way driven between two views"),
    ("train", "outcome"): ("aifnav.train.outcome", "train the outcome model (f and bump ahead)"),
    ("train", "policy"): ("aifnav.train.policy", "train the diffusion policy or GSP"),
    ("eval", "imagine"): ("aifnav.eval.imagine", "Table I: imagination SSIM/PSNR per model"),
    ("eval", "rank"): ("aifnav.eval.rank", "does imagination tell where candidates lead (sim)"),
    ("eval", "outcome"): ("aifnav.eval.outcome",
                          "outcome models on held-out candidates (collect outcomes data)"),
    ("eval", "collisions"): ("aifnav.eval.collisions",
                             "where a navigation run's collisions come from (sim)"),
    ("eval", "stuck"): ("aifnav.eval.stuck",
                        "why failed trials stay near their goal: the preference's pull (sim)"),
    ("eval", "contacts"): ("aifnav.eval.contacts",
                           "what a navigation run's robot touched, part by part and how high"),
    ("eval", "preference"): ("aifnav.eval.preference",
                             "does a goal preference measure progress (sim data)"),
    ("eval", "policy"): ("aifnav.eval.policy", "Fig. 6: candidate trajectories and diversity"),
    ("eval", "nav"): ("aifnav.eval.nav", "navigation trials over Zenoh, paper tables"),
    ("goal", "set"): ("services.client.goal", "set the goal image"),
    ("plan",): ("services.client.plan", "print the selector's current plan report"),
    ("view",): ("services.view.service", "live view in Foxglove (WebSocket), --record FILE.mcap"),
    ("view", "render"): ("aifnav.view.replay", "draw a recorded view's MCAP as one picture"),
    ("episode", "reset"): ("services.client.episode", "start a new episode"),
}


def _usage() -> str:
    lines = ["usage: aifnav <command> [options]", "", "commands:"]
    for words, (_, text) in COMMANDS.items():
        lines.append(f"  {' '.join(words):<20} {text}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    match = None
    for words in sorted(COMMANDS, key=len, reverse=True):
        if tuple(argv[: len(words)]) == words:
            match = words
            break
    if match is None:
        print(_usage(), file=sys.stderr if argv and argv[0] not in ("-h", "--help") else sys.stdout)
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    module_name, text = COMMANDS[match]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog="aifnav " + " ".join(match), description=text)
    parser.add_argument("--log-level", default=os.environ.get("AIFNAV_LOG", "INFO"))
    module.add_args(parser, match[-1]) if _takes_word(module) else module.add_args(parser)
    args = parser.parse_args(argv[len(match):])
    args.command = match
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if match[0] in ("serve", "router") and hasattr(args, "nice"):
        from aifnav import transport  # the services' and router's only: a client stays as is

        transport.apply_nice(args.nice)
    return int(module.run(args) or 0)


def _takes_word(module) -> bool:
    """Modules serving several words (``sim snapshot``/``sim map``) take the word in add_args."""
    return getattr(module, "MULTI_COMMAND", False)


if __name__ == "__main__":
    raise SystemExit(main())

"""``aifnav router --listen tcp/0.0.0.0:7447``: a zenoh router in Python."""

from __future__ import annotations

import argparse

from aifnav import transport


def add_args(parser: argparse.ArgumentParser) -> None:
    transport.add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    if not args.listen:
        args.listen = ["tcp/0.0.0.0:7447"]
    transport.run_router(transport.config_from_args(args), transport.StopFlag().install())
    return 0

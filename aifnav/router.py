"""``aifnav router [--config FILE.json5] [--listen EP]``: a zenoh router in Python.

It listens where its config says (``--listen`` overrides); only with neither does it listen on
``tcp/0.0.0.0:7447``. A TLS config whose certificate files are missing or invalid is refused
before anything listens.
"""

from __future__ import annotations

import argparse

from aifnav import transport


def add_args(parser: argparse.ArgumentParser) -> None:
    transport.add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    if not args.listen and not args.config:
        args.listen = ["tcp/0.0.0.0:7447"]
    transport.run_router(transport.config_from_args(args), transport.StopFlag().install())
    return 0

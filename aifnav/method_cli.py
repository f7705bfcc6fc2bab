"""The method on the command line: ``--method NAME|FILE``, ``--preset``, ``--models``, and one
``--<section>.<field>`` flag for every field of the sections a service reads, generated from
:class:`aifnav.method.MethodConfig` (DreamerV3's ``--section.key value``). Apart from
``aifnav/method.py`` so the models, which read a method's sections, never reach argparse."""

from __future__ import annotations

import argparse
import json

from aifnav import paths
from aifnav.method import (
    DEFAULT_METHOD,
    DEFAULT_PRESET,
    METHOD_PRESETS,
    METHODS,
    SECTIONS,
    SERVICE_SECTIONS,
    MethodConfig,
    resolve,
)


def _parse_value(text: str):
    """A flag's text as the model reads it: none / null → None, a list as JSON
    (``--sampling.turns "[90, -90]"``), else the text (pydantic's lax mode turns "8" into 8,
    "true" into True)."""
    if text.lower() in ("none", "null"):
        return None
    if text.lstrip().startswith("["):
        try:
            return json.loads(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{text!r} is not a JSON list: {exc}") from None
    return text


def add_method_args(parser: argparse.ArgumentParser, service: str) -> None:
    """``--method NAME|FILE``, ``--preset``, ``--models`` and one ``--<section>.<field>`` flag
    for every field of the sections ``service`` reads, generated from the model."""
    g = parser.add_argument_group("method", "what the robot runs (aifnav/method.py); the flags "
                                            "below override the method's own values")
    g.add_argument("--method", default=DEFAULT_METHOD, metavar="NAME|FILE.json5",
                   help=f"one of {', '.join(METHODS)}, or a json5 file (default "
                        f"{DEFAULT_METHOD})")
    g.add_argument("--preset", default=None, choices=list(METHOD_PRESETS),
                   help=f"sizes the method is run at (default: the file's, else "
                        f"{DEFAULT_PRESET})")
    g.add_argument("--models", default=str(paths.MODELS), metavar="DIR",
                   help="where relative checkpoint folders resolve (default: $AIFNAV_MODELS, "
                        "else the models/ the package ships beside it: %(default)s)")
    for section in SERVICE_SECTIONS[service]:
        for field, info in SECTIONS[section].model_fields.items():
            g.add_argument(f"--{section}.{field}", dest=f"method.{section}.{field}",
                           type=_parse_value, default=argparse.SUPPRESS, metavar="VALUE",
                           help=f"{info.description} (method's: {section}.{field})")


def overrides_from_args(args: argparse.Namespace) -> dict:
    out: dict = {}
    for key, value in vars(args).items():
        if key.startswith("method."):
            _, section, field = key.split(".", 2)
            out.setdefault(section, {})[field] = value
    return out


def method_from_args(args: argparse.Namespace) -> MethodConfig:
    """The method the flags name, overrides applied; a bad value exits naming field and value."""
    try:
        return resolve(args.method, args.preset, overrides_from_args(args))
    except ValueError as exc:
        raise SystemExit(str(exc)) from None

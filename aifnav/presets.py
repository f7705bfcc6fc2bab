"""Numbers shared across services (DESIGN §6) and the preset machinery.

Each component keeps its own typed config beside its code (``services/<svc>/config.py``) with the
paper's values as defaults and a small ``cpu`` / ``tiny`` overlay; this module holds what several
services must agree on, and :func:`apply_preset`, the one way an overlay is applied.
"""

from __future__ import annotations

from typing import TypeVar

from pydantic import BaseModel

PRESET_NAMES = ("paper", "cpu", "tiny")

DT = 0.2  # s, model step (5 Hz, the data rate)
T_F = 64  # future steps a candidate covers
T_A = 32  # steps executed of the chosen candidate
NUM_CANDIDATES = 8
CAMERA_HW = (240, 320)
POLICY_HW = (120, 160)
WORLD_MODEL_HW = (60, 80)

# TurtleBot 4 velocity limits as the teleop data uses them (Create 3 allows 0.306 m/s, 1.9 rad/s).
MAX_LINEAR = 0.3  # m/s
MAX_ANGULAR = 1.0  # rad/s
MIN_LINEAR = -0.1  # m/s (short reversals out of contact)

C = TypeVar("C", bound=BaseModel)


def apply_preset(base: C, overlays: dict[str, dict], preset: str) -> C:
    """``base`` (paper defaults) with the ``preset`` overlay applied and re-validated."""
    if preset not in PRESET_NAMES:
        raise ValueError(f"preset must be one of {PRESET_NAMES}, got {preset!r}")
    overlay = overlays.get(preset, {})
    return type(base).model_validate({**base.model_dump(), **overlay})

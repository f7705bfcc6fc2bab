"""Every preset in one place: the numbers the services share (DESIGN §6), each component's
``cpu`` / ``tiny`` overlay, and :func:`apply_preset`, the one way an overlay is applied.

The typed configs live beside their models (``aifnav/models/<model>/config.py``) with the paper's
values as defaults; an overlay here lists only the fields a preset changes. Why each ``cpu``
deviation was made (measured costs) is written in the docstring of the config it overlays. No
overlay for ``paper``: it is the defaults. Pure data: this module imports nothing of the project,
so anything may read it.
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
ROBOT_RADIUS = 0.17  # m, the TurtleBot 4's round footprint (its Create 3 base: 0.339 m across)
# The bridge's collision monitor zones beyond the footprint (services/robot_bridge/monitor.py;
# the view draws the same rings): the stop zone clears the 2 cm touching band and the scan's
# noise; the slow-down zone is 2.5 steps at the top speed of 0.3 m/s.
MONITOR_STOP_MARGIN = 0.05  # m
MONITOR_SLOW_MARGIN = 0.15  # m

# The robot-side dead-man (DESIGN §4: zero velocity within 0.5 s whatever failed). The selector
# vouches for its plans with a heartbeat every HEARTBEAT_S; the bridge plays a plan only while the
# last heartbeat is younger than PLAN_LEASE_S and names it (or the plan queued behind it). Every
# Zenoh session advertises a link lease of ZENOH_LEASE_MS (keep-alive every lease /
# ZENOH_KEEP_ALIVE), so a frozen (SIGSTOP) or unplugged peer's liveliness tokens are dropped after
# ~0.3 s instead of zenoh's default 10 s.
# A lockstep stack (eval nav, collect own --launch) stops time, not the robot, when a lease
# lapses; its link lease only detects a dead process, so it can be as long as zenoh's own.
LOCKSTEP_LEASE_MS = 3000
# Every service and the router run at this niceness where the host lets them (root or
# CAP_SYS_NICE; the systemd units set Nice= and CPUWeight=): on a host busy with other work a
# 300 ms link lease of a service at nice 0 lapsed once in 10 minutes at load 22, stopping the
# robot (benchmarks/load.py); -5 gives each of its threads about 3x the share of a nice-0 one.
SERVICE_NICE = -5
HEARTBEAT_S = 0.1
PLAN_LEASE_S = 0.3
ZENOH_LEASE_MS = 300
ZENOH_KEEP_ALIVE = 4
# Once the lease has dropped a session, zenoh tries to reconnect at once, then after period_init_ms,
# growing by period_increase_factor up to period_max_ms between tries. Zenoh's default (1 s growing
# to 4 s) can leave a robot link that came back unused for up to 4 s, twice the 2 s in which plans
# must resume (DESIGN §4); a try every 0.2 s against one router costs nothing.
ZENOH_CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 200, "period_increase_factor": 2}
# Whose episode it is (issue 23): the bridge's. The selector (and the world model) follow an
# episode message, or EPISODE_CONFIRM observations of a new episode in a row (one stray message
# never repeats itself; the bridge's stream does, every step). A bridge whose selector's heartbeat
# names another episode for EPISODE_REANNOUNCE_S while its own stream stands still (lockstep)
# sends its latest observation again, EPISODE_CONFIRM times, so the selector comes back.
EPISODE_CONFIRM = 3
EPISODE_REANNOUNCE_S = 1.0
# A robot owner's day (issue 25): the selector refuses new goals while the battery's charge (the
# Create 3's /battery_state percentage, 0..1) is below MIN_GOAL_CHARGE, and warns once when it
# drops below; the warning comes again only after the charge has climbed MIN_GOAL_CHARGE_REARM
# above it (a percentage that flickers around the line is one warning, not one a message).
# 0.15 (issue 25's value) keeps a margin above an empty pack for a goal's drive (a trial is at
# most 1000 steps x 0.2 s = 200 s) and the way back to the dock; --min-goal-charge overrides it.
MIN_GOAL_CHARGE = 0.15
MIN_GOAL_CHARGE_REARM = 0.05
# The robot's own /tf_static (issue 25) is re-sent on aif/<robot>/tf this often, besides at
# once when it changes. ROS latches it (transient-local) for late subscribers; over Zenoh a
# queryable would reach a late *view*, but not a Foxglove app that connects to that view later
# (its WebSocket server replays nothing) nor a recording read from its middle or cut short by a
# crash (flushed every 1 s): a periodic re-send reaches all three within this, for a few
# hundred bytes a second.
TF_STATIC_EVERY_S = 1.0

C = TypeVar("C", bound=BaseModel)


def apply_preset(base: C, overlays: dict[str, dict], preset: str) -> C:
    """``base`` (paper defaults) with the ``preset`` overlay applied and re-validated."""
    if preset not in PRESET_NAMES:
        raise ValueError(f"preset must be one of {PRESET_NAMES}, got {preset!r}")
    overlay = overlays.get(preset, {})
    return type(base).model_validate({**base.model_dump(), **overlay})


# ------------------------------------------------------------------ world models (Table I)
# overlays of ``WorldModelConfig`` (reasons: ``aifnav.models.worldmodel.config``)
WORLD_MODEL_PRESETS: dict[str, dict] = {
    "cpu": {"enc_channels": (8, 16, 32), "dec_channels": 8, "dec_res_blocks": 4},
    "tiny": {"enc_channels": (4, 4, 8), "embed_dim": 16, "dec_channels": 4, "dec_res_blocks": 1,
             "dec_seed_channels": 8, "d_h": 8, "d_l": 16, "s_h": (2, 3), "s_l": (3, 4),
             "hidden": 16, "tau_h": 8.0, "tau_l": 2.0},
}

# GRU widths of the RSSM kinds per preset (default: ``config.RSSM_LAYERS``); the tiny RSSMs stay
# tiny too
RSSM_LAYER_PRESETS: dict[str, dict[str, tuple[int, ...]]] = {
    "tiny": {"rssm": (16,), "rssm2": (8, 8), "rssm3": (8, 8, 8), "rssm-large": (32,)},
}

# overlays of ``WorldModelTrainConfig``
WORLD_MODEL_TRAIN_PRESETS: dict[str, dict] = {
    "cpu": {"batch_size": 8, "updates": 1100, "lr": 1e-3, "ckpt_every": 100},
    "tiny": {"batch_size": 2, "seq_len": 20, "tbptt": 10, "updates": 4, "lr": 1e-3,
             "ckpt_every": 2},
}

# ------------------------------------------------------------------ feature encoder f
# overlays of ``FeatureConfig`` and ``FeatureTrainConfig``
FEATURE_PRESETS: dict[str, dict] = {
    "cpu": {"hidden": 256, "pool_hw": (4, 5)},
    "tiny": {"channels": (4, 4, 8), "hidden": 16, "out_dim": 8, "pool_hw": (2, 2)},
}

FEATURE_TRAIN_PRESETS: dict[str, dict] = {
    "cpu": {"batch_size": 64, "updates": 6000, "lr": 1e-3},
    "tiny": {"batch_size": 8, "updates": 4, "lr": 1e-3, "max_gap": 20, "eval_pairs": 50,
             "ckpt_every": 2},
}

# ------------------------------------------------------------------ policies
# kind → preset → overlay of its config (reasons: ``aifnav.models.policy.config``)
POLICY_PRESETS: dict[str, dict[str, dict]] = {
    "diffusion": {
        "cpu": {"down_dims": (32, 64, 128), "step_embed_dim": 64},
        "tiny": {"enc_channels": (4, 4, 8), "keypoints": 4, "down_dims": (8, 16),
                 "step_embed_dim": 8, "n_groups": 4},
    },
    "gsp": {
        "cpu": {"hidden": (256, 256)},
        "tiny": {"enc_channels": (4, 4, 8), "keypoints": 4, "hidden": (16,)},
    },
    "cem": {
        "tiny": {"samples": 20, "iterations": 5},
    },
}

# kind → preset → overlay of the policy ``TrainConfig``; the kinds here are the trainable ones
POLICY_TRAIN_PRESETS: dict[str, dict[str, dict]] = {
    "diffusion": {
        "cpu": {"batch_size": 64, "epochs": 200, "lr": 1e-3, "warmup_steps": 100,
                "noise_draws": 4, "max_minutes": 15.0},
        "tiny": {"batch_size": 4, "epochs": 2, "lr": 1e-3, "warmup_steps": 0,
                 "ckpt_every": 1},
    },
    "gsp": {
        "cpu": {"batch_size": 64, "epochs": 300, "lr": 1e-3, "warmup_steps": 100,
                "max_minutes": 15.0},
        "tiny": {"batch_size": 4, "epochs": 2, "lr": 1e-3, "warmup_steps": 0,
                 "ckpt_every": 1},
    },
}

"""One method, one config: what the robot runs, as one typed value every process reads.

A method is a :class:`MethodConfig` in sections (DreamerV3's one config, Nav2's one params file
with a section per server): ``efe`` (which terms enter G and the preferences behind them),
``sampling`` (candidates, M × N), ``planning`` (plan length, overlap, timeouts), ``policy`` and
``world_model`` (which kinds, which checkpoints). Each service reads only the sections of
:data:`SERVICE_SECTIONS` and takes overrides of those sections' fields as flags generated from the
model (``--sampling.M 3``, ``--efe.mode only-extrinsic``; ``aifnav/method_cli.py``), never
written by hand.

A method is resolved in one way (:func:`resolve`): the paper's defaults, then the preset's
overlay (:data:`METHOD_PRESETS`: the sizes a machine can afford), then the method's overlay (a
name of :data:`METHODS` or a json5 file, which may name a ``base`` method), then the overrides.
Every result folder and every plan report carries the resolved value, so a table row says exactly
what produced it and the deployed robot runs exactly what a table measured.

Pure data beside pydantic: this module imports nothing of the project but the base layer.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from aifnav import presets

EFE_MODES = ("full", "only-extrinsic", "only-epistemic")
# the kinds the registries hold (aifnav.models.*.registry; tests/test_method.py checks they agree)
POLICY_KINDS = ("diffusion", "gsp", "cem")
WORLD_MODEL_KINDS = ("mtrssm", "rssm", "rssm2", "rssm3", "rssm-large")
BOUND_KINDS = ("random", "oracle", "render", "belief")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EfeSection(_Section):
    """Which terms enter G (Section III-E) and the preferences behind them."""

    mode: Literal["full", "only-extrinsic", "only-epistemic"] = Field(
        "full", description="G = -epistemic + precision * extrinsic (full), or one term alone")
    epistemic: Literal["lower-kl", "higher-kl"] = Field(
        "lower-kl", description="the epistemic value: the paper's lower-level KL on imagined "
                                "frames re-encoded (decode -> encode every step), or the slow "
                                "level's KL on latents alone (no frame decoded; imagine.py)")
    bump_term: bool = Field(
        True, description="add the bump modality's term when the world model answers one; "
                          "false: the paper's two-term EFE whatever the model")
    bump_preference: float | None = Field(
        None, gt=0.0, lt=1.0,
        description="p(bump | C) of the preference for not bumping, in place of the "
                    "checkpoints' (world model; bump.py)")


class SamplingSection(_Section):
    """How many candidates are proposed and how many samples imagine each (DESIGN §1)."""

    candidates: int = Field(presets.NUM_CANDIDATES, ge=1, le=64,
                            description="candidate sequences a proposal holds")
    M: int = Field(5, ge=1, le=64, description="higher-level samples per imagined step")
    N: int = Field(5, ge=1, le=64, description="lower-level samples per higher-level one")
    # beyond the paper (issue 22): an escape the policy seldom proposes once the collision
    # monitor has stopped the robot close to an obstacle (models/policy/repertoire.py)
    turns: tuple[float, ...] = Field(
        (), max_length=16, description="heading changes (degrees, + left) of turn-then-drive "
                                       "candidates added to the policy's, each turning in "
                                       "place to it and then driving straight")

    @field_validator("turns")
    @classmethod
    def _turns_in_range(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        for deg in v:
            if not (math.isfinite(deg) and 0.0 < abs(deg) <= 180.0):
                raise ValueError(f"turns: {deg} must be a finite heading change in "
                                 f"[-180, 180] degrees, not 0")
        return v


class PlanningSection(_Section):
    """When the selector decides and how much of the chosen candidate runs."""

    execute: int = Field(presets.T_A, ge=1, le=presets.T_F,
                         description="steps of the chosen candidate executed before the next "
                                     "decision (T_a); the precision schedule keeps its pace "
                                     "in steps")
    overlap: int | None = Field(None, ge=0, description="plan the next sequence when this many "
                                                        "plan steps remain; none: adaptive "
                                                        "(0 in lockstep)")
    stop_on_bump: bool = Field(False, description="a plan ends at its first contact onset and "
                                                  "the selector plans again from there (the "
                                                  "paper's plans run their T_a steps)")
    propose_timeout: float = Field(20.0, gt=0.0, description="s the selector waits for a "
                                                            "proposal")
    efe_timeout: float = Field(60.0, gt=0.0, description="s the selector waits for EFE terms")


class RangeSection(_Section):
    """The LiDAR's range modality (issue 22, beyond the paper): the clearance each candidate
    keeps, predicted from the latest scan and the robot's motion (``models/clearance.py``),
    under a prior preference for keeping ``keep`` metres."""

    enabled: bool = Field(False, description="add the clearance term to G (needs a scan in "
                                             "the observations)")
    # the clearance the bridge's collision monitor enforces: a candidate pays for what the
    # monitor would cut. Asking for more (0.10 m, falling off over 0.05 m: 0.3 nats a step at
    # 0.15 m) kept the honest-height robot out of the passages beside the table: 0 of 4 trials
    # to goal view 9 on main, against 3 of 4 camera-only (results/nav/range)
    keep: float = Field(presets.MONITOR_STOP_MARGIN, gt=0.0, le=2.0,
                        description="m of clearance the preference asks for")
    softness: float = Field(0.02, gt=0.0, le=1.0, description="m over which the preference "
                                                            "falls off below keep")
    radius: float = Field(presets.ROBOT_RADIUS, gt=0.0, le=1.0,
                          description="m, the footprint's radius the clearance is kept from")


class PolicySection(_Section):
    """Which policy proposes the candidates (DESIGN §1; GSP and CEM are drop-in)."""

    kind: Literal["diffusion", "gsp", "cem"] = Field("diffusion", description="policy kind")
    checkpoint: str | None = Field(None, description="checkpoint folder, relative to --models "
                                                     "(none: the kind's name; CEM: none)")


class WorldModelSection(_Section):
    """Which world model imagines, and what answers the EFE terms."""

    kind: Literal["mtrssm", "rssm", "rssm2", "rssm3", "rssm-large"] = Field(
        "mtrssm", description="world model kind (Table I)")
    checkpoint: str | None = Field(None, description="checkpoint folder, relative to --models "
                                                     "(none: the kind's name)")
    feature: str = Field("feature", description="feature encoder f checkpoint folder")
    outcome: str | None = Field(None, description="outcome model checkpoint folder: the "
                                                  "extrinsic and bump terms are read from it "
                                                  "(beyond the paper); none: imagination's")
    bf16: bool = Field(False, description="each imagined step's decode -> re-encode in "
                                          "bfloat16 (changes the numbers)")
    bound: Literal["random", "oracle", "render", "belief"] | None = Field(
        None, description="sim only: a bound answers the EFE terms in the world model's place")
    true_bump: bool = Field(False, description="render bound: the bump term on the true "
                                               "bumper state")
    belief_res: float = Field(0.1, gt=0.0, le=1.0, description="belief bound: the view "
                                                               "lattice's spacing, m")
    belief_headings: int = Field(24, ge=4, le=72, description="belief bound: the view "
                                                             "lattice's headings")


SECTIONS: dict[str, type[_Section]] = {
    "efe": EfeSection, "sampling": SamplingSection, "planning": PlanningSection,
    "range": RangeSection, "policy": PolicySection, "world_model": WorldModelSection}

# the sections each service reads (and takes overrides of); nothing else of the method
SERVICE_SECTIONS: dict[str, tuple[str, ...]] = {
    "selector": ("efe", "sampling", "planning", "range"),
    # sampling: its decision's size is the world model's admission budget (issue 23)
    "worldmodel": ("world_model", "efe", "sampling"),
    "bound": ("world_model", "efe"),  # efe: the render bound's epistemic value
    "policy": ("policy", "efe", "sampling"),  # CEM scores its samples with the EFE
    "stack": tuple(SECTIONS),  # eval nav and the demo launch every service
}


# (section, field) added after results recorded their methods' digests (MethodConfig.digest)
_LATER_FIELDS = (("sampling", "turns"),)


class MethodConfig(BaseModel):
    """A method: its name, the preset it was sized by, and its sections (paper defaults)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "paper"
    preset: Literal["paper", "cpu", "tiny"] = "paper"
    efe: EfeSection = EfeSection()
    sampling: SamplingSection = SamplingSection()
    planning: PlanningSection = PlanningSection()
    range: RangeSection = RangeSection()
    policy: PolicySection = PolicySection()
    world_model: WorldModelSection = WorldModelSection()

    def digest(self) -> str:
        """8 hex digits of the canonical JSON: two processes running the same method agree. A
        field added since methods were recorded (``_LATER_FIELDS``) enters only when it is not
        at its default, so the digests in results written before it still name the same
        method."""
        data = self.model_dump(mode="json")
        for section, field in _LATER_FIELDS:
            part = getattr(self, section)
            if getattr(part, field) == type(part).model_fields[field].default:
                del data[section][field]
        text = json.dumps(data, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:8]

    def label(self) -> str:
        """name@digest, as replies and reports carry it (the name capped: ids are short)."""
        return f"{self.name[:48]}@{self.digest()}"

    def write(self, path: str | Path) -> Path:
        """The resolved method as JSON (valid json5): ``--method PATH`` reads it back equal."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.model_dump(mode="json"), indent=1) + "\n")
        tmp.replace(path)
        return path


# Sizes per preset (the mechanism of aifnav.presets: overlays of the paper's defaults).
# ``cpu``: M = N = 5 → 2 × 2, since one decision costs 8 × M × N × 64 decode + encode + f passes
# (≈ 0.6 ms each here at the cpu world-model width): 12,800 passes (≈ 8 s) would not fit the
# 6.4 s a plan lasts, 2,048 (≈ 1.3 s) do, and both levels are still sampled.
METHOD_PRESETS: dict[str, dict] = {
    "paper": {},
    "cpu": {"sampling": {"M": 2, "N": 2}},
    "tiny": {"sampling": {"M": 1, "N": 2}},
}

# beyond the paper: the extrinsic and bump terms from the outcome model, and plans that end at
# their first bump (the twin's Create 3 reflex backs off; driving the rest of the plan into the
# same obstacle only bumps again)
_OUTCOME = {"world_model": {"outcome": "outcome"}, "planning": {"stop_on_bump": True}}
_EXTRINSIC = {"efe": {"mode": "only-extrinsic"}}
_HIGHER_KL = {"efe": {"epistemic": "higher-kl"}}  # the default's epistemic value (imagine.py)
_CEM = {"policy": {"kind": "cem"},
        # CEM scores hundreds of sequences a proposal: the selector waits that long for it
        "planning": {"propose_timeout": 900.0}}


def merge(base: dict, overlay: dict) -> dict:
    """``overlay`` over ``base``, section by section (a new dict; neither is changed)."""
    out = dict(base)
    for key, value in overlay.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def _with(*overlays: dict) -> dict:
    out: dict = {}
    for o in overlays:
        out = merge(out, o)
    return out


# The methods of the paper's tables, in the order tables list them: overlays of the defaults.
METHODS: dict[str, dict] = {
    # the paper's method: MTRSSM imagination, diffusion policy, the two-term EFE
    "paper": {},
    "only-extrinsic": _EXTRINSIC,
    "only-epistemic": {"efe": {"mode": "only-epistemic"}},
    "rssm": {"world_model": {"kind": "rssm"}},
    "gsp": {"policy": {"kind": "gsp"}},
    "cem": _CEM,
    # beyond the paper: the extrinsic and bump terms from the outcome model (the default)
    "outcome": _OUTCOME,
    "outcome-extrinsic": _with(_OUTCOME, _EXTRINSIC),
    # a stricter preference for not bumping, p(bump | C) = 1e-4 in place of 1e-2 (bump.py)
    "outcome-strict": _with(_OUTCOME, {"efe": {"bump_preference": 1e-4}}),
    "outcome-extrinsic-strict": _with(_OUTCOME, _EXTRINSIC, {"efe": {"bump_preference": 1e-4}}),
    # the paper's two-term EFE on the outcome model's f: the bump term left out of G
    "outcome-nobump": _with(_OUTCOME, {"efe": {"bump_term": False}}),
    "outcome-extrinsic-nobump": _with(_OUTCOME, _EXTRINSIC, {"efe": {"bump_term": False}}),
    # the epistemic value on latents alone (issues 21, 24): the slow level's KL along an
    # open-loop rollout, no frame decoded (imagine.py)
    "outcome-higher-kl": _with(_OUTCOME, _HIGHER_KL),
    # replanning every 16 steps in place of the paper's T_a = 32
    "outcome-replan16": _with(_OUTCOME, {"planning": {"execute": 16}}),
    # the outcome model from data a robot collects by itself (issue 20): roaming only (round
    # 0: models/outcome-roam), then rounds of its own use (aifnav collect own)
    "outcome-roam": _with(_OUTCOME, {"world_model": {"outcome": "outcome-roam"}}),
    # ... after two rounds of its own use (96 tasks each, the default's epistemic value;
    # models/outcome-own2, results/nav/own): 72.2 / 91.7 % in main / main-b, but 12-23
    # contacts a trial, since its data hold bumps only of the plans it chose
    "outcome-own": _with(_OUTCOME, _HIGHER_KL, {"world_model": {"outcome": "outcome-own2"}}),
    # ... trained on both rounds with careless roaming beside them (aifnav collect
    # --bump-prob: bumps of commands it would not have chosen), from the roaming model
    "outcome-own-mix": _with(_OUTCOME, _HIGHER_KL,
                               {"world_model": {"outcome": "outcome-own-mix"}}),
    # ... under the stricter preference for not bumping (1e-4 in place of 1e-2): its bump
    # predictions span a third of the counterfactual model's range (a base rate of 2 % of
    # steps in its data), so the default preference weighs them a third as much
    "outcome-own-mix-strict": _with(_OUTCOME, _HIGHER_KL, {"efe": {"bump_preference": 1e-4},
                                                            "world_model": {
                                                                "outcome": "outcome-own-mix"}}),
    # the default with f's driven-distance head (issues 20, 22): the goal preference measures
    # the way the robot drove between two views, around the furniture (aifnav train driven)
    "outcome-higher-kl-driven": _with(_OUTCOME, _HIGHER_KL,
                                      {"world_model": {"feature": "feature-driven"}}),
    # ... on the outcome model of the robot's own data (issue 20: nothing a simulator gives)
    "outcome-own-driven": _with(_OUTCOME, _HIGHER_KL, {"world_model": {
        "outcome": "outcome-own2", "feature": "feature-driven"}}),
    # the TurtleBot 4's LiDAR as a second sense (issue 22): the clearance term beside the
    # camera's; the paper's camera-only method stays "paper"
    "outcome-range": _with(_OUTCOME, {"range": {"enabled": True}}),
    # ... on the default method, with turn-then-drive escapes beside the proposals: the way
    # out once the collision monitor has stopped the robot short of an obstacle
    "outcome-range-turns": _with(_OUTCOME, _HIGHER_KL, {
        "range": {"enabled": True},
        "sampling": {"turns": (-135.0, -90.0, 90.0, 135.0, 180.0)}}),
    # ... with f's driven-distance head
    "outcome-range-turns-driven": _with(_OUTCOME, _HIGHER_KL, {
        "range": {"enabled": True},
        "sampling": {"turns": (-135.0, -90.0, 90.0, 135.0, 180.0)},
        "world_model": {"feature": "feature-driven"}}),
    # the paper's ablations (Table III) of the stack with the outcome model
    "outcome-rssm": _with(_OUTCOME, {"world_model": {"kind": "rssm"}}),
    "outcome-gsp": _with(_OUTCOME, {"policy": {"kind": "gsp"}}),
    "outcome-cem": _with(_OUTCOME, _CEM),
    # the bounds (sim only): the same candidates and selector, scored by the sim's truth
    "random": {"world_model": {"bound": "random"}},
    "oracle": {"world_model": {"bound": "oracle"}},
    "render": {"world_model": {"bound": "render"}},
    "render-extrinsic": _with({"world_model": {"bound": "render"}}, _EXTRINSIC),
    # the default's epistemic value, the slow level's KL, on the same rendered frames (issue
    # 21: the formula apart from the imagination)
    "render-higher-kl": _with({"world_model": {"bound": "render"}}, _HIGHER_KL),
    "render-bump": {"world_model": {"bound": "render", "true_bump": True}},
    "render-extrinsic-bump": _with({"world_model": {"bound": "render", "true_bump": True}},
                                   _EXTRINSIC),
    # the exploration bound (issue 21): a pose belief with a perfect model of the camera; the
    # information its views bring about where the robot is, beside the expected path distance
    "belief": {"world_model": {"bound": "belief"}},
    "belief-extrinsic": _with({"world_model": {"bound": "belief"}}, _EXTRINSIC),
}

# what the demo, eval nav and the systemd units run when none is named: the outcome model with
# the epistemic value on latents, its extrinsic term read through f's driven-distance head. On
# the honest twin (36 trials a set, results/nav/driven) it reached 94.4 / 97.2 / 94.4 % in main
# (seeds 0, 1) and main-b, where the same without the head ("outcome-higher-kl") reached 83.3 /
# 80.6 / 80.6. Its decision costs a quarter of the paper's lower-level KL's ("outcome";
# results/decision), which a fleet, a loaded host and recovery after a fault need (issues 23,
# 24); it keeps the epistemic term that issue 21 is to make pay
DEFAULT_METHOD = "outcome-higher-kl-driven"
DEFAULT_PRESET = "cpu"


def read_file(path: str | Path) -> dict:
    """A method file (json5: comments and trailing commas allowed) as its overlay dict."""
    import json5  # only a file needs the parser

    path = Path(path)
    try:
        data = json5.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"method file {path}: {exc}") from exc
    except ValueError as exc:
        raise ValueError(f"method file {path} is not json5: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"method file {path} must hold an object, got {type(data).__name__}")
    return data


def _errors(exc: ValidationError, where: str) -> str:
    parts = []
    for e in exc.errors():
        field = ".".join(str(p) for p in e["loc"])
        parts.append(f"{field}: {e['msg']}, got {e.get('input')!r}")
    return f"{where}: " + "; ".join(parts)


def resolve(method: str | Path = DEFAULT_METHOD, preset: str | None = None,
            overrides: dict | None = None) -> MethodConfig:
    """The method ``method`` (a name of METHODS or a json5 file) at ``preset`` (None: the
    file's, else DEFAULT_PRESET), with ``overrides`` ({section: {field: value}}) on top.

    A file's ``base`` names the method it overlays (default: the paper's defaults alone); a
    file written by :meth:`MethodConfig.write` resolves to the value that was written. Errors
    name the field and the value."""
    text = str(method)
    if text in METHODS:
        name, overlay = text, dict(METHODS[text])
    elif text.endswith((".json5", ".json")) or Path(text).is_file():
        overlay = read_file(text)
        name = overlay.pop("name", Path(text).stem)
        base = overlay.pop("base", None)
        if base is not None:
            if base not in METHODS:
                raise ValueError(f"method file {text}: base must be one of {list(METHODS)}, "
                                 f"got {base!r}")
            overlay = merge(METHODS[base], overlay)
    else:
        raise ValueError(f"method must be one of {list(METHODS)} or a .json5 file, got {text!r}")
    preset = preset or overlay.pop("preset", None) or DEFAULT_PRESET
    overlay.pop("preset", None)
    if preset not in METHOD_PRESETS:
        raise ValueError(f"preset must be one of {list(METHOD_PRESETS)}, got {preset!r}")
    raw = _with(METHOD_PRESETS[preset], overlay, overrides or {}, {"name": name,
                                                                    "preset": preset})
    try:
        return MethodConfig.model_validate(raw)
    except ValidationError as exc:
        raise ValueError(_errors(exc, f"method {name}")) from None


def rollout_epistemic(cfg: MethodConfig) -> str | None:
    """The epistemic value the world model's rollout computes for ``cfg`` (``Engine``'s
    ``epistemic``): the method's, or None where G has no epistemic term and the outcome model
    answers the others, so that no rollout runs at all."""
    skip = cfg.efe.mode == "only-extrinsic" and cfg.world_model.outcome is not None
    return None if skip else cfg.efe.epistemic


def checkpoint_dir(models: str | Path, folder: str) -> Path:
    """A checkpoint folder of a method: absolute as it is, relative under ``models``."""
    p = Path(folder)
    return p if p.is_absolute() else Path(models) / p


def sampling_of(preset: str) -> tuple[int, int]:
    """(M, N) the ``preset`` samples every imagined step with (benchmarks time it)."""
    s = resolve("paper", preset).sampling
    return s.M, s.N

"""The one checkpoint format of every model (world models, f, policies): safetensors + json.

A checkpoint directory holds ::

    config.json                    {"format", "version", "kind", "model": {...}, "train": {...},
                                    "step", "ema_step", "state_dir", ...provenance (preset, data,
                                    train_seconds, val_loss, ...)}; written last, it names the step
    model.safetensors              the trained weights (buffers included)
    ema.safetensors                their exponential moving average, where the trainer keeps one:
                                   what inference loads when it is there
    <state>/optimizer.safetensors  optimizer tensors; param groups and non-tensor state as json in
                                   its metadata — for ``--resume``

``<state>`` is ``state_dir`` (default: the checkpoint directory itself). With an EMA the raw
weights are resume state too and go to ``<state>/model.safetensors``, so a deployable checkpoint
can be just ``config.json`` + ``ema.safetensors``.

Every file is written to a temporary name beside it and ``os.replace``d into place
(:func:`aifnav.atomic.write_atomic`), every safetensors file records the step it belongs to, and
``config.json`` is replaced last: a crash between files is detected on load ("interrupted save")
instead of silently mixing two steps. Nothing is pickled.

Checkpoints of the two formats before this one (``aifnav-policy`` and the world model's) are
rewritten in place by ``python -m aifnav.models.checkpoint convert DIR...``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from aifnav.atomic import write_atomic
from aifnav.models.policy.config import CONFIGS as POLICY_CONFIGS
from aifnav.models.policy.registry import POLICIES
from aifnav.models.worldmodel.config import FeatureConfig, OutcomeConfig, WorldModelConfig
from aifnav.models.worldmodel.feature import FeatureEncoder
from aifnav.models.worldmodel.outcome import OutcomeModel
from aifnav.models.worldmodel.registry import WORLD_MODELS, build_world_model

FORMAT = "aifnav-checkpoint"
VERSION = 1
LEGACY_POLICY_FORMAT = "aifnav-policy"  # policy checkpoints before this module


# ------------------------------------------------------------------ the model of each kind


def build_model(kind: str, model_cfg: dict, **kwargs) -> nn.Module:
    """The (untrained) model of ``kind`` from its config json: any world model kind of
    ``WORLD_MODELS``, ``feature``, or a policy kind of ``POLICIES``."""
    if kind in WORLD_MODELS:
        return build_world_model(WorldModelConfig.model_validate(model_cfg))
    if kind == "feature":
        return FeatureEncoder(FeatureConfig.model_validate(model_cfg))
    if kind == "outcome":
        return OutcomeModel(OutcomeConfig.model_validate(model_cfg))
    if kind in POLICIES:
        return POLICIES[kind](POLICY_CONFIGS[kind].model_validate(model_cfg), **kwargs)
    raise ValueError(f"kind must be one of "
                     f"{sorted([*WORLD_MODELS, 'feature', 'outcome', *POLICIES])}, "
                     f"got {kind!r}")


# ------------------------------------------------------------------ optimizer state


def flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimizer state → (tensors ``state.<param>.<name>``, json-able {param_groups, scalars})."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for idx, state in sd["state"].items():
        for name, value in state.items():
            if torch.is_tensor(value):
                tensors[f"state.{idx}.{name}"] = value
            else:
                scalars[f"state.{idx}.{name}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def unflatten_optimizer(tensors: dict, meta: dict) -> dict:
    """The inverse of :func:`flatten_optimizer`: an ``Optimizer.load_state_dict`` dict."""
    state: dict[int, dict] = {}
    for key, value in [*tensors.items(), *meta.get("scalars", {}).items()]:
        _, idx, name = key.split(".", 2)
        state.setdefault(int(idx), {})[name] = value
    return {"state": state, "param_groups": meta["param_groups"]}


# ------------------------------------------------------------------ writing


def _save_tensors(path: Path, tensors: dict[str, torch.Tensor], step: int,
                  metadata: dict[str, str] | None = None) -> None:
    flat = {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}
    meta = {"step": str(step), **(metadata or {})}
    write_atomic(path, lambda tmp: save_file(flat, tmp, metadata=meta))


def save(out: str | Path, model: nn.Module, meta: dict, step: int, *,
         optimizer: torch.optim.Optimizer | None = None, ema_model: nn.Module | None = None,
         ema_step: int | None = None, state_dir: str | Path | None = None) -> Path:
    """Write ``model`` at ``step`` with ``meta`` ({"kind", "model": cfg json, "train": cfg json,
    provenance...}); the optimizer and the EMA copy when given. Returns ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = Path(state_dir) if state_dir is not None else out
    state.mkdir(parents=True, exist_ok=True)
    if "kind" not in meta or "model" not in meta:
        raise ValueError(f"meta must hold 'kind' and 'model', got keys {sorted(meta)}")
    text = json.dumps({"format": FORMAT, "version": VERSION, **meta, "step": step,
                       "ema_step": ema_step if ema_model is not None else None,
                       "state_dir": "." if state == out else str(state.resolve())}, indent=1)
    _save_tensors((state if ema_model is not None else out) / "model.safetensors",
                  model.state_dict(), step)
    if ema_model is not None:
        _save_tensors(out / "ema.safetensors", ema_model.state_dict(), step)
    if optimizer is not None:
        tensors, opt_meta = flatten_optimizer(optimizer)
        _save_tensors(state / "optimizer.safetensors", tensors, step,
                      {"optimizer": json.dumps(opt_meta)})
    write_atomic(out / "config.json", lambda tmp: Path(tmp).write_text(text))
    return out


# ------------------------------------------------------------------ reading


def read_meta(path: str | Path) -> dict:
    """config.json of checkpoint ``path``; errors name the file and what is wrong."""
    cfg_path = Path(path) / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{path} is not a checkpoint directory (no config.json)")
    meta = json.loads(cfg_path.read_text())
    if meta.get("format") != FORMAT:
        hint = (" (an older format: python -m aifnav.models.checkpoint convert DIR)"
                if _legacy_kind(meta) else "")
        raise ValueError(f"{cfg_path}: format must be {FORMAT!r}, got {meta.get('format')!r}"
                         f"{hint}")
    return meta


def state_path(path: str | Path, meta: dict) -> Path:
    """Where the resume state (optimizer; raw weights when an EMA is kept) of ``path`` lives."""
    return Path(path) / meta.get("state_dir", ".")


def _model_file(path: Path, meta: dict) -> Path:
    return (state_path(path, meta) if meta.get("ema_step") is not None else path) / \
        "model.safetensors"


def _check_step(path: Path, step: int) -> dict[str, str]:
    with safe_open(str(path), framework="pt") as fh:
        metadata = fh.metadata() or {}
    got = int(metadata.get("step", -1))
    if got != step:
        raise ValueError(f"{path}: step {got} does not match config.json step {step} "
                         f"(interrupted save?)")
    return metadata


def load_state(path: str | Path, which: str = "ema") -> tuple[dict, dict[str, torch.Tensor]]:
    """(meta, weights): ``which`` = "ema" (the EMA copy; the raw weights where none is kept,
    i.e. what inference loads) or "model" (the raw weights)."""
    if which not in ("ema", "model"):
        raise ValueError(f"which must be 'ema' or 'model', got {which!r}")
    path = Path(path)
    meta = read_meta(path)
    f = path / "ema.safetensors"
    if which == "model" or not f.is_file():
        f = _model_file(path, meta)
    _check_step(f, meta["step"])
    return meta, load_file(str(f))


def load_model(path: str | Path, device: str = "cpu", which: str = "ema") -> nn.Module:
    """The model stored in ``path`` (any kind), in eval mode."""
    meta, weights = load_state(path, which)
    model = build_model(meta["kind"], meta["model"])
    model.load_state_dict(weights, strict=True)
    return model.to(device).eval()


def _load_family(path, device: str, kinds, what: str) -> nn.Module:
    kind = read_meta(path).get("kind")
    if kind not in kinds:
        raise ValueError(f"{path}: kind must be {what} ({sorted(kinds)}), got {kind!r}")
    return load_model(path, device)


def load_world_model(path: str | Path, device: str = "cpu") -> nn.Module:
    """The world model stored in ``path`` (any kind of the registry), in eval mode."""
    return _load_family(path, device, WORLD_MODELS, "a world model")


def load_feature(path: str | Path, device: str = "cpu") -> nn.Module:
    """The feature encoder f stored in ``path``, in eval mode."""
    return _load_family(path, device, ("feature",), "the feature encoder")


def load_outcome(path: str | Path, device: str = "cpu") -> nn.Module:
    """The outcome model stored in ``path`` (``models/worldmodel/outcome.py``), in eval mode."""
    return _load_family(path, device, ("outcome",), "the outcome model")


def load_policy(path: str | Path, device: str = "cpu", which: str = "ema") -> nn.Module:
    """A trained diffusion policy or GSP, EMA weights by default, in eval mode."""
    kind = read_meta(path).get("kind")
    if kind not in POLICIES:
        raise ValueError(f"{path}: kind must be a policy ({sorted(POLICIES)}), got {kind!r}")
    return load_model(path, device, which)


def load_optimizer(path: str | Path, optimizer: torch.optim.Optimizer) -> None:
    """Optimizer state of checkpoint ``path`` into ``optimizer`` (for resuming)."""
    path = Path(path)
    meta = read_meta(path)
    f = state_path(path, meta) / "optimizer.safetensors"
    metadata = _check_step(f, meta["step"])
    optimizer.load_state_dict(unflatten_optimizer(load_file(str(f)),
                                                  json.loads(metadata["optimizer"])))


# ------------------------------------------------------------------ the formats before this one


def _legacy_kind(meta: dict) -> str | None:
    """'policy' or 'worldmodel' for the two formats this one replaced, else None."""
    if meta.get("format") == LEGACY_POLICY_FORMAT:
        return "policy"
    if "format" not in meta and "kind" in meta and "model" in meta:
        return "worldmodel"
    return None


def convert(path: str | Path) -> bool:
    """Rewrite the checkpoint ``path`` of an older format in place (weights untouched).

    ``aifnav-policy``: "config" → "model", "elapsed_s" → "train_seconds", the optimizer's param
    groups move from config.json into optimizer.safetensors (where ``state_dir`` is reachable;
    elsewhere the resume state is dropped, the weights still load). World model / f (no
    "format"): train_state.safetensors → optimizer.safetensors. Returns False if ``path`` is
    current.
    """
    path = Path(path)
    meta = json.loads((path / "config.json").read_text())
    if meta.get("format") == FORMAT:
        return False
    legacy = _legacy_kind(meta)
    step = int(meta["step"])
    if legacy == "policy":
        new = {k: v for k, v in meta.items()
               if k not in ("format", "version", "config", "optimizer", "elapsed_s")}
        new["model"] = meta["config"]
        if "elapsed_s" in meta:
            new["train_seconds"] = meta["elapsed_s"]
        state = path / meta.get("state_dir", ".")
        old_opt = state / "optimizer.safetensors"
        if meta.get("optimizer") and old_opt.is_file():
            _check_step(old_opt, step)
            tensors = {f"state.{k}": v for k, v in load_file(str(old_opt)).items()}
            opt_meta = {"param_groups": meta["optimizer"]["param_groups"],
                        "scalars": {f"state.{k}": v
                                    for k, v in meta["optimizer"].get("scalars", {}).items()}}
            _save_tensors(old_opt, tensors, step, {"optimizer": json.dumps(opt_meta)})
    elif legacy == "worldmodel":
        new = {**meta, "ema_step": None, "state_dir": "."}
        old_opt = path / "train_state.safetensors"
        if old_opt.is_file():
            metadata = _check_step(old_opt, step)
            # the same "state.<param>.<name>" keys; non-tensor values were stored as 0-d tensors
            opt_meta = {"param_groups": json.loads(metadata["param_groups"]), "scalars": {}}
            _save_tensors(path / "optimizer.safetensors", load_file(str(old_opt)), step,
                          {"optimizer": json.dumps(opt_meta)})
            old_opt.unlink()
    else:
        raise ValueError(f"{path / 'config.json'}: not a checkpoint of a known format "
                         f"(format {meta.get('format')!r})")
    head = {"format": FORMAT, "version": VERSION, "kind": new.pop("kind"),
            "model": new.pop("model")}
    text = json.dumps({**head, **new}, indent=1)
    write_atomic(path / "config.json", lambda tmp: Path(tmp).write_text(text))
    return True


def main(argv: list[str]) -> int:
    """``python -m aifnav.models.checkpoint convert DIR...`` (no argparse: models stay CLI-free)."""
    if len(argv) < 2 or argv[0] != "convert":
        print("usage: python -m aifnav.models.checkpoint convert DIR...", file=sys.stderr)
        return 2
    for d in argv[1:]:
        print(f"{d}: {'converted' if convert(d) else 'already current'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

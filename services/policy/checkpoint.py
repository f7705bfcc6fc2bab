"""Policy checkpoints: a directory of safetensors weights and one config json.

::

    config.json            format, kind, model config, train config, step/epoch, normaliser stats,
                           optimizer hyper-parameters (json); written last, it names the step
    ema.safetensors        EMA weights (incl. the action min/max buffers): what inference loads
    <state>/model.safetensors      raw weights       } resume only; <state> is ``state_dir``
    <state>/optimizer.safetensors  AdamW moments     } (default: the checkpoint directory itself),
                                                       so a deployable checkpoint can stay small

Every file is written to a temporary name in the same directory and ``os.replace``d into place, and
each safetensors file records the step it belongs to, so a crash mid-save is detected on load.
No pickle anywhere.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from aifnav.atomic import write_atomic
from aifnav.models.policy.config import CONFIGS

FORMAT = "aifnav-policy"
VERSION = 1




def _save_tensors(path: Path, tensors: dict[str, torch.Tensor], step: int) -> None:
    flat = {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}
    write_atomic(path, lambda tmp: save_file(flat, tmp, metadata={"step": str(step)}))


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for idx, state in sd["state"].items():
        for name, value in state.items():
            if torch.is_tensor(value):
                tensors[f"{idx}.{name}"] = value
            else:
                scalars[f"{idx}.{name}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict] = {}
    for key, value in list(tensors.items()) + list(meta.get("scalars", {}).items()):
        idx, name = key.split(".", 1)
        state.setdefault(int(idx), {})[name] = value
    return {"state": state, "param_groups": meta["param_groups"]}


class EMA:
    """Exponential moving average of weights with Diffusion Policy's warm-up:
    decay = min(max_decay, 1 − (1 + step)^−power)."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0

    def decay(self) -> float:
        return max(0.0, min(self.max_decay, 1.0 - (1.0 + self.step) ** -self.power))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for e, p in zip(self.model.parameters(), model.parameters(), strict=True):
            e.mul_(d).add_(p.detach(), alpha=1 - d)
        # Buffers (the normaliser's min/max) are data, not weights: copied, never averaged.
        for e, p in zip(self.model.buffers(), model.buffers(), strict=True):
            e.copy_(p)
        self.step += 1


def save(out: str | Path, model: nn.Module, train_cfg=None, ema: EMA | None = None,
         optimizer: torch.optim.Optimizer | None = None, step: int = 0, epoch: int = 0,
         extra: dict | None = None, state_dir: str | Path | None = None) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = Path(state_dir) if state_dir is not None else out
    state.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "version": VERSION, "kind": model.kind,
            "config": model.cfg.model_dump(mode="json"),
            "train": train_cfg.model_dump(mode="json") if train_cfg is not None else None,
            "step": step, "epoch": epoch, "normalizer": model.normalizer.stats(),
            "ema_step": ema.step if ema is not None else None,
            "state_dir": "." if state == out else str(state.resolve()), **(extra or {})}
    _save_tensors(state / "model.safetensors", model.state_dict(), step)
    if ema is not None:
        _save_tensors(out / "ema.safetensors", ema.model.state_dict(), step)
    if optimizer is not None:
        tensors, opt_meta = _flatten_optimizer(optimizer)
        _save_tensors(state / "optimizer.safetensors", tensors, step)
        meta["optimizer"] = opt_meta
    text = json.dumps(meta, indent=1)
    write_atomic(out / "config.json", lambda tmp: Path(tmp).write_text(text))
    return out


def read_meta(path: str | Path) -> dict:
    path = Path(path)
    cfg_path = path / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{path} is not a policy checkpoint (no config.json)")
    meta = json.loads(cfg_path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{cfg_path}: format must be {FORMAT!r}, got {meta.get('format')!r}")
    if meta.get("kind") not in CONFIGS:
        raise ValueError(f"{cfg_path}: kind must be one of {sorted(CONFIGS)}, "
                         f"got {meta.get('kind')!r}")
    return meta


def state_path(path: Path, meta: dict) -> Path:
    """Where the resume state (raw weights, optimizer) of checkpoint ``path`` lives."""
    return path / meta.get("state_dir", ".")


def _load_tensors(path: Path, step: int) -> dict[str, torch.Tensor]:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        got = (f.metadata() or {}).get("step")
    if got != str(step):
        raise ValueError(f"{path}: holds step {got}, config.json says {step} (interrupted save?)")
    return load_file(str(path))


def load_state(path: str | Path, which: str = "ema") -> tuple[dict, dict[str, torch.Tensor]]:
    """(meta, weights): ``which`` = "ema" (falls back to raw weights when absent) or "model"."""
    path = Path(path)
    meta = read_meta(path)
    f = path / "ema.safetensors"
    if which == "model" or not f.is_file():
        f = state_path(path, meta) / "model.safetensors"
    return meta, _load_tensors(f, meta["step"])


def load_policy(path: str | Path, device: str = "cpu", which: str = "ema"):
    """A trained diffusion policy or GSP from its checkpoint, in eval mode."""
    from aifnav.models.policy.registry import POLICIES

    meta, weights = load_state(path, which)
    cfg = CONFIGS[meta["kind"]].model_validate(meta["config"])
    model = POLICIES[meta["kind"]](cfg)
    model.load_state_dict(weights)
    return model.to(device).eval()


def load_optimizer(path: str | Path, optimizer: torch.optim.Optimizer, step: int) -> None:
    path = Path(path)
    meta = read_meta(path)
    tensors = _load_tensors(state_path(path, meta) / "optimizer.safetensors", step)
    optimizer.load_state_dict(_unflatten_optimizer(tensors, meta["optimizer"]))

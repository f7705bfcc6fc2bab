"""Checkpoints: safetensors weights + the config json that made them, written atomically.

A checkpoint directory holds

    config.json            {"kind", "preset", "model": {...}, "train": {...}, "step"}
    model.safetensors      weights (metadata: step)
    train_state.safetensors optimizer tensors (metadata: step, param groups as json) — for --resume

Each file is written to a temporary file in the same directory and ``os.replace``d into place;
``config.json`` is replaced last and the loader checks that the weights' step matches it, so an
interruption between files is detected instead of silently mixing two steps. Nothing is pickled.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from aifnav.atomic import write_atomic
from aifnav.models.worldmodel.config import FeatureConfig, WorldModelConfig


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], str]:
    sd = opt.state_dict()
    tensors = {}
    for idx, st in sd["state"].items():
        for name, val in st.items():
            t = val if torch.is_tensor(val) else torch.tensor(val)
            tensors[f"state.{idx}.{name}"] = t.detach().contiguous().clone()
    return tensors, json.dumps(sd["param_groups"])


def _optimizer_state(tensors: dict[str, torch.Tensor], groups: str) -> dict:
    state: dict[int, dict] = {}
    for key, val in tensors.items():
        _, idx, name = key.split(".", 2)
        state.setdefault(int(idx), {})[name] = val
    return {"state": state, "param_groups": json.loads(groups)}


def save(out: str | Path, model: torch.nn.Module, info: dict, step: int,
         optimizer: torch.optim.Optimizer | None = None) -> Path:
    """Write ``model`` (+ optimizer) at ``step`` with ``info`` (kind, preset, model/train cfgs)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"step": str(step)}
    weights = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    write_atomic(out / "model.safetensors", lambda p: save_file(weights, p, metadata=meta))
    if optimizer is not None:
        tensors, groups = _optimizer_tensors(optimizer)
        write_atomic(out / "train_state.safetensors",
                lambda p: save_file(tensors, p, metadata={**meta, "param_groups": groups}))
    text = json.dumps({**info, "step": step}, indent=1)
    write_atomic(out / "config.json", lambda p: Path(p).write_text(text))
    return out


def read_info(ckpt: str | Path) -> dict:
    path = Path(ckpt) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{ckpt} is not a checkpoint directory (no config.json)")
    return json.loads(path.read_text())


def _check_step(path: Path, step: int) -> None:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as fh:
        got = int((fh.metadata() or {}).get("step", -1))
    if got != step:
        raise ValueError(f"{path}: step {got} does not match config.json step {step} "
                         f"(interrupted save?)")


def load_weights(ckpt: str | Path, model: torch.nn.Module) -> dict:
    """Load weights into ``model`` (strict); returns the info dict."""
    ckpt = Path(ckpt)
    info = read_info(ckpt)
    _check_step(ckpt / "model.safetensors", info["step"])
    model.load_state_dict(load_file(str(ckpt / "model.safetensors")), strict=True)
    return info


def load_optimizer(ckpt: str | Path, optimizer: torch.optim.Optimizer) -> None:
    from safetensors import safe_open

    ckpt = Path(ckpt)
    path = ckpt / "train_state.safetensors"
    _check_step(path, read_info(ckpt)["step"])
    with safe_open(str(path), "pt") as fh:
        groups = fh.metadata()["param_groups"]
    optimizer.load_state_dict(_optimizer_state(load_file(str(path)), groups))


def load_world_model(ckpt: str | Path, device: str = "cpu") -> torch.nn.Module:
    """The world model stored in ``ckpt`` (any kind of the registry), in eval mode."""
    from aifnav.models.worldmodel.registry import build_world_model

    info = read_info(ckpt)
    model = build_world_model(WorldModelConfig.model_validate(info["model"]))
    load_weights(ckpt, model)
    return model.to(device).eval()


def load_feature(ckpt: str | Path, device: str = "cpu") -> torch.nn.Module:
    """The feature encoder f stored in ``ckpt``, in eval mode."""
    from aifnav.models.worldmodel.feature import FeatureEncoder

    info = read_info(ckpt)
    model = FeatureEncoder(FeatureConfig.model_validate(info["model"]))
    load_weights(ckpt, model)
    return model.to(device).eval()

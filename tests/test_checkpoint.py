"""The one checkpoint format: the committed models load through it with the outputs they had in
the formats before it, and the converter turns checkpoints of both older formats into it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from aifnav.models import checkpoint
from aifnav.models.policy.config import model_config
from aifnav.models.policy.registry import POLICIES
from aifnav.models.worldmodel.config import world_model_config
from aifnav.models.worldmodel.registry import build_world_model
from aifnav.train.loop import EMA

ROOT = Path(__file__).resolve().parent.parent
RECORDED = json.loads((Path(__file__).parent / "committed_models_outputs.json").read_text())


def inputs():
    g = torch.Generator().manual_seed(0)
    images = torch.rand((1, 6, 3, 60, 80), generator=g)
    acts = torch.rand((1, 6, 2), generator=g) * 0.2
    rng = np.random.default_rng(0)
    rgb = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(2)]
    return images, acts, rgb


def world_model_outputs(model) -> list[float]:
    """Filter 6 frames, decode: a pixel grid of the last reconstruction and d^l (44 values)."""
    images, acts, _ = inputs()
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        b = model.initial(1)
        for t in range(6):
            b, _ = model.observe(b, acts[:, t], images[:, t], gen)
        return torch.cat([model.decode(b)[0, :, ::20, ::20].flatten(), b.d_l[0, :8]]).tolist()


def feature_outputs(model) -> list[float]:
    with torch.no_grad():
        return model(inputs()[0][:, 0])[0].tolist()


def policy_outputs(policy) -> list[float]:
    """Every 8th step of 4 seeded candidates (64 values); the diffusion policy through its UNet's
    modules, as they were recorded (its plan: tests/test_policy_fast.py)."""
    policy.use_plan = False
    cand = policy.propose(inputs()[2], np.array([[0.1, 0.0], [0.12, 0.1]], np.float32), 4, seed=0)
    return cand[:, 2::8].flatten().tolist()


@pytest.mark.parametrize("name", ["mtrssm", "rssm", "feature", "diffusion", "gsp"])
def test_committed_checkpoints_give_the_outputs_recorded_before_conversion(name):
    torch.set_num_threads(1)
    path = ROOT / "models" / name
    assert checkpoint.read_meta(path)["format"] == checkpoint.FORMAT
    if name == "feature":
        got = feature_outputs(checkpoint.load_feature(path))
    elif name in ("diffusion", "gsp"):
        got = policy_outputs(checkpoint.load_policy(path))
    else:
        got = world_model_outputs(checkpoint.load_world_model(path))
    np.testing.assert_allclose(got, RECORDED[name], rtol=0, atol=1e-6)


# ------------------------------------------------------------------ the formats before this one


def _legacy_world_model(path: Path, model, opt, step: int) -> None:
    """What services/worldmodel/checkpoint.py wrote: no "format", train_state.safetensors."""
    path.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()},
              str(path / "model.safetensors"), metadata={"step": str(step)})
    sd = opt.state_dict()
    tensors = {f"state.{i}.{n}": (v if torch.is_tensor(v) else torch.tensor(v)).clone()
               for i, st in sd["state"].items() for n, v in st.items()}
    save_file(tensors, str(path / "train_state.safetensors"),
              metadata={"step": str(step), "param_groups": json.dumps(sd["param_groups"])})
    (path / "config.json").write_text(json.dumps(
        {"kind": model.cfg.kind, "preset": "tiny", "model": model.cfg.model_dump(mode="json"),
         "train": {}, "train_seconds": 1.5, "step": step}))


def _legacy_policy(path: Path, model, ema, opt, step: int, state: Path) -> None:
    """What services/policy/checkpoint.py wrote: format "aifnav-policy", resume state apart."""
    path.mkdir(parents=True)
    state.mkdir(parents=True)
    meta = {"step": str(step)}
    save_file({k: v.contiguous() for k, v in model.state_dict().items()},
              str(state / "model.safetensors"), metadata=meta)
    save_file({k: v.contiguous() for k, v in ema.model.state_dict().items()},
              str(path / "ema.safetensors"), metadata=meta)
    sd = opt.state_dict()
    tensors = {f"{i}.{n}": v.clone() for i, st in sd["state"].items() for n, v in st.items()
               if torch.is_tensor(v)}
    save_file(tensors, str(state / "optimizer.safetensors"), metadata=meta)
    (path / "config.json").write_text(json.dumps(
        {"format": "aifnav-policy", "version": 1, "kind": model.kind,
         "config": model.cfg.model_dump(mode="json"), "train": None, "step": step, "epoch": 3,
         "normalizer": model.normalizer.stats(), "ema_step": ema.step,
         "state_dir": str(state.resolve()), "elapsed_s": 12.0,
         "optimizer": {"param_groups": sd["param_groups"], "scalars": {}}}))


def _same_optimizer_state(a: torch.optim.Optimizer, b: torch.optim.Optimizer) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert json.loads(json.dumps(sa["param_groups"])) == json.loads(json.dumps(sb["param_groups"]))
    for i, st in sa["state"].items():
        for name, val in st.items():
            assert torch.equal(torch.as_tensor(val), torch.as_tensor(sb["state"][i][name]))


def test_convert_a_world_model_checkpoint(tmp_path):
    torch.manual_seed(0)
    model = build_world_model(world_model_config("mtrssm", "tiny"))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, eps=1e-6)
    images, acts, _ = inputs()
    loss, _, _ = model.loss(images[:, :, :, :60, :80], acts, model.initial(1))
    loss.backward()
    opt.step()
    path = tmp_path / "wm"
    _legacy_world_model(path, model, opt, step=5)
    with pytest.raises(ValueError, match="convert"):
        checkpoint.read_meta(path)
    assert checkpoint.convert(path) and not checkpoint.convert(path)
    assert not (path / "train_state.safetensors").exists()
    meta = checkpoint.read_meta(path)
    assert meta["step"] == 5 and meta["train_seconds"] == 1.5 and meta["preset"] == "tiny"
    np.testing.assert_allclose(world_model_outputs(checkpoint.load_world_model(path)),
                               world_model_outputs(model.eval()), rtol=0, atol=1e-6)
    opt2 = torch.optim.Adam(build_world_model(model.cfg).parameters(), lr=7.0)
    checkpoint.load_optimizer(path, opt2)
    _same_optimizer_state(opt, opt2)


def test_convert_a_policy_checkpoint_with_its_state_elsewhere(tmp_path):
    torch.manual_seed(0)
    model = POLICIES["gsp"](model_config("gsp", "tiny"))
    ema = EMA(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    imgs = torch.from_numpy(np.stack([np.stack(inputs()[2])[:, :120, :160]] * 2))
    for _ in range(2):
        opt.zero_grad()
        model.loss(imgs, torch.rand(2, 66, 2) * 0.2).backward()
        opt.step()
        ema.update(model)
    path, state = tmp_path / "gsp", tmp_path / "state"
    _legacy_policy(path, model, ema, opt, step=2, state=state)
    assert checkpoint.convert(path)
    meta = checkpoint.read_meta(path)
    assert meta["model"] == model.cfg.model_dump(mode="json") and "config" not in meta
    assert meta["epoch"] == 3 and meta["train_seconds"] == 12.0 and meta["ema_step"] == 2
    np.testing.assert_allclose(policy_outputs(checkpoint.load_policy(path)),
                               policy_outputs(ema.model), rtol=0, atol=1e-6)
    np.testing.assert_allclose(policy_outputs(checkpoint.load_policy(path, which="model")),
                               policy_outputs(model.eval()), rtol=0, atol=1e-6)
    opt2 = torch.optim.AdamW(POLICIES["gsp"](model.cfg).parameters(), lr=7.0)
    checkpoint.load_optimizer(path, opt2)
    _same_optimizer_state(opt, opt2)


def test_one_format_for_every_kind(tmp_path):
    """Save and load through the same functions, any kind; the loader names a wrong kind."""
    wm = build_world_model(world_model_config("rssm", "tiny"))
    checkpoint.save(tmp_path / "wm", wm, {"kind": "rssm", "model": wm.cfg.model_dump(mode="json")},
                    step=3)
    pol = POLICIES["gsp"](model_config("gsp", "tiny"))
    checkpoint.save(tmp_path / "p", pol, {"kind": "gsp", "model": pol.cfg.model_dump(mode="json")},
                    step=4, ema_model=pol, ema_step=4)
    assert type(checkpoint.load_model(tmp_path / "wm")) is type(wm)
    assert type(checkpoint.load_model(tmp_path / "p")) is type(pol)
    with pytest.raises(ValueError, match="kind must be a policy"):
        checkpoint.load_policy(tmp_path / "wm")
    with pytest.raises(ValueError, match="kind must be a world model"):
        checkpoint.load_world_model(tmp_path / "p")

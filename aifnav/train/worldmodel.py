"""``aifnav train worldmodel``: train MTRSSM or an RSSM variant on L_WM (Sections III-D, IV-E/F).

Data: 60×80 frames, windows of WORLD_MODEL_WINDOWS (600 steps every 100, a random 500-step
sub-window of each), the last episode held out. A batch of sub-windows is cut into TBPTT chunks of
50 steps; the belief is carried across chunks and detached at each boundary, one optimizer update
per chunk. Checkpoints (``aifnav.models.checkpoint``) are written only at sub-window boundaries,
so ``--resume`` restarts exactly there: the sampling RNG of iteration k is seeded by (seed, k),
which needs no saved RNG state. Writes ``loss.csv`` (one row per update, held-out loss at each
checkpoint) and ``loss.png`` beside the checkpoint.

The loop itself (optimizer, clipping, curves, resume, progress) is ``aifnav.train.loop``.

Measured cost (this machine, one thread; ``train_seconds`` in config.json): cpu preset ≈ 0.85 s
an update (8 × 50 images) with a core to itself, so 1,100 updates ≈ 16 min; the shipped models
took 2.1 s an update (39 min) because four to five training jobs shared the two cores. The paper
width ≈ 1.7 s an update at batch 8 here, and the ``paper`` preset (batch 16, 50,000 updates) is
≈ 47 h on this CPU — a GPU job.
"""

from __future__ import annotations

import argparse
import itertools
import logging
from pathlib import Path

import numpy as np
import torch

from aifnav import presets
from aifnav.data.dataset import Dataset
from aifnav.data.motion import achieved_actions
from aifnav.data.windows import WORLD_MODEL_WINDOWS, Windowing, WindowView, split_episodes
from aifnav.models.checkpoint import load_feature, load_world_model
from aifnav.models.worldmodel.config import (
    WorldModelConfig,
    WorldModelTrainConfig,
    world_model_config,
)
from aifnav.models.worldmodel.feature import frame_features
from aifnav.models.worldmodel.registry import WORLD_MODELS, build_world_model, count_parameters
from aifnav.train.loop import TrainLoop, columns, saved_configs, with_overrides

log = logging.getLogger(__name__)

CSV_FIELDS = ["step", "loss", "recon_mse", "kl_l", "kl_h", "dl_pred", "feat", "bump", "os_kl",
              "os_mse", "os_feat", "os_bump", "val_loss", "seconds"]


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default="mtrssm", choices=list(WORLD_MODELS))
    parser.add_argument("--data", required=True, help="dataset directory")
    parser.add_argument("--preset", default="cpu", choices=presets.PRESET_NAMES)
    parser.add_argument("--out", required=True, help="checkpoint directory")
    parser.add_argument("--resume", action="store_true", help="continue from --out")
    parser.add_argument("--updates", type=int, default=None, help="override the preset")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 per model)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a model or trainer config field (JSON value), e.g. "
                             "--set action_norm=true --set overshoot=16; repeatable")


def extra_columns(cfg: WorldModelConfig) -> set[str]:
    """The loss columns the options of ``cfg`` add (``overshoot.py``)."""
    cols = ({"feat"} if cfg.feature_head else set()) | ({"bump"} if cfg.bump_head else set())
    if cfg.overshoot:
        cols |= {"os_kl"} | ({"os_mse"} if cfg.overshoot_recon else set())
        cols |= {"os_feat"} if cfg.feature_head else set()
        cols |= {"os_bump"} if cfg.bump_head else set()
    return cols


# ------------------------------------------------------------------ world model


def windowing_for(seq_len: int) -> Windowing:
    if seq_len == WORLD_MODEL_WINDOWS.sample:
        return WORLD_MODEL_WINDOWS
    # non-paper sequence lengths (tiny) keep the paper's proportions 600/100/500
    return Windowing(window=seq_len * 6 // 5, stride=max(1, seq_len // 5), sample=seq_len)


def load_batch(frames, actions, spans: list[tuple[int, int]]):
    """Images (B, T, 3, H, W) in [0, 1] and previous actions (B, T, 2), a_{-1} = 0 at the start."""
    imgs = np.stack([frames[s:e] for s, e in spans])
    acts = np.stack([np.concatenate([np.zeros((1, 2), np.float32), actions[s:e - 1]])
                     for s, e in spans])
    images = torch.from_numpy(imgs).permute(0, 1, 4, 2, 3).float().div_(255.0)
    return images, torch.from_numpy(acts)


def training_actions(ds, source: str):
    """The (N, 2) actions the transition is trained on: commands, or odometry's achieved motion."""
    if source == "command":
        return ds.actions
    return achieved_actions(ds.odom, ds.episodes, ds.actions, ds.meta.get("dt", presets.DT))


def feature_batch(features, spans):
    """(B, T, D) f(o_t) of the spans, or None."""
    if features is None:
        return None
    return torch.from_numpy(np.stack([features[s:e] for s, e in spans]))


def bump_batch(collision, spans):
    """(B, T) bump flags of the step into each frame, aligned like the previous actions
    (0 at a span's first frame), or None."""
    if collision is None:
        return None
    flags = np.stack([np.concatenate([[0.0], collision[s:e - 1]]) for s, e in spans])
    return torch.from_numpy(flags.astype(np.float32))


def init_from(model, path) -> None:
    """Start from another checkpoint's weights: every tensor they share must match; tensors only
    this model has (a head an option adds) keep their fresh initialisation."""
    src = load_world_model(path).state_dict()
    own = model.state_dict()
    bad = [k for k, v in src.items() if k not in own or own[k].shape != v.shape]
    if bad:
        raise ValueError(f"init_checkpoint {path}: tensors {bad[:5]} do not fit this model")
    model.load_state_dict(src, strict=False)
    log.info("initialised from %s (%d of %d tensors; new: %s)", path, len(src), len(own),
             sorted(set(own) - set(src)))


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    resume = args.resume and (out / "config.json").is_file()
    if resume:
        info, cfg, tcfg = saved_configs(out, WorldModelConfig, WorldModelTrainConfig)
    else:
        info = {}
        cfg = world_model_config(args.model, args.preset)
        tcfg = presets.apply_preset(WorldModelTrainConfig(), presets.WORLD_MODEL_TRAIN_PRESETS,
                                    args.preset)
    if args.updates is not None:
        tcfg = tcfg.model_copy(update={"updates": args.updates})
    cfg, tcfg = with_overrides(getattr(args, "set", []), cfg, tcfg)
    if cfg.feature_head and not tcfg.feature_checkpoint:
        raise ValueError(f"feature_head={cfg.feature_head} needs a feature_checkpoint "
                         f"(--set feature_checkpoint=models/feature), got None")

    ds = Dataset.open(args.data)
    data_stride = int(ds.meta.get("stride", {}).get("k", 1))
    if data_stride != cfg.step_stride:
        raise ValueError(f"step_stride={cfg.step_stride} needs data strided by the same k "
                         f"(aifnav data stride --k {cfg.step_stride}); {args.data} has stride "
                         f"{data_stride}")
    frames, actions = ds.frames(cfg.image_hw), training_actions(ds, tcfg.action_source)
    # f(o) of every frame, the feature head's targets (none without f)
    features = (frame_features(load_feature(tcfg.feature_checkpoint), frames)
                if cfg.feature_head and tcfg.feature_checkpoint else None)
    collision = ds.bumps.astype(np.float32) if cfg.bump_head else None
    train_eps, val_eps = split_episodes(ds, tcfg.held_out)
    windows = WindowView(ds, windowing_for(tcfg.seq_len), train_eps)
    if len(windows) == 0:
        raise ValueError(f"no {windows.windowing.window}-step window fits the training episodes "
                         f"of {args.data} (episode lengths "
                         f"{np.diff(ds.episodes).ravel().tolist()})")
    val_span = _val_spans(ds, val_eps[-1], tcfg)

    torch.manual_seed(tcfg.seed)
    model = build_world_model(cfg).to(args.device)
    if tcfg.init_checkpoint and not resume:
        init_from(model, tcfg.init_checkpoint)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr, eps=1e-6)
    chunks = tcfg.seq_len // tcfg.tbptt
    meta = {"kind": cfg.kind, "preset": args.preset if not info else info.get("preset"),
            "model": cfg.model_dump(mode="json"), "train": tcfg.model_dump(mode="json"),
            "data": str(args.data), "parameters": count_parameters(model)}
    loop = TrainLoop(out, model, opt, meta, total=tcfg.updates, grad_clip=tcfg.grad_clip,
                     csv_fields=CSV_FIELDS, title=f"{cfg.kind} ({meta['preset']})",
                     panels=columns(["loss", "recon_mse", "kl_l", "kl_h", "val_loss",
                                     *[k for k in ("feat", "bump", "os_kl", "os_mse")
                                       if k in extra_columns(cfg)]]),
                     desc=f"train {cfg.kind}", postfix=("loss", "recon_mse", "kl_l", "kl_h"))
    if resume:
        loop.resume()
    log.info("%s: %d parameters, %d training windows, %d updates (%d a sub-window)",
             cfg.kind, meta["parameters"], len(windows), tcfg.updates, chunks)

    def sub_window(iteration: int):
        """The TBPTT updates of sub-window batch ``iteration``: a loss closure a chunk, the
        belief carried between them (detached at each boundary)."""
        rng = np.random.default_rng([tcfg.seed, iteration])
        idx = rng.choice(len(windows), tcfg.batch_size, replace=len(windows) < tcfg.batch_size)
        spans = [windows.sample(int(i), rng) for i in idx]
        images, acts = load_batch(frames, actions, spans)
        images, acts = images.to(args.device), acts.to(args.device)
        feats = feature_batch(features, spans)
        feats = feats.to(args.device) if feats is not None else None
        bumps = bump_batch(collision, spans)
        bumps = bumps.to(args.device) if bumps is not None else None
        belief = model.initial(tcfg.batch_size)
        # latent sampling noise seeded per sub-window too, so a resumed run is the same run
        gen = torch.Generator(device=args.device).manual_seed(tcfg.seed * 1_000_003 + iteration)
        for c in range(chunks):
            sl = slice(c * tcfg.tbptt, (c + 1) * tcfg.tbptt)

            def update(sl: slice = sl):  # bound now: called before the next chunk
                nonlocal belief
                loss, metrics, belief = model.loss(
                    images[:, sl], acts[:, sl], belief, gen,
                    feats[:, sl] if feats is not None else None,
                    bumps[:, sl] if bumps is not None else None)
                return loss, metrics

            yield update
            belief = belief.detach()  # TBPTT boundary

    last_ckpt = loop.step

    def end_round(last: bool) -> None:
        nonlocal last_ckpt
        if loop.step - last_ckpt >= tcfg.ckpt_every or last:
            val = _val_loss(model, frames, actions, val_span, tcfg, args.device, features,
                            collision)
            loop.rows[-1]["val_loss"] = f"{val:.4f}"
            loop.save(val_loss=val)
            last_ckpt = loop.step

    model.train()
    loop.run((sub_window(i) for i in itertools.count(loop.step // chunks)), end_round)
    log.info("done: %d updates, %.0f s of training", loop.step, loop.seconds)
    return 0


def _val_spans(ds, episode: int, tcfg) -> list[tuple[int, int]]:
    """Up to 4 fixed sub-windows of the held-out episode, of ``seq_len`` (or what fits)."""
    s, e = (int(v) for v in ds.episodes[episode])
    length = min(tcfg.seq_len, e - s)
    starts = sorted({s + k * max(1, (e - s - length) // 3) for k in range(4)})
    return [(a, a + length) for a in starts if a + length <= e]


def _val_loss(model, frames, actions, spans, tcfg, device, features=None,
              collision=None) -> float:
    model.eval()
    images, acts = load_batch(frames, actions, spans)
    feats = feature_batch(features, spans)
    bumps = bump_batch(collision, spans)
    total, n = 0.0, 0
    gen = torch.Generator(device=device).manual_seed(tcfg.seed)
    with torch.no_grad():
        belief = model.initial(len(spans))
        for c in range(0, images.shape[1], tcfg.tbptt):
            sl = slice(c, c + tcfg.tbptt)
            f = feats[:, sl].to(device) if feats is not None else None
            hit = bumps[:, sl].to(device) if bumps is not None else None
            loss, _, belief = model.loss(images[:, sl].to(device), acts[:, sl].to(device), belief,
                                         gen, f, hit)
            total, n = total + float(loss), n + 1
    model.train()
    return total / max(n, 1)

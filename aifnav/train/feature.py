"""``aifnav train feature``: train f so that MSE(f(a), f(b)) tracks odometric pose distance.

Pairs (a, b) are frames of one training episode at most ``max_gap`` steps apart (gap uniform in
[1, max_gap]); the target is ``feature.odom_distance`` of their odometry (never pose_gt: a real
robot has none). Loss: squared error between MSE(f(a), f(b)) and the distance in metres, so the
extrinsic term of eq. EFE_sample is on a metre scale. Held out: the last episode; the reported
metric is the Spearman rank correlation between feature MSE and odometric distance on fixed
held-out pairs (and, diagnostics only, against the simulator's pose_gt when the dataset has it).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

log = logging.getLogger(__name__)

CSV_FIELDS = ["step", "loss", "val_spearman", "seconds"]


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="dataset directory")
    parser.add_argument("--preset", default="cpu", choices=["paper", "cpu", "tiny"])
    parser.add_argument("--out", required=True, help="checkpoint directory")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--updates", type=int, default=None, help="override the preset")
    parser.add_argument("--threads", type=int, default=1)


def sample_pairs(ds, episodes: list[int], n: int, max_gap: int, rng):
    """(n,) frame indices a, b within one episode, 1 ≤ |a − b| ≤ max_gap."""
    import numpy as np

    spans = ds.episodes[episodes]
    lens = spans[:, 1] - spans[:, 0]
    ep = rng.choice(len(spans), n, p=lens / lens.sum())
    s, e = spans[ep, 0], spans[ep, 1]
    a = s + (rng.random(n) * (e - s)).astype(np.int64)
    gap = rng.integers(1, max_gap + 1, n) * rng.choice([-1, 1], n)
    b = np.clip(a + gap, s, e - 1)
    b = np.where(b == a, np.where(a + 1 < e, a + 1, a - 1), b)
    return a, b


def evaluate(model, frames, ds, a, b, heading: float, batch: int = 256) -> dict:
    """Spearman of feature MSE vs odometric (and, if present, ground-truth) pose distance."""
    import numpy as np
    import torch

    from aifnav.models.worldmodel.feature import feature_mse, odom_distance, spearman

    model.eval()
    out = []
    with torch.no_grad():
        for k in range(0, len(a), batch):
            ia, ib = a[k:k + batch], b[k:k + batch]
            fa = model(_images(frames, ia))
            fb = model(_images(frames, ib))
            out.append(feature_mse(fa, fb).numpy())
    model.train()
    mse = np.concatenate(out)
    res = {"spearman_odom": spearman(mse, odom_distance(ds.odom[a], ds.odom[b], heading))}
    if ds.pose_gt is not None:
        res["spearman_pose_gt"] = spearman(mse, odom_distance(ds.pose_gt[a], ds.pose_gt[b],
                                                              heading))
    return res


def _images(frames, idx):
    import numpy as np
    import torch

    order = np.argsort(idx)  # memmap reads in ascending order are faster
    imgs = np.empty((len(idx), *frames.shape[1:]), np.uint8)
    imgs[order] = frames[np.asarray(idx)[order]]
    return torch.from_numpy(imgs).permute(0, 3, 1, 2).float().div_(255.0)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch
    from tqdm import tqdm

    from aifnav import presets
    from aifnav.data.dataset import Dataset
    from aifnav.data.windows import split_episodes
    from aifnav.models import checkpoint
    from aifnav.models.worldmodel.config import (
        FEATURE_PRESETS,
        FEATURE_TRAIN_PRESETS,
        FeatureConfig,
        FeatureTrainConfig,
    )
    from aifnav.models.worldmodel.feature import FeatureEncoder, feature_mse, odom_distance
    from aifnav.models.worldmodel.registry import count_parameters
    from aifnav.train.worldmodel import plot_curves, read_csv, write_csv

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    resume = args.resume and (out / "config.json").is_file()
    if resume:
        info = checkpoint.read_info(out)
        cfg = FeatureConfig.model_validate(info["model"])
        tcfg = FeatureTrainConfig.model_validate(info["train"])
        preset = info.get("preset", args.preset)
    else:
        cfg = presets.apply_preset(FeatureConfig(), FEATURE_PRESETS, args.preset)
        tcfg = presets.apply_preset(FeatureTrainConfig(), FEATURE_TRAIN_PRESETS, args.preset)
        preset = args.preset
    if args.updates is not None:
        tcfg = tcfg.model_copy(update={"updates": args.updates})
    ds = Dataset.open(args.data)
    frames = ds.frames(cfg.image_hw)
    train_eps, val_eps = split_episodes(ds, tcfg.held_out)
    va, vb = sample_pairs(ds, val_eps, tcfg.eval_pairs, tcfg.max_gap,
                          np.random.default_rng([tcfg.seed, 10**9]))

    torch.manual_seed(tcfg.seed)
    model = FeatureEncoder(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
    step, seconds = 0, 0.0
    if resume:
        checkpoint.load_weights(out, model)
        checkpoint.load_optimizer(out, opt)
        step, seconds = int(info["step"]), float(info.get("train_seconds", 0.0))
    rows = read_csv(out / "loss.csv", step)
    meta = {"kind": "feature", "preset": preset, "model": cfg.model_dump(mode="json"),
            "train": tcfg.model_dump(mode="json"), "data": str(args.data),
            "parameters": count_parameters(model)}

    def save() -> dict:
        res = evaluate(model, frames, ds, va, vb, cfg.heading_m_per_rad)
        rows[-1]["val_spearman"] = f"{res['spearman_odom']:.4f}"
        checkpoint.save(out, model, {**meta, "train_seconds": seconds, "eval": res}, step, opt)
        write_csv(out / "loss.csv", rows, CSV_FIELDS)
        plot_curves(out / "loss.png", rows, ["loss", "val_spearman"], f"feature f ({preset})")
        log.info("update %d: held-out %s", step, res)
        return res

    bar = tqdm(total=tcfg.updates, initial=step, desc="train feature", unit="upd")
    res: dict = {}
    while step < tcfg.updates:
        t0 = time.perf_counter()
        rng = np.random.default_rng([tcfg.seed, step])
        a, b = sample_pairs(ds, train_eps, tcfg.batch_size, tcfg.max_gap, rng)
        target = torch.from_numpy(
            odom_distance(ds.odom[a], ds.odom[b], cfg.heading_m_per_rad).astype(np.float32))
        f = model(torch.cat([_images(frames, a), _images(frames, b)]))
        pred = feature_mse(f[:len(a)], f[len(a):])
        loss = (pred - target).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        seconds += time.perf_counter() - t0
        step += 1
        rows.append({"step": step, "loss": f"{float(loss.detach()):.5g}",
                     "seconds": f"{seconds:.1f}"})
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        if step % tcfg.ckpt_every == 0 or step >= tcfg.updates:
            res = save()
    bar.close()
    log.info("done: %d updates, %.0f s; held-out Spearman %s", step, seconds, res)
    return 0

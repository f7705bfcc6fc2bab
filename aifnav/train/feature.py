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
import itertools
import logging
from pathlib import Path

import numpy as np
import torch

from aifnav import presets
from aifnav.data.dataset import Dataset
from aifnav.data.windows import split_episodes
from aifnav.models.worldmodel.config import FeatureConfig, FeatureTrainConfig
from aifnav.models.worldmodel.feature import FeatureEncoder, feature_mse, odom_distance, spearman
from aifnav.models.worldmodel.registry import count_parameters
from aifnav.train.loop import TrainLoop, columns, saved_configs

log = logging.getLogger(__name__)

CSV_FIELDS = ["step", "loss", "val_spearman", "seconds"]


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="dataset directory")
    parser.add_argument("--preset", default="cpu", choices=presets.PRESET_NAMES)
    parser.add_argument("--out", required=True, help="checkpoint directory")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--updates", type=int, default=None, help="override the preset")
    parser.add_argument("--threads", type=int, default=1)


def sample_pairs(ds, episodes: list[int], n: int, max_gap: int, rng):
    """(n,) frame indices a, b within one episode, 1 ≤ |a − b| ≤ max_gap."""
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
    order = np.argsort(idx)  # memmap reads in ascending order are faster
    imgs = np.empty((len(idx), *frames.shape[1:]), np.uint8)
    imgs[order] = frames[np.asarray(idx)[order]]
    return torch.from_numpy(imgs).permute(0, 3, 1, 2).float().div_(255.0)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    resume = args.resume and (out / "config.json").is_file()
    if resume:
        info, cfg, tcfg = saved_configs(out, FeatureConfig, FeatureTrainConfig)
        preset = info.get("preset", args.preset)
    else:
        cfg = presets.apply_preset(FeatureConfig(), presets.FEATURE_PRESETS, args.preset)
        tcfg = presets.apply_preset(FeatureTrainConfig(), presets.FEATURE_TRAIN_PRESETS,
                                    args.preset)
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
    meta = {"kind": "feature", "preset": preset, "model": cfg.model_dump(mode="json"),
            "train": tcfg.model_dump(mode="json"), "data": str(args.data),
            "parameters": count_parameters(model)}
    loop = TrainLoop(out, model, opt, meta, total=tcfg.updates, csv_fields=CSV_FIELDS,
                     panels=columns(["loss", "val_spearman"]), title=f"feature f ({preset})",
                     desc="train feature")
    if resume:
        loop.resume()

    def one_update(step: int):
        """The round of update ``step``: pairs drawn by (seed, step), so resuming repeats none."""
        rng = np.random.default_rng([tcfg.seed, step])
        a, b = sample_pairs(ds, train_eps, tcfg.batch_size, tcfg.max_gap, rng)
        target = torch.from_numpy(
            odom_distance(ds.odom[a], ds.odom[b], cfg.heading_m_per_rad).astype(np.float32))

        def update():
            f = model(torch.cat([_images(frames, a), _images(frames, b)]))
            pred = feature_mse(f[:len(a)], f[len(a):])
            loss = (pred - target).pow(2).mean()
            return loss, {"loss": float(loss.detach())}

        return [update]

    res: dict = {}

    def end_round(last: bool) -> None:
        nonlocal res
        if loop.step % tcfg.ckpt_every == 0 or last:
            res = evaluate(model, frames, ds, va, vb, cfg.heading_m_per_rad)
            loop.rows[-1]["val_spearman"] = f"{res['spearman_odom']:.4f}"
            loop.save(eval=res)
            log.info("update %d: held-out %s", loop.step, res)

    loop.run((one_update(s) for s in itertools.count(loop.step)), end_round)
    log.info("done: %d updates, %.0f s; held-out Spearman %s", loop.step, loop.seconds, res)
    return 0

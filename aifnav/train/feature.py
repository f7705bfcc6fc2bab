"""``aifnav train feature``: train f so that MSE(f(a), f(b)) tracks odometric pose distance
(the paper), or, with ``--set objective=reach``, so that ‖f(a) − f(b)‖ is a temporal distance.

Pairs (a, b) are frames of one training episode at most ``max_gap`` steps apart (gap uniform in
[1, max_gap]); the target is ``feature.odom_distance`` of their odometry (never pose_gt: a real
robot has none). Loss: squared error between MSE(f(a), f(b)) and the distance in metres, so the
extrinsic term of eq. EFE_sample is on a metre scale. Held out: the last episode; the reported
metric is the Spearman rank correlation between feature MSE and odometric distance on fixed
held-out pairs (and, diagnostics only, against the simulator's pose_gt when the dataset has it).

The reach objective (#9 item 5; ``FeatureTrainConfig.objective``) uses no odometry at all. Odometry
says how far apart two poses are in a straight line, through the table; what a goal preference
needs is how far the robot must *drive*. Frames g steps apart on one recorded trajectory bound that
from above (the robot just drove it in g steps); nothing bounds it from below, so random pairs are
pushed apart until the bounds of some chain of recorded paths stop them (the dual of a shortest
path, as in quasimetric RL, Wang et al. 2023). Frames of the same place in different episodes
look alike, and f maps them alike: that is what stitches the episodes into one metric of the room.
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
from aifnav.train.loop import TrainLoop, columns, saved_configs, with_overrides

log = logging.getLogger(__name__)

CSV_FIELDS = ["step", "loss", "violation_steps", "far_m", "val_spearman", "seconds"]


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="dataset directory")
    parser.add_argument("--preset", default="cpu", choices=presets.PRESET_NAMES)
    parser.add_argument("--out", required=True, help="checkpoint directory")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--updates", type=int, default=None, help="override the preset")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="FIELD=VALUE",
                        help="override a model or trainer config field (JSON value), e.g. "
                             "--set objective=reach --set distance=l2; repeatable")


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


def sample_random_pairs(ds, episodes: list[int], n: int, rng):
    """(n,) frame indices a, b drawn independently over all frames of ``episodes``."""
    spans = ds.episodes[episodes]
    lens = spans[:, 1] - spans[:, 0]
    starts = np.concatenate([[0], np.cumsum(lens)])

    def draw():
        k = rng.integers(0, starts[-1], n)
        ep = np.searchsorted(starts, k, side="right") - 1
        return spans[ep, 0] + k - starts[ep]

    return draw(), draw()


def reach_loss(model, frames, ds, episodes, tcfg, rng):
    """Path bounds on pairs ≤ ``reach_gap`` apart + push-apart of random pairs; see the module
    docstring. Returns (loss, logged numbers)."""
    n = tcfg.batch_size
    a, b = sample_pairs(ds, episodes, n, tcfg.reach_gap, rng)
    ra, rb = sample_random_pairs(ds, episodes, n, rng)
    f = model(_images(frames, np.concatenate([a, b, ra, rb])))
    near = model.distance(f[:n], f[n:2 * n])
    far = model.distance(f[2 * n:3 * n], f[3 * n:])
    bound = torch.from_numpy((np.abs(a - b) * tcfg.reach_m_per_step).astype(np.float32))
    # both terms in metres, so that one metre of push and of violation weigh alike: a squared
    # hinge lets a bound give a little (ε ≈ 1 / (2 · weight) m) instead of collapsing the metric
    violation = torch.relu(near - bound)
    push = torch.relu(tcfg.reach_cap_m - far)
    loss = tcfg.reach_weight * violation.pow(2).mean() + push.mean()
    steps = float(violation.detach().mean()) / tcfg.reach_m_per_step
    return loss, {"loss": float(loss.detach()), "violation_steps": steps,
                  "far_m": float(far.detach().mean())}


def evaluate(model, frames, ds, a, b, heading: float, batch: int = 256) -> dict:
    """Spearman of feature distance vs odometric (and, if present, ground-truth) pose distance."""
    model.eval()
    out = []
    with torch.no_grad():
        for k in range(0, len(a), batch):
            ia, ib = a[k:k + batch], b[k:k + batch]
            fa = model(_images(frames, ia))
            fb = model(_images(frames, ib))
            out.append(model.distance(fa, fb).numpy())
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
        cfg, tcfg = with_overrides(getattr(args, "overrides", []), cfg, tcfg)
    if args.updates is not None:
        tcfg = tcfg.model_copy(update={"updates": args.updates})
    if tcfg.objective == "reach" and cfg.distance != "l2":
        raise ValueError("objective 'reach' needs distance 'l2' (a metric), got "
                         f"distance={cfg.distance!r}: add --set distance=l2")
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
    panels = ["loss", "val_spearman"] + (["violation_steps", "far_m"]
                                         if tcfg.objective == "reach" else [])
    loop = TrainLoop(out, model, opt, meta, total=tcfg.updates, csv_fields=CSV_FIELDS,
                     panels=columns(panels), title=f"feature f ({preset})",
                     desc="train feature")
    if resume:
        loop.resume()

    def one_update(step: int):
        """The round of update ``step``: pairs drawn by (seed, step), so resuming repeats none."""
        rng = np.random.default_rng([tcfg.seed, step])
        if tcfg.objective == "reach":
            return [lambda: reach_loss(model, frames, ds, train_eps, tcfg, rng)]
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

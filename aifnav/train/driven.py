"""``aifnav train driven``: give a trained f a distance head that measures the way the robot
drove between two views (``FeatureConfig.distance = "head"``, beyond the paper).

f itself is kept as it is, frozen (the outcome model predicts *its* features, so the extrinsic
term reads the head over the same f̂ without retraining anything else). The head is an MLP on
(f(a), f(b), |f(a) − f(b)|), fit to the driven distance of pairs of one episode
(``data/driven.py``: shortest paths over the robot's own odometry, never ``pose_gt``). The
checkpoint is a whole feature encoder (f's weights + the head): ``world_model.feature`` names it
where a method names f.

Held out: the last episode of each dataset; the metrics are the Spearman rank correlation of the
head's distance against the driven distance (``val_spearman``) and, diagnostics only where the
dataset has ground truth, against the driven distance over ``pose_gt`` (``val_spearman_gt``).
Beside them f's own distance on the same pairs (``f_spearman``): what the head adds.
"""

from __future__ import annotations

import argparse
import itertools
import logging
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from aifnav.data.dataset import Dataset
from aifnav.data.driven import driven_distance, driven_positions
from aifnav.data.windows import split_episodes
from aifnav.models.checkpoint import load_feature, read_meta
from aifnav.models.worldmodel.config import DrivenTrainConfig, FeatureConfig
from aifnav.models.worldmodel.feature import FeatureEncoder, frame_features, spearman
from aifnav.models.worldmodel.registry import count_parameters
from aifnav.train.loop import TrainLoop, columns, saved_configs, with_overrides

log = logging.getLogger(__name__)

CSV_FIELDS = ["step", "loss", "val_spearman", "val_spearman_gt", "f_spearman", "val_mae_m",
              "seconds"]


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, help="dataset directories")
    parser.add_argument("--feature", required=True, help="the trained f to give a head (frozen)")
    parser.add_argument("--out", required=True, help="checkpoint directory")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--updates", type=int, default=None, help="override the default")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="FIELD=VALUE", help="override a trainer config field (JSON "
                                                    "value), e.g. --set link_m=0.2; repeatable")


class Episodes:
    """Every frame's f and every episode's driven distances, of one or more datasets."""

    def __init__(self, datasets: list[Dataset], feature: FeatureEncoder, tcfg: DrivenTrainConfig,
                 progress: bool = True) -> None:
        self.train: list[int] = []
        self.val: list[int] = []
        feats, odom, gt, spans = [], [], [], []
        base = 0
        for ds in datasets:
            frames = ds.frames(tuple(feature.cfg.image_hw))
            feats.append(frame_features(feature, frames))
            odom.append(np.asarray(ds.odom))
            gt.append(None if ds.pose_gt is None else np.asarray(ds.pose_gt))
            train, val = split_episodes(ds, tcfg.held_out)
            first = len(spans)
            spans += [(base + s, base + e) for s, e in ds.episodes]
            self.train += [first + k for k in train]
            self.val += [first + k for k in val]
            base += len(frames)
        self.f = torch.from_numpy(np.concatenate(feats))
        self.odom = np.concatenate(odom)
        self.pose_gt = None if any(g is None for g in gt) else np.concatenate(gt)
        self.spans = np.asarray(spans)
        self.geo = [driven_positions(self.odom[s:e], tcfg.link_m)
                    for s, e in tqdm(self.spans, desc="driven distances", disable=not progress)]

    def pairs(self, episodes: list[int], n: int, tcfg: DrivenTrainConfig, rng
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(n,) frame indices a, b of one episode each, with their driven position distance
        (the graph connects both ends: a disconnected pair is drawn again)."""
        lens = self.spans[episodes, 1] - self.spans[episodes, 0]
        out_a, out_b, out_g = [], [], []
        need = n
        while need > 0:
            ep = np.asarray(episodes)[rng.choice(len(episodes), need, p=lens / lens.sum())]
            s, e = self.spans[ep, 0], self.spans[ep, 1]
            a = (rng.random(need) * (e - s)).astype(np.int64)
            near = rng.random(need) < tcfg.near_share
            gap = rng.integers(1, tcfg.max_gap + 1, need) * rng.choice([-1, 1], need)
            b = np.where(near, np.clip(a + gap, 0, e - s - 1),
                         (rng.random(need) * (e - s)).astype(np.int64))
            g = np.array([self.geo[k][i, j] for k, i, j in zip(ep, a, b, strict=True)], np.float64)
            ok = np.isfinite(g)
            out_a.append(s[ok] + a[ok])
            out_b.append(s[ok] + b[ok])
            out_g.append(g[ok])
            need -= int(ok.sum())
        return np.concatenate(out_a)[:n], np.concatenate(out_b)[:n], np.concatenate(out_g)[:n]

    def target(self, a: np.ndarray, b: np.ndarray, geo: np.ndarray, k: float) -> np.ndarray:
        return driven_distance(geo, self.odom[a, 2], self.odom[b, 2], k)


def held_targets(eps: Episodes, a, b, geo, tcfg, k: float) -> tuple[np.ndarray, np.ndarray | None]:
    """The fixed held-out pairs' targets, once: driven distance over odometry, and (diagnostics
    only, where the data have it) over ``pose_gt``; None without ground truth."""
    target = eps.target(a, b, geo, k)
    if eps.pose_gt is None:
        return target, None
    truth = np.empty(len(a))
    for s, end in eps.spans:
        m = (a >= s) & (a < end)
        if m.any():
            g = driven_positions(eps.pose_gt[s:end], tcfg.link_m)
            truth[m] = g[a[m] - s, b[m] - s]
    return target, driven_distance(truth, eps.pose_gt[a, 2], eps.pose_gt[b, 2], k)


def evaluate(model: FeatureEncoder, plain: FeatureEncoder, eps: Episodes, a, b,
             target: np.ndarray, truth: np.ndarray | None) -> dict:
    """The head's distance (and f's own, ``plain``) on the held-out pairs against their targets."""
    with torch.no_grad():
        head = model.distance(eps.f[a], eps.f[b]).numpy()
        own = plain.distance(eps.f[a], eps.f[b]).numpy()
    res = {"spearman": spearman(head, target), "f_spearman": spearman(own, target),
           "mae_m": float(np.abs(head - target).mean())}
    if truth is not None:
        res["spearman_gt"] = spearman(head, truth)
    return res


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    resume = args.resume and (out / "config.json").is_file()
    if resume:
        info, cfg, tcfg = saved_configs(out, FeatureConfig, DrivenTrainConfig)
    else:
        tcfg = with_overrides(getattr(args, "overrides", []), FeatureConfig(),
                              DrivenTrainConfig())[1]
        base = read_meta(args.feature)
        cfg = FeatureConfig.model_validate({**base["model"], "distance": "head"})
    if args.updates is not None:
        tcfg = tcfg.model_copy(update={"updates": args.updates})
    plain = load_feature(args.feature)
    if plain.cfg.distance == "head":
        raise ValueError(f"--feature {args.feature} already has a head: give the plain f")
    torch.manual_seed(tcfg.seed)  # the head's initial weights: a run repeats exactly
    model = FeatureEncoder(cfg)
    model.load_state_dict(plain.state_dict(), strict=False)  # f's weights; the head is new
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith("head."))
    eps = Episodes([Dataset.open(d) for d in args.data], plain, tcfg)
    if not eps.val:
        raise ValueError("held_out must leave at least one episode to evaluate on, got "
                         f"held_out={tcfg.held_out}")
    k = cfg.heading_m_per_rad
    va, vb, vg = eps.pairs(eps.val, tcfg.eval_pairs, tcfg,
                           np.random.default_rng([tcfg.seed, 10**9]))
    v_target, v_truth = held_targets(eps, va, vb, vg, tcfg, k)

    opt = torch.optim.Adam(model.head.parameters(), lr=tcfg.lr)
    meta = {"kind": "feature", "preset": "cpu", "model": cfg.model_dump(mode="json"),
            "train": tcfg.model_dump(mode="json"), "data": [str(d) for d in args.data],
            "feature": str(args.feature), "parameters": count_parameters(model)}
    loop = TrainLoop(out, model, opt, meta, total=tcfg.updates, csv_fields=CSV_FIELDS,
                     panels=columns(["loss", "val_spearman", "val_mae_m"]),
                     title="f's driven-distance head", desc="train driven")
    if resume:
        loop.resume()

    def one_update(step: int):
        rng = np.random.default_rng([tcfg.seed, step])
        a, b, g = eps.pairs(eps.train, tcfg.batch_size, tcfg, rng)
        target = torch.from_numpy(eps.target(a, b, g, k).astype(np.float32))

        def update():
            pred = model.distance(eps.f[a], eps.f[b])
            loss = torch.nn.functional.huber_loss(pred, target, delta=tcfg.huber_m)
            return loss, {"loss": float(loss.detach())}

        return [update]

    res: dict = {}

    def end_round(last: bool) -> None:
        nonlocal res
        if loop.step % tcfg.ckpt_every == 0 or last:
            res = evaluate(model, plain, eps, va, vb, v_target, v_truth)
            row = loop.rows[-1]
            row["val_spearman"] = f"{res['spearman']:.4f}"
            row["f_spearman"] = f"{res['f_spearman']:.4f}"
            row["val_mae_m"] = f"{res['mae_m']:.4f}"
            if "spearman_gt" in res:
                row["val_spearman_gt"] = f"{res['spearman_gt']:.4f}"
            loop.save(eval=res)
            log.info("update %d: held-out %s", loop.step, res)

    loop.run((one_update(s) for s in itertools.count(loop.step)), end_round)
    log.info("done: %d updates, %.0f s; held-out %s", loop.step, loop.seconds, res)
    return 0

"""``aifnav train outcome``: train the outcome model (``models/worldmodel/outcome.py``).

Windows of T_F = ``horizon`` steps inside one recorded episode: the two frames o_{t−1}, o_t, the
recorded commands a_t … a_{t+T−1}, and as targets f(o_{t+1}) … f(o_{t+T}) (the feature encoder's
output on the recorded frames, computed once at start) and the bumper flags of steps t … t+T−1
(``Dataset.bumps``). Loss: MSE of the predicted features (mean over steps and dimensions) +
``bump_weight`` × binary cross-entropy of the bump. Several datasets may be given (e.g. roaming
without contact and the careless-operator data with contacts); the last ``held_out`` episodes of
each are held out.

``--counterfactual DIR …`` adds the policy's own candidates driven from sampled poses
(``aifnav collect outcomes``): each of their episodes is one decision's candidate, o_{t−1}, o_t and
the T steps it led to. A fraction ``counterfactual_fraction`` of every batch comes from them (they
are few windows beside the roaming data's, and they are the questions a decision asks), and the
last ``counterfactual_held_out`` candidate episodes of each are held out. ``--init DIR`` starts from
a trained outcome checkpoint (weights and optimizer state) with the step count at 0.

The checkpoint kept is the evaluation with the least held-out loss (``held_loss``, and with
counterfactual data ``cf_loss`` weighted as a batch weighs it), not the last: training stops after
``patience`` evaluations without a new least, and ``--resume`` continues from the kept update.
``keep_best=false`` keeps the last.

Held-out metrics at horizons 8 / 32 / 64: ``feat_ratio_k`` = MSE(f̂_k, f(o_{t+k})) divided by
the MSE of predicting no change, f(o_t) (< 1: it knows where the commands take the robot), and
``bump_auc``: the area under the ROC of p̂ against the recorded bumps (0.5 = chance). On held-out
counterfactual decisions, what a decision needs (``cf_*``): ``cf_bump_rank``, the within-decision
Spearman of the mean predicted bump against the candidates' true bumped steps; ``cf_ext_rank``,
the same for the extrinsic term (f's distance to the f of another held-out end frame, predicted
against true); and ``cf_pick_blocked``, the true bumped fraction of the candidate with the least
predicted bump (beside ``cf_random_blocked`` and ``cf_least_blocked``, its bounds).
"""

from __future__ import annotations

import argparse
import itertools
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from aifnav.data.dataset import Dataset
from aifnav.data.windows import split_episodes
from aifnav.models.checkpoint import load_feature, load_optimizer, load_state
from aifnav.models.worldmodel.config import OutcomeConfig, OutcomeTrainConfig
from aifnav.models.worldmodel.feature import frame_features, spearman
from aifnav.models.worldmodel.outcome import OutcomeModel
from aifnav.models.worldmodel.registry import count_parameters
from aifnav.paths import model_dir
from aifnav.train.loop import TrainLoop, columns, saved_configs, with_overrides

log = logging.getLogger(__name__)

HORIZONS = (8, 32, 64)
CF_METRICS = ["cf_feat_ratio_32", "cf_bump_auc", "cf_bump_rank", "cf_ext_rank",
              "cf_pick_blocked", "cf_random_blocked", "cf_least_blocked"]
CSV_FIELDS = ["step", "loss", "feature", "bump", "held_loss",
              *[f"feat_ratio_{k}" for k in HORIZONS], "bump_auc", "cf_loss", *CF_METRICS,
              "seconds"]


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, help="dataset directories")
    parser.add_argument("--feature", default=str(model_dir("feature")),
                        help="feature encoder f (default: %(default)s)")
    parser.add_argument("--out", required=True, help="checkpoint directory")
    parser.add_argument("--counterfactual", nargs="*", default=[],
                        help="datasets of driven candidates (aifnav collect outcomes)")
    parser.add_argument("--init", default=None,
                        help="start from this outcome checkpoint's weights and optimizer state")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--updates", type=int, default=None)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="FIELD=VALUE", help="override a model or trainer config field")


@dataclass
class Source:
    """One dataset: frames (memory-mapped), commands, bumps, f of every frame, episode spans."""

    frames: np.ndarray  # (N, h, w, 3) uint8
    actions: np.ndarray  # (N, 2)
    bumps: np.ndarray  # (N,)
    features: np.ndarray  # (N, D) f(o)
    train: np.ndarray  # (E, 2) spans
    held: np.ndarray  # (E', 2) spans
    candidates: int = 1  # consecutive episodes that are one decision's candidates


@torch.inference_mode()
def open_sources(paths, feature, hw, held_out: int) -> list[Source]:
    sources = []
    for p in paths:
        ds = Dataset.open(p)
        frames = ds.frames(hw)
        train, held = split_episodes(ds, held_out)
        f = frame_features(feature, frames, 1024, "f of the frames")
        sources.append(Source(frames, ds.actions, ds.bumps.astype(np.float32), f,
                              ds.episodes[train], ds.episodes[held],
                              int(ds.meta.get("candidates", 1))))
    return sources


def draw(sources: list[Source], n: int, horizon: int, rng, held: bool = False):
    """n windows: (source, t) with o_{t−1} … o_{t+horizon} inside one episode."""
    spans = [s.held if held else s.train for s in sources]
    room = [np.clip(sp[:, 1] - sp[:, 0] - horizon - 1, 0, None) for sp in spans]
    weights = np.array([r.sum() for r in room], np.float64)
    if weights.sum() <= 0:
        raise ValueError(f"no episode is longer than horizon + 2 = {horizon + 2} steps")
    picks = []
    for src in rng.choice(len(sources), n, p=weights / weights.sum()):
        r = room[src]
        ep = rng.choice(len(r), p=r / r.sum())
        picks.append((int(src), int(spans[src][ep, 0] + 1 + rng.integers(0, r[ep]))))
    return picks


def batch(sources: list[Source], picks, horizon: int):
    """→ frames (B, 2, 3, h, w), commands (B, T, 2), f targets (B, T, D), bumps (B, T), f(o_t)."""
    frames, acts, feats, bumps, now = [], [], [], [], []
    for src, t in picks:
        s = sources[src]
        frames.append(s.frames[t - 1:t + 1])
        acts.append(s.actions[t:t + horizon])
        feats.append(s.features[t + 1:t + 1 + horizon])
        bumps.append(s.bumps[t:t + horizon])
        now.append(s.features[t])
    x = torch.from_numpy(np.stack(frames)).permute(0, 1, 4, 2, 3).float().div_(255.0)
    return (x, torch.from_numpy(np.stack(acts)), torch.from_numpy(np.stack(feats)),
            torch.from_numpy(np.stack(bumps)), torch.from_numpy(np.stack(now)))


def mixed_batch(sources, cf_sources, n: int, horizon: int, fraction: float, rng):
    """``batch`` of n windows, round(fraction · n) of them from the counterfactual sources."""
    k = int(round(fraction * n)) if cf_sources else 0
    parts = [batch(s, draw(s, m, horizon, rng), horizon)
             for s, m in ((sources, n - k), (cf_sources, k)) if m > 0]
    return tuple(torch.cat(ts) for ts in zip(*parts, strict=True)) if len(parts) > 1 else parts[0]


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """ROC area by the rank-sum (Mann–Whitney) identity; NaN without both classes."""
    pos = label > 0.5
    n1, n0 = int(pos.sum()), int((~pos).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    from scipy.stats import rankdata  # here: importing scipy.stats costs ~2.7 s

    r = rankdata(score)
    return float((r[pos].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


@torch.inference_mode()
def objective(f_hat, f, logit, b, bump_weight: float) -> torch.Tensor:
    """The training loss: feature MSE + ``bump_weight`` × the bump's binary cross-entropy."""
    return (f_hat - f).pow(2).mean() + bump_weight * F.binary_cross_entropy_with_logits(logit, b)


@torch.inference_mode()
def evaluate(model, sources, picks, horizon: int, bump_weight: float = 1.0) -> dict:
    model.eval()
    x, a, f, b, now = batch(sources, picks, horizon)
    f_hat, logit = model(x, a)
    model.train()
    res = {"held_loss": float(objective(f_hat, f, logit, b, bump_weight))}
    for k in HORIZONS:
        if k <= horizon:
            err = (f_hat[:, k - 1] - f[:, k - 1]).pow(2).mean()
            static = (now - f[:, k - 1]).pow(2).mean()
            res[f"feat_ratio_{k}"] = float(err / static.clamp_min(1e-12))
    res["bump_auc"] = auc(logit.flatten().numpy(), b.flatten().numpy())
    return res


@torch.inference_mode()
def evaluate_counterfactual(model, feature, sources: list[Source], horizon: int,
                            bump_weight: float = 1.0) -> dict:
    """The ``cf_*`` metrics over every held-out candidate episode (module docstring)."""
    model.eval()
    picks = [(i, int(a) + 1) for i, s in enumerate(sources) for a in s.held[:, 0]]
    x, a, f, b, now = batch(sources, picks, horizon)
    f_hat, logit = model(x, a)
    model.train()
    k = min(32, horizon) - 1
    res = {"cf_feat_ratio_32": float((f_hat[:, k] - f[:, k]).pow(2).mean()
                                     / (now - f[:, k]).pow(2).mean().clamp_min(1e-12)),
           "cf_bump_auc": auc(logit.flatten().numpy(), b.flatten().numpy()),
           "cf_loss": float(objective(f_hat, f, logit, b, bump_weight))}
    p_bump, blocked = torch.sigmoid(logit).mean(1).numpy(), b.mean(1).numpy()
    # Goals: the true end frame of a candidate of another decision (fixed permutation).
    ends = f[:, -1]
    goal = ends[np.random.default_rng(0).permutation(len(ends))]
    bump_rank, ext_rank, pick, rand, least = [], [], [], [], []
    start = 0
    for s in sources:
        c = s.candidates
        for d in range(len(s.held) // c):
            i = slice(start + d * c, start + (d + 1) * c)
            bump_rank.append(spearman(p_bump[i], blocked[i]))
            g = goal[start + d * c]  # one goal per decision, as in navigation
            ext_rank.append(spearman(feature.distance(f_hat[i], g).mean(1).numpy(),
                                     feature.distance(f[i], g).mean(1).numpy()))
            pick.append(blocked[i][int(np.argmin(p_bump[i]))])
            rand.append(blocked[i].mean())
            least.append(blocked[i].min())
        start += len(s.held)
    res.update(cf_bump_rank=float(np.nanmean(bump_rank)), cf_ext_rank=float(np.nanmean(ext_rank)),
               cf_pick_blocked=float(np.mean(pick)), cf_random_blocked=float(np.mean(rand)),
               cf_least_blocked=float(np.mean(least)))
    return res


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    resume = args.resume and (out / "config.json").is_file()
    if resume:
        _, cfg, tcfg = saved_configs(out, OutcomeConfig, OutcomeTrainConfig)
    else:
        cfg, tcfg = with_overrides(getattr(args, "overrides", []), OutcomeConfig(),
                                   OutcomeTrainConfig())
    if args.updates is not None:
        tcfg = tcfg.model_copy(update={"updates": args.updates})
    feature = load_feature(args.feature)
    if feature.cfg.out_dim != cfg.feature_dim or tuple(feature.cfg.image_hw) != cfg.image_hw:
        raise ValueError(f"--feature {args.feature}: out_dim {feature.cfg.out_dim} and image_hw "
                         f"{tuple(feature.cfg.image_hw)} must match the outcome model's "
                         f"feature_dim {cfg.feature_dim} and image_hw {cfg.image_hw}")
    sources = open_sources(args.data, feature, cfg.image_hw, tcfg.held_out)
    cf = getattr(args, "counterfactual", None) or []
    cf_sources = open_sources(cf, feature, cfg.image_hw, tcfg.counterfactual_held_out)
    held = draw(sources, tcfg.eval_windows, tcfg.horizon,
                np.random.default_rng([tcfg.seed, 10**9]), held=True)

    torch.manual_seed(tcfg.seed)
    model = OutcomeModel(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
    meta = {"kind": "outcome", "model": cfg.model_dump(mode="json"),
            "train": tcfg.model_dump(mode="json"), "data": [str(d) for d in args.data],
            "counterfactual": [str(d) for d in cf],
            "feature_checkpoint": str(args.feature), "parameters": count_parameters(model)}
    loop = TrainLoop(out, model, opt, meta, total=tcfg.updates, csv_fields=CSV_FIELDS,
                     panels=columns(["loss", "held_loss", "feat_ratio_32", "bump_auc",
                                     *(["cf_bump_rank", "cf_pick_blocked"] if cf else [])]),
                     title="outcome model", desc="train outcome")
    resumed = loop.resume() if resume else None
    if not resume and getattr(args, "init", None):
        _, weights = load_state(args.init, "model")
        model.load_state_dict(weights)
        load_optimizer(args.init, opt)
        meta["init"] = str(args.init)
        log.info("initialised from %s", args.init)

    def one_update(step: int):
        rng = np.random.default_rng([tcfg.seed, step])

        def update():
            x, a, f, b, _ = mixed_batch(sources, cf_sources, tcfg.batch_size, tcfg.horizon,
                                        tcfg.counterfactual_fraction, rng)
            f_hat, logit = model(x, a)
            feat = (f_hat - f).pow(2).mean()
            bump = F.binary_cross_entropy_with_logits(logit, b)
            loss = feat + tcfg.bump_weight * bump  # = objective(), its parts kept for the CSV
            return loss, {"loss": float(loss.detach()), "feature": float(feat.detach()),
                          "bump": float(bump.detach())}

        return [update]

    res: dict = {}
    best = {"loss": float("inf"), "step": loop.step, "since": 0, "stop": False}
    if resumed and "held_loss" in resumed.get("eval", {}):  # the kept one is the one to beat
        best["loss"] = held_objective(resumed["eval"], tcfg, bool(cf_sources))

    def end_round(last: bool) -> None:
        nonlocal res
        if loop.step % tcfg.ckpt_every == 0 or last:
            now = evaluate(model, sources, held, tcfg.horizon, tcfg.bump_weight)
            if cf_sources:
                now.update(evaluate_counterfactual(model, feature, cf_sources, tcfg.horizon,
                                                   tcfg.bump_weight))
            loop.rows[-1].update({k: f"{v:.4f}" for k, v in now.items()})
            loss = held_objective(now, tcfg, bool(cf_sources))
            log.info("update %d: held-out %s", loop.step, now)
            if not tcfg.keep_best or loss < best["loss"]:
                best.update(loss=loss, step=loop.step, since=0)
                res = now
                loop.save(eval=res, best_step=loop.step)
                return
            best["since"] += 1
            loop.save_curves()  # the kept checkpoint stays the one with the least held-out loss
            if tcfg.patience and best["since"] >= tcfg.patience:
                best["stop"] = True
                log.info("stopping at update %d: no held-out gain in %d evaluations; kept "
                         "update %d (held-out loss %.4f)", loop.step, best["since"], best["step"],
                         best["loss"])

    updates = itertools.takewhile(lambda _: not best["stop"], itertools.count(loop.step))
    loop.run((one_update(s) for s in updates), end_round)
    log.info("done: %d updates, %.0f s; kept update %d, held-out %s", loop.step, loop.seconds,
             best["step"], res)
    return 0


def held_objective(res: dict, tcfg: OutcomeTrainConfig, with_cf: bool) -> float:
    """The held-out loss the kept checkpoint is chosen by: the training objective, its roaming
    and counterfactual windows weighted as a batch weighs them."""
    if not with_cf:
        return res["held_loss"]
    w = tcfg.counterfactual_fraction
    return (1.0 - w) * res["held_loss"] + w * res["cf_loss"]

"""``aifnav eval imagine``: Table I, Fig. 10 and Fig. 11 of the paper (Section V-B).

For each world-model checkpoint, on the held-out (last) episode: sequences of ``--observe`` (20)
observed steps followed by ``--imagine`` (200) open-loop steps driven by the recorded actions,
starting every ``--stride`` steps. Reconstruction = posterior decoding during the observed part;
imagination = decoding the open-loop rollout (s^h from the higher posterior for MTRSSM, as in
Fig. 4; s^l from the lower prior), compared with the real frames. SSIM and PSNR from
``skimage.metrics`` on 60×80 RGB in [0, 1]; mean ± std over sequences (the paper's ±). The paper
also reports LPIPS, which needs a pretrained network we do not ship; PSNR stands in.

Two reference rows need no model: the last observed frame held, and the mean training frame.

Writes to ``--out``: ``table1.md`` (+ ``table1.json``), ``ssim_vs_horizon.png``,
``strip.png`` (Fig. 10: real vs imagined frames every 20 steps), and ``pca_<model>.png``
(Fig. 11: PCA of the deterministic states and the image embedding over the training episodes, a
loop around the room highlighted; the loop is found from odometry as the closed sub-trajectory
enclosing the largest area).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import cv2
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from aifnav.data.dataset import Dataset
from aifnav.data.windows import split_episodes
from aifnav.models import checkpoint
from aifnav.models.worldmodel.registry import core_parameters, count_parameters
from aifnav.models.worldmodel.stride import stride_of
from aifnav.train.worldmodel import load_batch

log = logging.getLogger(__name__)


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True)
    parser.add_argument("--checkpoints", nargs="+", required=True, help="world-model dirs")
    parser.add_argument("--out", required=True)
    parser.add_argument("--observe", type=int, default=20)
    parser.add_argument("--imagine", type=int, default=200)
    parser.add_argument("--stride", type=int, default=100, help="steps between sequence starts")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-pca", action="store_true", help="skip Fig. 11")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--ablate-higher", action="store_true",
                        help="extra row per MTRSSM: z^h swapped between sequences while imagining")


# ------------------------------------------------------------------ rollouts


def rollout(model, frames, actions, starts, observe: int, imagine: int, seed: int,
            swap_higher: bool = False):
    """Real, reconstructed and imagined frames: (S, observe+imagine, H, W, 3) float arrays.

    ``swap_higher``: after every imagined step give each sequence the higher-level state z^h
    (and u^h) of the next sequence — an ablation that shows whether z^h carries information
    about *this* sequence that imagination uses.
    """

    length = observe + imagine
    images, acts = load_batch(frames, actions, [(s, s + length) for s in starts])
    g = torch.Generator().manual_seed(seed)
    if stride_of(model) > 1:
        return _rollout_strided(model, images, acts, observe, g, swap_higher)
    out = []
    with torch.no_grad():
        b = model.initial(len(starts))
        for t in range(length):
            if t < observe:
                b, _ = model.observe(b, acts[:, t], images[:, t], g)
            else:
                b = model.imagine(b, acts[:, t], g)
                if swap_higher:
                    b = b._replace(d_h=b.d_h.roll(1, 0), s_h=b.s_h.roll(1, 0),
                                   u_h=b.u_h.roll(1, 0))
            out.append(model.decode(b).clamp(0, 1))
    pred = torch.stack(out, 1).permute(0, 1, 3, 4, 2).numpy()
    real = images.permute(0, 1, 3, 4, 2).numpy()
    return real.astype(np.float64), pred.astype(np.float64)


def _rollout_strided(model, images, acts, observe: int, g, swap_higher: bool):
    """:func:`rollout` for a model with ``step_stride`` k > 1, scored on the same control-rate
    frames as every other model. Model step j sits at control step first + jk, aligned so that
    the last observed frame is folded in (first = (observe − 1) mod k), its action the mean of the
    k recorded actions before it; control step t is scored against the model step of the chunk
    that holds it, j = ⌈(t − first) / k⌉ (as ``stride.to_control_steps`` does for EFE)."""
    k = stride_of(model)
    length = images.shape[1]
    first = (observe - 1) % k
    times = list(range(first, length + k - 1, k))
    decoded = []
    with torch.no_grad():
        b = model.initial(images.shape[0])
        for j, t in enumerate(times):
            a = torch.zeros_like(acts[:, 0]) if j == 0 else acts[:, t - k + 1:t + 1].mean(1)
            if t < observe:
                b, _ = model.observe(b, a, images[:, t], g)
            else:
                b = model.imagine(b, a, g)
                if swap_higher:
                    b = b._replace(d_h=b.d_h.roll(1, 0), s_h=b.s_h.roll(1, 0),
                                   u_h=b.u_h.roll(1, 0))
            decoded.append(model.decode(b).clamp(0, 1))
    steps = np.arange(length)
    idx = np.clip(-(-(steps - first) // k), 0, None)  # ⌈(t − first) / k⌉, 0 before the first
    pred = torch.stack(decoded, 1)[:, idx].permute(0, 1, 3, 4, 2).numpy()
    real = images.permute(0, 1, 3, 4, 2).numpy()
    return real.astype(np.float64), pred.astype(np.float64)


def frame_metrics(real, pred):
    """SSIM and PSNR per (sequence, step): two (S, T) arrays."""

    s, t = real.shape[:2]
    ssim, psnr = np.zeros((s, t)), np.zeros((s, t))
    for i in range(s):
        for k in range(t):
            ssim[i, k] = structural_similarity(real[i, k], pred[i, k], channel_axis=-1,
                                               data_range=1.0)
            # identical frames (the hold baseline at its own frame) would give inf: cap at 100 dB
            same = np.array_equal(real[i, k], pred[i, k])
            psnr[i, k] = 100.0 if same else peak_signal_noise_ratio(real[i, k], pred[i, k],
                                                                      data_range=1.0)
    return ssim, psnr


def ms_per_image(model, batch: int = 200) -> dict:
    """Inference ms per 60×80 image of decode and encode at this thread count."""
    b = model.initial(batch)
    img = torch.rand(batch, 3, *model.cfg.image_hw)
    res = {}
    with torch.no_grad():
        fns = (("decode", lambda: model.decode(b)), ("encode", lambda: model.encode(img)))
        for name, fn in fns:
            fn()
            t0 = time.perf_counter()
            for _ in range(3):
                fn()
            res[name] = (time.perf_counter() - t0) / 3 / batch * 1e3
    return res


# ------------------------------------------------------------------ Fig. 11


def find_loop(odom, episodes, min_len: int = 100, max_len: int = 600, close: float = 0.4):
    """(start, end) of the closed odometry sub-trajectory enclosing the largest area."""

    best, best_area = None, -1.0
    for s0, e0 in episodes:
        x, y, yaw = (odom[s0:e0, k].astype(np.float64) for k in range(3))
        cross = np.concatenate([[0.0], np.cumsum(x[:-1] * y[1:] - x[1:] * y[:-1])])
        for s in range(0, len(x) - min_len, 5):
            ends = np.arange(s + min_len, min(len(x), s + max_len), 5)
            if len(ends) == 0:
                continue
            gap = np.hypot(x[ends] - x[s], y[ends] - y[s])
            area = 0.5 * np.abs(cross[ends] - cross[s] + x[ends] * y[s] - x[s] * y[ends])
            area[gap > close] = -1
            k = int(np.argmax(area))
            if area[k] > best_area:
                best_area, best = float(area[k]), (s0 + s, s0 + int(ends[k]))
    return best, best_area


def states_over(model, frames, actions, episodes, seed: int):
    """Posterior d^h, d^l and embeddings e(o) over whole episodes (batch 1 each, in order)."""

    g = torch.Generator().manual_seed(seed)
    stride = stride_of(model)
    dh, dl, emb = [], [], []
    with torch.no_grad():
        for s0, e0 in episodes:
            b = model.initial(1)
            for c in range(s0, e0, 500):
                e1 = min(e0, c + 500)
                img = torch.from_numpy(np.array(frames[c:e1])).permute(0, 3, 1, 2).float() / 255
                e = model.encode(img)
                for k in range(e1 - c):
                    t = c + k - s0
                    if t % stride == 0:  # a strided model folds every k-th frame, holds between
                        a = torch.zeros(1, 2) if t == 0 else torch.from_numpy(
                            actions[c + k - stride:c + k].mean(0, keepdims=True))
                        b, _ = model.observe(b, a, e[k:k + 1], g)
                    dh.append(b.d_h[0].numpy())
                    dl.append(b.d_l[0].numpy())
                emb.append(e.numpy())
    return np.stack(dh), np.stack(dl), np.concatenate(emb)


def pca3(x):
    xc = x - x.mean(0)
    _, sv, vt = np.linalg.svd(xc, full_matrices=False)
    explained = (sv[:3] ** 2).sum() / max((sv ** 2).sum(), 1e-12)
    return xc @ vt[:3].T, float(explained)


def plot_pca(path: Path, panels: list[tuple[str, object]], loop, title: str) -> dict:
    """3-D PCA panels. Per panel: roughness = mean step along the loop / spread of all points
    (lower: smoother), closure = |end − start| of the loop / spread (lower: closes)."""
    matplotlib.use("Agg")
    s, e = loop
    fig = plt.figure(figsize=(4.2 * len(panels), 4.2))
    stats = {}
    for k, (name, x) in enumerate(panels):
        y, expl = pca3(x)
        ax = fig.add_subplot(1, len(panels), k + 1, projection="3d")
        sub = np.random.default_rng(0).choice(len(y), min(len(y), 6000), replace=False)
        ax.scatter(*y[sub].T, s=1.5, c="0.55", alpha=0.35, linewidths=0)
        ax.scatter(*y[s:e].T, s=4, c=np.linspace(0, 1, e - s), cmap="cool")
        ax.plot(*y[s:e].T, lw=0.6, c="0.3")
        spread = np.sqrt(y.var(0).sum())
        rough = float(np.linalg.norm(np.diff(y[s:e], axis=0), axis=1).mean() / spread)
        # closure: how far the end of the loop lands from its start (the robot did return)
        closure = float(np.linalg.norm(y[e - 1] - y[s]) / spread)
        stats[name] = {"explained_3pc": expl, "loop_roughness": rough, "loop_closure": closure}
        ax.set_title(f"{name}\n3 PCs {expl:.0%}, roughness {rough:.3f}, closure {closure:.2f}",
                     fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return stats


# ------------------------------------------------------------------ figures and table


def save_strip(path: Path, real, preds: dict, observe: int, every: int = 20) -> None:
    """Fig. 10: first row real frames, one row per model, columns every ``every`` steps."""

    cols = list(range(observe - 1, real.shape[0], every))
    rows = [np.concatenate([real[t] for t in cols], 1)]
    rows += [np.concatenate([p[t] for t in cols], 1) for p in preds.values()]
    grid = (np.concatenate(rows, 0) * 255).astype(np.uint8)
    h, w = real.shape[1:3]
    grid = cv2.resize(grid, (grid.shape[1] * 2, grid.shape[0] * 2),
                      interpolation=cv2.INTER_NEAREST)
    label_w = 150
    canvas = np.full((grid.shape[0] + 24, grid.shape[1] + label_w, 3), 255, np.uint8)
    canvas[24:, label_w:] = grid
    for r, name in enumerate(["real", *preds]):
        cv2.putText(canvas, name, (4, 24 + r * 2 * h + h), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 0, 0), 1, cv2.LINE_AA)
    for c, t in enumerate(cols):
        cv2.putText(canvas, f"t={t + 1}", (label_w + c * 2 * w + 4, 17),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))


def run(args: argparse.Namespace) -> int:
    matplotlib.use("Agg")
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = Dataset.open(args.data)
    models = {}
    for ck in args.checkpoints:
        info = checkpoint.read_meta(ck)
        name = info["kind"] if info["kind"] not in models else f"{info['kind']}:{Path(ck).name}"
        models[name] = (checkpoint.load_world_model(ck), info)
    hw = next(iter(models.values()))[0].cfg.image_hw
    frames = ds.frames(hw)
    train_eps, val_eps = split_episodes(ds, held_out=1)
    s0, e0 = (int(v) for v in ds.episodes[val_eps[-1]])
    length = args.observe + args.imagine
    starts = list(range(s0, e0 - length + 1, args.stride))
    if not starts:
        raise ValueError(f"held-out episode has {e0 - s0} steps, fewer than --observe + --imagine"
                         f" = {length}")
    log.info("%d held-out sequences of %d+%d steps", len(starts), args.observe, args.imagine)

    rows, curves, strips, real0 = [], {}, {}, None
    for name, (model, info) in models.items():
        t0 = time.perf_counter()
        real, pred = rollout(model, frames, ds.actions, starts, args.observe, args.imagine,
                             args.seed)
        ssim, psnr = frame_metrics(real, pred)
        o = args.observe
        row = {
            "model": name, "parameters": count_parameters(model),
            "core_parameters": core_parameters(model), "preset": info.get("preset"),
            "updates": info.get("step"), "train_minutes": info.get("train_seconds", 0) / 60,
            "recon_ssim": ssim[:, :o].mean(1), "recon_psnr": psnr[:, :o].mean(1),
            "imag_ssim": ssim[:, o:].mean(1), "imag_psnr": psnr[:, o:].mean(1),
            **{f"{k}_ms": v for k, v in ms_per_image(model).items()},
        }
        rows.append(row)
        curves[name] = ssim.mean(0)
        strips[name] = pred[0]
        if args.ablate_higher and model.initial(1).d_h.shape[1]:
            _, pred_x = rollout(model, frames, ds.actions, starts, args.observe, args.imagine,
                                args.seed, swap_higher=True)
            ssim_x, psnr_x = frame_metrics(real, pred_x)
            rows.append({**row, "model": f"{name} (z^h swapped between sequences)",
                         "imag_ssim": ssim_x[:, o:].mean(1), "imag_psnr": psnr_x[:, o:].mean(1)})
        real0 = real[0]
        log.info("%s: imag SSIM %.3f (%.0f s)", name, row["imag_ssim"].mean(),
                 time.perf_counter() - t0)

    # reference rows that need no model, to say what an SSIM value means on this data:
    # the last observed frame held for 200 steps, and the mean training frame
    o = args.observe
    hold = np.repeat(real[:, o - 1:o], real.shape[1], axis=1)
    tr = np.concatenate([np.arange(*ds.episodes[e]) for e in train_eps])[::50]
    mean_img = np.asarray(frames[np.sort(tr)], np.float64).mean(0) / 255.0
    for name, pred in (("(hold last observed frame)", hold),
                       ("(mean training frame)", np.broadcast_to(mean_img, real.shape))):
        ssim, psnr = frame_metrics(real, pred)
        rows.append({"model": name, "parameters": 0, "core_parameters": 0,
                     "recon_ssim": ssim[:, :o].mean(1), "recon_psnr": psnr[:, :o].mean(1),
                     "imag_ssim": ssim[:, o:].mean(1), "imag_psnr": psnr[:, o:].mean(1),
                     "decode_ms": 0.0, "encode_ms": 0.0})
        curves[name] = ssim.mean(0)

    ms = lambda a: f"{a.mean():.3f} ± {a.std():.3f}"  # noqa: E731
    lines = [
        f"World-model size and {args.imagine}-step prediction quality "
        f"({len(starts)} held-out sequences, {args.observe} observed + {args.imagine} imagined "
        f"steps; mean ± std over sequences)", "",
        "| Model | Parameters (all / latent core) | Recon. PSNR ↑ | Recon. SSIM ↑ "
        "| Imag. PSNR ↑ | Imag. SSIM ↑ | decode + encode ms/img |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if not r["parameters"]:
            lines.append(f"| {r['model']} | — | {ms(r['recon_psnr'])} | {ms(r['recon_ssim'])} "
                         f"| {ms(r['imag_psnr'])} | {ms(r['imag_ssim'])} | — |")
            continue
        lines.append(
            f"| {r['model']} | {r['parameters']:,} / {r['core_parameters']:,} "
            f"| {ms(r['recon_psnr'])} | {ms(r['recon_ssim'])} | {ms(r['imag_psnr'])} "
            f"| {ms(r['imag_ssim'])} | {r['decode_ms']:.2f} + {r['encode_ms']:.2f} |")
    table = "\n".join(lines)
    print(table)
    (out / "table1.md").write_text(table + "\n")
    js = [{k: (float(v.mean()) if isinstance(v, np.ndarray) else v) for k, v in r.items()}
          | {f"{k}_std": float(v.std()) for k, v in r.items() if isinstance(v, np.ndarray)}
          for r in rows]
    (out / "table1.json").write_text(json.dumps({"rows": js, "observe": args.observe,
                                                 "imagine": args.imagine, "starts": starts},
                                                indent=1))

    fig, ax = plt.subplots(figsize=(6, 3))
    for name, c in curves.items():
        ax.plot(np.arange(1, len(c) + 1), c, label=name, lw=1,
                ls=":" if name.startswith("(") else "-")
    ax.axvline(args.observe, c="k", lw=0.5, ls="--")
    ax.set_xlabel("step (observed | imagined)")
    ax.set_ylabel("SSIM")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "ssim_vs_horizon.png", dpi=110)
    plt.close(fig)
    save_strip(out / "strip.png", real0, strips, args.observe)

    if not args.no_pca:
        eps = [tuple(int(v) for v in ds.episodes[e]) for e in train_eps]
        loop, area = find_loop(ds.odom, eps)
        if loop is None:
            log.warning("no closed loop found in the odometry; skipping Fig. 11")
        else:
            log.info("loop for Fig. 11: steps [%d, %d), area %.2f m²", *loop, area)
            offsets = np.cumsum([0] + [e - s for s, e in eps])
            ep_idx = next(i for i, (s, e) in enumerate(eps) if s <= loop[0] < e)
            local = (loop[0] - eps[ep_idx][0] + offsets[ep_idx],
                     loop[1] - eps[ep_idx][0] + offsets[ep_idx])
            pca_stats = {}
            for name, (model, _) in models.items():
                dh, dl, emb = states_over(model, frames, ds.actions, eps, args.seed)
                panels = ([("d^h", dh)] if dh.shape[1] else []) + [
                    ("d^l" if dh.shape[1] else "d (GRU)", dl), ("image features e(o)", emb)]
                safe = name.replace(":", "_")
                pca_stats[name] = plot_pca(out / f"pca_{safe}.png", panels, local,
                                           f"{name}: loop steps {loop[0]}–{loop[1]}")
            (out / "pca.json").write_text(json.dumps({"loop": list(loop), "area_m2": area,
                                                      "panels": pca_stats}, indent=1))
            log.info("PCA loop roughness: %s", pca_stats)
    return 0

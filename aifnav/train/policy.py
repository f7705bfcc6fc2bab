"""``aifnav train policy``: train the diffusion policy or the GSP (Sections IV-D, IV-F).

Data (Section IV-D): 128-step windows every 32 steps of every training episode; each epoch draws one
64-step sub-window from each window (``POLICY_WINDOWS``), so every frame appears as a condition.
A drawn sub-window [t, t + 64) is the future a_t … a_{t+63}; the sample adds the two past actions
a_{t-2}, a_{t-1} and the images o_{t-1}, o_t (a_t is the command executed from frame t to t+1, so
a_{t-1} took o_{t-1} to o_t). Before an episode's first frame the robot stood still: past actions
there are zero and o_{t-1} repeats o_t. The last episode is held out for validation (and eval).

Outputs in ``--out``: the checkpoint (``aifnav.models.checkpoint``), ``loss.csv`` (step, epoch,
split, loss) and ``loss.png``. ``--resume`` continues from the checkpoint there with its optimizer
and EMA; ``--state-dir`` keeps the resume state (raw weights, optimizer) out of a deployable
``--out``. The loop itself (AdamW, schedule, clipping, EMA, time budget, curves, resume) is
``aifnav.train.loop``.

``--init-encoder CKPT`` starts the observation encoder from another policy checkpoint (a trained
GSP) and then trains everything end to end. A CPU-budget measure, not the paper's: the ε-prediction
loss gives the encoder a weak signal (at high noise it hardly depends on the condition), and in
~1,400 one-core steps from scratch the diffusion policy learned to ignore the camera (best-of-8 ADE
0.354 m with the true images, 0.358 m with another frame's); from the GSP encoder, 2,300 steps
gave 0.358 vs 0.412 m.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import numpy as np
import torch

from aifnav.data.dataset import Dataset
from aifnav.data.windows import POLICY_WINDOWS, WindowView, split_episodes
from aifnav.models import checkpoint
from aifnav.models.policy.config import model_config, train_config
from aifnav.models.policy.registry import POLICIES, TRAINABLE
from aifnav.presets import PRESET_NAMES
from aifnav.train.loop import EMA, TrainLoop, saved_configs, series

log = logging.getLogger(__name__)


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kind", choices=TRAINABLE, required=True)
    parser.add_argument("--data", required=True, help="dataset directory (aifnav format)")
    parser.add_argument("--preset", choices=PRESET_NAMES, default="cpu")
    parser.add_argument("--out", required=True, help="checkpoint directory")
    parser.add_argument("--resume", action="store_true", help="continue from --out")
    parser.add_argument("--init-encoder", default=None, metavar="CKPT",
                        help="start the observation encoder from this policy checkpoint's "
                             "(e.g. a trained GSP); it is still trained end to end")
    parser.add_argument("--state-dir", default=None,
                        help="where raw weights + optimizer (resume state) go; default --out")
    parser.add_argument("--epochs", type=int, default=None, help="override the preset's epochs")
    parser.add_argument("--max-minutes", type=float, default=None,
                        help="stop (and save) after this wall-clock time; 0 = no limit")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--device", default="cpu")


# --------------------------------------------------------------------------- samples


def sample_indices(ep_start: int, t: int, past: int, future: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices of o_{t-1}, o_t and action indices a_{t-past} … a_{t+future-1}.

    Indices before ``ep_start`` are -1 for actions (→ zero action) and clamped for frames.
    """
    frames = np.maximum(np.array([t - 1, t]), ep_start)
    acts = np.arange(t - past, t + future)
    return frames, np.where(acts < ep_start, -1, acts)


class PolicySamples:
    """Draws (images (B, 2, H, W, 3) uint8, actions (B, 2 + T_F, 2)) from policy windows."""

    def __init__(self, dataset, episodes: list[int], cfg) -> None:
        if cfg.future_steps > POLICY_WINDOWS.sample:
            raise ValueError(f"future_steps must be <= {POLICY_WINDOWS.sample}, "
                             f"got {cfg.future_steps}")
        self.view = WindowView(dataset, POLICY_WINDOWS, episodes)
        if len(self.view) == 0:
            raise ValueError(f"episodes {episodes} hold no {POLICY_WINDOWS.window}-step window")
        self.frames = dataset.frames(cfg.image_hw)
        self.actions = dataset.actions
        ep_of = np.zeros(len(dataset), np.int64)
        for s, e in dataset.episodes:
            ep_of[s:e] = s
        self.ep_start = ep_of
        self.cfg = cfg

    def __len__(self) -> int:
        return len(self.view)

    def batch(self, windows: np.ndarray, rng: np.random.Generator):
        imgs, acts = [], []
        for i in windows:
            t, _ = self.view.sample(int(i), rng)
            f, a = sample_indices(int(self.ep_start[t]), t, self.cfg.past_steps,
                                  self.cfg.future_steps)
            imgs.append(self.frames[f])
            acts.append(np.where((a >= 0)[:, None], self.actions[np.maximum(a, 0)], 0.0))
        return np.stack(imgs), np.stack(acts).astype(np.float32)

    def training_actions(self) -> np.ndarray:
        """Every action of the training windows, for the normaliser's min/max."""
        idx = np.unique(np.concatenate([np.arange(*self.view.window(i))
                                        for i in range(len(self.view))]))
        return self.actions[idx]


# --------------------------------------------------------------------------- training


def lr_at(step: int, cfg, total: int, time_frac: float = 0.0) -> float:
    """Linear warm-up then cosine decay (Diffusion Policy's schedule).

    Progress is the larger of steps done / ``total`` and ``time_frac`` (wall-clock used of
    ``max_minutes``), so a run cut short by its time limit still ends annealed.
    """
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    frac = max((step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps), time_frac)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, frac)))


def evaluate(model, samples: PolicySamples, batch_size: int, seed: int = 1234) -> float:
    """Mean loss over one fixed draw of every held-out window (fixed noise: comparable)."""
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    device = model.normalizer.a_min.device
    idx = np.arange(len(samples))
    total, count = 0.0, 0
    with torch.no_grad():
        for b in range(0, len(idx), batch_size):
            imgs, acts = samples.batch(idx[b:b + batch_size], rng)
            loss = model.loss(torch.from_numpy(imgs).to(device), torch.from_numpy(acts).to(device),
                              generator=gen)
            total += float(loss) * len(imgs)
            count += len(imgs)
    return total / max(count, 1)


def train(kind: str, data: str | Path, out: str | Path, preset: str = "cpu", resume: bool = False,
          epochs: int | None = None, max_minutes: float | None = None, device: str = "cpu",
          progress: bool = True, state_dir: str | Path | None = None,
          init_encoder: str | Path | None = None) -> dict:
    """Train and checkpoint; returns {"step", "epoch", "train_loss", "val_loss"}."""
    out = Path(out)
    if resume:
        kind_saved = checkpoint.read_meta(out)["kind"]
        if kind_saved != kind:
            raise ValueError(f"--resume: {out} holds a {kind_saved!r} checkpoint, not {kind!r}")
        meta, cfg, tcfg = saved_configs(out, type(model_config(kind)), type(train_config(kind)))
        if state_dir is None:
            state_dir = checkpoint.state_path(out, meta)
    else:
        cfg, tcfg = model_config(kind, preset), train_config(kind, preset)
    overrides = {}
    if epochs is not None:
        overrides["epochs"] = epochs
    if max_minutes is not None:
        overrides["max_minutes"] = max_minutes
    tcfg = tcfg.model_copy(update=overrides)

    dataset = Dataset.open(data)
    train_eps, val_eps = split_episodes(dataset, tcfg.held_out)
    train_s, val_s = PolicySamples(dataset, train_eps, cfg), PolicySamples(dataset, val_eps, cfg)
    log.info("%s: %d training windows (episodes %s), %d held-out (episodes %s)", kind,
             len(train_s), train_eps, len(val_s), val_eps)

    torch.manual_seed(tcfg.seed)
    model = POLICIES[kind](cfg, noise_draws=tcfg.noise_draws).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    if not resume:
        model.normalizer.fit(train_s.training_actions())
        if init_encoder:
            _, src = checkpoint.load_state(init_encoder, "ema")
            enc = {k[len("encoder."):]: v for k, v in src.items() if k.startswith("encoder.")}
            model.encoder.load_state_dict(enc)
            log.info("observation encoder initialised from %s", init_encoder)
    ema = EMA(model, tcfg.ema_power, tcfg.ema_max_decay)
    steps_per_epoch = math.ceil(len(train_s) / tcfg.batch_size)
    total = steps_per_epoch * tcfg.epochs
    loop = TrainLoop(
        out, model, opt, {"kind": kind, "model": cfg.model_dump(mode="json"),
                          "train": tcfg.model_dump(mode="json")},
        total=total, grad_clip=tcfg.grad_clip, ema=ema, max_minutes=tcfg.max_minutes,
        schedule=lambda step, time_frac: lr_at(step, tcfg, total, time_frac),
        state_dir=state_dir, csv_fields=["step", "epoch", "split", "loss"],
        panels=lambda rows: {"loss": {s: series(rows, "loss", split=s) for s in ("train", "val")}},
        title=f"{kind} ({preset})", progress=progress, desc=f"train {kind}", unit="step")
    epoch0 = 0
    if resume:
        epoch0 = int(loop.resume()["epoch"])
    log.info("%s (%s preset): %d parameters, normaliser %s", kind, preset,
             sum(p.numel() for p in model.parameters()), model.normalizer.stats())

    rng = np.random.default_rng(tcfg.seed + epoch0)
    epoch, losses = epoch0, []
    train_loss, val_loss = float("nan"), float("nan")

    def one_epoch(ep: int):
        """The updates of epoch ``ep``: every training window once, in a fresh order."""
        nonlocal epoch
        epoch = ep
        model.train()
        losses.clear()
        order = rng.permutation(len(train_s))
        for b in range(steps_per_epoch):
            imgs, acts = train_s.batch(order[b * tcfg.batch_size:(b + 1) * tcfg.batch_size], rng)

            def update(imgs=imgs, acts=acts):  # bound now: called before the next batch
                loss = model.loss(torch.from_numpy(imgs).to(device),
                                  torch.from_numpy(acts).to(device))
                losses.append(float(loss.detach()))
                return loss, {"loss": losses[-1], "epoch": ep + 1, "split": "train"}

            yield update

    def end_round(last: bool) -> None:
        nonlocal train_loss, val_loss
        ep = epoch + 1
        train_loss = float(np.mean(losses))
        if ep % tcfg.val_every == 0 or last:
            val_loss = evaluate(ema.model, val_s, tcfg.batch_size)
            loop.rows.append({"step": loop.step, "epoch": ep, "split": "val",
                              "loss": f"{val_loss:.6f}"})
        log.info("%s epoch %d/%d step %d: train %.4f val(EMA) %.4f  lr %.2e  %.0f s", kind,
                 ep, tcfg.epochs, loop.step, train_loss, val_loss, opt.param_groups[0]["lr"],
                 loop.seconds)
        if ep % tcfg.ckpt_every == 0 or last:
            loop.save(epoch=ep, preset=preset, val_loss=val_loss, train_loss=train_loss,
                      data=str(data), normalizer=model.normalizer.stats(),
                      init_encoder=str(init_encoder) if init_encoder else None)
        if loop.out_of_time():
            log.info("stopping after %.1f min (max_minutes)", loop.seconds / 60)

    loop.run((one_epoch(ep) for ep in range(epoch0, tcfg.epochs)), end_round)
    return {"step": loop.step, "epoch": epoch + 1, "train_loss": train_loss,
            "val_loss": val_loss}


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    result = train(args.kind, args.data, args.out, args.preset, args.resume, args.epochs,
                   args.max_minutes, args.device, state_dir=args.state_dir,
                   init_encoder=args.init_encoder)
    log.info("done: %s", result)
    return 0

"""The one training loop every trainer runs (world models, f, policies).

A trainer supplies what is its own — the model, the optimizer, its data as *rounds* of loss
closures, and what to do at the end of a round — and :class:`TrainLoop` does the rest the same
way for all of them:

- one update: learning-rate schedule → loss → backward → gradient clipping → optimizer step →
  EMA update (each step optional: ``schedule``, ``grad_clip``, ``ema``);
- the budget: ``total`` updates, and optionally ``max_minutes`` of wall-clock, checked at the end
  of every round; time already spent by earlier runs of the same checkpoint counts;
- ``loss.csv`` (one row an update, validation rows or columns added at checkpoints) and
  ``loss.png``, rewritten atomically with every checkpoint;
- checkpoints through :mod:`aifnav.models.checkpoint` (weights, EMA, optimizer, provenance);
- ``resume``: weights, EMA, optimizer, step, seconds and the CSV rows up to the checkpoint, so a
  resumed run continues the same run (each trainer seeds its sampling by step or round);
- a tqdm progress bar with the latest metrics, log lines printed above it.

A *round* is an iterable of loss closures ``() -> (loss, metrics)``: one update (f), the TBPTT
chunks of one sub-window (world models), an epoch (policies). After each round the loop calls
``end_round(last)``, where the trainer validates and calls :meth:`TrainLoop.save` when it is due;
``last`` says the budget is spent, and the loop stops after it.
"""

from __future__ import annotations

import copy
import csv
import json
import logging
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch import nn
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from aifnav.models import checkpoint

log = logging.getLogger(__name__)

LossFn = Callable[[], tuple[torch.Tensor, dict]]  # → (scalar loss, metrics for CSV and bar)
Series = list[tuple[int, float]]  # (update, value)


class EMA:
    """Exponential moving average of weights with Diffusion Policy's warm-up:
    decay = min(max_decay, 1 − (1 + step)^−power)."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0

    def decay(self) -> float:
        return max(0.0, min(self.max_decay, 1.0 - (1.0 + self.step) ** -self.power))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for e, p in zip(self.model.parameters(), model.parameters(), strict=True):
            e.mul_(d).add_(p.detach(), alpha=1 - d)
        # Buffers (the normaliser's min/max) are data, not weights: copied, never averaged.
        for e, p in zip(self.model.buffers(), model.buffers(), strict=True):
            e.copy_(p)
        self.step += 1


# ------------------------------------------------------------------ loss.csv and loss.png


def read_csv(path: Path, upto_step: int) -> list[dict]:
    """Rows of ``path`` with step ≤ ``upto_step`` ([] when there is no file)."""
    if not path.is_file():
        return []
    with open(path) as fh:
        return [r for r in csv.DictReader(fh) if int(r["step"]) <= upto_step]


def write_csv(path: Path, rows: list[dict], fields: Sequence[str]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(fields))
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in fields})
    tmp.replace(path)


def series(rows: list[dict], key: str, **where) -> Series:
    """(step, value) of every row with a value for ``key`` (and the ``where`` column values)."""
    return [(int(r["step"]), float(r[key])) for r in rows
            if r.get(key) not in ("", None) and all(r.get(k) == v for k, v in where.items())]


def plot_curves(path: Path, panels: dict[str, dict[str, Series]], title: str) -> None:
    """One panel per entry, one line per series in it, against the update count. Noisy per-update
    series (over 20 points, not validation) are shown smoothed; a panel whose values are all
    positive gets a log axis (an NLL or a correlation can be negative)."""
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 2.8), squeeze=False)
    for ax, (name, lines) in zip(axes[0], panels.items(), strict=True):
        positive = True
        for label, pts in lines.items():
            if not pts:
                continue
            x, y = (np.asarray(v, np.float64) for v in zip(*pts, strict=True))
            val = label.startswith("val")
            if not val and len(y) > 20:
                w = max(1, len(y) // 50)
                y, x = np.convolve(y, np.ones(w) / w, mode="valid"), x[w - 1:]
            ax.plot(x, y, "o-" if val else "-", lw=0.8, ms=3, label=label)
            positive = positive and bool((y > 0).all())
        if positive and any(lines.values()):
            ax.set_yscale("log")
        if len(lines) > 1:
            ax.legend(fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("update", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def columns(keys: Sequence[str]) -> Callable[[list[dict]], dict[str, dict[str, Series]]]:
    """Panels for a CSV with one column per metric: one panel per key."""
    return lambda rows: {k: {k: series(rows, k)} for k in keys}


# ------------------------------------------------------------------ the loop


def saved_configs(out: str | Path, model_cls: type, train_cls: type) -> tuple[dict, object, object]:
    """(meta, model config, train config) of the checkpoint in ``out``: what ``--resume``
    continues with, whatever the flags or the preset say now."""
    meta = checkpoint.read_meta(out)
    return meta, model_cls.model_validate(meta["model"]), train_cls.model_validate(meta["train"])


class TrainLoop:
    """Updates, budget, curves, checkpoints, resume and progress of one training run."""

    def __init__(self, out: str | Path, model: nn.Module, optimizer: torch.optim.Optimizer,
                 meta: dict, *, total: int, csv_fields: Sequence[str],
                 panels: Callable[[list[dict]], dict[str, dict[str, Series]]], title: str,
                 grad_clip: float | None = None,
                 schedule: Callable[[int, float], float] | None = None, ema: EMA | None = None,
                 max_minutes: float = 0.0, state_dir: str | Path | None = None,
                 progress: bool = True, desc: str = "train", unit: str = "upd",
                 postfix: Sequence[str] = ("loss",)) -> None:
        """``meta``: what the checkpoint records besides the weights (kind, model and train
        configs, provenance); ``schedule(step, time_frac) -> lr``; ``panels(rows)``: what
        loss.png shows; ``postfix``: the metrics the progress bar shows."""
        self.out = Path(out)
        self.model, self.optimizer, self.meta = model, optimizer, meta
        self.total, self.grad_clip, self.schedule, self.ema = total, grad_clip, schedule, ema
        self.limit_s = 60.0 * max_minutes
        self.state_dir = state_dir
        self.csv_path, self.csv_fields = self.out / "loss.csv", list(csv_fields)
        self.panels, self.title = panels, title
        self.progress, self.desc, self.unit, self.postfix = progress, desc, unit, postfix
        self.rows: list[dict] = []
        self.step = 0
        self._seconds, self._t0 = 0.0, None  # seconds of earlier runs; start of this one

    @property
    def seconds(self) -> float:
        """Wall-clock seconds of training so far, earlier runs of this checkpoint included."""
        return self._seconds + (time.monotonic() - self._t0 if self._t0 is not None else 0.0)

    def time_frac(self) -> float:
        """Fraction of ``max_minutes`` used (0 without a time limit)."""
        return self.seconds / self.limit_s if self.limit_s else 0.0

    def out_of_time(self) -> bool:
        return self.limit_s > 0 and self.seconds > self.limit_s

    def resume(self) -> dict:
        """Continue the checkpoint in ``out``: weights, EMA, optimizer, step, time, CSV rows."""
        _, weights = checkpoint.load_state(self.out, "model")
        self.model.load_state_dict(weights)
        meta = checkpoint.read_meta(self.out)
        if self.ema is not None:
            _, ema_weights = checkpoint.load_state(self.out, "ema")
            self.ema.model.load_state_dict(ema_weights)
            self.ema.step = int(meta.get("ema_step") or meta["step"])
        checkpoint.load_optimizer(self.out, self.optimizer)
        self.step = int(meta["step"])
        self._seconds = float(meta.get("train_seconds", 0.0))
        self.rows = read_csv(self.csv_path, self.step)
        log.info("resumed %s at update %d", self.out, self.step)
        return meta

    def update(self, loss_fn: LossFn) -> dict:
        """One optimizer update; returns the closure's metrics."""
        if self.schedule is not None:
            lr = self.schedule(self.step, self.time_frac())
            for g in self.optimizer.param_groups:
                g["lr"] = lr
        loss, metrics = loss_fn()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update(self.model)
        self.step += 1
        return metrics

    def save(self, **provenance) -> None:
        """Checkpoint now (``provenance`` joins ``meta``), with loss.csv and loss.png."""
        self.out.mkdir(parents=True, exist_ok=True)
        meta = {**self.meta, **provenance, "train_seconds": self.seconds}
        checkpoint.save(self.out, self.model, meta, self.step, optimizer=self.optimizer,
                        ema_model=self.ema.model if self.ema is not None else None,
                        ema_step=self.ema.step if self.ema is not None else None,
                        state_dir=self.state_dir)
        self.save_curves()

    def save_curves(self) -> None:
        """loss.csv and loss.png only: the checkpoint stays as it was."""
        self.out.mkdir(parents=True, exist_ok=True)
        write_csv(self.csv_path, self.rows, self.csv_fields)
        plot_curves(self.out / "loss.png", self.panels(self.rows), self.title)

    def run(self, rounds: Iterable[Iterable[LossFn]], end_round: Callable[[bool], None]) -> None:
        """Train until ``total`` updates (or ``max_minutes``) or until ``rounds`` runs out."""
        if self.step >= self.total:
            log.info("nothing to do: %s is at update %d of %d", self.out, self.step, self.total)
            return
        bar = tqdm(total=self.total, initial=self.step, desc=self.desc, unit=self.unit,
                   disable=not self.progress,
                   mininterval=1.0 if sys.stderr.isatty() else 60.0)
        self._t0 = time.monotonic()
        try:
            with logging_redirect_tqdm():  # log lines above the progress bar, not glued to it
                for updates in rounds:
                    for loss_fn in updates:
                        if self.step >= self.total:
                            break
                        metrics = self.update(loss_fn)
                        self.rows.append({"step": self.step, **{
                            k: f"{v:.5g}" if isinstance(v, float) else v
                            for k, v in metrics.items()}, "seconds": f"{self.seconds:.1f}"})
                        bar.update(1)
                        bar.set_postfix({k: f"{metrics[k]:.4g}" for k in self.postfix
                                         if k in metrics}, refresh=False)
                    last = self.step >= self.total or self.out_of_time()
                    end_round(last)
                    if last:
                        break
        finally:
            self._seconds, self._t0 = self.seconds, None
            bar.close()


def parse_overrides(items: list[str], model_fields, train_fields) -> tuple[dict, dict]:
    """``["a=1", "b=true"]`` → (model overrides, trainer overrides); values are JSON (or text)."""
    model, train = {}, {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--set must be FIELD=VALUE, got {item!r}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        if key in model_fields:
            model[key] = value
        elif key in train_fields:
            train[key] = value
        else:
            raise ValueError(f"--set field must be a world-model or trainer config field, "
                             f"got {key!r}")
    return model, train


def with_overrides(items: list[str], cfg, tcfg):
    """(model config, trainer config) with ``--set FIELD=VALUE`` items applied to whichever of
    the two has the field, each re-validated."""
    model_set, train_set = parse_overrides(items, type(cfg).model_fields, type(tcfg).model_fields)
    if model_set:
        cfg = type(cfg).model_validate({**cfg.model_dump(), **model_set})
    if train_set:
        tcfg = type(tcfg).model_validate({**tcfg.model_dump(), **train_set})
    return cfg, tcfg

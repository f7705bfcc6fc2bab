"""``aifnav data stride``: a dataset at a coarser time step, for a world model with ``step_stride``.

At the data rate (DT = 0.2 s) a 0.3 m/s command moves the camera 6 cm between two frames: at
60×80 the next frame barely differs from this one, so a one-step loss teaches the transition little
about what a command does, and a 64-step candidate needs 64 recurrent steps of imagination
(measured: 8 imagined steps of "forward" and "stop" differ 2–10× less than the real frames do).
A world model that steps every k control steps sees k× the motion per step and imagines a
candidate in T_F / k steps. The paper steps at the data rate; this is the option ``step_stride``.

Each episode of the source becomes k strided episodes, one per phase p = 0 … k−1 (frames
p, p+k, p+2k, …), so no frame is thrown away. Step j of a strided episode holds:

- the frame (every stored size), odometry and (sim) true pose at source frame p + jk;
- the action: the mean (v, w) command over the k source steps p + jk … p + jk + k − 1, i.e. the
  velocity that, held for k·DT, covers the same motion to first order;
- the collision flag (and ``blocked`` where recorded): any in those k steps.

The last, incomplete chunk of each phase is dropped. The result is written like every dataset
(a temporary directory renamed into place), with ``dt`` = k·DT and ``stride`` = {source, k} in
its meta.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from aifnav.data.dataset import FORMAT, VERSION, Dataset, frames_name, publish

log = logging.getLogger(__name__)


def strided_indices(episodes: np.ndarray, k: int) -> tuple[np.ndarray, list[list[int]]]:
    """Source frame indices (M,) of the strided dataset and its episodes [[s, e), …].

    Only chunks whose k source steps all lie inside the episode are kept.
    """
    if k < 1:
        raise ValueError(f"stride k must be >= 1, got {k}")
    idx: list[np.ndarray] = []
    eps: list[list[int]] = []
    n = 0
    for s, e in np.asarray(episodes).reshape(-1, 2):
        for p in range(k):
            starts = np.arange(s + p, e - k + 1, k)  # chunk [i, i + k) inside the episode
            if len(starts) < 2:
                continue
            idx.append(starts)
            eps.append([n, n + len(starts)])
            n += len(starts)
    return (np.concatenate(idx) if idx else np.zeros(0, np.int64)), eps


def chunk_mean(x: np.ndarray, starts: np.ndarray, k: int) -> np.ndarray:
    """Mean of x[i : i + k] for every i in ``starts``. (M, …)"""
    return np.stack([x[starts + j] for j in range(k)]).mean(0).astype(x.dtype)


def chunk_any(x: np.ndarray, starts: np.ndarray, k: int) -> np.ndarray:
    return np.stack([x[starts + j] for j in range(k)]).any(0).astype(x.dtype)


def write_strided(source: str | Path, k: int, out: str | Path) -> Path:
    """Write the stride-k dataset of ``source`` to ``out`` atomically; returns ``out``."""
    ds = Dataset.open(source)
    if "stride" in ds.meta:
        raise ValueError(f"{source} is already strided ({ds.meta['stride']}); stride the source")
    starts, episodes = strided_indices(ds.episodes, k)
    if not len(starts):
        raise ValueError(f"no episode of {source} is longer than 2 × stride k={k}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        for hw in ds.sizes:
            frames = ds.frames(hw)
            with open(tmp / frames_name(hw), "wb") as fh:
                for a in range(0, len(starts), 4096):  # bounded memory for big datasets
                    fh.write(np.ascontiguousarray(frames[starts[a:a + 4096]]).tobytes())
                fh.flush()
                os.fsync(fh.fileno())
        chunk_mean(ds.actions, starts, k).tofile(tmp / "actions.f4")
        ds.odom[starts].astype(np.float32).tofile(tmp / "odom.f4")
        chunk_any(ds.collision, starts, k).tofile(tmp / "collision.u1")
        if ds.blocked is not None:
            chunk_any(ds.blocked, starts, k).tofile(tmp / "blocked.u1")
        if ds.pose_gt is not None:
            ds.pose_gt[starts].astype(np.float32).tofile(tmp / "pose_gt.f4")
        dt = float(ds.meta.get("dt", 0.2)) * k
        meta = {**ds.meta, "format": FORMAT, "version": VERSION, "num_steps": int(len(starts)),
                "episodes": episodes, "dt": dt,
                "stride": {"source": str(source), "k": int(k),
                           "source_dt": float(ds.meta.get("dt", 0.2))}}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("%s: %d frames in %d episodes at dt %.2f s → %s", source, len(starts),
             len(episodes), dt, out)
    return out


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="source dataset directory")
    parser.add_argument("--k", type=int, required=True, help="control steps per strided step")
    parser.add_argument("--out", required=True, help="strided dataset directory")


def run(args: argparse.Namespace) -> int:
    write_strided(args.data, args.k, args.out)
    return 0

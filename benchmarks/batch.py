"""Does batching several robots' requests pay on this device? R requests one after another vs one
batched pass, for the world model's EFE (``Engine.efe_many``) and the policy's proposals
(``propose_batch``): what the fleet services' batch caps are set from.

    python benchmarks/batch.py [--preset cpu] [--device cpu|cuda] [--robots 1 2 4 8]
                               [--threads 1] [--steps 64] [--out TABLE.md]
                               [--save-models DIR]

``--preset cpu``: the committed ``models/``; other presets random weights of their sizes (the
cost does not depend on them; ``--save-models`` also writes them as checkpoints, which
``fleet.py --models`` reads: gpu.sh's fleet step then builds none of its own). Every robot:
8 candidates × T_F = 64 at the preset's M × N (``--steps``: fewer imagined steps a candidate, a
smaller pass for a test of the script).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from aifnav import method, presets
from aifnav.atomic import write_text
from aifnav.models.checkpoint import load_feature, load_policy, load_world_model
from aifnav.models.memory import retain_freed_memory
from aifnav.models.policy.actions import ProposeCall
from aifnav.models.policy.config import model_config
from aifnav.models.policy.registry import POLICIES, propose_batch
from aifnav.models.worldmodel.config import FeatureConfig, world_model_config
from aifnav.models.worldmodel.engine import EfeCall, Engine
from aifnav.models.worldmodel.feature import FeatureEncoder
from aifnav.models.worldmodel.registry import build_world_model
from aifnav.paths import MODELS


def models(preset: str, device: torch.device, save: Path | None = None):
    """``save``: a preset of random weights is written there as fleet.py writes its own (its
    ``--models``), and read back."""
    from fleet import folders, random_models  # beside this file

    if save is not None and preset != "cpu":
        random_models(preset, save)
    root = MODELS if preset == "cpu" else save
    if root is not None:
        feature = folders(method.resolve(method.DEFAULT_METHOD, preset))["feature"]
        return (load_world_model(root / "mtrssm", str(device)),
                load_feature(root / feature, str(device)),
                load_policy(root / "diffusion", str(device)))
    fcfg = presets.apply_preset(FeatureConfig(), presets.FEATURE_PRESETS, preset)
    return (build_world_model(world_model_config("mtrssm", preset)).to(device).eval(),
            FeatureEncoder(fcfg).to(device).eval(),
            POLICIES["diffusion"](model_config("diffusion", preset)).to(device).eval())


def timed(fn, device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) * 1e3


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="cpu", choices=list(method.METHOD_PRESETS))
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=presets.T_F,
                        help="imagined steps a candidate (a smaller pass, for a test)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--save-models", default=None, metavar="DIR",
                        help="a preset of random weights: also write them to DIR as checkpoints "
                             "(fleet.py --models DIR then skips building its own)")
    args = parser.parse_args(argv)
    if not 1 <= args.steps <= presets.T_F:
        parser.error(f"--steps must be in 1 … {presets.T_F}, got {args.steps}")
    torch.set_num_threads(args.threads)
    retain_freed_memory()  # as Engine.load does for the service
    device = torch.device(args.device)
    wm, feature, policy = models(args.preset, device,
                                 Path(args.save_models) if args.save_models else None)
    engine = Engine(wm, feature, device)
    M, N = method.sampling_of(args.preset)
    rng = np.random.default_rng(0)
    goal = engine.feature(rng.integers(0, 255, (*presets.CAMERA_HW, 3), dtype=np.uint8))
    most = max(args.robots)
    efe_calls = [EfeCall(engine.initial(), rng.uniform(-0.1, 0.3, (presets.NUM_CANDIDATES,
                                                                   args.steps, 2))
                         .astype(np.float32), goal, M, N, k) for k in range(most)]
    prop_calls = [ProposeCall(rng.integers(0, 255, (2, *presets.CAMERA_HW, 3), dtype=np.uint8),
                              np.zeros((2, 2), np.float32), presets.NUM_CANDIDATES, k)
                  for k in range(most)]
    engine.efe_many(efe_calls[:1])  # warm-up
    propose_batch(policy, prop_calls[:1])
    lines = [f"preset {args.preset} (M×N {M}×{N}, {args.steps} imagined steps a candidate), "
             f"device {device}, {args.threads} threads", "",
             "| robots R | EFE one by one ms | EFE batched ms | speed-up | propose one by one ms "
             "| propose batched ms | speed-up |", "|---|---|---|---|---|---|---|"]
    for r in args.robots:
        e1 = timed(lambda r=r: [engine.efe(*c) for c in efe_calls[:r]], device)
        eb = timed(lambda r=r: engine.efe_many(efe_calls[:r]), device)
        p1 = timed(lambda r=r: [policy.propose(*c) for c in prop_calls[:r]], device)
        pb = timed(lambda r=r: propose_batch(policy, prop_calls[:r]), device)
        lines.append(f"| {r} | {e1:.0f} | {eb:.0f} | {e1 / eb:.2f}× | {p1:.0f} | {pb:.0f} | "
                     f"{p1 / pb:.2f}× |")
        print(lines[-1], flush=True)
    md = "\n".join(lines)
    print(md)
    if args.out:
        write_text(args.out, md + "\n")


if __name__ == "__main__":
    main()

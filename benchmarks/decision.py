"""Milliseconds per decision (propose + EFE + select) at the cpu and paper presets, by stage.

    python benchmarks/decision.py [--presets cpu paper] [--repeats 3] [--device cpu|cuda]
                                  [--threads 0]

One decision = the diffusion policy's propose (K = 10 DDIM steps, 8 candidates), the world model's
EFE terms for the 8 candidates (M × N rollouts × T_F = 64 steps of decode + re-encode + f), and
the selector's combination and argmin. Weights are random: the cost does not depend on them.
FLOPs are counted with ``torch.utils.flop_counter`` on one decision; "of peak" is the fraction of
this device's measured dense fp32 matmul rate (a 2048² matmul) the decision achieves.

Variants, timed side by side in one run (same weights, same inputs):
- ``old``: the EFE code path before the speed work: NCHW weights, ``torch.no_grad``;
- ``new``: the world-model service's path (``Engine.efe``): channels-last weights,
  ``torch.inference_mode`` — the same numbers (``tests/test_engine.py``);
- ``new, stride 4``: the named option ``step_stride=4`` (a world model stepping every 4 control
  steps, ``aifnav/models/worldmodel/stride.py``): 16 imagined steps for a 64-step candidate.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from aifnav import presets
from aifnav.models import efe
from aifnav.models.policy.config import model_config
from aifnav.models.policy.registry import POLICIES
from aifnav.models.worldmodel.config import FeatureConfig, world_model_config
from aifnav.models.worldmodel.engine import Engine
from aifnav.models.worldmodel.feature import FeatureEncoder
from aifnav.models.worldmodel.imagine import efe_terms
from aifnav.models.worldmodel.registry import build_world_model


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def matmul_rate(device: torch.device, n: int = 2048, repeats: int = 5) -> float:
    """Measured dense fp32 matmul GFLOP/s (the 'peak' a decision is compared with)."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    a @ b
    sync(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    sync(device)
    return 2 * n**3 * repeats / (time.perf_counter() - t0) / 1e9


def build(preset: str, device: torch.device, stride: int = 1):
    wm = build_world_model(world_model_config("mtrssm", preset, step_stride=stride))
    wm = wm.to(device).eval()
    fcfg = presets.apply_preset(FeatureConfig(), presets.FEATURE_PRESETS, preset)
    feature = FeatureEncoder(fcfg).to(device).eval()
    policy = POLICIES["diffusion"](model_config("diffusion", preset)).to(device).eval()
    return wm, feature, policy


VARIANTS = {"old": (False, 1), "new": (True, 1), "new, stride 4": (True, 4)}


def decision(wm, feature, policy, M: int, N: int, device: torch.device, seed: int = 0,
             variant: str = "new"):
    """One decision's three stages; returns their times in ms."""
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 255, (2, *presets.POLICY_HW, 3), dtype=np.uint8)
    past = np.zeros((2, 2), np.float32)
    times = {}
    t0 = time.perf_counter()
    cands = policy.propose(images, past, presets.NUM_CANDIDATES, seed=seed)  # (8, 66, 2)
    sync(device)
    t1 = time.perf_counter()
    if variant == "old":
        with torch.no_grad():
            gen = torch.Generator(device=device)
            gen.manual_seed(seed)
            belief = wm.initial(1)
            goal = feature(torch.rand(1, 3, *presets.WORLD_MODEL_HW, device=device))[0]
            futures = torch.as_tensor(cands[:, 2:], device=device)
            epi, ext = efe_terms(wm, feature, belief, futures, goal, M, N, generator=gen)
            epi, ext = epi.cpu().numpy(), ext.cpu().numpy()
    else:
        engine = Engine(wm, feature, device, channels_last=VARIANTS[variant][0])
        goal = engine.feature(rng.integers(0, 255, (*presets.WORLD_MODEL_HW, 3), dtype=np.uint8))
        epi, ext = engine.efe(engine.initial(), cands[:, 2:], goal, M, N, seed)
    sync(device)
    t2 = time.perf_counter()
    G = efe.combine(epi, ext, 0, "full")
    efe.select(G)
    t3 = time.perf_counter()
    times["propose"], times["efe"], times["select"] = (t1 - t0) * 1e3, (t2 - t1) * 1e3, \
        (t3 - t2) * 1e3
    times["total"] = (t3 - t0) * 1e3
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--threads", type=int, default=0)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    rate = matmul_rate(device)
    print(f"device {device} ({torch.get_num_threads()} threads), measured fp32 matmul "
          f"{rate:.1f} GFLOP/s")
    header = (f"{'preset':<7} {'variant':<14} {'M×N':>5} {'steps':>6} {'propose ms':>11} "
              f"{'EFE ms':>9} {'select ms':>10} {'total ms':>9} {'GFLOP':>7} {'of peak':>8} "
              f"{'vs old':>7}")
    print(header)
    print("-" * len(header))
    for preset in args.presets:
        M, N = presets.EFE_SAMPLING[preset]
        built = {}
        for variant, (_, stride) in VARIANTS.items():
            if stride not in built:
                built[stride] = build(preset, device, stride)
            wm, feature, policy = built[stride]
            with torch.inference_mode():
                decision(wm, feature, policy, M, N, device, variant=variant)  # warm-up
                with FlopCounterMode(display=False) as counter:
                    decision(wm, feature, policy, M, N, device, variant=variant)
            gflop = counter.get_total_flops() / 1e9
            runs = []
            for i in range(args.repeats):
                runs.append(decision(wm, feature, policy, M, N, device, seed=i, variant=variant))
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            if variant == "old":
                old_total = med["total"]
            steps = presets.T_F // stride
            frac = gflop / (med["total"] / 1e3) / rate
            print(f"{preset:<7} {variant:<14} {f'{M}×{N}':>5} {steps:>6} {med['propose']:>11.0f} "
                  f"{med['efe']:>9.0f} {med['select']:>10.2f} {med['total']:>9.0f} "
                  f"{gflop:>7.1f} {100 * frac:>7.1f}% {old_total / med['total']:>6.2f}×")


if __name__ == "__main__":
    main()

"""Milliseconds per decision (propose + EFE + select) at the cpu and paper presets, by stage.

    python benchmarks/decision.py [--presets cpu paper] [--repeats 3] [--device cpu|cuda]
                                  [--threads 0] [--variants old new ...] [--tf32] [--bf16]
                                  [--compile] [--out TABLE.md]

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

Speed options for a GPU, each a flag so they are measured against the plain run
(``benchmarks/gpu.sh`` runs them side by side): ``--tf32`` (TF32 matmuls and convolutions),
``--bf16`` (the world model's rollout autocast to bfloat16: changes the numbers, a named option;
the diffusion policy stays fp32, its DDIM arithmetic in bf16 gave NaN candidates), ``--compile``
(``torch.compile`` of the decoder, encoder and f; on CUDA mode ``reduce-overhead``, i.e. CUDA
graphs of each, which removes the launch overhead of the 64-step loop's small kernels). FLOPs are
counted on the plain models.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from aifnav import presets
from aifnav.atomic import write_text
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


def set_options(device: torch.device, tf32: bool) -> None:
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = tf32
        torch.backends.cudnn.allow_tf32 = tf32
        torch.backends.cudnn.benchmark = True  # fixed shapes: pick the fastest kernels once


def compiled(wm, feature, device: torch.device):
    """The decoder, encoder and f compiled (CUDA graphs on CUDA); the same modules otherwise."""
    mode = "reduce-overhead" if device.type == "cuda" else "default"
    wm.decode = torch.compile(wm.decode, mode=mode, dynamic=False)
    wm.encode = torch.compile(wm.encode, mode=mode, dynamic=False)
    feature.forward = torch.compile(feature.forward, mode=mode, dynamic=False)
    return wm, feature


def decision(wm, feature, policy, M: int, N: int, device: torch.device, seed: int = 0,
             variant: str = "new", bf16: bool = False):
    """One decision's three stages; returns their times in ms."""
    autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if bf16
                else contextlib.nullcontext())
    return _decision(wm, feature, policy, M, N, device, seed, variant, autocast)


def _decision(wm, feature, policy, M: int, N: int, device: torch.device, seed: int,
              variant: str, autocast):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 255, (2, *presets.POLICY_HW, 3), dtype=np.uint8)
    past = np.zeros((2, 2), np.float32)
    times = {}
    t0 = time.perf_counter()
    cands = policy.propose(images, past, presets.NUM_CANDIDATES, seed=seed)  # (8, 66, 2)
    sync(device)
    t1 = time.perf_counter()
    with autocast:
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
            goal = engine.feature(rng.integers(0, 255, (*presets.WORLD_MODEL_HW, 3),
                                               dtype=np.uint8))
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--tf32", action="store_true", help="CUDA: TF32 matmuls/convolutions")
    parser.add_argument("--bf16", action="store_true", help="autocast to bfloat16")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile decoder, encoder, f (CUDA graphs on CUDA)")
    parser.add_argument("--out", default=None, help="also write the table here (markdown)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available")
    set_options(device, args.tf32)
    rate = matmul_rate(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    options = ", ".join(o for o in ("tf32", "bf16", "compile") if getattr(args, o)) or "fp32"
    print(f"device {device} ({name}, {torch.get_num_threads()} threads), options {options}, "
          f"measured fp32 matmul {rate:.1f} GFLOP/s")
    cols = ["preset", "variant", "M×N", "steps", "propose ms", "EFE ms", "select ms", "total ms",
            "GFLOP", "of peak", "vs first"]
    rows = []
    for preset in args.presets:
        M, N = presets.EFE_SAMPLING[preset]
        built = {}
        first_total = None
        for variant in args.variants:
            stride = VARIANTS[variant][1]
            if stride not in built or args.compile:  # FLOPs are counted before compiling
                built[stride] = build(preset, device, stride)
            wm, feature, policy = built[stride]
            with torch.inference_mode():
                decision(wm, feature, policy, M, N, device, variant=variant)  # warm-up
                with FlopCounterMode(display=False) as counter:
                    decision(wm, feature, policy, M, N, device, variant=variant)
            gflop = counter.get_total_flops() / 1e9
            if args.compile:
                wm, feature = compiled(wm, feature, device)
                for _ in range(3):  # compile, then record the graphs
                    decision(wm, feature, policy, M, N, device, variant=variant, bf16=args.bf16)
            elif args.bf16:
                decision(wm, feature, policy, M, N, device, variant=variant, bf16=True)
            runs = [decision(wm, feature, policy, M, N, device, seed=i, variant=variant,
                             bf16=args.bf16) for i in range(args.repeats)]
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            first_total = first_total or med["total"]
            steps = presets.T_F // stride
            frac = gflop / (med["total"] / 1e3) / rate
            rows.append([preset, variant, f"{M}×{N}", str(steps), f"{med['propose']:.0f}",
                         f"{med['efe']:.0f}", f"{med['select']:.2f}", f"{med['total']:.0f}",
                         f"{gflop:.1f}", f"{100 * frac:.1f}%",
                         f"{first_total / med['total']:.2f}×"])
            print(" | ".join(rows[-1]), flush=True)
    md = "\n".join([f"device {name}, options {options}, fp32 matmul {rate:.1f} GFLOP/s, "
                     f"{args.repeats} repeats (median)", "",
                     "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
                     *("| " + " | ".join(r) + " |" for r in rows)])
    print(md)
    if args.out:
        write_text(args.out, md + "\n")


if __name__ == "__main__":
    main()

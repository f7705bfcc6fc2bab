"""Milliseconds per decision (propose + EFE + select) at the cpu and paper presets, by stage.

    python benchmarks/decision.py [--presets cpu paper] [--repeats 3] [--device cpu|cuda]
                                  [--threads 0] [--variants old new ...] [--tf32] [--bf16]
                                  [--compile] [--out TABLE.md]

One decision = the diffusion policy's propose (K = 10 DDIM steps, 8 candidates), the world model's
EFE terms for the 8 candidates (M × N rollouts × T_F = 64 steps of decode + re-encode + f), and
the selector's combination and argmin. Weights are random: the cost does not depend on them.
FLOPs are counted with ``torch.utils.flop_counter`` on one decision; "of peak" is the fraction of
this device's measured dense fp32 matmul rate (a 2048² matmul) the decision achieves.

Variants, timed side by side in one run: every variant in a process of its own (the allocator
setting of ``aifnav/models/memory.py`` is per process and glibc's own cannot be set back), the
same seeds and random weights in each, the repeats taken in turn (variant 1, 2, …, then again),
so a change of load meets them all. Besides wall ms per stage: the process's CPU ms and minor
page faults per decision, and the load average at the start and end (on a loaded machine wall
time is CPU time plus waiting; compare variants within one table only).
- ``old``: the EFE code path before the speed work: NCHW weights, ``torch.no_grad``, the modules
  one by one;
- ``session 3``: channels-last weights, ``torch.inference_mode`` (``Engine(chain=False)``);
- ``new``: the world-model service's path (``Engine.load``): also the engine's decode →
  re-encode (→ f) chain (``chain.py``) and freed memory kept (``memory.py``) — the same numbers
  (``tests/test_engine.py``, ``tests/test_chain.py``);
- ``new, outcome``: the default navigation stack (``serve worldmodel --outcome``): the rollout
  computes the epistemic term only (decode → re-encode, no f), the outcome model (random
  weights, ``OutcomeConfig()``) the extrinsic and bump terms;
- ``new, stride 4``: the named option ``step_stride=4`` (a world model stepping every 4 control
  steps, ``aifnav/models/worldmodel/stride.py``): 16 imagined steps for a 64-step candidate;
- ``new, bf16``: the named option ``Engine(bf16=True)`` (``serve worldmodel --bf16``): the chain
  in bfloat16, which changes the numbers (by less than another seed does, ``chain.py``).

Speed options for a GPU, each a flag so they are measured against the plain run
(``benchmarks/gpu.sh`` runs them side by side): ``--tf32`` (TF32 matmuls and convolutions),
``--bf16`` (the world model's rollout autocast to bfloat16: changes the numbers, a named option;
the diffusion policy stays fp32, its DDIM arithmetic in bf16 gave NaN candidates), ``--compile``
(``torch.compile`` of the engine's chain, or of the decoder, encoder and f where a variant calls
them; on CUDA mode ``reduce-overhead``, i.e. CUDA graphs, which removes the launch overhead of the
64-step loop's small kernels; on this CPU it did not pay: the compiled chain took 22–24 ms a step
against 19–22 ms eager, after 25–30 s of compiling). FLOPs are counted on the plain models.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import resource
import statistics
import time
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from aifnav import method, presets
from aifnav.atomic import write_text
from aifnav.models import efe
from aifnav.models.memory import retain_freed_memory
from aifnav.models.policy.config import model_config
from aifnav.models.policy.registry import POLICIES
from aifnav.models.worldmodel.config import FeatureConfig, OutcomeConfig, world_model_config
from aifnav.models.worldmodel.engine import Engine
from aifnav.models.worldmodel.feature import FeatureEncoder
from aifnav.models.worldmodel.imagine import efe_terms
from aifnav.models.worldmodel.outcome import OutcomeModel
from aifnav.models.worldmodel.registry import build_world_model


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def matmul_rate(device: torch.device, n: int = 1024, seconds: float = 0.3) -> float:
    """Measured dense fp32 matmul GFLOP/s (the 'peak' a decision is compared with), timed over
    at least ``seconds`` (a fixed count took 2.7 s on one CPU thread, a test's whole budget)."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    a @ b
    sync(device)
    repeats, t0 = 0, time.perf_counter()
    while repeats < 3 or time.perf_counter() - t0 < seconds:
        a @ b
        repeats += 1
        if repeats % 8 == 0:
            sync(device)
    sync(device)
    return 2 * n**3 * repeats / (time.perf_counter() - t0) / 1e9


def build(preset: str, device: torch.device, stride: int = 1):
    wm = build_world_model(world_model_config("mtrssm", preset, step_stride=stride))
    wm = wm.to(device).eval()
    fcfg = presets.apply_preset(FeatureConfig(), presets.FEATURE_PRESETS, preset)
    feature = FeatureEncoder(fcfg).to(device).eval()
    policy = POLICIES["diffusion"](model_config("diffusion", preset)).to(device).eval()
    return wm, feature, policy


class Variant(NamedTuple):
    """How one variant runs the EFE stage (the propose and select stages are the same code)."""

    engine: bool  # through Engine.efe (else efe_terms on NCHW weights under no_grad)
    chain: bool  # the engine's Chain (chain.py), else the modules one by one
    retain: bool  # freed memory kept in the process (memory.py), else glibc's thresholds
    stride: int = 1
    outcome: bool = False  # an outcome model answers the extrinsic and bump terms
    bf16: bool = False  # the engine's chain in bfloat16 (Engine(bf16=True), an option)


VARIANTS = {
    "old": Variant(False, False, False),
    "session 3": Variant(True, False, False),
    "new": Variant(True, True, True),
    "new, outcome": Variant(True, True, True, outcome=True),
    "new, stride 4": Variant(True, True, True, stride=4),
    "new, bf16": Variant(True, True, True, bf16=True),
}


def set_options(device: torch.device, tf32: bool) -> None:
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = tf32
        torch.backends.cudnn.allow_tf32 = tf32
        torch.backends.cudnn.benchmark = True  # fixed shapes: pick the fastest kernels once


class Setup(NamedTuple):
    """One variant's models, built once (as a service builds them), and its inputs."""

    name: str
    variant: Variant
    wm: torch.nn.Module
    feature: torch.nn.Module
    policy: torch.nn.Module
    engine: Engine | None


def setup(name: str, preset: str, device: torch.device) -> Setup:
    """A variant's models, the same random weights in every variant of that stride."""
    v = VARIANTS[name]
    torch.manual_seed(0)
    wm, feature, policy = build(preset, device, v.stride)
    engine = None
    if v.engine:
        outcome = (OutcomeModel(OutcomeConfig(feature_dim=feature.cfg.out_dim)).to(device)
                   if v.outcome else None)
        engine = Engine(wm, feature, device, outcome=outcome, chain=v.chain, bf16=v.bf16)
    return Setup(name, v, wm, feature, policy, engine)


def compiled(s: Setup, device: torch.device) -> Setup:
    """The EFE chain compiled (CUDA graphs on CUDA): the engine's Chain, or the decoder,
    encoder and f the modules-one-by-one path calls."""
    mode = "reduce-overhead" if device.type == "cuda" else "default"
    if s.engine is not None and s.engine.chain is not None:
        s.engine.chain = torch.compile(s.engine.chain, mode=mode, dynamic=False)
    else:
        s.wm.decode = torch.compile(s.wm.decode, mode=mode, dynamic=False)
        s.wm.encode = torch.compile(s.wm.encode, mode=mode, dynamic=False)
        s.feature.forward = torch.compile(s.feature.forward, mode=mode, dynamic=False)
    return s


def decision(s: Setup, M: int, N: int, device: torch.device, seed: int = 0, bf16: bool = False):
    """One decision's three stages; returns their times in ms, the process's CPU ms and the
    minor page faults it took."""
    autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if bf16
                else contextlib.nullcontext())
    r0, c0 = resource.getrusage(resource.RUSAGE_SELF), time.process_time()
    times = _decision(s, M, N, device, seed, autocast)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    times["cpu"] = (time.process_time() - c0) * 1e3
    times["faults"] = r1.ru_minflt - r0.ru_minflt
    return times


def _decision(s: Setup, M: int, N: int, device: torch.device, seed: int, autocast):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 255, (2, *presets.POLICY_HW, 3), dtype=np.uint8)
    past = np.zeros((2, 2), np.float32)
    frames = list(rng.integers(0, 255, (2, *presets.CAMERA_HW, 3), dtype=np.uint8))
    times = {}
    t0 = time.perf_counter()
    cands = s.policy.propose(images, past, presets.NUM_CANDIDATES, seed=seed)  # (8, 66, 2)
    sync(device)
    t1 = time.perf_counter()
    with autocast:
        if s.engine is None:
            with torch.no_grad():
                gen = torch.Generator(device=device)
                gen.manual_seed(seed)
                belief = s.wm.initial(1)
                goal = s.feature(torch.rand(1, 3, *presets.WORLD_MODEL_HW, device=device))[0]
                futures = torch.as_tensor(cands[:, 2:], device=device)
                epi, ext = efe_terms(s.wm, s.feature, belief, futures, goal, M, N,
                                     generator=gen)
                epi, ext = epi.cpu().numpy(), ext.cpu().numpy()
        else:
            goal = s.engine.feature(rng.integers(0, 255, (*presets.WORLD_MODEL_HW, 3),
                                                 dtype=np.uint8))
            epi, ext = s.engine.efe(s.engine.initial(), cands[:, 2:], goal, M, N, seed,
                                    frames=frames if s.variant.outcome else None)
    sync(device)
    t2 = time.perf_counter()
    G = efe.combine(epi, ext, 0, "full")
    efe.select(G)
    t3 = time.perf_counter()
    times["propose"], times["efe"], times["select"] = (t1 - t0) * 1e3, (t2 - t1) * 1e3, \
        (t3 - t2) * 1e3
    times["total"] = (t3 - t0) * 1e3
    return times


def worker(conn, name: str, preset: str, args: argparse.Namespace) -> None:
    """One variant in a process of its own (the allocator setting is per process, and glibc's
    own behaviour cannot be set back once changed): set up, count the FLOPs, warm up, then one
    decision per seed received, until None."""
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    set_options(device, args.tf32)
    if VARIANTS[name].retain:
        retain_freed_memory()
    M, N = method.sampling_of(preset)
    s = setup(name, preset, device)
    with torch.inference_mode():
        decision(s, M, N, device)  # warm-up
        with FlopCounterMode(display=False) as counter:  # counted before compiling
            decision(s, M, N, device)
    if args.compile:
        s = compiled(s, device)
        for _ in range(3):  # compile, then record the graphs
            decision(s, M, N, device, bf16=args.bf16)
    elif args.bf16:
        decision(s, M, N, device, bf16=True)
    conn.send(counter.get_total_flops() / 1e9)
    while (seed := conn.recv()) is not None:
        conn.send(decision(s, M, N, device, seed=seed, bf16=args.bf16))


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"{one:.2f}/{five:.2f}"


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
    start_load = load()
    print(f"device {device} ({name}, {torch.get_num_threads()} threads), options {options}, "
          f"measured fp32 matmul {rate:.1f} GFLOP/s, load {start_load}")
    cols = ["preset", "variant", "M×N", "steps", "propose ms", "EFE ms", "select ms", "total ms",
            "CPU ms", "page faults", "GFLOP", "of peak", "vs first"]
    rows = []
    for preset in args.presets:
        M, N = method.sampling_of(preset)
        ctx = mp.get_context("spawn")
        pipes, procs = {}, []
        for vname in args.variants:
            here, there = ctx.Pipe()
            proc = ctx.Process(target=worker, args=(there, vname, preset, args), daemon=True)
            proc.start()
            pipes[vname] = here
            procs.append(proc)
        flops = {vname: pipe.recv() for vname, pipe in pipes.items()}
        # round robin: each repeat runs every variant once (one process at a time), so a change
        # of load meets them all
        runs: dict[str, list[dict]] = {vname: [] for vname in pipes}
        for i in range(args.repeats):
            for vname, pipe in pipes.items():
                pipe.send(i)
                runs[vname].append(pipe.recv())
        for pipe in pipes.values():
            pipe.send(None)
        for proc in procs:
            proc.join()
        first_total = None
        for vname, got in runs.items():
            med = {k: statistics.median(r[k] for r in got) for k in got[0]}
            first_total = first_total or med["total"]
            gflop = flops[vname]
            frac = gflop / (med["total"] / 1e3) / rate
            rows.append([preset, vname, f"{M}×{N}", str(presets.T_F // VARIANTS[vname].stride),
                         f"{med['propose']:.0f}", f"{med['efe']:.0f}", f"{med['select']:.2f}",
                         f"{med['total']:.0f}", f"{med['cpu']:.0f}", f"{med['faults']:.0f}",
                         f"{gflop:.1f}", f"{100 * frac:.1f}%",
                         f"{first_total / med['total']:.2f}×"])
            print(" | ".join(rows[-1]), flush=True)
    md = "\n".join([f"device {name}, {torch.get_num_threads()} threads, options {options}, fp32 "
                     f"matmul {rate:.1f} GFLOP/s, {args.repeats} repeats (median, variants in "
                     f"turn), load average (1/5 min) {start_load} at start, {load()} at end", "",
                     "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
                     *("| " + " | ".join(r) + " |" for r in rows)])
    print(md)
    if args.out:
        write_text(args.out, md + "\n")


if __name__ == "__main__":
    main()

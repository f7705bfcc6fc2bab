"""One variant of ``benchmarks/decision.py`` in the process of its own that the benchmark starts
for it: the models, the FLOP count, the timed decisions. Apart from the command so that only these
processes load torch and the models, not the command's process as well.
"""

from __future__ import annotations

import argparse
import contextlib
import resource
import time
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from aifnav import method, presets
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


def build(preset: str, device: torch.device, stride: int = 1, head: bool = False):
    wm = build_world_model(world_model_config("mtrssm", preset, step_stride=stride))
    wm = wm.to(device).eval()
    fcfg = presets.apply_preset(FeatureConfig(), presets.FEATURE_PRESETS, preset)
    if head:
        fcfg = fcfg.model_copy(update={"distance": "head"})
    feature = FeatureEncoder(fcfg).to(device).eval()
    policy = POLICIES["diffusion"](model_config("diffusion", preset)).to(device).eval()
    return wm, feature, policy


def set_options(device: torch.device, tf32: bool) -> None:
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = tf32
        torch.backends.cudnn.allow_tf32 = tf32
        torch.backends.cudnn.benchmark = True  # fixed shapes: pick the fastest kernels once


class Setup(NamedTuple):
    """One variant's models, built once (as a service builds them), and its inputs."""

    name: str
    variant: tuple  # decision.Variant
    wm: torch.nn.Module
    feature: torch.nn.Module
    policy: torch.nn.Module
    engine: Engine | None


def setup(name: str, v, preset: str, device: torch.device) -> Setup:
    """A variant's models (``v``: its ``decision.Variant``), the same random weights in every
    variant of that stride."""
    torch.manual_seed(0)
    wm, feature, policy = build(preset, device, v.stride, v.head)
    engine = None
    if v.engine:
        outcome = (OutcomeModel(OutcomeConfig(feature_dim=feature.cfg.out_dim)).to(device)
                   if v.outcome else None)
        engine = Engine(wm, feature, device, outcome=outcome, chain=v.chain, bf16=v.bf16,
                        epistemic=v.epistemic, lean=v.lean)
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


def decision(s: Setup, M: int, N: int, device: torch.device, seed: int = 0, bf16: bool = False,
             steps: int = presets.T_F):
    """One decision's three stages (EFE over the first ``steps`` steps of each candidate);
    returns their times in ms, the process's CPU ms and the minor page faults it took."""
    autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if bf16
                else contextlib.nullcontext())
    r0, c0 = resource.getrusage(resource.RUSAGE_SELF), time.process_time()
    times = _decision(s, M, N, device, seed, autocast, steps)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    times["cpu"] = (time.process_time() - c0) * 1e3
    times["faults"] = r1.ru_minflt - r0.ru_minflt
    return times


def _decision(s: Setup, M: int, N: int, device: torch.device, seed: int, autocast,
              steps: int = presets.T_F):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 255, (2, *presets.POLICY_HW, 3), dtype=np.uint8)
    past = np.zeros((2, 2), np.float32)
    frames = list(rng.integers(0, 255, (2, *presets.CAMERA_HW, 3), dtype=np.uint8))
    times = {}
    t0 = time.perf_counter()
    cands = s.policy.propose(images, past, presets.NUM_CANDIDATES, seed=seed)  # (8, 66, 2)
    futures = cands[:, 2:2 + steps]  # the future actions the world model imagines
    sync(device)
    t1 = time.perf_counter()
    with autocast:
        if s.engine is None:
            with torch.no_grad():
                gen = torch.Generator(device=device)
                gen.manual_seed(seed)
                belief = s.wm.initial(1)
                goal = s.feature(torch.rand(1, 3, *presets.WORLD_MODEL_HW, device=device))[0]
                epi, ext = efe_terms(s.wm, s.feature, belief,
                                     torch.as_tensor(futures, device=device), goal, M, N,
                                     generator=gen)
                epi, ext = epi.cpu().numpy(), ext.cpu().numpy()
        else:
            goal = s.engine.feature(rng.integers(0, 255, (*presets.WORLD_MODEL_HW, 3),
                                                 dtype=np.uint8))
            epi, ext = s.engine.efe(s.engine.initial(), futures, goal, M, N, seed,
                                    frames=frames if s.variant.outcome else None)
    sync(device)
    t2 = time.perf_counter()
    G = efe.combine(epi, ext, 0, s.variant.mode)
    efe.select(G)
    t3 = time.perf_counter()
    times["propose"], times["efe"], times["select"] = (t1 - t0) * 1e3, (t2 - t1) * 1e3, \
        (t3 - t2) * 1e3
    times["total"] = (t3 - t0) * 1e3
    return times


def serve(conn, name: str, variant, preset: str, args: argparse.Namespace) -> None:
    """One variant in this process (the allocator setting is per process, and glibc's own
    behaviour cannot be set back once changed): set up, warm up, count the FLOPs, and send
    {gflop, device, threads} (or {error}); then answer each message until None: a seed, one
    decision's times, or "rate", this device's matmul rate (asked of one process once its
    decisions are timed, while the others wait)."""
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        conn.send({"error": "--device cuda: no CUDA device is available"})
        return
    set_options(device, args.tf32)
    if variant.retain:
        retain_freed_memory()
    M, N = method.sampling_of(preset)
    s = setup(name, variant, preset, device)
    steps = args.steps
    with torch.inference_mode():
        decision(s, M, N, device, steps=steps)  # warm-up
        with FlopCounterMode(display=False) as counter:  # counted before compiling
            decision(s, M, N, device, steps=steps)
    if args.compile:
        s = compiled(s, device)
        for _ in range(3):  # compile, then record the graphs
            decision(s, M, N, device, bf16=args.bf16, steps=steps)
    elif args.bf16:
        decision(s, M, N, device, bf16=True, steps=steps)
    conn.send({"gflop": counter.get_total_flops() / 1e9, "threads": torch.get_num_threads(),
               "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"})
    while (msg := conn.recv()) is not None:
        if msg == "rate":
            conn.send(matmul_rate(device))
        else:
            conn.send(decision(s, M, N, device, seed=msg, bf16=args.bf16, steps=steps))

"""Milliseconds per propose call (K = 10 DDIM steps, 8 candidates) at the cpu and paper sizes.

    python benchmarks/propose.py [--threads 1] [--repeats 5] [--device cpu] [--no-zenoh]

Weights are random (the cost does not depend on them). "zenoh" rows time the whole round trip
over a loopback zenoh link with shared memory off: encode two 240×320 JPEG images, query, decode
and resize on the service side, propose, reply, decode. On the CPU the diffusion policy samples
through its UNet's plan (``aifnav/models/policy/unet_plan.py``); its "direct, modules" row, timed
side by side with "direct" (the repeats taken in turn), is the same call through the UNet's
modules, as before issue 24, and the line under the table says how far the two answers differ.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import threading
import time

import numpy as np
import torch

from aifnav import protocol, transport
from aifnav.models.policy.config import model_config
from aifnav.models.policy.registry import POLICIES
from services.policy.service import serve  # the round trip through the service itself


def timed(fns, repeats: int) -> list[tuple[float, float]]:
    """Median and best ms of each of ``fns``, their repeats taken in turn (1, 2, …, then again),
    so that a change of load meets them all."""
    for fn in fns:
        fn()  # warm-up
    ts = [[] for _ in fns]
    for _ in range(repeats):
        for fn, t in zip(fns, ts, strict=True):
            t0 = time.perf_counter()
            fn()
            t.append(1000 * (time.perf_counter() - t0))
    return [(statistics.median(t), min(t)) for t in ts]


def zenoh_round_trip(policy, repeats: int) -> tuple[float, float]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    conf_a = transport.make_config(listen=[ep], multicast_scouting=False, shared_memory=False)
    conf_b = transport.make_config(connect=[ep], multicast_scouting=False, shared_memory=False)
    rng = np.random.default_rng(0)
    cam = [rng.integers(0, 255, (240, 320, 3), dtype=np.uint8) for _ in range(2)]
    with transport.open_session(conf_a) as a, transport.open_session(conf_b) as b:
        stop = transport.StopFlag()
        th = threading.Thread(target=serve, args=(a, "bench", policy, stop), daemon=True)
        th.start()
        time.sleep(0.5)

        def call():
            req = protocol.ProposeRequest(images=[protocol.Image.from_array(c) for c in cam],
                                          past_actions=np.zeros((2, 2), np.float32),
                                          num_candidates=8, seed=0)
            transport.request(b, protocol.key_propose("bench"), req, protocol.ProposeReply, 60)

        try:
            return timed([call], repeats)[0]
        finally:
            stop.set()
            th.join(5)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--presets", default="cpu,paper")
    p.add_argument("--no-zenoh", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (120, 160, 3), dtype=np.uint8) for _ in range(2)]
    past = np.zeros((2, 2), np.float32)
    rows, diffs = [], []
    for preset in args.presets.split(","):
        for kind in ("diffusion", "gsp"):
            cfg = model_config(kind, preset)
            policy = POLICIES[kind](cfg).to(args.device).eval()
            params = sum(q.numel() for q in policy.parameters())

            def propose(pol=policy):
                return pol.propose(imgs, past, 8, seed=0)

            def modules(pol=policy):  # the diffusion policy as before issue 24
                pol.use_plan = False
                try:
                    return propose(pol)
                finally:
                    pol.use_plan = True

            calls = {"direct": propose}
            if kind == "diffusion":
                calls["direct, modules"] = modules
                diffs.append((preset, np.abs(propose() - modules()).max()))
            for call, (med, best) in zip(calls, timed(list(calls.values()), args.repeats),
                                         strict=True):
                rows.append((kind, preset, call, params, med, best))
            if not args.no_zenoh and preset == "cpu":
                med, best = zenoh_round_trip(policy, args.repeats)
                rows.append((kind, preset, "zenoh", params, med, best))
    dev = args.device if args.device != "cpu" else f"cpu, {args.threads} thread(s)"
    print(f"\npropose, 8 candidates, DDIM K = 10 ({dev}, torch {torch.__version__})\n")
    print("| policy | preset | call | parameters | median ms | best ms |")
    print("|---|---|---|---|---|---|")
    for kind, preset, call, params, med, best in rows:
        print(f"| {kind} | {preset} | {call} | {params:,} | {med:.1f} | {best:.1f} |")
    for preset, diff in diffs:
        print(f"\ndiffusion, {preset}: max |direct − direct, modules| = {diff:.2g}")


if __name__ == "__main__":
    main()

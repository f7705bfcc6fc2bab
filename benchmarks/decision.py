"""Milliseconds per decision (propose + EFE + select) at the cpu and paper presets, by stage.

    python benchmarks/decision.py [--presets cpu paper] [--repeats 3] [--device cpu|cuda]
                                  [--threads 0] [--variants old new ...] [--tf32] [--bf16]
                                  [--compile] [--steps 64] [--out TABLE.md]

One decision = the diffusion policy's propose (K = 10 DDIM steps, 8 candidates), the world model's
EFE terms for the 8 candidates (M × N rollouts × T_F = 64 steps of decode + re-encode + f), and
the selector's combination and argmin. Weights are random: the cost does not depend on them.
FLOPs are counted with ``torch.utils.flop_counter`` on one decision; "of peak" is the fraction of
this device's measured dense fp32 matmul rate (a 2048² matmul) the decision achieves.
``--steps`` imagines only the first steps of each candidate (default all T_F = 64): a smaller
decision for a test of the script, not a number to compare with the others.

Variants, timed side by side in one run: every variant in a process of its own (the allocator
setting of ``aifnav/models/memory.py`` is per process and glibc's own cannot be set back), the
same seeds and random weights in each, the repeats taken in turn (variant 1, 2, …, then again),
so a change of load meets them all. Besides wall ms per stage: the process's CPU ms and minor
page faults per decision, and the load average at the start and end (on a loaded machine wall
time is CPU time plus waiting; compare variants within one table only). The variants' processes
run ``decision_variant.py`` and alone load torch; the matmul rate is measured in the first of them
after its timed decisions, while the others wait.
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
  in bfloat16, which changes the numbers (by less than another seed does, ``chain.py``);
- ``new, outcome, higher-kl``: the named option ``efe.epistemic = "higher-kl"``: the slow
  level's KL along an open-loop latent rollout, no frame decoded (``imagine.py``);
- ``new, outcome, only extrinsic``: G without an epistemic term on the outcome model: the
  world model skips the rollout (``Engine(epistemic=None)``);
- ``default``: the default method (``aifnav.method.DEFAULT_METHOD``) as the services run it;
- ``default, predict``: the same with the open-loop rollout's steps by ``model.predict`` one
  module at a time (``Engine(lean=False)``), the code before ``open_loop.py``: the same numbers.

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
import multiprocessing as mp
import os
import statistics
from typing import NamedTuple

from aifnav import method, presets
from aifnav.atomic import write_text


class Variant(NamedTuple):
    """How one variant runs the EFE stage (the propose and select stages are the same code)."""

    engine: bool  # through Engine.efe (else efe_terms on NCHW weights under no_grad)
    chain: bool  # the engine's Chain (chain.py), else the modules one by one
    retain: bool  # freed memory kept in the process (memory.py), else glibc's thresholds
    stride: int = 1
    outcome: bool = False  # an outcome model answers the extrinsic and bump terms
    bf16: bool = False  # the engine's chain in bfloat16 (Engine(bf16=True), an option)
    epistemic: str | None = "lower-kl"  # Engine(epistemic=...): the rollout's value, or none
    mode: str = "full"  # efe.combine's mode
    head: bool = False  # f's distance a learned head (FeatureConfig.distance "head")
    lean: bool = True  # Engine(lean=...): the higher-kl rollout's steps by open_loop.OpenLoop


def default_variant() -> Variant:
    """The default method (``method.DEFAULT_METHOD``) as the world-model service runs it
    (``services/worldmodel/service.py:load_engine``)."""
    from aifnav.models.checkpoint import read_meta
    from aifnav.paths import model_dir

    cfg = method.resolve()
    feature = read_meta(model_dir(cfg.world_model.feature))["model"]
    return Variant(True, True, True, stride=1, outcome=cfg.world_model.outcome is not None,
                   bf16=cfg.world_model.bf16, epistemic=method.rollout_epistemic(cfg),
                   mode=cfg.efe.mode, head=feature.get("distance") == "head")


VARIANTS = {
    "old": Variant(False, False, False),
    "session 3": Variant(True, False, False),
    "new": Variant(True, True, True),
    "new, outcome": Variant(True, True, True, outcome=True),
    "new, stride 4": Variant(True, True, True, stride=4),
    "new, bf16": Variant(True, True, True, bf16=True),
    # the epistemic value on latents (efe.epistemic higher-kl): no frame decoded
    "new, outcome, higher-kl": Variant(True, True, True, outcome=True, epistemic="higher-kl"),
    # only extrinsic with the outcome model: no rollout at all
    "new, outcome, only extrinsic": Variant(True, True, True, outcome=True, epistemic=None,
                                            mode="only-extrinsic"),
    "default": default_variant(),
    # ... with the open-loop rollout's steps by model.predict (Engine(lean=False)), as before
    # issue 24
    "default, predict": default_variant()._replace(lean=False),
}


def worker(conn, name: str, preset: str, args: argparse.Namespace) -> None:
    """The process of variant ``name``: torch and the models load here, not in the command's
    process (``decision_variant.py``, beside this file)."""
    from decision_variant import serve

    serve(conn, name, VARIANTS[name], preset, args)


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
    parser.add_argument("--steps", type=int, default=presets.T_F,
                        help="imagined steps a candidate (a smaller decision, for a test)")
    parser.add_argument("--out", default=None, help="also write the table here (markdown)")
    args = parser.parse_args(argv)
    if not 1 <= args.steps <= presets.T_F:
        parser.error(f"--steps must be in 1 … {presets.T_F}, got {args.steps}")
    options = ", ".join(o for o in ("tf32", "bf16", "compile") if getattr(args, o)) or "fp32"
    start_load = load()
    rate = name = threads = None  # from the first variant's process, once it has been timed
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
        info = {vname: pipe.recv() for vname, pipe in pipes.items()}
        if failed := [i["error"] for i in info.values() if "error" in i]:
            raise SystemExit(failed[0])
        flops = {vname: i["gflop"] for vname, i in info.items()}
        # round robin: each repeat runs every variant once (one process at a time), so a change
        # of load meets them all
        runs: dict[str, list[dict]] = {vname: [] for vname in pipes}
        for i in range(args.repeats):
            for vname, pipe in pipes.items():
                pipe.send(i)
                runs[vname].append(pipe.recv())
        if rate is None:  # after its timed decisions (glibc adapts to the matmul's frees)
            first = args.variants[0]
            pipes[first].send("rate")
            rate, name, threads = pipes[first].recv(), info[first]["device"], info[first]["threads"]
            print(f"device {args.device} ({name}, {threads} threads), options {options}, "
                  f"measured fp32 matmul {rate:.1f} GFLOP/s, load {start_load}")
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
            rows.append([preset, vname, f"{M}×{N}",
                         str(-(-args.steps // VARIANTS[vname].stride)),
                         f"{med['propose']:.0f}", f"{med['efe']:.0f}", f"{med['select']:.2f}",
                         f"{med['total']:.0f}", f"{med['cpu']:.0f}", f"{med['faults']:.0f}",
                         f"{gflop:.1f}", f"{100 * frac:.1f}%",
                         f"{first_total / med['total']:.2f}×"])
            print(" | ".join(rows[-1]), flush=True)
    md = "\n".join([f"device {name}, {threads} threads, options {options}, fp32 "
                     f"matmul {rate:.1f} GFLOP/s, {args.repeats} repeats (median, variants in "
                     f"turn), load average (1/5 min) {start_load} at start, {load()} at end", "",
                     "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
                     *("| " + " | ".join(r) + " |" for r in rows)])
    print(md)
    if args.out:
        write_text(args.out, md + "\n")


if __name__ == "__main__":
    main()

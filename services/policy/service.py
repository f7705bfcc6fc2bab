"""``aifnav serve policy``: the candidate-proposal queryable (DESIGN §1, §3).

Declares ``aif/<robot>/policy/propose``: a ProposeRequest (two images, two past actions, n, how
many candidates, seed) is answered with a ProposeReply (candidates (C, 2 + T_F, 2), policy kind,
infer_ms); anything invalid is answered with ``reply_err`` naming the field, and the service keeps
serving.
Presence: the liveliness token ``aif/<robot>/alive/policy/<kind>``.

Queries are queued by the zenoh callback and answered on the serving thread, so a slow model never
blocks zenoh's own threads and CEM can itself query the world model while it answers. At most
``MAX_QUEUED`` wait; more are refused at once with ``reply_err`` naming the cap, so a flood of
requests cannot delay the selector's next one by minutes.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time

import numpy as np
import torch

from aifnav import protocol, sdnotify, transport
from aifnav.models import checkpoint, efe
from aifnav.models.policy.cem import CEMPolicy
from aifnav.models.policy.config import CEMConfig, model_config
from aifnav.models.policy.registry import POLICIES
from aifnav.presets import PRESET_NAMES

log = logging.getLogger(__name__)

MAX_QUEUED = 8  # propose queries waiting (the selector sends one at a time)


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kind", choices=list(POLICIES), required=True)
    parser.add_argument("--checkpoint", default=None,
                        help="checkpoint directory (diffusion, gsp); for cem an optional "
                             "directory whose config.json holds a CEM config")
    parser.add_argument("--preset", choices=PRESET_NAMES, default="cpu",
                        help="CEM sample counts when no --checkpoint is given")
    parser.add_argument("--robot", default=protocol.DEFAULT_ROBOT)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    transport.add_zenoh_args(parser)


def answer(policy, payload: bytes) -> protocol.ProposeReply:
    """ProposeRequest bytes → ProposeReply; bad input raises ProtocolError naming the field."""
    req = protocol.decode(protocol.ProposeRequest, payload)
    images = [img.to_array(f"ProposeRequest.images.{i}") for i, img in enumerate(req.images)]
    t0 = time.perf_counter()
    candidates = policy.propose(images, req.past_actions, req.num_candidates, req.seed, n=req.n)
    infer_ms = 1000 * (time.perf_counter() - t0)
    return protocol.ProposeReply(candidates=np.asarray(candidates, np.float32),
                                 policy_kind=policy.kind, infer_ms=infer_ms)


def _respond(policy, query) -> None:
    try:
        reply = answer(policy, transport.payload_bytes(query))
        query.reply(query.key_expr, reply.encode())
        log.debug("proposed %s in %.1f ms", reply.candidates.shape, reply.infer_ms)
    except protocol.ProtocolError as exc:
        log.warning("invalid propose request: %s", exc)
        query.reply_err(str(exc))
    except Exception as exc:  # noqa: BLE001 - a failed proposal must not take the service down
        log.exception("propose failed")
        query.reply_err(f"policy {policy.kind} failed: {type(exc).__name__}: {exc}")
    finally:
        query.drop()


def serve(session, robot: str, policy, stop: transport.StopFlag) -> None:
    """Answer propose queries on ``session`` until ``stop`` is set (callable from a thread)."""
    pending: queue.Queue = queue.Queue(maxsize=MAX_QUEUED)

    def enqueue(query) -> None:
        try:
            pending.put_nowait(query)
        except queue.Full:
            query.reply_err(f"ProposeRequest: refused, {MAX_QUEUED} propose queries already "
                            f"wait (cap {MAX_QUEUED})")
            query.drop()

    queryable = session.declare_queryable(protocol.key_propose(robot), enqueue)
    token = transport.declare_alive(session, robot, "policy", policy.kind)
    log.info("policy %s serving %s", policy.kind, protocol.key_propose(robot))
    dog = sdnotify.Watchdog([threading.current_thread()]).start()
    try:
        while not stop.is_set():
            try:
                query = pending.get(timeout=0.1)
            except queue.Empty:
                continue
            _respond(policy, query)
    finally:
        dog.stop()
        token.undeclare()
        queryable.undeclare()
        while not pending.empty():  # answer nobody late; finish the queries we hold
            pending.get_nowait().drop()
        log.info("policy %s stopped", policy.kind)


def efe_scorer(session, robot: str, M: int, N: int, timeout: float, mode: str = "full"):
    """CEM's scorer: candidates (C, T_F, 2), n → G (C,) from the world model's EFE terms."""
    def score(candidates: np.ndarray, n: int) -> np.ndarray:
        req = protocol.EfeRequest(candidates=np.asarray(candidates, np.float32), M=M, N=N)
        reply = transport.request(session, protocol.key_efe(robot), req, protocol.EfeReply,
                                  timeout)
        if reply.epistemic.shape[0] != len(candidates):
            raise ValueError(f"EfeReply.epistemic must have {len(candidates)} rows, "
                             f"got {reply.epistemic.shape}")
        return efe.combine(reply.epistemic, reply.extrinsic, n, mode, reply.bump)

    return score


def build_policy(args: argparse.Namespace, session):
    """The policy the flags ask for, loaded now (never at import)."""
    if args.kind == "cem":
        cfg = (CEMConfig.model_validate(checkpoint.read_meta(args.checkpoint)["model"])
               if args.checkpoint else model_config("cem", args.preset))
        return CEMPolicy(cfg, efe_scorer(session, args.robot, cfg.M, cfg.N, cfg.efe_timeout,
                                         cfg.mode))
    if not args.checkpoint:
        raise SystemExit(f"--checkpoint is required for --kind {args.kind}")
    policy = checkpoint.load_policy(args.checkpoint, args.device)
    if policy.kind != args.kind:
        raise SystemExit(f"--checkpoint {args.checkpoint} holds a {policy.kind!r} policy, "
                         f"not {args.kind!r}")
    return policy


def run(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    stop = transport.StopFlag().install()
    with transport.open_session(transport.config_from_args(args)) as session:
        policy = build_policy(args, session)
        serve(session, args.robot, policy, stop)
    return 0

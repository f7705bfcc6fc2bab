"""The selector over real Zenoh against stand-in policy and world-model queryables that serve
known candidates and known EFE terms through the real messages."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
from conftest import wait_alive

from aifnav import protocol, transport
from aifnav.method import resolve
from aifnav.models import efe
from services.selector.overlap import Overlap, OverlapConfig
from services.selector.service import Selector, SelectorConfig

T_F, C = 64, 8


def _img(v=0):
    return protocol.Image.from_array(np.full((24, 32, 3), v, np.uint8), "png")


def _candidates():
    c = np.zeros((C, 2 + T_F, 2), np.float32)
    c[:, 2:, 0] = np.linspace(0.0, 0.3, C)[:, None]  # candidate i drives at v_i
    return c


class StandIns:
    """Policy + world model queryables; extrinsic favours fast candidates, epistemic slow ones."""

    def __init__(self, session):
        self.session = session
        self.efe_requests: list[protocol.EfeRequest] = []
        self.decls = []
        self.wm_method = ""  # the method the stand-in world model says it runs

    def start_policy(self):
        def propose(q):
            try:
                protocol.decode(protocol.ProposeRequest, transport.payload_bytes(q))
            except protocol.ProtocolError as exc:
                q.reply_err(str(exc).encode())
                return
            q.reply(q.key_expr, protocol.ProposeReply(candidates=_candidates(),
                                                      policy_kind="stand-in",
                                                      infer_ms=1.0).encode())
        self.policy = [self.session.declare_queryable(protocol.key_propose(), propose),
                       transport.declare_alive(self.session, "tb4", "policy", "stand-in")]

    def start_worldmodel(self, delay: float = 0.0):
        """``delay``: seconds each EFE reply takes (answered from a timer, not the callback)."""
        def reply(q, req):
            v = req.candidates[:, :, 0].mean(1, keepdims=True)  # (n, 1)
            epi = np.repeat(2.0 - 5 * v, T_F, 1)  # high for slow candidates
            ext = np.repeat(1.0 - 3 * v, T_F, 1)  # low for fast candidates
            q.reply(q.key_expr, protocol.EfeReply(epistemic=epi, extrinsic=ext,
                                                  world_model="stand-in", belief_step=0,
                                                  infer_ms=2.0, method=self.wm_method).encode())
            q.drop()

        def terms(q):
            req = protocol.decode(protocol.EfeRequest, transport.payload_bytes(q))
            self.efe_requests.append(req)
            if delay:
                threading.Timer(delay, reply, (q, req)).start()
            else:
                reply(q, req)
        self.wm = [self.session.declare_queryable(protocol.key_efe(), terms),
                   transport.declare_alive(self.session, "tb4", "worldmodel", "stand-in")]

    def stop_worldmodel(self):
        for d in self.wm:
            d.undeclare()


def _wait(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if (v := pred()):
            return v
        time.sleep(0.05)
    raise AssertionError("timed out")


@pytest.fixture
def net(zenoh_pair):
    a, b, _ = zenoh_pair
    plans = []
    b.declare_subscriber(protocol.key_plan(),
                         lambda s: plans.append(protocol.decode(protocol.Plan,
                                                                s.payload.to_bytes())))
    stand = StandIns(b)
    stand.bridge = transport.declare_alive(b, "tb4", "bridge", "stand-in")
    yield a, b, stand, plans
    stand.bridge.undeclare()


def _up(a, b, sel: Selector) -> None:
    """The selector is on the net: ``b`` sees its token (declared after its subscribers and
    queryables, so ``b``'s puts reach them), and it has the tokens ``a`` sees now."""
    wait_alive(b, protocol.key_alive("tb4", "selector", "*"))
    seen = {protocol.parse_alive(str(r.ok.key_expr))[1]
            for r in a.liveliness().get(protocol.key_alive_any("tb4"), timeout=2.0)
            if r.ok is not None}
    _wait(lambda: all(sel.alive[s] for s in seen & set(sel.alive.kinds)))


def _started(a, b, stand, cfg: SelectorConfig | None = None, scan=None) -> Selector:
    """Policy and world model up, a selector, a goal and the first observation."""
    stand.start_policy()
    stand.start_worldmodel()
    sel = Selector(a, cfg or SelectorConfig()).start()
    _up(a, b, sel)
    b.put(protocol.key_goal(), protocol.Goal(image=_img(5)).encode())
    _obs(b, 0, scan=scan)
    return sel


def _report(b):
    return transport.request(b, protocol.key_selector_plan(), protocol.Ask(),
                             protocol.PlanReport, 3.0)


def _obs(b, step, episode=0, plan_id="", lockstep=True, scan=None):
    """An observation as the bridge sends it: ``plan_id`` is the plan it is playing; by default
    the sim bridge in lockstep, as evaluation runs it (a decision costs the robot no time)."""
    b.put(protocol.key_obs(), protocol.Observation(
        episode=episode, step=step, stamp=0.0, image=_img(step), odom=protocol.Pose2D(
            x=0, y=0, yaw=0), action=(0.1, 0.0), plan_id=plan_id, lockstep=lockstep,
        scan=scan).encode())


@pytest.mark.parametrize("mode, expect", [("full", None), ("only-extrinsic", C - 1),
                                          ("only-epistemic", 0)])
def test_decision_picks_argmin_G_and_publishes_its_first_T_a_steps(net, mode, expect):
    a, b, stand, plans = net
    stand.start_policy()
    stand.start_worldmodel()
    cfg = resolve("paper", overrides={"efe": {"mode": mode}, "sampling": {"M": 2, "N": 3}})
    sel = Selector(a, SelectorConfig(method=cfg)).start()
    try:
        _up(a, b, sel)
        b.put(protocol.key_goal(), protocol.Goal(image=_img(5), name="g").encode())
        _obs(b, 0)
        rep = _wait(lambda: (r := _report(b)).status == "ok" and r)
        v = np.linspace(0.0, 0.3, C)
        G = efe.combine(np.repeat((2 - 5 * v)[:, None], T_F, 1),
                        np.repeat((1 - 3 * v)[:, None], T_F, 1), 0, mode)
        assert rep.chosen == int(np.argmin(G)) == (expect if expect is not None else rep.chosen)
        assert np.allclose(rep.G, G, atol=1e-5)
        # the report names the method it decided by, with its resolved value
        assert rep.method == cfg.label() and rep.mode == mode and not rep.method_mismatch
        assert json.loads(rep.method_json) == cfg.model_dump(mode="json")
        assert rep.precision == pytest.approx(efe.precision(0))
        _wait(lambda: plans)  # the report can come back before the plan's put arrives
        assert plans[0].actions.shape == (32, 2)
        assert np.allclose(plans[0].actions, _candidates()[rep.chosen, 2:34])
        assert rep.timings_ms["total"] > 0 and rep.policy_kind == "stand-in"
        assert stand.efe_requests[0].M == 2 and stand.efe_requests[0].N == 3
        assert stand.efe_requests[0].candidates.shape == (C, T_F, 2)
        # the next decision waits until the plan's 32 steps have come back, and increments n
        for k in range(1, 32):
            _obs(b, k, plan_id=plans[0].plan_id)
        _up(a, b, sel)
        assert len(plans) == 1
        _obs(b, 32, plan_id=plans[0].plan_id)
        rep = _wait(lambda: (r := _report(b)).n == 1 and r)
        assert rep.precision == pytest.approx(efe.precision(1)) and len(plans) == 2
    finally:
        sel.close()


def test_missing_services_publish_no_plan_say_why_and_resume(net):
    a, b, stand, plans = net
    sel = Selector(a, SelectorConfig()).start()
    try:
        _up(a, b, sel)
        _obs(b, 0)
        rep = _wait(lambda: (r := _report(b)).status == "waiting" and r)
        assert "policy service not alive" in rep.reason and "worldmodel" in rep.reason
        stand.start_policy()
        stand.start_worldmodel()
        rep = _wait(lambda: "no goal" in (r := _report(b)).reason and r)
        b.put(protocol.key_goal(), protocol.Goal(image=_img(5)).encode())
        _wait(lambda: _report(b).status == "ok")
        assert len(plans) == 1 and not plans[0].plan_id.startswith("stop")
        # the world model vanishes mid-plan: a zero stop plan replaces the running one
        stand.stop_worldmodel()
        _wait(lambda: len(plans) == 2)
        assert plans[1].plan_id.startswith("stop") and not plans[1].actions.any()
        assert "worldmodel service not alive" in _report(b).reason
        stand.start_worldmodel()
        _wait(lambda: _report(b).status == "ok" and len(plans) == 3)
    finally:
        sel.close()


def test_a_service_that_comes_back_is_planned_with_at_once_not_after_retry_s(net):
    """The link or a service back: its liveliness token wakes the waiting selector (plans must
    resume within 2 s of it, issue 10), where a fixed retry_s sleep would hold them back."""
    a, b, stand, plans = net
    sel = Selector(a, SelectorConfig(retry_s=30.0)).start()
    try:
        _up(a, b, sel)
        b.put(protocol.key_goal(), protocol.Goal(image=_img(5)).encode())
        _obs(b, 0)
        _wait(lambda: "policy service not alive" in _report(b).reason)
        time.sleep(0.2)  # asleep in its wait now
        t0 = time.monotonic()
        stand.start_policy()
        stand.start_worldmodel()
        _wait(lambda: plans, timeout=5.0)
        assert time.monotonic() - t0 < 2.0
    finally:
        sel.close()


def test_episode_reset_clears_n_and_drops_old_observations(net):
    a, b, stand, plans = net
    sel = _started(a, b, stand)
    try:
        _wait(lambda: _report(b).status == "ok")
        b.put(protocol.key_episode(), protocol.Episode(episode=3).encode())
        _wait(lambda: _report(b).episode == 3)
        _obs(b, 40, episode=0)  # stale: from the episode left behind
        time.sleep(0.3)
        assert _report(b).status == "idle"
        _obs(b, 0, episode=3)
        rep = _wait(lambda: (r := _report(b)).status == "ok" and r)
        assert rep.n == 0 and rep.episode == 3 and plans[-1].episode == 3
    finally:
        sel.close()


def test_plan_bookkeeping_counts_from_when_the_plan_starts_executing(net):
    """A decision that takes a while (the robot meanwhile streams observations) must not end its
    plan early in the books: losing the world model after the plan's nominal end (decision step
    + T_a) but before its real end (start step + T_a) must still send the stop plan."""
    a, b, stand, plans = net
    sel = _started(a, b, stand)
    try:
        _wait(lambda: len(plans) == 1)
        decided_at = 0
        for k in range(1, 11):  # the plan reaches the robot 10 steps after the decision began
            _obs(b, k)
        pid = plans[0].plan_id
        start = 10
        for k in range(start + 1, decided_at + 32 + 4):  # past decided_at + 32, not start + 32
            _obs(b, k, plan_id=pid, lockstep=False)
        time.sleep(0.3)
        assert len(plans) == 1  # still running: no new decision
        stand.stop_worldmodel()
        _wait(lambda: len(plans) == 2)
        assert plans[1].plan_id.startswith("stop") and not plans[1].actions.any()
    finally:
        sel.close()


def test_heartbeat_vouches_only_while_the_producers_are_alive(net):
    a, b, stand, plans = net
    beats = []
    b.declare_subscriber(protocol.key_heartbeat(), lambda s: beats.append(
        (time.monotonic(), protocol.decode(protocol.Heartbeat, s.payload.to_bytes()))))
    stand.start_policy()
    stand.start_worldmodel()
    sel = Selector(a, SelectorConfig()).start()
    try:
        time.sleep(0.6)
        assert len(beats) >= 3
        gaps = np.diff([t for t, _ in beats])
        assert gaps.max() < 0.25
        stand.stop_worldmodel()
        time.sleep(0.3)
        t_gone, n = time.monotonic(), len(beats)
        time.sleep(0.5)
        assert all(t < t_gone for t, _ in beats[n:]), "heartbeat went on without a world model"
    finally:
        sel.close()


def test_no_plans_on_observations_of_a_bridge_that_is_gone(net):
    a, b, stand, plans = net
    sel = _started(a, b, stand)
    try:
        _wait(lambda: len(plans) == 1)
        stand.bridge.undeclare()  # the bridge dies; its last observation is all the selector has
        _wait(lambda: "bridge service not alive" in _report(b).reason)
        time.sleep(2.5)  # past start_s: the first plan never started, and still no new plan
        assert [p for p in plans if not p.plan_id.startswith("stop")] == plans[:1]
        stand.bridge = transport.declare_alive(b, "tb4", "bridge", "stand-in")  # restarted
        _obs(b, 0)
        _wait(lambda: len([p for p in plans if not p.plan_id.startswith("stop")]) == 2)
    finally:
        sel.close()


def test_a_restarted_selector_takes_the_goal_from_the_service_holding_it(net):
    a, b, stand, plans = net
    stand.start_policy()
    stand.start_worldmodel()
    held = protocol.Goal(image=_img(9), name="kept", stamp=123.0)
    holder = b.declare_queryable(protocol.key_goal(), lambda q: q.reply(q.key_expr,
                                                                        held.encode()))
    sel = Selector(a, SelectorConfig()).start()  # no goal was ever published to this one
    try:
        _up(a, b, sel)
        _obs(b, 0)
        rep = _wait(lambda: (r := _report(b)).status == "ok" and r)
        assert sel.goal.name == "kept" and rep.plan is not None and len(plans) == 1
    finally:
        sel.close()
        holder.undeclare()


# ---------------------------------------------------------------- planning while driving (#12)


def test_the_lead_covers_a_high_quantile_of_the_recent_decision_times():
    rule = Overlap(OverlapConfig(quantile=0.9, window=4, margin=0.25, margin_steps=1), dt=0.2,
                   cap=32)
    assert rule.lead(lockstep=False, horizon=64) == 1  # nothing measured yet: the margin alone
    rule.record(0.5, work=64)  # from rest: T_F = 64 steps imagined, no prefix
    # one time of a window of 4: the margin 4 x 0.25. L = 7 steps ahead imagines 64 + 7 steps:
    # 0.5 * 71 / 64 * 2 = 1.11 s -> 6 steps, + 1
    assert rule.margin() == pytest.approx(1.0)
    assert rule.expected_s(71) == pytest.approx(0.5 * 71 / 64)
    assert rule.lead(lockstep=False, horizon=64) == 7
    assert 7 * 0.2 >= 2.0 * rule.expected_s(64 + 7)  # covers the decision it starts
    for k in range(3):
        rule.record(0.6, work=64 + 8)  # decisions made ahead imagine the prefix too
        assert rule.margin() == pytest.approx(0.25 * 4 / (k + 2))  # narrower as they come
    q = float(np.quantile([0.5 * 64 / 64, 0.6 * 64 / 72, 0.6 * 64 / 72, 0.6 * 64 / 72], 0.9))
    assert rule.expected_s(64) == pytest.approx(q)
    lead = rule.lead(lockstep=False, horizon=64)
    assert lead == math.ceil(rule.expected_s(64 + lead) * 1.25 / 0.2) + 1  # a fixed point
    assert lead - 1 < math.ceil(rule.expected_s(64 + lead - 1) * 1.25 / 0.2) + 1  # the least
    rule.record(0.3, work=64)  # the 0.5 s leaves the window of 4
    assert rule.expected_s(64) == pytest.approx(float(np.quantile(
        [0.6 * 64 / 72] * 3 + [0.3], 0.9)))
    assert rule.lead(lockstep=True, horizon=64) == 0  # a decision costs no robot time
    rule.record(20.0, work=64)  # longer than a whole plan: decide as soon as a plan starts
    assert rule.lead(lockstep=False, horizon=64) == 32
    fixed = Overlap(OverlapConfig(), dt=0.2, fixed=6)
    fixed.record(5.0)
    assert fixed.lead(lockstep=False) == fixed.lead(lockstep=True) == 6


@pytest.mark.parametrize("lockstep", [False, True], ids=["realtime", "lockstep"])
def test_the_next_decision_starts_early_enough_and_imagines_the_rest_of_the_plan(net, lockstep):
    """With decisions of ~0.4 s on a running clock, the next decision starts L steps before the
    running plan ends, L * dt covering the decision time seen; its EFE prefix is exactly the plan's
    remaining L steps, and its plan is sent to follow the running one. The queued plan is not
    taken for lost while the running one plays on. In lockstep L = 0: the old exact behaviour."""
    a, b, stand, plans = net
    stand.start_policy()
    stand.start_worldmodel(delay=0.4)
    sel = Selector(a, SelectorConfig()).start()
    try:
        _up(a, b, sel)
        b.put(protocol.key_goal(), protocol.Goal(image=_img(5)).encode())
        _obs(b, 0, lockstep=lockstep)
        _wait(lambda: len(plans) == 1)
        first = plans[0]
        assert first.after == "" and stand.efe_requests[0].prefix is None
        took, work = sel.overlap.times[-1]
        assert took >= 0.4 and work == T_F
        lead = sel.lead(lockstep)
        if lockstep:
            assert lead == 0
        else:  # with its prefix the next decision imagines T_F + lead steps
            margin = 1 + sel.overlap.margin()  # one decision seen: the widest margin
            assert margin == pytest.approx(1 + sel.overlap.cfg.margin * sel.overlap.cfg.window)
            assert lead == (math.ceil(took * (T_F + lead) / T_F * margin / 0.2)
                            + sel.overlap.cfg.margin_steps)
            assert lead * 0.2 >= took * (T_F + lead) / T_F
        for k in (1, 2, 3):  # the plan reaches the robot 3 steps after its decision began
            _obs(b, k, lockstep=lockstep)
        start, end = 3, 3 + 32
        for k in range(start + 1, end - lead):
            _obs(b, k, plan_id=first.plan_id, lockstep=lockstep)
        time.sleep(0.5)
        assert len(stand.efe_requests) == 1  # one step too many left: not due yet
        t_due = time.monotonic()
        _obs(b, end - lead, plan_id=first.plan_id, lockstep=lockstep)
        _wait(lambda: len(plans) == 2)
        t_plan = time.monotonic()
        req = stand.efe_requests[1]
        assert req.min_belief_step == end - lead
        if lockstep:
            assert req.prefix is None and plans[1].after == ""
            return
        # the prefix is the rest of the running plan: a_{end-L} ... a_{end-1}
        assert req.prefix.shape == (lead, 2)
        assert np.array_equal(req.prefix, first.actions[32 - lead:])
        assert plans[1].after == first.plan_id
        assert t_plan - t_due < lead * 0.2  # sent before the running plan's steps ran out
        assert _report(b).timings_ms["ahead"] == pytest.approx(lead * 200)
        # the running plan plays on (slower than start_s in all): the queued plan is not lost
        for k in range(end - lead + 1, end + 1):
            _obs(b, k, plan_id=first.plan_id, lockstep=lockstep)
            time.sleep(2.5 / lead)
        assert len(plans) == 2 and _report(b).status == "ok"
        # it starts where the running plan ended; the next decision counts from there
        _obs(b, end + 1, plan_id=plans[1].plan_id, lockstep=lockstep)
        _wait(lambda: sel.outstanding.start == end)
        assert sel.outstanding.ends() == end + 32
    finally:
        sel.close()


def test_a_queued_plan_whose_running_plan_was_dropped_is_planned_again_at_once(net):
    """The bridge drops its queue with the plan it drops (the dead-man): the selector does not
    wait ``start_s`` for a queued plan that can no longer start."""
    a, b, stand, plans = net
    sel = _started(a, b, stand)
    try:
        _wait(lambda: len(plans) == 1)
        first = plans[0]
        lead = sel.lead(lockstep=False)
        for k in range(1, 33 - lead):  # the plan starts at once, at step 0
            _obs(b, k, plan_id=first.plan_id, lockstep=False)
        _wait(lambda: len(plans) == 2)
        assert plans[1].after == first.plan_id
        t_cut = time.monotonic()
        _obs(b, 33 - lead, lockstep=False)  # no plan step ran: the bridge dropped both
        _wait(lambda: len(plans) == 3)
        assert time.monotonic() - t_cut < sel.cfg.start_s
        # a fault's cut, the robot where it stopped: the rest of the running plan goes on at
        # once (services/selector/resume.py), and the next decision follows it as usual
        assert plans[2].after == "" and len(stand.efe_requests) == 2
        assert np.array_equal(plans[2].actions, first.actions[32 - lead:])
        _obs(b, 34 - lead, plan_id=plans[2].plan_id, lockstep=False)  # it plays
        _wait(lambda: len(plans) == 4 and len(stand.efe_requests) == 3)
    finally:
        sel.close()


def test_the_plan_length_is_an_option_within_the_candidates():
    import argparse

    from aifnav.method_cli import method_from_args
    from services.selector.service import add_args

    parser = argparse.ArgumentParser()
    add_args(parser)
    assert method_from_args(parser.parse_args([])).planning.execute == 32
    cfg = method_from_args(parser.parse_args(["--planning.execute", "16"]))
    assert Selector.__name__ and SelectorConfig(method=cfg).method.planning.execute == 16
    for bad in ("0", "65"):
        with pytest.raises(SystemExit, match="planning.execute"):
            method_from_args(parser.parse_args(["--planning.execute", bad]))


def test_a_world_model_under_another_method_is_named_in_the_report(net):
    a, b, stand, plans = net
    stand.wm_method = "outcome-strict@0123abcd"
    sel = _started(a, b, stand)
    try:
        rep = _wait(lambda: (r := _report(b)).status == "ok" and r)
        assert rep.method == resolve().label()
        assert rep.method_mismatch == {"worldmodel": "outcome-strict@0123abcd"}
    finally:
        sel.close()


@pytest.mark.parametrize("name", ["outcome", "paper"])
def test_a_plan_that_bumps_is_over_when_the_method_stops_on_bump(net, name):
    a, b, stand, plans = net
    cfg = resolve(name)
    sel = _started(a, b, stand, SelectorConfig(method=cfg))
    try:
        first = _wait(lambda: plans and plans[0])
        assert first.stop_on_bump == cfg.planning.stop_on_bump
        _obs(b, 1, plan_id=first.plan_id)
        _obs(b, 2, plan_id=first.plan_id)
        time.sleep(0.3)
        assert len(plans) == 1  # two of its 32 steps ran: not due yet
        b.put(protocol.key_obs(), protocol.Observation(
            episode=0, step=3, stamp=0.0, image=_img(3), odom=protocol.Pose2D(x=0, y=0, yaw=0),
            action=(0.1, 0.0), plan_id=first.plan_id, lockstep=True, collision=True).encode())
        if cfg.planning.stop_on_bump:  # planned again from the bump, replacing, not queued
            second = _wait(lambda: len(plans) > 1 and plans[1])
            assert second.after == "" and _report(b).step == 3
        else:  # the paper's plan runs its T_a steps whatever it hits
            time.sleep(0.5)
            assert len(plans) == 1
    finally:
        sel.close()


def _scan_wall_ahead(x: float) -> protocol.Scan:
    """A 360-beam scan of a wall ``x`` m ahead and nothing else."""
    a = -math.pi + 2 * math.pi * np.arange(360) / 360
    r = np.where(np.cos(a) > 1e-6, x / np.maximum(np.cos(a), 1e-6), np.inf)
    r = np.where(r <= 12.0, r, np.inf).astype(np.float32)
    return protocol.Scan(angle_min=-math.pi, angle_increment=2 * math.pi / 360, range_min=0.15,
                         range_max=12.0, ranges=r)


@pytest.mark.parametrize("name", ["outcome-range", "outcome"])
def test_the_range_term_enters_g_from_the_latest_scan_when_the_method_says(net, name):
    a, b, stand, plans = net
    cfg = resolve(name)
    sel = _started(a, b, stand, SelectorConfig(method=cfg), scan=_scan_wall_ahead(0.6))
    try:
        rep = _wait(lambda: (r := _report(b)).status == "ok" and r)
        v = np.linspace(0.0, 0.3, C)
        G = efe.combine(np.repeat((2 - 5 * v)[:, None], T_F, 1),
                        np.repeat((1 - 3 * v)[:, None], T_F, 1), 0, "full")
        if cfg.range.enabled:  # standing still keeps its clearance; driving at the wall pays
            r = rep.range.mean(1)
            assert rep.range.shape == (C, T_F) and r[0] < 1e-3 and (r[1:] > 1.0).all()
            assert np.allclose(rep.G, G + rep.range.mean(1), atol=1e-4)
            assert rep.chosen == int(np.argmin(G + rep.range.mean(1)))
        else:
            assert rep.range is None and np.allclose(rep.G, G, atol=1e-5)
    finally:
        sel.close()


def test_turn_candidates_join_the_proposals_and_win_where_g_says(net):
    """A wall 0.35 m ahead: every proposal drives at it (the range term makes them pay), the one
    escape turns about and drives away; the world model scores all of them, the report holds
    them all, and the plan is the escape's."""
    a, b, stand, plans = net
    cfg = resolve("outcome-range", overrides={"efe": {"mode": "only-extrinsic"},
                                              "sampling": {"turns": [180.0]}})
    sel = _started(a, b, stand, SelectorConfig(method=cfg), scan=_scan_wall_ahead(0.35))
    try:
        rep = _wait(lambda: (r := _report(b)).status == "ok" and r)
        (req,) = stand.efe_requests
        assert req.candidates.shape == (C + 1, T_F, 2)
        assert rep.candidates.shape == (C + 1, 2 + T_F, 2) and rep.G.shape == (C + 1,)
        assert np.allclose(rep.candidates[C, :2], [[0.0, 0.0], [0.1, 0.0]])  # the past
        assert rep.chosen == C and (rep.range[C] < 1e-2).all()
        plan = _wait(lambda: plans and plans[-1])
        assert np.allclose(plan.actions, req.candidates[C, :cfg.planning.execute])
        assert plan.actions[0, 0] == 0.0 and plan.actions[0, 1] > 0.0  # it turns first
    finally:
        sel.close()


def test_a_plan_the_collision_monitor_stopped_is_over_at_once(net):
    a, b, stand, plans = net
    sel = _started(a, b, stand, SelectorConfig(method=resolve("paper")))
    try:
        first = _wait(lambda: plans and plans[0])
        _obs(b, 1, plan_id=first.plan_id)
        b.put(protocol.key_obs(), protocol.Observation(
            episode=0, step=2, stamp=0.0, image=_img(2), odom=protocol.Pose2D(x=0, y=0, yaw=0),
            action=(0.1, 0.0), plan_id=first.plan_id, lockstep=True,
            monitor="stop: obstacle 0.21 m ahead").encode())
        second = _wait(lambda: len(plans) > 1 and plans[1], timeout=3.0)  # not after stall_s
        assert second.after == ""
        # the report of the decision made there says why (aifnav plan, the view)
        rep = _wait(lambda: (r := _report(b)).n == 1 and r.status == "ok" and r)
        assert rep.monitor == "stop: obstacle 0.21 m ahead"
    finally:
        sel.close()

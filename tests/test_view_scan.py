"""The LiDAR scan and the collision monitor in the Foxglove view (issue 22, Foxglove and MCAP):
``/scan`` and ``/monitor/zones`` recorded as MCAP and read back with the ``mcap`` reader, and the
monitor's verdict on the plan report."""

from __future__ import annotations

import math
import time

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from aifnav import protocol, proximity
from aifnav.view import scan as S
from aifnav.view.channels import TOPICS, View, efe_row
from aifnav.view.replay import read_mcap, render, scan_xy
from services.client.plan import report_json, report_text
from services.robot_bridge import monitor as M

DEG = math.pi / 180
STOPPED = "stop: obstacle 0.05 m right"


def _ranges() -> np.ndarray:
    """12 ranges at 30°: returns, no return (+inf) and too close (-inf), REP 117."""
    r = np.linspace(0.4, 2.6, 12).astype(np.float32)
    r[[1, 7]] = np.inf
    r[[4, 10]] = -np.inf
    return r


def _scan(stamp: float) -> protocol.Scan:
    return protocol.Scan(angle_min=-math.pi, angle_increment=30 * DEG, range_min=0.15,
                         range_max=12.0, ranges=_ranges(), origin=(-0.04, 0.01), stamp=stamp)


IR = (15, 15, 700, 699, 15, 15, -1)  # the front-left pair read a surface 6 cm off; one unsent


def _obs(k: int, t0: float, scan: bool = True, monitor: str = "") -> protocol.Observation:
    t = t0 + 0.2 * k
    image = protocol.Image.from_array(np.full((24, 32, 3), 40 * k, np.uint8), "jpeg")
    return protocol.Observation(episode=2, step=k, stamp=t, image=image,
                                odom=protocol.Pose2D(x=0.1 * k, y=0.0, yaw=0.2 * k),
                                scan=_scan(t - 0.05) if scan else None, monitor=monitor,
                                proximity=protocol.Proximity(values=IR, stamp=t) if scan else None)


def _seconds(ts) -> float:
    return ts.seconds + ts.nanos * 1e-9


def _radius(line) -> float:
    return float(np.mean([math.hypot(p.x, p.y) for p in line.points]))


@pytest.fixture
def recording(tmp_path):
    """Four steps: a scan and a stop, a scan that passed, no LiDAR at all, no scan (a stop)."""
    t0 = time.time()
    obs = [_obs(0, t0, monitor=STOPPED), _obs(1, t0), _obs(2, t0, scan=False),
           _obs(3, t0, scan=False, monitor="stop: no scan (max 0.5 s)")]
    view = View()
    view.record(tmp_path / "scan.mcap")
    for o in obs:
        view.on_obs(o)
    view.close()
    assert view.counts["scan"] == 2 and view.counts["zones"] == 3 and view.counts["ir"] == 2
    return tmp_path / "scan.mcap", obs


def test_the_scan_is_a_foxglove_laser_scan_in_the_base_frame(recording):
    path, obs = recording
    with open(path, "rb") as fh:  # the mcap library itself: schema and encoding as the app sees
        chans = {c.topic: c for c in make_reader(fh).get_summary().channels.values()}
        fh.seek(0)
        schemas = make_reader(fh).get_summary().schemas
    assert chans[TOPICS["scan"]].message_encoding == "protobuf"
    assert schemas[chans[TOPICS["scan"]].schema_id].name == "foxglove.LaserScan"
    assert schemas[chans[TOPICS["zones"]].schema_id].name == "foxglove.SceneUpdate"
    rec = read_mcap(path)
    scans = rec[TOPICS["scan"]]
    assert [r.log_time for r in scans] == [round(o.stamp * 1e9) for o in obs[:2]]
    msg = scans[0].message
    assert msg.frame_id == "base_link" and list(msg.intensities) == []
    # the ranges as sent, +inf and -inf included (float32 → float64 is exact)
    assert np.array_equal(np.asarray(msg.ranges), _ranges().astype(np.float64))
    assert np.isposinf(msg.ranges[1]) and np.isneginf(msg.ranges[4])
    assert msg.start_angle == pytest.approx(-math.pi)
    assert msg.end_angle == pytest.approx(-math.pi + 11 * 30 * DEG)
    p, q = msg.pose.position, msg.pose.orientation
    assert (p.x, p.y, p.z) == pytest.approx((-0.04, 0.01, 0.0)) and q.w == pytest.approx(1.0)
    # stamped with the observation (the /tf of its step), not the scan's own header
    assert _seconds(msg.timestamp) == pytest.approx(obs[0].stamp, abs=1e-6)
    # its finite returns, placed as the monitor places them
    want = M.scan_points(obs[0].scan)
    assert np.allclose(scan_xy(msg), want, atol=1e-6)


def test_the_ir_sensors_are_rays_to_their_returns(recording):
    path, obs = recording
    rays = [r.message.entities[0] for r in read_mcap(path)[TOPICS["ir"]]]
    assert len(rays) == 2 and rays[0].frame_id == "base_link" and rays[0].frame_locked
    assert {kv.key: kv.value for kv in rays[0].metadata} == dict(
        zip(proximity.NAMES, map(str, IR), strict=True))
    ends = np.array([[ln.points[1].x, ln.points[1].y] for ln in rays[0].lines
                     if ln.color.a == 1.0])  # the two that read something
    assert np.allclose(ends, proximity.points(np.array(IR)), atol=1e-6)  # as the monitor reads
    assert all(ln.points[0].z == pytest.approx(proximity.HEIGHT) for ln in rays[0].lines)


def test_the_zones_ring_the_footprint_in_the_colour_of_the_verdict(recording):
    path, obs = recording
    zones = [r.message.entities[0] for r in read_mcap(path)[TOPICS["zones"]]]
    assert len(zones) == 3  # the step with neither scan nor verdict has none
    meta = [{kv.key: kv.value for kv in z.metadata} for z in zones]
    assert meta == [{"verdict": "stop", "reason": STOPPED}, {"verdict": "pass", "reason": ""},
                    {"verdict": "stop", "reason": obs[3].monitor}]
    assert [z.texts[0].text for z in zones] == [STOPPED, "pass", obs[3].monitor]
    stop, clear = zones[0], zones[1]
    assert stop.frame_id == "base_link" and stop.frame_locked and stop.id == "monitor"
    cfg = M.MonitorConfig()
    footprint, stop_ring, slow_ring = stop.lines
    assert _radius(footprint) == pytest.approx(cfg.radius, rel=1e-6)
    assert _radius(stop_ring) == pytest.approx(cfg.radius + cfg.stop_margin, rel=1e-6)
    assert _radius(slow_ring) == pytest.approx(cfg.radius + cfg.slow_margin, rel=1e-6)
    c = stop_ring.color
    assert (c.r, c.g, c.b, c.a) == pytest.approx((*S.VERDICT_COLORS["stop"], 1.0))
    assert stop_ring.thickness > slow_ring.thickness  # the zone that acted stands out
    green = S.VERDICT_COLORS["pass"]
    assert all((c.color.r, c.color.g, c.color.b) == pytest.approx(green) for c in clear.lines[1:])
    assert _seconds(stop.timestamp) == pytest.approx(obs[0].stamp, abs=1e-6)


def test_the_view_zones_are_the_bridges_monitor_zones():
    cfg, zones = M.MonitorConfig(), S.MonitorZones()
    assert (zones.radius, zones.stop_margin, zones.slow_margin) == (
        cfg.radius, cfg.stop_margin, cfg.slow_margin)
    assert (S.PASS, S.SLOW, S.STOP) == (M.PASS, M.SLOW, M.STOP)
    # the monitor's own reasons read back as its actions
    wall = np.full(360, np.inf, np.float32)
    a = -math.pi + DEG * np.arange(360)
    ahead = np.cos(a) > 0.5
    for clearance, action in ((0.03, M.STOP), (0.12, M.SLOW), (1.0, M.PASS)):
        r = wall.copy()
        r[ahead] = (cfg.radius + clearance) / np.cos(a[ahead])
        v = M.CollisionMonitor(cfg).check((0.3, 0.0), protocol.Scan(
            angle_min=-math.pi, angle_increment=DEG, range_min=0.15, range_max=12.0, ranges=r))
        assert v.action == action and S.verdict_of(v.reason) == action
    with pytest.raises(ValueError, match="stop_margin 0.2, slow_margin 0.1"):
        S.MonitorZones(stop_margin=0.2, slow_margin=0.1)


def test_the_render_draws_the_scan_of_the_decision(recording, tmp_path):
    path, obs = recording
    view = View()
    view.record(tmp_path / "decided.mcap")
    for o in obs[:2]:
        view.on_obs(o)
    assert view.on_report(_report(obs[1].step, monitor=STOPPED))
    view.close()
    rec = read_mcap(tmp_path / "decided.mcap")
    assert "monitor: " + STOPPED in rec[TOPICS["plan"]][0].message.entities[1].texts[0].text
    assert rec[TOPICS["efe"]][0].message["monitor"] == STOPPED
    assert render(tmp_path / "decided.mcap", tmp_path / "decided.png").stat().st_size > 10_000


def _report(step: int = 1, monitor: str = "") -> protocol.PlanReport:
    cand = np.stack([np.full((66, 2), (0.2, w), np.float32) for w in np.linspace(-0.5, 0.5, 4)])
    G = np.asarray([0.3, 0.1, 0.2, 0.4], np.float32)
    return protocol.PlanReport(status="ok", episode=2, n=0, step=step, precision=1.0,
                               candidates=cand, epistemic=np.zeros((4, 64)),
                               extrinsic=np.zeros((4, 64)), G=G, chosen=1, monitor=monitor,
                               plan=protocol.Plan(plan_id="p0", episode=2,
                                                  actions=cand[1, 2:10]))


def test_the_plan_report_carries_the_monitor_verdict():
    rep = _report(monitor=STOPPED)
    back = protocol.decode(protocol.PlanReport, rep.encode())
    assert back.monitor == STOPPED
    assert protocol.decode(protocol.PlanReport, _report().encode()).monitor == ""
    assert report_json(back)["monitor"] == STOPPED  # aifnav plan --json
    assert f"monitor {STOPPED}" in report_text(back).splitlines()
    assert "monitor" not in report_text(_report())
    assert efe_row(back)["monitor"] == STOPPED


@pytest.mark.parametrize("value, why", [
    ("x" * (protocol.MAX_TEXT_CHARS + 1), "at most 512 characters"),
    (3, "valid string"),
    (None, "valid string"),
])
def test_a_bad_monitor_verdict_is_refused_naming_the_field(value, why):
    raw = msgpack.unpackb(_report().encode())
    raw["monitor"] = value
    with pytest.raises(protocol.ProtocolError, match=rf"PlanReport\.monitor: .*{why}"):
        protocol.decode(protocol.PlanReport, msgpack.packb(raw, use_bin_type=True))

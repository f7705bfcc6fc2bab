import msgpack
import numpy as np
import pytest

from aifnav import protocol as P


def _img(seed=0, hw=(24, 32)):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, (*hw, 3), dtype=np.uint8)


def test_keys_are_functions_of_robot_id():
    assert P.key_obs("r2") == "aif/r2/obs"
    assert P.key_plan() == "aif/tb4/plan"
    assert P.key_propose("a") == "aif/a/policy/propose"
    assert P.key_efe("a") == "aif/a/worldmodel/efe"
    assert P.key_selector_plan("a") == "aif/a/selector/plan"
    assert P.key_bridge_reset("a") == "aif/a/bridge/reset"
    assert P.key_bridge_state("a") == "aif/a/bridge/state"
    assert P.key_alive("a", "policy", "gsp") == "aif/a/alive/policy/gsp"
    assert P.parse_alive("aif/a/alive/policy/gsp") == ("a", "policy", "gsp")
    assert P.ros_key("/cmd_vel", "/tb4_1") == "tb4_1/cmd_vel"
    with pytest.raises(P.ProtocolError, match="robot id"):
        P.key_obs("a/b")


def test_png_image_round_trip_is_exact_and_jpeg_is_close():
    rgb = _img()
    png = P.Image.from_array(rgb, "png")
    assert np.array_equal(png.to_array(), rgb)
    smooth = np.tile(np.linspace(0, 255, 32, dtype=np.uint8)[None, :, None], (24, 1, 3))
    jpg = P.Image.from_array(smooth, "jpeg", quality=95)
    assert np.abs(jpg.to_array().astype(int) - smooth).mean() < 3


@pytest.mark.parametrize("msg", [
    P.Plan(plan_id="p1", episode=3, actions=np.ones((32, 2)), dt=0.2),
    P.Observation(step=4, stamp=1.5, image=P.Image.from_array(_img(), "png"),
                  odom=P.Pose2D(x=1, y=2, yaw=0.5), action=(0.1, -0.2), collision=True),
    P.Goal(image=P.Image.from_array(_img(1), "png"), name="pattern 7"),
    P.Episode(episode=2),
    P.ProposeRequest(images=[P.Image.from_array(_img(i), "png") for i in range(2)],
                     past_actions=np.zeros((2, 2)), n=3, seed=7),
    P.ProposeReply(candidates=np.random.rand(8, 66, 2), policy_kind="diffusion", infer_ms=3.0),
    P.EfeRequest(candidates=np.random.rand(8, 64, 2), M=2, N=3),
    P.EfeReply(epistemic=np.random.rand(8, 64), extrinsic=np.random.rand(8, 64),
               world_model="mtrssm", belief_step=10, infer_ms=1.0),
    P.PlanReport(status="waiting", reason="no policy service"),
    P.BridgeResetRequest(pose=P.Pose2D(x=1, y=1, yaw=0)),
    P.BridgeState(backend="sim", step=1, collisions=0, plan_active=False),
])
def test_every_message_round_trips(msg):
    back = P.decode(type(msg), msg.encode())
    for name in type(msg).model_fields:
        a, b = getattr(msg, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), name
        else:
            assert a == b, name
    assert back.schema_version == P.SCHEMA_VERSION


def test_arrays_travel_as_dtype_shape_bytes():
    raw = msgpack.unpackb(P.Plan(plan_id="x", actions=np.zeros((3, 2))).encode())
    dtype, shape, data = raw["actions"]["__nd__"]
    assert dtype == "<f4" and shape == [3, 2] and len(data) == 24


@pytest.mark.parametrize("payload, field", [
    (b"", "empty payload"),
    (b"\xc1\xc1", "not msgpack"),
    (msgpack.packb([1, 2]), "expected a map"),
    (msgpack.packb({"plan_id": 5, "actions": [[0, 0]]}), "plan_id"),
    (msgpack.packb({"plan_id": "a", "actions": [[0, 0, 0]]}), "actions"),
    (msgpack.packb({"plan_id": "a", "actions": {"__nd__": ["<f4", [3, 2], b"12"]}}), "actions"),
    (msgpack.packb({"plan_id": "a", "actions": {"__nd__": ["|O", [1], b"1234"]}}), "actions"),
    (msgpack.packb({"plan_id": "a", "actions": [[float("nan"), 0]]}), "finite"),
    (msgpack.packb({"plan_id": "a", "actions": [[0, 0]], "dt": -1}), "dt"),
    (msgpack.packb({"plan_id": "a", "actions": [[0, 0]], "bogus": 1}), "bogus"),
    (msgpack.packb({"plan_id": "a", "actions": [[0, 0]], "schema_version": 99}), "schema_version"),
])
def test_malformed_plans_name_the_field(payload, field):
    with pytest.raises(P.ProtocolError, match=field):
        P.decode(P.Plan, payload)


def test_undecodable_image_bytes_name_the_field():
    img = P.Image(encoding="jpeg", shape=(2, 2, 3), data=b"notajpeg")
    with pytest.raises(P.ProtocolError, match="goal.image.data"):
        img.to_array("goal.image")
    bad_shape = P.Image.from_array(_img(), "png").model_copy(update={"shape": (1, 1, 3)})
    with pytest.raises(P.ProtocolError, match="shape"):
        bad_shape.to_array()

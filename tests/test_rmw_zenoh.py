"""rmw_zenoh's names, tokens and attachment against the examples of its design document."""

from __future__ import annotations

import pytest
import xxhash
import zenoh
import zenoh.ext as zx

from aifnav import rmw_zenoh as rz
from aifnav.protocol import ProtocolError

# docs/design.md (ros2/rmw_zenoh), "Topic and Service name mapping to Zenoh key expressions"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
# ... and "Graph Cache": the talker's publisher and the listener's subscription on chatter
TALKER_MP = ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
             f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
LISTENER_MS = ("@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
               f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,")
LISTENER_NN = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"


def test_type_hash_is_rihs01_from_the_type_description():
    assert rz.type_hash("std_msgs/msg/String", "jazzy") == STRING_HASH
    assert rz.type_hash("geometry_msgs/msg/Twist", "humble") == rz.TYPE_HASH_NOT_SUPPORTED
    with pytest.raises(ValueError, match="not in the jazzy typestore"):
        rz.type_hash("nope_msgs/msg/Nope", "jazzy")


@pytest.mark.parametrize("domain, topic, ns, want", [
    (0, "chatter", "", f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"),
    (0, "chatter", "/robot1", f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"),
])
def test_topic_keys_match_the_design_examples(domain, topic, ns, want):
    name = rz.fully_qualified(topic, ns)
    assert rz.topic_key(domain, name, "std_msgs/msg/String", STRING_HASH) == want


@pytest.mark.parametrize("token, kind, node, entity_id, depth", [
    (TALKER_MP, "MP", "talker", 10, 7), (LISTENER_MS, "MS", "listener", 10, 10)])
def test_endpoint_tokens_are_rebuilt_exactly(token, kind, node, entity_id, depth):
    zid = token.split("/")[2]
    built = rz.Entity(2, zid, 0, entity_id, kind, node_name=node, topic="/chatter",
                      msgtype="std_msgs/msg/String", type_hash=STRING_HASH,
                      qos=rz.Qos(depth=depth).keyexpr())
    assert built.token() == token
    assert rz.parse_token(token) == built


def test_node_token_and_namespaces_are_mangled():
    node = rz.Entity(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 0, "NN", node_name="listener")
    assert node.token() == LISTENER_NN and rz.parse_token(LISTENER_NN) == node
    ns = rz.node_namespace("tb4")
    sub = rz.Entity(0, "ab12", 0, 3, "MS", ns, "aifnav_bridge", topic=rz.fully_qualified(
        "oakd/rgb/preview/image_raw", "tb4"), msgtype="sensor_msgs/msg/Image",
        type_hash=rz.TYPE_HASH_NOT_SUPPORTED, qos=rz.SENSOR_QOS.keyexpr())
    assert sub.token() == ("@ros2_lv/0/ab12/0/3/MS/%/%tb4/aifnav_bridge/%tb4%oakd%rgb%preview%"
                           "image_raw/sensor_msgs::msg::dds_::Image_/TypeHashNotSupported/"
                           "2::,5:,:,:,,")


def test_qos_fields_are_empty_at_rmw_zenoh_defaults():
    assert rz.Qos().keyexpr() == "::,:,:,:,,"
    assert rz.Qos(reliability=rz.BEST_EFFORT, durability=rz.TRANSIENT_LOCAL, history=rz.KEEP_ALL,
                  depth=1).keyexpr() == "2:1:2,1:,:,:,,"


def test_gid_is_xxh3_128_of_the_token_low_then_high():
    e = rz.parse_token(TALKER_MP)
    v = xxhash.xxh3_128_intdigest(TALKER_MP.encode())
    want = (v & (2**64 - 1)).to_bytes(8, "little") + (v >> 64).to_bytes(8, "little")
    assert e.gid() == want and len(want) == rz.GID_SIZE


def test_attachment_is_zenoh_ext_serialization_of_seq_stamp_gid():
    gid = bytes(range(16))
    att = rz.Attachment(7, 1_700_000_000_123_456_789, gid)
    raw = att.encode()
    assert len(raw) == rz.ATTACHMENT_SIZE == 33
    # design.md "Publishers": 8 B seq LE, 8 B stamp LE, 1 B gid length (16), 16 B gid
    assert raw[:8] == (7).to_bytes(8, "little") and raw[16] == 16 and raw[17:] == gid
    theirs = zx.z_serialize((zx.Int64(7), zx.Int64(1_700_000_000_123_456_789),
                           [zx.UInt8(b) for b in gid]))
    assert theirs.to_bytes() == raw
    assert zx.z_deserialize(tuple[zx.Int64, zx.Int64, list[zx.UInt8]], zenoh.ZBytes(raw)) == (
        7, 1_700_000_000_123_456_789, list(gid))
    assert rz.Attachment.decode(raw) == att


@pytest.mark.parametrize("raw, field", [
    (b"", "attachment"), (b"\x01" * 10, "attachment"),
    ((1).to_bytes(8, "little") * 2 + b"\x18" + bytes(24), "source_gid"),
    ((1).to_bytes(8, "little") * 2 + b"\x10" + bytes(15), "source_gid")])
def test_malformed_attachments_name_the_field(raw, field):
    with pytest.raises(ProtocolError, match=field):
        rz.Attachment.decode(raw)


@pytest.mark.parametrize("key, match", [
    ("aif/tb4/alive/x/y", "liveliness token"),
    ("@ros2_lv/0/ab/0/1/XX/%/%/n", "entity_kind"),
    ("@ros2_lv/zero/ab/0/1/NN/%/%/n", "integers"),
    ("@ros2_lv/0/ab/0/1/MP/%/%/n/%t/std_msgs::msg::dds_::String_", "13 parts"),
    (TALKER_MP.replace(STRING_HASH, "RIHS01_xyz"), "type_hash"),
    (TALKER_MP.replace("std_msgs::msg::dds_::String_", "std_msgs::String"), "type_name"),
])
def test_malformed_tokens_name_the_field(key, match):
    with pytest.raises(ProtocolError, match=match):
        rz.parse_token(key)


@pytest.mark.parametrize("call, match", [
    (lambda: rz.fully_qualified("cmd vel"), "topic"),
    (lambda: rz.fully_qualified("cmd_vel", "a//b"), "namespace"),
    (lambda: rz.fully_qualified("/"), "must not be empty"),
    (lambda: rz.dds_type_name("Twist"), "package/msg/Name"),
    (lambda: rz.topic_key(233, "/cmd_vel", "geometry_msgs/msg/Twist", "*"), "ROS_DOMAIN_ID"),
    (lambda: rz.Attachment(1, 2, b"short").encode(), "source_gid"),
    (lambda: rz.Attachment(2**63, 2, bytes(16)).encode(), "sequence_number"),
])
def test_bad_arguments_name_the_field_and_value(call, match):
    with pytest.raises(ValueError, match=match):
        call()

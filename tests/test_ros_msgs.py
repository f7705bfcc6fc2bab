"""CDR codecs of aifnav.ros_msgs: golden bytes, round trips on both distros, malformed input."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from aifnav import ros_msgs as rm
from aifnav.protocol import ProtocolError

DISTROS = sorted(rm.DISTROS)


def test_twist_golden_bytes():
    """Byte-exact against the CDR layout ROS 2 puts on the wire (little-endian encapsulation)."""
    want = b"\x00\x01\x00\x00" + struct.pack("<6d", 0.25, 0, 0, 0, 0, -0.5)
    assert rm.encode_twist(0.25, -0.5) == want
    # TwistStamped: Header{Time{int32 sec, uint32 nanosec}, string frame_id}, pad to 8, Twist
    frame = b"base_link\x00"
    head = struct.pack("<iI", 12, 500_000_000) + struct.pack("<I", len(frame)) + frame
    head += b"\x00" * (-len(head) % 8)
    want = b"\x00\x01\x00\x00" + head + struct.pack("<6d", 0.1, 0, 0, 0, 0, 0.2)
    assert rm.encode_twist(0.1, 0.2, stamped=True, stamp=12.5) == want
    assert rm.decode_twist(want, stamped=True) == (0.1, 0.2)


@pytest.mark.parametrize("distro", DISTROS)
def test_round_trips(distro):
    assert rm.decode_twist(rm.encode_twist(0.3, 1.0, distro=distro), distro=distro) == (0.3, 1.0)
    data = rm.encode_twist(-0.1, 0.7, stamped=True, stamp=3.25, distro=distro)
    assert rm.decode_twist(data, stamped=True, distro=distro) == (-0.1, 0.7)
    assert rm.header_stamp(data, rm.TWIST_STAMPED, distro) == 3.25

    rgb = np.random.default_rng(0).integers(0, 256, (7, 9, 3), dtype=np.uint8)
    for enc in ("rgb8", "bgr8"):
        for pad in (0, 5):
            out = rm.decode_image(rm.encode_image(rgb, enc, stamp=1.0, row_padding=pad,
                                                  distro=distro), distro=distro)
            assert out.dtype == np.uint8
            np.testing.assert_array_equal(out, rgb, err_msg=f"{enc} pad {pad}")
    png = rm.encode_compressed_image(rgb, "png", stamp=2.0, distro=distro)
    np.testing.assert_array_equal(rm.decode_compressed_image(png, distro=distro), rgb)

    for yaw in (0.0, 1.0, -2.5, math.pi - 1e-6, -math.pi + 1e-6):
        x, y, got, stamp = rm.decode_odometry(
            rm.encode_odometry(1.5, -2.0, yaw, 0.2, 0.1, stamp=1_700_000_000.123456789,
                               distro=distro), distro=distro)
        assert (x, y) == (1.5, -2.0)
        assert abs(got - yaw) < 1e-9
        assert abs(stamp - 1_700_000_000.123456789) < 1e-6

    types = [rm.BACKUP_LIMIT, rm.BUMP, rm.CLIFF, rm.BUMP, rm.OBJECT_PROXIMITY]
    assert rm.decode_hazards(rm.encode_hazards(types, stamp=4.0, distro=distro),
                             distro=distro) == types
    assert rm.decode_hazards(rm.encode_hazards([], stamp=4.0, distro=distro), distro=distro) == []


def test_jpeg_and_encodings_from_other_drivers():
    rgb = np.zeros((32, 48, 3), np.uint8)
    rgb[:, :24] = (200, 30, 60)
    rgb[:, 24:] = (10, 220, 90)
    out = rm.decode_compressed_image(rm.encode_compressed_image(rgb, "jpeg", stamp=0.0))
    assert out.shape == rgb.shape
    assert np.abs(out[4:-4, 4:20].astype(int) - (200, 30, 60)).max() <= 4  # away from the edge

    # a driver's rgba8 / bgra8 / mono8 images with padded rows, built field by field
    t = rm.typestore().types
    header = t["std_msgs/msg/Header"](stamp=rm.to_time(1.0), frame_id="cam")

    def image(enc, pix):
        h, w = pix.shape[:2]
        rows = pix.reshape(h, -1)
        rows = np.concatenate([rows, np.full((h, 3), 7, np.uint8)], axis=1)
        msg = t[rm.IMAGE](header=header, height=h, width=w, encoding=enc, is_bigendian=0,
                          step=rows.shape[1], data=rows.reshape(-1))
        return bytes(rm.typestore().serialize_cdr(msg, rm.IMAGE))

    rgba = np.concatenate([rgb, np.full((32, 48, 1), 255, np.uint8)], axis=2)
    np.testing.assert_array_equal(rm.decode_image(image("rgba8", rgba)), rgb)
    np.testing.assert_array_equal(rm.decode_image(image("bgra8", rgba[:, :, [2, 1, 0, 3]])), rgb)
    gray = rgb[:, :, 0].copy()
    np.testing.assert_array_equal(rm.decode_image(image("mono8", gray)), np.stack([gray] * 3, 2))
    with pytest.raises(ProtocolError, match=r"sensor_msgs/msg/Image.encoding: unsupported '16UC1'"):
        rm.decode_image(image("16UC1", rgb))


def test_hazard_types_are_registered_with_constants():
    store = rm.typestore("jazzy")
    cls = store.types[rm.HAZARD_DETECTION]
    assert (cls.BACKUP_LIMIT, cls.BUMP, cls.CLIFF, cls.STALL, cls.WHEEL_DROP,
            cls.OBJECT_PROXIMITY) == (0, 1, 2, 3, 4, 5)
    assert rm.HAZARD_DETECTION_VECTOR in store.fielddefs
    assert rm.count_bumps([rm.BUMP, rm.CLIFF, rm.BUMP, rm.BACKUP_LIMIT]) == 2
    assert rm.count_bumps([]) == 0
    with pytest.raises(ValueError, match="distro must be one of"):
        rm.typestore("noetic")


def test_stamps():
    t = rm.to_time(1.9999999999)  # rounds up into the next second
    assert (t.sec, t.nanosec) == (2, 0)
    t = rm.to_time(-0.25)
    assert (t.sec, t.nanosec) == (-1, 750_000_000)
    assert rm.from_time(rm.to_time(123.456)) == pytest.approx(123.456, abs=1e-9)
    with pytest.raises(ValueError, match="stamp must be finite"):
        rm.to_time(float("nan"))


def _image_msg(**fields) -> bytes:
    t = rm.typestore().types
    base = dict(header=t["std_msgs/msg/Header"](stamp=rm.to_time(0.0), frame_id=""),
                height=4, width=4, encoding="rgb8", is_bigendian=0, step=12,
                data=np.zeros(48, np.uint8))
    base.update(fields)
    return bytes(rm.typestore().serialize_cdr(t[rm.IMAGE](**base), rm.IMAGE))


@pytest.mark.parametrize("decode,data,match", [
    (rm.decode_twist, b"", r"geometry_msgs/msg/Twist: empty payload"),
    (rm.decode_twist, b"\x00\x01\x00\x00\x01\x02", r"geometry_msgs/msg/Twist: malformed CDR"),
    (rm.decode_twist, b"not cdr at all, really", r"geometry_msgs/msg/Twist: malformed CDR"),
    (rm.decode_twist, rm.encode_twist(1, 2, stamped=True, stamp=0.0), r"Twist: malformed CDR"),
    (rm.decode_odometry, rm.encode_twist(1, 2), r"nav_msgs/msg/Odometry: malformed CDR"),
    (rm.decode_image, rm.encode_odometry(0, 0, 0, stamp=0.0)[:60], r"sensor_msgs/msg/Image: "),
    (rm.decode_image, _image_msg(step=8), r"Image.step: 8 is less than width × channels = 12"),
    (rm.decode_image, _image_msg(data=np.zeros(40, np.uint8)),
     r"Image.data: 40 bytes, height × step needs 48"),
    (rm.decode_image, _image_msg(height=0, step=12, data=np.zeros(0, np.uint8)),
     r"height and width must be positive"),
    (rm.decode_compressed_image, rm.encode_compressed_image(
        np.zeros((4, 4, 3), np.uint8), stamp=0.0)[:-30], r"CompressedImage"),
    (rm.decode_hazards, b"\x00\x01\x00\x00" + b"\xff" * 40, r"HazardDetectionVector: malformed"),
])
def test_malformed_bytes_raise_protocol_error(decode, data, match):
    with pytest.raises(ProtocolError, match=match):
        decode(data)


def test_bad_content_is_named():
    t = rm.typestore().types
    odom = rm.typestore().deserialize_cdr(rm.encode_odometry(0, 0, 0, stamp=0.0), rm.ODOMETRY)
    odom.pose.pose.orientation = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=0.0)
    with pytest.raises(ProtocolError, match=r"Odometry.pose.pose.orientation: not a rotation"):
        rm.decode_odometry(bytes(rm.typestore().serialize_cdr(odom, rm.ODOMETRY)))
    msg = t[rm.COMPRESSED_IMAGE](header=odom.header, format="jpeg",
                                 data=np.frombuffer(b"garbage!" * 8, np.uint8))
    with pytest.raises(ProtocolError, match=r"CompressedImage.data: not a decodable image"):
        rm.decode_compressed_image(bytes(rm.typestore().serialize_cdr(msg, rm.COMPRESSED_IMAGE)))
    # a quaternion that is not unit length is normalised, not misread
    odom.pose.pose.orientation = t["geometry_msgs/msg/Quaternion"](
        x=0.0, y=0.0, z=2 * math.sin(0.6), w=2 * math.cos(0.6))
    assert rm.decode_odometry(bytes(rm.typestore().serialize_cdr(odom, rm.ODOMETRY)))[2] == \
        pytest.approx(1.2)
    with pytest.raises(ValueError, match=r"encoding must be 'rgb8' or 'bgr8', got 'yuv422'"):
        rm.encode_image(np.zeros((2, 2, 3), np.uint8), "yuv422")
    with pytest.raises(ValueError, match=r"must be \(H, W, 3\) uint8, got \(2, 2\)"):
        rm.encode_image(np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="must fit uint8, got 300"):
        rm.encode_hazards([300])


def test_fit_camera():
    square = np.zeros((250, 250, 3), np.uint8)
    square[:31] = 255  # rows a 3:4 centre crop drops
    stretched = rm.fit_camera(square)
    assert stretched.shape == (240, 320, 3) and stretched[0].min() == 255
    cropped = rm.fit_camera(square, mode="crop")
    assert cropped.shape == (240, 320, 3) and cropped.max() == 0
    wide = np.zeros((100, 400, 3), np.uint8)
    assert rm.fit_camera(wide, (60, 80), "crop").shape == (60, 80, 3)
    with pytest.raises(ValueError, match="'squash'"):
        rm.fit_camera(square, mode="squash")

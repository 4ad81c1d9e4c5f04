"""Xsens MVN network stream codec: datagrams hand-built from the specification's byte layouts."""
from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.conventions import MVN_PARENTS, MVN_SEGMENTS
from core.errors import UsageError
from core.rotations import quat_canonical, quat_multiply, quat_rotate
from core.samples import DeviceMessage, Sample
from devices import mvn
from sim.segment_motion import generate_motion

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
S45 = math.sqrt(0.5)


# ---- datagrams written straight from the spec (2.4.1), independent of the codec's encoders ----
def header(mtype: str, payload: bytes, *, counter: int = 7, dgram: int = 0x80, items: int = 1, tc: int = 1000,
           char: int = 0, body: int = 23, props: int = 0, fingers: int = 0, size: int | None = None) -> bytes:
    return (b"MXTP" + mtype.encode() + struct.pack(">I", counter) + bytes([dgram, items]) + struct.pack(">I", tc)
            + bytes([char, body, props, fingers, 0, 0]) + struct.pack(">H", len(payload) if size is None else size))


def datagram(mtype: str, payload: bytes, **kw) -> bytes:
    return header(mtype, payload, **kw) + payload


def pose02_items(rows) -> bytes:
    return b"".join(struct.pack(">i3f4f", sid, *pos, *q) for sid, pos, q in rows)


def full_pose02(pelvis_cm=(0.0, 0.0, 90.0), scale=1.0) -> bytes:
    rows = [(i + 1, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)) for i in range(23)]
    rows[0] = (1, pelvis_cm, (1.0, 0.0, 0.0, 0.0))
    rows[6] = (7, (0.0, 0.0, 160.0 * scale), (1.0, 0.0, 0.0, 0.0))  # head
    rows[21] = (22, (0.0, 10.0 * scale, 8.0 * scale), (1.0, 0.0, 0.0, 0.0))  # left foot
    return pose02_items(rows)


def decode(*datagrams: bytes, finish: bool = True, **options):
    d = mvn.Decoder(**options)
    items = []
    for dg in datagrams:
        items += d.feed(dg)
    if finish:
        items += d.finish()
    return d, items


def only(items, cls=Sample):
    found = [i for i in items if isinstance(i, cls)]
    assert len(found) == 1, found
    return found[0]


# ---- one type at a time -----------------------------------------------------------------------
def test_type02_positions_from_cm_to_metres_and_quaternion_kept_with_segment_names():
    q = (0.5, 0.5, -0.5, 0.5)
    payload = pose02_items([(1, (12.5, -3.0, 91.0), q), (2, (12.0, -3.0, 101.0), (1, 0, 0, 0))])
    d, items = decode(datagram("02", payload, items=2, tc=1234, counter=42))
    s = only(items)
    assert s.message == "02" and s.sensors == ("Pelvis", "L5") and s.device_id == "char0"
    assert s.counter == 42 and s.device_time_ns == 1_234_000_000
    np.testing.assert_allclose(s.position[0], [0.125, -0.03, 0.91], atol=1e-7)
    np.testing.assert_allclose(s.quaternion[0], q, atol=1e-7)
    assert not d.errors
    line = mvn.to_json(s)
    assert line["t"] == pytest.approx(1.234) and line["seq"] == 42 and line["character"] == 0 and line["type"] == "02"
    assert line["segments"]["Pelvis"]["position"] == pytest.approx([0.125, -0.03, 0.91])


def test_type01_euler_y_up_turns_into_z_up_world_position_and_quaternion():
    # Y-up position (x=10, y=90 up, z=5) cm -> world (x = z_yup, y = x_yup, z = y_yup)
    # rotation 90 deg about Y-up's y (vertical) = 90 deg about world z; 30 deg about Y-up x = about world y
    payload = struct.pack(">i3f3f", 1, 10.0, 90.0, 5.0, 0.0, 90.0, 0.0) + struct.pack(">i3f3f", 2, 0, 0, 0, 30.0, 0, 0)
    _, items = decode(datagram("01", payload, items=2))
    s = only(items)
    np.testing.assert_allclose(s.position[0], [0.05, 0.10, 0.90], atol=1e-7)
    np.testing.assert_allclose(quat_canonical(s.quaternion[0]), [S45, 0, 0, S45], atol=1e-6)
    half = math.radians(15.0)
    np.testing.assert_allclose(quat_canonical(s.quaternion[1]), [math.cos(half), 0, math.sin(half), 0], atol=1e-6)


def test_type01_euler_order_is_x_then_y_then_z_about_fixed_axes():
    # (rx, ry, rz) = (90, 90, 0) with R = Rz Ry Rx: Y-up x first, then Y-up y
    payload = struct.pack(">i3f3f", 1, 0, 0, 0, 90.0, 90.0, 0.0)
    _, items = decode(datagram("01", payload))
    qx_yup_world = np.array([S45, 0, S45, 0])  # Y-up x = world y
    qy_yup_world = np.array([S45, 0, 0, S45])  # Y-up y = world z
    expected = quat_multiply(qy_yup_world, qx_yup_world)
    np.testing.assert_allclose(quat_canonical(only(items).quaternion[0]), quat_canonical(expected), atol=1e-6)


def test_type03_points_are_y_up_and_split_by_256_times_segment_id():
    payload = struct.pack(">i3f", 269, 1.0, 2.0, 3.0) + struct.pack(">i3f", 7 * 256 + 2, 0.0, 170.0, 0.0)
    _, items = decode(datagram("03", payload, items=2))
    msg = only(items, DeviceMessage)
    sacrum, head = msg.content["points"]
    assert (sacrum["id"], sacrum["segment"], sacrum["local_id"]) == (269, "Pelvis", 13)
    assert sacrum["position"] == pytest.approx([0.03, 0.01, 0.02])
    assert head["segment"] == "Head" and head["position"] == pytest.approx([0.0, 0.0, 1.70])
    assert mvn.to_json(msg)["points"][0]["id"] == 269


def test_type03_point_ids_read_as_100x_when_asked():
    _, items = decode(datagram("03", struct.pack(">i3f", 113, 0, 0, 0)), point_id_multiplier=100)
    point = only(items, DeviceMessage).content["points"][0]
    assert (point["segment"], point["local_id"]) == ("Pelvis", 13)


def test_type05_unity_left_handed_y_up_maps_to_world_and_follows_unity_segment_order():
    # Unity: x right, y up, z forward (left-handed). Pelvis at right 10, up 90, forward 20 cm.
    # A +90 deg Unity yaw turns forward (z) to right (x): clockwise from above, -90 deg about world z.
    pelvis = struct.pack(">i3f4f", 1, 10.0, 90.0, 20.0, S45, 0.0, S45, 0.0)
    thigh = struct.pack(">i3f4f", 2, -9.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)  # Unity id 2 = RightUpperLeg
    _, items = decode(datagram("05", pelvis + thigh, items=2))
    s = only(items)
    assert s.sensors == ("Pelvis", "RightUpperLeg")
    np.testing.assert_allclose(s.position[0], [0.20, -0.10, 0.90], atol=1e-7)
    np.testing.assert_allclose(quat_canonical(s.quaternion[0]), [S45, 0, 0, -S45], atol=1e-6)
    np.testing.assert_allclose(s.position[1], [0.0, 0.09, 0.0], atol=1e-7)  # 9 cm to the Unity left = world +y
    assert s.extras["global_segments"] == ("Pelvis",)


def test_type12_meta_data_tags_become_a_dict_in_any_order_with_unknown_tags_kept():
    text = "xmid:00B41234\nname:Lara\ncolor:E96417\nfuture:1\n"
    _, items = decode(datagram("12", text.encode()))
    msg = only(items, DeviceMessage)
    assert msg.content["meta_data"] == {"name": "Lara", "xmid": "00B41234", "color": "E96417", "future": "1"}
    assert mvn.to_json(msg)["meta_data"]["name"] == "Lara"


def mvn_string(text: str) -> bytes:
    raw = text.encode()
    return struct.pack(">i", len(raw)) + raw


def test_type13_scale_segments_then_points_in_metres():
    segs = struct.pack(">I", 2) + mvn_string("Pelvis") + struct.pack(">3f", 0, 0, 93.0) + \
        mvn_string("L5") + struct.pack(">3f", 0, 0, 103.0) + struct.pack(">I", 0)
    points = struct.pack(">I", 0) + struct.pack(">I", 1) + struct.pack(">HH", 1, 13) + mvn_string("pSacrum") + \
        struct.pack(">I3f", 5, -8.0, 0.0, 3.0)
    _, items = decode(datagram("13", segs), datagram("13", points))
    first, second = [i.content["scale"] for i in items]
    assert first["segments"] == [{"name": "Pelvis", "origin": pytest.approx([0, 0, 0.93])},
                                 {"name": "L5", "origin": pytest.approx([0, 0, 1.03])}]
    assert first["points"] == [] and second["segments"] == []
    p = second["points"][0]
    assert (p["segment_id"], p["point_id"], p["name"], p["flags"]) == (1, 13, "pSacrum", 5)
    assert p["position"] == pytest.approx([-0.08, 0.0, 0.03])


def test_type13_with_huge_counts_or_string_lengths_is_counted_not_allocated():
    for payload in (struct.pack(">I", 0xFFFFFFFF), struct.pack(">I", 1) + struct.pack(">i", 2**30) + b"ab",
                    struct.pack(">I", 1) + struct.pack(">i", -5) + b"x" * 16):
        d, items = decode(datagram("13", payload))
        assert items == [] and d.errors["bad_length"] == 1


def test_type20_joint_angles_carry_point_ids_and_radians():
    payload = struct.pack(">ii3f", 256 * 1 + 2, 256 * 2 + 1, 90.0, 0.0, -45.0)
    _, items = decode(datagram("20", payload))
    joint = only(items, DeviceMessage).content["joint_angles"][0]
    assert (joint["parent_segment"], joint["child_segment"]) == ("Pelvis", "L5")
    assert joint["rotation"] == pytest.approx([math.pi / 2, 0.0, -math.pi / 4])


def test_type21_linear_kinematics_in_metres_with_acceleration_as_free_acceleration():
    payload = struct.pack(">i9f", 1, 0.0, 0.0, 90.0, 10.0, 0.0, 0.0, 0.0, 0.0, -50.0)
    s = only(decode(datagram("21", payload))[1])
    np.testing.assert_allclose(s.position, [[0, 0, 0.9]], atol=1e-7)
    np.testing.assert_allclose(s.velocity, [[0.1, 0, 0]], atol=1e-7)
    np.testing.assert_allclose(s.free_acceleration, [[0, 0, -0.5]], atol=1e-7)
    assert "linear_kinematics" in mvn.to_json(s)


def test_type22_angular_kinematics_keep_rad_per_second():
    payload = struct.pack(">i4f3f3f", 5, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 1.0, 2.0, 3.0)
    s = only(decode(datagram("22", payload))[1])
    assert s.sensors == ("T8",)
    np.testing.assert_allclose(s.angular_velocity, [[0.1, 0.2, 0.3]], atol=1e-7)
    np.testing.assert_allclose(s.angular_acceleration, [[1, 2, 3]], atol=1e-7)


def tracker44(sid):
    return struct.pack(">i4f3f3f", sid, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.4, 0.5, -0.7)


def tracker68(sid):
    return struct.pack(">i4f3f3f3f3f", sid, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.0, 0.0, 9.8, 0.01, 0.02, 0.03,
                       0.4, 0.5, -0.7)


def test_type23_44_byte_layout_of_spec_revision_n():
    s = only(decode(datagram("23", tracker44(1) + tracker44(5), items=2))[1])
    assert s.extras["tracker_layout"] == 44 and s.sensors == ("Pelvis", "T8")
    np.testing.assert_allclose(s.free_acceleration[1], [0.1, 0.2, 0.3], atol=1e-7)
    np.testing.assert_allclose(s.magnetic_field[1], [0.4, 0.5, -0.7], atol=1e-7)
    assert s.acceleration is None and s.rate_of_turn is None


def test_type23_68_byte_layout_adds_sensor_acceleration_and_rate_of_turn():
    s = only(decode(datagram("23", tracker68(7), items=1))[1])
    assert s.extras["tracker_layout"] == 68 and s.sensors == ("Head",)
    np.testing.assert_allclose(s.acceleration, [[0, 0, 9.8]], atol=1e-6)
    np.testing.assert_allclose(s.rate_of_turn, [[0.01, 0.02, 0.03]], atol=1e-7)
    np.testing.assert_allclose(s.magnetic_field, [[0.4, 0.5, -0.7]], atol=1e-7)
    assert mvn.to_json(s)["tracker_layout"] == 68


def test_type23_same_payload_size_is_told_apart_by_the_item_count():
    # 17 x 44 = 11 x 68 = 748 bytes
    payload44 = b"".join(tracker44(i + 1) for i in range(17))
    payload68 = b"".join(tracker68(i + 1) for i in range(11))
    assert len(payload44) == len(payload68)
    assert only(decode(datagram("23", payload44, items=17))[1]).extras["tracker_layout"] == 44
    assert only(decode(datagram("23", payload68, items=11))[1]).extras["tracker_layout"] == 68


def test_type24_centre_of_mass_and_type25_time_code():
    _, items = decode(datagram("24", struct.pack(">3f", 1.0, 2.0, 95.0)), datagram("25", b"01:02:03.456"))
    com, tc = items
    assert com.content["center_of_mass"] == pytest.approx([0.01, 0.02, 0.95])
    assert tc.content["time_code"] == {"text": "01:02:03.456", "seconds": pytest.approx(3723.456)}
    assert mvn.to_json(tc)["time_code"]["text"] == "01:02:03.456"


# ---- streams: several datagrams ---------------------------------------------------------------
def split_pose(counter: int, n_parts: int = 3, char: int = 0):
    rows = [(i + 1, (0.0, 0.0, 90.0 + i), (1.0, 0.0, 0.0, 0.0)) for i in range(23)]
    chunks = np.array_split(np.arange(23), n_parts)
    out = []
    for k, idx in enumerate(chunks):
        payload = pose02_items([rows[i] for i in idx])
        flag = 0x80 if k == n_parts - 1 else 0
        out.append(datagram("02", payload, counter=counter, dgram=flag | k, items=len(idx), char=char))
    return out


def test_multi_datagram_sample_is_reassembled_in_order():
    d, items = decode(*split_pose(3))
    s = only(items)
    assert s.sensors == MVN_SEGMENTS
    np.testing.assert_allclose(s.position[:, 2], (90.0 + np.arange(23)) / 100.0, atol=1e-6)
    assert not d.errors


def test_multi_datagram_sample_is_reassembled_when_parts_arrive_out_of_order():
    a, b, c = split_pose(3)
    for order in ((c, a, b), (b, c, a), (c, b, a)):
        d, items = decode(*order)
        assert only(items).sensors == MVN_SEGMENTS and not d.errors


def test_incomplete_sample_is_reported_when_a_newer_sample_supersedes_it():
    a, _, c = split_pose(3)
    d = mvn.Decoder()
    assert d.feed(a) == [] and d.feed(c) == []
    out = []
    for dg in split_pose(4):
        out += d.feed(dg)
    incomplete = [i for i in out if isinstance(i, DeviceMessage)]
    assert len(incomplete) == 1 and incomplete[0].message == "incomplete" and incomplete[0].counter == 3
    assert incomplete[0].content["incomplete"] == {"character": 0, "type": "02", "received": [0, 2], "expected": 3}
    assert only(out).counter == 4
    assert d.errors["incomplete_sample"] == 1
    assert mvn.to_json(incomplete[0])["type"] == "incomplete"


def test_incomplete_sample_is_reported_at_finish_and_never_emitted_as_a_sample():
    d, items = decode(*split_pose(9)[:2])
    assert [i.message for i in items] == ["incomplete"]
    assert items[0].content["incomplete"]["expected"] is None
    assert d.errors["incomplete_sample"] == 1


def test_a_repeated_part_of_a_split_sample_is_counted_once():
    a, b, c = split_pose(3)
    d, items = decode(a, a, b, c)
    assert only(items).sensors == MVN_SEGMENTS and d.errors["duplicate_datagram"] == 1


def test_endless_partial_samples_keep_the_reassembly_buffer_bounded():
    d = mvn.Decoder()
    part = split_pose(0)[0]
    reported = 0
    for counter in range(3 * mvn.MAX_PENDING_SAMPLES):
        for char in range(2):  # two streams, so older samples are not superseded by newer ones alone
            dg = bytearray(part)
            dg[6:10] = struct.pack(">I", counter)
            dg[16] = char
            reported += len(d.feed(bytes(dg)))
        assert len(d._pending) <= mvn.MAX_PENDING_SAMPLES and d._pending_bytes <= mvn.MAX_PENDING_BYTES
    assert reported + len(d.finish()) == 2 * 3 * mvn.MAX_PENDING_SAMPLES


def test_two_characters_interleaved_keep_their_own_device_ids_and_counters():
    dgs = []
    for counter in range(5):
        for char in (0, 1):
            dgs.append(datagram("02", full_pose02(), items=23, counter=counter + 100 * char, char=char))
    d, items = decode(*dgs)
    ids = [s.device_id for s in items]
    assert ids == ["char0", "char1"] * 5
    assert [s.counter for s in items if s.device_id == "char1"] == [100, 101, 102, 103, 104]
    assert d.gaps == 0 and not d.errors
    assert mvn.to_json(items[1])["character"] == 1


def test_device_id_option_prefixes_the_character():
    _, items = decode(datagram("02", full_pose02(), items=23, char=3), device_id="udp:10.0.0.2")
    assert only(items).device_id == "udp:10.0.0.2/char3"


def test_counter_gaps_and_duplicates_are_counted_per_character_and_type():
    dgs = [datagram("02", full_pose02(), items=23, counter=c) for c in (1, 2, 2, 5, 6)]
    dgs += [datagram("24", struct.pack(">3f", 0, 0, 90), counter=c) for c in (1, 2, 3)]  # shares counters with 02
    d, items = decode(*dgs)
    assert [s.counter for s in items if isinstance(s, Sample)] == [1, 2, 5, 6]
    assert d.trackers[(0, "02")].gaps == 1 and d.trackers[(0, "02")].missing == 2
    assert d.trackers[(0, "02")].duplicates == 1 and d.trackers[(0, "24")].gaps == 0
    assert d.gaps == 1 and d.duplicates == 1 and d.missing == 2


# ---- units ------------------------------------------------------------------------------------
def test_position_unit_m_takes_positions_as_metres():
    _, items = decode(datagram("02", full_pose02((0, 0, 0.9), scale=0.01), items=23), position_unit="m")
    assert only(items).position[0, 2] == pytest.approx(0.9)


@pytest.mark.parametrize("scale,pelvis", [(1.0, 90.0), (0.01, 0.9)])
def test_position_unit_auto_decides_cm_or_m_from_the_body_and_sticks(scale, pelvis):
    first = datagram("02", full_pose02((0, 0, pelvis), scale=scale), items=23, counter=1)
    # a later sample that alone would look like the other unit does not change the decision
    later = datagram("02", pose02_items([(1, (0, 0, pelvis), (1, 0, 0, 0))]), items=1, counter=2)
    d, items = decode(first, later, position_unit="auto")
    assert [s.position[0, 2] for s in items] == pytest.approx([0.9, 0.9])
    assert d.position_unit == ("cm" if scale == 1.0 else "m") and items[0].extras["position_unit"] == d.position_unit


def test_position_unit_auto_ignores_positions_that_all_coincide():
    zeros = datagram("02", pose02_items([(i + 1, (0, 0, 0), (1, 0, 0, 0)) for i in range(23)]), items=23, counter=1)
    metres = datagram("02", full_pose02((0, 0, 0.9), scale=0.01), items=23, counter=2)
    d, items = decode(zeros, metres, position_unit="auto")
    assert d.position_unit == "m" and items[1].position[0, 2] == pytest.approx(0.9)


def test_decide_position_unit_rule():
    assert mvn.decide_position_unit([[0, 0, 90], [0, 0, 160]]) == "cm"
    assert mvn.decide_position_unit([[0, 0, 0.9], [0, 0, 1.6]]) == "m"
    assert mvn.decide_position_unit([[0, 0, 0], [0, 0, 0]]) is None
    assert mvn.decide_position_unit([[0, 0, 95.0]]) == "cm"  # one position: its distance from the origin


def test_bad_options_raise_usage_error():
    for options in ({"position_unit": "inch"}, {"point_id_multiplier": 10}, {"euler_sequence": "abc"}):
        with pytest.raises(UsageError):
            mvn.Decoder(**options)


# ---- hostile bytes ----------------------------------------------------------------------------
def test_garbage_truncation_wrong_size_and_unknown_type_are_counted_without_raising():
    good = datagram("02", full_pose02(), items=23)
    cases = {
        "truncated": [good[:10], b""],
        "bad_magic": [b"XXXX02" + good[6:], b"MXTPab" + good[6:]],
        "unknown_type": [datagram("04", b"\x00" * 8), datagram("99", b"")],
        "bad_length": [good[:-5], good + b"\x00", header("02", b"", size=40, items=23) + b"\x00" * 40,
                       datagram("02", full_pose02(), items=22), datagram("25", b"12:00")],
    }
    for kind, dgs in cases.items():
        d, items = decode(*dgs)
        assert items == [] and d.errors[kind] == len(dgs), (kind, d.errors)


def test_nan_inf_and_non_unit_quaternions_drop_the_sample_and_are_counted():
    rows = [(1, (0, 0, 90), (1, 0, 0, 0))]
    nan_pos = pose02_items([(1, (math.nan, 0, 90), (1, 0, 0, 0))])
    inf_q = pose02_items([(1, (0, 0, 90), (math.inf, 0, 0, 0))])
    long_q = pose02_items([(1, (0, 0, 90), (1.5, 0, 0, 0))])
    d, items = decode(datagram("02", nan_pos, counter=1), datagram("02", inf_q, counter=2),
                      datagram("02", long_q, counter=3), datagram("02", pose02_items(rows), counter=4),
                      datagram("24", struct.pack(">3f", math.nan, 0, 0), counter=5),
                      datagram("21", struct.pack(">i9f", 1, *([math.inf] * 9)), counter=6))
    assert [i.counter for i in items] == [4]
    assert d.errors["non_finite"] == 4 and d.errors["non_unit_quaternion"] == 1


def test_a_nan_quaternion_among_valid_segments_drops_the_sample():
    rows = [(1, (0, 0, 90), (1, 0, 0, 0)), (2, (0, 0, 100), (math.nan, 0, 0, 0)), (3, (0, 0, 110), (1, 0, 0, 0))]
    d, items = decode(datagram("02", pose02_items(rows), items=3))
    assert items == [] and d.errors["non_finite"] == 1


def test_a_slightly_denormalised_quaternion_is_renormalised():
    q = np.array([1.0, 0.01, 0.0, 0.0]) * 1.01
    s = only(decode(datagram("02", pose02_items([(1, (0, 0, 90), q)])))[1])
    assert np.linalg.norm(s.quaternion[0]) == pytest.approx(1.0, abs=1e-12)


def assert_clean(items):
    for item in items:
        json.dumps(mvn.to_json(item), allow_nan=False)
        if isinstance(item, Sample):
            for array in item.fields().values():
                assert np.isfinite(array).all()
            if item.quaternion is not None:
                np.testing.assert_allclose(np.linalg.norm(item.quaternion, axis=-1), 1.0, atol=1e-9)


@FUZZ
@given(st.lists(st.binary(max_size=300), max_size=10))
def test_random_bytes_never_raise(chunks):
    prefixed = [b"MXTP" + c if i % 2 else c for i, c in enumerate(chunks)]  # half of them look like MVN
    _, items = decode(*prefixed)
    assert_clean(items)


def _valid_stream():
    motion = generate_motion(0.05, 60.0)
    return [u for _, u in mvn.encode_motion(motion, types=("01", "02", "05", "20", "21", "22", "23", "24", "25"),
                                             max_datagram_size=700)]


VALID = _valid_stream()


@FUZZ
@given(st.data())
def test_bit_flipped_valid_datagrams_never_raise_or_emit_bad_values(data):
    units = list(VALID)
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(units) - 1))
        unit = bytearray(units[i])
        j = data.draw(st.integers(0, len(unit) - 1))
        unit[j] ^= 1 << data.draw(st.integers(0, 7))
        units[i] = bytes(unit)
    _, items = decode(*units, position_unit=data.draw(st.sampled_from(["cm", "m", "auto"])))
    assert_clean(items)


# ---- the encoder against ground-truth motion ---------------------------------------------------
@pytest.fixture(scope="module")
def motion():
    return generate_motion(0.25, 60.0)


def by_message(items, device_id="char0"):
    out = {}
    for item in items:
        if item.device_id == device_id:
            out.setdefault(item.message, []).append(item)
    return out


@pytest.mark.parametrize("unit", ["cm", "m"])
def test_encoded_motion_decodes_back_to_the_ground_truth(motion, unit):
    units = mvn.encode_motion(motion, types=("01", "02", "21", "22", "23"), position_unit=unit, tracker_layout=68,
                              max_datagram_size=700, characters=2)
    d, items = decode(*(u for _, u in units), position_unit="auto")
    assert not d.errors and d.gaps == 0 and d.position_unit == unit
    got = by_message(items)
    assert len(got["02"]) == len(motion.time_s)
    for k in (0, len(motion.time_s) - 1):
        for mtype in ("01", "02", "21", "22", "23"):
            s = got[mtype][k]
            idx = [MVN_SEGMENTS.index(n) for n in s.sensors]
            if s.position is not None:
                np.testing.assert_allclose(s.position, motion.position[k][idx], atol=2e-5)
            if s.quaternion is not None:
                np.testing.assert_allclose(quat_canonical(s.quaternion), quat_canonical(motion.quaternion[k][idx]),
                                           atol=2e-5)
        np.testing.assert_allclose(got["21"][k].velocity, motion.velocity[k], atol=1e-4)
        np.testing.assert_allclose(got["23"][k].acceleration, motion.acceleration[k][[MVN_SEGMENTS.index(n) for n in
                                                                                    mvn.FULL_BODY_TRACKERS]], atol=1e-4)
    second = by_message(items, "char1")["02"][0]
    np.testing.assert_allclose(second.position - got["02"][0].position, np.tile([0, 1.5, 0], (23, 1)), atol=1e-5)


def test_encoded_unity_pose_composes_back_to_the_global_pose(motion):
    units = mvn.encode_motion(motion, types=("05",), character_info=False)
    _, items = decode(*(u for _, u in units))
    s = items[2]
    local_q = {n: s.quaternion[i] for i, n in enumerate(s.sensors)}
    local_p = {n: s.position[i] for i, n in enumerate(s.sensors)}
    glob_q, glob_p = {}, {}
    for j, name in enumerate(MVN_SEGMENTS):  # parents come before children in MVN order
        parent = MVN_PARENTS[j]
        if parent < 0:
            glob_q[name], glob_p[name] = local_q[name], local_p[name]
        else:
            pname = MVN_SEGMENTS[parent]
            glob_q[name] = quat_multiply(glob_q[pname], local_q[name])
            glob_p[name] = glob_p[pname] + quat_rotate(glob_q[pname], local_p[name])
    np.testing.assert_allclose(quat_canonical(np.array([glob_q[n] for n in MVN_SEGMENTS])),
                               quat_canonical(motion.quaternion[2]), atol=2e-5)
    np.testing.assert_allclose(np.array([glob_p[n] for n in MVN_SEGMENTS]), motion.position[2], atol=2e-5)


def test_encoded_stream_starts_with_meta_and_scale_then_poses_at_the_frame_rate(motion):
    units = mvn.encode_motion(motion, rate_hz=240.0)
    types = [u[4:6] for _, u in units]
    assert types[0] == b"12" and types[1] == b"13" and set(types[2:types.index(b"02")]) == {b"13"}
    poses = [(t, u) for t, u in units if u[4:6] == b"02"]
    assert len(poses) == 60 and poses[1][0] - poses[0][0] == pytest.approx(1e9 / 240, abs=1)
    _, items = decode(*(u for _, u in units))
    scale = [i.content["scale"] for i in items if i.message == "13"]
    assert len(scale[0]["segments"]) == 23 and sum(len(s["points"]) for s in scale[1:]) > 23
    assert scale[0]["segments"][0]["origin"][2] == pytest.approx(0.93, abs=1e-6)


def test_splitter_keeps_datagrams_under_the_size_and_flags_only_the_last():
    payload = pose02_items([(i + 1, (0, 0, i), (1, 0, 0, 0)) for i in range(23)])
    parts = mvn.encode_datagrams("02", payload, 23, sample_counter=5, time_code_ms=9, max_datagram_size=300)
    assert all(len(p) <= 300 for p in parts) and len(parts) == 3  # (300 - 24) // 32 = 8 items each
    assert [p[10] for p in parts] == [0, 1, 0x82]
    assert sum(p[11] for p in parts) == 23
    with pytest.raises(UsageError):
        mvn.encode_datagrams("02", payload, 23, sample_counter=5, time_code_ms=9, max_datagram_size=40)


def test_hot_path_sample_equals_one_built_by_the_sample_constructor():
    s = only(decode(datagram("02", full_pose02(), items=23))[1])
    ref = Sample(s.device_kind, s.device_id, s.counter, s.device_time_ns, s.sensors, message=s.message,
                 quaternion=s.quaternion, position=s.position, extras=dict(s.extras))
    for f in ("device_kind", "device_id", "counter", "device_time_ns", "sensors", "message", "contacts",
              "session_time_ns", "extras"):
        assert getattr(s, f) == getattr(ref, f), f
    for name in ref.fields():
        np.testing.assert_array_equal(getattr(s, name), getattr(ref, name))
        assert getattr(s, name).dtype == np.float64 and not getattr(s, name).flags.writeable
    assert set(s.fields()) == set(ref.fields())


def test_module_contract_constants():
    assert mvn.KIND == "xsens-mvn" and mvn.Decoder.FRAMING == "datagram" and mvn.DEFAULT_PORT == 9763
    assert mvn.USB_IDS == ()
    d = mvn.Decoder()
    d.on_connect()
    assert d.outgoing() == [] and d.finish() == [] and d.gaps == 0

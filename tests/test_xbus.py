"""Xsens MTi Xbus codec: framing, MTData2 in every precision and frame, control messages, handshake.

Expectations come from the protocol document (hand-built bytes, the FA FF 30 00 D1 example), from MT
Manager's own decoding of a real MTi-300 recording, from rotations worked out by hand, and from the
ground-truth motion of sim.segment_motion.
"""
from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import cli
from core.errors import UsageError
from core.samples import DeviceMessage, Sample
from devices import xbus
from devices.captures import write_serial
from devices.decoding import decode_capture
from devices.registry import KINDS
from sim.segment_motion import generate_motion

S2 = math.sqrt(0.5)


def frame(mid: int, data: bytes = b"") -> bytes:
    """An Xbus frame built by the spec's rule, independently of the codec's encoder."""
    if len(data) > 254:
        body = bytes([0xFF, mid, 0xFF]) + struct.pack(">H", len(data)) + data
    else:
        body = bytes([0xFF, mid, len(data)]) + data
    return b"\xFA" + body + bytes([(-sum(body)) & 0xFF])


def item(did: int, data: bytes) -> bytes:
    return struct.pack(">HB", did, len(data)) + data


def decode_all(data: bytes, **options) -> tuple[list, xbus.Decoder]:
    dec = xbus.Decoder(**options)
    out = dec.feed(data) + dec.finish()
    return out, dec


def samples(items) -> list[Sample]:
    return [i for i in items if isinstance(i, Sample)]


def assert_sample_valid(sample: Sample) -> None:
    for name, array in sample.fields().items():
        assert np.all(np.isfinite(array)), name
    if sample.quaternion is not None:
        assert abs(np.linalg.norm(sample.quaternion[0]) - 1.0) < 0.02
    json.dumps(xbus.to_json(sample))


def same_rotation(a, b, atol=1e-6) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return bool(np.allclose(a, b, atol=atol) or np.allclose(a, -b, atol=atol))


TYPICAL = (("packet_counter", 7), ("sample_time_fine", 1000), ("quaternion", (1.0, 0.0, 0.0, 0.0)),
           ("acceleration", (0.1, 0.2, 9.8)), ("rate_of_turn", (0.01, -0.02, 0.03)),
           ("magnetic_field", (0.3, 0.5, -0.8)))


def typical_frame(counter: int = 7, ticks: int = 1000) -> bytes:
    items = dict(TYPICAL, packet_counter=counter, sample_time_fine=ticks)
    return xbus.encode_mtdata2(items)


# ---- the real recording --------------------------------------------------------------------------
def load_real(real_data):
    return json.loads((real_data / "xbus_mtmanager_packets.json").read_text())["packets"]


def test_real_mtmanager_packets_decode_to_mtmanager_values(real_data):
    for packet in load_real(real_data):
        out, dec = decode_all(bytes.fromhex(packet["frame_hex"]))
        assert not dec.errors
        (sample,) = samples(out)
        got = xbus.to_json(sample)
        expected = packet["mt_manager_decoded"]
        assert set(expected) <= set(got)
        for key, value in expected.items():
            if isinstance(value, int):
                assert got[key] == value, key
            else:
                # MT Manager prints 8 decimals (or 3-4 significant digits for tiny delta_q parts)
                np.testing.assert_allclose(got[key], value, rtol=1e-6, atol=1e-8, err_msg=key)
        assert got["seq"] == expected["packet_counter"]
        assert got["t"] == pytest.approx(expected["sample_time_fine"] * 1e-4)
        assert_sample_valid(sample)


def test_real_packets_reencode_to_the_recorded_bytes(real_data):
    for packet in load_real(real_data):
        (sample,) = samples(decode_all(bytes.fromhex(packet["frame_hex"]))[0])
        decoded = xbus.to_json(sample)
        items = [(did, decoded[xbus.ITEM_TABLE[did].dtype.name]) for did in sample.extras["data_ids"]]
        assert xbus.encode_mtdata2(items).hex() == bytes.fromhex(packet["frame_hex"]).hex()


def test_real_packets_sample_time_fine_counts_100us_ticks(real_data):
    # packets 1 and 2 are 4 counts apart at 400 Hz, i.e. 10 ms, and 100 ticks apart
    p = load_real(real_data)
    a, b = (samples(decode_all(bytes.fromhex(p[i]["frame_hex"]))[0])[0] for i in (1, 0))
    assert b.device_time_ns - a.device_time_ns == 10_000_000


# ---- framing -------------------------------------------------------------------------------------
def test_spec_example_goto_config_is_fa_ff_30_00_d1():
    assert xbus.go_to_config() == bytes.fromhex("FAFF3000D1")
    (msg,), dec = decode_all(bytes.fromhex("FAFF3000D1"))
    assert isinstance(msg, DeviceMessage) and msg.message == "GoToConfig" and not dec.errors


def test_command_builders_give_the_spec_bytes():
    assert xbus.go_to_measurement() == bytes.fromhex("FAFF1000F1")
    assert xbus.req_device_id() == bytes.fromhex("FAFF0000 01".replace(" ", ""))
    assert xbus.reset() == bytes.fromhex("FAFF4000C1")
    assert xbus.wake_up_ack() == bytes.fromhex("FAFF3F00C2")
    assert xbus.set_baudrate(921600) == bytes.fromhex("FAFF18010ADE")
    assert xbus.set_output_configuration([(0x2010, 400), (0x1020, 0xFFFF)]) == frame(
        0xC0, bytes.fromhex("20100190 1020FFFF"))
    with pytest.raises(UsageError):
        xbus.set_baudrate(12345)


def test_extended_length_frames_encode_and_decode():
    data = bytes(range(256)) * 2  # 512 bytes: needs the extended form
    encoded = xbus.encode_message(0x63, data[:22 * 23])
    assert encoded[:6] == bytes([0xFA, 0xFF, 0x63, 0xFF, 0x01, 0xFA])  # 506 = 0x01FA
    assert encoded == frame(0x63, data[:22 * 23])
    # an MTData2 that only fits an extended frame: 30 acceleration items of 15 bytes
    accs = [(i * 0.5, -i * 0.25, 9.0 + i) for i in range(30)]
    payload = b"".join(item(0x4020, struct.pack(">3f", *a)) for a in accs)
    (sample,), dec = decode_all(frame(0x36, payload))
    assert len(payload) == 450 and not dec.errors
    np.testing.assert_array_equal(sample.acceleration[0], accs[-1])  # the last one wins


def test_extended_length_at_the_2048_byte_maximum_is_accepted_and_above_refused():
    payload = item(0x1020, b"\x00\x05") + item(0x0FF0, bytes(250)) * 8
    payload += item(0x0FF0, bytes(2048 - len(payload) - 3))
    assert len(payload) == 2048
    out, dec = decode_all(frame(0x36, payload))
    assert samples(out)[0].counter == 5 and dec.errors["unknown_data_id"] == 9
    too_long = bytes([0xFA, 0xFF, 0x36, 0xFF, 0x08, 0x01]) + bytes(2050)
    out, dec = decode_all(too_long + typical_frame())
    assert dec.errors["bad_length"] == 1 and len(samples(out)) == 1
    assert xbus.encode_message(0x36) == bytes.fromhex("FAFF3600CB")
    with pytest.raises(UsageError):
        xbus.encode_message(0x36, bytes(2049))


def test_huge_length_field_does_not_stall_the_following_frame():
    dec = xbus.Decoder()
    out = dec.feed(bytes([0xFA, 0xFF, 0x36, 0xFF, 0xFF, 0xFF]) + typical_frame())
    assert len(samples(out)) == 1  # decoded at once, not after 65535 more bytes
    assert dec.errors["bad_length"] == 1 and dec.errors["resync"] == 1


def test_garbage_and_false_preambles_before_and_between_frames_are_skipped():
    f1, f2, f3 = typical_frame(1), typical_frame(2), typical_frame(3)
    stream = (b"\x00\x13\xFA\x00garbage\xFA" + f1 + b"\xFA\xFF\x36\x05" + f2  # false header eats into f2
              + b"\xFA\xFA\xFA" + f3)
    out, dec = decode_all(stream)
    assert [s.counter for s in samples(out)] == [1, 2, 3]
    assert dec.errors["checksum"] == 1  # the false header's "frame" spanning into f2
    assert dec.errors["resync"] == 3  # three runs of skipped bytes


def test_bad_checksum_drops_the_frame_and_the_next_one_decodes():
    bad = bytearray(typical_frame(1))
    bad[-1] ^= 0x01
    out, dec = decode_all(bytes(bad) + typical_frame(2))
    assert [s.counter for s in samples(out)] == [2]
    assert dec.errors["checksum"] == 1


def test_real_frame_inside_a_corrupt_frame_is_not_lost():
    inner = typical_frame(9)
    # a false preamble whose length covers the real frame: after the checksum fails, the search
    # resumes at the next byte and finds the real frame
    stream = bytes([0xFA, 0xFF, 0x01, 0x02]) + inner
    out, dec = decode_all(stream)
    assert [s.counter for s in samples(out)] == [9] and dec.errors["checksum"] == 1


def test_truncated_frame_at_the_end_is_counted_by_finish():
    dec = xbus.Decoder()
    assert samples(dec.feed(typical_frame(1) + typical_frame(2)[:-3])) and not dec.errors
    assert dec.finish() == []
    assert dec.errors["truncated"] == 1


def test_chunked_feeding_byte_by_byte_gives_the_same_samples():
    stream = b"".join(typical_frame(i, 1000 + 25 * i) for i in range(5))
    dec = xbus.Decoder()
    out = [x for b in stream for x in dec.feed(bytes([b]))]
    assert [xbus.to_json(s) for s in out] == [xbus.to_json(s) for s in decode_all(stream)[0]]


# ---- MTData2 values ------------------------------------------------------------------------------
HAND_PRECISIONS = {
    # acceleration (1.5, -2.25, 9.75), worked out by hand for each format
    0x4020: bytes.fromhex("3FC00000 C0100000 411C0000"),  # float32
    0x4021: bytes.fromhex("00180000 FFDC0000 009C0000"),  # 12.20: value * 2^20 as i32
    0x4022: bytes.fromhex("800000000001 C0000000FFFD C00000000009"),  # 16.32: u32 fraction, i16 integer
    0x4023: bytes.fromhex("3FF8000000000000 C002000000000000 4023800000000000"),  # float64
}


@pytest.mark.parametrize("did", sorted(HAND_PRECISIONS))
def test_each_precision_decodes_hand_computed_values(did):
    (sample,), dec = decode_all(frame(0x36, item(did, HAND_PRECISIONS[did])))
    assert not dec.errors
    np.testing.assert_array_equal(sample.acceleration[0], [1.5, -2.25, 9.75])


@pytest.mark.parametrize("did", sorted(HAND_PRECISIONS))
def test_each_precision_encodes_to_the_hand_computed_bytes(did):
    assert xbus.encode_item(did, (1.5, -2.25, 9.75)) == item(did, HAND_PRECISIONS[did])


def test_fp1632_fraction_is_unsigned_and_integer_part_carries_the_sign():
    # -0.5 = integer -1, fraction 0x80000000; the smallest step is 2^-32
    data = bytes.fromhex("80000000FFFF 000000010000 FFFFFFFFFFFF")
    (sample,), _ = decode_all(frame(0x36, item(0x4022, data)))
    np.testing.assert_array_equal(sample.acceleration[0], [-0.5, 2.0 ** -32, -(2.0 ** -32)])


def test_integers_temperature_pressure_status_and_time_fields():
    payload = (item(0x1020, b"\x12\x34") + item(0x1060, b"\x00\x00\x27\x10") + item(0x0810, struct.pack(">f", 37.625))
               + item(0x3010, b"\x00\x01\x86\xDE") + item(0xE020, b"\x00\x40\x00\x03"))
    (sample,), _ = decode_all(frame(0x36, payload))
    assert sample.counter == 0x1234 and sample.device_time_ns == 10_000 * 100_000
    assert sample.extras["temperature"] == 37.625 and sample.extras["baro_pressure"] == 100062
    assert sample.extras["status_word"] == 0x00400003
    j = xbus.to_json(sample)
    assert j == {"t": 1.0, "seq": 0x1234, "packet_counter": 0x1234, "sample_time_fine": 10_000,
                 "temperature": 37.625, "baro_pressure": 100062, "status_word": 0x00400003}


def test_packets_without_counter_or_time_still_decode():
    out, dec = decode_all(frame(0x36, item(0x4020, struct.pack(">3f", 1, 2, 3))) * 2)
    assert [s.counter for s in samples(out)] == [0, 1]
    assert all(s.device_time_ns is None for s in out) and xbus.to_json(out[0])["t"] is None


def test_packet_counter_and_sample_time_fine_unwrap_across_their_wraps():
    counters = [65534, 65535, 0, 1]
    ticks = [2 ** 32 - 50, 2 ** 32 - 25, 0, 25]
    stream = b"".join(typical_frame(c, t) for c, t in zip(counters, ticks))
    out, dec = decode_all(stream)
    assert [s.counter for s in out] == [65534, 65535, 65536, 65537]
    times = [s.device_time_ns for s in out]
    assert np.all(np.diff(times) == 2_500_000)  # 25 ticks of 100 us
    assert dec.gaps == 0


def test_counter_gap_and_duplicate_are_tracked():
    out, dec = decode_all(typical_frame(10) + typical_frame(10) + typical_frame(13))
    assert [s.counter for s in out] == [10, 13]
    assert dec.gaps == 1 and dec.tracker.missing == 2 and dec.tracker.duplicates == 1
    assert (dec.duplicates, dec.stale) == (1, 0)


def test_a_reset_mti_whose_packet_counter_starts_again_is_followed_after_three_packets():
    first = xbus.encode_motion(MOTION, counter_start=5000)[:50]
    again = xbus.encode_motion(MOTION, counter_start=0)[:50]  # the MTi was reset: its counter restarts
    out, dec = decode_all(b"".join(u for _, u in first + again))
    counters = [s.counter for s in samples(out)]
    # the first two of the new numbering are stale (dropped, counted), the third confirms the restart
    assert counters == list(range(5000, 5050)) + list(range(5050, 5098))
    assert dec.errors == {"counter_restart": 1} and (dec.stale, dec.duplicates, dec.gaps) == (2, 0, 0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_dropped_and_counted(bad):
    payload = item(0x1020, b"\x00\x01") + item(0x4020, struct.pack(">3f", 1.0, bad, 3.0)) + \
        item(0x8020, struct.pack(">3f", 0.1, 0.2, 0.3))
    (sample,), dec = decode_all(frame(0x36, payload))
    assert sample.acceleration is None and dec.errors["non_finite"] == 1
    np.testing.assert_allclose(sample.rate_of_turn[0], [0.1, 0.2, 0.3], rtol=1e-7)
    assert "acceleration" not in xbus.to_json(sample)


def test_non_finite_quaternion_and_double_precision_nan_are_dropped():
    payload = item(0x2013, struct.pack(">4d", math.nan, 0, 0, 0)) + item(0x4023, struct.pack(">3d", 1, 2, math.inf))
    (sample,), dec = decode_all(frame(0x36, payload))
    assert sample.quaternion is None and sample.acceleration is None and dec.errors["non_finite"] == 2


def test_non_unit_quaternion_is_dropped_and_a_near_unit_one_renormalised():
    (sample,), dec = decode_all(frame(0x36, item(0x2010, struct.pack(">4f", 0.5, 0, 0, 0))))
    assert sample.quaternion is None and dec.errors["non_unit_quaternion"] == 1
    (sample,), dec = decode_all(frame(0x36, item(0x2010, struct.pack(">4f", 1.01, 0, 0, 0))))
    np.testing.assert_allclose(sample.quaternion[0], [1, 0, 0, 0])
    assert not dec.errors


def test_unknown_data_id_is_skipped_by_its_size():
    payload = item(0x5043, bytes(16)) + item(0x4020, struct.pack(">3f", 1, 2, 3))  # LatLon: not ours
    (sample,), dec = decode_all(frame(0x36, payload))
    assert dec.errors["unknown_data_id"] == 1
    np.testing.assert_array_equal(sample.acceleration[0], [1, 2, 3])


def test_items_not_tiling_the_payload_drop_the_whole_frame_and_a_size_not_matching_its_id_drops_the_item():
    overrun = item(0x1020, b"\x00\x02") + struct.pack(">HB", 0x4020, 40) + bytes(12)
    out, dec = decode_all(frame(0x36, overrun))
    assert samples(out) == [] and dec.errors["bad_length"] == 1
    stray = item(0x1020, b"\x00\x02") + b"\x40\x20"
    out, dec = decode_all(frame(0x36, stray))
    assert samples(out) == [] and dec.errors["bad_length"] == 1
    wrong = item(0x4020, bytes(8)) + item(0x1020, b"\x00\x03")
    (sample,), dec = decode_all(frame(0x36, wrong))
    assert sample.counter == 3 and dec.errors["bad_length"] == 1


# ---- frames: NED and NWU to ENU ------------------------------------------------------------------
# A level sensor with its x axis to the north, z up. In ENU its orientation is 90 deg about z. The
# sensor axes do not change with the earth frame: in NED (x north, y east, z down) its axes are
# x = north = +x_ned, y = west = -y_ned, z = up = -z_ned (180 deg about x); in NWU they coincide.
NORTH_FACING_ENU = (S2, 0.0, 0.0, S2)
NORTH_FACING = {0x2010: (S2, 0.0, 0.0, S2), 0x2014: (0.0, 1.0, 0.0, 0.0), 0x2018: (1.0, 0.0, 0.0, 0.0)}


@pytest.mark.parametrize("did", sorted(NORTH_FACING))
def test_quaternion_in_each_frame_decodes_to_the_enu_orientation(did):
    (sample,), _ = decode_all(frame(0x36, item(did, struct.pack(">4f", *NORTH_FACING[did]))))
    assert same_rotation(sample.quaternion[0], NORTH_FACING_ENU)


def _enu_to(frame_name: str) -> np.ndarray:
    # coordinates of ENU vectors in the other frame, written from the axis definitions
    return {"NED": np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]]),
            "NWU": np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]]), "ENU": np.eye(3)}[frame_name]


@pytest.mark.parametrize("frame_name,code", [("ENU", 0x0), ("NED", 0x4), ("NWU", 0x8)])
def test_rotation_matrix_quaternion_and_euler_agree_with_an_independent_rotation(frame_name, code):
    r_enu = Rotation.from_euler("zyx", [40, -25, 70], degrees=True).as_matrix()  # sensor -> ENU
    r_dev = _enu_to(frame_name) @ r_enu  # sensor -> device frame: columns re-expressed
    q_dev = Rotation.from_matrix(r_dev).as_quat(scalar_first=True)
    yaw, pitch, roll = Rotation.from_matrix(r_dev).as_euler("ZYX", degrees=True)
    payload = (item(0x2023 | code, struct.pack(">9d", *r_dev.T.reshape(9)))  # column-major
               + item(0x2033 | code, struct.pack(">3d", roll, pitch, yaw)))
    (from_matrix,), _ = decode_all(frame(0x36, payload))
    (from_quat,), _ = decode_all(frame(0x36, item(0x2013 | code, struct.pack(">4d", *q_dev))))
    (from_euler,), _ = decode_all(frame(0x36, item(0x2033 | code, struct.pack(">3d", roll, pitch, yaw))))
    q_enu = Rotation.from_matrix(r_enu).as_quat(scalar_first=True)
    for sample in (from_matrix, from_quat, from_euler):
        assert same_rotation(sample.quaternion[0], q_enu)
    np.testing.assert_allclose(from_matrix.extras["rotation_matrix"], r_enu, atol=1e-12)
    e = from_matrix.extras["euler_angles"]
    assert same_rotation(Rotation.from_euler("ZYX", [e[2], e[1], e[0]]).as_quat(scalar_first=True), q_enu)


def test_ned_level_sensor_at_zero_euler_is_upside_down_in_enu():
    # NED Euler (0, 0, 0): sensor x north, z down. In ENU: roll 180 deg, yaw 90 deg.
    (sample,), _ = decode_all(frame(0x36, item(0x2034, struct.pack(">3f", 0, 0, 0))))
    assert same_rotation(sample.quaternion[0], (0.0, S2, S2, 0.0))
    roll, pitch, yaw = sample.extras["euler_angles"]
    assert abs(abs(roll) - math.pi) < 1e-9 and abs(pitch) < 1e-9 and yaw == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("did,vector,enu", [(0x4030, (1, 2, 3), (1, 2, 3)), (0x4034, (1, 2, 3), (2, 1, -3)),
                                            (0x4038, (1, 2, 3), (-2, 1, 3))])
def test_free_acceleration_is_converted_from_the_earth_frame(did, vector, enu):
    # NED (north 1, east 2, down 3) = ENU (2, 1, -3); NWU (north 1, west 2, up 3) = ENU (-2, 1, 3)
    (sample,), _ = decode_all(frame(0x36, item(did, struct.pack(">3f", *vector))))
    np.testing.assert_allclose(sample.free_acceleration[0], enu, atol=1e-12)


def test_sensor_frame_data_with_frame_bits_is_unknown():
    (sample,), dec = decode_all(frame(0x36, item(0x4024, bytes(12)) + item(0x1020, b"\x00\x01")))
    assert sample.acceleration is None and dec.errors["unknown_data_id"] == 1


# ---- control messages ----------------------------------------------------------------------------
def decode_one(data: bytes) -> DeviceMessage:
    (msg,), dec = decode_all(data)
    assert isinstance(msg, DeviceMessage) and not dec.errors, dec.errors
    return msg


def test_control_replies_decode_to_named_messages():
    assert decode_one(frame(0x01, bytes.fromhex("03801234"))).content == {"device_id": "03801234"}
    fw = decode_one(frame(0x13, bytes([1, 8, 2])))
    assert fw.message == "FirmwareRevision" and fw.content["version"] == "1.8.2"
    assert decode_one(frame(0x19)).message == "SetBaudrateAck"
    assert decode_one(frame(0x18, b"\x0A")).content == {"baud_code": 10, "baudrate": 921600}
    assert decode_one(frame(0x3E)).message == "WakeUp"
    assert decode_one(frame(0x41)).message == "ResetAck"
    assert decode_one(frame(0x8F)).message == "SetStringOutputTypeAck"
    assert decode_one(frame(0x8E, b"\x00\x00")).content == {"string_output_type": 0}
    profiles = decode_one(frame(0x63, bytes([11, 3]) + b"general".ljust(20, b"\0") + bytes([12, 1]) + b"dynamic".ljust(20, b" ")))
    assert profiles.content["profiles"] == [{"type": 11, "version": 3, "label": "general"},
                                           {"type": 12, "version": 1, "label": "dynamic"}]
    echo = decode_one(frame(0xC1, bytes.fromhex("20100190 1020FFFF")))
    assert echo.content["configuration"] == [{"data_id": "0x2010", "name": "quaternion", "rate_hz": 400},
                                             {"data_id": "0x1020", "name": "packet_counter", "rate_hz": 0xFFFF}]
    for mid, name in [(0x00, "ReqDID"), (0x02, "InitMT"), (0x0C, "ReqConfiguration"), (0x10, "GoToMeasurement"),
                      (0x11, "GoToMeasurementAck"), (0x12, "ReqFWRev"), (0x31, "GoToConfigAck"), (0x40, "Reset"),
                      (0x62, "ReqAvailableFilterProfiles"), (0x03, "InitMTResults")]:
        assert decode_one(frame(mid)).message == name


def test_configuration_reply_fields():
    data = bytearray(118)
    data[0:8] = bytes.fromhex("03801234 0480 0000")  # master id, period 1152 (100 Hz at 115.2 kHz), skip 0
    data[16:24], data[24:32] = b"20240102", b"12345678"
    data[96:98] = b"\x00\x01"
    c = decode_one(frame(0x0D, bytes(data))).content
    assert (c["master_device_id"], c["sampling_period"], c["number_of_devices"], c["date"]) == ("03801234", 1152, 1, "20240102")


def test_error_messages_carry_the_xsens_code():
    c = decode_one(frame(0x42, b"\x20")).content
    assert c["code"] == 0x20 and c["name"] == "baudrate_invalid"
    c = decode_one(frame(0x42, bytes.fromhex("28 00000006"))).content
    assert c["name"] == "device_error" and c["device_error"] == "dsp_crashed"
    assert decode_one(frame(0x42, b"\x99")).content["name"] == "unknown"


def test_malformed_control_payloads_are_counted_not_raised():
    out, dec = decode_all(frame(0x01, b"\x01\x02") + frame(0x42) + frame(0xC1, b"\x00\x01\x02"))
    assert out == [] and dec.errors["bad_length"] == 3
    out, dec = decode_all(frame(0x77, b"\x01"))
    assert out[0].message == "0x77" and dec.errors["unknown_message"] == 1


# ---- the handshake -------------------------------------------------------------------------------
CONFIG = [(0x2010, 400), (0x1020, 0xFFFF)]
GOTO_CONFIG_ACK = bytes.fromhex("FAFF3100D0")
GOTO_MEASUREMENT_ACK = bytes.fromhex("FAFF1100F0")
CONFIG_ECHO = bytes.fromhex("FAFFC108201001901020FFFF") + bytes([(-sum(bytes.fromhex("FFC108201001901020FFFF"))) & 0xFF])


def test_default_decoder_is_passive():
    dec = xbus.Decoder()
    dec.on_connect()
    assert dec.outgoing() == [] and dec.state == "passive"
    dec.feed(GOTO_CONFIG_ACK)
    assert dec.outgoing() == [] and dec.state == "passive"


def test_handshake_runs_config_output_configuration_measurement():
    dec = xbus.Decoder(output_configuration=CONFIG)
    assert dec.state == "idle"
    dec.on_connect()
    assert dec.outgoing() == [bytes.fromhex("FAFF3000D1")] and dec.state == "going_to_config"
    assert dec.pending_command == bytes.fromhex("FAFF3000D1")
    assert dec.resend_pending() and dec.outgoing() == [bytes.fromhex("FAFF3000D1")]
    dec.feed(typical_frame(1))  # measurement data still arriving while the device switches
    dec.feed(GOTO_CONFIG_ACK)
    assert dec.outgoing() == [frame(0xC0, bytes.fromhex("20100190 1020FFFF"))] and dec.state == "configuring"
    (msg,) = dec.feed(CONFIG_ECHO)
    assert msg.content["matches"] is True
    assert dec.outgoing() == [bytes.fromhex("FAFF1000F1")] and dec.state == "going_to_measurement"
    dec.feed(GOTO_MEASUREMENT_ACK)
    assert dec.state == "measuring" and dec.pending_command is None and dec.outgoing() == []
    assert samples(dec.feed(typical_frame(2)))


def test_handshake_error_reply_fails_with_the_code():
    dec = xbus.Decoder(output_configuration=CONFIG)
    dec.on_connect()
    dec.feed(GOTO_CONFIG_ACK)
    dec.outgoing()
    (msg,) = dec.feed(frame(0x42, b"\x21"))  # invalid parameter
    assert dec.state == "failed" and msg.message == "Error"
    assert msg.content["code"] == 0x21 and msg.content["handshake_state"] == "configuring"
    assert dec.failure["code"] == 0x21 and dec.outgoing() == [] and dec.pending_command is None


def test_handshake_fails_when_the_echo_differs():
    dec = xbus.Decoder(output_configuration=CONFIG)
    dec.on_connect()
    dec.feed(GOTO_CONFIG_ACK)
    dec.outgoing()
    (msg,) = dec.feed(frame(0xC1, bytes.fromhex("20100064 1020FFFF")))  # 100 Hz instead of 400
    assert dec.state == "failed" and msg.content["matches"] is False and dec.errors["handshake"] == 1
    assert dec.outgoing() == []


def test_wakeup_is_answered_and_configuration_follows():
    dec = xbus.Decoder(output_configuration=CONFIG)
    dec.on_connect()
    dec.outgoing()
    dec.feed(bytes.fromhex("FAFF3E00C3"))
    assert dec.outgoing() == [bytes.fromhex("FAFF3F00C2"), frame(0xC0, bytes.fromhex("20100190 1020FFFF"))]
    assert dec.state == "configuring"


def test_bad_output_configuration_is_a_usage_error():
    with pytest.raises(UsageError):
        xbus.Decoder(output_configuration=[(0x12345, 1)])


# ---- encode_motion: the shipped streams ----------------------------------------------------------
MOTION = generate_motion(duration_s=0.5, rate_hz=400.0)


def test_a_repeated_and_a_stale_frame_are_counted_in_the_decode_summary_and_emitted_once(tmp_path, capsys):
    units = [u for _, u in xbus.encode_motion(MOTION)]
    lost = units[:40] + units[41:]  # frame 40 lost on the wire: one gap
    # ... and frame 10 repeated right after itself, frame 20 arriving again after frame 30
    damaged = lost[:11] + [lost[10]] + lost[11:31] + [lost[20]] + lost[31:]
    summaries = []
    for name, stream in (("lost", lost), ("damaged", damaged)):
        path = tmp_path / f"{name}.bin"
        write_serial(path, b"".join(stream))
        decoding = decode_capture(KINDS["xbus"], path)
        counters = [i.counter for i in decoding if isinstance(i, Sample)]
        assert len(counters) == len(set(counters)) == len(units) - 1  # each sample once, none lost
        assert counters == sorted(counters)
        summaries.append(decoding.summary())
    assert summaries[0] == {"samples": len(units) - 1, "messages": 0, "errors": {}, "gaps": 1,
                            "duplicates": 0, "stale": 0}
    assert summaries[1] == dict(summaries[0], duplicates=1, stale=1)  # the gap counted as before
    assert cli.main(["decode", "--device", "xbus", str(tmp_path / "damaged.bin")]) == 0
    printed = json.loads(capsys.readouterr().err.strip().splitlines()[-1])
    assert printed == summaries[1]


@pytest.mark.parametrize("precision", ["float32", "fp1220", "fp1632", "float64"])
@pytest.mark.parametrize("frame_name", ["ENU", "NED", "NWU"])
def test_encode_motion_decodes_back_to_the_enu_truth(precision, frame_name):
    units = xbus.encode_motion(MOTION, segment="RightForeArm", precision=precision, frame=frame_name)
    out, dec = decode_all(b"".join(u for _, u in units))
    assert not dec.errors and dec.gaps == 0 and len(out) == len(MOTION.time_s)
    s = MOTION.segment_index("RightForeArm")
    tol = {"float32": 2e-6, "fp1220": 4e-6, "fp1632": 1e-9, "float64": 1e-12}[precision] * 10
    q = np.array([x.quaternion[0] for x in out])
    assert np.all(np.abs(np.abs(np.sum(q * MOTION.quaternion[:, s], axis=1)) - 1) < tol)
    for name in ("acceleration", "free_acceleration", "rate_of_turn", "magnetic_field"):
        got = np.array([getattr(x, name)[0] for x in out])
        np.testing.assert_allclose(got, getattr(MOTION, name)[:, s], atol=tol * 20, err_msg=name)
    for x in out:
        assert_sample_valid(x)


def test_encode_motion_timing_counters_and_increments_are_those_of_a_400hz_mti():
    units = xbus.encode_motion(MOTION, counter_start=65500, sample_time_fine_start=2 ** 32 - 1000)
    times = np.array([t for t, _ in units])
    assert times[0] == 0 and np.all(np.diff(times) == 2_500_000)
    out, dec = decode_all(b"".join(u for _, u in units))
    assert np.all(np.diff([x.counter for x in out]) == 1)
    assert np.all(np.diff([x.device_time_ns for x in out]) == 2_500_000)
    assert out[40].extras["packet_counter"] == 4 and out[40].counter == 65540  # across both wraps
    assert out[40].extras["sample_time_fine"] == 0
    dt = 1 / 400
    s = MOTION.segment_index("Pelvis")
    dv = np.array([x.extras["delta_v"] for x in out])
    np.testing.assert_allclose(dv, MOTION.acceleration[:, s] * dt, atol=1e-6)
    # delta_q over one period agrees with the gyro: angle-axis / dt = rate of turn (sensor frame)
    dq = np.array([x.extras["delta_q"] for x in out])
    omega = Rotation.from_quat(dq, scalar_first=True).as_rotvec() / dt
    np.testing.assert_allclose(omega[1:-1], 0.5 * (MOTION.rate_of_turn[1:-1, s] + MOTION.rate_of_turn[:-2, s]),
                               atol=2e-2)
    j = xbus.to_json(out[0])
    assert list(j)[:4] == ["t", "seq", "packet_counter", "sample_time_fine"]
    assert 9e4 < j["baro_pressure"] < 1.1e5 and j["status_word"] == 0x00400003


def test_encode_motion_refuses_unknown_options():
    with pytest.raises(UsageError):
        xbus.encode_motion(MOTION, precision="float16")
    with pytest.raises(UsageError):
        xbus.encode_motion(MOTION, frame="ECEF")
    with pytest.raises(UsageError):
        xbus.encode_motion(MOTION, fields=("position",))


def test_module_contract_constants():
    assert xbus.KIND == "xbus" and xbus.Decoder.FRAMING == "stream" and xbus.DEFAULT_BAUD == 115200
    assert (0x2639, 0x0013, "Xsens MTi-300 AHRS") in xbus.USB_IDS
    assert all(isinstance(v, int) and isinstance(p, int) and d for v, p, d in xbus.USB_IDS)


# ---- fuzzing -------------------------------------------------------------------------------------
VALID_STREAM = b"".join(u for _, u in xbus.encode_motion(generate_motion(0.05, 400.0)))
VALID_STREAM += frame(0x42, b"\x04") + frame(0x13, b"\x01\x08\x02") + frame(0xC1, bytes.fromhex("20100190"))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_fuzz_random_bytes_never_raise_and_never_emit_invalid_samples(data):
    out, _ = decode_all(data + b"\xFA\xFF\x36" + data[:40])
    for x in samples(out):
        assert_sample_valid(x)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=len(VALID_STREAM) * 8 - 1), min_size=1, max_size=8))
def test_fuzz_bit_flips_of_valid_frames_never_raise(bits):
    data = bytearray(VALID_STREAM)
    for bit in bits:
        data[bit // 8] ^= 1 << (bit % 8)
    out, dec = decode_all(bytes(data))
    for x in samples(out):
        assert_sample_valid(x)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=len(VALID_STREAM)), max_size=20),
       st.integers(min_value=0, max_value=len(VALID_STREAM)), st.binary(max_size=40))
def test_fuzz_arbitrary_chunking_gives_the_same_items_as_one_feed(cuts, at, garbage):
    stream = VALID_STREAM[:at] + garbage + VALID_STREAM[at:]
    whole, whole_dec = decode_all(stream)
    dec = xbus.Decoder()
    out = []
    edges = [0, *sorted(min(c, len(stream)) for c in cuts), len(stream)]
    for a, b in zip(edges, edges[1:]):
        out += dec.feed(stream[a:b])
    out += dec.finish()
    assert [xbus.to_json(x) for x in out] == [xbus.to_json(x) for x in whole]
    assert dec.errors == whole_dec.errors


@pytest.mark.parametrize("frame_name", ["NED", "NWU"])
def test_encode_motion_rotation_matrix_and_euler_outputs_give_the_enu_orientation(frame_name):
    fields = ("packet_counter", "rotation_matrix", "euler_angles")
    units = xbus.encode_motion(MOTION, segment="Head", precision="fp1632", frame=frame_name, fields=fields)
    out, dec = decode_all(b"".join(u for _, u in units))
    assert not dec.errors
    s = MOTION.segment_index("Head")
    truth = Rotation.from_quat(MOTION.quaternion[:, s], scalar_first=True)
    for k in (0, 57, len(out) - 1):
        j = xbus.to_json(out[k])
        assert list(j) == ["t", "seq", "packet_counter", "rotation_matrix", "euler_angles"]
        np.testing.assert_allclose(j["rotation_matrix"], truth[k].as_matrix(), atol=1e-8)
        yaw, pitch, roll = truth[k].as_euler("ZYX")
        np.testing.assert_allclose(j["euler_angles"], [roll, pitch, yaw], atol=1e-8)
        assert same_rotation(out[k].quaternion[0], truth[k].as_quat(scalar_first=True))


def test_unacknowledged_handshake_command_is_resent_on_ticks_then_fails():
    d = xbus.Decoder(output_configuration=[(0x2010, 100)])
    d.on_connect()
    first = d.outgoing()
    assert first == [xbus.go_to_config()]
    d.tick(0.0)
    assert d.outgoing() == []
    d.tick(xbus.REPLY_TIMEOUT_S + 0.01)
    assert d.outgoing() == [xbus.go_to_config()]
    d.tick(2 * xbus.REPLY_TIMEOUT_S + 0.02)
    d.tick(3 * xbus.REPLY_TIMEOUT_S + 0.03)
    assert d.state == xbus.STATE_FAILED and d.errors["reply_timeout"] == 1
    assert d.failure["reason"] == "no reply"

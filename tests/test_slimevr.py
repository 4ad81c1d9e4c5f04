"""SlimeVR UDP codec: hand-built datagrams from the server/firmware sources, bundles, ordering,
server replies, keep-alive, fuzzing and a simulated-motion round trip."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.conventions import STANDARD_GRAVITY
from core.rotations import quat_angle_between, quat_valid
from core.samples import DeviceMessage, Sample
from devices import slimevr as sv
from sim.segment_motion import generate_motion

S45, C45 = math.sin(math.pi / 4), math.cos(math.pi / 4)  # 90 deg about z: (x,y,z,w) = (0,0,s,c)


def rotation_body(sensor: int, x: float, y: float, z: float, w: float, data_type: int = 1) -> bytes:
    return struct.pack(">BBffffB", sensor, data_type, x, y, z, w, 3)


def packet(ptype: int, number: int, body: bytes = b"") -> bytes:
    return struct.pack(">IQ", ptype, number) + body


def bundle(number: int, *inner: tuple[int, bytes]) -> bytes:
    return packet(100, number, b"".join(struct.pack(">HI", 4 + len(b), t) + b for t, b in inner))


def samples_of(items):
    return [i for i in items if isinstance(i, Sample)]


def test_handshake_is_reported_and_answered_with_the_exact_server_reply():
    body = struct.pack(">7i", 4, 8, 2, 0, 0, 0, 17) + b"\x050.5.3" + bytes.fromhex("3c71bf123456")
    dec = sv.Decoder(device_id="192.168.1.20:6969")
    [msg] = dec.feed(packet(3, 0, body))
    assert isinstance(msg, DeviceMessage) and msg.message == "handshake"
    assert msg.content == {"board": 4, "imu": 8, "mcu": 2, "firmware_build": 17, "firmware": "0.5.3",
                           "mac": "3C:71:BF:12:34:56"}
    assert dec.outgoing() == [b"\x03Hey OVR =D 5" + bytes(51)]
    assert len(sv.handshake_reply()) == 64 and dec.outgoing() == []


def test_short_old_handshake_without_mac_still_decodes():
    [msg] = sv.Decoder().feed(packet(3, 0, struct.pack(">3i", 0, 1, 1)))
    assert msg.content == {"board": 0, "imu": 1, "mcu": 1}


def test_rotation_data_becomes_a_sample_with_the_quaternion_reordered_to_wxyz():
    [s] = sv.Decoder().feed(packet(17, 5, rotation_body(1, 0.0, 0.0, S45, C45)))
    assert s.sensors == ("sensor1",) and s.counter == 5 and s.device_time_ns is None
    np.testing.assert_allclose(s.quaternion[0], [C45, 0, 0, S45], atol=1e-7)
    assert s.extras["accuracy"] == 3


def test_bundle_merges_rotation_and_linear_acceleration_of_one_sensor():
    lin = struct.pack(">fff", 1.0, 0.0, 0.5) + b"\x00"
    [s] = sv.Decoder().feed(bundle(7, (17, rotation_body(0, 0.0, 0.0, S45, C45)), (4, lin)))
    assert s.counter == 7
    # 90 deg about z takes sensor x to world y; gravity stays along z
    np.testing.assert_allclose(s.free_acceleration[0], [0.0, 1.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(s.acceleration[0], [1.0, 0.0, 0.5 + STANDARD_GRAVITY], atol=1e-6)


def test_separate_accel_packet_uses_the_last_rotation_of_that_sensor():
    dec = sv.Decoder()
    dec.feed(packet(17, 1, rotation_body(2, 0.0, 0.0, S45, C45)))
    [s] = dec.feed(packet(4, 2, struct.pack(">fff", 1.0, 0.0, 0.0) + b"\x02"))
    assert s.quaternion is None and s.sensors == ("sensor2",)
    np.testing.assert_allclose(s.free_acceleration[0], [0.0, 1.0, 0.0], atol=1e-6)
    [early] = sv.Decoder().feed(packet(4, 1, struct.pack(">fff", 1.0, 2.0, 3.0)))  # owoTrack: no id
    assert early.fields() == {} and early.extras["linear_acceleration"] == [1.0, 2.0, 3.0]


def test_truncated_inner_length_keeps_the_packets_before_it():
    good = struct.pack(">HI", 23, 17) + rotation_body(0, 0, 0, 0, 1)
    cut = struct.pack(">HI", 40, 20) + b"\x00\x41"  # claims 40 bytes, 6 left
    dec = sv.Decoder()
    out = dec.feed(packet(100, 1, good + cut))
    assert len(samples_of(out)) == 1 and dec.errors["truncated"] == 1


def test_nested_bundle_is_counted_and_skipped():
    inner_bundle = bundle(0, (17, rotation_body(0, 0, 0, 0, 1)))[12:]
    nested = struct.pack(">HI", 4 + len(inner_bundle), 100) + inner_bundle
    dec = sv.Decoder()
    out = dec.feed(packet(100, 1, nested + struct.pack(">HI", 23, 17) + rotation_body(1, 0, 0, 0, 1)))
    assert [s.sensors for s in samples_of(out)] == [("sensor1",)]
    assert dec.errors["nested_bundle"] == 1


def test_zero_length_padding_and_an_inner_packet_without_type_are_handled():
    dec = sv.Decoder()
    out = dec.feed(packet(100, 1, b"\x00\x00" + b"\x00\x02\x00\x00" + struct.pack(">HI", 23, 17)
                          + rotation_body(0, 0, 0, 0, 1)))
    assert len(samples_of(out)) == 1 and dec.errors["bad_length"] == 1


def test_compact_bundle_has_one_byte_length_and_type():
    body = bytes((1 + 19, 17)) + rotation_body(0, 0.0, 0.0, S45, C45)
    [s] = sv.Decoder().feed(packet(101, 3, body))
    np.testing.assert_allclose(s.quaternion[0], [C45, 0, 0, S45], atol=1e-7)


def test_packet_23_q15_rotation_and_acceleration():
    body = struct.pack(">B7h", 0, 0, 0, 0, 32767, 128, 0, -256)
    [s] = sv.Decoder().feed(packet(23, 1, body))
    np.testing.assert_allclose(s.quaternion[0], [1, 0, 0, 0])
    np.testing.assert_allclose(s.free_acceleration[0], [1.0, 0.0, -2.0])


def test_reordered_and_duplicated_datagrams_are_dropped_and_counted():
    dec = sv.Decoder()
    got = []
    for n in (1, 2, 4, 3, 4, 5):
        got += [s.counter for s in samples_of(dec.feed(packet(17, n, rotation_body(0, 0, 0, 0, 1))))]
    assert got == [1, 2, 4, 5]
    assert dec.gaps == 1 and dec.tracker.missing == 1 and dec.tracker.stale == 1 and dec.tracker.duplicates == 1


def test_packet_number_zero_ping_echo_does_not_disturb_the_sequence():
    dec = sv.Decoder()
    dec.feed(packet(17, 10, rotation_body(0, 0, 0, 0, 1)))
    [ping] = dec.feed(packet(10, 0, struct.pack(">i", -12345)))
    assert ping.message == "ping" and ping.content["ping_id"] == -12345 and ping.counter is None
    assert samples_of(dec.feed(packet(17, 11, rotation_body(0, 0, 0, 0, 1))))[0].counter == 11
    assert dec.gaps == 0


def test_new_handshake_restarts_the_numbering_after_a_tracker_reboot():
    dec = sv.Decoder()
    dec.feed(packet(17, 500, rotation_body(0, 0, 0, 0, 1)))
    dec.feed(sv.encode_handshake())
    assert samples_of(dec.feed(packet(17, 1, rotation_body(0, 0, 0, 0, 1))))[0].counter == 1
    assert dec.handshakes == 1 and dec.tracker.stale == 0


def test_long_run_of_stale_packets_resynchronises():
    dec = sv.Decoder()
    dec.feed(packet(17, 10**15, rotation_body(0, 0, 0, 0, 1)))  # a corrupt number far ahead
    out = []
    for n in range(1, sv.STALE_RESYNC_RUN + 3):
        out += samples_of(dec.feed(packet(17, n, rotation_body(0, 0, 0, 0, 1))))
    assert dec.errors["resync"] == 1 and out[0].counter == sv.STALE_RESYNC_RUN and len(out) == 3


def test_non_unit_and_non_finite_quaternions_are_dropped_and_counted():
    dec = sv.Decoder()
    assert dec.feed(packet(17, 1, rotation_body(0, 0, 0, 0, 0))) == []
    assert dec.feed(packet(17, 2, rotation_body(0, float("nan"), 0, 0, 1))) == []
    [s] = dec.feed(packet(17, 3, rotation_body(0, 0, 0, 0, 1.01)))  # within tolerance: renormalised
    assert dec.errors["non_unit_quaternion"] == 1 and dec.errors["non_finite"] == 1
    np.testing.assert_allclose(s.quaternion[0], [1, 0, 0, 0])


def test_status_packets_become_device_messages():
    dec = sv.Decoder()
    [bat] = dec.feed(packet(12, 1, struct.pack(">ff", 3.9, 0.7)))
    assert bat.content["battery_voltage"] == pytest.approx(3.9) and bat.content["battery_level"] == pytest.approx(0.7)
    [old] = dec.feed(packet(12, 2, struct.pack(">f", 0.5)))
    assert old.content["battery_voltage"] is None and old.content["battery_level"] == 0.5
    [sig] = dec.feed(packet(19, 3, bytes((255, 0xC8))))
    assert sig.content["signal_strength"] == -56
    [temp] = dec.feed(packet(20, 4, struct.pack(">Bf", 0, 36.5)))
    assert temp.content["temperature"] == pytest.approx(36.5) and temp.content["sensor"] == "sensor0"
    [err] = dec.feed(packet(14, 5, bytes((1, 4))))
    assert err.content == {"sensor": "sensor1", "sensor_id": 1, "error": 4}
    [hb] = dec.feed(packet(0, 6))
    assert hb.message == "heartbeat"
    [corr] = dec.feed(packet(17, 7, rotation_body(0, 0, 0, 0, 1, data_type=2)))
    assert corr.message == "rotation_correction"


def test_sensor_info_and_feature_flags_are_acknowledged_as_the_firmware_expects():
    dec = sv.Decoder()
    [info] = dec.feed(packet(15, 1, bytes((1, 1, 8))))
    assert info.content["status_name"] == "ok" and info.content["imu"] == 8
    assert dec.outgoing() == [bytes.fromhex("0000000f") + b"\x01\x01"]
    [flags] = dec.feed(packet(22, 2, b"\x05"))
    assert flags.content["bits"] == [0, 2]
    assert dec.outgoing() == [bytes.fromhex("00000016" "0000000000000000" "03")]


def test_short_bodies_are_bad_length_and_unknown_types_counted():
    dec = sv.Decoder()
    assert dec.feed(packet(17, 1, b"\x00\x01\x00")) == []
    assert dec.feed(packet(12, 2, b"\x00")) == []
    assert dec.feed(b"\x00\x00\x00") == []
    assert dec.feed(packet(77, 3)) == []
    assert dec.errors["bad_length"] == 3 and dec.errors["unknown_type"] == 1


def test_keepalive_is_due_every_half_second_once_the_tracker_spoke():
    dec = sv.Decoder()
    assert not dec.keepalive_due(0.0)
    dec.feed(sv.encode_handshake())
    dec.outgoing()
    dec.tick(10.0)
    assert dec.outgoing() == [bytes.fromhex("00000001" "0000000000000000")]
    dec.tick(10.3)
    assert dec.outgoing() == [] and dec.keepalive_due(10.5)
    assert sv.encode_server_ping(7) == bytes.fromhex("0000000a" "0000000000000000" "00000007")


def test_to_json_of_samples_and_messages():
    [s] = sv.Decoder().feed(packet(17, 5, rotation_body(1, 0.0, 0.0, S45, C45)))
    j = sv.to_json(s)
    assert j["t"] is None and j["seq"] == 5 and j["sensor"] == "sensor1" and len(j["quaternion"]) == 4
    m = sv.to_json(sv.Decoder().feed(packet(20, 4, struct.pack(">Bf", 0, 36.5)))[0])
    assert m["t"] is None and m["seq"] == 4 and m["message"] == "temperature"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=120), max_size=6))
def test_random_datagrams_never_raise_or_emit_invalid_values(datagrams):
    dec = sv.Decoder()
    for d in datagrams:
        for item in dec.feed(d):
            if isinstance(item, Sample):
                for values in item.fields().values():
                    assert np.all(np.isfinite(values))
                if item.quaternion is not None:
                    assert quat_valid(item.quaternion[0])


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 8 * 150 - 1), st.sampled_from([100, 101, 17, 3]))
def test_bit_flips_in_valid_datagrams_never_raise(bit, kind):
    if kind == 100:
        base = sv.encode_bundle(9, [(17, sv.body_rotation_data(0, [1, 0, 0, 0])),
                                    (4, sv.body_accel(0, [0.1, 0.2, 0.3]))])
    elif kind == 101:
        base = sv.encode_compact_bundle(9, [(17, sv.body_rotation_data(0, [1, 0, 0, 0]))])
    elif kind == 17:
        base = sv.encode_packet(17, 9, sv.body_rotation_data(0, [1, 0, 0, 0]))
    else:
        base = sv.encode_handshake()
    data = bytearray(base)
    data[(bit // 8) % len(data)] ^= 1 << (bit % 8)
    for item in sv.Decoder().feed(bytes(data)):
        if isinstance(item, Sample) and item.quaternion is not None:
            assert quat_valid(item.quaternion[0])


@pytest.mark.parametrize("bundled", [True, False])
def test_encoded_motion_decodes_to_the_simulated_orientations_at_float32_precision(bundled):
    motion = generate_motion(3.0, 100.0)
    units = sv.encode_motion(motion, bundle=bundled)
    assert units[0][1] == sv.encode_handshake()
    dec = sv.Decoder()
    out = [i for _, u in units for i in dec.feed(u)]
    assert not dec.errors and dec.gaps == 0
    segments = ("Pelvis", "LeftUpperLeg", "RightUpperLeg")
    for sid, seg in enumerate(segments):
        k = motion.segment_index(seg)
        rot = [s for s in samples_of(out) if s.sensors == (f"sensor{sid}",) and s.quaternion is not None]
        acc = [s for s in samples_of(out) if s.sensors == (f"sensor{sid}",) and s.free_acceleration is not None]
        assert len(rot) == len(acc) == motion.time_s.size
        q = np.array([s.quaternion[0] for s in rot])
        assert np.degrees(quat_angle_between(q, motion.quaternion[:, k])).max() < 1e-3
        fa = np.array([s.free_acceleration[0] for s in acc])
        np.testing.assert_allclose(fa, motion.free_acceleration[:, k], atol=1e-4)
        a = np.array([s.acceleration[0] for s in acc])
        np.testing.assert_allclose(a, motion.acceleration[:, k], atol=1e-4)
    messages = {m.message for m in out if isinstance(m, DeviceMessage)}
    assert {"handshake", "sensor_info", "feature_flags", "battery", "heartbeat", "signal_strength",
            "temperature"} <= messages
    assert sum(m.message == "battery" for m in out if isinstance(m, DeviceMessage)) == 3
    replies = dec.outgoing()
    assert replies[0] == sv.handshake_reply() and len(replies) == 1 + 3 + 1


def test_corrupt_packet_number_costs_one_datagram_and_a_real_jump_is_followed():
    dec = sv.Decoder()
    got = []
    for n in (1, 2, 2 + (1 << 40), 3, 4, 5000, 5001, 5002):
        got += [s.counter for s in samples_of(dec.feed(packet(17, n, rotation_body(0, 0, 0, 0, 1))))]
    assert got == [1, 2, 3, 4, 5001, 5002]
    assert dec.errors["number_jump"] == 2 and dec.tracker.stale == 0

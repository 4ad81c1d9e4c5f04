"""WitMotion codec: hand-built packets from the datasheet layouts, cycle grouping, damage, commands,
and the simulated board against sim.segment_motion ground truth."""
from __future__ import annotations

import json
import math
import struct
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.conventions import DEG, STANDARD_GRAVITY
from core.errors import UsageError
from core.rotations import quat_angle_between, quat_rotate
from core.samples import DeviceMessage, Sample
from devices import witmotion as wit
from sim.segment_motion import generate_motion

HYPOTHESIS = settings(max_examples=200, deadline=None)


def packet(ptype: int, payload: bytes) -> bytes:
    """A packet built from the datasheet: 0x55, type, 8 bytes, low byte of the sum of bytes 0-9."""
    assert len(payload) == 8
    head = bytes([0x55, ptype]) + payload
    return head + bytes([sum(head) % 256])


def words(*values: int) -> bytes:
    return struct.pack("<4h", *values)


def decode(data: bytes, **options) -> tuple[list, wit.Decoder]:
    decoder = wit.Decoder(**options)
    items = decoder.feed(data) + decoder.finish()
    return items, decoder


def only_sample(items) -> Sample:
    samples = [i for i in items if isinstance(i, Sample)]
    assert len(samples) == 1
    return samples[0]


ACC = packet(0x51, bytes.fromhex("0040 00C0 0008 D009"))  # +8 g, -8 g, +1 g, 25.12 degC
GYRO = packet(0x52, bytes.fromhex("0040 0000 00F0 4A01"))  # +1000, 0, -250 deg/s, 3.30 V
ANGLE = packet(0x53, bytes.fromhex("0020 0000 0040 3412"))  # roll 45, pitch 0, yaw 90 deg, version 0x1234
MAG = packet(0x54, bytes.fromhex("6801 6900 7A00 C409"))  # 360, 105, 122 counts, 25.00 degC
QUAT = packet(0x59, bytes.fromhex("0040 0040 0040 0040"))  # 0.5, 0.5, 0.5, 0.5
TIME = packet(0x50, bytes.fromhex("18 06 01 0C 00 00 F401"))  # 2024-06-01 12:00:00.500


def time_at(ms: int) -> bytes:
    """A 0x50 packet ``ms`` after 2024-06-01 12:00:00: successive cycles need their own board time
    (a cycle repeating the last one's time is a duplicate and is dropped)."""
    return packet(0x50, struct.pack("<6BH", 24, 6, 1, 12, 0, ms // 1000, ms % 1000))


def test_hand_built_checksum_is_low_byte_of_sum():
    # 55 51 00 40 00 C0 00 08 D0 09: 0x55+0x51+0x40+0xC0+0x08+0xD0+0x09 = 0x287 -> 0x87
    assert ACC[-1] == 0x87


def test_acceleration_packet_decodes_to_m_s2_and_temperature():
    sample = only_sample(decode(ACC)[0])
    np.testing.assert_allclose(sample.acceleration[0], [8 * STANDARD_GRAVITY, -8 * STANDARD_GRAVITY, STANDARD_GRAVITY])
    assert sample.extras["temperature"] == pytest.approx(25.12)
    assert sample.sensors == ("imu",)


def test_angular_rate_packet_decodes_to_rad_s_and_voltage_or_temperature():
    sample = only_sample(decode(GYRO, ahrs=False)[0])
    np.testing.assert_allclose(sample.rate_of_turn[0], np.array([1000.0, 0.0, -250.0]) * math.pi / 180)
    assert sample.extras["voltage"] == pytest.approx(3.30)
    hwt905 = only_sample(decode(GYRO, gyro_word="temperature", ahrs=False)[0])
    assert hwt905.extras["temperature"] == pytest.approx(3.30) and "voltage" not in hwt905.extras


def test_angle_packet_gives_euler_angles_and_zyx_quaternion():
    sample = only_sample(decode(ANGLE)[0])
    np.testing.assert_allclose(sample.extras["euler_angles"], [math.pi / 4, 0.0, math.pi / 2])
    assert sample.extras["version"] == 0x1234
    # q = qz(90) qx(45) worked by hand: (c a, c b, s b, s a), c = s = sqrt(1/2), a = cos 22.5, b = sin 22.5
    c, a, b = math.sqrt(0.5), math.cos(math.pi / 8), math.sin(math.pi / 8)
    np.testing.assert_allclose(sample.quaternion[0], [c * a, c * b, c * b, c * a], atol=1e-12)


def test_yaw_90_turns_the_board_x_axis_to_north_and_roll_tilts_y_up():
    q = only_sample(decode(ANGLE)[0]).quaternion[0]
    # ENU world: north is +Y. After yaw 90 the board's X points north; roll 45 lifts the board's Y
    # (which pointed west) halfway to up.
    np.testing.assert_allclose(quat_rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(quat_rotate(q, [0.0, 1.0, 0.0]), [-math.sqrt(0.5), 0.0, math.sqrt(0.5)], atol=1e-12)


def test_quaternion_packet_is_preferred_over_angles():
    sample = only_sample(decode(ANGLE + QUAT)[0])
    np.testing.assert_allclose(sample.quaternion[0], [0.5, 0.5, 0.5, 0.5])
    assert "euler_angles" in sample.extras


def test_zero_quaternion_is_counted_and_angles_are_used_instead():
    items, decoder = decode(ANGLE + packet(0x59, words(0, 0, 0, 0)))
    assert decoder.errors["non_unit_quaternion"] == 1
    np.testing.assert_allclose(np.linalg.norm(only_sample(items).quaternion[0]), 1.0)


def test_magnetic_field_stays_in_board_counts():
    sample = only_sample(decode(MAG)[0])
    np.testing.assert_allclose(sample.magnetic_field[0], [360.0, 105.0, 122.0])  # WT901BLE datasheet example
    assert sample.extras["temperature"] == pytest.approx(25.0)


def test_time_packet_sets_device_time_from_the_board_clock():
    sample = only_sample(decode(TIME + ACC)[0])
    assert sample.device_time_ns == 1_717_243_200_500_000_000  # 2024-06-01T12:00:00.5Z
    assert wit.to_json(sample)["t"] == pytest.approx(1_717_243_200.5)


def test_invalid_time_packet_is_counted_and_the_cycle_kept():
    items, decoder = decode(packet(0x50, bytes.fromhex("18 0D 01 0C 00 00 0000")) + ACC)  # month 13
    assert decoder.errors["bad_time"] == 1
    assert only_sample(items).acceleration is not None


def test_pressure_gps_port_and_accuracy_packets_give_si_extras():
    data = (packet(0x55, struct.pack("<4H", 1, 0, 1023, 7))
            + packet(0x56, struct.pack("<2i", 101325, 1234))
            + packet(0x57, struct.pack("<2i", 1132412345, -223000000))  # 113 deg 24.12345', -22 deg 30'
            + packet(0x58, struct.pack("<hhi", 345, 9000, 36000))  # 34.5 m, 90 deg, 36 km/h
            + packet(0x5A, struct.pack("<4H", 9, 120, 90, 80)))
    extras = only_sample(decode(data)[0]).extras
    assert extras["port_status"] == [1, 0, 1023, 7]
    assert extras["pressure_pa"] == 101325.0 and extras["altitude_m"] == pytest.approx(12.34)
    assert extras["longitude_deg"] == pytest.approx(113 + 24.12345 / 60)
    assert extras["latitude_deg"] == pytest.approx(-22.5)
    assert extras["gps_height_m"] == pytest.approx(34.5)
    assert extras["gps_heading"] == pytest.approx(math.pi / 2)
    assert extras["gps_speed_m_s"] == pytest.approx(10.0)
    assert (extras["satellites"], extras["pdop"], extras["hdop"], extras["vdop"]) == (9, 1.2, 0.9, 0.8)


def test_register_reply_is_a_device_message():
    items, _ = decode(packet(0x5F, struct.pack("<4H", 0x1E, 0x06, 0x02, 0)))
    assert items == [DeviceMessage("witmotion", "", "register_values", {"values": [0x1E, 0x06, 0x02, 0]})]


def test_packets_of_one_cycle_group_into_one_sample_and_repeat_starts_the_next():
    decoder = wit.Decoder()
    assert decoder.feed(ACC + GYRO + ANGLE) == []  # cycle still open: its end is not known yet
    first = decoder.feed(ACC)  # acceleration repeats: the first cycle is complete
    assert len(first) == 1 and first[0].acceleration is not None and first[0].rate_of_turn is not None
    second = decoder.feed(GYRO + ANGLE)  # same types as before: closed at its last packet, no waiting
    assert len(second) == 1 and second[0].counter == first[0].counter + 1
    assert decoder.finish() == [] and not decoder.errors


def test_time_packet_starts_a_new_cycle():
    decoder = wit.Decoder()
    decoder.feed(TIME + ACC + ANGLE)
    items = decoder.feed(TIME)
    assert len(items) == 1 and items[0].message == "0x50+0x51+0x53"


def test_lost_packet_counts_incomplete_cycle_and_keeps_the_rest():
    def cycle(k):
        return time_at(500 + 10 * k) + ACC + GYRO + ANGLE
    items, decoder = decode(cycle(0) + cycle(1) + time_at(520) + ACC + ANGLE + cycle(3), ahrs=False)
    samples = [i for i in items if isinstance(i, Sample)]
    assert len(samples) == 4
    assert decoder.errors["incomplete_cycle"] == 1
    assert samples[2].rate_of_turn is None and samples[2].acceleration is not None


def test_garbage_between_packets_counts_one_resync_and_loses_nothing():
    items, decoder = decode(ACC + GYRO + b"\x00\x13\x37\xff\x55\x55" + ACC + GYRO, ahrs=False)
    assert len(items) == 2
    assert decoder.errors["resync"] == 1
    assert decoder.skipped_bytes == 6


def test_bad_checksum_is_counted_and_search_restarts_at_the_next_byte():
    bad = bytearray(GYRO)
    bad[-1] ^= 0xFF
    # a stray header byte right before a good packet: its candidate fails, the next byte starts one
    items, decoder = decode(ACC + bytes(bad) + b"\x55" + ANGLE, ahrs=False)
    sample = only_sample(items)
    assert decoder.errors["checksum"] >= 2
    assert sample.rate_of_turn is None and "euler_angles" in sample.extras


def test_unknown_type_with_valid_checksum_is_counted_and_skipped():
    items, decoder = decode(packet(0x7A, bytes(8)) + ACC)
    assert decoder.errors["unknown_type"] == 1 and decoder.errors["checksum"] == 0
    assert only_sample(items).acceleration is not None


def test_truncated_trailing_packet_is_counted_at_finish():
    decoder = wit.Decoder()
    items = decoder.feed(ACC + ANGLE[:6])
    assert items == [] and not decoder.errors
    items = decoder.finish()
    assert decoder.errors["truncated"] == 1
    assert len(items) == 1  # the open cycle is still reported


def test_encoders_saturate_at_int16_instead_of_wrapping():
    assert wit.encode_acceleration([20 * STANDARD_GRAVITY, -20 * STANDARD_GRAVITY, 0.0])[2:8] == bytes.fromhex("FF7F 0080 0000")
    assert wit.encode_angular_rate([3000 * DEG, 0.0, 0.0])[2:4] == bytes.fromhex("FF7F")
    assert wit.encode_quaternion([1.0, 0.0, 0.0, 0.0])[2:4] == bytes.fromhex("FF7F")  # 32768 does not fit


def test_simulated_board_saturates_an_impact_like_the_real_one():
    motion = generate_motion(0.2, 100.0)
    hit = replace(motion, acceleration=motion.acceleration * 20.0)  # an impact: up to ~20 g, past 16 g
    data = b"".join(u for _, u in wit.encode_motion(hit, types=(0x51,)))
    items, _ = decode(data, ahrs=False)
    acc = np.array([s.acceleration[0] for s in items])
    limit = 32767 * wit.ACC_M_S2_PER_COUNT
    assert acc.max() <= limit + 1e-9 and acc.min() >= -32768 * wit.ACC_M_S2_PER_COUNT - 1e-9
    truth = hit.acceleration[:, hit.segment_index("RightForeArm")]
    clipped = np.abs(truth) > limit
    assert clipped.any()
    np.testing.assert_allclose(np.abs(acc[clipped]), np.abs(np.clip(truth, -limit, limit)[clipped]), atol=1e-3)
    assert np.all(np.sign(acc[clipped]) == np.sign(truth[clipped]))  # clipped, not wrapped


def test_commands_have_the_register_map_bytes():
    assert wit.encode_unlock() == bytes.fromhex("FF AA 69 88 B5")
    assert wit.encode_save() == bytes.fromhex("FF AA 00 00 00")
    assert wit.encode_set_rate(100) == bytes.fromhex("FF AA 03 09 00")
    assert wit.encode_set_rate(10) == bytes.fromhex("FF AA 03 06 00")
    assert wit.encode_set_baud(115200) == bytes.fromhex("FF AA 04 06 00")
    assert wit.encode_set_baud(9600) == bytes.fromhex("FF AA 04 02 00")
    assert wit.encode_calibrate_accelerometer() == bytes.fromhex("FF AA 01 01 00")
    assert wit.encode_calibrate_accelerometer(False) == bytes.fromhex("FF AA 01 00 00")
    assert wit.encode_set_output([0x51, 0x52, 0x53, 0x54]) == bytes.fromhex("FF AA 02 1E 00")  # factory RSW
    assert wit.encode_read_registers(0x03) == bytes.fromhex("FF AA 27 03 00")
    assert wit.configure(rate_hz=50) == [bytes.fromhex("FF AA 69 88 B5"), bytes.fromhex("FF AA 03 08 00"),
                                         bytes.fromhex("FF AA 00 00 00")]


def test_bad_command_and_decoder_settings_are_refused():
    for call in (lambda: wit.encode_set_rate(33), lambda: wit.encode_set_baud(1234),
                 lambda: wit.encode_set_output([0x42]), lambda: wit.Decoder(gyro_word="volts"),
                 lambda: wit.Decoder(rate_hz=0), lambda: wit.encode_write(0x100, 0)):
        with pytest.raises(UsageError):
            call()


def test_decoder_surface_and_constants():
    decoder = wit.Decoder(device_id="/dev/ttyUSB0")
    assert (decoder.KIND, decoder.FRAMING) == ("witmotion", "stream")
    decoder.on_connect()
    assert decoder.outgoing() == [] and decoder.gaps == 0
    assert wit.DEFAULT_BAUD == 9600 and wit.ENCLOSED_BAUD == 115200
    assert (0x1A86, 0x7523, "WitMotion (CH340)") in wit.USB_IDS


@pytest.fixture(scope="module")
def motion():
    return generate_motion(2.0, 100.0)


def test_simulated_stream_round_trips_within_int16_quantisation(motion):
    units = wit.encode_motion(motion)
    assert len(units) == len(motion.time_s) and all(len(u) == 6 * 11 for _, u in units)
    items, decoder = decode(b"".join(u for _, u in units))
    assert not decoder.errors and decoder.gaps == 0
    s = motion.segment_index("RightForeArm")
    assert [i.counter for i in items] == list(range(len(motion.time_s)))
    times = np.array([i.device_time_ns for i in items])
    assert set(np.diff(times)) == {10_000_000}  # 100 Hz on the board clock
    acc = np.array([i.acceleration[0] for i in items])
    gyro = np.array([i.rate_of_turn[0] for i in items])
    mag = np.array([i.magnetic_field[0] for i in items])
    quat = np.array([i.quaternion[0] for i in items])
    np.testing.assert_allclose(acc, motion.acceleration[:, s], atol=wit.ACC_M_S2_PER_COUNT / 2 + 1e-12)
    np.testing.assert_allclose(gyro, motion.rate_of_turn[:, s], atol=wit.GYRO_RAD_S_PER_COUNT / 2 + 1e-12)
    np.testing.assert_allclose(mag, motion.magnetic_field[:, s] * wit.MILLIGAUSS_PER_UNIT_FIELD, atol=0.5 + 1e-9)
    assert (quat_angle_between(quat, motion.quaternion[:, s]) / DEG).max() < 0.02  # 1/32768 per component


def test_angles_alone_reproduce_the_simulated_orientation(motion):
    items, _ = decode(b"".join(u for _, u in wit.encode_motion(motion, types=(0x50, 0x53))))
    s = motion.segment_index("RightForeArm")
    quat = np.array([i.quaternion[0] for i in items])
    assert (quat_angle_between(quat, motion.quaternion[:, s]) / DEG).max() < 0.02  # 180/32768 deg per angle


def test_raw_mode_orientation_comes_from_the_ahrs_filter():
    m = generate_motion(8.0, 100.0)
    data = b"".join(u for _, u in wit.encode_motion(m, types=(0x51, 0x52, 0x54)))
    items, _ = decode(data, rate_hz=100.0)
    s = m.segment_index("RightForeArm")
    assert np.diff([i.device_time_ns for i in items]).tolist() == [10_000_000] * (len(items) - 1)
    quat = np.array([i.quaternion[0] for i in items])
    error = quat_angle_between(quat, m.quaternion[:, s]) / DEG
    assert error[m.time_s >= 4.0].max() < 5.0


def test_lost_cycle_on_the_board_clock_counts_a_gap(motion):
    units = wit.encode_motion(motion)
    del units[50]
    items, decoder = decode(b"".join(u for _, u in units))
    assert decoder.gaps == 1 and decoder.tracker.missing == 1
    assert items[50].counter == 51


def test_encode_motion_refuses_what_the_board_cannot_do(motion):
    with pytest.raises(UsageError):
        wit.encode_motion(motion, rate_hz=100, baud=9600)  # 66 bytes x 100 Hz needs 66 kbaud
    with pytest.raises(UsageError):
        wit.encode_motion(motion, rate_hz=33)
    with pytest.raises(UsageError):
        wit.encode_motion(motion, types=(0x5F,))


@HYPOTHESIS
@given(cuts=st.lists(st.integers(0, 800), max_size=30))
def test_chunked_feeding_equals_whole_feeding(cuts):
    units = wit.encode_motion(generate_motion(0.12, 100.0))
    data = b"\x01\x55garbage" + b"".join(u for _, u in units)[:-4] + b"\x55\x51"
    whole, whole_decoder = decode(data)
    decoder = wit.Decoder()
    chunked, last = [], 0
    for cut in sorted(set(cuts)) + [len(data)]:
        chunked += decoder.feed(data[last:cut])
        last = max(last, cut)
    chunked += decoder.finish()
    assert [json.dumps(wit.to_json(i)) for i in chunked] == [json.dumps(wit.to_json(i)) for i in whole]
    assert decoder.errors == whole_decoder.errors


def assert_clean(items):
    for item in items:
        json.dumps(wit.to_json(item), allow_nan=False)
        if isinstance(item, Sample):
            for array in item.fields().values():
                assert np.all(np.isfinite(array))
            if item.quaternion is not None:
                np.testing.assert_allclose(np.linalg.norm(item.quaternion, axis=-1), 1.0, atol=1e-9)


@HYPOTHESIS
@given(data=st.binary(max_size=600))
def test_random_bytes_never_raise_or_emit_bad_values(data):
    assert_clean(decode(data)[0])


@HYPOTHESIS
@given(flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), min_size=1, max_size=10))
def test_bit_flips_never_raise_or_emit_bad_values(flips):
    data = bytearray(b"".join(u for _, u in wit.encode_motion(generate_motion(0.1, 100.0))))
    for pos, bit in flips:
        data[pos % len(data)] ^= 1 << bit
    items, decoder = decode(bytes(data))
    assert_clean(items)
    assert sum(decoder.errors.values()) > 0 or len(items) == 10  # a flip is caught or harmless


def test_a_short_cycle_is_a_loss_but_the_same_short_cycle_twice_is_a_new_configuration():
    def full(k):
        return time_at(10 * k) + ACC + GYRO + ANGLE

    def short(k):
        return time_at(10 * k) + ACC
    items, decoder = decode(full(0) + full(1) + short(2) + full(3) + short(4) + full(5), ahrs=False)
    f, s = "0x50+0x51+0x52+0x53", "0x50+0x51"
    assert [i.message for i in items] == [f, f, s, f, s, f]
    assert decoder.errors["incomplete_cycle"] == 2
    decoder = wit.Decoder(ahrs=False)
    assert len(decoder.feed(full(0) + full(1) + short(2) + short(3))) == 3  # the second short cycle is still open
    # the third short cycle closes the second, which is learnt, and then closes at its own last packet
    assert len(decoder.feed(short(4))) == 2 and decoder.finish() == []


def test_only_samples_oriented_by_a_still_initialising_ahrs_carry_the_flag():
    m = generate_motion(8.0, 100.0)
    raw, _ = decode(b"".join(u for _, u in wit.encode_motion(m, types=(0x51, 0x52, 0x54))), rate_hz=100.0)
    marked = [bool(i.extras.get("ahrs_initialising")) for i in raw]
    assert marked[0] and not marked[-1]
    assert not any(marked[marked.index(False):])
    angles, _ = decode(b"".join(u for _, u in wit.encode_motion(m, types=(0x50, 0x51, 0x52, 0x53))))
    assert not any("ahrs_initialising" in i.extras for i in angles)  # the board's own orientation

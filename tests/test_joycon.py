"""Joy-Con / Pro Controller HID codec: hand-built reports from the dekuNukem notes, calibration,
mirroring, timer unwrapping, the start-up handshake, fuzzing and a simulated-motion round trip."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.conventions import DEG, STANDARD_GRAVITY
from core.rotations import quat_angle_between, quat_conjugate, quat_multiply, quat_rotate, quat_valid
from core.samples import DeviceMessage, Sample
from devices import joycon
from sim.segment_motion import generate_motion

G = STANDARD_GRAVITY


def standard_bytes(report_id: int, timer: int, power: int = 0x8E, buttons: bytes = b"\x00\x00\x00") -> bytes:
    """The 13 standard bytes written out by hand: id, timer, power, buttons, two sticks, vibrator."""
    return bytes((report_id, timer, power)) + buttons + b"\x00\x08\x80" + b"\x00\x08\x80" + b"\x00"


def imu_report(timer: int, frames: list[tuple[int, ...]], report_id: int = 0x30, **kw) -> bytes:
    body = b"".join(struct.pack("<6h", *f) for f in frames)
    return standard_bytes(report_id, timer, **kw) + body


def spi_reply(address: int, data: bytes, timer: int = 0) -> bytes:
    payload = bytes((0x90, 0x10)) + struct.pack("<IB", address, len(data)) + data
    report = standard_bytes(0x21, timer) + payload
    return report + bytes(49 - len(report))


def ack_reply(subcmd: int, ack: int = 0x80) -> bytes:
    report = standard_bytes(0x21, 0) + bytes((ack, subcmd))
    return report + bytes(49 - len(report))


FRAMES = [(4096, 0, 0, 1000, -1000, 0), (0, 4096, 0, 0, 1000, 0), (0, 0, -4096, 0, 0, 2000)]


def samples_of(items):
    return [i for i in items if isinstance(i, Sample)]


def test_report_0x30_gives_three_samples_5ms_apart_in_si_units_with_the_default_scale():
    dec = joycon.Decoder(side="left")
    out = dec.feed(imu_report(40, FRAMES))
    assert [s.counter for s in out] == [40, 41, 42]
    assert [s.device_time_ns for s in out] == [200_000_000, 205_000_000, 210_000_000]
    # 4096 counts * 0.000244 g/count = 0.999424 g
    np.testing.assert_allclose(out[0].acceleration[0], [4096 * 0.000244 * G, 0, 0])
    np.testing.assert_allclose(out[2].acceleration[0], [0, 0, -4096 * 0.000244 * G])
    np.testing.assert_allclose(out[0].rate_of_turn[0], [1000 * 0.06103 * DEG, -1000 * 0.06103 * DEG, 0])
    assert out[0].sensors == ("imu",) and out[0].message == "0x30"
    assert all(quat_valid(s.quaternion[0]) for s in out)


def test_standard_bytes_decode_buttons_sticks_battery_and_connection():
    # right byte A (0x08) + R (0x40); shared: home (0x10); left: ZL (0x80). Power 0x8E: full, BT.
    report = imu_report(1, FRAMES, buttons=bytes((0x48, 0x10, 0x80)))
    report = report[:6] + bytes((0x34, 0x12, 0xAB)) + report[9:]  # left stick h=0x234, v=0xAB1
    s = joycon.Decoder(side="left").feed(report)[0]
    b = s.extras["buttons"]
    assert b["a"] and b["r"] and b["home"] and b["zl"] and not b["b"] and not b["zr"]
    assert s.extras["left_stick"] == [0x234, 0xAB1]
    assert s.extras["right_stick"] == [0x800, 0x800]
    assert s.extras["battery_level"] == 8 and not s.extras["charging"]
    assert s.extras["connection"] == "bluetooth"


def test_right_joycon_negates_y_and_z_of_accel_and_gyro():
    left = joycon.Decoder(side="left").feed(imu_report(0, FRAMES))
    right = joycon.Decoder(side="right").feed(imu_report(0, FRAMES))
    np.testing.assert_allclose(right[0].acceleration[0], left[0].acceleration[0] * [1, -1, -1])
    np.testing.assert_allclose(right[0].rate_of_turn[0], left[0].rate_of_turn[0] * [1, -1, -1])


def test_left_and_right_streams_of_the_same_motion_decode_to_the_same_sensor_values():
    motion = generate_motion(0.6, 200.0)
    values = {}
    for side in ("left", "right"):
        dec = joycon.Decoder()  # side from the device-info reply
        out = samples_of([i for _, u in joycon.encode_motion(motion, side=side) for i in dec.feed(u)])
        assert dec.side == side
        values[side] = np.array([s.acceleration[0] for s in out])
    np.testing.assert_allclose(values["left"], values["right"], atol=1e-9)


def test_factory_calibration_reply_replaces_the_default_scale():
    # origin -80 / sensitivity 16384 -> 4 / 16464 g per count; gyro offset 14, 13371 -> 936 / 13357
    cal = struct.pack("<12h", -80, -80, -80, 16384, 16384, 16384, 14, 14, 14, 13371, 13371, 13371)
    dec = joycon.Decoder(side="left")
    msg = dec.feed(spi_reply(0x6020, cal))[0]
    assert isinstance(msg, DeviceMessage) and msg.content["address"] == 0x6020
    out = dec.feed(imu_report(0, FRAMES))
    np.testing.assert_allclose(out[0].acceleration[0][0], 4096 * 4 / 16464 * G)
    np.testing.assert_allclose(out[0].rate_of_turn[0][:2], [(1000 - 14) * 936 / 13357 * DEG,
                                                            (-1000 - 14) * 936 / 13357 * DEG])


def test_user_calibration_with_magic_wins_over_factory_and_erased_user_flash_does_not():
    factory = struct.pack("<12h", 0, 0, 0, 16384, 16384, 16384, 0, 0, 0, 13371, 13371, 13371)
    user = struct.pack("<12h", 384, 384, 384, 16384, 16384, 16384, 100, 100, 100, 13371, 13371, 13371)
    dec = joycon.Decoder(side="left")
    dec.feed(spi_reply(0x6020, factory))
    dec.feed(spi_reply(0x8026, b"\xff" * 26))  # no user calibration stored
    assert dec.calibration == dec.factory_calibration
    dec.feed(spi_reply(0x8026, b"\xb2\xa1" + user))
    out = dec.feed(imu_report(0, FRAMES))
    np.testing.assert_allclose(out[0].acceleration[0][0], 4096 * 4 / 16000 * G)  # 16384 - 384
    np.testing.assert_allclose(out[0].rate_of_turn[0][0], 900 * 936 / 13271 * DEG)


def test_accel_origin_subtraction_is_the_optional_protocols_md_reading():
    cal = struct.pack("<12h", 100, 100, 100, 16384, 16384, 16384, 0, 0, 0, 13371, 13371, 13371)
    dec = joycon.Decoder(side="left", accel_subtract_origin=True)
    dec.feed(spi_reply(0x6020, cal))
    out = dec.feed(imu_report(0, FRAMES))
    np.testing.assert_allclose(out[0].acceleration[0][0], (4096 - 100) * 4 / 16284 * G)


def test_implausible_calibration_is_counted_and_ignored():
    bad = struct.pack("<12h", 16384, 0, 0, 16384, 16384, 16384, 0, 0, 0, 13371, 13371, 13371)  # divide by 0
    dec = joycon.Decoder(side="left")
    dec.feed(spi_reply(0x6020, bad))
    assert dec.errors["bad_calibration"] == 1 and dec.calibration is None
    out = dec.feed(imu_report(0, FRAMES))
    np.testing.assert_allclose(out[0].acceleration[0][0], 4096 * 0.000244 * G)


def test_timer_wraps_at_256_and_counters_stay_continuous():
    dec = joycon.Decoder(side="left")
    counters = []
    for timer in (250, 253, 0, 3):  # 253 + 3 = 256 -> 0
        counters += [s.counter for s in dec.feed(imu_report(timer, FRAMES))]
    assert counters == list(range(250, 262))
    assert dec.gaps == 0


def test_skipped_report_is_a_gap_and_a_repeated_timer_a_duplicate():
    dec = joycon.Decoder(side="left")
    dec.feed(imu_report(0, FRAMES))
    assert dec.feed(imu_report(0, FRAMES)) == []
    dec.feed(imu_report(6, FRAMES))  # report with timer 3 lost
    assert dec.tracker.duplicates == 1 and dec.gaps == 1 and dec.tracker.missing == 1


def test_one_tick_per_report_reading_multiplies_the_timer_by_three():
    dec = joycon.Decoder(side="left", timer_ticks_per_report=1)
    out = dec.feed(imu_report(5, FRAMES)) + dec.feed(imu_report(6, FRAMES))
    assert [s.counter for s in out] == [15, 16, 17, 18, 19, 20]
    assert out[3].device_time_ns - out[2].device_time_ns == 5_000_000


def test_nfc_ir_report_0x31_carries_the_same_imu_block():
    long_report = imu_report(9, FRAMES, report_id=0x31) + bytes(313)
    a = joycon.Decoder(side="left").feed(long_report)
    b = joycon.Decoder(side="left").feed(imu_report(9, FRAMES))
    np.testing.assert_allclose(a[1].acceleration, b[1].acceleration)
    assert a[0].message == "0x31" and a[0].extras["mcu_data_len"] == 313


def test_bad_reports_are_counted_by_kind():
    dec = joycon.Decoder()
    assert dec.feed(b"\x3f\x00\x00") == []
    assert dec.feed(imu_report(0, FRAMES)[:40]) == []
    assert dec.feed(b"") == []
    assert dec.feed(standard_bytes(0x30, 0) + bytes(36)) == []  # IMU not enabled yet
    assert dec.errors["unknown_report"] == 1 and dec.errors["bad_length"] == 2
    assert dec.errors["imu_disabled"] == 1


def test_on_connect_sends_the_enable_sequence_one_subcommand_per_reply():
    dec = joycon.Decoder(side="left")
    assert dec.state == "idle"
    dec.on_connect()
    first = dec.outgoing()
    assert first == [bytes.fromhex("0100" "0001404000014040" "02")]
    assert dec.pending == (0x02, 0x10, 0x10, 0x40, 0x41, 0x03)
    dec.feed(ack_reply(0x02, ack=0x82)[:15] + bytes.fromhex("0348") + b"\x01\x02" + bytes(6) + bytes(24))
    assert dec.outgoing() == [bytes.fromhex("0101" "0001404000014040" "10" "20600000" "18")]
    # a reply to the wrong SPI address does not release the queue
    dec.feed(spi_reply(0x8026, b"\xff" * 26))
    assert dec.outgoing() == [] and dec.pending[0] == 0x10
    dec.feed(spi_reply(0x6020, joycon.FACTORY_CALIBRATION.to_bytes()))
    assert dec.outgoing() == [bytes.fromhex("0102" "0001404000014040" "10" "26800000" "1a")]
    dec.feed(spi_reply(0x8026, b"\xff" * 26))
    assert dec.outgoing() == [bytes.fromhex("0103" "0001404000014040" "4001")]
    dec.feed(ack_reply(0x40, ack=0x00))  # NACK: still pending, the driver resends on time-out
    assert dec.outgoing() == [] and dec.pending[0] == 0x40
    dec.resend()
    assert dec.outgoing() == [bytes.fromhex("0104" "0001404000014040" "4001")]
    dec.feed(ack_reply(0x40))
    assert dec.outgoing() == [bytes.fromhex("0105" "0001404000014040" "41" "03000101")]
    dec.feed(ack_reply(0x41))
    assert dec.outgoing() == [bytes.fromhex("0106" "0001404000014040" "0330")]
    assert dec.state == "configuring"
    dec.feed(ack_reply(0x03))
    assert dec.state == "ready" and dec.pending == () and dec.finish() == []


def test_unfinished_startup_is_reported_at_finish():
    dec = joycon.Decoder()
    dec.on_connect()
    [msg] = dec.finish()
    assert msg.message == "startup_incomplete" and msg.content["pending"][0] == "0x02"


def test_command_builders_match_the_documented_bytes():
    assert joycon.cmd_enable_imu(17) == bytes.fromhex("0101" "0001404000014040" "4001")
    assert joycon.cmd_set_input_report_mode(0) == bytes.fromhex("0100" "0001404000014040" "0330")
    assert joycon.cmd_spi_read(2, 0x6080, 0x18) == bytes.fromhex("0102" "0001404000014040" "10" "80600000" "18")
    assert joycon.cmd_set_imu_sensitivity(3, 500, 4)[-4:] == bytes((1, 1, 1, 1))


def test_non_default_sensitivity_scales_the_coefficients():
    dec = joycon.Decoder(side="left", accel_range_g=4, gyro_range_dps=1000)
    out = dec.feed(imu_report(0, FRAMES))
    np.testing.assert_allclose(out[0].acceleration[0][0], 4096 * 0.000244 * G / 2)
    np.testing.assert_allclose(out[0].rate_of_turn[0][0], 1000 * 0.06103 * DEG / 2)


def test_bad_options_raise_usage_errors():
    from core.errors import UsageError
    with pytest.raises(UsageError):
        joycon.Decoder(side="middle")
    with pytest.raises(UsageError):
        joycon.Decoder(gyro_range_dps=3000)
    with pytest.raises(UsageError):
        joycon.cmd_spi_read(0, 0x6000, 64)


def test_to_json_has_time_counter_and_flat_vectors():
    s = joycon.Decoder(side="left").feed(imu_report(2, FRAMES))[0]
    j = joycon.to_json(s)
    assert j["t"] == pytest.approx(0.010) and j["seq"] == 2
    assert len(j["quaternion"]) == 4 and len(j["acceleration"]) == 3 and j["buttons"]["a"] is False
    m = joycon.to_json(joycon.Decoder().feed(ack_reply(0x40))[0])
    assert m["t"] is None and m["seq"] is None and m["message"] == "subcommand_reply"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=80), max_size=8))
def test_random_reports_never_raise_or_emit_invalid_values(reports):
    dec = joycon.Decoder()
    dec.on_connect()
    for r in reports:
        for item in dec.feed(r):
            if isinstance(item, Sample):
                assert quat_valid(item.quaternion[0])
                assert np.all(np.isfinite(item.acceleration)) and np.all(np.isfinite(item.rate_of_turn))
    dec.finish()


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 48), st.integers(0, 255), st.sampled_from([0x21, 0x30, 0x31]))
def test_bit_flips_and_byte_changes_never_raise(position, value, report_id):
    base = bytearray(joycon.encode_spi_read_reply(0, 0x6020, joycon.FACTORY_CALIBRATION.to_bytes())
                     if report_id == 0x21 else imu_report(3, FRAMES, report_id=report_id))
    base[position] = value
    for item in joycon.Decoder().feed(bytes(base)):
        if isinstance(item, Sample):
            assert quat_valid(item.quaternion[0])


@pytest.fixture(scope="module")
def motion():
    return generate_motion(8.0, 200.0)


def decode_stream(units, **options):
    dec = joycon.Decoder(**options)
    dec.on_connect()
    out = []
    for _, u in units:
        out += dec.feed(u)
        dec.outgoing()
    return dec, samples_of(out)


def test_encoded_motion_decodes_to_the_simulated_acceleration_and_rate_within_quantisation(motion):
    units = joycon.encode_motion(motion)
    assert all(b - a == 15_000_000 for (a, _), (b, _) in zip(units, units[1:]))
    dec, samples = decode_stream(units)
    assert dec.state == "ready" and dec.side == "right" and not dec.errors
    s = motion.segment_index("RightHand")
    n = len(samples)
    assert n == 3 * (motion.time_s.size // 3)
    acc = np.array([x.acceleration[0] for x in samples])
    gyr = np.array([x.rate_of_turn[0] for x in samples])
    # half a count of the coarsest axis of the user calibration: 4/16266 g, 936/13359 deg/s
    np.testing.assert_allclose(acc, motion.acceleration[:n, s], atol=0.5 * 4 / 16266 * G * 1.01)
    np.testing.assert_allclose(gyr, motion.rate_of_turn[:n, s], atol=0.5 * 936 / 13359 * DEG * 1.01)
    t = np.array([x.device_time_ns for x in samples])
    assert np.all(np.diff(t) == 5_000_000)


def test_decoder_without_the_calibration_replies_gets_the_gyro_scale_wrong(motion):
    units = joycon.encode_motion(motion)
    _, good = decode_stream(units)
    _, bad = decode_stream([u for u in units if u[1][0] != 0x21], side="right")
    g_good = np.array([x.rate_of_turn[0] for x in good])
    g_bad = np.array([x.rate_of_turn[0] for x in bad])
    ratio = np.linalg.norm(g_bad) / np.linalg.norm(g_good)
    assert ratio == pytest.approx(0.06103 / (936 / 13401), rel=0.01)  # 13 % low


def test_ahrs_orientation_follows_the_simulated_motion_after_convergence(motion):
    seg = "RightUpperArm"
    _, samples = decode_stream(joycon.encode_motion(motion, segment=seg))
    n = len(samples)
    q = np.array([x.quaternion[0] for x in samples])
    truth = motion.quaternion[:n, motion.segment_index(seg)]
    after = slice(600, n)  # 3 s: imufusion's start-up ramp is over
    up = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    est_up = quat_rotate(quat_conjugate(q), up)
    true_up = quat_rotate(quat_conjugate(truth), up)
    tilt = np.degrees(np.arccos(np.clip(np.sum(est_up * true_up, axis=1), -1, 1)))
    assert tilt[after].max() < 2.0
    # no magnetometer: heading is relative to the start; remove the offset seen at 3 s
    offset = quat_multiply(truth[600], quat_conjugate(q[600]))
    aligned = quat_multiply(np.broadcast_to(offset, q.shape), q)
    assert np.degrees(quat_angle_between(aligned[after], truth[after])).max() < 3.0


def test_uncalibrated_stream_round_trips_with_the_default_scale(motion):
    units = joycon.encode_motion(motion, side="left", include_calibration_replies=False)
    assert all(u[0] == 0x30 for _, u in units)
    _, samples = decode_stream(units, side="left")
    s = motion.segment_index("RightHand")
    n = len(samples)
    acc = np.array([x.acceleration[0] for x in samples])
    np.testing.assert_allclose(acc, motion.acceleration[:n, s], atol=0.5 * 0.000244 * G * 1.01)


def test_corrupt_timer_byte_costs_one_report_not_the_stream():
    dec = joycon.Decoder(side="left")
    counters = []
    for timer in (0, 3, 6 | 0x40, 9, 12 | 0x80, 15):  # bit 6, later bit 7 flipped
        counters += [s.counter for s in dec.feed(imu_report(timer, FRAMES))]
    assert counters == [0, 1, 2, 3, 4, 5, 9, 10, 11, 15, 16, 17]
    assert dec.errors["timer_jump"] == 1  # ahead: held until confirmed, never confirmed
    assert dec.tracker.stale == 1  # behind: stale


def test_real_timer_jump_is_followed_once_the_next_report_confirms_it():
    dec = joycon.Decoder(side="left")
    counters = []
    for timer in (0, 3, 90, 93, 96):  # 450 ms of lost reports
        counters += [s.counter for s in dec.feed(imu_report(timer, FRAMES))]
    assert counters == [0, 1, 2, 3, 4, 5, 93, 94, 95, 96, 97, 98]


def test_unanswered_subcommand_is_resent_on_ticks_then_fails():
    d = joycon.Decoder()
    d.on_connect()
    sent = d.outgoing()
    assert len(sent) == 1
    d.tick(0.0)
    assert d.outgoing() == []
    d.tick(joycon.REPLY_TIMEOUT_S + 0.01)
    resent = d.outgoing()
    assert len(resent) == 1 and resent[0][10:] == sent[0][10:]  # same subcommand, next packet counter
    for k in range(2, joycon.REPLY_ATTEMPTS + 1):
        d.tick(k * (joycon.REPLY_TIMEOUT_S + 0.01))
    assert d.state == joycon.STATE_FAILED and d.errors["reply_timeout"] == 1


def test_samples_carry_ahrs_initialising_until_the_filter_converges_then_never_again(motion):
    _, samples = decode_stream(joycon.encode_motion(motion, segment="RightUpperArm"))
    marked = [bool(x.extras.get("ahrs_initialising")) for x in samples]
    assert marked[0] and not marked[-1]
    first_clear = marked.index(False)
    assert not any(marked[first_clear:])  # one start-up phase: it ends once
    assert 0.5 < samples[first_clear].device_time_ns / 1e9 < 4.0  # imufusion's ramp is about 3 s
    assert "ahrs_initialising" not in samples[first_clear].extras  # absent, not False, once converged

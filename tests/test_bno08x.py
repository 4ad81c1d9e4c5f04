"""BNO08x UART-RVC codec: the datasheet's worked example, counters, damage, and the simulated board
against sim.segment_motion ground truth."""
from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.conventions import DEG, STANDARD_GRAVITY
from core.errors import UsageError
from core.rotations import quat_angle_between, quat_conjugate, quat_rotate
from core.samples import Sample
from devices import bno08x as bno
from sim.segment_motion import generate_motion

HYPOTHESIS = settings(max_examples=200, deadline=None)
# BNO080 datasheet 1000-3927, section 1.3.5.2: "An example complete message"
DATASHEET_FRAME = bytes.fromhex("AAAA DE 0100 92FF 2508 8DFE ECFF D103 000000 E7")


def frame(index: int, angles: tuple[int, int, int], acc_mg: tuple[int, int, int], tail: bytes = b"\0\0\0") -> bytes:
    """A frame from the datasheet layout; checksum = sum of index..reserved mod 256."""
    body = struct.pack("<B3h3h", index, *angles, *acc_mg) + tail
    return b"\xaa\xaa" + body + bytes([sum(body) % 256])


def decode(data: bytes, **options):
    decoder = bno.Decoder(**options)
    items = decoder.feed(data) + decoder.finish()
    return items, decoder


def test_datasheet_example_decodes_to_its_stated_values():
    items, decoder = decode(DATASHEET_FRAME)
    assert not decoder.errors
    (sample,) = items
    roll, pitch, yaw = sample.extras["euler_angles"]
    assert (yaw / DEG, pitch / DEG, roll / DEG) == pytest.approx((0.01, -1.10, 20.85))
    np.testing.assert_allclose(sample.acceleration[0], np.array([-371, -20, 977]) * 0.001 * STANDARD_GRAVITY)
    assert sample.acceleration[0, 0] == pytest.approx(-3.638, abs=5e-4)  # the datasheet's own m/s^2 figure
    assert sample.counter == 222 and sample.device_time_ns == 2_220_000_000
    assert bno.to_json(sample)["seq"] == 222 and bno.to_json(sample)["t"] == pytest.approx(2.22)


def test_datasheet_example_checksum_is_the_sum_from_index_through_reserved():
    assert sum(DATASHEET_FRAME[2:18]) % 256 == DATASHEET_FRAME[18] == 0xE7
    assert frame(0xDE, (1, -110, 2085), (-371, -20, 977)) == DATASHEET_FRAME


def test_encode_frame_reproduces_the_datasheet_example():
    assert bno.encode_frame(0xDE, 0.01 * DEG, -1.10 * DEG, 20.85 * DEG,
                            np.array([-371, -20, 977]) * 0.001 * STANDARD_GRAVITY) == DATASHEET_FRAME


def test_angle_order_option_swaps_pitch_and_roll():
    (sample,), _ = decode(DATASHEET_FRAME, angle_order="yrp")
    roll, pitch, _ = sample.extras["euler_angles"]
    assert (roll / DEG, pitch / DEG) == pytest.approx((-1.10, 20.85))


def tilt_error_deg(sample: Sample) -> float:
    """Angle between the accelerometer and where the orientation puts 'up' in the board frame."""
    up_in_board = quat_rotate(quat_conjugate(sample.quaternion[0]), [0.0, 0.0, 1.0])
    acc = sample.acceleration[0] / np.linalg.norm(sample.acceleration[0])
    return math.degrees(math.acos(np.clip(up_in_board @ acc, -1, 1)))


def test_datasheet_example_tilt_fits_the_yrp_reading_not_ypr():
    # the conflict protocols.md names, seen in the datasheet itself: its 20.85 deg tilt shows on the
    # X accelerometer (-371 mg), i.e. it is a rotation about Y. Default stays "ypr" (the text).
    (ypr,), _ = decode(DATASHEET_FRAME)
    (yrp,), _ = decode(DATASHEET_FRAME, angle_order="yrp")
    assert tilt_error_deg(yrp) < 1.0
    assert tilt_error_deg(ypr) > 20.0


def test_yaw_about_z_turns_the_board_x_axis_and_roll_about_x_lifts_y():
    (sample,), _ = decode(frame(0, (9000, 0, 0), (0, 0, 1000)))
    np.testing.assert_allclose(quat_rotate(sample.quaternion[0], [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)
    (sample,), _ = decode(frame(0, (0, 0, 9000), (0, 0, 1000)))  # roll 90 (third word in ypr)
    np.testing.assert_allclose(quat_rotate(sample.quaternion[0], [0.0, 1.0, 0.0]), [0.0, 0.0, 1.0], atol=1e-12)
    (sample,), _ = decode(frame(0, (0, 4500, 0), (0, 0, 1000)))  # pitch 45 about Y lowers the X axis
    np.testing.assert_allclose(quat_rotate(sample.quaternion[0], [1.0, 0.0, 0.0]),
                               [math.sqrt(0.5), 0.0, -math.sqrt(0.5)], atol=1e-12)


def test_motion_intent_and_request_bytes_are_reported():
    (sample,), _ = decode(frame(5, (0, 0, 0), (0, 0, 1000), tail=b"\x03\x01\x00"))
    assert (sample.extras["motion_intent"], sample.extras["motion_request"]) == (3, 1)


def test_index_wraps_at_256_and_device_time_follows_at_100_hz():
    data = b"".join(frame(i % 256, (0, 0, 0), (0, 0, 1000)) for i in range(254, 259))
    items, decoder = decode(data)
    assert [s.counter for s in items] == [254, 255, 256, 257, 258]
    assert np.diff([s.device_time_ns for s in items]).tolist() == [10_000_000] * 4
    assert decoder.gaps == 0


def test_skipped_index_is_a_gap_and_repeated_index_is_dropped():
    data = b"".join(frame(i, (0, 0, 0), (0, 0, 1000)) for i in (10, 11, 14, 14, 15))
    items, decoder = decode(data)
    assert [s.counter for s in items] == [10, 11, 14, 15]
    assert decoder.gaps == 1 and decoder.tracker.missing == 2 and decoder.tracker.duplicates == 1


def test_garbage_counts_one_resync_and_frames_around_it_survive():
    good = [frame(i, (100 * i, 0, 0), (0, 0, 1000)) for i in range(3)]
    items, decoder = decode(good[0] + b"\x00\xaa\x13\xaa" + good[1] + good[2])
    assert [s.counter for s in items] == [0, 1, 2]
    assert decoder.errors["resync"] == 1 and decoder.skipped_bytes == 4


def test_bad_checksum_is_counted_and_a_header_inside_the_frame_is_tried_next():
    bad = bytearray(frame(1, (0, 0, 0), (0, 0, 1000)))
    bad[-1] ^= 0x01
    # the good frame follows an extra 0xAA: candidates at each AA AA fail until the real one
    items, decoder = decode(bytes(bad) + b"\xaa" + frame(2, (0, 0, 0), (0, 0, 1000)))
    assert [s.counter for s in items] == [2]
    assert decoder.errors["checksum"] >= 1 and decoder.errors["resync"] == 1


def test_frame_with_index_0xaa_is_found():
    items, decoder = decode(b"\xaa" + frame(0xAA, (0, 0, 0), (0, 0, 1000)))
    assert [s.counter for s in items] == [0xAA]


def test_header_split_across_feeds_is_kept():
    data = frame(7, (0, 0, 0), (0, 0, 1000))
    decoder = bno.Decoder()
    assert decoder.feed(b"\x01\x02" + data[:1]) == []
    assert len(decoder.feed(data[1:])) == 1
    assert decoder.errors["resync"] == 1 and decoder.skipped_bytes == 2


def test_truncated_trailing_frame_is_counted_at_finish():
    decoder = bno.Decoder()
    assert len(decoder.feed(frame(1, (0, 0, 0), (0, 0, 1000)) + frame(2, (0, 0, 0), (0, 0, 1000))[:11])) == 1
    assert decoder.finish() == [] and decoder.errors["truncated"] == 1


def test_angle_outside_the_datasheet_range_is_dropped_even_with_a_good_checksum():
    items, decoder = decode(frame(1, (0, 9001, 0), (0, 0, 1000)) + frame(2, (18001, 0, 0), (0, 0, 1000)))
    assert items == [] and decoder.errors["out_of_range"] == 2 and decoder.errors["checksum"] == 0


def test_encoder_saturates_acceleration_at_int16():
    data = bno.encode_frame(0, 0.0, 0.0, 0.0, [40 * STANDARD_GRAVITY, -40 * STANDARD_GRAVITY, 1.0])
    assert data[9:13] == bytes.fromhex("FF7F 0080")
    (sample,), _ = decode(data)
    assert sample.acceleration[0, 0] == pytest.approx(32.767 * STANDARD_GRAVITY)


def test_settings_are_validated():
    for call in (lambda: bno.Decoder(angle_order="rpy"), lambda: bno.Decoder(rate_hz=-1),
                 lambda: bno.encode_frame(0, 0, 0, 0, [0, 0, 0], angle_order="pyr")):
        with pytest.raises(UsageError):
            call()


def test_decoder_surface_and_constants():
    decoder = bno.Decoder(device_id="/dev/ttyAMA0")
    assert (decoder.KIND, decoder.FRAMING) == ("bno08x-rvc", "stream")
    decoder.on_connect()
    assert decoder.outgoing() == [] and decoder.gaps == 0
    assert bno.DEFAULT_BAUD == 115200 and bno.USB_IDS == ()


@pytest.mark.parametrize("angle_order", ["ypr", "yrp"])
def test_simulated_stream_round_trips_within_int16_quantisation(angle_order):
    motion = generate_motion(3.0, 240.0)  # resampled to the board's 100 Hz by the encoder
    units = bno.encode_motion(motion, angle_order=angle_order)
    assert len(units) == 300 and all(len(u) == 19 for _, u in units)
    assert [t for t, _ in units][:3] == [0, 10_000_000, 20_000_000]
    items, decoder = decode(b"".join(u for _, u in units), angle_order=angle_order)
    assert not decoder.errors and decoder.gaps == 0
    assert [s.counter for s in items] == list(range(300))  # index wraps at 256, counter does not
    truth = generate_motion(3.0, 100.0)
    s = truth.segment_index("LeftLowerLeg")
    quat = np.array([i.quaternion[0] for i in items])
    acc = np.array([i.acceleration[0] for i in items])
    assert (quat_angle_between(quat, truth.quaternion[:, s]) / DEG).max() < 0.02  # 0.005 deg per angle
    np.testing.assert_allclose(acc, truth.acceleration[:, s], atol=0.0005 * STANDARD_GRAVITY + 1e-12)


@HYPOTHESIS
@given(cuts=st.lists(st.integers(0, 400), max_size=30))
def test_chunked_feeding_equals_whole_feeding(cuts):
    units = bno.encode_motion(generate_motion(0.15, 100.0))
    data = b"\xaa\x01junk" + b"".join(u for _, u in units)[:-5] + b"\xaa"
    whole, whole_decoder = decode(data)
    decoder = bno.Decoder()
    chunked, last = [], 0
    for cut in sorted(set(cuts)) + [len(data)]:
        chunked += decoder.feed(data[last:cut])
        last = max(last, cut)
    chunked += decoder.finish()
    assert [json.dumps(bno.to_json(i)) for i in chunked] == [json.dumps(bno.to_json(i)) for i in whole]
    assert decoder.errors == whole_decoder.errors


def assert_clean(items):
    for item in items:
        json.dumps(bno.to_json(item), allow_nan=False)
        assert np.all(np.isfinite(item.quaternion)) and np.all(np.isfinite(item.acceleration))
        np.testing.assert_allclose(np.linalg.norm(item.quaternion, axis=-1), 1.0, atol=1e-9)


@HYPOTHESIS
@given(data=st.binary(max_size=600))
def test_random_bytes_never_raise_or_emit_bad_values(data):
    assert_clean(decode(data)[0])


@HYPOTHESIS
@given(flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), min_size=1, max_size=10))
def test_bit_flips_never_raise_or_emit_bad_values(flips):
    data = bytearray(b"".join(u for _, u in bno.encode_motion(generate_motion(0.1, 100.0))))
    for pos, bit in flips:
        data[pos % len(data)] ^= 1 << bit
    items, decoder = decode(bytes(data))
    assert_clean(items)
    assert sum(decoder.errors.values()) > 0 or len(items) == 10


@HYPOTHESIS
@given(index=st.integers(0, 255), bit=st.integers(0, 7), pos=st.integers(2, 18))
def test_any_single_bit_flip_is_caught_by_the_checksum(index, bit, pos):
    data = bytearray(frame(index, (1234, -567, 890), (10, -20, 1000)))
    data[pos] ^= 1 << bit
    items, decoder = decode(bytes(data))
    assert items == [] and decoder.errors["checksum"] >= 1

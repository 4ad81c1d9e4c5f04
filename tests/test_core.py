"""Conventions, rotations, sample types and counter tracking."""
from __future__ import annotations

import numpy as np
import pytest

from core.conventions import FRAME_TO_WORLD
from core.rotations import (
    matrix_to_axis_angle,
    matrix_to_quat,
    quat_angle_between,
    quat_canonical,
    quat_change_basis,
    quat_conjugate,
    quat_from_axis_angle,
    quat_from_euler,
    quat_multiply,
    quat_rotate,
    quat_to_axis_angle,
    quat_to_matrix,
    quat_to_world,
    quat_valid,
)
from core.samples import Sample
from devices.base import ErrorCounts, SequenceTracker


def test_quaternion_is_scalar_first_a_90_degree_turn_about_z_maps_x_to_y():
    q = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # w first
    np.testing.assert_allclose(quat_rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_hamilton_product_composes_rotations_right_to_left():
    about_x = quat_from_axis_angle([np.pi / 2, 0, 0])
    about_z = quat_from_axis_angle([0, 0, np.pi / 2])
    # first about x, then about z: y -> z (by x) -> z (z fixes it)
    np.testing.assert_allclose(quat_rotate(quat_multiply(about_z, about_x), [0, 1, 0]), [0, 0, 1], atol=1e-12)
    # first about z, then about x: y -> -x (by z) -> -x
    np.testing.assert_allclose(quat_rotate(quat_multiply(about_x, about_z), [0, 1, 0]), [-1, 0, 0], atol=1e-12)


def test_conversions_round_trip_on_batches_and_keep_leading_shape():
    rng = np.random.default_rng(1)
    rv = rng.normal(size=(5, 7, 3))
    q = quat_from_axis_angle(rv)
    assert q.shape == (5, 7, 4)
    np.testing.assert_allclose(quat_canonical(matrix_to_quat(quat_to_matrix(q))), quat_canonical(q), atol=1e-12)
    back = quat_from_axis_angle(quat_to_axis_angle(q))
    assert np.all(quat_angle_between(back, q) < 1e-9)
    np.testing.assert_allclose(quat_multiply(q, quat_conjugate(q))[..., 0], 1.0, atol=1e-12)


def test_euler_sequence_notation_follows_scipy_intrinsic_uppercase():
    q = quat_from_euler("ZYX", [np.pi / 2, 0.0, 0.0])
    np.testing.assert_allclose(quat_rotate(q, [1, 0, 0]), [0, 1, 0], atol=1e-12)


def test_quat_valid_rejects_nan_inf_and_non_unit_norm():
    qs = np.array([[1, 0, 0, 0], [np.nan, 0, 0, 0], [np.inf, 0, 0, 0], [0.5, 0, 0, 0], [0.999, 0.01, 0, 0]])
    assert quat_valid(qs).tolist() == [True, False, False, False, True]


@pytest.mark.parametrize("frame", ["ENU", "NED", "NWU", "YUP"])
def test_frame_matrices_are_proper_rotations(frame):
    m = FRAME_TO_WORLD[frame]
    np.testing.assert_allclose(m @ m.T, np.eye(3))
    assert np.linalg.det(m) == pytest.approx(1.0)


def test_ned_down_is_world_minus_z_and_north_is_world_y():
    m = FRAME_TO_WORLD["NED"]
    np.testing.assert_allclose(m @ [0, 0, 1], [0, 0, -1])
    np.testing.assert_allclose(m @ [1, 0, 0], [0, 1, 0])
    np.testing.assert_allclose(FRAME_TO_WORLD["NWU"] @ [0, 1, 0], [-1, 0, 0])  # west is -east


def test_yup_axes_map_as_the_mvn_bvh_export_does():
    # README of the real data: BVH (x, y, z) = MVNX (y, z, x)  =>  MVNX x = BVH z, y = BVH x, z = BVH y
    np.testing.assert_allclose(FRAME_TO_WORLD["YUP"] @ [1, 2, 3], [3, 1, 2])


def test_quat_to_world_and_change_basis_differ_in_whether_body_axes_follow():
    m = FRAME_TO_WORLD["NED"]
    identity = np.array([1.0, 0, 0, 0])
    # a sensor aligned with NED, seen from the world: its x axis points north (world y)
    np.testing.assert_allclose(quat_rotate(quat_to_world(identity, m), [1, 0, 0]), [0, 1, 0], atol=1e-12)
    # an identity orientation expressed in another basis stays identity
    np.testing.assert_allclose(quat_canonical(quat_change_basis(identity, m)), identity, atol=1e-12)


def test_sample_arrays_are_read_only_and_shaped_per_sensor():
    s = Sample("xbus", "a", 1, 0, ("mti",), quaternion=[1, 0, 0, 0], acceleration=[0, 0, 9.8])
    assert s.quaternion.shape == (1, 4) and s.acceleration.shape == (1, 3)
    with pytest.raises(ValueError):
        s.quaternion[0, 0] = 2.0
    assert set(s.fields()) == {"quaternion", "acceleration"}


def test_sequence_tracker_unwraps_a_16_bit_counter_and_counts_gaps_and_duplicates():
    t = SequenceTracker(modulus=65536)
    out = [t.observe(v) for v in (65534, 65535, 0, 1, 1, 3, 2)]
    assert out == [65534, 65535, 65536, 65537, None, 65539, None]
    assert (t.gaps, t.missing, t.duplicates, t.stale) == (1, 1, 1, 1)


def test_sequence_tracker_survives_many_wraps_of_an_8_bit_counter():
    t = SequenceTracker(modulus=256)
    values = [t.observe(i % 256) for i in range(1000)]
    assert values == list(range(1000)) and t.gaps == 0


def test_sequence_tracker_without_restart_after_keeps_a_restarted_counter_stale():
    t = SequenceTracker(modulus=65536)
    out = [t.observe(v) for v in (5000, 5001, 0, 1, 2, 3)]
    assert out == [5000, 5001, None, None, None, None]
    assert (t.stale, t.restarts, t.gaps) == (4, 0, 0)


def test_sequence_tracker_takes_a_run_of_stale_packets_that_count_on_as_a_restart(caplog):
    errors = ErrorCounts()
    t = SequenceTracker(modulus=65536, restart_after=3, errors=errors, label="xbus mti")
    with caplog.at_level("INFO", logger="devices"):
        out = [t.observe(v) for v in (5000, 5001, 0, 1, 2, 3, 5)]
    # 0 and 1 are stale (dropped, counted), 2 completes the run: the numbering goes on after 5001
    assert out == [5000, 5001, None, None, 5002, 5003, 5005]
    assert t.counts() == {"gaps": 1, "missing": 1, "duplicates": 0, "stale": 2, "restarts": 1}
    assert errors == {"counter_restart": 1}
    assert any("xbus mti: counter restart" in r.getMessage() for r in caplog.records)


def test_sequence_tracker_does_not_restart_on_stale_packets_that_do_not_count_on():
    t = SequenceTracker(modulus=65536, restart_after=3)
    out = [t.observe(v) for v in (100, 101, 90, 50, 70, 30, 102)]
    assert out == [100, 101, None, None, None, None, 102]
    assert (t.stale, t.restarts, t.duplicates) == (4, 0, 0)


def test_sequence_tracker_restart_survives_the_wrap_of_the_new_numbering():
    t = SequenceTracker(modulus=256, restart_after=2)
    out = [t.observe(v) for v in (200, 201, 100, 101)] + [t.observe(v % 256) for v in range(102, 400)]
    assert out[:4] == [200, 201, None, 202]
    assert out[4:] == list(range(203, 203 + 298)) and t.gaps == 0 and t.stale == 1


def test_duplicates_and_stale_packets_are_logged_not_silent(caplog):
    t = SequenceTracker(modulus=256, label="bno")
    with caplog.at_level("DEBUG", logger="devices"):
        [t.observe(v) for v in (1, 2, 2, 0)]
        t.count_duplicate("board time 5 ms repeated")
        t.count_stale("board time 3 ms before the last cycle")
    messages = [r.getMessage() for r in caplog.records]
    assert (t.duplicates, t.stale) == (2, 2)
    assert sum("bno: duplicate packet" in m for m in messages) == 2
    assert sum("bno: stale packet" in m for m in messages) == 2


def test_error_counts_count_by_kind():
    e = ErrorCounts()
    e.count("checksum")
    e.count("checksum")
    e.count("resync", n=5)
    assert dict(e) == {"checksum": 2, "resync": 5}


def test_fast_zyx_euler_agrees_with_scipy_intrinsic_zyx():
    from core.rotations import quat_from_zyx_euler

    for yaw, pitch, roll in [(0.3, -0.2, 1.1), (-2.0, 0.7, -0.4), (0.0, 1.5, 0.0)]:
        expected = quat_from_euler("ZYX", [yaw, pitch, roll])
        np.testing.assert_allclose(quat_canonical(quat_from_zyx_euler(yaw, pitch, roll)), quat_canonical(expected), atol=1e-12)


def test_trusted_sample_equals_the_normal_constructor_on_normal_form_values():
    def frozen(a):
        a = np.array(a, dtype=np.float64)
        a.flags.writeable = False
        return a

    q, p = frozen([[1, 0, 0, 0], [0, 1, 0, 0]]), frozen([[0, 0, 1], [1, 2, 3]])
    normal = Sample("xsens-mvn", "char0", 7, 70, ("Pelvis", "L5"), message="02", quaternion=q, position=p)
    trusted = Sample.trusted(device_kind="xsens-mvn", device_id="char0", counter=7, device_time_ns=70,
                             sensors=("Pelvis", "L5"), message="02", quaternion=q, position=p)
    for name in ("device_kind", "device_id", "counter", "device_time_ns", "sensors", "message", "extras",
                 "session_time_ns", "contacts", "velocity"):
        assert getattr(trusted, name) == getattr(normal, name)
    assert trusted.fields().keys() == normal.fields().keys()
    np.testing.assert_array_equal(trusted.quaternion, normal.quaternion)
    assert trusted.extras is not Sample.trusted(device_kind="x", device_id="", counter=0, device_time_ns=None, sensors=()).extras


def test_reply_timeout_resends_after_the_timeout_and_gives_up_after_the_last_attempt():
    from devices.base import ReplyTimeout

    timer = ReplyTimeout(timeout_s=0.5, attempts=3)
    assert timer.check(0.0) == "wait"  # not started
    timer.start()
    assert [timer.check(t) for t in (10.0, 10.4, 10.5, 10.9, 11.0, 11.6)] == ["wait", "wait", "resend", "wait", "resend", "give_up"]
    assert timer.check(20.0) == "wait"


def test_fixed_frame_scanner_resyncs_keeps_a_split_header_and_finds_a_frame_behind_a_false_one():
    from devices.base import FixedFrameScanner

    errors = ErrorCounts()
    # frames: AA AA, 2 body bytes, check = sum of body mod 256
    scanner = FixedFrameScanner(b"\xaa\xaa", 5, errors, valid=lambda f: (f[2] + f[3]) & 0xFF == f[4])
    good = bytes([0xAA, 0xAA, 1, 2, 3])
    false_then_good = bytes([0xAA, 0xAA, 9]) + good  # a false header whose "frame" fails its check
    stream = b"\x00\x01" + good + false_then_good + good[:1]
    assert scanner.feed(stream) == [good, good]
    assert scanner.feed(good[1:]) == [good]  # the header split across two feeds was kept
    assert errors == {"resync": 2, "checksum": 1}
    assert scanner.skipped_bytes == 2 + 1 + 2  # leading noise, then the false header's bytes before the real one
    scanner.feed(good[:3])
    scanner.finish()
    assert errors["truncated"] == 1


def test_matrix_to_axis_angle_gives_the_angle_about_the_axis_and_inverts_the_conversion_chain():
    quarter_about_z = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(matrix_to_axis_angle(quarter_about_z), [0.0, 0.0, np.pi / 2], atol=1e-12)
    rv = np.random.default_rng(2).normal(size=(4, 6, 3))
    rv *= np.minimum(1.0, 3.0 / np.linalg.norm(rv, axis=-1, keepdims=True))  # angles below pi: one axis-angle each
    m = quat_to_matrix(quat_from_axis_angle(rv))
    m.flags.writeable = False
    back = matrix_to_axis_angle(m)
    assert back.shape == (4, 6, 3)
    np.testing.assert_allclose(back, rv, atol=1e-10)


def test_conversions_accept_read_only_arrays_as_samples_hold_them():
    rv = np.array([[0.1, 0.2, 0.3]])
    rv.flags.writeable = False
    q = quat_from_axis_angle(rv)
    q.flags.writeable = False
    m = quat_to_matrix(q)
    m.flags.writeable = False
    np.testing.assert_allclose(quat_canonical(matrix_to_quat(m)), quat_canonical(q), atol=1e-12)
    assert quat_from_euler("xyz", rv).shape == (1, 4)


def test_atomic_output_leaves_the_old_file_when_writing_fails_and_no_temporary_behind(tmp_path):
    from core.files import atomic_output

    path = tmp_path / "out.txt"
    path.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_output(path) as handle:
            handle.write("half")
            raise RuntimeError("disk full")
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]
    with atomic_output(path) as handle:
        handle.write("new")
    assert path.read_text() == "new"


def test_load_npz_refuses_pickled_objects_with_the_file_named(tmp_path):
    from core.errors import InputError
    from core.files import load_npz

    path = tmp_path / "evil.npz"
    np.savez(path, payload=np.array([{"a": 1}], dtype=object))
    with pytest.raises(InputError, match="evil.npz"):
        load_npz(path)

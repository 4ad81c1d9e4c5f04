"""Loose-tracker calibration (body/calibration.py) and session metadata editing (ingest/session_edit.py).

Ground truth: sim.segment_motion's segment motion, its first second replaced by a still pose; virtual
sensors with known mounting rotations, per-tracker world yaw offsets (trackers without a shared
north) and one common yaw (trackers with one) see R_sensor = W^-1 R_segment R_mount.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from body.calibration import (
    Calibration,
    TrackerWindow,
    apply_calibration,
    calibrate,
    fill_untracked,
    heading_of,
    pose_orientations,
    quat_average,
    segment_name,
    smpl_pose_rotations,
    yaw_quat,
)
from body.skeleton import REST_TO_WORLD, forward_kinematics, skeleton_from_height
from core.conventions import NS_PER_S, SMPL_JOINTS
from core.errors import InputError, UsageError
from core.rotations import (
    quat_angle_between,
    quat_conjugate,
    quat_from_axis_angle,
    quat_from_euler,
    quat_multiply,
    quat_normalize,
)
from core.samples import Sample
from ingest.session import SessionWriter
from ingest.session_edit import add_session_metadata
from ingest.session_reader import open_session
from jobs.calibrate import calibrate_session
from sim.segment_motion import generate_motion

RATE_HZ = 60.0
STILL_S = 1.0
NOISE_DEG = 0.2
# (device id, kind, segment as the session names it, shares a magnetic north)
TRACKERS = (
    ("pelvis", "xbus", "Pelvis", True),
    ("head", "xbus", "head", True),
    ("rforearm", "slimevr", "RightForeArm", False),
    ("lupperarm", "joycon", "left_shoulder", False),
    ("rshin", "witmotion", "right_knee", True),
    ("lfoot", "bno08x-rvc", "LeftFoot", False),
)
COMMON_YAW_RAD = math.radians(37.0)  # the shared-north trackers' world vs the output world


def _noise(rng, shape, deg):
    return quat_from_axis_angle(rng.normal(scale=math.radians(deg) / math.sqrt(3), size=shape + (3,)))


def _zero_heading_mount(target, mount):
    """Remove the yaw (twist about world z) that ``mount`` adds to ``target`` in the pose: the
    calibration's assumption for trackers whose heading it must reset."""
    twist = yaw_quat(heading_of(quat_multiply(target, mount)))
    return quat_multiply(quat_multiply(quat_conjugate(target), quat_conjugate(twist)), quat_multiply(target, mount))


def _scenario(pose: str, seed: int = 1):
    """Truth segment motion with a still ``pose`` first, and each tracker's sensor orientations."""
    rng = np.random.default_rng(seed)
    motion = generate_motion(3.0, RATE_HZ)
    truth = motion.quaternion.copy()
    still = motion.time_s < STILL_S
    targets = pose_orientations(pose)
    sensors, truth_by_segment = {}, {}
    for device_id, kind, name, shared in TRACKERS:
        segment = segment_name(name)
        s = motion.segment_index(segment)
        seg = truth[:, s].copy()
        seg[still] = quat_multiply(targets[segment], _noise(rng, (int(still.sum()),), NOISE_DEG))
        mount = quat_normalize(rng.normal(size=4))
        if not shared or segment == "Pelvis":  # the pelvis sets the body heading
            mount = _zero_heading_mount(targets[segment], mount)
        world_yaw = COMMON_YAW_RAD if shared else rng.uniform(-math.pi, math.pi)
        sensors[device_id] = quat_multiply(quat_multiply(yaw_quat(-world_yaw), seg), mount)
        truth_by_segment[segment] = seg
    return motion, still, sensors, truth_by_segment


def _windows(sensors, mask):
    kinds = {d: (k, n) for d, k, n, _ in TRACKERS}
    return [TrackerWindow(d, kinds[d][1], q[mask], kind=kinds[d][0]) for d, q in sensors.items()]


@pytest.mark.parametrize("pose", ["npose", "tpose"])
def test_calibrated_trackers_reproduce_true_segment_motion_within_one_degree(pose):
    _, still, sensors, truth = _scenario(pose)
    cal = calibrate(_windows(sensors, still), pose, start_s=0.0, end_s=STILL_S)
    moving = ~still
    segments = apply_calibration(cal, {d: q[moving] for d, q in sensors.items()})
    assert set(segments) == set(truth)
    for segment, q in segments.items():
        err = np.degrees(quat_angle_between(q, truth[segment][moving]))
        assert err.max() < 1.0, (segment, err.max())


def test_calibration_flags_per_tracker_yaw_by_device_kind_and_picks_pelvis_for_heading():
    _, still, sensors, _ = _scenario("npose")
    cal = calibrate(_windows(sensors, still), "npose")
    flags = {t.device_id: t.shared_heading for t in cal.trackers}
    assert flags == {d: shared for d, _, _, shared in TRACKERS}
    assert cal.central == "pelvis"
    # the shared-north trackers' world is 37 deg off: the body heading undoes it
    assert math.isclose(cal.heading_rad, COMMON_YAW_RAD, abs_tol=math.radians(0.5))
    assert all(t.yaw_offset_rad == 0.0 for t in cal.trackers if t.shared_heading)


def test_trackers_without_shared_north_are_reset_each_on_its_own():
    _, still, sensors, truth = _scenario("npose", seed=5)
    # only per-tracker-yaw devices: no body heading, every tracker reset alone
    per_tracker = {d: q for d, q in sensors.items() if d in ("rforearm", "lupperarm", "lfoot")}
    cal = calibrate(_windows(per_tracker, still), "npose")
    assert cal.central == "" and cal.heading_rad == 0.0
    out = apply_calibration(cal, {d: q[~still] for d, q in per_tracker.items()})
    for segment, q in out.items():
        assert np.degrees(quat_angle_between(q, truth[segment][~still])).max() < 1.0


def test_moving_window_is_an_input_error_naming_the_tracker_and_spread():
    motion, _, sensors, _ = _scenario("npose")
    window = (motion.time_s > 1.5) & (motion.time_s < 2.5)  # the arms swing here
    with pytest.raises(InputError, match=r"tracker '(rforearm|lupperarm|lfoot|rshin|head|pelvis)'.*spread \d+\.\d deg"):
        calibrate(_windows(sensors, window), "npose", start_s=1.5, end_s=2.5)


def test_still_window_spread_is_reported_near_the_noise_level():
    _, still, sensors, _ = _scenario("npose")
    cal = calibrate(_windows(sensors, still), "npose")
    for t in cal.trackers:
        assert 0.0 < t.spread_deg < 4 * NOISE_DEG


def test_quaternion_average_ignores_sign_flips_and_finds_the_centre():
    centre = quat_from_euler("xyz", np.array([0.3, -0.5, 1.2]))
    offsets = quat_from_axis_angle(np.array([[0.02, 0, 0], [-0.02, 0, 0], [0, 0.02, 0], [0, -0.02, 0]]))
    q = quat_multiply(centre, offsets)
    q[1] *= -1
    q[3] *= -1
    assert np.degrees(quat_angle_between(quat_average(q), centre)) < 1e-6


def test_segment_names_accept_mvn_segments_and_smpl_joints():
    assert segment_name("RightForeArm") == "RightForeArm"
    assert segment_name("rightforearm") == "RightForeArm"
    assert segment_name("right_elbow") == "RightForeArm"
    assert segment_name("left_collar") == "LeftShoulder"
    assert segment_name("spine1") == "L5"
    with pytest.raises(UsageError, match="unknown body segment"):
        segment_name("tail")


def test_two_trackers_on_one_segment_are_refused():
    q = np.tile([1.0, 0, 0, 0], (10, 1))
    with pytest.raises(UsageError, match="both on segment RightForeArm"):
        calibrate([TrackerWindow("a", "RightForeArm", q), TrackerWindow("b", "right_elbow", q)], "npose")


def test_pose_joint_positions_put_hands_below_shoulders_in_npose_and_beside_them_in_tpose():
    skel = skeleton_from_height(1.75)
    from body.skeleton import local_from_global
    from core.rotations import quat_to_matrix
    for pose in ("npose", "tpose"):
        local = local_from_global(quat_to_matrix(smpl_pose_rotations(pose)))
        p = forward_kinematics(skel, local).positions
        for side, sign in (("left", 1.0), ("right", -1.0)):
            shoulder, wrist = p[SMPL_JOINTS.index(f"{side}_shoulder")], p[SMPL_JOINTS.index(f"{side}_wrist")]
            arm = 0.186 * 1.75 + 0.146 * 1.75  # Winter's upper arm + forearm
            if pose == "npose":  # straight down (world -z)
                np.testing.assert_allclose(wrist - shoulder, [0, 0, -arm], atol=1e-9)
            else:  # straight out to the side (world +y is the body's left when facing +x)
                np.testing.assert_allclose(wrist - shoulder, [0, sign * arm, 0], atol=1e-9)
        # the pelvis faces +x: the body's forward axis (SMPL z) is world x
        np.testing.assert_allclose(local[0], REST_TO_WORLD, atol=1e-12)


def test_untracked_spine_splits_the_pelvis_to_head_rotation_evenly():
    turn = quat_from_axis_angle(np.array([[0, 0, math.radians(50.0)]]))  # head turned 50 deg left
    g = fill_untracked({"Pelvis": np.array([[1.0, 0, 0, 0]]), "Head": turn})
    # pelvis -> spine1 -> spine2 -> spine3 -> neck -> head: five steps of 10 deg each
    for step, joint in enumerate(("spine1", "spine2", "spine3", "neck"), start=1):
        seg = quat_multiply(g[0, SMPL_JOINTS.index(joint)], quat_conjugate(g[0, 0]))
        assert math.isclose(math.degrees(2 * math.atan2(seg[3], seg[0])), 10.0 * step, abs_tol=1e-9)
        assert np.degrees(quat_angle_between(seg, quat_from_axis_angle(np.array([0, 0, math.radians(10 * step)])))) < 1e-4


def test_joints_beyond_the_last_tracked_one_keep_the_parent_orientation():
    fore = quat_from_axis_angle(np.array([[math.radians(90.0), 0, 0]]))
    g = fill_untracked({"Pelvis": np.array([[1.0, 0, 0, 0]]), "RightForeArm": fore})
    elbow = g[0, SMPL_JOINTS.index("right_elbow")]
    for joint in ("right_wrist", "right_hand"):
        np.testing.assert_allclose(g[0, SMPL_JOINTS.index(joint)], elbow, atol=1e-12)
    # the untracked legs continue the pelvis: local identity, global = pelvis G = REST_TO_WORLD
    np.testing.assert_allclose(np.abs(g[0, SMPL_JOINTS.index("left_foot")] @ g[0, 0]), 1.0, atol=1e-12)
    # right collar and shoulder lie between the pelvis chain (spine3) and the tracked forearm
    assert np.degrees(quat_angle_between(g[0, SMPL_JOINTS.index("right_shoulder")], elbow)) > 1.0


def test_filled_tracked_joints_equal_segment_rotation_times_rest_to_world():
    truth = _scenario("tpose")[3]
    g = fill_untracked(truth)
    from core.rotations import matrix_to_quat
    r2w = matrix_to_quat(REST_TO_WORLD)
    for joint, segment in (("pelvis", "Pelvis"), ("head", "Head"), ("right_elbow", "RightForeArm"),
                           ("left_shoulder", "LeftUpperArm"), ("right_knee", "RightLowerLeg"),
                           ("left_ankle", "LeftFoot")):
        expected = quat_multiply(truth[segment], r2w)
        # arccos near 1 resolves about 1e-6 deg
        assert np.degrees(quat_angle_between(g[:, SMPL_JOINTS.index(joint)], expected)).max() < 1e-4


def test_calibration_json_round_trip_keeps_every_field():
    _, still, sensors, _ = _scenario("npose")
    cal = calibrate(_windows(sensors, still), "npose", start_s=0.0, end_s=1.0)
    back = Calibration.from_json(json.loads(json.dumps(cal.to_json())))
    assert back.pose == cal.pose and back.central == cal.central and back.heading_rad == cal.heading_rad
    for a, b in zip(cal.trackers, back.trackers):
        assert (a.device_id, a.segment, a.kind, a.shared_heading, a.spread_deg, a.yaw_offset_rad) == \
               (b.device_id, b.segment, b.kind, b.shared_heading, b.spread_deg, b.yaw_offset_rad)
        np.testing.assert_allclose(a.mount, b.mount, atol=1e-15)
    again = Calibration.from_metadata(cal.to_metadata())
    assert again.to_json() == back.to_json()
    with pytest.raises(InputError):
        Calibration.from_json({"format": "other"})


# ---- sessions ---------------------------------------------------------------------------------
def _write_session(path, sensors, times_s):
    kinds = {d: (k, n) for d, k, n, _ in TRACKERS}
    with SessionWriter(path, flush_interval_s=0.2, chunk_size=1 << 14) as writer:
        for device_id, (kind, name) in kinds.items():
            writer.add_device(device_id, kind, url="udp://:0", segment=name)
        writer.add_device("chair", "xbus", url="udp://:1")  # no segment: not a tracker
        writer.add_metadata("subject", {"name": "test"})
        for i, t in enumerate(times_s):
            ns = round(float(t) * NS_PER_S)
            for device_id, (kind, _) in kinds.items():
                sample = Sample(kind, device_id, i, ns, ("imu",), quaternion=sensors[device_id][i:i + 1],
                                session_time_ns=ns)
                writer.write_sample(device_id, sample, ns + 1000)
            writer.write_raw("chair", ns, bytes([i & 0xFF]) * 7)
    return path


def _all_messages(path):
    return list(open_session(path).messages())


def test_calibrate_session_stores_the_record_and_keeps_every_message_byte_for_byte(tmp_path):
    motion, still, sensors, truth = _scenario("npose")
    path = _write_session(tmp_path / "s.mcap", sensors, motion.time_s)
    before = _all_messages(path)
    before_meta = open_session(path).metadata
    summary = calibrate_session(path, pose="npose", at_s=0.05, window_s=0.9)
    assert {t["device_id"] for t in summary["trackers"]} == {d for d, *_ in TRACKERS}
    assert summary["central"] == "pelvis"
    assert {t["device_id"]: t["yaw_reset"] for t in summary["trackers"]} == {d: not s for d, _, _, s in TRACKERS}
    session = open_session(path)
    assert not session.recovered and not session.problems
    assert _all_messages(path) == before
    for name, values in before_meta.items():
        assert session.metadata[name] == values
    cal = Calibration.from_metadata(session.metadata["calibration"])
    assert cal.pose == "npose" and cal.start_s == 0.05
    # the stored calibration reproduces the truth from the session's own samples
    moving = ~still
    read = {d: np.array([s.quaternion[0] for s in session.samples(d)]) for d, *_ in TRACKERS}
    out = apply_calibration(cal, {d: q[moving] for d, q in read.items()})
    for segment, q in out.items():
        assert np.degrees(quat_angle_between(q, truth[segment][moving])).max() < 1.0


def test_calibrate_session_on_a_moving_window_names_the_tracker_and_leaves_the_file(tmp_path):
    motion, _, sensors, _ = _scenario("npose")
    path = _write_session(tmp_path / "s.mcap", sensors, motion.time_s)
    data = path.read_bytes()
    with pytest.raises(InputError, match=r"s\.mcap: tracker '\w+'.*spread"):
        calibrate_session(path, pose="npose", at_s=1.5, window_s=1.0)
    assert path.read_bytes() == data


def test_calibrate_session_without_samples_in_the_window_is_an_input_error(tmp_path):
    motion, _, sensors, _ = _scenario("npose")
    path = _write_session(tmp_path / "s.mcap", sensors, motion.time_s)
    with pytest.raises(InputError, match="no orientation samples between 10 and 11 s"):
        calibrate_session(path, pose="npose", at_s=10.0)
    with pytest.raises(UsageError, match="pose must be"):
        calibrate_session(path, pose="apose", at_s=0.0)


def test_add_session_metadata_is_seen_by_the_reader_and_later_keys_win(tmp_path):
    motion, _, sensors, _ = _scenario("npose")
    path = _write_session(tmp_path / "s.mcap", sensors, motion.time_s[:30])
    before = _all_messages(path)
    path.chmod(0o644)
    mode = path.stat().st_mode & 0o777
    add_session_metadata(path, "subject", {"height_m": "1.80"})
    add_session_metadata(path, "subject", {"name": "renamed"})
    session = open_session(path)
    assert session.metadata["subject"] == {"name": "renamed", "height_m": "1.80"}
    assert set(session.devices) == {d for d, *_ in TRACKERS} | {"chair"}
    assert _all_messages(path) == before
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind
    assert path.stat().st_mode & 0o777 == mode
    with pytest.raises(UsageError, match="must be strings"):
        add_session_metadata(path, "subject", {"n": 3})


def test_add_session_metadata_refuses_a_file_that_needs_recovery_and_leaves_it(tmp_path):
    motion, _, sensors, _ = _scenario("npose")
    path = _write_session(tmp_path / "s.mcap", sensors, motion.time_s[:30])
    data = path.read_bytes()
    cut = data[: len(data) - 200]  # summary and footer gone, as when the recorder is killed
    path.write_bytes(cut)
    with pytest.raises(UsageError, match="needs recovery"):
        add_session_metadata(path, "calibration", {"x": "1"})
    assert path.read_bytes() == cut
    with pytest.raises(UsageError, match="needs recovery"):
        calibrate_session(path, pose="npose", at_s=0.0, window_s=0.3)
    not_mcap = tmp_path / "junk.mcap"
    not_mcap.write_bytes(b"not an mcap file at all")
    with pytest.raises(InputError):
        add_session_metadata(not_mcap, "calibration", {"x": "1"})
    assert not list(tmp_path.glob(".*tmp"))


def test_add_session_metadata_keeps_the_chunk_compression_and_channel_ids(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "plain.mcap"
    with SessionWriter(path, compression="none") as writer:
        writer.add_device("t", "slimevr", segment="Head")
        writer.write_raw("t", 5, b"\x01\x02")
    before = open_session(path)
    add_session_metadata(path, "calibration", {"pose": "npose"})
    with open(path, "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert {c.compression for c in summary.chunk_indexes} == {""}
    assert {i: c.topic for i, c in summary.channels.items()} == {i: c.topic for i, c in before._channels.items()}
    assert [r.data for r in open_session(path).raw("t")] == [b"\x01\x02"]


def test_a_second_calibration_replaces_the_first_in_the_record(tmp_path):
    motion, _, sensors, _ = _scenario("npose")
    path = _write_session(tmp_path / "s.mcap", sensors, motion.time_s[:70])
    calibrate_session(path, pose="npose", at_s=0.0, window_s=0.5)
    calibrate_session(path, pose="tpose", at_s=0.2, window_s=0.5)
    cal = Calibration.from_metadata(open_session(path).metadata["calibration"])
    assert (cal.pose, cal.start_s, cal.end_s) == ("tpose", 0.2, 0.7)
    assert [t.device_id for t in cal.trackers] == [d for d, *_ in TRACKERS]


def test_the_calibrate_job_stores_the_calibration_and_prints_its_summary(tmp_path, capsys):
    import json

    import cli

    motion, still, sensors, truth = _scenario("tpose")
    path = _write_session(tmp_path / "job.mcap", sensors, motion.time_s)
    assert cli.main(["calibrate", str(path), "--pose", "tpose", "--at", "0.05", "--window", "0.9"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["pose"] == "tpose" and len(printed["trackers"]) == len(TRACKERS)
    assert open_session(path).metadata["calibration"]["pose"] in ("tpose", '"tpose"')
    assert cli.main(["calibrate", str(path), "--pose", "tpose", "--at", "0.05", "--window", "0"]) == 2


# ---- a session's trackers as a Motion -------------------------------------------------------------
def _tracked_rotation_errors_deg(motion, truth_segments, rows=None):
    """Max angle (deg) per tracked segment between the Motion's global joint rotation and the truth's
    segment orientation times REST_TO_WORLD (the rest convention)."""
    from body.skeleton import MVN_TO_SMPL, Skeleton
    from core.rotations import matrix_to_quat

    glob = matrix_to_quat(forward_kinematics(Skeleton(np.zeros((24, 3))), motion.poses).rotations)
    r2w = matrix_to_quat(REST_TO_WORLD)
    rows = np.ones(len(glob), bool) if rows is None else rows
    glob = glob[rows]
    out = {}
    for segment, q in truth_segments.items():
        q = q[rows]
        joint = next(j for j in SMPL_JOINTS if MVN_TO_SMPL[j][0] == (segment,))
        out[segment] = float(np.degrees(quat_angle_between(glob[:, SMPL_JOINTS.index(joint)],
                                                           quat_multiply(q, r2w))).max())
    return out


def test_shipped_tracker_streams_in_a_session_become_a_motion_through_the_stored_calibration(tmp_path):
    from body.calibration import TrackerCalibration
    from body.motion import load_motion
    from jobs.convert import convert_file
    from sim.segment_motion import generate_motion
    from tests.test_convert import record_streams

    trackers = (("xbus", "Pelvis"), ("witmotion", "RightForeArm"), ("bno08x-rvc", "LeftLowerLeg"))
    path = record_streams(tmp_path / "demo.mcap", trackers)
    # the shipped streams' sensors sit on their segments with the segment's axes, in the truth's world:
    # the calibration that setup implies (mount identity, no heading, no yaw reset)
    cal = Calibration("npose", 0.0, "xbus", 0.0, 1.0, tuple(
        TrackerCalibration(kind, "imu", segment, kind, np.array([1.0, 0, 0, 0]), 0.0, True, 0.1, 100)
        for kind, segment in trackers))
    add_session_metadata(path, "calibration", cal.to_metadata())
    summary = convert_file(path, tmp_path / "m.npz", as_="motion")
    assert summary["from"] == "trackers" and summary["rate_hz"] == 100.0  # the 100 Hz boards are slowest
    assert summary["skeleton"] == "height:1.75" and summary["invalid_frames"] == 0
    m = load_motion(tmp_path / "m.npz")
    truth = generate_motion(4.0, 100.0)  # the motion the streams were encoded from, on the same grid
    assert m.frame_count == 400 and np.allclose(m.time, truth.time_s[:400], atol=1e-9)
    errors = _tracked_rotation_errors_deg(m, {s: truth.quaternion[:400, truth.segment_index(s)] for _, s in trackers})
    assert max(errors.values()) < 0.5, errors  # WitMotion's int16 quaternion: 0.25 deg measured
    # orientation-only trackers: the pelvis stays at the standing height of a 1.75 m body
    np.testing.assert_allclose(m.trans, np.tile([0.0, 0.0, 0.530 * 1.75], (400, 1)), atol=1e-12)
    assert not m.foot_contacts.any() and m.valid.all()
    assert convert_file(path, tmp_path / "m.csv")["frames"] == 400
    import cli

    assert cli.main(["convert", str(path), str(tmp_path / "cli.npz"), "--as", "motion", "--fps", "50"]) == 0
    assert load_motion(tmp_path / "cli.npz").mocap_framerate == 50.0
    samples = np.load(convert_file(path, tmp_path / "s.npz") and tmp_path / "s.npz")  # .npz default: samples
    assert "xbus/MTData2/quaternion" in samples.files


def test_calibrate_then_convert_reproduces_the_tracked_segments_and_fills_the_rest(tmp_path):
    from body.motion import load_motion
    from jobs.convert import convert_file

    motion, still, sensors, truth = _scenario("npose")
    path = _write_session(tmp_path / "s.mcap", sensors, motion.time_s)
    calibrate_session(path, pose="npose", at_s=0.05, window_s=0.9)
    summary = convert_file(path, tmp_path / "m.npz", as_="motion", skeleton="height:1.6")
    assert summary["rate_hz"] == RATE_HZ and summary["skeleton"] == "height:1.6"
    m = load_motion(tmp_path / "m.npz")
    assert m.frame_count == len(motion.time_s) and np.allclose(m.time, motion.time_s, atol=1e-9)
    moving = ~still
    rotations = forward_kinematics(skeleton_from_height(1.6), m.poses).rotations
    errors = _tracked_rotation_errors_deg(m, {s: q for s, q in truth.items()}, rows=moving)
    assert max(errors.values()) < 1.0, errors
    # the untracked spine lies between the tracked pelvis and head: spine3 turns part of the way there
    from core.rotations import matrix_to_quat
    g = matrix_to_quat(rotations[moving])
    pelvis, spine3, head = (g[:, SMPL_JOINTS.index(j)] for j in ("pelvis", "spine3", "head"))
    whole = quat_angle_between(pelvis, head)
    turning = whole > np.radians(5.0)
    assert turning.any()
    assert (quat_angle_between(pelvis, spine3)[turning] < whole[turning]).all()


def test_a_tracker_gap_longer_than_the_limit_marks_frames_invalid(tmp_path):
    from body.calibration import MAX_GAP_S
    from body.motion import load_motion
    from jobs.convert import convert_file

    motion, still, sensors, _ = _scenario("npose")
    path = _write_session(tmp_path / "s.mcap", sensors, motion.time_s)
    calibrate_session(path, pose="npose", at_s=0.05, window_s=0.9)
    # rewrite with a 0.5 s hole in the head tracker
    hole = (motion.time_s > 1.5) & (motion.time_s < 2.0)
    times = motion.time_s
    kinds = {d: (k, n) for d, k, n, _ in TRACKERS}
    cal = open_session(path).metadata["calibration"]
    gapped = tmp_path / "gap.mcap"
    with SessionWriter(gapped) as writer:
        for device_id, (kind, name) in kinds.items():
            writer.add_device(device_id, kind, url="udp://:0", segment=name)
        for i, t in enumerate(times):
            ns = round(float(t) * NS_PER_S)
            for device_id, (kind, _) in kinds.items():
                if device_id == "head" and hole[i]:
                    continue
                writer.write_sample(device_id, Sample(kind, device_id, i, ns, ("imu",),
                                                      quaternion=sensors[device_id][i:i + 1], session_time_ns=ns), ns)
    add_session_metadata(gapped, "calibration", cal)
    convert_file(gapped, tmp_path / "m.npz", as_="motion")
    m = load_motion(tmp_path / "m.npz")
    inside = (m.time > 1.5 + 1 / RATE_HZ) & (m.time < 2.0 - 1 / RATE_HZ)
    assert MAX_GAP_S < 0.5 and not m.valid[inside].any() and m.valid[m.time < 1.4].all()
    assert m.provenance_names[m.provenance[inside][0]] == "gap"


def test_a_session_without_calibration_or_mvn_stream_says_to_calibrate(tmp_path):
    from jobs.convert import convert_file

    motion, _, sensors, _ = _scenario("npose")
    path = _write_session(tmp_path / "s.mcap", sensors, motion.time_s[:30])
    with pytest.raises(InputError, match=r"no calibration stored and no xsens-mvn stream.*cli\.py calibrate"):
        convert_file(path, tmp_path / "m.bvh")
    with pytest.raises(UsageError, match="--as samples"):
        convert_file(path, tmp_path / "m.csv", as_="samples")
    assert not (tmp_path / "m.bvh").exists()

"""convert_file: formats by extension, Motion npz / BVH / CSV outputs, the MVN rig from a Motion,
SMPL fits, MT Manager exports, a session's MVN stream, options and errors."""
from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from body.motion import Motion, load_motion, save_motion
from body.skeleton import forward_kinematics, skeleton_from_height
from core.conventions import SMPL_JOINTS
from core.errors import InputError, UsageError
from core.rotations import quat_to_matrix
from ingest.bvh import read_bvh
from ingest.csv_export import csv_header
from jobs.convert import convert_file


def _motion(t=25, seed=1):
    rng = np.random.default_rng(seed)
    poses = rng.normal(0, 0.4, (t, 72))
    trans = rng.normal(size=(t, 3))
    joints = forward_kinematics(skeleton_from_height(1.8), poses, trans).positions
    return Motion(poses=poses, trans=trans, joints=np.array(joints), time=np.arange(t) / 30.0, source="test")


@pytest.fixture
def motion_npz(tmp_path):
    path = tmp_path / "in.npz"
    save_motion(_motion(), path)
    return path


def test_mvnx_to_motion_npz_joints_are_the_mvnx_joint_points_within_1cm(real_data, tmp_path):
    from body.skeleton import MVN_TO_SMPL
    from core.conventions import MVN_SEGMENTS
    from ingest.mvnx import load_mvnx

    src = real_data / "xsens_upperbody_take.mvnx"
    assert convert_file(src, tmp_path / "take.npz") == {"frames": 112}
    m = load_motion(tmp_path / "take.npz")
    take = load_mvnx(src)
    segments = {s.label: s for s in take.file.subject.segments}
    rot = quat_to_matrix(take.orientation)
    for j, name in enumerate(SMPL_JOINTS):
        seg, point = MVN_TO_SMPL[name][1].split("/")
        i = MVN_SEGMENTS.index(seg)
        expected = take.position[:, i] + np.einsum("tij,j->ti", rot[:, i], segments[seg].point(point).position)
        assert np.linalg.norm(m.joints[:, j] - expected, axis=-1).max() < 0.01, name
    # the UpperBody take writes a constant 1 for its contacts: "unknown", so none are carried over
    assert not m.contacts_known and not m.foot_contacts.any()


def test_mvnx_to_bvh_keeps_the_mvn_rig_by_default_and_writes_smpl_on_request(real_data, tmp_path):
    src = real_data / "xsens_upperbody_take.mvnx"
    assert convert_file(src, tmp_path / "mvn.bvh")["rig"] == "mvn"
    assert read_bvh(tmp_path / "mvn.bvh").names[:2] == ["Hips", "Chest"]
    result = convert_file(src, tmp_path / "smpl.bvh", rig="smpl", skeleton="height:1.75", fps=30)
    assert result == {"rig": "smpl", "joints": 24, "frames": 56}
    bvh = read_bvh(tmp_path / "smpl.bvh")
    assert sorted(bvh.names) == sorted(SMPL_JOINTS) and bvh.frame_time_s == pytest.approx(1 / 30)


def test_motion_npz_to_npz_is_lossless_and_fps_resamples(motion_npz, tmp_path):
    convert_file(motion_npz, tmp_path / "same.npz")
    a, b = load_motion(motion_npz), load_motion(tmp_path / "same.npz")
    for key in ("poses", "trans", "joints", "time"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    convert_file(motion_npz, tmp_path / "60.npz", fps=60)
    r = load_motion(tmp_path / "60.npz")
    assert r.frame_count == 49 and r.mocap_framerate == 60.0
    np.testing.assert_allclose(r.trans[::2], a.trans, atol=1e-12)  # the original frames survive


def test_npz_to_bvh_and_back_through_files_is_lossless(motion_npz, tmp_path):
    convert_file(motion_npz, tmp_path / "m.bvh", unit="m", up="z", euler_order="YZX")
    convert_file(tmp_path / "m.bvh", tmp_path / "back.npz", joint_map="smpl")
    a, b = load_motion(motion_npz), load_motion(tmp_path / "back.npz")
    np.testing.assert_allclose(b.joints, a.joints, atol=1e-5)
    ra = forward_kinematics(skeleton_from_height(1.8), a.poses).rotations
    rb = forward_kinematics(skeleton_from_height(1.8), b.poses).rotations
    np.testing.assert_allclose(rb, ra, atol=1e-6)


def test_csv_has_the_documented_header_and_the_motions_values(motion_npz, tmp_path):
    assert convert_file(motion_npz, tmp_path / "m.csv") == {"frames": 25}
    with open(tmp_path / "m.csv", newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header == csv_header() and len(header) == 1 + 24 * 7
    assert header[:9] == ["time", "pelvis_x", "pelvis_y", "pelvis_z", "pelvis_qw", "pelvis_qx", "pelvis_qy",
                          "pelvis_qz", "left_hip_x"]
    values = np.array(rows[1:], dtype=float)
    m = load_motion(motion_npz)
    np.testing.assert_allclose(values[:, 0], m.time, atol=1e-9)
    k = header.index("right_elbow_x")
    np.testing.assert_allclose(values[:, k:k + 3], m.joints[:, SMPL_JOINTS.index("right_elbow")], atol=1e-9)
    # the pelvis quaternion is the root rotation, with w >= 0
    q = values[:, 4:8]
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(quat_to_matrix(q), forward_kinematics(skeleton_from_height(1.8), m.poses).rotations[:, 0],
                               atol=1e-8)


def test_impossible_pairs_and_options_are_usage_errors_and_write_nothing(motion_npz, tmp_path):
    out = tmp_path / "out.bvh"
    cases = [
        dict(source=motion_npz, target=tmp_path / "x.mvnx"),
        dict(source=tmp_path / "a.txt", target=tmp_path / "b.npz"),
        dict(source=motion_npz, target=tmp_path / "x.csv", rig="smpl"),
        dict(source=motion_npz, target=out, as_="motion"),
        dict(source=tmp_path / "export.txt", target=tmp_path / "x.npz"),
        dict(source=tmp_path / "export.txt", target=tmp_path / "x.csv", rig="smpl"),
        dict(source=motion_npz, target=out, rig="nonsense"),
        dict(source=motion_npz, target=out, skeleton="mvnx"),
        dict(source=motion_npz, target=out, skeleton="height:tall"),
        dict(source=motion_npz, target=out, fps=-1),
        dict(source=motion_npz, target=out, device_id="suit"),
        dict(source=motion_npz, target=out, unit="inch"),
        dict(source=motion_npz, target=out, up="x"),
    ]
    for case in cases:
        with pytest.raises(UsageError):
            convert_file(**case)
    assert list(tmp_path.iterdir()) == [motion_npz]


def test_bad_input_files_are_input_errors_naming_the_file(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="bad.npz"):
        convert_file(bad, tmp_path / "out.bvh")
    bvh = tmp_path / "bad.bvh"
    bvh.write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n")
    with pytest.raises(InputError, match="bad.bvh"):
        convert_file(bvh, tmp_path / "out.npz")
    assert not (tmp_path / "out.bvh").exists() and not (tmp_path / "out.npz").exists()


# ---- the MVN rig from a Motion --------------------------------------------------------------------
HANDS = [SMPL_JOINTS.index("left_hand"), SMPL_JOINTS.index("right_hand")]
NOT_HANDS = [j for j in range(24) if j not in HANDS]


def test_motion_to_the_mvn_rig_has_mvns_hierarchy_and_channels_and_reads_back_to_its_joints(motion_npz, tmp_path):
    from body.mvn import MVN_BVH_RIG

    assert convert_file(motion_npz, tmp_path / "mvn.bvh", rig="mvn") == {"rig": "mvn", "joints": 23, "frames": 25}
    bvh = read_bvh(tmp_path / "mvn.bvh")
    assert bvh.names == [r.name for r in MVN_BVH_RIG]
    assert [bvh.names[j.parent] if j.parent >= 0 else None for j in bvh.joints] == [r.parent for r in MVN_BVH_RIG]
    assert bvh.joints[0].channels == ("Xposition", "Yposition", "Zposition", "Yrotation", "Xrotation", "Zrotation")
    assert all(j.channels == ("Yrotation", "Xrotation", "Zrotation") for j in bvh.joints[1:])
    # cm, Y up: the rest figure is about 1.8 m tall (hips to head top plus legs)
    rest_y = np.cumsum([j.offset[1] for j in bvh.joints[:7]])[-1] + bvh.joints[6].end_site[1]
    assert 70 < rest_y < 100  # pelvis to the top of the head of a 1.8 m body, in cm
    convert_file(tmp_path / "mvn.bvh", tmp_path / "back.npz", joint_map="xsens")
    a, b = load_motion(motion_npz), load_motion(tmp_path / "back.npz")
    # same proportions on both sides: every joint comes back (the hands follow the wrists and
    # sit where the height skeleton puts them)
    np.testing.assert_allclose(b.joints, a.joints, atol=1e-4)


def test_mvnx_take_to_the_mvn_rig_from_its_motion_reads_back_within_a_few_cm(real_data, tmp_path):
    src = real_data / "xsens_upperbody_take.mvnx"
    convert_file(src, tmp_path / "take.npz")
    convert_file(tmp_path / "take.npz", tmp_path / "take.bvh", rig="mvn")
    ours, mvn = read_bvh(tmp_path / "take.bvh"), read_bvh(real_data / "xsens_upperbody_take.bvh")
    assert ours.names == mvn.names and [j.channels for j in ours.joints] == [j.channels for j in mvn.joints]
    convert_file(tmp_path / "take.bvh", tmp_path / "back.npz", joint_map="xsens")
    a, b = load_motion(tmp_path / "take.npz"), load_motion(tmp_path / "back.npz")
    error = np.linalg.norm(b.joints - a.joints, axis=-1)
    # every joint the MVN rig has comes back to 1 mm; the SMPL hands (MVN's palm points, absent from
    # the rig) come back where the default proportions put them: 2.3 cm measured, held to 3 cm
    assert error[:, NOT_HANDS].max() < 1e-3
    assert error[:, HANDS].max() < 0.03


# ---- SMPL fits and MT Manager exports --------------------------------------------------------------
def test_flat_fits_npz_becomes_a_motion_keeping_time_and_invalid_frames(tmp_path):
    poses = np.zeros((4, 72))
    poses[:, 0] = [0.0, 0.1, 0.2, 0.3]
    trans = np.column_stack([np.zeros(4), np.zeros(4), np.full(4, 0.9)])
    np.savez(tmp_path / "fits.npz", poses=poses, trans=trans, betas=np.zeros(10), time=[0.0, 0.5, 1.0, 1.5],
             valid=[True, False, True, True])
    assert convert_file(tmp_path / "fits.npz", tmp_path / "m.npz") == {"frames": 4}
    m = load_motion(tmp_path / "m.npz")
    np.testing.assert_allclose(m.time, [0.0, 0.5, 1.0, 1.5])
    assert m.valid.tolist() == [True, False, True, True]
    np.testing.assert_allclose(m.joints[:, 0], trans, atol=1e-12)  # height skeleton: the pelvis is trans


def test_fit_sequence_folder_converts_to_bvh(tmp_path):
    from tests.test_smpl_fits import sequence

    seq = sequence(tmp_path)
    assert convert_file(seq, tmp_path / "fits.bvh", skeleton="height:1.6")["frames"] == 3
    assert read_bvh(tmp_path / "fits.bvh").frame_time_s == pytest.approx(0.5)


def test_mt_manager_export_becomes_a_csv_of_its_samples(tmp_path):
    from tests.test_mtmanager import export

    path = export(tmp_path, "\t", "euler")
    assert convert_file(path, tmp_path / "imu.csv") == {"rows": 2}
    with open(tmp_path / "imu.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["time", "qw", "qx", "qy", "qz", "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"]
    values = np.array(rows[1:], dtype=float)
    # SampleTimeFine 4294967290 then 10: it wraps, 16 ticks of 100 us
    np.testing.assert_allclose(values[:, 0], [0.0, 0.0016], atol=1e-12)
    c = np.cos(np.pi / 4)
    np.testing.assert_allclose(np.abs(values[:, 1:5]), [[1, 0, 0, 0], [c, 0, 0, c]], atol=1e-9)  # yaw 90 deg
    np.testing.assert_allclose(values[:, 5:8], [[0.1, 0.2, 9.81], [0.0, 0.0, 9.8]])
    np.testing.assert_allclose(values[1, 8:11], [0.0, 0.0, 1.5])


# ---- a session's MVN stream -------------------------------------------------------------------------
def record_streams(path: Path, devices) -> Path:
    """A session holding shipped streams (data/streams) as they decode: devices = (kind, segment or
    None); session time = device time since the device's first sample, as the recorder's clock
    estimate gives for streams that start together (all shipped streams start at motion time 0)."""
    from core.samples import Sample
    from devices.decoding import decode_capture
    from devices.registry import KINDS
    from ingest.session import SessionWriter
    from ingest.session_format import device_message_json
    from sim.streams import stream_path
    from tests.conftest import STREAMS

    with SessionWriter(path) as writer:
        writer.add_metadata("subject", {"name": "demo", "height_m": "1.75"})
        for kind, segment in devices:
            writer.add_device(kind, kind, url="test://", segment=segment)
            items = list(decode_capture(KINDS[kind], stream_path(STREAMS, KINDS[kind])))
            first = next(i.device_time_ns for i in items if isinstance(i, Sample))
            t = 0
            for item in items:
                if isinstance(item, Sample):
                    t = item.device_time_ns - first
                    writer.write_sample(kind, dataclasses.replace(item, session_time_ns=t), t)
                else:
                    writer.write_event(kind, t, device_message_json(item))
    return path


def test_session_mvn_stream_becomes_a_motion_on_the_streams_own_skeleton(tmp_path):
    from body.skeleton import MVN_TO_SMPL, REST_TO_WORLD, Skeleton
    from core.rotations import matrix_to_quat, quat_angle_between, quat_multiply
    from devices.mvn import JOINT_OF_SEGMENT
    from sim.segment_motion import generate_motion

    SEGMENT_OF_JOINT = {joint: segment for segment, joint in JOINT_OF_SEGMENT.items()}
    session = record_streams(tmp_path / "s.mcap", [("xsens-mvn", None), ("xbus", "Pelvis")])
    summary = convert_file(session, tmp_path / "m.npz", as_="motion")
    assert summary["from"] == "xsens-mvn" and summary["skeleton"] == "stream segment points"
    assert summary["frames"] == 240 and summary["rate_hz"] == 60.0
    m = load_motion(tmp_path / "m.npz")
    truth = generate_motion(4.0, 60.0)  # what the shipped stream was encoded from
    glob = forward_kinematics(Skeleton(np.zeros((24, 3))), m.poses).rotations
    r2w = matrix_to_quat(REST_TO_WORLD)
    for j, name in enumerate(SMPL_JOINTS):
        segments = MVN_TO_SMPL[name][0]
        if len(segments) == 1:  # spine1 is the mean of L5 and L3
            expected = quat_multiply(truth.quaternion[:, truth.segment_index(segments[0])], r2w)
            assert np.degrees(quat_angle_between(matrix_to_quat(glob[:, j]), expected)).max() < 1e-3, name
        if name in ("left_hand", "right_hand"):
            continue  # the stream has no palm points: hands from proportions (test_skeleton.py)
        # an SMPL joint sits on an MVN joint point: in simulate's skeleton the origin of the segment
        # that joint carries (jLeftKnee: LeftLowerLeg), the pelvis on the Pelvis origin
        point = MVN_TO_SMPL[name][1].split("/")[1]
        segment = SEGMENT_OF_JOINT.get(point, "Pelvis")
        np.testing.assert_allclose(m.joints[:, j], truth.position[:, truth.segment_index(segment)], atol=1e-3,
                                   err_msg=name)
    assert summary["device_id"] == "xsens-mvn"
    assert convert_file(session, tmp_path / "m.csv", device_id="xsens-mvn")["frames"] == 240
    with pytest.raises(UsageError, match="not an xsens-mvn device"):
        convert_file(session, tmp_path / "x.csv", device_id="xbus")

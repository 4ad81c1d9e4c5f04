"""MVN's joint angles and MVN-rig BVH export reproduced from MVNX (body/mvn.py).

Real-data tests compare with the MVNX jointAngle fields and MVN's own BVH export of the same take
(../shared/data/real); the synthetic tests build a take from sim.segment_motion's ground truth.
"""
from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from body.mvn import MVN_BVH_RIG
from core.conventions import FRAME_TO_WORLD, MVN_PARENTS, MVN_SEGMENTS
from core.rotations import (
    matrix_to_quat,
    quat_angle_between,
    quat_from_axis_angle,
    quat_multiply,
)
from ingest.bvh import format_bvh, parse_bvh, read_bvh
from ingest.mvnx import (
    MvnxFile,
    MvnxFrame,
    MvnxJoint,
    MvnxPoint,
    MvnxSegment,
    MvnxSubject,
    MvnxTake,
    load_mvnx,
)
from ingest.mvnx_motion import joint_angles, mvnx_to_bvh
from sim.segment_motion import MVN_OFFSETS_M, generate_motion

TAKE = "xsens_upperbody_take.mvnx"
EXPORT = "xsens_upperbody_take.bvh"

# Max |error| (deg) per joint over all frames, as measured (module docstring); the bound is the
# issue's 0.1 deg everywhere: the spine, neck, head and legs were the target, the arms hold it too.
JOINT_ANGLE_TOLERANCE_DEG = 0.1
JOINT_LABELS = ("jL5S1", "jL4L3", "jL1T12", "jT9T8", "jT1C7", "jC1Head", "jRightT4Shoulder", "jRightShoulder",
                "jRightElbow", "jRightWrist", "jLeftT4Shoulder", "jLeftShoulder", "jLeftElbow", "jLeftWrist",
                "jRightHip", "jRightKnee", "jRightAnkle", "jRightBallFoot", "jLeftHip", "jLeftKnee",
                "jLeftAnkle", "jLeftBallFoot")
# shared/data/real/README.md's tolerances per BVH joint (deg): trunk, legs, right arm 0.5, neck and
# head 1.0, left arm 5. With MVN's frame alignment the export is met far closer (0.001 deg).
BVH_TOLERANCE_DEG = {r.name: 0.5 for r in MVN_BVH_RIG} | {"Neck": 1.0, "Head": 1.0} | {
    n: 5.0 for n in ("LeftCollar", "LeftShoulder", "LeftElbow", "LeftWrist")}
OFFSET_TOLERANCE_CM = 0.1  # 1 mm
RELATIVE_POSITION_TOLERANCE_CM = 0.1


@cache
def _real(folder: str) -> tuple[MvnxTake, object]:
    return load_mvnx(Path(folder) / TAKE), read_bvh(Path(folder) / EXPORT)


def _wrap_deg(d: np.ndarray) -> np.ndarray:
    return (d + 180.0) % 360.0 - 180.0


# ---- joint angles against the MVNX jointAngle fields -------------------------------------------
@pytest.mark.parametrize("field,sequence", [("joint_angle_deg", "ZXY"), ("joint_angle_xzy_deg", "XZY")])
@pytest.mark.parametrize("label", JOINT_LABELS)
def test_joint_angles_reproduce_mvnx_within_0_1_deg_on_every_frame(real_data, label, field, sequence):
    take, _ = _real(str(real_data))
    j = [jt.label for jt in take.file.subject.joints].index(label)
    ours = joint_angles(take, sequence=sequence)[:, j]
    err = np.abs(_wrap_deg(ours - take.arrays[field][:, j])).max()
    assert take.frame_count == 112
    assert err <= JOINT_ANGLE_TOLERANCE_DEG, f"{label} {sequence}: max error {err:.4f} deg"


def test_joint_angles_are_nontrivial_on_the_spine_and_arms_of_the_real_take(real_data):
    # guards the test above against a take whose angles are all zero (only the legs are)
    take, _ = _real(str(real_data))
    span = np.abs(take.arrays["joint_angle_deg"]).max(axis=0).max(axis=1)
    labels = [jt.label for jt in take.file.subject.joints]
    assert span[labels.index("jL5S1")] > 10 and span[labels.index("jLeftElbow")] > 90


def _two_segment_take(child_rotation: np.ndarray) -> MvnxTake:
    """A one-frame take of the 23 segments at identity but L5 rotated by child_rotation (w,x,y,z)."""
    orientation = np.tile([1.0, 0.0, 0.0, 0.0], (1, len(MVN_SEGMENTS), 1))
    orientation[0, 1:7] = child_rotation  # L5 .. Head follow, so only jL5S1 bends
    return _synthetic_take(orientation, np.zeros((1, len(MVN_SEGMENTS), 3)))


def test_forward_flexion_of_the_lumbar_joint_reads_positive_about_z():
    # MVN's clinical convention: flexion positive, about the joint z (lateral) axis
    forward = quat_from_axis_angle(np.array([0.0, np.deg2rad(30.0), 0.0]))  # about segment y (left)
    angles = joint_angles(_two_segment_take(forward))[0, 0]
    np.testing.assert_allclose(angles, [0.0, 0.0, 30.0], atol=1e-9)


def test_axial_rotation_and_lateral_bending_land_on_joint_y_and_x():
    twist = quat_from_axis_angle(np.array([0.0, 0.0, np.deg2rad(20.0)]))  # about segment z (up)
    bend = quat_from_axis_angle(np.array([np.deg2rad(-15.0), 0.0, 0.0]))  # about segment x (forward)
    np.testing.assert_allclose(joint_angles(_two_segment_take(twist))[0, 0], [0.0, 20.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(joint_angles(_two_segment_take(bend))[0, 0], [-15.0, 0.0, 0.0], atol=1e-9)


def test_unknown_angle_sequence_is_refused():
    with pytest.raises(ValueError):
        joint_angles(_two_segment_take(np.array([1.0, 0, 0, 0])), sequence="YXZ")


# ---- the MVN-rig BVH against MVN's own export --------------------------------------------------
def test_bvh_hierarchy_channels_and_offsets_match_mvn_export_within_1_mm(real_data):
    take, ref = _real(str(real_data))
    ours = mvnx_to_bvh(take)
    assert ours.names == ref.names
    assert [j.parent for j in ours.joints] == [j.parent for j in ref.joints]
    assert [j.channels for j in ours.joints] == [j.channels for j in ref.joints]
    assert ours.joints[0].channels[:3] == ("Xposition", "Yposition", "Zposition")
    np.testing.assert_allclose(ours.offsets, ref.offsets, atol=OFFSET_TOLERANCE_CM)
    for a, b in zip(ours.joints, ref.joints):
        assert (a.end_site is None) == (b.end_site is None), a.name
        if a.end_site is not None:
            np.testing.assert_allclose(a.end_site, b.end_site, atol=OFFSET_TOLERANCE_CM)
    assert ours.frame_count == ref.frame_count == take.frame_count
    assert ours.frame_time_s == pytest.approx(ref.frame_time_s, abs=1e-6)


@pytest.mark.parametrize("name", [r.name for r in MVN_BVH_RIG])
def test_bvh_global_rotations_match_mvn_export_within_readme_tolerance(real_data, name):
    take, ref = _real(str(real_data))
    ours = mvnx_to_bvh(take)
    j = ref.names.index(name)
    got = matrix_to_quat(ours.global_transforms().rotations[:, j])
    want = matrix_to_quat(ref.global_transforms().rotations[:, j])
    err = np.rad2deg(quat_angle_between(got, want))
    assert err[0] < 0.01, f"{name}: rest frame differs by {err[0]:.3f} deg"
    assert err.max() <= BVH_TOLERANCE_DEG[name], f"{name}: max {err.max():.3f} deg"
    assert err.max() < 0.01  # measured: the exports agree to the files' rounding


def test_bvh_positions_relative_to_the_root_match_mvn_export(real_data):
    take, ref = _real(str(real_data))
    ours = mvnx_to_bvh(take).global_transforms()
    theirs = ref.global_transforms()
    rel_ours = ours.positions - ours.positions[:, :1]
    rel_theirs = theirs.positions - theirs.positions[:, :1]
    np.testing.assert_allclose(rel_ours, rel_theirs, atol=RELATIVE_POSITION_TOLERANCE_CM)
    for j, end in theirs.end_sites.items():
        np.testing.assert_allclose(ours.end_sites[j] - ours.positions[:, 0], end - theirs.positions[:, 0],
                                   atol=RELATIVE_POSITION_TOLERANCE_CM)


def test_bvh_root_is_the_mvnx_pelvis_in_cm_with_the_tpose_rest_frame_first(real_data):
    take, ref = _real(str(real_data))
    ours = mvnx_to_bvh(take)
    pelvis = take.position[1:, 0]
    np.testing.assert_allclose(ours.motion[1:, :3], pelvis[:, [1, 2, 0]] * 100.0, atol=1e-3)
    rest_height = take.file.special_frames["tpose"].position[0, 2] * 100.0
    assert ours.motion[0, 1] == pytest.approx(rest_height, abs=1e-3)
    assert ref.motion[0, 1] == pytest.approx(rest_height, abs=1e-3)  # 86.4 cm in MVN's export too


def test_bvh_text_round_trip_keeps_the_export(real_data):
    take, ref = _real(str(real_data))
    again = parse_bvh(format_bvh(mvnx_to_bvh(take)))
    np.testing.assert_allclose(again.motion, ref.motion, atol=2e-3)


# ---- synthetic take from the simulator's ground truth ------------------------------------------
END_SITES = {"Head": ("pTopOfHead", (0.0, 0.0, 0.18)), "RightHand": ("pRightTopOfHand", (0.0, -0.16, 0.0)),
             "LeftHand": ("pLeftTopOfHand", (0.0, 0.16, 0.0)), "RightToe": ("pRightToe", (0.05, 0.0, -0.01)),
             "LeftToe": ("pLeftToe", (0.05, 0.0, -0.01))}


def _synthetic_take(orientation: np.ndarray, position: np.ndarray) -> MvnxTake:
    """An MvnxTake of the simulator's 23-segment skeleton (MVN_OFFSETS_M) with identity special frames."""
    points: dict[str, list[MvnxPoint]] = {s: [] for s in MVN_SEGMENTS}
    joints = []
    for s, name in enumerate(MVN_SEGMENTS):
        if s == 0:
            points[name].append(MvnxPoint("pHipOrigin", np.zeros(3)))
            continue
        parent = MVN_SEGMENTS[MVN_PARENTS[s]]
        label = f"j{name}"
        points[parent].append(MvnxPoint(label, MVN_OFFSETS_M[s].copy()))
        points[name].append(MvnxPoint(label, np.zeros(3)))
        joints.append(MvnxJoint(label, f"{parent}/{label}", f"{name}/{label}"))
    for seg, (label, where) in END_SITES.items():
        points[seg].append(MvnxPoint(label, np.array(where)))
    segments = tuple(MvnxSegment(n, i + 1, tuple(points[n])) for i, n in enumerate(MVN_SEGMENTS))
    subject = MvnxSubject("synthetic", 60.0, len(MVN_SEGMENTS), "FullBody", "", "", "", {}, segments, (),
                          tuple(joints), (), ())
    identity = np.tile([1.0, 0.0, 0.0, 0.0], (len(MVN_SEGMENTS), 1))
    rest_position = position[0] - position[0, :1] + np.array([0.0, 0.0, 0.93])
    special = {kind: MvnxFrame(kind, 0, None, None, 0, orientation=identity, position=rest_position)
               for kind in ("identity", "tpose", "tpose-isb")}
    file = MvnxFile(None, "4", "", "", "", subject, special)  # type: ignore[arg-type]
    T = orientation.shape[0]
    return MvnxTake(file, np.arange(T), np.arange(T), ("",) * T, np.arange(T),
                    {"orientation": orientation, "position": position})


def test_synthetic_take_bvh_global_rotations_and_positions_reproduce_the_segments():
    motion = generate_motion(duration_s=2.0, rate_hz=60.0)
    take = _synthetic_take(motion.quaternion, motion.position)
    bvh = mvnx_to_bvh(take)
    pose = bvh.global_transforms()
    to_bvh = FRAME_TO_WORLD["YUP"].T  # BVH (x, y, z) = world (y, z, x)
    m = matrix_to_quat(to_bvh)
    expected = quat_multiply(quat_multiply(m, motion.quaternion[1:]), m * np.array([1.0, -1, -1, -1]))
    order = [MVN_SEGMENTS.index(r.segment) for r in MVN_BVH_RIG]
    err = np.rad2deg(quat_angle_between(matrix_to_quat(pose.rotations[1:]), expected[:, order]))
    assert err.max() < 1e-4  # arccos near 1 resolves about 1e-6 deg
    rel = (motion.position[1:, order] - motion.position[1:, :1]) @ to_bvh.T * 100.0
    np.testing.assert_allclose(pose.positions[1:] - pose.positions[1:, :1], rel, atol=1e-6)
    # the rest frame is the (identity) tpose: every global rotation is the identity
    assert np.rad2deg(quat_angle_between(matrix_to_quat(pose.rotations[0]), np.array([1.0, 0, 0, 0]))).max() < 1e-4


def test_synthetic_take_joint_angles_of_a_still_identity_pose_are_zero():
    take = _two_segment_take(np.array([1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(joint_angles(take), 0.0, atol=1e-9)

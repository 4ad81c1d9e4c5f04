"""Retargeting: MVNX -> SMPL, SMPL rig BVH round trips, BVH -> SMPL through name maps and rest alignment."""
from __future__ import annotations

import json

import numpy as np
import pytest

from body.motion import Motion
from body.retarget import (
    CMU_BVH_MAP,
    motion_from_bvh,
    motion_to_rig_bvh,
    motion_to_smpl_bvh,
    skeleton_from_motion,
)
from body.rig import Bvh, BvhJoint
from body.skeleton import (
    MVN_TO_SMPL,
    forward_kinematics,
    pose_to_matrices,
    skeleton_from_height,
)
from core.conventions import SMPL_JOINTS
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_angle_between
from ingest.bvh import format_bvh, parse_bvh, read_bvh
from ingest.motion_files import load_joint_map
from ingest.mvnx_motion import motion_from_mvnx
from tests.conftest import mvnx_joint_point

J = {n: i for i, n in enumerate(SMPL_JOINTS)}


def _random_motion(t=40, seed=3, height=1.7):
    rng = np.random.default_rng(seed)
    poses = rng.normal(0, 0.5, (t, 72))
    trans = rng.normal(0, 1.0, (t, 3))
    joints = forward_kinematics(skeleton_from_height(height), poses, trans).positions
    return Motion(poses=poses, trans=trans, joints=np.array(joints), time=np.arange(t) / 50.0)


def _pose_error(a: np.ndarray, b: np.ndarray) -> float:
    qa, qb = (matrix_to_quat(pose_to_matrices(p)) for p in (a, b))
    return float(quat_angle_between(qa, qb).max())


@pytest.fixture
def take(real_data):
    from ingest.mvnx import load_mvnx
    return load_mvnx(real_data / "xsens_upperbody_take.mvnx")


def test_mvnx_motion_joints_match_the_mvnx_joint_points_within_1cm_on_every_frame(take):
    m = motion_from_mvnx(take)
    for name in SMPL_JOINTS:
        expected = mvnx_joint_point(take, *MVN_TO_SMPL[name][1].split("/"))
        error = np.linalg.norm(m.joints[:, J[name]] - expected, axis=-1).max()
        assert error < 0.01, f"{name}: {error * 1000:.1f} mm"
    assert m.frame_count == take.frame_count and m.mocap_framerate == 60.0
    np.testing.assert_allclose(m.time, take.time_ms / 1000.0)


def test_skeleton_recovered_from_a_motion_is_the_one_that_made_it():
    m = _random_motion()
    np.testing.assert_allclose(skeleton_from_motion(m).offsets, skeleton_from_height(1.7).offsets, atol=1e-12)


@pytest.mark.parametrize("up", ["y", "z"])
@pytest.mark.parametrize("unit", ["cm", "m"])
@pytest.mark.parametrize("order", ["ZXY", "YXZ", "XYZ"])
def test_motion_to_smpl_rig_bvh_text_and_back_is_lossless_to_1e4_rad(up, unit, order):
    m = _random_motion()
    bvh = parse_bvh(format_bvh(motion_to_smpl_bvh(m, euler_order=order, unit=unit, up=up)))
    assert [j.name for j in bvh.joints][:4] == ["pelvis", "left_hip", "left_knee", "left_ankle"]
    assert sorted(bvh.names) == sorted(SMPL_JOINTS)
    back = motion_from_bvh(bvh, "smpl")
    assert _pose_error(back.poses, m.poses) < 1e-4
    np.testing.assert_allclose(back.trans, m.trans, atol=2e-5)  # 6 decimals of the file unit
    np.testing.assert_allclose(back.joints, m.joints, atol=1e-4)
    np.testing.assert_allclose(back.time, m.time, atol=1e-12)


def test_upright_smpl_rest_pose_is_the_bvh_rest_pose_all_channels_zero_in_both_up_axes():
    from body.skeleton import REST_TO_WORLD
    from core.rotations import quat_to_axis_angle

    sk = skeleton_from_height(1.7)
    poses = np.zeros((1, 72))
    poses[0, :3] = quat_to_axis_angle(matrix_to_quat(REST_TO_WORLD))  # standing upright, facing world +x
    m = Motion(poses=poses, trans=np.zeros((1, 3)),
               joints=np.array(forward_kinematics(sk, poses).positions), time=np.zeros(1))
    for up, axis in (("y", 1), ("z", 2)):
        bvh = motion_to_smpl_bvh(m, sk, up=up, unit="m")
        rotation_columns = [sl.start + k for j, sl in zip(bvh.joints, bvh.channel_slices())
                            for k, c in enumerate(j.channels) if c.endswith("rotation")]
        np.testing.assert_allclose(bvh.motion[0, rotation_columns], 0.0, atol=1e-9)
        head = bvh.global_transforms().positions[0, bvh.names.index("head")]
        assert head[axis] == pytest.approx(sk.rest_joints()[J["head"], 1], abs=1e-9), up


def _cmu_bvh(frames: np.ndarray) -> Bvh:
    """A hand-written CMU-named rig (cm, Y up, facing +z): hip at 90 cm, the buttock joints offset sideways."""
    spec = [  # name, parent, offset cm
        ("hip", None, (0, 0, 0)), ("abdomen", "hip", (0, 10, 0)), ("chest", "abdomen", (0, 25, 0)),
        ("neck", "chest", (0, 20, 0)), ("head", "neck", (0, 10, 0)),
        ("lCollar", "chest", (3, 15, 0)), ("lShldr", "lCollar", (15, 0, 0)), ("lForeArm", "lShldr", (28, 0, 0)),
        ("lHand", "lForeArm", (25, 0, 0)),
        ("rCollar", "chest", (-3, 15, 0)), ("rShldr", "rCollar", (-15, 0, 0)), ("rForeArm", "rShldr", (-28, 0, 0)),
        ("rHand", "rForeArm", (-25, 0, 0)),
        ("lButtock", "hip", (9, 0, 0)), ("lThigh", "lButtock", (0, -5, 0)), ("lShin", "lThigh", (0, -40, 0)),
        ("lFoot", "lShin", (0, -40, 0)),
        ("rButtock", "hip", (-9, 0, 0)), ("rThigh", "rButtock", (0, -5, 0)), ("rShin", "rThigh", (0, -40, 0)),
        ("rFoot", "rShin", (0, -40, 0)),
    ]
    names = [s[0] for s in spec]
    joints = [BvhJoint(n, -1 if p is None else names.index(p), np.array(o, float),
                       ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation") if p is None
                       else ("Zrotation", "Xrotation", "Yrotation")) for n, p, o in spec]
    return Bvh(joints, 1 / 120, frames)


def test_cmu_named_bvh_maps_by_preset_with_rest_positions_and_rotations():
    frames = np.zeros((2, 6 + 20 * 3))
    frames[:, 1] = 90.0  # hip 90 cm up
    names = [j.name for j in _cmu_bvh(frames).joints]
    col = 6 + 3 * (names.index("lForeArm") - 1)
    frames[1, col] = 90.0  # left elbow: Zrotation 90 deg (forearm up, about the forward axis)
    m = motion_from_bvh(_cmu_bvh(frames))  # preset chosen by the joint names
    # rest: SMPL joints on the CMU joints, Z up, facing +x; left (file +x) is world +y
    np.testing.assert_allclose(m.joints[0, J["pelvis"]], [0, 0, 0.9], atol=1e-12)
    np.testing.assert_allclose(m.joints[0, J["left_hip"]], [0, 0.09, 0.85], atol=1e-12)
    np.testing.assert_allclose(m.joints[0, J["left_wrist"]], [0, 0.71, 1.4], atol=1e-12)
    # the unmapped spine2 sits half way between abdomen and chest
    np.testing.assert_allclose(m.joints[0, J["spine2"]], [0, 0, 1.125], atol=1e-12)
    # frame 1: the forearm turned up about the forward axis, the wrist 25 cm above the elbow
    np.testing.assert_allclose(m.joints[1, J["left_wrist"]] - m.joints[1, J["left_elbow"]], [0, 0, 0.25], atol=1e-9)
    assert m.mocap_framerate == pytest.approx(120.0)


def test_rest_alignment_turns_a_different_skeleton_onto_the_rigs_bone_directions():
    frames = np.zeros((1, 66))
    sk = skeleton_from_height(1.75)
    m = motion_from_bvh(_cmu_bvh(frames), CMU_BVH_MAP, sk)
    # the height skeleton's bones, laid along the rig's rest bones: upper arm along world +y (left)
    upper = m.joints[0, J["left_elbow"]] - m.joints[0, J["left_shoulder"]]
    np.testing.assert_allclose(upper / np.linalg.norm(upper), [0, 1, 0], atol=1e-9)
    shin = m.joints[0, J["left_ankle"]] - m.joints[0, J["left_knee"]]
    np.testing.assert_allclose(shin / np.linalg.norm(shin), [0, 0, -1], atol=1e-9)


def test_xsens_bvh_gives_the_joints_of_the_same_takes_mvnx_within_1cm(real_data, take):
    from_bvh = motion_from_bvh(read_bvh(real_data / "xsens_upperbody_take.bvh"))
    from_mvnx = motion_from_mvnx(take)
    # BVH frame k is MVNX frame k from k = 1 (frame 0 is MVN's rest pose: body/mvn.py), and the
    # hips differ in height (README), so positions are compared relative to the pelvis. 1 cm holds
    # the spine: the BVH map drives spine1 by Chest (L5) alone, the MVNX mapping by the mean of L5
    # and L3 (measured 1.7 mm). SMPL's hands (the palm) have no MVN BVH joint and are left out.
    rel_b = from_bvh.joints[1:] - from_bvh.joints[1:, :1]
    rel_m = from_mvnx.joints[1:] - from_mvnx.joints[1:, :1]
    body = [i for i, n in enumerate(SMPL_JOINTS) if not n.endswith("_hand")]
    error = np.linalg.norm(rel_b[:, body] - rel_m[:, body], axis=-1)
    assert error.max() < 0.01, f"{SMPL_JOINTS[body[int(error.max(0).argmax())]]}: {error.max() * 1000:.1f} mm"


def test_motion_onto_the_xsens_rig_reads_back_to_the_same_joints(real_data, take):
    m = motion_from_mvnx(take)
    rig = read_bvh(real_data / "xsens_upperbody_take.bvh")
    out = parse_bvh(format_bvh(motion_to_rig_bvh(m, rig)))
    assert out.names == rig.names and [j.channels for j in out.joints] == [j.channels for j in rig.joints]
    back = motion_from_bvh(out)
    body = [i for i, n in enumerate(SMPL_JOINTS) if not n.endswith("_hand")]
    np.testing.assert_allclose(back.joints[:, body], m.joints[:, body], atol=1e-4)


def test_joint_maps_refuse_unknown_smpl_names_doubles_bad_json_and_a_missing_pelvis(tmp_path):
    with pytest.raises(InputError, match="not SMPL joints"):
        load_joint_map({"hip": "pelvis", "x": "tail"})
    with pytest.raises(InputError, match="several"):
        load_joint_map({"a": "pelvis", "b": "pelvis"})
    bad = tmp_path / "map.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="map.json"):
        load_joint_map(bad)
    bad.write_text(json.dumps(["hip"]))
    with pytest.raises(InputError, match="JSON object"):
        load_joint_map(bad)
    with pytest.raises(UsageError, match="no such"):
        load_joint_map(tmp_path / "missing.json")
    with pytest.raises(InputError, match="pelvis"):
        motion_from_bvh(_cmu_bvh(np.zeros((1, 66))), {"abdomen": "spine1"})


def test_user_map_file_renames_joints(tmp_path):
    bvh = _cmu_bvh(np.zeros((1, 66)))
    renamed = Bvh([BvhJoint("Root" if j.name == "hip" else j.name, j.parent, j.offset, j.channels) for j in bvh.joints],
                  bvh.frame_time_s, bvh.motion)
    path = tmp_path / "map.json"
    path.write_text(json.dumps({**{k: v for k, v in CMU_BVH_MAP.items() if k != "hip"}, "Root": "pelvis"}))
    a, b = motion_from_bvh(bvh), motion_from_bvh(renamed, load_joint_map(path))  # the file read by ingest
    np.testing.assert_allclose(a.joints, b.joints, atol=1e-12)

"""The chair: pose files in three rotation encodings, the robust session pose, the mesh, contacts.

Ground truth: rotations built with scipy from known axis-angle vectors, noise and outliers of known
size; a box mesh written with open3d whose top face is the seat at a known height.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from body.fits import ChairPoses
from body.skeleton import JOINT_INDEX
from core.errors import InputError
from fusion.chair import CHAIR_CONTACT_JOINTS, average_chair_pose, chair_contacts
from ingest.chairs import load_chair_mesh, load_chair_poses, save_chair_points, save_chair_poses

TRUE_ROTVEC = np.array([0.1, -0.2, 1.3])
TRUE_T = np.array([1.0, 2.0, 0.0])


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(a.T @ b).as_rotvec())))


def noisy_poses(seed=0, frames=50, outliers=0.2):
    """Fits of one chair pose: 2 deg RMS rotation noise, 1 cm RMS position noise, and a share of
    gross outliers (a random rotation of ~50 deg, 30 cm off)."""
    rng = np.random.default_rng(seed)
    truth = Rotation.from_rotvec(TRUE_ROTVEC)
    noise = Rotation.from_rotvec(rng.normal(0.0, np.radians(2.0) / np.sqrt(3), (frames, 3)))
    rot = (truth * noise).as_matrix()
    trans = TRUE_T + rng.normal(0.0, 0.01 / np.sqrt(3), (frames, 3))
    bad = np.zeros(frames, bool)
    bad[rng.choice(frames, int(outliers * frames), replace=False)] = True
    rot[bad] = (Rotation.from_rotvec(rng.normal(0.0, 0.5, (bad.sum(), 3))) * truth).as_matrix()
    trans[bad] += rng.normal(0.0, 0.3, (bad.sum(), 3))
    return ChairPoses(np.arange(frames) / 30.0, rot, trans, np.ones(frames, bool)), bad


# ---- the session's pose -------------------------------------------------------------------------
def test_average_pose_of_noisy_fits_with_20_percent_outliers_is_within_half_a_degree_and_5_mm():
    poses, bad = noisy_poses()
    pose = average_chair_pose(poses)
    assert angle_deg(pose.rotation, Rotation.from_rotvec(TRUE_ROTVEC).as_matrix()) < 0.5
    assert np.linalg.norm(pose.translation - TRUE_T) < 0.005
    assert np.array_equal(pose.inlier, ~bad)
    assert np.all(pose.rotation_residual_deg[bad] > 10.0)
    assert np.median(pose.rotation_residual_deg[~bad]) < 4.0


def test_average_pose_reports_nan_residuals_for_invalid_frames_and_a_json_summary():
    poses, _ = noisy_poses(seed=1, frames=20, outliers=0.0)
    valid = np.ones(20, bool)
    valid[[2, 5]] = False
    poses = ChairPoses(poses.time, poses.rotation, poses.translation, valid)
    pose = average_chair_pose(poses)
    assert np.isnan(pose.rotation_residual_deg[[2, 5]]).all() and np.isnan(pose.translation_residual_m[[2, 5]]).all()
    summary = pose.to_json()
    assert summary["frames"] == 18 and summary["inliers"] == int(pose.inlier.sum())
    assert summary["rotation_residual_deg"]["max"] >= summary["rotation_residual_deg"]["p95"] >= \
        summary["rotation_residual_deg"]["median"]
    assert np.allclose(pose.apply(np.zeros(3)), pose.translation)


def test_average_pose_without_a_valid_frame_raises_input_error():
    poses, _ = noisy_poses(frames=5, outliers=0.0)
    with pytest.raises(InputError, match="no valid frame"):
        average_chair_pose(ChairPoses(poses.time, poses.rotation, poses.translation, np.zeros(5, bool)))


# ---- pose files ---------------------------------------------------------------------------------
def encoded(rot: Rotation) -> dict[str, np.ndarray]:
    return {"rotation": rot.as_matrix(), "quaternion": rot.as_quat(scalar_first=True), "rotvec": rot.as_rotvec()}


@pytest.mark.parametrize("encoding", ["rotation", "quaternion", "rotvec"])
def test_pose_npz_in_each_rotation_encoding_gives_the_same_matrices(tmp_path, encoding):
    rng = np.random.default_rng(2)
    rotvec = rng.normal(0.0, 1.0, (6, 3))
    rot = Rotation.from_rotvec(rotvec)
    trans = rng.normal(0.0, 1.0, (6, 3))
    valid = np.array([1, 1, 0, 1, 1, 1], bool)
    path = tmp_path / "chair.npz"
    np.savez(path, time=np.arange(6) / 30.0, translation=trans, valid=valid, **{encoding: encoded(rot)[encoding]})
    poses = load_chair_poses(path)
    assert np.allclose(poses.rotation[valid], rot.as_matrix()[valid], atol=1e-12)
    assert np.allclose(poses.translation[valid], trans[valid])
    assert np.array_equal(poses.valid, valid) and poses.frame_count == 6


@pytest.mark.parametrize("encoding", ["rotation", "quaternion", "rotvec"])
def test_pose_json_in_each_rotation_encoding_gives_the_same_matrices(tmp_path, encoding):
    rot = Rotation.from_rotvec([[0.3, 0.0, -0.4], [0.0, 1.0, 0.2]])
    values = encoded(rot)[encoding]
    frames = [{"time": 0.1 * i, "translation": [i, 0.0, 0.5], encoding: values[i].tolist()} for i in range(2)]
    frames.append({"time": 0.3, "translation": [None, None, None], encoding: values[0].tolist(), "valid": False})
    path = tmp_path / "chair.json"
    path.write_text(json.dumps(frames))
    poses = load_chair_poses(path)
    assert np.allclose(poses.rotation[:2], rot.as_matrix(), atol=1e-12)
    assert poses.valid.tolist() == [True, True, False]


def test_invalid_frames_may_hold_nan_but_valid_ones_may_not(tmp_path):
    rot = np.tile(np.eye(3), (3, 1, 1))
    trans = np.zeros((3, 3))
    trans[1] = np.nan
    path = tmp_path / "chair.npz"
    np.savez(path, time=[0.0, 1.0, 2.0], translation=trans, rotation=rot, valid=[True, False, True])
    assert load_chair_poses(path).valid.tolist() == [True, False, True]
    np.savez(path, time=[0.0, 1.0, 2.0], translation=trans, rotation=rot)
    with pytest.raises(InputError, match="chair.npz: frame 1"):
        load_chair_poses(path)


def test_a_matrix_that_is_not_a_rotation_is_refused_naming_the_file_and_frame(tmp_path):
    rot = np.tile(np.eye(3), (4, 1, 1))
    rot[2] = np.diag([1.0, 1.0, -1.0])  # a reflection
    path = tmp_path / "poses.npz"
    np.savez(path, time=np.arange(4.0), translation=np.zeros((4, 3)), rotation=rot)
    with pytest.raises(InputError, match="poses.npz: frame 2: .*not a rotation"):
        load_chair_poses(path)


@pytest.mark.parametrize("content, match", [
    ({"time": np.arange(3.0), "translation": np.zeros((3, 3)), "quaternion": np.tile([2.0, 0, 0, 0], (3, 1))}, "norm"),
    ({"time": np.arange(3.0), "translation": np.zeros((2, 3)), "rotvec": np.zeros((3, 3))}, "translation"),
    ({"time": np.arange(3.0), "translation": np.zeros((3, 3))}, "one of"),
    ({"time": np.arange(3.0), "translation": np.zeros((3, 3)), "rotvec": np.zeros((3, 3)),
      "quaternion": np.zeros((3, 4))}, "exactly one"),
    ({"time": [0.0, 2.0, 1.0], "translation": np.zeros((3, 3)), "rotvec": np.zeros((3, 3))}, "frame 2: times"),
])
def test_bad_pose_npz_raises_input_error(tmp_path, content, match):
    path = tmp_path / "chair.npz"
    np.savez(path, **content)
    with pytest.raises(InputError, match=match):
        load_chair_poses(path)


def test_corrupt_or_unknown_pose_files_raise_input_error(tmp_path):
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(InputError, match="broken.npz"):
        load_chair_poses(broken)
    bad_json = tmp_path / "broken.json"
    bad_json.write_text("[{\"time\": 0.0,")
    with pytest.raises(InputError, match="broken.json"):
        load_chair_poses(bad_json)
    with pytest.raises(InputError, match="npz or a .json"):
        load_chair_poses(tmp_path / "poses.csv")


# ---- mesh and contacts --------------------------------------------------------------------------
SEAT = 0.45  # box top, m


def box_mesh(tmp_path, scale=1.0):
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(width=0.5 * scale, height=0.5 * scale, depth=SEAT * scale)
    path = tmp_path / "box.ply"
    assert o3d.io.write_triangle_mesh(str(path), box)
    return path


def test_box_mesh_gives_seeded_surface_samples_on_its_faces(tmp_path):
    path = box_mesh(tmp_path)
    points = load_chair_mesh(path)
    assert points.shape == (8 + 5000, 3)
    assert np.array_equal(points, load_chair_mesh(path))  # seeded
    assert points.min() >= -1e-9 and points[:, :2].max() <= 0.5 + 1e-9 and points[:, 2].max() <= SEAT + 1e-9
    # every sample lies on a face of the box: one coordinate at its bound
    on_face = np.isclose(points, 0.0) | np.isclose(points, [0.5, 0.5, SEAT])
    assert on_face.any(axis=1).all()
    assert np.count_nonzero(np.isclose(points[:, 2], SEAT)) > 500  # the seat is sampled, not only its corners


def test_joints_just_above_the_seat_are_in_contact_and_joints_half_a_metre_away_are_not(tmp_path):
    chair = load_chair_mesh(box_mesh(tmp_path)) + np.array([2.0, 1.0, 0.0])  # placed in the scene
    joints = np.full((3, 24, 3), 10.0)
    pelvis, hand, head = JOINT_INDEX["pelvis"], JOINT_INDEX["left_hand"], JOINT_INDEX["head"]
    joints[0, pelvis] = [2.25, 1.25, SEAT + 0.08]  # seated: the pelvis joint 8 cm above the seat's middle
    joints[0, hand] = [2.52, 1.1, SEAT - 0.1]  # beside the box, 2 cm from its side face
    joints[0, head] = [2.25, 1.25, SEAT + 0.05]  # not a chair contact joint
    joints[1, pelvis] = [2.25, 1.25, SEAT + 0.5]  # standing up: half a metre above the seat
    joints[1, hand] = [3.02, 1.1, 0.3]  # 0.5 m beside it
    joints[2, pelvis] = np.nan
    contact = chair_contacts(joints, chair)
    assert contact.shape == (3, 24)
    assert contact[0, pelvis] and contact[0, hand] and not contact[0, head]
    assert not contact[1].any() and not contact[2].any()
    per_joint = np.full(24, 0.10)
    per_joint[pelvis] = 0.05
    assert not chair_contacts(joints, chair, threshold_m=per_joint)[0, pelvis]


def test_chair_contact_joints_are_the_seat_back_and_arm_joints():
    from core.conventions import SMPL_JOINTS
    names = {SMPL_JOINTS[j] for j in CHAIR_CONTACT_JOINTS}
    assert {"pelvis", "spine2", "left_hand", "right_elbow"} <= names
    assert not names & {"head", "left_foot", "right_ankle", "left_knee"}


def test_empty_missing_or_millimetre_meshes_raise_input_error(tmp_path):
    empty = tmp_path / "empty.ply"
    empty.write_text("")
    with pytest.raises(InputError, match="empty.ply"):
        load_chair_mesh(empty)
    with pytest.raises(InputError, match="no such"):
        load_chair_mesh(tmp_path / "absent.ply")
    with pytest.raises(InputError, match="metres"):
        load_chair_mesh(box_mesh(tmp_path, scale=1000.0))


def test_saved_chair_poses_and_points_read_back(tmp_path):
    rng = np.random.default_rng(5)
    f = 5
    rotation = Rotation.from_rotvec(rng.normal(0, 0.5, (f, 3))).as_matrix()
    valid = np.array([True, False, True, True, True])
    rotation[~valid] = np.eye(3)
    poses = ChairPoses(time=np.arange(f) / 30.0, rotation=rotation, translation=rng.normal(0, 1, (f, 3)), valid=valid)
    save_chair_poses(poses, tmp_path / "poses.npz")
    back = load_chair_poses(tmp_path / "poses.npz")
    np.testing.assert_allclose(back.rotation, poses.rotation, atol=1e-12)
    np.testing.assert_array_equal(back.translation[valid], poses.translation[valid])
    np.testing.assert_array_equal(back.valid, valid)
    points = rng.uniform(-0.4, 0.4, (50, 3))
    save_chair_points(points, tmp_path / "chair.ply")
    np.testing.assert_allclose(load_chair_mesh(tmp_path / "chair.ply"), points, atol=1e-12)

"""AMASS npz input (ingest/amass.py): SMPL+H, SMPL-X (poses and separate keys), skeletons, bad files.

The AMASS-shaped files are built here. Ground truth is analytic: a body at rest with the root
rotation REST_TO_WORLD stands upright, so its joints are trans + REST_TO_WORLD (rest joint - root);
pose blocks carry marker values, so the layout conversion is checked value by value.
"""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import scipy.sparse

import cli
from body.motion import load_motion
from body.mvn import MVN_BVH_RIG
from body.skeleton import REST_TO_WORLD, skeleton_from_height
from core.conventions import SMPL_JOINTS, SMPL_PARENTS
from core.errors import InputError
from core.rotations import matrix_to_quat, quat_to_axis_angle
from ingest.amass import load_amass
from ingest.bvh import read_bvh
from ingest.motion_files import input_kind
from jobs.convert import convert_file

ROOT_UPRIGHT = quat_to_axis_angle(matrix_to_quat(REST_TO_WORLD))  # standing, facing world +x
RATE = 120.0


def _standing(t: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    poses = np.zeros((t, width))
    poses[:, :3] = ROOT_UPRIGHT
    trans = np.column_stack([np.linspace(0, 1, t), np.zeros(t), np.full(t, 0.9)])
    return poses, trans


def _smplh_file(path, t=6, gender=np.array("female"), **extra):
    poses, trans = _standing(t, 156)
    poses[:, 66:] = np.linspace(-0.3, 0.3, 90)  # finger rotations, kept as they are
    np.savez(path, poses=poses, trans=trans, betas=np.linspace(-1, 1, 16), gender=gender,
             mocap_framerate=np.array(RATE), dmpls=np.zeros((t, 8)), **extra)
    return path, poses, trans


def _smplx_poses(t=5):
    """(T, 165) with marker blocks: body, jaw = 7, eyes = 8, left hand 0.1.., right hand -0.1.."""
    poses, trans = _standing(t, 165)
    poses[:, 3:66] = 0.01 * np.arange(63)
    poses[:, 66:69] = 7.0
    poses[:, 69:75] = 8.0
    poses[:, 75:120] = 0.1 + 0.001 * np.arange(45)
    poses[:, 120:165] = -0.1 - 0.001 * np.arange(45)
    return poses, trans


def test_smplh_file_becomes_a_motion_standing_where_the_skeleton_and_trans_put_it(tmp_path):
    path, poses, trans = _smplh_file(tmp_path / "walk_poses.npz")
    assert input_kind(path) == "amass"
    assert convert_file(path, tmp_path / "m.npz", skeleton="height:1.8") == {"frames": 6}
    m = load_motion(tmp_path / "m.npz")
    np.testing.assert_array_equal(m.poses, poses)  # SMPL+H kept in its layout, fingers included
    assert m.gender == "female" and m.mocap_framerate == RATE and m.betas.shape == (16,)
    np.testing.assert_allclose(m.time, np.arange(6) / RATE)
    rest = skeleton_from_height(1.8).rest_joints()
    expected = trans[:, None, :] + (rest - rest[0]) @ REST_TO_WORLD.T
    np.testing.assert_allclose(m.joints, expected, atol=1e-12)
    assert m.joints[0, SMPL_JOINTS.index("head"), 2] > 0.9 + 0.3  # upright: the head above the pelvis


def test_smplx_poses_keep_body_and_hands_in_smplh_order_and_drop_jaw_and_eyes(tmp_path):
    poses, trans = _smplx_poses()
    path = tmp_path / "smplx.npz"
    np.savez(path, poses=poses, trans=trans, betas=np.zeros(10), gender=np.array("male"),
             mocap_frame_rate=np.array(60.0), surface_model_type=np.array("smplx"))
    seq = load_amass(path)
    assert seq.model == "smplx" and seq.poses.shape == (5, 156) and seq.frame_rate == 60.0
    np.testing.assert_array_equal(seq.poses[:, :66], poses[:, :66])
    np.testing.assert_array_equal(seq.poses[:, 66:111], poses[:, 75:120])  # left index1 .. thumb3
    np.testing.assert_array_equal(seq.poses[:, 111:], poses[:, 120:165])
    assert not np.isin([7.0, 8.0], seq.poses).any()


def test_smplx_separate_keys_give_the_same_sequence_as_its_poses(tmp_path):
    poses, trans = _smplx_poses()
    np.savez(tmp_path / "a.npz", poses=poses, trans=trans, mocap_frame_rate=np.array(30.0))
    np.savez(tmp_path / "b.npz", root_orient=poses[:, :3], pose_body=poses[:, 3:66], pose_jaw=poses[:, 66:69],
             pose_eye=poses[:, 69:75], pose_hand=poses[:, 75:], trans=trans, mocap_frame_rate=np.array(30.0),
             gender=np.array(b"neutral"))
    a, b = load_amass(tmp_path / "a.npz"), load_amass(tmp_path / "b.npz")
    np.testing.assert_array_equal(a.poses, b.poses)
    assert b.gender == "neutral"
    np.savez(tmp_path / "c.npz", root_orient=poses[:, :3], pose_body=poses[:, 3:66], trans=trans,
             mocap_frame_rate=np.array(30.0))
    c = load_amass(tmp_path / "c.npz")  # no hands: SMPL's layout, hand joints at rest
    assert c.poses.shape == (5, 72)
    np.testing.assert_array_equal(c.poses[:, :66], poses[:, :66])
    assert not c.poses[:, 66:].any()


def _synthetic_smplh_model(vertices=110, components=16, seed=2):
    """SMPL-H-structured arrays: joint j regresses onto vertex 2j (one-hot), 52 joints."""
    rng = np.random.default_rng(seed)
    reg = np.zeros((52, vertices))
    reg[np.arange(52), 2 * np.arange(52)] = 1.0
    parents = list(SMPL_PARENTS[:22]) + [20] * 15 + [21] * 15
    return {"v_template": rng.normal(0, 0.4, (vertices, 3)), "shapedirs": rng.normal(0, 0.02, (vertices, 3, components)),
            "J_regressor": scipy.sparse.csc_matrix(reg),
            "kintree_table": np.array([[2 ** 32 - 1] + parents[1:], list(range(52))], dtype=np.int64)}


def test_smpl_model_skeleton_uses_the_files_betas_so_the_pelvis_is_trans_plus_j0(tmp_path):
    model = _synthetic_smplh_model()
    model_path = tmp_path / "SMPLH_FEMALE.pkl"
    model_path.write_bytes(pickle.dumps(model, protocol=2))
    path, _, trans = _smplh_file(tmp_path / "seq.npz")
    convert_file(path, tmp_path / "m.npz", skeleton=f"smpl:{model_path}")
    m = load_motion(tmp_path / "m.npz")
    betas = np.linspace(-1, 1, 16)
    j0 = model["v_template"][0] + model["shapedirs"][0] @ betas  # regressor row 0 picks vertex 0
    np.testing.assert_allclose(m.joints[:, 0], trans + j0, atol=1e-12)


def test_trailing_zero_betas_fit_a_model_with_fewer_shape_components(tmp_path):
    from core.errors import UsageError

    model = _synthetic_smplh_model(components=10)
    model_path = tmp_path / "smplh10.pkl"
    model_path.write_bytes(pickle.dumps(model, protocol=2))
    poses, trans = _standing(3, 156)
    betas = np.concatenate([np.linspace(-1, 1, 10), np.zeros(6)])  # AMASS's 16, the last 6 unused
    np.savez(tmp_path / "a.npz", poses=poses, trans=trans, betas=betas, mocap_framerate=np.array(RATE))
    convert_file(tmp_path / "a.npz", tmp_path / "m.npz", skeleton=f"smpl:{model_path}")
    j0 = model["v_template"][0] + model["shapedirs"][0] @ betas[:10]
    np.testing.assert_allclose(load_motion(tmp_path / "m.npz").joints[:, 0], trans + j0, atol=1e-12)
    betas[12] = 0.5  # a shape the model cannot express: refused, not dropped
    np.savez(tmp_path / "b.npz", poses=poses, trans=trans, betas=betas, mocap_framerate=np.array(RATE))
    with pytest.raises(UsageError, match="13 betas given"):
        convert_file(tmp_path / "b.npz", tmp_path / "m2.npz", skeleton=f"smpl:{model_path}")


def test_amass_file_to_the_mvn_rig_bvh_through_the_command_line(tmp_path, capsys):
    path, _, _ = _smplh_file(tmp_path / "seq.npz")
    out = tmp_path / "seq.bvh"
    assert cli.main(["convert", str(path), str(out), "--rig", "mvn"]) == 0
    bvh = read_bvh(out)
    assert bvh.names == [r.name for r in MVN_BVH_RIG] and bvh.frame_count == 6
    assert bvh.frame_time_s == pytest.approx(1 / RATE)


@pytest.mark.parametrize("case, match", [
    ("nan", r"bad\.npz: key 'poses' has a non-finite value at frame 2"),
    ("trans_shape", r"bad\.npz: key 'trans' has shape \(6, 2\), expected \(6, 3\)"),
    ("pose_width", r"bad\.npz: key 'poses' has shape \(6, 100\)"),
    ("object_gender", r"bad\.npz: key 'gender' holds Python objects"),
    ("no_rate", r"bad\.npz: no frame rate \(key mocap_framerate or mocap_frame_rate\)"),
    ("bad_rate", r"bad\.npz: key 'mocap_framerate' must be one positive number"),
    ("model_mismatch", r"bad\.npz: key 'surface_model_type' says 'smplx' but 'poses' has 156"),
    ("gender", r"bad\.npz: key 'gender' is 'robot'"),
])
def test_bad_amass_files_are_input_errors_naming_the_file_and_key_and_write_nothing(tmp_path, case, match):
    poses, trans = _standing(6, 156)
    arrays = dict(poses=poses, trans=trans, betas=np.zeros(16), gender=np.array("male"),
                  mocap_framerate=np.array(RATE))
    if case == "nan":
        arrays["poses"][2, 40] = np.nan
    elif case == "trans_shape":
        arrays["trans"] = trans[:, :2]
    elif case == "pose_width":
        arrays["poses"] = np.zeros((6, 100))
    elif case == "object_gender":
        arrays["gender"] = np.array(["male", None], dtype=object)
    elif case == "no_rate":
        del arrays["mocap_framerate"]
        arrays["mocap_time_length"] = np.array(1.0)
    elif case == "bad_rate":
        arrays["mocap_framerate"] = np.array(-5.0)
    elif case == "model_mismatch":
        arrays["surface_model_type"] = np.array("smplx")
    elif case == "gender":
        arrays["gender"] = np.array("robot")
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(InputError, match=match):
        if case == "no_rate":  # without a frame rate the npz is no AMASS file: the reader says why
            load_amass(path)
        else:
            convert_file(path, tmp_path / "out.bvh")
    assert not (tmp_path / "out.bvh").exists()


def test_an_npz_of_unknown_keys_is_an_input_error_listing_them(tmp_path):
    np.savez(tmp_path / "odd.npz", vertices=np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"odd\.npz: an npz with keys vertices is neither a Motion"):
        convert_file(tmp_path / "odd.npz", tmp_path / "out.csv")


def test_foot_contacts_carried_by_an_amass_style_npz_are_kept_with_their_source(tmp_path):
    flags = np.zeros((6, 4), bool)
    flags[:, 0] = True  # the left heel down the whole take: someone standing still
    flags[2:4, 3] = True
    path, _, _ = _smplh_file(tmp_path / "with_contacts.npz", foot_contacts=flags.astype(np.uint8))
    motion = load_amass(path).to_motion()
    np.testing.assert_array_equal(motion.foot_contacts, flags)
    assert motion.contact_source == "amass npz"
    plain, _, _ = _smplh_file(tmp_path / "plain.npz")
    assert load_amass(plain).to_motion().contact_source == ""  # unknown: a consumer detects them


def test_foot_contacts_of_the_wrong_shape_or_values_are_refused_naming_the_key(tmp_path):
    path, _, _ = _smplh_file(tmp_path / "bad.npz", foot_contacts=np.full((6, 4), 2))
    with pytest.raises(InputError, match="foot_contacts"):
        load_amass(path)
    path, _, _ = _smplh_file(tmp_path / "short.npz", foot_contacts=np.zeros((5, 4)))
    with pytest.raises(InputError, match="foot_contacts"):
        load_amass(path)

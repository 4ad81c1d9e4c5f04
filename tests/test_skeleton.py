"""The SMPL skeleton: FK (numpy and torch), skeleton sources (height, MVNX, SMPL model files)."""
from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
import scipy.sparse
from scipy.spatial.transform import Rotation

from body.skeleton import (
    JOINT_INDEX,
    MVN_TO_SMPL,
    REST_TO_WORLD,
    WINTER,
    Skeleton,
    axis_angle_to_matrix,
    forward_kinematics,
    forward_kinematics_torch,
    local_from_global,
    skeleton_from_height,
    smpl_rotations_from_mvn,
)
from body.smpl_model import restricted_load, skeleton_from_smpl
from core.conventions import MVN_SEGMENTS, SMPL_JOINTS, SMPL_PARENTS
from core.errors import InputError, UsageError
from ingest.mvnx_motion import skeleton_from_mvnx
from tests.conftest import mvnx_joint_point

J = JOINT_INDEX
H = 1.75


def _upright(batch=()):
    """Local rotations (..., 24, 3, 3): root REST_TO_WORLD (standing, facing +x), the rest identity."""
    local = np.broadcast_to(np.eye(3), batch + (24, 3, 3)).copy()
    local[..., 0, :, :] = REST_TO_WORLD
    return local


# ---- forward kinematics ----------------------------------------------------------------------------
def test_elbow_bent_90_degrees_points_forearm_up_by_its_winter_length():
    sk = skeleton_from_height(H)
    pose = np.zeros(72)
    pose[3 * J["left_elbow"]: 3 * J["left_elbow"] + 3] = (0.0, 0.0, np.pi / 2)  # about forward: +x (left) -> +y (up)
    fk = forward_kinematics(sk, pose)
    elbow = fk.positions[J["left_elbow"]]
    np.testing.assert_allclose(elbow, sk.rest_joints()[J["left_elbow"]], atol=1e-12)
    forearm = WINTER["forearm"] * H
    np.testing.assert_allclose(fk.positions[J["left_wrist"]], elbow + (0.0, forearm, 0.0), atol=1e-12)
    hand = forearm + 0.5 * WINTER["hand"] * H
    np.testing.assert_allclose(fk.positions[J["left_hand"]], elbow + (0.0, hand, 0.0), atol=1e-12)
    # the right arm is untouched and still horizontal along -x
    assert fk.positions[J["right_wrist"], 1] == pytest.approx(fk.positions[J["right_elbow"], 1])


def test_chain_of_two_rotations_composes_along_the_tree_hand_computed():
    offsets = np.zeros((24, 3))
    offsets[J["left_hip"]] = (0.1, 0.0, 0.0)
    offsets[J["left_knee"]] = (0.0, -0.4, 0.0)
    offsets[J["left_ankle"]] = (0.0, -0.4, 0.0)
    sk = Skeleton(offsets)
    pose = np.zeros((24, 3))
    pose[J["left_hip"]] = (np.pi / 2, 0, 0)  # thigh swings about x: -y -> -z... R_x(90) maps -y to -z
    pose[J["left_knee"]] = (-np.pi / 2, 0, 0)  # knee undoes it: shank hangs straight down again
    fk = forward_kinematics(sk, pose, trans=np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(fk.positions[J["left_knee"]], (1.1, 2.0, 3.0 - 0.4), atol=1e-12)
    np.testing.assert_allclose(fk.positions[J["left_ankle"]], (1.1, 2.0 - 0.4, 3.0 - 0.4), atol=1e-12)
    np.testing.assert_allclose(fk.rotations[J["left_ankle"]], np.eye(3), atol=1e-12)


def test_fk_keeps_any_leading_batch_shape_and_every_pose_form():
    sk = skeleton_from_height(1.6)
    rng = np.random.default_rng(1)
    rotvec = rng.normal(0, 0.5, (2, 3, 24, 3))
    trans = rng.normal(size=(2, 3, 3))
    a = forward_kinematics(sk, rotvec.reshape(2, 3, 72), trans)
    assert a.positions.shape == (2, 3, 24, 3) and a.rotations.shape == (2, 3, 24, 3, 3)
    b = forward_kinematics(sk, Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(2, 3, 24, 3, 3), trans)
    c = forward_kinematics(sk, Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_quat(scalar_first=True).reshape(2, 3, 24, 4), trans)
    for other in (b, c):
        np.testing.assert_allclose(other.positions, a.positions, atol=1e-12)
        np.testing.assert_allclose(other.rotations, a.rotations, atol=1e-12)
    one = forward_kinematics(sk, rotvec[1, 2], trans[1, 2])
    np.testing.assert_allclose(one.positions, a.positions[1, 2], atol=1e-12)
    with pytest.raises(UsageError):
        forward_kinematics(sk, np.zeros((5, 70)))


def test_rodrigues_matches_scipy_including_tiny_and_zero_angles():
    rng = np.random.default_rng(2)
    v = np.concatenate([rng.normal(0, 1.5, (500, 3)), rng.normal(0, 1e-6, (20, 3)), np.zeros((1, 3))])
    np.testing.assert_allclose(axis_angle_to_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-13)


def test_rodrigues_holds_near_pi_at_two_pi_and_beyond():
    axes = np.random.default_rng(4).normal(size=(8, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.array([np.pi - 1e-9, np.pi, np.pi + 1e-6, 2 * np.pi - 1e-7, 2 * np.pi, 2 * np.pi + 0.3, 5.5 * np.pi,
                       1e-300])
    v = axes * angles[:, None]
    np.testing.assert_allclose(axis_angle_to_matrix(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


def _naive_fk(offsets, local, trans):
    """The FK recursion written out frame by frame with matmul, the reference for the blocked kernel."""
    pos = np.zeros(local.shape[:2] + (3,))
    glob = np.zeros_like(local)
    for f in range(local.shape[0]):
        for j in range(24):
            p = SMPL_PARENTS[j]
            glob[f, j] = local[f, j] if p < 0 else glob[f, p] @ local[f, j]
            pos[f, j] = trans[f] + offsets[0] if p < 0 else pos[f, p] + glob[f, p] @ offsets[j]
    return pos, glob


def test_blocked_fk_matches_the_frame_by_frame_recursion_across_block_edges(monkeypatch):
    import body.skeleton as skeleton_module

    monkeypatch.setattr(skeleton_module, "FK_BLOCK_FRAMES", 16)
    monkeypatch.setattr(skeleton_module, "RODRIGUES_BLOCK_FRAMES", 5)
    rng = np.random.default_rng(8)
    sk = Skeleton(rng.normal(0, 0.2, (24, 3)))  # offsets[0] != 0 too
    rotvec = rng.normal(0, 1.0, (37, 24, 3))  # 2 full blocks and a partial one
    trans = rng.normal(size=(37, 3))
    local = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(37, 24, 3, 3)
    pos, glob = _naive_fk(sk.offsets, local, trans)
    for pose in (rotvec.reshape(37, 72), local, Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_quat(
            scalar_first=True).reshape(37, 24, 4)):
        fk = forward_kinematics(sk, pose, trans)
        np.testing.assert_allclose(fk.positions, pos, atol=1e-12)
        np.testing.assert_allclose(fk.rotations, glob, atol=1e-12)
    np.testing.assert_allclose(skeleton_module.pose_to_matrices(rotvec), local, atol=1e-13)


def test_local_from_global_inverts_fk_rotations():
    sk = skeleton_from_height(H)
    local = Rotation.from_rotvec(np.random.default_rng(3).normal(0, 0.7, (10 * 24, 3))).as_matrix().reshape(10, 24, 3, 3)
    np.testing.assert_allclose(local_from_global(forward_kinematics(sk, local).rotations), local, atol=1e-12)


def test_torch_fk_equals_numpy_fk():
    torch = pytest.importorskip("torch")
    sk = skeleton_from_height(1.8)
    rng = np.random.default_rng(4)
    pose, trans = rng.normal(0, 0.6, (7, 72)), rng.normal(size=(7, 3))
    ref = forward_kinematics(sk, pose, trans)
    pos, rot = forward_kinematics_torch(sk.offsets, torch.tensor(pose), torch.tensor(trans))
    assert pos.dtype == torch.float64 and pos.shape == (7, 24, 3)
    np.testing.assert_allclose(pos.numpy(), ref.positions, atol=1e-10)
    np.testing.assert_allclose(rot.numpy(), ref.rotations, atol=1e-10)
    pos32, _ = forward_kinematics_torch(sk.offsets, torch.tensor(pose, dtype=torch.float32))
    assert pos32.dtype == torch.float32
    np.testing.assert_allclose(pos32.numpy(), forward_kinematics(sk, pose).positions, atol=1e-5)


def test_torch_fk_gradients_pass_gradcheck_in_float64():
    torch = pytest.importorskip("torch")
    sk = skeleton_from_height(H)
    gen = torch.Generator().manual_seed(5)
    pose = (0.5 * torch.randn(2, 72, generator=gen, dtype=torch.float64)).requires_grad_()
    trans = torch.randn(2, 3, generator=gen, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda p, t: forward_kinematics_torch(sk.offsets, p, t)[0], (pose, trans))
    zero = torch.zeros(1, 72, dtype=torch.float64, requires_grad=True)  # the Taylor branch at zero
    forward_kinematics_torch(sk.offsets, zero)[0].sum().backward()
    assert torch.isfinite(zero.grad).all()


# ---- (a) proportions from height -------------------------------------------------------------------
def test_height_skeleton_standing_has_winter_joint_heights_and_faces_plus_x():
    sk = skeleton_from_height(H)
    trans = sk.standing_trans()
    fk = forward_kinematics(sk, _upright(), trans)
    z = fk.positions[:, 2]
    sites = sk.end_site_positions(fk)
    assert sites["head_top"][2] == pytest.approx(H, abs=1e-9)
    for name in ("left_heel", "left_toe", "right_heel", "right_toe"):
        assert sites[name][2] == pytest.approx(0.0, abs=1e-9)
    assert z[J["pelvis"]] == pytest.approx(0.530 * H) and z[J["left_hip"]] == pytest.approx(0.530 * H)
    assert z[J["left_knee"]] == pytest.approx(0.285 * H) and z[J["right_ankle"]] == pytest.approx(0.039 * H)
    assert z[J["neck"]] == pytest.approx(0.818 * H)
    assert z[J["spine1"]] < z[J["spine2"]] < z[J["spine3"]] < z[J["neck"]] < z[J["head"]]
    p = fk.positions
    assert p[J["left_hip"], 1] > 0 > p[J["right_hip"], 1]  # left is world +y when facing +x
    assert sites["left_toe"][0] > p[J["left_ankle"], 0] > sites["left_heel"][0]  # toes point forward (+x)
    arm_span = sites["left_fingertip"][1] - sites["right_fingertip"][1]
    assert 0.9 * H < arm_span < 1.1 * H  # arm span is about one body height
    with pytest.raises(UsageError):
        skeleton_from_height(0.1)


def test_skeleton_refuses_bad_offsets():
    with pytest.raises(UsageError):
        Skeleton(np.zeros((23, 3)))
    bad = np.zeros((24, 3))
    bad[3, 1] = np.nan
    with pytest.raises(UsageError):
        Skeleton(bad)


# ---- (b) the MVNX subject ----------------------------------------------------------------------------
@pytest.fixture
def take(real_data):
    from ingest.mvnx import load_mvnx
    return load_mvnx(real_data / "xsens_upperbody_take.mvnx")


def test_mvnx_skeleton_fk_of_segment_orientations_gives_the_mvnx_joint_points_within_1cm(take):
    sk = skeleton_from_mvnx(take)
    glob = smpl_rotations_from_mvn(take.orientation)
    fk = forward_kinematics(sk, local_from_global(glob), take.position[:, MVN_SEGMENTS.index("Pelvis")])
    for name in SMPL_JOINTS:
        expected = mvnx_joint_point(take, *MVN_TO_SMPL[name][1].split("/"))
        error = np.linalg.norm(fk.positions[:, J[name]] - expected, axis=-1).max()
        assert error < 0.01, f"{name}: {error * 1000:.1f} mm"


def test_mvnx_skeleton_offsets_are_the_subjects_segment_lengths(take):
    sk = skeleton_from_mvnx(take)
    segs = {s.label: s for s in take.file.subject.segments}
    upper_arm = np.linalg.norm(segs["LeftUpperArm"].point("jLeftElbow").position)
    shank = np.linalg.norm(segs["RightLowerLeg"].point("jRightAnkle").position)
    assert np.linalg.norm(sk.offsets[J["left_elbow"]]) == pytest.approx(upper_arm, abs=1e-9)
    assert np.linalg.norm(sk.offsets[J["right_ankle"]]) == pytest.approx(shank, abs=1e-9)
    # MVN left (+y) is SMPL body left (+x); MVN up (+z) is body up (+y)
    assert sk.offsets[J["left_hip"], 0] > 0 and sk.offsets[J["spine1"], 1] > 0
    assert np.all(sk.offsets[0] == 0) and sk.source.startswith("mvnx:")


def test_mvn_identity_pose_maps_to_the_upright_smpl_rest():
    glob = smpl_rotations_from_mvn(np.tile([1.0, 0, 0, 0], (23, 1)))
    np.testing.assert_allclose(glob, np.broadcast_to(REST_TO_WORLD, (24, 3, 3)), atol=1e-15)


# ---- (c) SMPL model files ------------------------------------------------------------------------------
def _synthetic_model(joint_count=24, vertices=60, betas=10, sparse=True, seed=6):
    """A small model of SMPL's structure; joint j regresses to vertex 2j (a one-hot row), so the
    expected rest joints are v_template[2j] + shapedirs[2j] @ betas."""
    rng = np.random.default_rng(seed)
    reg = np.zeros((joint_count, vertices))
    reg[np.arange(joint_count), 2 * np.arange(joint_count)] = 1.0
    parents = list(SMPL_PARENTS[:22]) + [20, 21] if joint_count == 24 else \
        list(SMPL_PARENTS[:22]) + [20] * 15 + [21] * 15
    kintree = np.array([[2 ** 32 - 1] + parents[1:], list(range(joint_count))], dtype=np.int64)
    return {
        "v_template": rng.normal(0, 0.5, (vertices, 3)),
        "shapedirs": rng.normal(0, 0.01, (vertices, 3, betas)),
        "J_regressor": scipy.sparse.csc_matrix(reg) if sparse else reg,
        "kintree_table": kintree,
        "weights": np.full((vertices, joint_count), 1.0 / joint_count),
        "f": np.arange(3 * 10, dtype=np.uint32).reshape(10, 3),
        "posedirs": np.zeros((vertices, 3, 9 * (joint_count - 1))),
    }


def test_synthetic_smpl_pickle_with_sparse_regressor_gives_the_regressed_rest_joints(tmp_path):
    model = _synthetic_model()
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    path.write_bytes(pickle.dumps(model, protocol=2))
    betas = np.linspace(-2, 2, 10)
    sk = skeleton_from_smpl(path, betas)
    expected = model["v_template"][::2][:24] + np.einsum("jcb,b->jc", model["shapedirs"][::2][:24], betas)
    np.testing.assert_allclose(sk.rest_joints(), expected, atol=1e-12)
    np.testing.assert_allclose(sk.offsets[0], expected[0])  # the root keeps SMPL's J0
    assert "head_top" in sk.end_sites and "SMPL" in sk.source


def test_synthetic_smplh_npz_takes_middle_finger_roots_as_smpl_hands(tmp_path):
    model = _synthetic_model(joint_count=52, vertices=110, sparse=False)
    path = tmp_path / "smplh.npz"
    np.savez(path, **model)
    sk = skeleton_from_smpl(path)
    rest = sk.rest_joints()
    np.testing.assert_allclose(rest[:22], model["v_template"][0:44:2], atol=1e-12)
    np.testing.assert_allclose(rest[J["left_hand"]], model["v_template"][2 * 25], atol=1e-12)
    np.testing.assert_allclose(rest[J["right_hand"]], model["v_template"][2 * 40], atol=1e-12)


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Exploit(marker)}, protocol=2))
    with pytest.raises(InputError, match=r"evil\.pkl.*refused pickle global (posix|os)\.system"):
        skeleton_from_smpl(path)
    assert not marker.exists()


def test_chumpy_pickle_is_refused_with_conversion_advice(tmp_path):
    path = tmp_path / "basicModel_m.pkl"
    # a protocol-2 pickle that asks for chumpy.ch.Ch, as the original SMPL release does
    path.write_bytes(b"\x80\x02cchumpy.ch\nCh\nq\x00)\x81q\x01.")
    with pytest.raises(InputError, match=r"chumpy\.ch\.Ch.*numpy\.array"):
        restricted_load(path)


def test_model_files_missing_keys_or_truncated_are_input_errors(tmp_path):
    model = _synthetic_model()
    del model["J_regressor"]
    p = tmp_path / "m.pkl"
    p.write_bytes(pickle.dumps(model, protocol=2))
    with pytest.raises(InputError, match="J_regressor"):
        skeleton_from_smpl(p)
    p.write_bytes(pickle.dumps(_synthetic_model(), protocol=2)[:200])
    with pytest.raises(InputError, match="m.pkl"):
        skeleton_from_smpl(p)
    with pytest.raises(InputError, match="no.pkl"):
        skeleton_from_smpl(tmp_path / "no.pkl")


def test_mvnx_from_a_stream_without_palm_points_puts_the_hands_by_winters_proportions(tmp_path):
    from ingest.mvnx import load_mvnx
    from ingest.mvnx_writer import write_session_mvnx
    from ingest.session import open_session
    from tests.test_convert import record_streams

    session = record_streams(tmp_path / "s.mcap", [("xsens-mvn", None)])
    write_session_mvnx(open_session(session), tmp_path / "s.mvnx")
    sk = skeleton_from_mvnx(load_mvnx(tmp_path / "s.mvnx"))  # its scale packets carry joint points only
    assert sk.source.endswith("(hands from proportions)")
    rest = sk.rest_joints()
    for side in ("left", "right"):
        wrist, elbow, hand = (rest[J[f"{side}_{j}"]] for j in ("wrist", "elbow", "hand"))
        np.testing.assert_allclose(hand - wrist, (wrist - elbow) * WINTER["hand"] / WINTER["forearm"] * 0.5, atol=1e-12)


def test_posed_vertices_of_a_model_whose_vertices_are_its_joints_land_on_fk(tmp_path):
    """Linear blend skinning checked against FK, a separate code path: a model whose vertex 2j sits on
    joint j and is skinned to it alone must move exactly as FK moves the joints."""
    from body.smpl_model import posed_vertices

    model = _synthetic_model(vertices=48)
    weights = np.zeros((48, 24))
    weights[2 * np.arange(24), np.arange(24)] = 1.0
    weights[2 * np.arange(24) + 1, np.arange(24)] = 1.0
    model["weights"] = weights
    path = tmp_path / "SMPL.npz"
    np.savez(path, **{k: (v.toarray() if hasattr(v, "toarray") else v) for k, v in model.items()})
    betas = np.linspace(-1, 1, 10)
    rng = np.random.default_rng(3)
    poses, trans = rng.normal(0, 0.4, (5, 72)), rng.normal(0, 1, (5, 3))
    vertices = posed_vertices(path, poses, trans, betas)
    fk = forward_kinematics(skeleton_from_smpl(path, betas), poses, trans).positions
    np.testing.assert_allclose(vertices[:, ::2][:, :24], fk, atol=1e-9)
    model["posedirs"] = rng.normal(0, 0.01, model["posedirs"].shape)  # pose blend shapes move the vertices
    np.savez(path, **{k: (v.toarray() if hasattr(v, "toarray") else v) for k, v in model.items()})
    assert np.abs(posed_vertices(path, poses, trans, betas) - vertices).max() > 1e-3
    with pytest.raises(UsageError, match="trans"):
        posed_vertices(path, poses, trans[:3], betas)


@pytest.mark.parametrize("form", ["axis_angle", "matrix", "quaternion"])
def test_fk_of_a_few_frames_level_by_level_equals_the_batched_kernel(form):
    """forward_kinematics takes another path up to SMALL_FK_FRAMES frames: the same numbers."""
    from body.skeleton import SMALL_FK_FRAMES, pose_to_matrices, skeleton_from_height
    from core.rotations import matrix_to_quat

    rng = np.random.default_rng(3)
    skeleton = skeleton_from_height(1.7)
    pose = rng.normal(0, 0.4, (SMALL_FK_FRAMES + 5, 72))
    trans = rng.normal(0, 1, (SMALL_FK_FRAMES + 5, 3))
    given = {"axis_angle": pose, "matrix": pose_to_matrices(pose), "quaternion": matrix_to_quat(pose_to_matrices(pose))}[form]
    batched = forward_kinematics(skeleton, given, trans)  # over SMALL_FK_FRAMES: the kernel
    for k in (0, 7):
        one = forward_kinematics(skeleton, given[k], trans[k])
        np.testing.assert_allclose(one.positions, batched.positions[k], atol=1e-12)
        np.testing.assert_allclose(one.rotations, batched.rotations[k], atol=1e-12)
    few = forward_kinematics(skeleton, given[:SMALL_FK_FRAMES], trans[:SMALL_FK_FRAMES])
    np.testing.assert_allclose(few.positions, batched.positions[:SMALL_FK_FRAMES], atol=1e-12)
    assert forward_kinematics(skeleton, given[:3]).positions.shape == (3, 24, 3)

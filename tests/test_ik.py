"""synth.ik: the two-bone IK, foot locking and the floor clearance, hand IK, pelvis IK, on synthetic rollouts
of a standing SMPL body (skeleton_from_height, rest pose upright) beside a box chair."""
from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest

from body.skeleton import JOINT_COUNT, JOINT_INDEX, REST_TO_WORLD, FKResult, forward_kinematics, skeleton_from_height
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_to_axis_angle
from fusion.align import RigidTransform, yaw_matrix
from synth.chair import ChairMesh, box_mesh
from synth.ik import (
    FLOOR_CLEARANCE_M,
    PELVIS_ABOVE_SEAT_M,
    IkSettings,
    arm_chains,
    leg_chains,
    post_process_ik,
    two_bone_ik,
)
from synth.labels import LABELS
from synth.synthesis import RawRollout

SKELETON = skeleton_from_height(1.75)
SEAT_TOP = 0.45
# a box seat (a 5 cm slab) under a point 1 m along +y of the standing body; far enough for its legs
BOX_SEAT = ChairMesh(*box_mesh((-0.25, 0.75, SEAT_TOP - 0.05), (0.25, 1.25, SEAT_TOP)), name="box seat")
PELVIS, RIGHT_WRIST, LEFT_WRIST, RIGHT_ANKLE, LEFT_ANKLE = (LABELS.index(n) for n in (
    "pelvis", "right_wrist", "left_wrist", "right_ankle", "left_ankle"))
HAND_ROW = {"right": 0, "left": 1}  # hand_targets rows


def axis_angle(matrix: np.ndarray) -> np.ndarray:
    return quat_to_axis_angle(matrix_to_quat(np.asarray(matrix)[None]))[0]


def standing(frames: int, contacts=None) -> RawRollout:
    """The rest pose upright on the floor (facing world +x), still, no contacts unless given, no targets."""
    poses = np.zeros((frames, 3 * JOINT_COUNT))
    poses[:, :3] = axis_angle(REST_TO_WORLD)
    trans = np.tile(SKELETON.standing_trans(), (frames, 1))
    return rollout(poses, trans, np.zeros((frames, len(LABELS))) if contacts is None else contacts)


def rollout(poses, trans, contacts, hand_targets=None) -> RawRollout:
    joints = np.array(forward_kinematics(SKELETON, poses, trans).positions)
    targets = np.full((len(poses), 2, 3), np.nan) if hand_targets is None else hand_targets
    return RawRollout(poses, trans, joints, contacts, targets, SKELETON, BOX_SEAT)


def with_(raw: RawRollout, **arrays) -> RawRollout:
    fields = {"poses": raw.poses, "trans": raw.trans, "contacts": raw.contacts, "hand_targets": raw.hand_targets}
    fields.update(arrays)
    return rollout(fields["poses"], fields["trans"], fields["contacts"], fields["hand_targets"])


def joint(raw: RawRollout, name: str) -> np.ndarray:
    return raw.joints[:, JOINT_INDEX[name]]


def varied_pose(seed: int) -> np.ndarray:
    """(1, 72): the standing pose with every joint turned a little (up to ~0.3 rad), knees and elbows bent."""
    rng = np.random.default_rng(seed)
    pose = np.zeros((1, JOINT_COUNT, 3))
    pose[0, 1:] = rng.normal(0.0, 0.15, (JOINT_COUNT - 1, 3))
    pose[0, 0] = axis_angle(REST_TO_WORLD)
    for side in ("left", "right"):
        pose[0, JOINT_INDEX[f"{side}_knee"], 0] += 0.6
    pose[0, JOINT_INDEX["left_elbow"], 1] -= 0.7
    pose[0, JOINT_INDEX["right_elbow"], 1] += 0.7
    return pose.reshape(1, -1)


def below(j: int, ancestor: int) -> bool:
    """Whether joint j is ``ancestor`` or hangs from it."""
    while j >= 0 and j != ancestor:
        j = SKELETON.parents[j]
    return j == ancestor


def solved(pose: np.ndarray, chain, target: np.ndarray) -> FKResult:
    """FK of ``pose`` (1, 72) with the chain re-solved for ``target`` (3,)."""
    fk = forward_kinematics(SKELETON, pose)
    local = two_bone_ik(fk, chain, np.asarray(target)[None])[0]
    new = pose.reshape(JOINT_COUNT, 3).copy()
    for i, j in enumerate((chain.upper, chain.middle, chain.end)):
        new[j] = axis_angle(local[i])
    return forward_kinematics(SKELETON, new.reshape(1, -1))


# ---- the two-bone IK ----------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("limb", ["right_ankle", "left_ankle", "right_wrist", "left_wrist"])
def test_two_bone_ik_puts_the_end_joint_on_a_reachable_target_and_keeps_its_world_rotation(limb, seed):
    chain = {**leg_chains(SKELETON), **arm_chains(SKELETON)}[limb]
    pose = varied_pose(seed)
    before = forward_kinematics(SKELETON, pose)
    reach = np.linalg.norm(before.positions[0, chain.upper] - before.positions[0, chain.middle]) + \
        np.linalg.norm(before.positions[0, chain.middle] - before.positions[0, chain.end])
    rng = np.random.default_rng(100 + seed)
    direction = rng.normal(size=3)
    target = before.positions[0, chain.upper] + 0.8 * reach * direction / np.linalg.norm(direction)
    after = solved(pose, chain, target)
    assert np.linalg.norm(after.positions[0, chain.end] - target) < 1e-6
    np.testing.assert_allclose(after.rotations[0, chain.end], before.rotations[0, chain.end], atol=1e-9)
    untouched = [j for j in range(JOINT_COUNT) if not below(j, chain.upper)]  # the rest of the body stays
    np.testing.assert_allclose(after.positions[0, untouched], before.positions[0, untouched], atol=1e-12)


def test_a_straight_leg_bends_its_knee_forward_to_reach_a_nearer_target():
    pose = standing(1).poses
    chain = leg_chains(SKELETON)["left_ankle"]
    before = forward_kinematics(SKELETON, pose)
    target = before.positions[0, chain.end] + np.array([0.0, 0.0, 0.15])  # 15 cm up: the leg must fold
    after = solved(pose, chain, target)
    assert np.linalg.norm(after.positions[0, chain.end] - target) < 1e-6
    knee_forward = after.positions[0, chain.middle, 0] - before.positions[0, chain.middle, 0]
    assert knee_forward > 0.1  # facing world +x: the knee goes forward, not backward or sideways
    assert abs(after.positions[0, chain.middle, 1] - before.positions[0, chain.middle, 1]) < 1e-9


def test_a_bent_knee_keeps_bending_in_its_own_plane():
    pose = varied_pose(3)
    chain = leg_chains(SKELETON)["right_ankle"]
    before = forward_kinematics(SKELETON, pose)
    a, b, c = (before.positions[0, j] for j in (chain.upper, chain.middle, chain.end))
    normal = np.cross(c - a, b - a)
    normal /= np.linalg.norm(normal)
    target = a + 0.85 * (c - a) + 0.05 * np.cross(normal, c - a) / np.linalg.norm(c - a)  # in the leg's plane
    after = solved(pose, chain, target)
    assert np.linalg.norm(after.positions[0, chain.end] - target) < 1e-6
    assert abs(np.dot(after.positions[0, chain.middle] - a, normal)) < 1e-9  # the knee stays in that plane
    bend_before = np.dot(np.cross(c - a, b - a), normal)
    new_b, new_c = after.positions[0, chain.middle], after.positions[0, chain.end]
    assert np.dot(np.cross(new_c - a, new_b - a), normal) * bend_before > 0  # and bends the same way


@pytest.mark.parametrize("limb", ["left_ankle", "right_wrist"])
def test_an_unreachable_target_gives_the_straightened_chain_pointing_at_it(limb):
    chain = {**leg_chains(SKELETON), **arm_chains(SKELETON)}[limb]
    pose = varied_pose(4)
    before = forward_kinematics(SKELETON, pose)
    a = before.positions[0, chain.upper]
    upper = np.linalg.norm(before.positions[0, chain.middle] - a)
    lower = np.linalg.norm(before.positions[0, chain.end] - before.positions[0, chain.middle])
    toward = np.array([0.3, -0.5, -0.8]) / np.linalg.norm([0.3, -0.5, -0.8])
    target = a + 3.0 * (upper + lower) * toward
    after = solved(pose, chain, target)
    np.testing.assert_allclose(after.positions[0, chain.middle], a + upper * toward, atol=1e-6)
    np.testing.assert_allclose(after.positions[0, chain.end], a + (upper + lower) * toward, atol=1e-6)
    np.testing.assert_allclose(after.rotations[0, chain.end], before.rotations[0, chain.end], atol=1e-9)


# ---- feet ----------------------------------------------------------------------------------------------
def crouching(frames: int, contacts: np.ndarray, drop_m=0.12, forward_m=0.10) -> RawRollout:
    """The standing body sinking ``drop_m`` and moving ``forward_m`` forward over the frames, its legs
    straight (so its feet go through the floor and slide)."""
    raw = standing(frames, contacts)
    s = np.linspace(0.0, 1.0, frames)[:, None]
    return with_(raw, trans=raw.trans + s * np.array([forward_m, 0.02, -drop_m]))


def test_a_planted_foot_stays_put_over_its_run_while_the_body_moves():
    contacts = np.zeros((30, len(LABELS)))
    contacts[:, [RIGHT_ANKLE, LEFT_ANKLE]] = 1.0
    raw = crouching(30, contacts)
    out = post_process_ik(raw)
    for side in ("right", "left"):
        ankle = joint(out, f"{side}_ankle")
        lock = joint(raw, f"{side}_ankle")[0].copy()
        lock[2] = max(lock[2], FLOOR_CLEARANCE_M)
        assert np.max(np.linalg.norm(ankle - lock, axis=1)) < 1e-3
    assert np.max(np.linalg.norm(joint(raw, "right_ankle")[-1] - joint(raw, "right_ankle")[0])) > 0.1  # it slid
    np.testing.assert_allclose(joint(out, "pelvis"), joint(raw, "pelvis"), atol=1e-12)  # the body moves as before
    np.testing.assert_allclose(joint(out, "head"), joint(raw, "head"), atol=1e-12)


def test_a_released_foot_fades_back_to_the_predicted_one_without_a_jump():
    frames, run, ease = 40, 15, IkSettings().ease_frames
    contacts = np.zeros((frames, len(LABELS)))
    contacts[:run, LEFT_ANKLE] = 1.0
    raw = crouching(frames, contacts, drop_m=0.0, forward_m=0.0)
    raw = with_(raw, trans=raw.trans + np.linspace(0, 1, frames)[:, None] * np.array([0.25, 0.0, 0.0]))
    raw = with_(raw, trans=raw.trans - np.array([0.0, 0.0, 0.06]))  # knees must bend for the lock to reach
    out = post_process_ik(raw)
    ankle, predicted = joint(out, "left_ankle"), joint(raw, "left_ankle").copy()
    predicted[:, 2] = np.maximum(predicted[:, 2], FLOOR_CLEARANCE_M)
    released_offset = np.linalg.norm(ankle[run - 1] - predicted[run - 1])
    assert released_offset > 0.05  # the lock held it well behind where the body took it
    steps = np.linalg.norm(np.diff(ankle, axis=0), axis=1)
    own = np.max(np.linalg.norm(np.diff(predicted, axis=0), axis=1))
    assert np.max(steps) <= released_offset / (ease + 1) + own + 1e-6  # no jump: a fade, step by step
    np.testing.assert_allclose(ankle[run + ease:], predicted[run + ease:], atol=1e-6)  # then it is released


def test_the_ankle_never_goes_under_seven_centimetres():
    frames = 20
    raw = standing(frames)
    raw = with_(raw, trans=raw.trans - np.linspace(0.0, 0.25, frames)[:, None] * np.array([0.0, 0.0, 1.0]))
    assert joint(raw, "left_ankle")[:, 2].min() < 0.0  # the raw feet sink through the floor
    out = post_process_ik(raw)
    for side in ("right", "left"):
        assert joint(out, f"{side}_ankle")[:, 2].min() >= FLOOR_CLEARANCE_M - 1e-9
    np.testing.assert_allclose(joint(out, "pelvis"), joint(raw, "pelvis"), atol=1e-12)


# ---- hands ---------------------------------------------------------------------------------------------
def seated_with_target(side: str, offset, hand_contact: float, pelvis_contact: float = 0.9) -> RawRollout:
    """The standing body (its pelvis label says seated, under the pelvis IK's 0.98) with a target for one
    hand ``offset`` (3,) from its hand joint on every frame."""
    frames = 4
    contacts = np.zeros((frames, len(LABELS)))
    contacts[:, PELVIS] = pelvis_contact
    contacts[:, [RIGHT_ANKLE, LEFT_ANKLE]] = 1.0
    contacts[:, {"right": RIGHT_WRIST, "left": LEFT_WRIST}[side]] = hand_contact
    raw = standing(frames, contacts)
    targets = np.full((frames, 2, 3), np.nan)
    targets[:, HAND_ROW[side]] = joint(raw, f"{side}_hand") + np.asarray(offset)
    return with_(raw, hand_targets=targets)


@pytest.mark.parametrize("side", ["right", "left"])
def test_a_seated_hand_within_half_a_metre_of_its_target_with_full_contact_ends_on_it(side):
    inward = {"right": 1.0, "left": -1.0}[side]  # the T-pose arm is straight: the target nearer the shoulder
    raw = seated_with_target(side, [0.15, 0.1 * inward, -0.25], hand_contact=1.0)
    out = post_process_ik(raw)
    target = raw.hand_targets[:, HAND_ROW[side]]
    assert np.max(np.linalg.norm(joint(out, f"{side}_hand") - target, axis=1)) < 0.01
    other = "left" if side == "right" else "right"
    np.testing.assert_array_equal(joint(out, f"{other}_hand"), joint(raw, f"{other}_hand"))


def test_the_hand_ik_target_is_eased_by_the_predicted_hand_contact():
    offset = np.array([0.1, 0.05, -0.2])  # toward the body: the straight T-pose arm reaches it
    raw = seated_with_target("right", offset, hand_contact=0.25)
    out = post_process_ik(raw)
    np.testing.assert_allclose(joint(out, "right_hand"), joint(raw, "right_hand") + 0.25 * offset, atol=1e-6)


def test_a_hand_whose_target_ends_fades_back_without_a_jump():
    frames, run, ease = 16, 6, IkSettings().ease_frames
    offset = np.array([0.1, 0.05, -0.2])
    raw = seated_with_target("right", offset, hand_contact=1.0)
    raw = with_(raw, **{name: np.repeat(getattr(raw, name)[:1], frames, 0)
                        for name in ("poses", "trans", "contacts", "hand_targets")})
    targets = raw.hand_targets.copy()
    targets[run:] = np.nan  # the contact ends: no target from frame 6 on
    raw = with_(raw, hand_targets=targets)
    hand = joint(post_process_ik(raw), "right_hand")
    np.testing.assert_allclose(hand[:run], targets[:run, 0], atol=1e-6)
    steps = np.linalg.norm(np.diff(hand, axis=0), axis=1)
    assert np.max(steps) <= np.linalg.norm(offset) / (ease + 1) + 1e-6
    np.testing.assert_allclose(hand[run + ease:], joint(raw, "right_hand")[run + ease:], atol=1e-9)


@pytest.mark.parametrize("offset, hand_contact, pelvis_contact", [
    ([0.4, 0.2, -0.25], 1.0, 0.9),  # 0.51 m away
    ([0.1, 0.1, -0.1], 1.0, 0.3),  # near, but not seated
    ([0.1, 0.1, -0.1], 0.0, 0.9),  # near and seated, no predicted contact
])
def test_a_hand_far_from_its_target_or_not_seated_is_left_alone(offset, hand_contact, pelvis_contact):
    raw = seated_with_target("left", offset, hand_contact, pelvis_contact)
    out = post_process_ik(raw)
    arm = [JOINT_INDEX[f"left_{j}"] for j in ("shoulder", "elbow", "wrist", "hand")]
    np.testing.assert_array_equal(out.poses.reshape(-1, JOINT_COUNT, 3)[:, arm],
                                  raw.poses.reshape(-1, JOINT_COUNT, 3)[:, arm])
    np.testing.assert_array_equal(joint(out, "left_hand"), joint(raw, "left_hand"))


# ---- pelvis --------------------------------------------------------------------------------------------
def over_the_seat(pelvis_height: float, pelvis_contact: float, frames: int = 6) -> RawRollout:
    """The standing body moved so that its pelvis is over the box seat's centre at ``pelvis_height``."""
    contacts = np.zeros((frames, len(LABELS)))
    contacts[:, PELVIS] = pelvis_contact
    raw = standing(frames, contacts)
    lift = np.array([0.0, 1.0, pelvis_height]) - joint(raw, "pelvis")[0]
    return with_(raw, trans=raw.trans + lift)


@pytest.mark.parametrize("pelvis_height", [0.75, SEAT_TOP - 0.02])  # hovering; sunk into the seat
def test_pelvis_ik_puts_the_pelvis_on_a_box_seat(pelvis_height):
    raw = over_the_seat(pelvis_height, pelvis_contact=0.99)
    out = post_process_ik(raw)
    pelvis = joint(out, "pelvis")
    np.testing.assert_allclose(pelvis[:, 2], SEAT_TOP + PELVIS_ABOVE_SEAT_M, atol=1e-3)
    np.testing.assert_allclose(pelvis[:, :2], joint(raw, "pelvis")[:, :2], atol=1e-12)  # straight down (or up)
    for side in ("right", "left"):  # the feet re-solved: off the floor by the clearance
        assert joint(out, f"{side}_ankle")[:, 2].min() >= FLOOR_CLEARANCE_M - 1e-9


def test_pelvis_ik_finds_the_seat_of_a_turned_and_moved_chair():
    placement = RigidTransform(yaw_matrix(np.array(2.3)), np.array([0.4, -0.7, 0.0]))
    seat = ChairMesh(*box_mesh((-0.2, -0.2, 0.4), (0.2, 0.2, 0.5)), placement=placement)
    raw = over_the_seat(0.8, pelvis_contact=1.0)
    raw = with_(raw, trans=raw.trans + np.array([0.4, -1.7, 0.0]))  # the pelvis over the placed seat's centre
    raw = replace(raw, chair=seat)
    pelvis = joint(post_process_ik(raw), "pelvis")
    np.testing.assert_allclose(pelvis, np.tile([0.4, -0.7, 0.5 + PELVIS_ABOVE_SEAT_M], (len(pelvis), 1)), atol=1e-3)


def test_pelvis_ik_waits_for_a_pelvis_contact_over_098_and_for_a_seat_under_the_pelvis():
    below = over_the_seat(0.75, pelvis_contact=0.97)
    np.testing.assert_array_equal(post_process_ik(below).trans, below.trans)
    contacts = np.zeros((6, len(LABELS)))
    contacts[:, PELVIS] = 1.0
    off_seat = standing(6, contacts)  # 1 m beside the seat
    np.testing.assert_array_equal(post_process_ik(off_seat).trans, off_seat.trans)  # nothing under it


def test_the_pelvis_shift_is_eased_in_and_out_around_its_run():
    frames, ease = 30, IkSettings().ease_frames
    raw = over_the_seat(0.75, pelvis_contact=0.0, frames=frames)
    contacts = raw.contacts.copy()
    contacts[10:20, PELVIS] = 1.0
    raw = with_(raw, contacts=contacts)
    out = post_process_ik(raw)
    drop = joint(raw, "pelvis")[:, 2] - joint(out, "pelvis")[:, 2]
    full = 0.75 - SEAT_TOP - PELVIS_ABOVE_SEAT_M
    np.testing.assert_allclose(drop[10:20], full, atol=1e-3)
    np.testing.assert_allclose(drop[:10 - ease], 0.0, atol=1e-12)
    np.testing.assert_allclose(drop[20 + ease:], 0.0, atol=1e-12)
    assert np.max(np.abs(np.diff(drop))) <= full / (ease + 1) + 1e-3


# ---- the whole post-process --------------------------------------------------------------------------
def busy_rollout() -> RawRollout:
    """Every step at work: seated over the box, feet locked while the body drifts, a hand with a target
    on some frames (NaN on others)."""
    frames = 24
    raw = over_the_seat(0.70, pelvis_contact=0.0, frames=frames)
    contacts = raw.contacts.copy()
    contacts[6:, PELVIS] = 1.0
    contacts[:, [RIGHT_ANKLE, LEFT_ANKLE]] = 1.0
    contacts[:, RIGHT_WRIST] = np.linspace(0.0, 1.0, frames)
    targets = np.full((frames, 2, 3), np.nan)
    targets[8:, 0] = joint(raw, "right_hand")[8:] + np.array([0.2, 0.1, -0.3])
    drift = np.linspace(0.0, 1.0, frames)[:, None] * np.array([0.05, 0.03, 0.0])
    return with_(raw, trans=raw.trans + drift, contacts=contacts, hand_targets=targets)


def test_post_process_ik_leaves_its_input_unchanged_and_returns_new_arrays():
    raw = busy_rollout()
    before = copy.deepcopy({k: getattr(raw, k) for k in ("poses", "trans", "joints", "contacts", "hand_targets")})
    out = post_process_ik(raw)
    for name, value in before.items():
        np.testing.assert_array_equal(getattr(raw, name), value)
        assert not np.shares_memory(getattr(out, name), getattr(raw, name))
    assert not np.array_equal(out.poses, raw.poses) and not np.array_equal(out.trans, raw.trans)
    assert out.skeleton is raw.skeleton and out.chair is raw.chair


def test_post_process_ik_output_is_finite_and_its_joints_are_its_poses_fk():
    raw = busy_rollout()
    out = post_process_ik(raw)
    for name in ("poses", "trans", "joints"):
        assert np.all(np.isfinite(getattr(out, name)))
    np.testing.assert_allclose(out.joints, forward_kinematics(SKELETON, out.poses, out.trans).positions, atol=1e-12)


def test_frames_with_nothing_to_correct_keep_their_values_bit_for_bit():
    raw = standing(5)
    raw = with_(raw, trans=raw.trans + np.array([0.0, 0.0, 0.01]))  # ankles above the clearance, no contacts
    out = post_process_ik(raw)
    np.testing.assert_array_equal(out.poses, raw.poses)
    np.testing.assert_array_equal(out.trans, raw.trans)


def test_switched_off_steps_do_nothing():
    raw = busy_rollout()
    out = post_process_ik(raw, IkSettings(pelvis=False, feet=False, hands=False))
    np.testing.assert_array_equal(out.poses, raw.poses)
    np.testing.assert_array_equal(out.trans, raw.trans)


def test_bad_input_is_refused_with_a_sentence():
    raw = standing(3)
    with pytest.raises(UsageError, match="RawRollout"):
        post_process_ik({"poses": raw.poses})
    with pytest.raises(UsageError, match="contacts"):
        post_process_ik(with_(raw, contacts=np.zeros((3, 4))))
    poses = raw.poses.copy()
    poses[1, 5] = np.nan
    with pytest.raises(InputError, match="frame 1"):
        post_process_ik(with_(raw, poses=poses))
    with pytest.raises(UsageError, match="pelvis_contact"):
        IkSettings(pelvis_contact=1.5)
    with pytest.raises(UsageError, match="ease_frames"):
        IkSettings(ease_frames=-1)

"""The COUCH input features (synth/features.py) against motions whose answers are known by construction.

Ground truth: bodies built directly by forward kinematics (a skeleton from body height standing
upright with its arms down, at a chosen heading, still or translated at a known speed) and the
procedural sitting capture (sim.capture.sitting_motion) with its box chair (seat and backrest,
sim.capture.Chair) as a ChairMesh placed where the capture puts it.
"""
from __future__ import annotations

import numpy as np
import pytest

from body.motion import Motion
from body.skeleton import JOINT_INDEX, REST_TO_WORLD, axis_angle_to_matrix, forward_kinematics, skeleton_from_height
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_to_axis_angle
from fusion.align import RigidTransform, yaw_matrix
from sim.capture import Chair, sitting_motion
from synth.chair import ChairMesh, box_mesh, merge_meshes
from synth.features import (
    WALK_SPEED_M_S,
    FeatureExtractor,
    FeatureSettings,
    character_roots,
    key_frames,
    motion_features,
)
from synth.labels import LABELS, interaction_labels
from synth.layout import (
    CONTROL_TRAJECTORY_SCALE,
    CURRENT_KEY,
    FUTURE_KEYS,
    KEY_COUNT,
    KEY_FRAME_OFFSETS,
    PUBLISHED_SIZES,
    STYLES,
    couch_layouts,
)
from synth.phases import local_phases

FPS = 30.0
SKELETON = skeleton_from_height(1.75)
FAR = RigidTransform(np.eye(3), np.array([30.0, 30.0, 0.0]))  # a chair nobody comes near
ATOL = 1e-5  # float32 features


def box_chair(placement: RigidTransform | None = None) -> ChairMesh:
    """sim.capture.Chair's seat and backrest boxes as a ChairMesh, placed where the capture places it
    (the chair sitting_motion sits on) unless ``placement`` says otherwise."""
    chair = Chair()
    d, w, top = chair.seat_depth_m, chair.seat_width_m, chair.seat_height_m
    seat = box_mesh([-d / 2, -w / 2, top - chair.seat_thickness_m], [d / 2, w / 2, top])
    back = box_mesh([-d / 2 - chair.backrest_thickness_m, -w / 2, top - chair.seat_thickness_m],
                    [-d / 2, w / 2, top + chair.backrest_height_m])
    v, f = merge_meshes([seat, back])
    return ChairMesh(v, f, placement or RigidTransform(chair.rotation, chair.translation), name="box chair")


def upright(frames: int, heading_deg: float, start=(0.0, 0.0), velocity=(0.0, 0.0), fps: float = FPS) -> Motion:
    """A person standing upright with the arms down, facing ``heading_deg`` (about z from +x), the
    pelvis starting above ``start`` and moving at ``velocity`` m/s (a rigid glide: features only)."""
    t = np.arange(frames) / fps
    local = np.zeros((frames, 24, 3))
    root = yaw_matrix(np.radians(heading_deg)) @ REST_TO_WORLD
    local[:, 0] = quat_to_axis_angle(matrix_to_quat(root))
    local[:, JOINT_INDEX["left_shoulder"]] = [0.0, 0.0, -1.4]  # the arms down from the T-pose
    local[:, JOINT_INDEX["right_shoulder"]] = [0.0, 0.0, 1.4]
    local[:, JOINT_INDEX["left_elbow"]] = [0.0, -0.3, 0.0]
    poses = local.reshape(frames, 72)
    height = SKELETON.standing_trans()[2]
    trans = np.zeros((frames, 3))
    trans[:, :2] = np.asarray(start) + t[:, None] * np.asarray(velocity)
    trans[:, 2] = height
    joints = forward_kinematics(SKELETON, poses, trans).positions
    return Motion(poses=poses, trans=trans, joints=np.array(joints), time=t, mocap_framerate=fps,
                  foot_contacts=np.ones((frames, 4), bool), contact_source="given")


def moved(motion: Motion, yaw_deg: float, shift) -> Motion:
    """The whole motion turned by ``yaw_deg`` about the scene's z and shifted by ``shift`` (x, y)."""
    r = yaw_matrix(np.radians(yaw_deg))
    d = np.array([shift[0], shift[1], 0.0])
    poses = motion.poses.copy()
    root = r @ axis_angle_to_matrix(poses[:, :3])
    poses[:, :3] = quat_to_axis_angle(matrix_to_quat(root))
    return Motion(poses=poses, trans=motion.trans @ r.T + d, joints=motion.joints @ r.T + d, time=motion.time,
                  mocap_framerate=motion.mocap_framerate, foot_contacts=motion.foot_contacts,
                  contact_source=motion.contact_source)


def view(features, block: str, path: str) -> np.ndarray:
    """A part of a block as (frames, occurrences, width), through the layout (the whole input vector)."""
    layout = features.layouts.posenet_input
    return layout.view(features.posenet_input(), f"{block}.{path}" if path else block)


@pytest.fixture(scope="module")
def sitting():
    motion = sitting_motion(40.0, fps=FPS, seed=3)
    chair = box_chair()
    return motion, chair, motion_features(motion, chair)


# ---- sizes ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("phases", ["starke", "ramp"])
def test_every_block_has_exactly_the_layouts_size_and_sits_at_its_offset(phases):
    layouts = couch_layouts(phases)
    f = motion_features(upright(40, 0.0), box_chair(FAR), settings=FeatureSettings(phases=phases))
    x = f.posenet_input()
    assert x.shape == (40, layouts.posenet_input.total) and x.dtype == np.float32
    for name in ("J", "T", "G", "E", "I", "C"):
        assert f.block(name).shape == (40, layouts.posenet_input.size(name))
        np.testing.assert_array_equal(layouts.posenet_input.take(x, name), f.block(name))
    assert f.controlnet.shape == (40, layouts.controlnet_input.total)
    assert f.labels.shape == (40, len(LABELS))
    if phases == "ramp":  # the published code's sizes exactly
        assert {n: f.block(n).shape[1] for n in ("J", "T", "G", "E", "I", "C")} == \
            {n: PUBLISHED_SIZES[n] for n in ("J", "T", "G", "E", "I", "C")}
        assert f.controlnet.shape[1] == PUBLISHED_SIZES["controlnet_input"] and x.shape[1] == 4658
    else:
        assert x.shape[1] == 4684 and f.C.shape[1] == 130 and f.controlnet.shape[1] == 136


# ---- roots and J ----------------------------------------------------------------------------------------
def test_the_root_is_the_pelvis_on_the_ground_facing_the_way_the_body_faces():
    m = upright(10, 35.0, start=(1.0, 2.0))
    position, forward = character_roots(m.joints)
    np.testing.assert_allclose(position, np.c_[m.joints[:, 0, :2], np.zeros(10)], atol=1e-12)
    np.testing.assert_allclose(forward, np.tile([np.cos(np.radians(35)), np.sin(np.radians(35)), 0.0], (10, 1)),
                               atol=1e-12)


def test_j_of_the_current_frame_reproduces_the_joints_root_frame_positions_axes_and_velocity():
    heading = 30.0
    m = upright(60, heading, start=(1.0, -2.0), velocity=(0.2, 0.1))
    f = motion_features(m, box_chair(FAR))
    r = yaw_matrix(np.radians(heading))
    root = np.c_[m.joints[:, 0, :2], np.zeros(60)]
    expected = (m.joints[:, :22] - root[:, None]) @ r  # R^T (p - root) as row vectors
    np.testing.assert_allclose(view(f, "J", "position"), expected, atol=ATOL)
    rotations = forward_kinematics(SKELETON, m.poses).rotations[:, :22]
    np.testing.assert_allclose(view(f, "J", "forward"), rotations[..., 2] @ r, atol=ATOL)  # body z: forward
    np.testing.assert_allclose(view(f, "J", "up"), rotations[..., 1] @ r, atol=ATOL)  # body y: up
    pelvis = JOINT_INDEX["pelvis"]
    np.testing.assert_allclose(view(f, "J", "forward")[:, pelvis], np.tile([1.0, 0, 0], (60, 1)), atol=ATOL)
    np.testing.assert_allclose(view(f, "J", "up")[:, pelvis], np.tile([0.0, 0, 1], (60, 1)), atol=ATOL)
    # a rigid glide: every joint moves at the root's velocity, here seen from the turned root
    np.testing.assert_allclose(view(f, "J", "velocity"), np.broadcast_to(np.array([0.2, 0.1, 0.0]) @ r, (60, 22, 3)),
                               atol=1e-4)
    # and the ControlNet's joint positions are J's
    cn = f.layouts.controlnet_input.view(f.controlnet, "joint_positions")
    np.testing.assert_array_equal(cn, view(f, "J", "position"))


def test_on_a_procedural_capture_j_is_every_joint_in_its_own_frames_root(sitting):
    motion, _, f = sitting
    expected = np.einsum("tji,tkj->tki", f.root_rotation, motion.joints[:, :22] - f.root_position[:, None])
    np.testing.assert_allclose(view(f, "J", "position"), expected, atol=ATOL)


# ---- T -----------------------------------------------------------------------------------------------
def test_the_current_trajectory_key_is_at_the_origin_facing_plus_x(sitting):
    _, _, f = sitting
    current = view(f, "T", "")[:, CURRENT_KEY]
    np.testing.assert_allclose(current[:, :2], 0.0, atol=ATOL)
    np.testing.assert_allclose(current[:, 2:4], np.tile([1.0, 0.0], (f.frame_count, 1)), atol=ATOL)


def test_a_walk_forward_at_1_m_s_puts_the_future_keys_ahead_the_past_ones_behind_and_reads_walk():
    heading = 60.0
    v = np.array([np.cos(np.radians(heading)), np.sin(np.radians(heading))])  # 1 m/s straight ahead
    m = upright(150, heading, start=(-1.0, 0.5), velocity=v)
    f = motion_features(m, box_chair(FAR))
    frame = 75  # a full window inside the take
    offsets = np.asarray(KEY_FRAME_OFFSETS) / FPS  # s
    np.testing.assert_allclose(view(f, "T", "position")[frame], np.c_[offsets, np.zeros(KEY_COUNT)], atol=1e-4)
    np.testing.assert_allclose(view(f, "T", "direction")[frame], np.tile([1.0, 0.0], (KEY_COUNT, 1)), atol=ATOL)
    styles = view(f, "T", "styles")
    walk = np.eye(3)[STYLES.index("walk")]
    np.testing.assert_array_equal(styles[:, CURRENT_KEY], np.tile(walk, (150, 1)))
    assert WALK_SPEED_M_S < 1.0


def test_frames_beyond_the_ends_of_the_motion_take_the_end_frames_values():
    m = upright(90, 0.0, velocity=(1.0, 0.0))
    f = motion_features(m, box_chair(FAR))
    traj = view(f, "T", "")
    for k in range(CURRENT_KEY):  # frame 0's past keys all read frame 0, the last frame's future the last frame
        np.testing.assert_allclose(traj[0, k], traj[0, CURRENT_KEY], atol=ATOL)
        np.testing.assert_allclose(traj[-1, KEY_COUNT - 1 - k], traj[-1, CURRENT_KEY], atol=ATOL)
    np.testing.assert_array_equal(key_frames(90)[0], [0] * 7 + [5, 10, 15, 20, 25, 30])
    np.testing.assert_array_equal(key_frames(90)[-1], [59, 64, 69, 74, 79, 84] + [89] * 7)


def test_a_person_standing_still_reads_idle_and_has_zero_velocity():
    f = motion_features(upright(45, 120.0, start=(2.0, 1.0)), box_chair(FAR))
    idle = np.eye(3)[STYLES.index("idle")]
    np.testing.assert_array_equal(view(f, "T", "styles").reshape(-1, 3), np.tile(idle, (45 * KEY_COUNT, 1)))
    np.testing.assert_allclose(view(f, "J", "velocity"), 0.0, atol=1e-9)


def test_seated_frames_read_sit(sitting):
    _, _, f = sitting
    seated = f.labels[:, LABELS.index("pelvis")] == 1
    assert 0.1 < seated.mean() < 0.9  # the take sits down and stands up
    styles = view(f, "T", "styles")[:, CURRENT_KEY]
    np.testing.assert_array_equal(styles[seated], np.tile(np.eye(3)[STYLES.index("sit")], (int(seated.sum()), 1)))
    assert not styles[~seated, STYLES.index("sit")].any()


# ---- G ----------------------------------------------------------------------------------------------
def test_until_the_last_seated_frame_the_goal_is_the_chair_with_action_sit(sitting):
    _, chair, f = sitting
    seated = f.labels[:, LABELS.index("pelvis")] == 1
    until = np.arange(f.frame_count) <= np.flatnonzero(seated)[-1]
    goal = view(f, "G", "")[:, CURRENT_KEY]
    origin = np.einsum("tji,tj->ti", f.root_rotation, chair.placement.translation - f.root_position)
    facing = np.einsum("tji,j->ti", f.root_rotation, chair.placement.rotation[:, 0])
    np.testing.assert_allclose(goal[until, 0:3], origin[until], atol=1e-4)
    np.testing.assert_allclose(goal[until, 3:6], facing[until], atol=ATOL)
    np.testing.assert_array_equal(goal[until, 6:9], np.tile(np.eye(3)[STYLES.index("sit")], (int(until.sum()), 1)))
    # after the last seated frame: the last root, with the frame's own idle / walk action
    after = ~until
    assert after.any()
    np.testing.assert_array_equal(goal[after, 6:9], view(f, "T", "styles")[after, CURRENT_KEY])
    np.testing.assert_allclose(goal[-1, 0:6], [0, 0, 0, 1, 0, 0], atol=ATOL)


def test_a_locomotion_only_take_walks_towards_where_it_ends():
    m = upright(120, 0.0, start=(0.0, 0.0), velocity=(1.0, 0.0))
    f = motion_features(m, box_chair(FAR))
    goal = view(f, "G", "")
    end = m.joints[-1, 0, 0]
    np.testing.assert_allclose(goal[:, CURRENT_KEY, 0], end - m.joints[:, 0, 0], atol=1e-4)
    np.testing.assert_allclose(goal[:, :, 3:6], np.broadcast_to([1.0, 0, 0], (120, KEY_COUNT, 3)), atol=ATOL)
    np.testing.assert_array_equal(goal[:, :, 6:9], view(f, "T", "styles"))
    assert not goal[..., 6 + STYLES.index("sit")].any()


# ---- C and the ControlNet input ----------------------------------------------------------------------------
def test_c_is_zero_where_no_hand_has_a_target():
    f = motion_features(upright(60, 10.0, velocity=(0.5, 0.0)), box_chair(FAR))
    assert np.isnan(f.hand_targets).all()
    np.testing.assert_array_equal(f.C, 0.0)  # no target: no hand point; no contact: zero local phases
    np.testing.assert_array_equal(f.layouts.controlnet_input.take(f.controlnet, "hand_trajectories"), 0.0)


def test_c_is_each_hands_point_minus_its_current_target_in_the_root_frame():
    heading = -40.0
    m = upright(90, heading, start=(0.3, 0.2), velocity=(0.3, -0.2))
    chair = box_chair(RigidTransform(yaw_matrix(np.radians(15.0)), np.array([1.5, 0.5, 0.0])))
    target = np.array([0.1, -0.2, 0.45])  # chair frame
    targets = np.full((90, 2, 3), np.nan)
    targets[:, 0] = target  # the right hand has a target on every frame, the left none
    contacts = np.zeros((90, 2), bool)
    f = motion_features(m, chair, hand_contacts=contacts, hand_targets=targets)
    r = yaw_matrix(np.radians(heading))
    hand = m.joints[:, JOINT_INDEX["right_hand"]]
    keys = key_frames(90)
    expected = (hand[keys] - chair.to_scene(target)) @ r  # (T, 13, 3): R^T (hand at the key - target)
    np.testing.assert_allclose(view(f, "C", "hand_points.right"), expected, atol=1e-4)
    np.testing.assert_array_equal(view(f, "C", "hand_points.left"), 0.0)
    cn = f.layouts.controlnet_input
    scale = np.asarray(CONTROL_TRAJECTORY_SCALE)[:, None]
    np.testing.assert_allclose(cn.view(f.controlnet, "hand_trajectories.right"),
                               expected[:, list(FUTURE_KEYS)] * scale, atol=1e-4)
    np.testing.assert_array_equal(cn.view(f.controlnet, "hand_trajectories.left"), 0.0)
    np.testing.assert_array_equal(f.labels[:, 1:3], 0.0)  # the given contacts fill the wrist labels


@pytest.mark.parametrize("phases", ["starke", "ramp"])
def test_the_local_phases_of_c_and_the_controlnet_are_synth_phases_at_the_keys(sitting, phases):
    motion, chair, _ = sitting
    f = motion_features(motion, chair, settings=FeatureSettings(phases=phases))
    seated = f.labels[:, 0] == 1
    kw = {"first_sitting_frame": int(np.argmax(seated))} if phases == "ramp" else {}
    expected = local_phases(f.hand_contacts, FPS, method=phases, **kw).reshape(f.frame_count, 2, -1)
    assert f.hand_contacts.any()  # the take puts a hand on the chair
    keys = key_frames(f.frame_count)
    for h, name in enumerate(("right", "left")):
        np.testing.assert_allclose(view(f, "C", f"local_phases.{name}"), expected[keys, h], atol=ATOL)
        np.testing.assert_allclose(f.layouts.controlnet_input.view(f.controlnet, f"local_phases.{name}"),
                                   expected[keys[:, list(FUTURE_KEYS)], h], atol=ATOL)


def test_without_given_contacts_the_hands_and_labels_come_from_synth_labels(sitting):
    motion, chair, f = sitting
    labels = interaction_labels(motion, chair)
    np.testing.assert_array_equal(f.labels, labels.labels.astype(np.float32))
    np.testing.assert_array_equal(f.hand_contacts, labels.hand_contacts)
    np.testing.assert_array_equal(f.hand_targets, labels.hand_targets)
    has = np.isfinite(labels.hand_targets[:, 0, 0])
    assert has.any() and not has.all()
    right = view(f, "C", "hand_points.right")
    np.testing.assert_array_equal(right[~has], 0.0)
    assert np.abs(right[has]).max() > 0.0


# ---- the whole scene moved ----------------------------------------------------------------------------------
def test_turning_and_moving_body_and_chair_together_changes_no_feature(sitting):
    motion, chair, f = sitting
    yaw, shift = 70.0, (2.0, -1.3)
    r = yaw_matrix(np.radians(yaw))
    placement = RigidTransform(r @ chair.placement.rotation, r @ chair.placement.translation + [*shift, 0.0])
    g = motion_features(moved(motion, yaw, shift), ChairMesh(chair.vertices, chair.triangles, placement))
    np.testing.assert_array_equal(g.labels, f.labels)
    np.testing.assert_allclose(g.posenet_input(), f.posenet_input(), atol=1e-4)
    np.testing.assert_allclose(g.controlnet, f.controlnet, atol=1e-4)
    assert np.abs(f.E).max() > 0.0 and np.abs(f.G).max() > 0.0  # the chair is seen


# ---- resampling and refusals ------------------------------------------------------------------------------------
def test_a_60_fps_motion_is_resampled_to_30_fps_first():
    m = upright(121, 20.0, velocity=(0.8, 0.1), fps=60.0)
    f = motion_features(m, box_chair(FAR))
    g = motion_features(m.resample(FPS), box_chair(FAR))
    assert f.resampled and not g.resampled and f.frame_count == 61
    np.testing.assert_allclose(f.time, np.arange(61) / FPS, atol=1e-12)
    np.testing.assert_array_equal(f.posenet_input(), g.posenet_input())
    # given per-frame hand arrays follow the motion onto the 30 fps frames
    targets = np.full((121, 2, 3), np.nan)
    targets[60:, 1] = [0.0, 0.0, 0.45]
    h = motion_features(m, box_chair(FAR), hand_contacts=np.zeros((121, 2), bool), hand_targets=targets)
    assert np.isnan(h.hand_targets[:30, 1]).all() and np.isfinite(h.hand_targets[30:, 1]).all()


def test_bad_inputs_are_refused_naming_what_is_wrong():
    m = upright(30, 0.0)
    chair = box_chair(FAR)
    with pytest.raises(UsageError, match="ChairMesh"):
        FeatureExtractor("chair")
    with pytest.raises(UsageError, match="body.motion.Motion"):
        motion_features(m.joints, chair)
    with pytest.raises(UsageError, match="without hand_targets"):
        motion_features(m, chair, hand_contacts=np.zeros((30, 2), bool))
    with pytest.raises(UsageError, match=r"hand_targets must be \(30, 2, 3\)"):
        motion_features(m, chair, hand_targets=np.zeros((29, 2, 3)))
    with pytest.raises(InputError, match="hand_targets of frame 4 is not finite"):
        bad = np.full((30, 2, 3), np.nan)
        bad[4, 0, 1] = np.inf
        motion_features(m, chair, hand_targets=bad)
    with pytest.raises(UsageError, match="phases must be one of"):
        FeatureSettings(phases="sine")
    with pytest.raises(UsageError, match="walk_speed_m_s"):
        FeatureSettings(walk_speed_m_s=-1.0)
    with pytest.raises(UsageError, match="ramp phases have none"):
        from synth.phases import PhaseSettings
        FeatureSettings(phases="ramp", phase_settings=PhaseSettings())
    with pytest.raises(InputError, match="at least two"):
        motion_features(upright(1, 0.0), chair)
    lying = m.joints.copy()
    lying[3, [JOINT_INDEX[n] for n in ("left_hip", "right_hip", "left_shoulder", "right_shoulder")], :2] = 0.0
    with pytest.raises(InputError, match="frame 3: the hip and shoulder lines are vertical"):
        character_roots(lying)

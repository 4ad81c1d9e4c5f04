"""The COUCH run-time step (synth/rollout.py) against the inputs and targets of a procedural
human-chair interaction built independently by synth/features.py and synth/targets.py.

Teacher forcing: a pair's TRUE outputs (synth.targets), decoded and written back, must give the next
frame's inputs as synth.features computes them (to float32 rounding) and the body of the Motion's
next frame; a state taken from the recording must give that frame's features. The procedural
capture (sim.capture.sitting_motion with its box chair, as tests/test_features.py and
tests/test_targets.py build it) stands, walks to the chair, turns and sits, its hands reaching
the chair from frame 305 to 322.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from body.skeleton import JOINT_COUNT, axis_angle_to_matrix, forward_kinematics, skeleton_from_height
from core.errors import InputError, UsageError
from sim.capture import sitting_motion
from synth.features import FeatureExtractor, FeatureSettings
from synth.layout import KEY_FRAME_OFFSETS
from synth.rollout import (
    PAST_FRAMES,
    ControlState,
    RolloutState,
    control_block,
    controlnet_input,
    decode_controlnet,
    decode_posenet,
    frame_inputs,
    joint_rotations,
    next_inputs,
    pose_blocks,
    pose_from_joints,
    recorded_take,
    start_state,
)
from synth.targets import couch_targets
from tests.test_features import SKELETON, box_chair

ATOL = 1e-4  # float32 outputs and inputs of a few metres
MM = 1e-3
# pairs (t, t + 1) checked: the take's start (past keys before frame 0), standing, walking, a hand
# target appearing (304 -> 305) and ending (322 -> 323), reaching, seated, and the take's last frame
CHECKED = (2, 120, 304, 310, 321, 322, 400, 418)
BLOCKS = ("J", "T", "G", "E", "I", "C")


class Take:
    """A take with everything the tests compare against."""

    def __init__(self, phases: str) -> None:
        self.motion = sitting_motion(14.0, fps=30, seed=3)
        self.extractor = FeatureExtractor(box_chair(), FeatureSettings(phases=phases))
        self.layouts = self.extractor.layouts
        self.features = self.extractor.features(self.motion)
        self.targets = couch_targets(self.extractor, self.motion, self.features)
        self.posenet_input = self.features.posenet_input()
        self.take = recorded_take(self.extractor, self.motion)
        self.frames = self.features.frame_count

    def step(self, state: RolloutState, t: int):
        """The teacher-forced step of pair t: its true outputs and frame t + 1's true hand targets."""
        return next_inputs(self.extractor, SKELETON, state, self.targets.posenet_output[t],
                           self.targets.controlnet_output[t], hand_targets=self.features.hand_targets[t + 1])

    def assert_inputs_are_the_features(self, inputs, frame: int, atol: float) -> None:
        layout = self.layouts.posenet_input
        for name in BLOCKS:
            np.testing.assert_allclose(inputs.block(name), self.posenet_input[frame, layout.slice(name)], atol=atol,
                                       rtol=0, err_msg=f"block {name} of frame {frame}")
        np.testing.assert_allclose(inputs.controlnet, self.features.controlnet[frame], atol=atol, rtol=0,
                                   err_msg=f"ControlNet input of frame {frame}")
        if frame < self.frames - 1:  # the last frame is no pair, so it has no gating input to compare
            np.testing.assert_allclose(inputs.gating, self.targets.gating_input[frame], atol=atol, rtol=0,
                                       err_msg=f"gating input of frame {frame}")


@pytest.fixture(scope="module")
def sitting() -> Take:
    return Take("starke")


@pytest.fixture(scope="module")
def ramp() -> Take:
    return Take("ramp")


def test_the_checked_pairs_cover_idle_walk_sit_and_hand_targets_coming_and_going(sitting):
    f = sitting.features
    style = f.T.reshape(f.frame_count, 13, 7)[:, 6, 4:]  # the current key's style one-hot
    assert {int(np.argmax(style[t])) for t in CHECKED} == {0, 1, 2}  # idle, walk, sit
    has_target = np.isfinite(f.hand_targets).all(axis=-1).any(axis=-1)
    assert not has_target[304] and has_target[305] and has_target[322] and not has_target[323]
    assert CHECKED[-1] + 1 == f.frame_count - 1 and CHECKED[0] + KEY_FRAME_OFFSETS[0] < 0


# ---- starting from a recording --------------------------------------------------------------------------
def test_a_recorded_frames_state_gives_exactly_that_frames_features(sitting):
    for t in CHECKED + (0, sitting.frames - 1):
        inputs = frame_inputs(sitting.extractor, start_state(sitting.take, t))
        sitting.assert_inputs_are_the_features(inputs, t, atol=1e-6)


def test_past_frames_before_the_take_start_hold_frame_0_and_a_step_appends_the_current_frame(sitting):
    # the features hold keys beyond the take's start at frame 0 (synth.features.key_frames): the
    # state's history does the same, so its past keys need no special case
    root = sitting.features.root_position
    state = start_state(sitting.take, 2)
    past = state.pose.past.root_position
    assert past.shape == (PAST_FRAMES, 3)
    np.testing.assert_array_equal(past[:PAST_FRAMES - 2], np.broadcast_to(root[0], (PAST_FRAMES - 2, 3)))
    np.testing.assert_array_equal(past[-2:], root[:2])
    nxt = sitting.step(state, 2).state.pose.past.root_position
    np.testing.assert_array_equal(nxt[:-1], past[1:])
    np.testing.assert_array_equal(nxt[-1], root[2])


# ---- one teacher-forced step ----------------------------------------------------------------------------
def test_decoding_the_true_posenet_output_gives_the_next_frames_root_j_t_and_g(sitting):
    f = sitting.features
    layout = sitting.layouts.posenet_input
    for t in CHECKED:
        decoded = decode_posenet(sitting.layouts, start_state(sitting.take, t), sitting.targets.posenet_output[t])
        pose = decoded.state
        np.testing.assert_allclose(pose.root_position, f.root_position[t + 1], atol=ATOL, rtol=0)
        np.testing.assert_allclose(pose.root_rotation, f.root_rotation[t + 1], atol=ATOL, rtol=0)
        for name, block in pose_blocks(sitting.layouts, pose).items():
            np.testing.assert_allclose(block, sitting.posenet_input[t + 1, layout.slice(name)], atol=ATOL, rtol=0,
                                       err_msg=f"{name} of frame {t + 1}")
        # the contacts as labelled, the global phase advanced by the first update
        np.testing.assert_allclose(pose.contacts, f.labels[t + 1], atol=0)
        advance = np.mod(pose.global_phases[0] - sitting.targets.global_phase[t + 1] + 0.5, 1.0) - 0.5
        assert abs(advance) < 1e-6


def test_one_teacher_forced_step_gives_every_input_of_the_next_frame(sitting):
    for t in CHECKED:
        step = sitting.step(start_state(sitting.take, t), t)
        sitting.assert_inputs_are_the_features(step.inputs, t + 1, atol=ATOL)


def test_the_body_fitted_to_the_decoded_joints_is_the_motions_next_frame(sitting):
    m = sitting.motion
    for t in CHECKED:
        body = sitting.step(start_state(sitting.take, t), t).body
        s = t + 1
        assert body.poses.shape == (72,) and body.trans.shape == (3,) and body.joints.shape == (JOINT_COUNT, 3)
        assert np.abs(body.joints - m.joints[s]).max() < MM
        assert np.abs(body.trans - m.trans[s]).max() < MM
        ours = axis_angle_to_matrix(body.poses.reshape(JOINT_COUNT, 3))
        recorded = axis_angle_to_matrix(m.smpl_poses[s].reshape(JOINT_COUNT, 3))
        cos = (np.einsum("jik,jik->j", ours[:22], recorded[:22]) - 1.0) / 2.0
        assert np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max() < 0.01  # every body joint's local rotation
        # the hands turn with their wrists: the features carry no hand rotation
        np.testing.assert_allclose(ours[22:], np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-9)


def test_the_decoded_future_joints_and_inverse_trajectory_land_where_the_motion_goes(sitting):
    m, f = sitting.motion, sitting.features
    last = sitting.frames - 1
    for t in CHECKED:
        decoded = decode_posenet(sitting.layouts, start_state(sitting.take, t), sitting.targets.posenet_output[t])
        s = t + 1
        np.testing.assert_allclose(decoded.future_joint_positions, m.joints[min(s + 30, last), :22], atol=ATOL, rtol=0)
        key_frames = [min(max(s + o, 0), last) for o in KEY_FRAME_OFFSETS[6:]]
        np.testing.assert_allclose(decoded.inverse_trajectory_position, f.root_position[key_frames], atol=ATOL, rtol=0)
        np.testing.assert_allclose(decoded.inverse_trajectory_facing, f.root_rotation[key_frames][:, :, 0], atol=ATOL,
                                   rtol=0)


def test_the_true_controlnet_output_written_back_is_the_next_frames_control_input(sitting):
    layouts, f = sitting.layouts, sitting.features
    cn = layouts.controlnet_input
    control = slice(cn.slice("hand_trajectories").start, cn.total)
    for t in CHECKED:
        state = start_state(sitting.take, t)
        pose = decode_posenet(layouts, state, sitting.targets.posenet_output[t]).state
        nxt = start_state(sitting.take, t + 1).control  # only its hand points and targets are used
        written = decode_controlnet(layouts, state, sitting.targets.controlnet_output[t],
                                    hand_points=nxt.hand_points, hand_targets=nxt.hand_targets)
        np.testing.assert_allclose(controlnet_input(layouts, pose, written)[control], f.controlnet[t + 1, control],
                                   atol=ATOL, rtol=0, err_msg=f"frame {t + 1}")
        np.testing.assert_allclose(control_block(layouts, pose, written), f.C[t + 1], atol=ATOL, rtol=0)


def test_a_hand_without_a_target_gets_zero_trajectories_whatever_controlnet_predicts(sitting):
    # synth.features: C is zero at every key where the hand has no target; a network's output need
    # not be, so the write-back enforces it
    layouts = sitting.layouts
    out = layouts.controlnet_output
    state = start_state(sitting.take, 310)  # both hands have targets here
    y = sitting.targets.controlnet_output[310].astype(np.float64)
    y[out.slice("hand_trajectories")] = 0.25
    targets = state.control.hand_targets.copy()
    targets[1] = np.nan  # the left hand's target gone
    written = decode_controlnet(layouts, state, y, hand_points=state.control.hand_points, hand_targets=targets)
    np.testing.assert_array_equal(written.hand_trajectories[1], 0.0)
    np.testing.assert_array_equal(written.hand_trajectories[0], 0.25)
    c = layouts.posenet_input.block("C").parts  # C's own layout: its vector alone
    np.testing.assert_array_equal(c.view(control_block(layouts, state.pose, written), "hand_points.left"), 0.0)


def test_a_hand_without_a_target_keeps_its_predicted_phases_unless_they_are_asked_zero(sitting):
    layouts = sitting.layouts
    out = layouts.controlnet_output
    state = start_state(sitting.take, 310)
    y = sitting.targets.controlnet_output[310].astype(np.float64)
    y[out.slice("phase_updates")] = 0.5
    targets = state.control.hand_targets.copy()
    targets[1] = np.nan  # the left hand has no target (yet)
    kept = decode_controlnet(layouts, state, y, hand_points=state.control.hand_points, hand_targets=targets)
    zeroed = decode_controlnet(layouts, state, y, hand_points=state.control.hand_points, hand_targets=targets,
                               phases_without_target="zero")
    np.testing.assert_array_equal(kept.local_phases, 0.5)
    np.testing.assert_array_equal(zeroed.local_phases[:, 1], 0.0)  # (keys, hands, width)
    np.testing.assert_array_equal(zeroed.local_phases[:, 0], 0.5)  # the right hand has its target
    with pytest.raises(UsageError, match="phases_without_target"):
        decode_controlnet(layouts, state, y, hand_points=state.control.hand_points, hand_targets=targets,
                          phases_without_target="none")


def test_the_ramp_phase_layout_round_trips_too(ramp):
    for t in (120, 310, 321):
        step = ramp.step(start_state(ramp.take, t), t)
        ramp.assert_inputs_are_the_features(step.inputs, t + 1, atol=ATOL)


# ---- many steps ---------------------------------------------------------------------------------------
def test_a_teacher_forced_rollout_past_one_second_keeps_every_input_equal_to_the_features(sitting):
    # 50 steps from frame 280: from frame 310 on the whole history (roots, styles, phases, hand points,
    # local phases) is the rollout's own, through the walk, the hand targets and sitting down
    first, steps = 280, 50
    state = start_state(sitting.take, first)
    for t in range(first, first + steps):
        step = sitting.step(state, t)
        state, s = step.state, t + 1
        if s - first in (1, 30, 31, 40, steps):
            sitting.assert_inputs_are_the_features(step.inputs, s, atol=ATOL)
            assert np.abs(step.body.joints - sitting.motion.joints[s]).max() < MM
    drift = state.pose.global_phases[0] - sitting.targets.global_phase[first + steps]
    assert abs(drift) < 1e-5  # the unwrapped phase, summed over 50 updates


# ---- the body from axes, on its own -----------------------------------------------------------------------
def test_joint_rotations_recover_exact_axes_and_give_noisy_ones_their_nearest_rotation():
    rng = np.random.default_rng(4)
    rot = axis_angle_to_matrix(rng.normal(size=(22, 3)))
    np.testing.assert_allclose(joint_rotations(rot[:, :, 2], rot[:, :, 1]), rot, atol=1e-12)
    forward = rot[:, :, 2] * 1.3 + rng.normal(scale=0.05, size=(22, 3))
    up = rot[:, :, 1] * 0.8 + rng.normal(scale=0.05, size=(22, 3))
    noisy = joint_rotations(forward, up)
    np.testing.assert_allclose(noisy @ noisy.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (22, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(noisy), 1.0, atol=1e-12)
    # the nearest rotation to the normalised axes' frame (up x forward, up, forward): no closer than
    # the true rotation, which is one of the candidates
    f = forward / np.linalg.norm(forward, axis=1, keepdims=True)
    u = up / np.linalg.norm(up, axis=1, keepdims=True)
    frame = np.stack([np.cross(u, f), u, f], axis=-1)
    assert np.all(np.linalg.norm(noisy - frame, axis=(1, 2)) <= np.linalg.norm(rot - frame, axis=(1, 2)) + 1e-12)


def test_a_pose_fitted_to_a_random_bodys_joints_and_axes_reproduces_that_body():
    rng = np.random.default_rng(5)
    skeleton = skeleton_from_height(1.62)
    poses = rng.normal(scale=0.4, size=72)
    poses[66:] = 0.0  # the hands turn with their wrists
    trans = np.array([1.0, -2.0, 0.9])
    fk = forward_kinematics(skeleton, poses, trans)
    body = pose_from_joints(skeleton, fk.positions[:22], fk.rotations[:22, :, 2], fk.rotations[:22, :, 1])
    np.testing.assert_allclose(body.joints, fk.positions, atol=1e-9)
    np.testing.assert_allclose(body.trans, trans, atol=1e-12)
    np.testing.assert_allclose(axis_angle_to_matrix(body.poses.reshape(24, 3)),
                               axis_angle_to_matrix(poses.reshape(24, 3)), atol=1e-9)


def test_a_torch_output_decodes_as_its_numpy_values(sitting):
    state = start_state(sitting.take, 120)
    y = sitting.targets.posenet_output[120]
    a = decode_posenet(sitting.layouts, state, y).state
    b = decode_posenet(sitting.layouts, state, torch.from_numpy(y.copy()).requires_grad_()).state
    np.testing.assert_array_equal(a.joint_positions, b.joint_positions)


# ---- bad input ------------------------------------------------------------------------------------------
def test_bad_outputs_and_states_are_refused_in_one_sentence(sitting):
    layouts = sitting.layouts
    state = start_state(sitting.take, 120)
    y = sitting.targets.posenet_output[120].astype(np.float64)
    c = sitting.targets.controlnet_output[120].astype(np.float64)
    control = state.control
    with pytest.raises(UsageError, match="536 values"):
        decode_posenet(layouts, state, y[:-1])
    with pytest.raises(UsageError, match="536 values"):
        decode_posenet(layouts, state, np.stack([y, y]))
    bad = y.copy()
    bad[40] = np.nan
    with pytest.raises(InputError, match="non-finite values .*index 40"):
        decode_posenet(layouts, state, bad)
    with pytest.raises(UsageError, match="RolloutState"):
        decode_posenet(layouts, state.pose, y)
    with pytest.raises(UsageError, match="CouchLayouts"):
        decode_posenet(sitting.extractor, state, y)
    with pytest.raises(UsageError, match=f"{layouts.controlnet_output.total} values"):
        decode_controlnet(layouts, state, c[:10], hand_points=control.hand_points, hand_targets=control.hand_targets)
    bad_c = c.copy()
    bad_c[3] = np.inf
    with pytest.raises(InputError, match="ControlNet output holds 1 non-finite"):
        decode_controlnet(layouts, state, bad_c, hand_points=control.hand_points, hand_targets=control.hand_targets)
    with pytest.raises(InputError, match="finite point or all NaN"):
        next_inputs(sitting.extractor, SKELETON, state, y, c, hand_targets=[[0.1, np.nan, 0.3], [np.nan] * 3])
    with pytest.raises(UsageError, match="frame must be a frame of the take, 0 to 419"):
        start_state(sitting.take, 420)
    with pytest.raises(UsageError, match="must have shape"):
        ControlState(control.hand_points[:1], control.hand_targets, control.hand_trajectories, control.local_phases,
                     control.past_hand_points, control.past_local_phases)


def test_predictions_that_are_not_a_pose_are_refused_naming_the_joint_or_key(sitting):
    layouts = sitting.layouts
    out = layouts.posenet_output
    state = start_state(sitting.take, 120)
    y = sitting.targets.posenet_output[120].astype(np.float64)
    flat = y.copy()
    flat[out.indices("future_trajectory.direction")[6:8]] = 0.0  # key 9's facing (the 4th future key)
    with pytest.raises(InputError, match="trajectory facing of key 9 has no direction on the ground"):
        decode_posenet(layouts, state, flat)
    pose = decode_posenet(layouts, state, y).state
    up = pose.joint_up.copy()
    up[7] = pose.joint_forward[7]
    with pytest.raises(InputError, match="joint 7: its predicted forward and up axes are parallel"):
        pose_from_joints(SKELETON, pose.joint_positions, pose.joint_forward, up)
    with pytest.raises(UsageError, match=r"\(22, 3\)"):
        pose_from_joints(SKELETON, pose.joint_positions[:21], pose.joint_forward, pose.joint_up)

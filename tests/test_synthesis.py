"""The COUCH synthesis loop (synth/synthesis.py) with tiny random networks.

Ground truth without a trained model: "hold" networks. A still take (one pose repeated) has, by
synth.targets, one PoseNet output for every pair: the pose staying where it is. A tiny random
PoseNet whose output normalisation has that output as its mean and a small deviation predicts the
pose staying put, plus noise of that size that still depends on every input; so a rollout from that
pose must stay at it, and anything the loop gets wrong (normalisation, decoding, the blends, the
state carried) shows as a body that moves. The box chair and the procedural sitting capture are
tests/test_features.py's and sim.capture's.
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from body.skeleton import JOINT_INDEX, forward_kinematics
from core.errors import InputError, UsageError
from fusion.align import RigidTransform, yaw_matrix
from sim.capture import Chair, sitting_motion
from synth.features import FeatureExtractor, character_roots
from synth.labels import interaction_labels
from synth.layout import CURRENT_KEY, FUTURE_KEYS, KEY_COUNT, SERIES_FPS
from synth.networks import CouchNetworks, build_networks
from synth.rollout import decode_posenet
from synth.synthesis import (
    FREE,
    NETWORK_CONTROL,
    PROVENANCE_NAMES,
    ContactGoal,
    SynthesisRequest,
    blend_joint_positions,
    blend_trajectory,
    ease_goal,
    goal_key_weights,
    goal_reached,
    network_control,
    next_goal,
    runtime_blend,
    slerp_directions,
    standing_take,
    start_rollout,
    synthesize,
    trajectory_goal_weights,
)
from synth.targets import couch_targets
from synth.training import small_config
from tests.test_features import SKELETON, box_chair, moved, upright

MM = 1e-3
SEAT_TOP = Chair().seat_height_m
SEAT_FRONT = Chair().seat_depth_m / 2
SIT_FRAME = 321  # sitting_motion(14 s, seed 3): seated from frame 319, both hands on the chair 305-322


def still(motion, frame: int, frames: int = 40):
    """``motion``'s frame held for ``frames`` frames at 30 fps."""
    pick = np.full(frames, frame)
    return replace(motion, poses=motion.poses[pick], trans=motion.trans[pick], joints=motion.joints[pick],
                   time=np.arange(frames) / SERIES_FPS, mocap_framerate=float(SERIES_FPS),
                   foot_contacts=motion.foot_contacts[pick], valid=motion.valid[pick],
                   provenance=motion.provenance[pick])


def hold_output(chair, take) -> np.ndarray:
    """The PoseNet output of a still take's middle pair (synth.targets): stay as you are."""
    extractor = FeatureExtractor(chair)
    targets = couch_targets(extractor, take, extractor.features(take))
    return targets.posenet_output[targets.pair_count // 2]


def hold_networks(hold: np.ndarray, *, noise: float, seed: int = 0, contact=None,
                  contact_std: float = 0.03) -> CouchNetworks:
    """Tiny random networks whose PoseNet predicts ``hold`` plus ``noise`` times its own random output;
    with ``contact`` (3,) chair frame, ContactNet proposes both hands there give or take ``contact_std``."""
    nets = build_networks(small_config("starke"), seed=seed)
    p = nets.posenet
    p.set_normalisation(np.zeros(p.in_size), np.ones(p.in_size), hold, np.full(p.out_size, noise),
                        gating_mean=np.zeros(p.gating_size), gating_std=np.ones(p.gating_size))
    if contact is not None:
        c = nets.contactnet
        c.set_normalisation(np.zeros(c.in_size), np.ones(c.in_size), np.tile(contact, 2),
                            np.full(c.out_size, contact_std))
    return nets


@pytest.fixture(scope="module")
def chair():
    return box_chair()


@pytest.fixture(scope="module")
def standing(chair):
    return standing_take(chair, SKELETON)


@pytest.fixture(scope="module")
def standing_nets(chair, standing):
    return hold_networks(hold_output(chair, standing), noise=1e-6)


@pytest.fixture(scope="module")
def seated(chair):
    """A seated person, both hands on the chair, held still for 40 frames."""
    return still(sitting_motion(14.0, fps=30, seed=3), SIT_FRAME)


@pytest.fixture(scope="module")
def seated_hold(chair, seated):
    return hold_output(chair, seated)


def seat_point(x: float = 0.0, y: float = 0.0) -> np.ndarray:
    """A point on the seat's top face, chair frame."""
    return np.array([x, y, SEAT_TOP])


# ---- the loop -------------------------------------------------------------------------------------------------
def test_the_loop_returns_a_30_fps_motion_of_the_requested_frames_marked_synthesized(chair, standing_nets):
    result = synthesize(standing_nets, SynthesisRequest(chair, [(seat_point(), FREE)], seconds=0.4))
    m = result.motion
    assert m.frame_count == 12 == result.report.frames
    assert m.mocap_framerate == SERIES_FPS
    np.testing.assert_allclose(np.diff(m.time), 1 / SERIES_FPS, rtol=0, atol=1e-12)
    assert m.provenance_names == PROVENANCE_NAMES == ("synthesized",) and np.all(m.provenance == 0)
    assert m.valid.all() and np.isfinite(m.joints).all()
    # the joints are the character's forward kinematics of the poses, not loose points
    np.testing.assert_allclose(forward_kinematics(SKELETON, m.poses, m.trans).positions, m.joints, atol=1e-9)
    assert result.contact_labels.shape == (12, 5) and result.hand_targets.shape == (12, 2, 3)
    assert result.goal.shape == (12,)
    assert json.loads(json.dumps(result.report.to_dict()))["frames"] == 12
    # standing, the character has no hand target yet: targets come once it sits, as in training
    assert np.isnan(result.hand_targets).all() and np.all(result.goal == -1)
    assert result.report.goals[0].active_frame is None


def test_posenet_sees_no_local_phase_of_a_hand_before_its_target_is_active_unless_asked(chair, standing):
    # a ControlNet that predicts a strong phase everywhere; the standing character never sits, so no
    # hand gets its target: in training such a hand's phase is zero on 97.7% of the frames
    nets = hold_networks(hold_output(chair, standing), noise=1e-6)
    c = nets.controlnet
    mean = np.zeros(c.out_size)
    mean[c.layouts.controlnet_output.slice("phase_updates")] = 0.7
    c.set_normalisation(np.zeros(c.in_size), np.ones(c.in_size), mean, np.full(c.out_size, 1e-6))
    layout = nets.posenet.layouts.posenet_input
    phases = np.concatenate([layout.indices(f"C.local_phases.{h}") for h in ("right", "left")])
    seen = []
    hook = nets.posenet.register_forward_pre_hook(lambda module, args: seen.append(args[0][0, phases].numpy().copy()))
    try:
        request = SynthesisRequest(chair, [(seat_point(), seat_point(y=0.2))], seconds=0.3)
        synthesize(nets, request)
        default = np.array(seen)
        seen.clear()
        synthesize(nets, request, phases_without_target="predicted")
        predicted = np.array(seen)
    finally:
        hook.remove()
    # the input normalisation is the identity: these are C's raw values, frame by frame
    np.testing.assert_array_equal(default, 0.0)
    assert np.abs(predicted[1:]).max() > 0.5  # from the second frame on, ControlNet's phases reach C
    with pytest.raises(UsageError, match="phases_without_target"):
        synthesize(nets, request, phases_without_target="off")


def test_the_loop_blends_the_predicted_joints_with_the_previous_ones_advanced_by_the_predicted_velocity(
        chair, standing):
    # a held pose whose joints are predicted to move at v but stay where they are: with the 50/50
    # blend the body settles v / 30 s ahead (x = (x + v / 30) / 2 + 0 / 2 after n frames: (1 - 2^-n) v / 30)
    hold = hold_output(chair, standing).copy()
    layout = FeatureExtractor(chair).layouts.posenet_output
    v = np.array([0.3, 0.0, 0.0])  # m/s, root axes: forward
    hold[layout.indices("posture.velocity")] = np.tile(v, 22)
    nets = hold_networks(hold, noise=1e-6)
    result = synthesize(nets, SynthesisRequest(chair, [(seat_point(), FREE)], seconds=0.2))
    forward = -chair.placement.rotation[:, 0]  # the standing start faces the chair
    ahead = (result.motion.joints[:, 0] - standing.joints[-1, 0]) @ forward
    np.testing.assert_allclose(ahead, (1 - 0.5 ** np.arange(1, 7)) * 0.3 / SERIES_FPS, atol=1e-5)


def test_the_standing_start_stands_two_metres_in_front_of_the_chair_facing_it_and_the_rollout_continues_it(
        chair, standing, standing_nets):
    root, facing = character_roots(standing.joints[-1:])
    forward = chair.placement.rotation[:, 0]
    np.testing.assert_allclose(root[0], chair.placement.translation + 2.0 * forward, atol=1e-9)
    np.testing.assert_allclose(facing[0], -forward, atol=1e-9)
    lowest = min(float(standing.joints[-1][:, 2].min()), 0.0)
    assert -0.01 < lowest <= 0.0  # on the floor, not under it
    # hands lowered beside the body, below the shoulders
    for side in ("left", "right"):
        assert standing.joints[-1, JOINT_INDEX[f"{side}_hand"], 2] < standing.joints[-1, JOINT_INDEX[f"{side}_shoulder"], 2] - 0.4
    result = synthesize(standing_nets, SynthesisRequest(chair, [(seat_point(), FREE)], seconds=0.2))
    assert result.report.start == "standing" and result.motion.time[0] == 0.0
    assert np.abs(result.motion.joints - standing.joints[-1]).max() < MM


@pytest.mark.parametrize("fps", [30.0, 60.0])
def test_a_recorded_start_is_continued_one_frame_after_its_last_frame(chair, fps):
    recording = upright(int(2 * fps), heading_deg=-150.0, start=(3.0, 2.0), fps=fps)
    nets = hold_networks(hold_output(chair, upright(40, heading_deg=-150.0, start=(3.0, 2.0))), noise=1e-6)
    result = synthesize(nets, SynthesisRequest(chair, [(seat_point(), FREE)], start=recording, seconds=0.3))
    m = result.motion
    assert result.report.start == "recorded"
    np.testing.assert_allclose(m.time, recording.time[-1] + np.arange(1, 10) / SERIES_FPS, atol=1e-9)
    assert np.abs(m.joints - recording.joints[-1]).max() < MM


def test_the_same_seed_gives_the_same_motion_and_another_seed_another_when_contacts_are_sampled(
        chair, seated, seated_hold):
    nets = hold_networks(seated_hold, noise=1e-3, contact=seat_point())

    def run(seed: int):
        return synthesize(nets, SynthesisRequest(chair, [ContactGoal()], start=seated, seconds=0.3, seed=seed))

    a, b, c = run(1), run(1), run(2)
    assert np.array_equal(a.motion.joints, b.motion.joints) and np.array_equal(a.hand_targets, b.hand_targets)
    assert [o.to_dict() for o in a.report.contacts] == [o.to_dict() for o in b.report.contacts]
    assert all(o.source == "sampled" and o.kept for o in a.report.contacts + c.report.contacts)
    assert not np.allclose(a.report.goals[0].targets, c.report.goals[0].targets, atol=1e-4)
    assert not np.array_equal(a.motion.joints, c.motion.joints)
    # a seated start has its targets from the first frame: the sampled ones, in the scene
    np.testing.assert_allclose(c.hand_targets[0], chair.to_scene(c.report.goals[0].targets), atol=1e-9)


# ---- contacts ------------------------------------------------------------------------------------------------
def test_a_contact_30_cm_off_the_chair_is_dropped_with_its_distance_and_one_5_cm_off_is_snapped_onto_it(
        chair, standing_nets):
    near = seat_point(0.05, -0.1) + [0.0, 0.0, 0.05]
    far = np.array([SEAT_FRONT + 0.30, 0.1, SEAT_TOP - 0.02])
    result = synthesize(standing_nets, SynthesisRequest(chair, [(near, far)], seconds=0.1))
    right, left = result.report.contacts
    assert right.kept and right.source == "given" and right.message == ""
    np.testing.assert_allclose(right.point, seat_point(0.05, -0.1), atol=1e-4)
    assert chair.distance(right.point[None])[0] < 1e-4
    assert not left.kept and left.point is None and abs(left.distance_m - 0.30) < 1e-3
    assert "left hand" in left.message and "30.0 cm" in left.message
    assert result.report.messages == (left.message,)
    assert np.all(np.isnan(result.report.goals[0].targets[1]))


def test_when_every_contact_is_dropped_synthesis_refuses_in_one_sentence(chair, standing_nets):
    far = [(np.array([SEAT_FRONT + 0.30, 0.0, SEAT_TOP]), np.array([0.0, 0.0, 1.5]))]
    with pytest.raises(UsageError) as error:
        synthesize(standing_nets, SynthesisRequest(chair, far, seconds=0.1))
    message = str(error.value)
    assert "dropped" in message and "30.0 cm" in message and "\n" not in message and message.count(". ") == 0


def test_a_goal_whose_contacts_are_all_dropped_is_skipped_and_said_so(chair, standing_nets):
    far = (np.array([SEAT_FRONT + 0.30, 0.0, SEAT_TOP]), FREE)
    result = synthesize(standing_nets, SynthesisRequest(chair, [far, (seat_point(), FREE)], seconds=0.1))
    assert result.report.goals[0].skipped and not result.report.goals[1].skipped
    assert any("goal 1 is skipped" in m for m in result.report.messages)


# ---- the series -----------------------------------------------------------------------------------------------
def test_a_goal_is_reached_when_every_hand_with_a_target_is_within_20_cm_of_it():
    targets = np.array([[0.3, -0.2, 0.45], [np.nan, np.nan, np.nan]])
    at = targets.copy()
    at[1] = [5.0, 5.0, 5.0]  # a hand without a target may be anywhere
    assert goal_reached(at, targets)
    assert goal_reached(at + [0.2, 0.0, 0.0], targets)
    assert not goal_reached(at + [0.21, 0.0, 0.0], targets)
    both = np.array([[0.3, -0.2, 0.45], [0.3, 0.2, 0.45]])
    assert not goal_reached(np.array([both[0], both[1] + [0.0, 0.0, 0.3]]), both)
    assert goal_reached(both + 0.05, both)
    assert not goal_reached(both, np.full((2, 3), np.nan))  # no target: nothing to reach


def test_the_series_moves_to_the_next_goal_once_the_current_is_reached_and_keeps_the_last():
    assert next_goal(0, 3, reached=False) == 0
    assert next_goal(0, 3, reached=True) == 1
    assert next_goal(2, 3, reached=True) == 2
    with pytest.raises(UsageError):
        next_goal(3, 3, reached=True)


def test_a_hand_at_its_target_gives_the_next_frame_the_next_goals_target(chair, seated, seated_hold):
    # the right hand rests on the chair: its contact point is the first goal; the second lies on the
    # backrest, far from it, so the held pose never reaches it
    point = interaction_labels(seated, chair).hand_points[-1, 0]
    backrest = np.array([-SEAT_FRONT - 0.025, 0.2, SEAT_TOP + 0.45])
    nets = hold_networks(seated_hold, noise=1e-6)
    result = synthesize(nets, SynthesisRequest(chair, [(point, FREE), (backrest, FREE)], start=seated, seconds=0.2))
    first, second = result.report.goals
    assert first.active_frame == 0 and first.reached_frame == 0
    assert second.active_frame == 1 and second.reached_frame is None
    np.testing.assert_array_equal(result.goal, [0, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(result.hand_targets[0, 0], chair.to_scene(first.targets[0]), atol=1e-9)
    np.testing.assert_allclose(result.hand_targets[1:, 0], np.broadcast_to(chair.to_scene(second.targets[0]), (5, 3)),
                               atol=1e-9)
    assert np.isnan(result.hand_targets[:, 1]).all()


# ---- the blending ---------------------------------------------------------------------------------------------
def test_joint_positions_are_half_way_between_the_previous_pose_advanced_by_the_velocity_and_the_prediction():
    previous = np.array([[0.0, 0.0, 1.0], [1.0, 2.0, 3.0]])
    velocity = np.array([[3.0, 0.0, 0.0], [0.0, -1.5, 0.0]])  # m/s: 0.1 m and -0.05 m in a frame
    predicted = np.array([[0.3, 0.0, 1.0], [1.0, 2.0, 3.2]])
    np.testing.assert_allclose(blend_joint_positions(previous, predicted, velocity),
                               [[0.2, 0.0, 1.0], [1.0, 1.975, 3.1]], atol=1e-12)


def test_network_control_is_0_1_idle_0_25_walk_0_9_sit_and_averages_a_mixed_command():
    assert [network_control(np.eye(3)[i]) for i in range(3)] == [0.1, 0.25, 0.9]
    assert tuple(NETWORK_CONTROL.values()) == (0.1, 0.25, 0.9)
    assert network_control([1.0, 0.0, 1.0]) == pytest.approx(0.5)
    with pytest.raises(UsageError):
        network_control([0.0, 0.0, 0.0])


def test_goal_keys_are_eased_toward_the_prediction_by_their_weight():
    w = goal_key_weights()
    np.testing.assert_allclose(w[[0, CURRENT_KEY, KEY_COUNT - 1]], [(1 / 61) ** 2, (31 / 61) ** 2, 1.0], atol=1e-12)
    weights = w * 0.9
    current_p, predicted_p = np.zeros((KEY_COUNT, 3)), np.tile([1.0, -2.0, 0.5], (KEY_COUNT, 1))
    current_d, predicted_d = np.tile([1.0, 0.0, 0.0], (KEY_COUNT, 1)), np.tile([0.0, 2.0, 0.0], (KEY_COUNT, 1))
    current_a, predicted_a = np.tile([1.0, 0.0, 0.0], (KEY_COUNT, 1)), np.tile([0.0, -0.5, 1.4], (KEY_COUNT, 1))
    p, d, a = ease_goal(current_p, current_d, current_a, predicted_p, predicted_d, predicted_a, weights)
    np.testing.assert_allclose(p, weights[:, None] * predicted_p, atol=1e-12)
    angle = weights * np.pi / 2  # a quarter turn, eased by the weight, of unit length
    np.testing.assert_allclose(d, np.stack([np.cos(angle), np.sin(angle), 0 * angle], axis=1), atol=1e-12)
    np.testing.assert_allclose(a, np.clip(current_a + weights[:, None] * (predicted_a - current_a), 0, 1), atol=1e-12)
    assert a.min() >= 0.0 and a.max() <= 1.0


def test_directions_are_slerped_on_the_circle_and_opposite_ones_turn_about_the_vertical():
    x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 3.0, 0.0])
    np.testing.assert_allclose(slerp_directions(x, y, 0.5), [np.sqrt(0.5), np.sqrt(0.5), 0.0], atol=1e-12)
    np.testing.assert_allclose(slerp_directions(x, y, 0.0), x, atol=1e-12)
    np.testing.assert_allclose(slerp_directions(x, y, 1.0), [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(slerp_directions(x, -x, 0.5), [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(slerp_directions([1.0, 0.0], [-1.0, 0.0], 0.25), [np.sqrt(0.5), np.sqrt(0.5)],
                               atol=1e-12)
    with pytest.raises(InputError):
        slerp_directions(x, np.zeros(3), 0.5)


def test_trajectory_keys_move_toward_the_inverse_trajectory_the_more_the_nearer_the_goal():
    j = np.arange(7) / 7.0
    np.testing.assert_allclose(trajectory_goal_weights(np.zeros(7)), [0, 1, 1, 1, 1, 1, 1], atol=0)
    np.testing.assert_allclose(trajectory_goal_weights(np.ones(7)), np.r_[0, j[1:]], atol=1e-12)
    np.testing.assert_allclose(trajectory_goal_weights(np.full(7, 2.0)), np.r_[0, j[1:] ** 4], atol=1e-12)
    position, direction = np.zeros((7, 2)), np.tile([1.0, 0.0], (7, 1))
    inverse_p, inverse_d = np.tile([2.0, 4.0], (7, 1)), np.tile([0.0, 1.0], (7, 1))
    w = np.linspace(0, 1, 7)
    p, d = blend_trajectory(position, direction, inverse_p, inverse_d, w)
    np.testing.assert_allclose(p, w[:, None] * [2.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(d, np.stack([np.cos(w * np.pi / 2), np.sin(w * np.pi / 2)], axis=1), atol=1e-12)


def test_the_blend_written_in_the_root_frame_is_the_blend_in_the_scene(chair, standing):
    # the blends are lerps and slerps, so blending the output in frame t's root frame and decoding it
    # must give what blending the decoded prediction in the scene gives. The standing take is turned
    # off its facing of the chair, so that the goal's axes in the root frame are no symmetric turn
    extractor = FeatureExtractor(chair)
    layouts = extractor.layouts
    state, _ = start_rollout(extractor, moved(standing, 40.0, (0.5, -0.3)), np.full((2, 3), np.nan))
    rng = np.random.default_rng(5)
    y = hold_output(chair, standing) + 0.05 * rng.standard_normal(layouts.posenet_output.total)
    blended = decode_posenet(layouts, state, runtime_blend(layouts, state, y, [0.0, 0.0, 1.0])).state
    raw = decode_posenet(layouts, state, y).state
    now = state.pose
    np.testing.assert_allclose(blended.joint_positions,
                               0.5 * (now.joint_positions + raw.joint_velocity / SERIES_FPS) + 0.5 * raw.joint_positions,
                               atol=1e-9)
    w = goal_key_weights() * 0.9
    np.testing.assert_allclose(blended.goal_position, now.goal_position + w[:, None] * (raw.goal_position -
                                                                                         now.goal_position), atol=1e-9)
    np.testing.assert_allclose(blended.goal_direction, slerp_directions(now.goal_direction, raw.goal_direction, w),
                               atol=1e-9)
    # trajectory keys 7-12 toward the inverse trajectory set on frame t's goal, in the scene
    goal = now.goal_position[CURRENT_KEY] * [1.0, 1.0, 0.0]
    f = now.goal_direction[CURRENT_KEY, :2] / np.linalg.norm(now.goal_direction[CURRENT_KEY, :2])
    axes = np.array([[f[0], -f[1]], [f[1], f[0]]])
    inverse = layouts.posenet_output.view(y, "inverse_trajectory.position") @ axes.T + goal[:2]
    distance = np.linalg.norm(raw.trajectory_position[:, :2] - now.goal_position[list(FUTURE_KEYS), :2], axis=1)
    weight = trajectory_goal_weights(distance)
    assert weight[-1] > 0.1  # the check below sees the blend
    np.testing.assert_allclose(blended.trajectory_position[:, :2],
                               raw.trajectory_position[:, :2] + weight[:, None] * (inverse - raw.trajectory_position[:, :2]),
                               atol=1e-9)
    np.testing.assert_allclose(blended.root_position, raw.root_position, atol=1e-12)  # key 6 is the next root


# ---- bad input ------------------------------------------------------------------------------------------------
def one_sentence(error) -> str:
    message = str(error.value)
    assert "\n" not in message and message.count(". ") == 0, message
    return message


def test_a_start_pose_inside_the_chair_is_refused(chair, standing, standing_nets):
    # the standing take moved onto the chair's origin and sunk until its pelvis is in the seat
    shift = chair.placement.translation - standing.joints[-1, 0] * [1.0, 1.0, 0.0]
    shift[2] = SEAT_TOP - 0.025 - standing.joints[-1, 0, 2]
    sunk = replace(standing, trans=standing.trans + shift, joints=standing.joints + shift)
    with pytest.raises(InputError) as error:
        synthesize(standing_nets, SynthesisRequest(chair, [(seat_point(), FREE)], start=sunk, seconds=0.1))
    assert "inside the chair" in one_sentence(error) and "pelvis" in str(error.value)


@pytest.mark.parametrize("seconds", [0, -1.0, float("nan"), "2"])
def test_a_length_that_is_not_a_positive_number_of_seconds_is_refused(chair, seconds):
    with pytest.raises(UsageError) as error:
        SynthesisRequest(chair, seconds=seconds)
    assert "seconds" in one_sentence(error)


def test_a_chair_pose_places_the_chair_in_the_scene_and_leaves_the_given_chair_as_it_was(chair):
    pose = RigidTransform(yaw_matrix(np.radians(90.0)), np.array([-1.0, 2.0, 0.0]))
    placed = SynthesisRequest(chair, chair_pose=pose).chair
    np.testing.assert_array_equal(placed.placement.rotation, pose.rotation)
    np.testing.assert_array_equal(placed.placement.translation, pose.translation)
    np.testing.assert_array_equal(placed.vertices, chair.vertices)
    assert chair.placement.translation.tolist() != pose.translation.tolist()
    root, _ = character_roots(standing_take(placed, SKELETON).joints[-1:])
    np.testing.assert_allclose(root[0], [-1.0, 4.0, 0.0], atol=1e-9)  # 2 m along the turned chair's forward (+y)


def test_a_chair_that_is_not_a_mesh_is_refused(chair):
    with pytest.raises(UsageError) as error:
        SynthesisRequest(chair.vertices)
    assert "mesh" in one_sentence(error)


def test_networks_of_another_layout_are_refused(chair, standing_nets):
    ramp = build_networks(small_config("ramp"), seed=0)
    mixed = CouchNetworks(standing_nets.contactnet, ramp.controlnet, standing_nets.posenet)
    with pytest.raises(UsageError) as error:
        synthesize(mixed, SynthesisRequest(chair, [(seat_point(), FREE)], seconds=0.1))
    assert "layout" in one_sentence(error)


def test_a_goal_without_any_hand_and_a_sampled_contact_without_contactnet_are_refused(chair, standing_nets):
    with pytest.raises(UsageError) as error:
        ContactGoal(FREE, FREE)
    one_sentence(error)
    nets = {"controlnet": standing_nets.controlnet, "posenet": standing_nets.posenet}
    with pytest.raises(UsageError) as error:
        synthesize(nets, SynthesisRequest(chair, [ContactGoal()], seconds=0.1))
    assert "ContactNet" in one_sentence(error)


def test_the_networks_modes_and_torchs_flags_are_left_as_they_were(chair, standing_nets):
    standing_nets.posenet.train()
    standing_nets.controlnet.eval()
    onednn = torch.backends.mkldnn.enabled
    try:
        synthesize(standing_nets, SynthesisRequest(chair, [(seat_point(), FREE)], seconds=0.1))
        assert standing_nets.posenet.training and not standing_nets.controlnet.training
        assert not torch.is_inference_mode_enabled() and torch.backends.mkldnn.enabled == onednn
    finally:
        standing_nets.posenet.eval()

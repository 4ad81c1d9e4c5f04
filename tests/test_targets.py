"""The COUCH training targets (synth/targets.py) against motions whose answers are known by construction,
and against the inputs of the next frame (synth/features.py) computed independently.

Ground truth: a rigid upright body gliding at a known speed with its right foot striking at known
frames (tests/test_features.upright), the procedural sitting capture with its box chair, and the
dataset folders of tests/test_dataset.
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

import cli
from body.skeleton import JOINT_INDEX
from core.errors import UsageError
from fusion.align import RigidTransform, yaw_matrix
from synth.chair import ChairMesh
from synth.features import FeatureExtractor, FeatureSettings
from synth.labels import LABELS, interaction_labels
from synth.layout import CONTROL_TRAJECTORY_SCALE, FUTURE_KEYS, KEY_FRAME_OFFSETS, couch_layouts
from synth.targets import IDLE_CYCLE_HZ, couch_targets, global_phase, motion_targets, wrap_cycles
from tests.test_dataset import _sequence
from tests.test_features import FAR, box_chair, moved, sitting_motion, upright

FPS = 30
ATOL = 1e-4  # float32 values of a few metres
FUTURE = list(FUTURE_KEYS)


def _walker(frames: int = 90, heading_deg: float = 30.0, speed: float = 1.2, period: int = 30, first: int = 10):
    """An upright body gliding straight at ``speed`` m/s, its right foot striking every ``period``
    frames from ``first`` on (in contact half of each cycle), the left foot half a cycle later."""
    h = np.radians(heading_deg)
    m = upright(frames, heading_deg, velocity=(speed * np.cos(h), speed * np.sin(h)))
    feet = np.zeros((frames, 4), bool)  # left_heel, left_toe, right_heel, right_toe
    cycle = (np.arange(frames) - first) % period
    feet[:, 2] = feet[:, 3] = (cycle < period // 2) & (np.arange(frames) >= first)
    feet[:, 0] = feet[:, 1] = (cycle >= period // 2)
    return replace(m, foot_contacts=feet)


@pytest.fixture(scope="module")
def walking():
    m = _walker()
    f, tg = motion_targets(m, box_chair(FAR))
    return m, f, tg


@pytest.fixture(scope="module")
def sitting():
    motion = sitting_motion(24.0, fps=FPS, seed=3)
    chair = box_chair()
    extractor = FeatureExtractor(chair)
    features = extractor.features(motion)
    return motion, chair, extractor, features, couch_targets(extractor, motion, features)


# ---- sizes ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("phases", ["starke", "ramp"])
def test_every_target_has_the_layouts_size_and_one_row_per_pair(phases):
    layouts = couch_layouts(phases)
    _, tg = motion_targets(upright(40, 0.0), box_chair(FAR), settings=FeatureSettings(phases=phases))
    assert tg.posenet_output.shape == (39, layouts.posenet_output.total) == (39, 536)
    assert tg.gating_input.shape == (39, layouts.gating_input.total)
    assert tg.controlnet_output.shape == (39, layouts.controlnet_output.total)
    assert tg.pair_valid.shape == (39,) and tg.pair_valid.all()
    assert tg.contactnet_input.shape[1] == layouts.contactnet_input.total == 2048
    assert tg.contactnet_output.shape[1] == layouts.contactnet_output.total == 6
    for a in (tg.posenet_output, tg.gating_input, tg.controlnet_output, tg.contactnet_input, tg.contactnet_output):
        assert a.dtype == np.float32 and np.isfinite(a).all()
    if phases == "ramp":
        assert tg.gating_input.shape[1] == 416 and tg.controlnet_output.shape[1] == 56


def test_a_pair_with_an_invalid_frame_is_marked_invalid():
    m = upright(40, 0.0)
    valid = np.ones(40, bool)
    valid[10] = False
    _, tg = motion_targets(replace(m, valid=valid), box_chair(FAR))
    assert np.flatnonzero(~tg.pair_valid).tolist() == [9, 10]


def test_targets_of_another_motion_than_the_features_are_refused():
    extractor = FeatureExtractor(box_chair(FAR))
    f = extractor.features(upright(40, 0.0))
    with pytest.raises(UsageError, match="not the one the features"):
        couch_targets(extractor, upright(41, 0.0), f)


# ---- a straight walk --------------------------------------------------------------------------------------
def test_a_walkers_next_posture_is_the_current_one_moved_forward_by_speed_over_30(walking):
    _, f, tg = walking
    layouts = f.layouts
    now = layouts.posenet_input.view(f.posenet_input(), "J.position")[:-1]
    nxt = layouts.posenet_output.view(tg.posenet_output, "posture.position")
    np.testing.assert_allclose(nxt - now, np.broadcast_to([1.2 / FPS, 0.0, 0.0], now.shape), atol=ATOL)
    vel = layouts.posenet_output.view(tg.posenet_output, "posture.velocity")
    np.testing.assert_allclose(vel, np.broadcast_to([1.2, 0.0, 0.0], vel.shape), atol=1e-3)
    up = layouts.posenet_output.view(tg.posenet_output, "posture.up")
    np.testing.assert_allclose(up[:, 0], np.broadcast_to([0.0, 0.0, 1.0], up[:, 0].shape), atol=1e-5)  # pelvis


def test_a_walkers_future_trajectory_keys_lie_ahead_at_speed_times_time(walking):
    m, f, tg = walking
    out = f.layouts.posenet_output
    pos = out.view(tg.posenet_output, "future_trajectory.position")  # (T - 1, 7, 2)
    direction = out.view(tg.posenet_output, "future_trajectory.direction")
    styles = out.view(tg.posenet_output, "future_trajectory.styles")
    last = m.frame_count - 1
    for t in (0, 20, 40, 58):
        expected = [1.2 * (min(t + 1 + KEY_FRAME_OFFSETS[j], last) - t) / FPS for j in FUTURE]
        np.testing.assert_allclose(pos[t, :, 0], expected, atol=ATOL)
        np.testing.assert_allclose(pos[t, :, 1], 0.0, atol=ATOL)
        np.testing.assert_allclose(direction[t], np.broadcast_to([1.0, 0.0], (7, 2)), atol=1e-5)
    assert np.all(styles[:40, :, 1] == 1.0)  # walk


def test_the_global_phase_advances_one_cycle_per_right_foot_step(walking):
    _, f, tg = walking
    strikes = [10, 40, 70]
    np.testing.assert_allclose(tg.global_phase[strikes], [0.0, 1.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(tg.global_phase[25], 0.5, atol=1e-9)
    updates = f.layouts.posenet_output.view(tg.posenet_output, "phase_updates")[..., 0]  # (T - 1, 7)
    # inside the cycles one frame advances 1/30 of a cycle; key 12 of the next frame is 31 frames on
    np.testing.assert_allclose(updates[20, 0], 1 / 30, atol=1e-6)
    np.testing.assert_allclose(updates[20, -1], 31 / 30 - 1.0, atol=1e-6)  # wrapped to [0, 1)
    assert np.all((updates >= 0) & (updates < 1))


def test_the_global_phase_advances_at_the_idle_rate_without_steps_and_keeps_strikes_at_zero():
    still = global_phase(np.ones(90, bool))
    np.testing.assert_allclose(np.diff(still), IDLE_CYCLE_HZ / FPS)
    contact = np.zeros(300, bool)
    contact[[20, 50, 200]] = True  # two strikes a second apart, then a long stand
    phase = global_phase(contact)
    assert phase[50] - phase[20] == 1.0
    assert phase[200] == round(phase[200]) and phase[200] - phase[50] == round(150 * IDLE_CYCLE_HZ / FPS)
    np.testing.assert_allclose(np.diff(phase[:20]), IDLE_CYCLE_HZ / FPS)
    assert wrap_cycles(np.array([-1e-17, 2.25, 0.99999999])).tolist() == [0.0, 0.25, 0.0]


def test_the_gating_phase_terms_are_the_styles_times_sin_and_cos_of_the_phase(walking):
    _, f, tg = walking
    g = f.layouts.gating_input
    np.testing.assert_array_equal(g.take(tg.gating_input, "C"), f.C[:-1])
    terms = g.view(tg.gating_input, "phase_terms.styles").reshape(-1, 13, 3, 2)
    t = 30  # its current key is frame 30: 2/3 of the way from the strike at 10 to the one at 40
    p = 2 * np.pi * (20 / 30)
    np.testing.assert_allclose(terms[t, 6, 1], [np.sin(p), np.cos(p)], atol=1e-5)  # walk weight 1
    np.testing.assert_allclose(terms[t, 6, [0, 2]], 0.0, atol=1e-6)
    dist = g.view(tg.gating_input, "phase_terms.actions_distance").reshape(-1, 13, 3, 2)
    # the goal is the last root (89 frames from 0 at 1.2 m/s); the action at key 6 of frame 30 is walk
    d = 1.2 * (89 - 30) / FPS
    np.testing.assert_allclose(dist[t, 6, 1], d * np.array([np.sin(p), np.cos(p)]), atol=1e-4)


# ---- a seated person ---------------------------------------------------------------------------------------
def test_a_seated_persons_goal_is_the_chair_and_the_contacts_are_synth_labels(sitting):
    motion, chair, _, f, tg = sitting
    out = f.layouts.posenet_output
    labels = interaction_labels(motion, chair).labels
    np.testing.assert_array_equal(out.take(tg.posenet_output, "contacts"), labels[1:].astype(np.float32))
    seated = labels[:, LABELS.index("pelvis")]
    assert seated.sum() > 60
    goal = out.view(tg.posenet_output, "goals.position")  # (T - 1, 13, 3) in root t
    scene = np.einsum("tij,tkj->tki", f.root_rotation[:-1], goal) + f.root_position[:-1, None]
    last_seated = int(np.flatnonzero(seated)[-1])
    np.testing.assert_allclose(scene[:last_seated - 30], np.broadcast_to(chair.placement.translation,
                                                                         scene[:last_seated - 30].shape), atol=ATOL)
    actions = out.view(tg.posenet_output, "goals.actions")
    assert np.all(actions[:last_seated - 30, :, 2] == 1.0)  # sit
    inverse = out.view(tg.posenet_output, "inverse_trajectory.position")
    sat = np.flatnonzero(seated[1:-30])
    # seated, the root stands within a few cm of the chair origin on the ground
    assert np.abs(inverse[sat, 0]).max() < 0.2


def test_contactnet_has_one_pair_per_seated_segment_with_the_hands_contact_points(sitting):
    motion, chair, _, _, tg = sitting
    lab = interaction_labels(motion, chair)
    seated = lab.labels[:, 0]
    starts = np.flatnonzero(np.diff(np.concatenate([[0], seated.astype(int), [0]])) == 1)
    ends = np.flatnonzero(np.diff(np.concatenate([[0], seated.astype(int), [0]])) == -1)
    np.testing.assert_array_equal(tg.contactnet_frames, np.stack([starts, ends], axis=1))
    assert len(starts) >= 1
    for i, (a, b) in enumerate(zip(starts, ends)):
        for h in range(2):
            touching = np.flatnonzero(lab.hand_contacts[a:b, h])
            assert tg.contactnet_mask[i, h] == bool(touching.size)
            expected = lab.hand_points[a + touching[0], h] if touching.size else np.zeros(3)
            np.testing.assert_allclose(tg.contactnet_output[i, 3 * h:3 * h + 3], expected, atol=1e-6)
    assert tg.contactnet_mask.any()


def test_the_posenet_output_is_the_next_frames_inputs_moved_into_the_current_root(sitting):
    _, _, _, f, tg = sitting
    inp, out = f.layouts.posenet_input, f.layouts.posenet_output
    x = f.posenet_input()
    r, p = f.root_rotation, f.root_position
    # a point of frame s (root s) into root t: R_t^T (R_s q + p_s - p_t)
    to_t = np.einsum("tji,tjk->tik", r[:-1], r[1:])  # R_t^T R_s
    shift = np.einsum("tji,tj->ti", r[:-1], p[1:] - p[:-1])

    def points(q):
        return np.einsum("tij,tkj->tki", to_t, q) + shift[:, None]

    def directions(d):
        return np.einsum("tij,tkj->tki", to_t, d)

    for part, move in (("position", points), ("forward", directions), ("up", directions), ("velocity", directions)):
        np.testing.assert_allclose(out.view(tg.posenet_output, f"posture.{part}"),
                                   move(inp.view(x, f"J.{part}")[1:]), atol=ATOL, err_msg=part)
    traj = inp.view(x, "T.position")[1:, FUTURE]
    moved_traj = points(np.concatenate([traj, np.zeros(traj.shape[:2] + (1,))], axis=-1))[..., :2]
    np.testing.assert_allclose(out.view(tg.posenet_output, "future_trajectory.position"), moved_traj, atol=ATOL)
    np.testing.assert_array_equal(out.view(tg.posenet_output, "future_trajectory.styles"),
                                  inp.view(x, "T.styles")[1:, FUTURE])
    np.testing.assert_allclose(out.view(tg.posenet_output, "goals.position"), points(inp.view(x, "G.position")[1:]),
                               atol=ATOL)
    np.testing.assert_allclose(out.view(tg.posenet_output, "goals.direction"),
                               directions(inp.view(x, "G.direction")[1:]), atol=ATOL)


def test_the_controlnet_output_of_t_is_the_control_part_of_the_controlnet_input_of_t_plus_1():
    seq = _sequence("x", 1)  # a sitting take with a right-hand contact run and its target
    chair = ChairMesh(seq.chair_vertices, seq.chair_triangles)
    f, tg = motion_targets(seq.motion, chair, hand_contacts=seq.hand_contacts, hand_targets=seq.hand_targets)
    cin, cout = f.layouts.controlnet_input, f.layouts.controlnet_output
    scale = np.asarray(CONTROL_TRAJECTORY_SCALE)[None, :, None]
    for hand in ("right", "left"):
        predicted = cout.view(tg.controlnet_output, f"hand_trajectories.{hand}")
        np.testing.assert_allclose(predicted * scale, cin.view(f.controlnet, f"hand_trajectories.{hand}")[1:],
                                   atol=ATOL, err_msg=hand)
        np.testing.assert_array_equal(cout.view(tg.controlnet_output, f"phase_updates.{hand}"),
                                      cin.view(f.controlnet, f"local_phases.{hand}")[1:])
    right = cout.view(tg.controlnet_output, "hand_trajectories.right")
    assert np.abs(right[60, -1]).max() > 0  # key 12 carries the hand, where the input's scale zeroes it
    assert np.all(right[:38] == 0)  # no target before frame 40
    # ContactNet: the right hand's contact point, in the chair frame, for the seated segment
    assert tg.contactnet_mask.shape[1] == 2 and tg.contactnet_mask[:, 1].sum() == 0
    with_right = tg.contactnet_mask[:, 0]
    np.testing.assert_allclose(tg.contactnet_output[with_right, :3],
                               np.broadcast_to(seq.hand_targets[60, 0], (with_right.sum(), 3)), atol=1e-6)
    assert np.all(tg.contactnet_output[:, 3:] == 0)
    centres = tg.contactnet_input.reshape(len(with_right), 512, 4)[..., :3]
    np.testing.assert_allclose(centres, FeatureExtractor(chair).interaction.centres[None].repeat(len(with_right), 0),
                               atol=1e-6)  # relative to the chair, not to the root


def test_the_controlnet_hand_trajectories_follow_the_next_root_while_the_body_turns(sitting):
    motion, chair, extractor, _, _ = sitting
    t = motion.frame_count
    point = np.array([0.1, 0.25, 0.5])  # a right-hand target for the whole take, in the chair frame
    targets = np.full((t, 2, 3), np.nan)
    targets[:, 0] = point
    f = extractor.features(motion, hand_contacts=np.zeros((t, 2), bool), hand_targets=targets)
    tg = couch_targets(extractor, motion, f)
    yaw = np.unwrap(np.arctan2(f.root_rotation[:, 1, 0], f.root_rotation[:, 0, 0]))
    assert np.abs(np.diff(yaw)).max() > np.radians(2)  # the body turns by degrees from frame to frame
    right = f.layouts.controlnet_output.view(tg.controlnet_output, "hand_trajectories.right")  # (T - 1, 7, 3)
    hand = motion.joints[1:, JOINT_INDEX["right_hand"]]
    r = f.root_rotation[1:]
    expected = np.einsum("tji,tj->ti", r, hand - chair.to_scene(point))  # key 6 of frame s, in root s
    np.testing.assert_allclose(right[:, 0], expected, atol=ATOL)
    scale = np.asarray(CONTROL_TRAJECTORY_SCALE)[None, :, None]
    np.testing.assert_allclose(right * scale, f.layouts.controlnet_input.view(f.controlnet,
                                                                              "hand_trajectories.right")[1:], atol=ATOL)


def test_moving_the_whole_scene_changes_no_target(sitting):
    motion, chair, _, _, tg = sitting
    yaw, shift = 70.0, (3.0, -2.0)
    placement = RigidTransform(yaw_matrix(np.radians(yaw)), np.array([shift[0], shift[1], 0.0])).compose(
        chair.placement)
    chair2 = ChairMesh(chair.vertices, chair.triangles, placement)
    _, tg2 = motion_targets(moved(motion, yaw, shift), chair2)
    for name, a in tg.arrays().items():
        np.testing.assert_allclose(getattr(tg2, name), a, atol=2e-4, err_msg=name)


# ---- the dataset build ------------------------------------------------------------------------------------
def test_the_dataset_build_writes_the_targets_and_their_train_statistics(tmp_path):
    from ingest.dataset_files import write_sequence, write_split
    from jobs.dataset import STD_FLOOR

    root = tmp_path / "layout"
    for s in (_sequence("sit_a", 1), _sequence("sit_c", 3, "no_contact")):
        write_sequence(root, s)
    write_split(root, ["sit_a"], ["sit_c"])
    out = tmp_path / "built"
    assert cli.main(["dataset", "build", "--from", f"motions:{root}", "--out", str(out)]) == 0
    layouts = couch_layouts()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["sizes"]["posenet_output"] == 536
    assert manifest["sizes"]["gating_input"] == layouts.gating_input.total
    assert manifest["sizes"]["controlnet_output"] == layouts.controlnet_output.total
    assert manifest["sizes"]["contactnet_input"] == 2048 and manifest["sizes"]["contactnet_output"] == 6
    a = np.load(out / "sit_a.npz")
    frames = len(a["time"])
    assert a["posenet_output"].shape == (frames - 1, 536) and a["pair_valid"].shape == (frames - 1,)
    assert a["gating_input"].shape == (frames - 1, layouts.gating_input.total)
    assert a["controlnet_output"].shape == (frames - 1, layouts.controlnet_output.total)
    assert a["contactnet_input"].shape[1:] == (2048,) and a["contactnet_mask"].shape[1:] == (2,)
    assert manifest["sequences"][0]["pairs"] == frames - 1
    stats = np.load(out / "stats.npz")
    for key in ("posenet_output", "gating_input", "controlnet_output"):
        x = a[key][a["pair_valid"]].astype(np.float64)
        std = x.std(axis=0)
        np.testing.assert_allclose(stats[f"{key}_mean"], x.mean(axis=0), rtol=1e-5, atol=1e-6, err_msg=key)
        np.testing.assert_allclose(stats[f"{key}_std"], np.where(std < STD_FLOOR, 1.0, std), rtol=1e-4, atol=1e-6)
    assert int(stats["train_pairs"]) == int(a["pair_valid"].sum())
    assert int(stats["contactnet_train_pairs"]) == len(a["contactnet_mask"])
    assert len(a["contactnet_mask"]) == 1  # the take touches the chair without a seated frame: one pair
    np.testing.assert_allclose(stats["contactnet_output_mean"], a["contactnet_output"].mean(axis=0), atol=1e-6)
    test = np.load(out / "sit_c.npz")
    both = np.concatenate([a["posenet_output"], test["posenet_output"]]).astype(np.float64).mean(axis=0)
    assert not np.allclose(stats["posenet_output_mean"], both, atol=1e-6)  # the test split left out

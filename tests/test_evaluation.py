"""The COUCH evaluation (synth/evaluation.py, jobs/eval.py) and the baselines' control modes
(synth.synthesis, control="none" | "straight").

The metrics are checked on hand-built arrays whose answer is known by construction; the control
modes with tiny "hold" networks (tests/test_synthesis.py) whose PoseNet input is captured, so that
what each mode writes into the C block is seen as PoseNet sees it; the job end to end on a tiny
procedural dataset (`dataset make`) with a hold checkpoint.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import cli
from body.skeleton import JOINT_INDEX, skeleton_from_height
from core.errors import UsageError
from fusion.align import yaw_matrix
from ingest.dataset_files import read_sequence, write_split
from synth.chair import ChairMesh, box_mesh
from synth.checkpoint import save_checkpoint
from synth.evaluation import (
    Measure,
    approach_frames,
    body_in_chair,
    contact_frames,
    distance_to_contact_cm,
    feet_on_floor,
    foot_skating_cm,
    hands_reached,
    penetration_percent,
    pooled,
)
from synth.features import FeatureExtractor
from synth.labels import LABELS, interaction_labels
from synth.rollout import ControlState
from synth.synthesis import (
    FREE,
    SynthesisRequest,
    baseline_control,
    standing_take,
    straight_hand_trajectories,
    synthesize,
)
from synth.training import small_config
from tests.test_features import SKELETON, box_chair
from tests.test_synthesis import SIT_FRAME, hold_networks, hold_output, still

FEET = [JOINT_INDEX[n] for n in ("left_ankle", "left_foot", "right_ankle", "right_foot")]  # FOOT_CONTACTS order
PLANTED = np.array([0.08, 0.02, 0.08, 0.02])  # heel (ankle joint) and toe (foot joint) heights when standing


def feet_track(frames: int, left_step_m: float, right_step_m: float, right_lift_m: float = 0.0) -> np.ndarray:
    """(frames, 24, 3) joints: the body 1 m up, the feet at their planted heights moving along x by
    the given step per frame, the right foot lifted by ``right_lift_m``."""
    joints = np.zeros((frames, 24, 3))
    joints[..., 2] = 1.0
    i = np.arange(frames)
    for k, joint in enumerate(FEET):
        step, lift = (left_step_m, 0.0) if k < 2 else (right_step_m, right_lift_m)
        joints[:, joint, 0] = step * i
        joints[:, joint, 2] = PLANTED[k] + lift
    return joints


def labels(frames: int, **on) -> np.ndarray:
    """(frames, 5) contact labels, 0 except the named labels, 1 on the given frame ranges."""
    out = np.zeros((frames, len(LABELS)))
    for name, frames_on in on.items():
        out[frames_on, LABELS.index(name)] = 1.0
    return out


# ---- foot skating ----------------------------------------------------------------------------------------------
def test_feet_sliding_2_cm_per_frame_on_the_floor_skate_2_cm():
    joints = feet_track(10, 0.02, 0.02)
    skating = foot_skating_cm(joints, feet_on_floor(joints, PLANTED))
    assert skating.value == pytest.approx(2.0, abs=1e-9) and skating.count == 4 * 9


def test_a_foot_in_the_air_is_not_counted_however_fast_it_moves():
    joints = feet_track(10, 0.02, 0.30, right_lift_m=0.2)
    on = feet_on_floor(joints, PLANTED)
    assert on[:, :2].all() and not on[:, 2:].any()
    skating = foot_skating_cm(joints, on)
    assert skating.value == pytest.approx(2.0, abs=1e-9) and skating.count == 2 * 9


def test_a_foot_is_on_the_floor_below_5_cm_above_its_planted_height_and_a_step_counts_only_on_the_floor_at_both_ends():
    joints = feet_track(3, 0.01, 0.01)
    joints[:, FEET[2:], 2] += np.array([0.04, 0.06, 0.04])[:, None]  # the right foot: 4, 6, 4 cm up
    on = feet_on_floor(joints, PLANTED)
    np.testing.assert_array_equal(on[:, 2], [True, False, True])
    assert foot_skating_cm(joints, on).count == 2 * 2  # the right foot's steps both touch its lifted frame


def test_a_stationary_foot_skates_0_and_no_step_on_the_floor_is_nan():
    still_feet = feet_track(5, 0.0, 0.0)
    assert foot_skating_cm(still_feet, feet_on_floor(still_feet, PLANTED)) == Measure(0.0, 16)
    assert np.isnan(foot_skating_cm(still_feet, np.zeros((5, 4), bool)).value)


def test_the_approach_ends_at_the_first_frame_with_the_pelvis_contact():
    assert approach_frames(labels(12, pelvis=slice(6, None))) == 6
    assert approach_frames(labels(12, right_wrist=slice(2, 5))) == 12  # never seated: all of it


# ---- penetration ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def block():
    """A solid box 60 x 60 x 50 cm standing on the floor at the origin: a chair to sink into."""
    return ChairMesh(*box_mesh([-0.3, -0.3, 0.0], [0.3, 0.3, 0.5]), name="block")


def standing_joints(at_xy) -> np.ndarray:
    """(24, 3) a standing body of 1.75 m with its pelvis above ``at_xy``."""
    body = standing_take(box_chair(), SKELETON).joints[-1]
    return body + np.array([at_xy[0] - body[0, 0], at_xy[1] - body[0, 1], 0.0])


def test_a_body_inside_the_chair_on_3_of_its_4_contact_frames_penetrates_75_percent(block):
    inside, away = standing_joints((0.0, 0.0)), standing_joints((3.0, 0.0))
    joints = np.stack([inside, inside, away, inside, inside, inside])  # the last two frames not in contact
    contact = contact_frames(labels(6, pelvis=slice(0, 2), left_wrist=slice(2, 4)))
    np.testing.assert_array_equal(contact, [True, True, True, True, False, False])
    in_chair = body_in_chair(block, joints)
    np.testing.assert_array_equal(in_chair, [True, True, False, True, True, True])
    assert penetration_percent(in_chair, contact) == Measure(75.0, 4)
    assert np.isnan(penetration_percent(in_chair, np.zeros(6, bool)).value)


def test_a_hand_resting_on_the_chair_is_not_penetration_unless_the_hands_are_counted(block):
    body = standing_joints((3.0, 0.0))
    top = 0.5
    body[JOINT_INDEX["right_wrist"]] = [0.0, 0.0, top + 0.05]  # the forearm (3 cm) clears the top
    body[JOINT_INDEX["right_hand"]] = [0.08, 0.0, top + 0.015]  # the hand joint 1.5 cm above it: capsule 1 cm in
    joints = body[None]
    assert not body_in_chair(block, joints)[0]
    assert body_in_chair(block, joints, hands=True)[0]


# ---- distance to contact ------------------------------------------------------------------------------------------
def test_a_hand_5_cm_from_its_target_when_it_reaches_it_is_5_cm_and_one_that_never_does_is_measured_at_the_end():
    target = np.array([[0.2, -0.25, 0.6], [0.2, 0.25, 0.6]])
    hands = np.zeros((8, 2, 3))
    hands[:, 0] = target[0] + [0.0, 0.0, 0.30]
    hands[3:, 0] = target[0] + [0.03, 0.0, 0.04]  # 5 cm off from frame 3, when its label turns on
    hands[6:, 0] = target[0]  # later on the target: not what is measured
    hands[:, 1] = target[1] + [0.0, 0.12, 0.0]
    hands[-1, 1] = target[1] + [0.0, 0.0, 0.09]  # never reached: measured at the last frame, 9 cm
    active = np.broadcast_to(target, (8, 2, 3))
    reached = hands_reached(labels(8, right_wrist=slice(3, None)), active)
    per_hand, mean = distance_to_contact_cm(hands, target, reached)
    np.testing.assert_allclose(per_hand, [5.0, 9.0], atol=1e-9)
    assert mean == Measure(pytest.approx(7.0), 2)


def test_a_hand_counts_as_reached_only_while_its_target_is_active_and_a_hand_without_one_is_not_measured():
    target = np.array([[0.2, -0.25, 0.6], [np.nan] * 3])
    active = np.full((4, 2, 3), np.nan)
    active[2:, 0] = target[0]
    reached = hands_reached(labels(4, right_wrist=slice(0, None), left_wrist=slice(0, None)), active)
    np.testing.assert_array_equal(reached, [[False, False], [False, False], [True, False], [True, False]])
    hands = np.zeros((4, 2, 3))
    hands[:, 0] = target[0] + [[0.5, 0, 0], [0.4, 0, 0], [0.05, 0, 0], [0.0, 0, 0]]
    per_hand, mean = distance_to_contact_cm(hands, target, reached)
    assert per_hand[0] == pytest.approx(5.0) and np.isnan(per_hand[1]) and mean == Measure(pytest.approx(5.0), 1)


def test_means_pool_what_each_rollout_counted():
    assert pooled([Measure(2.0, 30), Measure(4.0, 10), Measure(float("nan"), 0)]) == Measure(2.5, 40)
    assert np.isnan(pooled([Measure(float("nan"), 0)]).value)


# ---- the control modes ---------------------------------------------------------------------------------------------
def test_the_straight_line_runs_from_the_hand_to_its_target_reached_at_the_last_key_in_the_root_axes():
    hand = np.array([[1.3, 2.0, 0.9], [0.0, 0.0, 1.0]])
    target = np.array([[1.0, 2.0, 0.5], [np.nan] * 3])
    rotation = yaw_matrix(np.radians(90.0))  # the root faces +y: scene +x is the root's -y
    keys = straight_hand_trajectories(hand, target, rotation)
    share = 1.0 - np.arange(7) / 6.0  # keys 6-12 at 0, 5, ..., 30 frames
    np.testing.assert_allclose(keys[0], share[:, None] * [0.0, -0.3, 0.4], atol=1e-12)
    np.testing.assert_array_equal(keys[1], np.zeros((7, 3)))  # no target: no line


def test_the_baselines_control_state_drops_the_local_phases_and_posenet_alone_also_the_targets():
    rng = np.random.default_rng(2)
    control = ControlState(
        hand_points=np.array([[0.5, -0.2, 0.9], [0.5, 0.2, 0.9]]), hand_targets=np.array([[0.2, -0.25, 0.6], [np.nan] * 3]),
        hand_trajectories=np.concatenate([rng.normal(size=(1, 7, 3)), np.zeros((1, 7, 3))]),
        local_phases=rng.normal(size=(7, 2, 2)), past_hand_points=rng.normal(size=(30, 2, 3)),
        past_local_phases=rng.normal(size=(30, 2, 2)))
    rotation = yaw_matrix(np.radians(30.0))
    none = baseline_control(control, rotation, "none")
    assert np.isnan(none.hand_targets).all() and not none.hand_trajectories.any()
    assert not none.local_phases.any() and not none.past_local_phases.any()
    straight = baseline_control(control, rotation, "straight")
    np.testing.assert_array_equal(straight.hand_targets, control.hand_targets)
    np.testing.assert_allclose(straight.hand_trajectories,
                               straight_hand_trajectories(control.hand_points, control.hand_targets, rotation), atol=0)
    assert not straight.local_phases.any() and not straight.past_local_phases.any()
    np.testing.assert_array_equal(straight.past_hand_points, control.past_hand_points)  # C's past keys as recorded
    assert baseline_control(control, rotation, "controlnet") is control


@pytest.fixture(scope="module")
def seated_case():
    """(chair, a still seated start, hold networks of it, the right hand's contact point)."""
    from sim.capture import sitting_motion

    chair = box_chair()
    seated = still(sitting_motion(14.0, fps=30, seed=3), SIT_FRAME)
    nets = hold_networks(hold_output(chair, seated), noise=1e-3)
    point = interaction_labels(seated, chair).hand_points[-1, 0]
    return chair, seated, nets, point


def run_captured(case, control: str):
    """(result, PoseNet inputs (n, in) as PoseNet got them, ControlNet calls) of 0.3 s from the seated
    start toward the right hand's point. The hold networks' input statistics are 0 and 1, so the
    normalised input is the input."""
    chair, seated, nets, point = case
    seen, calls = [], []
    hooks = [nets.posenet.register_forward_pre_hook(lambda m, args: seen.append(args[0][0].numpy().copy())),
             # its head: ControlNet's last layer in the training forward and the run-time step alike
             nets.controlnet.head.register_forward_hook(lambda m, args, out: calls.append(1))]
    try:
        result = synthesize(nets, SynthesisRequest(chair, [(point, FREE)], start=seated, seconds=0.3),
                            control=control)
    finally:
        for h in hooks:
            h.remove()
    return result, np.array(seen), len(calls)


def test_the_posenet_baseline_gets_no_contact_control_and_no_controlnet_runs(seated_case):
    layout = FeatureExtractor(seated_case[0]).layouts.posenet_input
    result, inputs, calls = run_captured(seated_case, "none")
    assert calls == 0 and len(inputs) == 9
    np.testing.assert_array_equal(inputs[:, layout.slice("C")], 0.0)
    # the targets are still active and tracked for the metrics, only PoseNet is not told
    assert np.isfinite(result.hand_targets[:, 0]).all() and result.report.goals[0].active_frame == 0


def test_posenet_plus_gets_the_straight_line_to_the_contact_and_no_local_phases(seated_case):
    layout = FeatureExtractor(seated_case[0]).layouts.posenet_input
    result, inputs, calls = run_captured(seated_case, "straight")
    assert calls == 0
    right = layout.view(inputs, "C.hand_points.right")[:, 6:]  # (n, 7, 3) keys 6-12
    share = (1.0 - np.arange(7) / 6.0)[None, :, None]
    np.testing.assert_allclose(right, right[:, :1] * share, atol=1e-6)
    # key 6 is where the hand is: frame f - 1's hand joint relative to its target (the input of f)
    gap = result.motion.joints[:-1, JOINT_INDEX["right_hand"]] - result.hand_targets[:-1, 0]
    np.testing.assert_allclose(np.linalg.norm(right[1:, 0], axis=1), np.linalg.norm(gap, axis=1), atol=1e-5)
    assert np.linalg.norm(gap, axis=1).min() > 1e-3  # a line there is to see
    np.testing.assert_array_equal(layout.view(inputs, "C.hand_points.left"), 0.0)  # no target, no line
    np.testing.assert_array_equal(layout.take(inputs, "C.local_phases"), 0.0)


def test_couch_runs_controlnet_every_frame_and_its_control_reaches_posenet(seated_case):
    layout = FeatureExtractor(seated_case[0]).layouts.posenet_input
    _, inputs, calls = run_captured(seated_case, "controlnet")
    assert calls == len(inputs) == 9
    assert np.abs(layout.view(inputs, "C.hand_points.right")).max() > 1e-3


def test_an_unknown_control_mode_is_refused(seated_case):
    chair, seated, nets, point = seated_case
    with pytest.raises(UsageError) as error:
        synthesize(nets, SynthesisRequest(chair, [(point, FREE)], start=seated, seconds=0.1), control="posenet+")
    assert "control" in str(error.value) and "straight" in str(error.value)


# ---- the job -------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """(a 6-sequence procedural dataset whose test split is a sequence with a hand contact and the
    locomotion one, a hold checkpoint)."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("eval")
    data = root / "data"
    assert cli.main(["dataset", "make", "--out", str(data), "--sequences", "6", "--seed", "3"]) == 0
    names = sorted(p.name for p in data.iterdir() if p.is_dir())
    kinds = {n: read_sequence(data, n).interaction for n in names}
    touch = next(n for n in names if kinds[n] in ("right_hand", "left_hand", "both_hands"))
    walk = next(n for n in names if kinds[n] == "locomotion")
    write_split(data, [n for n in names if n not in (touch, walk)], [touch, walk])
    chair = box_chair()
    nets = hold_networks(hold_output(chair, standing_take(chair, skeleton_from_height(1.75))), noise=1e-4)
    ckpt = save_checkpoint(root / "hold.safetensors", nets, config=small_config("starke"))
    return data, ckpt, touch, walk


def test_eval_writes_table_3_as_json_with_the_three_methods_and_a_png(dataset, tmp_path, capsys):
    data, ckpt, touch, walk = dataset
    out = tmp_path / "results" / "table3.json"
    code = cli.main(["eval", "--data", str(data), "--ckpt", str(ckpt), "--out", str(out), "--seconds", "0.5"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    results = json.loads(out.read_text())
    assert set(results["summary"]) == {"PoseNet", "PoseNet+", "COUCH", "Recorded"}
    for method in ("PoseNet", "PoseNet+", "COUCH"):
        summary = results["summary"][method]
        assert {"foot_skating_cm", "penetration_percent", "distance_to_contact_cm"} <= set(summary)
        assert summary["sequences"] == 1 and summary["hands"] >= 1
        assert summary["distance_to_contact_cm"] > 0 and summary["paper"]["distance_to_contact_cm"] > 0
    assert results["evaluated"] == [touch] and [s["sequence"] for s in results["skipped"]] == [walk]
    assert len(results["scores"]) == 4 and results["seconds"] == 0.5
    # the recording itself puts its hands 1.5 cm above the chair (sim.interactions' clearance) at its contacts
    assert results["summary"]["Recorded"]["distance_to_contact_cm"] == pytest.approx(1.5, abs=0.1)
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| Distance to contact (cm) ↓ |" in captured.out and "(paper 4.73)" in captured.out


def test_eval_of_a_folder_without_a_test_split_exits_2(dataset, tmp_path, capsys):
    _, ckpt, _, _ = dataset
    empty = tmp_path / "empty"
    empty.mkdir()
    argv = ["eval", "--ckpt", str(ckpt), "--out", str(tmp_path / "r.json")]
    assert cli.main([*argv, "--data", str(empty)]) == 2
    assert "split.json" in capsys.readouterr().err
    (empty / "split.json").write_text(json.dumps({"train": [], "test": []}))
    assert cli.main([*argv, "--data", str(empty)]) == 2
    assert "test split is empty" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


def test_eval_of_a_built_features_folder_names_the_folder_it_was_built_from(tmp_path, capsys):
    built = tmp_path / "features"
    built.mkdir()
    (built / "manifest.json").write_text(json.dumps({"source": "motions /data/layout"}))
    assert cli.main(["eval", "--data", str(built), "--out", str(tmp_path / "r.json")]) == 2
    assert "built from motions /data/layout" in capsys.readouterr().err


def test_eval_without_a_checkpoint_or_a_shipped_model_asks_for_ckpt(dataset, tmp_path, capsys, monkeypatch):
    import jobs.model

    data, _, _, _ = dataset
    monkeypatch.setattr(jobs.model, "SHIPPED_MODEL", tmp_path / "absent.safetensors")
    assert cli.main(["eval", "--data", str(data), "--out", str(tmp_path / "r.json")]) == 2
    assert "--ckpt" in capsys.readouterr().err


# ---- chairs without a recording (eval --chairs) ------------------------------------------------------------------
def test_the_seat_goal_puts_a_hand_on_the_seat_top_to_either_side_of_its_centre():
    from core.errors import InputError
    from sim.capture import Chair
    from synth.evaluation import SEAT_CONTACT_SIDE_M, seat_goal

    chair = box_chair()
    in_frame = ChairMesh(chair.vertices, chair.triangles, name="box chair")  # its own chair frame
    goal = seat_goal(in_frame)
    right, left = np.array(goal.right), np.array(goal.left)
    top = Chair().seat_height_m
    assert right[2] == pytest.approx(top, abs=1e-3) and left[2] == pytest.approx(top, abs=1e-3)
    assert right[1] == pytest.approx(-SEAT_CONTACT_SIDE_M, abs=1e-3) and left[1] == pytest.approx(SEAT_CONTACT_SIDE_M, abs=1e-3)
    assert abs(right[0]) < 1e-3 and abs(left[0]) < 1e-3
    # a mesh whose seat is not over its frame's origin has no seat for the hands there
    aside = ChairMesh(chair.vertices + [3.0, 0.0, 0.0], chair.triangles, name="moved chair")
    with pytest.raises(InputError, match="nothing lies under"):
        seat_goal(aside)


def test_eval_on_chair_meshes_scores_each_method_from_a_standing_start_without_a_recorded_row(dataset, tmp_path, capsys):
    from ingest.chairs import save_chair_triangles

    _, ckpt, _, _ = dataset
    chair = box_chair()
    paths = []
    for name, shift in (("box", 0.0), ("wide", 0.5)):
        path = tmp_path / f"{name}.ply"
        save_chair_triangles(chair.vertices * [1.0, 1.0 + shift, 1.0], chair.triangles, path)
        paths.append(str(path))
    out = tmp_path / "chairs.json"
    code = cli.main(["eval", "--chairs", *paths, "--chair-frame", "mesh", "--ckpt", str(ckpt), "--out", str(out),
                     "--seconds", "0.5"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    results = json.loads(out.read_text())
    assert set(results["summary"]) == {"PoseNet", "PoseNet+", "COUCH"}  # no recording, no reference row
    assert results["evaluated"] == ["box", "wide"] and results["data"] == paths
    assert len(results["scores"]) == 6 and all(s["distance_to_contact_cm"] > 0 for s in results["scores"])
    assert "Table 3 on 2 chairs" in captured.out and out.with_suffix(".png").is_file()
    # --data and --chairs are one choice: argparse says so and exits 2
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["eval", "--chairs", paths[0], "--data", str(tmp_path), "--out", str(out)])
    assert exit_info.value.code == 2

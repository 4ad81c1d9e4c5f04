"""`cli.py fill` (jobs/fill.py): a gap of a recording bridged by synthesis, with tiny "hold" networks
(tests/test_synthesis.py: a PoseNet that predicts the pose staying put) and a drifting variant of
them (a constant forward velocity added to every prediction), on recordings built by forward
kinematics (tests/test_features.py: a person standing upright, turned and shifted at will).

What is known without a trained model: the hold networks stand still, so what the fill must do to
arrive (the rollout's miss at the frame after) is the recording's own change across the gap, and
the drifting ones miss it by their drift; the correction's weight w(u) = 6u^5 - 15u^4 + 10u^3 says
where every frame between must be.
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

import cli
from body.motion import Motion, load_motion, save_motion, smpl_to_smplh
from body.skeleton import JOINT_INDEX, forward_kinematics
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_angle_between, quat_from_axis_angle
from ingest.chairs import save_chair_triangles
from jobs.fill import (
    MAX_GAP_S,
    Gap,
    arrival_weight,
    correct_arrival,
    fill_motion,
    gap_between,
    gap_context,
    invalid_gaps,
    rollout_scene,
)
from sim.capture import sitting_motion
from synth.chair import ChairMesh
from synth.checkpoint import save_checkpoint
from synth.features import FeatureExtractor, character_roots
from synth.sensors import EnvironmentSensor
from synth.synthesis import RuntimeGoal, SynthesisRequest, sitting_goal, start_rollout, synthesize
from synth.training import small_config
from tests.test_features import SKELETON, box_chair, moved, upright
from tests.test_synthesis import SIT_FRAME, hold_networks, hold_output, still

CM = 0.01
HEADING, PLACE = -150.0, (3.0, 2.0)  # the recordings' person, 3.6 m from the box chair at the origin
CLOCK = 3.0  # the recordings' own clock starts here, not at 0


def recording(seconds: float = 3.0, fps: float = 60.0, *, yaw_rate_deg: float = 0.0) -> Motion:
    """A person standing at PLACE facing HEADING (turning at ``yaw_rate_deg`` per second about the
    vertical through the root's translation when asked), at ``fps``, with the recording's own clock,
    betas, source and a provenance of two kinds, so that every array has something to keep."""
    frames = round(seconds * fps)
    take = upright(frames, heading_deg=HEADING, start=PLACE, fps=fps)
    if yaw_rate_deg:
        turns = [moved(upright(1, heading_deg=HEADING, start=(0.0, 0.0)), yaw_rate_deg * k / fps, PLACE)
                 for k in range(frames)]
        take = replace(take, poses=np.concatenate([m.poses for m in turns]),
                       trans=np.concatenate([m.trans for m in turns]), joints=np.concatenate([m.joints for m in turns]))
    provenance = (np.arange(frames) % 7 == 0).astype(np.int8)
    feet = np.ones((frames, 4), bool)
    feet[::5, 1] = False
    return replace(take, time=take.time + CLOCK, betas=np.linspace(-0.5, 0.5, 16), source="a test take",
                   provenance=provenance, provenance_names=("measured", "repaired"), foot_contacts=feet)


def spliced(first: Motion, second: Motion, frame: int) -> Motion:
    """``first``'s frames before ``frame``, ``second``'s from it on (same clock)."""
    return replace(first, poses=np.concatenate([first.poses[:frame], second.poses[frame:]]),
                   trans=np.concatenate([first.trans[:frame], second.trans[frame:]]),
                   joints=np.concatenate([first.joints[:frame], second.joints[frame:]]))


def rotations(motion: Motion, frames) -> np.ndarray:
    """(n, 24, 4) the global joint rotations of ``frames`` as quaternions."""
    return matrix_to_quat(forward_kinematics(SKELETON, motion.smpl_poses[frames]).rotations)


def seam_offsets(motion: Motion, a: int, b: int) -> tuple[float, float]:
    """(largest joint distance m, largest global rotation angle deg) between frames a and b."""
    position = np.linalg.norm(motion.joints[a] - motion.joints[b], axis=-1).max()
    angle = quat_angle_between(rotations(motion, [a])[0], rotations(motion, [b])[0]).max()
    return float(position), float(np.degrees(angle))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def chair():
    return box_chair()


@pytest.fixture(scope="module")
def hold(chair):
    """The hold networks' PoseNet output for the recordings' standing pose."""
    return hold_output(chair, upright(40, heading_deg=HEADING, start=PLACE))


@pytest.fixture(scope="module")
def hold_nets(hold):
    return hold_networks(hold, noise=1e-6)


@pytest.fixture(scope="module")
def drift_nets(chair, hold):
    """Hold networks whose every prediction moves the body DRIFT_M forward per frame (0.3 m/s): the
    joints, their velocity and the next root, in the root frame."""
    layout = FeatureExtractor(chair).layouts.posenet_output
    drift = hold.copy()
    step = 0.01
    drift[layout.indices("posture.position").reshape(-1, 3)[:, 0]] += step
    drift[layout.indices("posture.velocity").reshape(-1, 3)[:, 0]] += step * 30
    drift[layout.indices("future_trajectory.position").reshape(-1, 2)[:, 0]] += step * (1 + 5 * np.arange(7))
    return hold_networks(drift, noise=1e-6)


@pytest.fixture(scope="module")
def files(tmp_path_factory, hold_nets):
    """(the hold checkpoint, the box chair's mesh file in its own frame: the chair at the origin)."""
    root = tmp_path_factory.mktemp("fill")
    ckpt = save_checkpoint(root / "hold.safetensors", hold_nets, config=small_config("starke"))
    placed = box_chair()
    mesh = root / "chair.ply"
    save_chair_triangles(ChairMesh(placed.vertices, placed.triangles).vertices, placed.triangles, mesh)
    return ckpt, mesh


def fill_cli(capsys, take: Motion, tmp_path, ckpt, *options):
    source, out = tmp_path / "take.npz", tmp_path / "filled.npz"
    save_motion(take, source)
    code = cli.main(["fill", str(source), "--ckpt", str(ckpt), "--out", str(out), *options])
    captured = capsys.readouterr()
    return code, captured.out, captured.err, out


def one_sentence(text: str) -> str:
    line = text.strip()
    assert line.startswith("error: ") and "\n" not in line and line.count(". ") == 0, line
    return line


# ---- the job ---------------------------------------------------------------------------------------------
def test_fill_writes_every_frame_outside_the_gap_back_bit_for_bit_and_the_filled_ones_synthesized_at_its_rate(
        capsys, tmp_path, files):
    ckpt, _ = files
    take = recording(fps=60.0)
    code, stdout, _, out = fill_cli(capsys, take, tmp_path, ckpt, "--from", str(CLOCK + 1.0), "--to", str(CLOCK + 2.0))
    assert code == 0
    report = json.loads(stdout)
    filled = load_motion(out)
    inside = (take.time >= CLOCK + 1.0) & (take.time <= CLOCK + 2.0)
    assert inside.sum() == 61 == report["filled_frames"]
    for name, value in take.to_arrays().items():
        if name in ("provenance_names", "motion_format"):
            continue
        got = np.asarray(filled.to_arrays()[name])
        if np.ndim(value) and len(value) == take.frame_count and name != "betas":
            assert np.array_equal(got[~inside], value[~inside]), name
        else:
            assert np.array_equal(got, value), name
    assert np.array_equal(filled.time, take.time) and filled.mocap_framerate == 60.0  # the recording's clock
    assert filled.provenance_names[:2] == take.provenance_names
    assert {filled.provenance_names[c] for c in filled.provenance[inside]} == {"synthesized"}
    assert filled.valid.all()
    with np.load(out) as npz:
        assert np.array_equal(npz["filled_frames"], np.flatnonzero(inside))
    gap, = report["gaps"]
    assert gap["method"] == "synthesized" and gap["goal"]["action"] == "idle" and gap["hand_contacts"] == []
    assert gap["chair"].startswith("no chair") and report["chair"] is None
    # the hold networks stand still: the filled frames are the recorded pose, but for the IK's 7 cm ankle
    # clearance (these ankles stand at 6.8 cm: lifted 1.6 mm, which bends the straight knees 2.7 cm)
    knees = [JOINT_INDEX["left_knee"], JOINT_INDEX["right_knee"]]
    others = np.setdiff1d(np.arange(24), knees)
    offset = np.linalg.norm(filled.joints[inside] - take.joints[inside], axis=-1)
    assert offset[:, others].max() < 2e-3 and offset[:, knees].max() < 3 * CM


def test_with_a_chair_the_fill_runs_in_the_chairs_scene(capsys, tmp_path, files):
    ckpt, mesh = files
    take = recording(fps=30.0)
    code, stdout, _, out = fill_cli(capsys, take, tmp_path, ckpt, "--from", str(CLOCK + 1.0), "--to", str(CLOCK + 1.5),
                                    "--chair", str(mesh), "--chair-frame", "mesh", "--no-ik")
    assert code == 0
    report = json.loads(stdout)
    assert report["chair"]["mesh"] == str(mesh) and report["gaps"][0]["chair"] == mesh.name
    filled = load_motion(out)
    frames = np.flatnonzero((take.time >= CLOCK + 1.0) & (take.time <= CLOCK + 1.5))
    assert np.abs(filled.joints[frames] - take.joints[frames]).max() < 1e-3


def test_invalid_fills_two_separate_invalid_runs_and_keeps_the_valid_frames_between_them(capsys, tmp_path, files):
    ckpt, _ = files
    take = recording(fps=30.0, seconds=4.0)
    runs = [(20, 35), (60, 70)]
    valid, joints, trans = take.valid.copy(), take.joints.copy(), take.trans.copy()
    for a, b in runs:
        valid[a:b] = False
        joints[a:b] += 5.0  # what a dropped suit leaves: garbage
        trans[a:b] += 5.0
    broken = replace(take, valid=valid, joints=joints, trans=trans)
    code, stdout, _, out = fill_cli(capsys, broken, tmp_path, ckpt, "--invalid", "--no-ik")
    assert code == 0
    report = json.loads(stdout)
    assert [(g["first_frame"], g["last_frame"]) for g in report["gaps"]] == [(20, 34), (60, 69)]
    filled = load_motion(out)
    assert filled.valid.all()
    kept = valid
    assert np.array_equal(filled.joints[kept], broken.joints[kept])
    assert np.array_equal(filled.poses[kept], broken.poses[kept])
    for a, b in runs:
        assert {filled.provenance_names[c] for c in filled.provenance[a:b]} == {"synthesized"}
        # the garbage is gone: every filled frame is the standing person again, within a few mm
        assert np.abs(filled.joints[a:b] - take.joints[a:b]).max() < 1e-3


@pytest.mark.parametrize("options, words", [
    (("--from", str(CLOCK + 0.5), "--to", str(CLOCK + 11.5)), [f"{MAX_GAP_S:g} s the model can bridge", "11.0"]),
    (("--from", str(CLOCK + 2.0), "--to", str(CLOCK + 1.0)), ["--from", "before --to"]),
    (("--from", str(CLOCK + 1.0), "--to", str(CLOCK + 1.0)), ["--from", "before --to"]),
    (("--from", str(CLOCK + 20.0), "--to", str(CLOCK + 21.0)), ["outside the take"]),
    (("--from", str(CLOCK - 1.0), "--to", str(CLOCK + 1.0)), ["first frame", "before"]),
    (("--invalid",), ["first frame", "no recorded frame before"]),
    ((), ["--from", "--invalid"]),
])
def test_bad_gaps_exit_2_with_one_sentence_and_write_nothing(capsys, tmp_path, files, options, words):
    ckpt, _ = files
    take = recording(seconds=13.0, fps=30.0)
    valid = take.valid.copy()
    valid[:5] = False  # an invalid run at the take's start
    code, _, stderr, out = fill_cli(capsys, replace(take, valid=valid), tmp_path, ckpt, *options)
    assert code == 2 and not out.exists()
    message = one_sentence(stderr)
    for word in words:
        assert word in message, message


def test_an_invalid_run_at_the_takes_end_is_refused_before_anything_is_filled():
    take = recording(fps=30.0)
    valid = take.valid.copy()
    valid[10:20] = False
    valid[-3:] = False
    with pytest.raises(InputError) as error:
        invalid_gaps(replace(take, valid=valid))
    assert "last frame" in str(error.value) and "extend" in str(error.value)


# ---- the arrival -----------------------------------------------------------------------------------------
def test_the_fill_arrives_within_2_cm_and_5_deg_of_the_frame_after_even_when_the_networks_drift(drift_nets):
    take = recording(fps=60.0)
    gap = gap_between(take, CLOCK + 1.0, CLOCK + 2.0)
    # the drift is real: rolled out alone over the gap, the body ends 30 cm off the frame after
    start = replace(take, **{k: getattr(take, k)[:gap.first] for k in ("poses", "trans", "joints", "time",
                                                                       "foot_contacts", "valid", "provenance")})
    alone = synthesize(drift_nets, SynthesisRequest(box_chair(), (), start=start, seconds=gap.span_s(take),
                                                    skeleton=SKELETON)).motion
    assert np.linalg.norm(alone.joints[-1] - take.joints[gap.after], axis=-1).min() > 25 * CM
    filled, (report,) = fill_motion(drift_nets, take, [gap], None)
    assert report["rollout_miss"]["position_cm"] > 25
    position, angle = seam_offsets(filled, gap.stop - 1, gap.after)
    assert position < 2 * CM and angle < 5.0
    position, angle = seam_offsets(filled, gap.first, gap.before)
    assert position < 2 * CM and angle < 5.0
    # spread over the gap, not put in one frame: no frame moves more than 1.2 cm (0.72 m/s at 60 fps)
    steps = np.linalg.norm(np.diff(filled.joints[gap.before:gap.after + 1], axis=0), axis=-1).max()
    assert steps < 1.2 * CM


def test_a_person_who_moved_and_turned_during_the_gap_is_carried_there_by_the_weight_of_the_correction(hold_nets):
    take = recording(fps=60.0)
    # from frame 90 on the same person stands 50 cm away, turned 20 deg
    turned = upright(take.frame_count, heading_deg=HEADING + 20.0, start=(PLACE[0] + 0.4, PLACE[1] - 0.3), fps=60.0)
    there = replace(take, poses=turned.poses, trans=turned.trans, joints=turned.joints)
    take2 = spliced(take, there, 90)
    gap = gap_between(take2, CLOCK + 1.0, CLOCK + 2.0)
    filled, (report,) = fill_motion(hold_nets, take2, [gap], None, post_process=None)
    assert report["rollout_miss"]["position_cm"] > 40 and report["rollout_miss"]["rotation_deg"] > 19
    for a, b in ((gap.first, gap.before), (gap.stop - 1, gap.after)):
        position, angle = seam_offsets(filled, a, b)
        assert position < 2 * CM and angle < 5.0
    # away from the seams' blends, frame k is the frame before moved by w(u_k) of the way (the pelvis
    # on a straight line, the heading turned by w 20 deg)
    pelvis_a, pelvis_b = take2.joints[gap.before, 0], take2.joints[gap.after, 0]
    u = (take2.time - take2.time[gap.before]) / gap.span_s(take2)
    middle = np.flatnonzero((u > 0.25) & (u < 0.75))
    expected = pelvis_a + arrival_weight(u[middle])[:, None] * (pelvis_b - pelvis_a)
    np.testing.assert_allclose(filled.joints[middle, 0], expected, atol=2e-3)
    _, facing = character_roots(filled.joints[middle])
    turn = np.degrees(np.arctan2(facing[:, 1], facing[:, 0])) - HEADING
    np.testing.assert_allclose(turn, 20.0 * arrival_weight(u[middle]), atol=0.2)


def test_a_gap_before_a_seated_frame_heads_for_the_chairs_sitting_goal_with_the_hands_on_their_contacts(chair):
    seated = still(sitting_motion(14.0, fps=30, seed=3), SIT_FRAME, frames=90)
    nets = hold_networks(hold_output(chair, still(sitting_motion(14.0, fps=30, seed=3), SIT_FRAME)), noise=1e-6)
    gap = gap_between(seated, 1.0, 2.0)
    filled, (report,) = fill_motion(nets, seated, [gap], chair)
    goal = report["goal"]
    position, direction, _ = (a[0] for a in sitting_goal(chair))
    assert goal["action"] == "sit" and goal["actions"] == [0.0, 0.0, 1.0]
    np.testing.assert_allclose(goal["position"], position, atol=1e-9)
    np.testing.assert_allclose(goal["direction"], direction, atol=1e-9)
    (right, left), = report["hand_contacts"]  # both hands rest on the chair in that frame
    assert chair.distance(np.array([right, left])).max() < 1e-3
    for a, b in ((gap.first, gap.before), (gap.stop - 1, gap.after)):
        position, angle = seam_offsets(filled, a, b)
        assert position < 2 * CM and angle < 5.0


def test_without_a_chair_the_stand_in_is_out_of_the_sensors_reach_and_the_fill_keeps_a_walkers_speed_at_the_seams(
        hold_nets):
    # a walk at 1 m/s along +x that turns the corner at 2 s (x = 2 m) and goes on along +y
    along_x = upright(120, heading_deg=0.0, start=(0.0, 0.0), velocity=(1.0, 0.0), fps=30.0)
    along_y = upright(120, heading_deg=90.0, start=(2.0, -2.0), velocity=(0.0, 1.0), fps=30.0)
    take = spliced(along_x, along_y, 60)
    gap = gap_between(take, 1.5, 2.5)
    scene = rollout_scene(take, gap_context(take, gap), None)
    roots, facing = character_roots(take.joints)
    yaw = np.arctan2(facing[:, 1], facing[:, 0])
    assert not EnvironmentSensor(scene).sense(roots, root_yaw=yaw).any()  # nothing around the person
    distance = np.linalg.norm(roots[:, :2] - scene.placement.translation[:2], axis=1)
    assert distance[gap.frames].max() < 8.0  # not 100 m off: as far as a training take's chair
    filled, (report,) = fill_motion(hold_nets, take, [gap], None)
    assert report["hand_contacts"] == [] and report["goal"]["action"] == "walk"
    # the hold networks stand still, yet the fill leaves and arrives at the walker's speed (the seams'
    # blends): the pelvis steps 1 m/s / 30 fps = 3.3 cm across either seam, as the recording does
    for a, b in ((gap.before, gap.first), (gap.stop - 1, gap.after)):
        assert np.linalg.norm(filled.joints[b, 0] - filled.joints[a, 0]) == pytest.approx(1.0 / 30.0, abs=0.3 * CM)


def test_a_gap_no_longer_than_one_30_fps_frame_is_interpolated_by_slerp_without_the_networks():
    take = recording(fps=120.0, yaw_rate_deg=90.0)  # turning about the pelvis at 90 deg/s
    gap = gap_between(take, take.time[50], take.time[52])  # 3 frames: neighbours 1/30 s apart
    filled, (report,) = fill_motion(None, take, [gap], None)
    assert report["method"] == "interpolated"
    assert {filled.provenance_names[c] for c in filled.provenance[50:53]} == {"interpolated"}
    # slerp between the neighbours of a steady turn is the turn itself
    angle = quat_angle_between(rotations(filled, range(50, 53)), rotations(take, range(50, 53)))
    assert np.degrees(angle).max() < 1e-6


def test_an_smplh_recording_keeps_its_layout_and_carries_its_fingers_from_the_frame_before_to_the_frame_after(
        hold_nets):
    take = recording(fps=30.0)
    fingers = np.zeros((take.frame_count, 90))
    fingers[:45, 3 * 4] = 0.8  # a finger bent before the gap, straight after it
    smplh = replace(take, poses=smpl_to_smplh(take.poses, fingers))
    gap = gap_between(smplh, CLOCK + 1.0, CLOCK + 2.0)
    filled, _ = fill_motion(hold_nets, smplh, [gap], None)
    assert filled.layout == "smplh"
    finger = filled.poses[:, 66 + 3 * 4]
    u = (filled.time - filled.time[gap.before]) / gap.span_s(filled)
    np.testing.assert_allclose(finger[gap.frames], 0.8 * (1.0 - arrival_weight(u[gap.frames])), atol=1e-6)


# ---- the pieces --------------------------------------------------------------------------------------------
def test_the_arrival_weight_rises_from_0_to_1_with_no_slope_at_either_end():
    u = np.linspace(0.0, 1.0, 1001)
    w = arrival_weight(u)
    assert w[0] == 0.0 and w[-1] == 1.0 and w[500] == pytest.approx(0.5)
    assert np.all(np.diff(w) >= 0)
    slope = np.gradient(w, u)
    assert abs(slope[0]) < 1e-5 and abs(slope[-1]) < 1e-5 and slope[500] == pytest.approx(1.875, rel=1e-4)


def test_the_correction_puts_the_last_frame_on_the_target_and_shares_the_residual_by_the_weight():
    rng = np.random.default_rng(3)
    q = quat_from_axis_angle(np.broadcast_to(rng.normal(size=(1, 24, 3)), (5, 24, 3)))
    trans = np.zeros((5, 3))
    target_q = quat_from_axis_angle(rng.normal(size=(24, 3)))
    u = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    out_q, out_t = correct_arrival(q, trans, u, target_q, np.array([1.0, 2.0, 3.0]))
    # the same rotations up to the quaternions' sign, to rounding (an angle from arccos would floor at 2e-6 deg)
    np.testing.assert_allclose(np.abs(np.sum(out_q[-1] * target_q, axis=-1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(out_q[0] * q[0], axis=-1)), 1.0, atol=1e-12)
    full = quat_angle_between(q[0], target_q)
    np.testing.assert_allclose(quat_angle_between(q[2], out_q[2]), 0.5 * full, atol=1e-9)
    np.testing.assert_allclose(out_t, arrival_weight(u)[:, None] * [1.0, 2.0, 3.0], atol=1e-12)


def test_a_given_goal_replaces_the_sitting_goal_and_an_empty_series_gives_no_hand_a_target(chair, hold_nets,
                                                                                          monkeypatch):
    take = recording(fps=30.0)
    goal = RuntimeGoal([4.0, 1.0, 0.0], [0.0, 2.0, 0.0], [0.0, 1.0, 0.0])
    state, _ = start_rollout(FeatureExtractor(chair), take, np.full((2, 3), np.nan), goal=goal.keys())
    np.testing.assert_array_equal(state.pose.goal_position, np.tile([4.0, 1.0, 0.0], (13, 1)))
    np.testing.assert_array_equal(state.pose.goal_direction, np.tile([0.0, 2.0, 0.0], (13, 1)))
    np.testing.assert_array_equal(state.pose.goal_actions, np.tile([0.0, 1.0, 0.0], (13, 1)))
    seen = []

    def spy(*args, **kwargs):
        seen.append(kwargs["goal"])
        return start_rollout(*args, **kwargs)

    monkeypatch.setattr("synth.synthesis.start_rollout", spy)
    result = synthesize(hold_nets, SynthesisRequest(chair, (), start=take, seconds=0.2, goal=goal))
    assert all(np.array_equal(a, b) for a, b in zip(seen[0], goal.keys()))
    assert np.isnan(result.hand_targets).all() and result.report.goals == () and np.all(result.goal == -1)
    synthesize(hold_nets, SynthesisRequest(chair, (), start=take, seconds=0.1))
    assert all(np.array_equal(a, b) for a, b in zip(seen[1], sitting_goal(chair)))


@pytest.mark.parametrize("direction, actions", [([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]), ([1.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
                                                ([1.0, 0.0, 0.0], [2.0, 0.0, 0.0])])
def test_a_goal_without_a_facing_on_the_ground_or_with_actions_outside_0_1_is_refused(direction, actions):
    with pytest.raises(UsageError) as error:
        RuntimeGoal([0.0, 0.0, 0.0], direction, actions)
    assert "\n" not in str(error.value) and str(error.value).count(". ") == 0


def test_gaps_are_the_frames_between_the_times_given_with_their_recorded_neighbours():
    take = recording(fps=30.0)
    gap = gap_between(take, CLOCK + 1.0, CLOCK + 1.5)
    assert (gap.first, gap.stop, gap.before, gap.after) == (30, 46, 29, 46)
    assert gap.span_s(take) == pytest.approx(17 / 30)
    assert gap == Gap(30, 46)


def test_a_single_recorded_frame_is_held_for_one_30_fps_frame():
    from jobs.fill import held

    motion = sitting_motion(2.0, fps=60, seed=3)
    last = motion.frames(slice(-1, None))
    h = held(last)
    np.testing.assert_allclose(h.time, [last.time[0], last.time[0] + 1 / 30])
    for name in ("poses", "trans", "joints", "foot_contacts", "valid"):
        np.testing.assert_array_equal(getattr(h, name), np.repeat(getattr(last, name), 2, axis=0), err_msg=name)
    assert held(motion) is motion  # a motion that spans a frame already is kept

"""The fuse pipeline and job: inputs with known clock offset, world transform, gaps and slides."""
import json
import subprocess
import sys

import numpy as np
import pytest

from body.contacts import contact_points
from body.fits import KinectFits
from body.motion import Motion, load_motion, save_motion
from body.skeleton import REST_TO_WORLD, forward_kinematics, skeleton_from_height
from core.errors import InputError
from core.rotations import matrix_to_quat, quat_from_axis_angle, quat_multiply, quat_to_axis_angle
from fusion.align import yaw_matrix
from fusion.fuse import FuseOptions, fuse
from ingest.smpl_fits import save_fit_npz
from tests.conftest import ROOT

SKELETON = skeleton_from_height(1.75)
FPS = 60
OFFSET_S = 1.37  # kinect_time = imu_time + OFFSET_S
IMU_YAW = np.radians(30.0)
IMU_SHIFT = np.array([1.0, -2.0, 0.0])


PLANTED = slice(300, 900)  # frames where the truth's left foot stands still (truth_motion(planted=True))
LEFT_LEG = (1, 4, 7, 10)


def truth_motion(duration_s: float, seed: int = 0, planted: bool = False):
    """Smooth joint rotations (sums of sines, at the speeds of everyday movement: hands below ~5 m/s^2) on an
    upright body walking slowly: pose (T, 72), trans (T, 3).
    planted: the pelvis and the left leg hold still over PLANTED, so the left foot is planted there."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration_s * FPS)) / FPS
    pose = 0.25 * np.sin(2 * np.pi * rng.uniform(0.1, 0.5, 72) * t[:, None] + rng.uniform(0, 2 * np.pi, 72))
    pose[:, :3] = quat_to_axis_angle(matrix_to_quat(REST_TO_WORLD))
    trans = np.stack([0.4 * np.sin(0.3 * t), 0.3 * np.cos(0.2 * t), 0.95 + 0.03 * np.sin(t)], 1)
    if planted:
        held = [3 * j + c for j in LEFT_LEG for c in range(3)]
        pose[PLANTED, held] = pose[PLANTED.start, held]
        trans[PLANTED] = trans[PLANTED.start]
    return t, pose, trans


def inputs(duration_s: float = 30.0, *, seed: int = 0, kinect_noise: float = 0.02, foot_slide_m: float = 0.0,
           invalid: slice | None = None, contacts: np.ndarray | None = None, planted: bool = False):
    """The inertial Motion (own world: yawed and shifted; own clock) and Kinect fits at 30 Hz (scene)."""
    rng = np.random.default_rng(seed + 100)
    t, pose, trans = truth_motion(duration_s, seed, planted)
    turn = np.array([np.cos(IMU_YAW / 2), 0, 0, np.sin(IMU_YAW / 2)])
    imu_pose = pose.copy()
    imu_pose[:, :3] = quat_to_axis_angle(quat_multiply(turn[None], quat_from_axis_angle(pose[:, :3])))
    imu_trans = trans @ yaw_matrix(np.array([IMU_YAW]))[0].T + IMU_SHIFT
    imu_trans = imu_trans + np.linspace(0, foot_slide_m, t.size)[:, None] * [1.0, 0.0, 0.0]
    imu = Motion(poses=imu_pose, trans=imu_trans, joints=forward_kinematics(SKELETON, imu_pose, imu_trans).positions,
                 time=t + 50.0, foot_contacts=contacts)
    k = np.arange(0, t.size, 2)
    kin_pose = pose[k] + rng.normal(0, kinect_noise, (k.size, 72))
    kin_pose[:, :3] = pose[k, :3]
    valid = np.ones(k.size, bool)
    if invalid is not None:
        valid[invalid] = False
    fits = KinectFits(time=t[k] + 50.0 + OFFSET_S, poses=kin_pose, trans=trans[k] + rng.normal(0, 0.01, (k.size, 3)),
                      betas=np.zeros((k.size, 10)), valid=valid, source=("",) * k.size)
    truth = forward_kinematics(SKELETON, pose, trans).positions
    return imu, fits, truth


def truth_at(truth: np.ndarray, kinect_time: np.ndarray) -> np.ndarray:
    frame = np.round((kinect_time - 50.0 - OFFSET_S) * FPS).astype(int)
    return truth[np.clip(frame, 0, truth.shape[0] - 1)]


def test_fuse_finds_the_clock_offset_and_places_the_body_in_the_scene():
    imu, fits, truth = inputs(30.0)
    result = fuse(imu, fits, skeleton=SKELETON)
    assert abs(result.sync.offset_s - OFFSET_S) < 0.005
    motion = result.motion
    assert motion.time[0] >= fits.time[0] - 1e-9 and motion.time[-1] <= fits.time[-1] + 1e-9  # the Kinect clock
    error = np.linalg.norm(motion.joints - truth_at(truth, motion.time), axis=-1)
    assert error.mean() < 0.03  # the inertial world moved 2.2 m and turned 30 deg: the scene frame is found
    # joints are the FK of the fused pose: the Motion is consistent with itself
    fk = forward_kinematics(SKELETON, motion.poses, motion.trans).positions
    assert np.abs(fk - motion.joints).max() < 1e-9
    assert result.report["alignment"]["global"]["transform"]["yaw_deg"] == pytest.approx(-30.0, abs=0.5)


def test_fused_feet_do_not_slide_on_contact_frames():
    t, _, _ = truth_motion(30.0)
    contacts = np.zeros((t.size, 4), bool)
    # the left foot planted for 10 s; the flags stop short of the hold's ends, where the truth jumps
    contacts[PLANTED.start + 30:PLANTED.stop - 30, :2] = True
    # the inertial body drifts 30 cm over the take
    imu, fits, truth = inputs(30.0, foot_slide_m=0.3, contacts=contacts, planted=True)
    result = fuse(imu, fits, skeleton=SKELETON)
    skating = result.report["foot_skating_cm"]
    assert skating["fused"] <= 0.5 and skating["fused"] < skating["inertial_aligned"]
    feet = contact_points(result.motion.joints)[:, :2]
    on = result.trace.contacts[:, :2]
    spread = [np.linalg.norm(feet[on[:, k], k] - feet[on[:, k], k].mean(0), axis=-1).max() for k in range(2)]
    assert max(spread) < 0.02


def test_a_kinect_gap_is_bridged_by_the_inertial_poses_and_marked():
    imu, fits, truth = inputs(30.0, invalid=slice(300, 360))  # 2 s without fits
    result = fuse(imu, fits, skeleton=SKELETON)
    names = result.motion.provenance_names
    bridged = result.motion.provenance == names.index("inertial_only")
    assert 110 < bridged.sum() < 130  # 2 s at 60 Hz
    gap_time = result.motion.time[bridged]
    assert gap_time.min() > fits.time[299] and gap_time.max() < fits.time[360]
    error = np.linalg.norm(result.motion.joints[bridged] - truth_at(truth, gap_time), axis=-1)
    assert error.mean() < 0.04
    assert result.report["frames"]["inertial_only"] == int(bridged.sum())


def test_a_given_offset_is_used_as_it_is():
    imu, fits, _ = inputs(10.0)
    result = fuse(imu, fits, FuseOptions(offset_s=1.2), skeleton=SKELETON)
    assert result.sync.method == "user" and result.sync.offset_s == 1.2


def test_all_invalid_kinect_frames_are_refused():
    imu, fits, _ = inputs(10.0, invalid=slice(None))
    with pytest.raises(InputError, match="every Kinect frame is invalid"):
        fuse(imu, fits, skeleton=SKELETON)


def test_inputs_that_do_not_overlap_in_time_are_refused():
    imu, fits, _ = inputs(10.0)
    with pytest.raises(InputError, match="overlap"):
        fuse(imu, fits, FuseOptions(offset_s=100.0), skeleton=SKELETON)


def test_an_inertial_input_without_contacts_gets_them_detected_and_says_so():
    imu, fits, _ = inputs(10.0)  # contacts=None: the Motion knows nothing about contact
    assert not imu.contacts_known
    result = fuse(imu, fits, FuseOptions(offset_s=OFFSET_S), skeleton=SKELETON)
    assert "detected" in result.report["contacts"]["source"]
    assert set(result.report["contacts"]["flags"]) == {"left_heel", "left_toe", "right_heel", "right_toe"}
    assert any("contact flags" in line for line in result.report["fallbacks"])


def test_flags_that_never_change_are_used_as_given_and_judged_by_their_spread():
    t, _, _ = truth_motion(10.0)
    imu, fits, _ = inputs(10.0, contacts=np.ones((t.size, 4), bool))
    result = fuse(imu, fits, FuseOptions(offset_s=OFFSET_S), skeleton=SKELETON)
    contacts = result.report["contacts"]
    assert "detected" not in contacts["source"] and not any("contact flags" in f for f in result.report["fallbacks"])
    targets = contacts["targets"]
    assert targets["runs"] == 4 and targets["runs_rejected_length"] == 0
    assert targets["runs_used"] + targets["runs_rejected_spread"] == 4  # this body walks: its feet do move


def test_online_fusion_is_close_to_the_offline_result():
    imu, fits, truth = inputs(20.0)
    offline = fuse(imu, fits, FuseOptions(offset_s=OFFSET_S), skeleton=SKELETON).motion
    online = fuse(imu, fits, FuseOptions(offset_s=OFFSET_S, online=True, lag_s=0.1), skeleton=SKELETON)
    assert online.report["output"]["mode"] == "online"
    gap = np.linalg.norm(online.motion.joints - offline.joints, axis=-1).mean()
    assert gap < 0.03  # 100 ms of hindsight instead of the whole take


def test_fuse_job_writes_the_motion_a_strict_json_report_and_plots(tmp_path):
    imu, fits, _ = inputs(12.0)
    save_motion(imu, tmp_path / "imu.npz")
    np.savez(tmp_path / "fits.npz", poses=fits.poses, trans=fits.trans, betas=np.zeros(10), time=fits.time,
             valid=fits.valid)
    out, report = tmp_path / "fused.npz", tmp_path / "fused.json"
    run = subprocess.run([sys.executable, str(ROOT / "cli.py"), "fuse", "--imu", str(tmp_path / "imu.npz"),
                          "--fits", str(tmp_path / "fits.npz"), "--out", str(out), "--report", str(report)],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr
    data = json.loads(report.read_text(), parse_constant=lambda name: pytest.fail(f"{name} in the report"))
    for key in ("time_sync", "alignment", "foot_skating_cm", "jitter_mean_jerk_m_s3", "deviation", "frames"):
        assert key in data
    assert load_motion(out).frame_count == data["output"]["frames"]
    for png in data["plots"]:
        assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_fuse_job_with_a_missing_fits_file_exits_2_and_writes_nothing(tmp_path):
    imu, _, _ = inputs(5.0)
    save_motion(imu, tmp_path / "imu.npz")
    run = subprocess.run([sys.executable, str(ROOT / "cli.py"), "fuse", "--imu", str(tmp_path / "imu.npz"),
                          "--fits", str(tmp_path / "nothing.npz"), "--out", str(tmp_path / "f.npz"),
                          "--report", str(tmp_path / "f.json")], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 2 and "nothing.npz" in run.stderr
    assert not (tmp_path / "f.npz").exists() and not (tmp_path / "f.json").exists()


def test_fuse_job_with_an_unsure_sync_exits_2_naming_the_offset_and_writes_nothing(tmp_path):
    imu, _, _ = inputs(12.0, seed=0)
    _, fits, _ = inputs(12.0, seed=5)  # another motion: the sync cannot be sure
    save_motion(imu, tmp_path / "imu.npz")
    save_fit_npz(fits, tmp_path / "fits.npz")
    command = [sys.executable, str(ROOT / "cli.py"), "fuse", "--imu", str(tmp_path / "imu.npz"), "--fits",
               str(tmp_path / "fits.npz"), "--out", str(tmp_path / "f.npz"), "--report", str(tmp_path / "f.json"),
               "--no-plots"]
    run = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 2 and "--offset" in run.stderr and "confidence" in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "f.npz").exists() and not (tmp_path / "f.json").exists()
    run = subprocess.run(command + ["--min-confidence", "0"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr  # a guess taken on purpose


def test_the_demo_capture_fuses_closer_to_its_truth_than_either_input(tmp_path):
    from jobs.demo import fuse_demo

    result = fuse_demo(tmp_path)
    error = result["mean_joint_error_cm_vs_truth"]
    assert error["fused"] < min(error["inertial_input"], error["kinect_input"])
    assert abs(result["time_offset_s"] - result["true_time_offset_s"]) < 0.005
    assert result["foot_skating_cm"]["fused"] <= 0.5
    for name in ("inertial.npz", "kinect_fits.npz", "chair_poses.npz", "chair.ply", "fused.npz", "fuse_report.json"):
        assert (tmp_path / name).exists()


def test_a_kinect_frame_holding_nan_counts_as_invalid_and_is_bridged():
    imu, fits, truth = inputs(12.0)
    poses = fits.poses.copy()
    poses[100:110, 5] = np.nan
    broken = KinectFits(time=fits.time, poses=poses, trans=fits.trans, betas=fits.betas, valid=fits.valid,
                        source=fits.source)
    result = fuse(imu, broken, FuseOptions(offset_s=OFFSET_S), skeleton=SKELETON)
    assert result.report["inputs"]["kinect"]["valid"] == fits.frame_count - 10
    assert np.all(np.isfinite(result.motion.joints))
    assert result.report["frames"]["inertial_only"] > 0


def test_fuse_job_takes_a_recorded_session_as_its_inertial_input(tmp_path):
    from ingest.motion_files import motion_from_session
    from tests.test_convert import record_streams

    session = record_streams(tmp_path / "s.mcap", [("xsens-mvn", None)])
    motion, _ = motion_from_session(session)
    rng = np.random.default_rng(5)
    k = np.arange(0, motion.frame_count, 2)
    poses = motion.poses[k] + rng.normal(0, 0.01, (k.size, 72))
    np.savez(tmp_path / "fits.npz", poses=poses, trans=motion.trans[k], betas=np.zeros(10),
             time=motion.time[k] + 1.0, valid=np.ones(k.size, bool))
    out, report = tmp_path / "fused.npz", tmp_path / "fused.json"
    run = subprocess.run([sys.executable, str(ROOT / "cli.py"), "fuse", "--imu", str(session), "--fits",
                          str(tmp_path / "fits.npz"), "--offset", "1.0", "--out", str(out), "--report", str(report),
                          "--no-plots"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr
    fused = load_motion(out)
    frame = np.round((fused.time - 1.0 - motion.time[0]) * motion.mocap_framerate).astype(int)
    assert np.linalg.norm(fused.joints - motion.joints[frame], axis=-1).mean() < 0.02


def test_inputs_at_other_rates_fuse_at_the_inertial_rate_and_beat_both_inputs():
    from fusion import metrics
    from sim.capture import (
        InertialDefects,
        KinectDefects,
        imu_in_scene,
        interpolate_motion,
        simulate_capture,
        sitting_motion,
    )

    capture = simulate_capture(sitting_motion(30.0, 120.0, seed=3), InertialDefects(rate_hz=120.0),
                               KinectDefects(rate_hz=15.0), seed=3)
    result = fuse(capture.imu, capture.fits, skeleton=capture.skeleton)
    fused = result.motion
    assert fused.mocap_framerate == pytest.approx(120.0)
    truth = interpolate_motion(capture.truth, fused.time.clip(capture.truth.time[0], capture.truth.time[-1]))
    inertial = imu_in_scene(capture)
    at_imu = interpolate_motion(capture.truth, inertial.time.clip(capture.truth.time[0], capture.truth.time[-1]))
    kinect = capture.fits.to_motion(capture.skeleton)
    at_kin = interpolate_motion(capture.truth, kinect.time.clip(capture.truth.time[0], capture.truth.time[-1]))
    fused_error = metrics.mpjpe_cm(fused.joints, truth.joints)
    assert fused_error < metrics.mpjpe_cm(inertial.joints, at_imu.joints)
    assert fused_error < metrics.mpjpe_cm(kinect.joints, at_kin.joints, kinect.valid)
    assert abs(result.sync.offset_s - capture.true_time_offset_s) < 0.005


def test_motionless_inputs_cannot_be_synchronised_and_the_message_says_to_give_the_offset():
    t = np.arange(600) / FPS
    pose = np.zeros((t.size, 72))
    pose[:, :3] = quat_to_axis_angle(matrix_to_quat(REST_TO_WORLD))
    trans = np.tile([0.0, 0.0, 0.95], (t.size, 1))
    imu = Motion(poses=pose, trans=trans, joints=forward_kinematics(SKELETON, pose, trans).positions, time=t)
    k = np.arange(0, t.size, 2)
    fits = KinectFits(time=t[k] + 1.0, poses=pose[k], trans=trans[k], betas=np.zeros((k.size, 10)),
                      valid=np.ones(k.size, bool), source=("",) * k.size)
    with pytest.raises(InputError, match="--offset"):
        fuse(imu, fits, skeleton=SKELETON)
    assert fuse(imu, fits, FuseOptions(offset_s=1.0), skeleton=SKELETON).motion.frame_count > 500


def test_a_sync_that_is_not_sure_stops_the_fusion_naming_the_best_offset_and_its_confidence():
    imu, _, _ = inputs(12.0, seed=0)
    _, unrelated_fits, _ = inputs(12.0, seed=5)  # another motion: nothing in common to find
    with pytest.raises(InputError, match=r"not sure.*confidence.*--offset"):
        fuse(imu, unrelated_fits, skeleton=SKELETON)
    # the same pair with the offset given, or the threshold lowered on purpose, goes through
    assert fuse(imu, unrelated_fits, FuseOptions(offset_s=OFFSET_S), skeleton=SKELETON).motion.frame_count > 0
    assert fuse(imu, unrelated_fits, FuseOptions(min_sync_confidence=0.0), skeleton=SKELETON).sync.confidence < 0.94


def test_the_report_keeps_the_runner_up_peaks_and_the_offset_uncertainty():
    imu, fits, _ = inputs(30.0)
    sync = fuse(imu, fits, skeleton=SKELETON).report["time_sync"]
    assert sync["confidence"] >= 0.94 and sync["offset_uncertainty_s"] < 0.010
    assert isinstance(sync["runner_up_peaks"], list) and all(p["correlation"] < sync["peak_correlation"]
                                                             for p in sync["runner_up_peaks"])


def test_contact_targets_drop_a_run_whose_foot_travels_faster_than_a_planted_one_can():
    from fusion.solve import contact_targets

    time = np.arange(120) / FPS
    feet = np.zeros((time.size, 4, 3))
    feet[:, 0, 0] = 0.05 * np.clip(time - 0.5, 0.0, 1.0)  # a heel rolling 5 cm over a 1 s stance: a plant
    feet[40:49, 1, 2] = np.linspace(0.0, 0.08, 9)  # a toe lifting 8 cm in 9 frames (0.6 m/s): a wrong flag
    contacts = np.zeros((time.size, 4), bool)
    contacts[30:90, 0] = True
    contacts[40:49, 1] = True
    # max_edge_s=0: the heel is still before its run, which extend_flag_edges would grow into
    targets, mask, stats = contact_targets(feet, contacts, time, max_edge_s=0.0)
    assert mask[30:90, 0].all() and np.allclose(targets[30:90, 0], feet[30:90, 0].mean(0))
    assert not mask[:, 1].any()  # only 4 cm from its mean: the spread alone would have kept it
    assert (stats.runs_used, stats.runs_rejected_spread, stats.runs_rejected_speed) == (1, 0, 1)


SWINGING_TOE = slice(575, 585)  # frames where truth_motion(10.0)'s left toe swings at about 1.1 m/s


@pytest.mark.parametrize("online", [False, True])
def test_a_short_contact_flag_on_a_swinging_foot_is_dropped_and_does_not_pin_the_foot(online):
    t, _, _ = truth_motion(10.0)
    flags = np.zeros((t.size, 4), bool)
    flags[SWINGING_TOE, 1] = True  # a flipped flag: the left toe "planted" for 10 frames in mid-swing
    imu, fits, truth = inputs(10.0, contacts=flags)
    result = fuse(imu, fits, FuseOptions(offset_s=OFFSET_S, online=online), skeleton=SKELETON)
    if not online:
        assert result.report["contacts"]["targets"]["runs_rejected_speed"] == 1
    flagged = np.isin(np.round((result.motion.time - 50.0 - OFFSET_S) * FPS).astype(int),
                      np.arange(SWINGING_TOE.start, SWINGING_TOE.stop))
    assert flagged.sum() >= 8 and np.isnan(result.trace.foot_targets[flagged, 1]).all()
    # the fused toe follows its swing (pinned to the flag's mean it would sit up to ~8 cm from it)
    toe = contact_points(result.motion.joints)[flagged, 1]
    true_toe = contact_points(truth_at(truth, result.motion.time[flagged]))[:, 1]
    assert np.linalg.norm(toe - true_toe, axis=-1).max() < 0.03


def test_foot_targets_placed_by_the_fits_hold_a_body_whose_inertial_pelvis_wanders_from_step_to_step():
    from sim.capture import InertialDefects, interpolate_motion, simulate_capture, sitting_motion

    capture = simulate_capture(sitting_motion(20.0, 60.0, seed=3), InertialDefects(pelvis_from_feet=True), seed=3)

    def error_cm(placed: bool) -> tuple[float, dict]:
        result = fuse(capture.imu, capture.fits, FuseOptions(offset_s=capture.true_time_offset_s, feet_placed_by_fits=placed),
                      skeleton=capture.skeleton, chair_poses=capture.chair_poses, chair_points=capture.chair_mesh_points)
        m = result.motion
        inside = (m.time >= capture.truth.time[0]) & (m.time <= capture.truth.time[-1])
        at = interpolate_motion(capture.truth, m.time[inside])
        return 100.0 * np.linalg.norm(m.joints[inside] - at.joints, axis=-1).mean(), result.report["contacts"]

    inertial, report_off = error_cm(False)
    placed, report_on = error_cm(True)
    assert placed < 0.75 * inertial  # 0.85 against 1.35 cm
    assert report_on["targets_placed_by"].startswith("the Kinect") and report_off["targets_placed_by"] == "the inertial feet"

"""sim.capture: the procedural ground truth and the simulated inertial and Kinect inputs."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from body.contacts import CONTACT_JOINTS, planted_heights
from body.skeleton import forward_kinematics, skeleton_from_height
from core.conventions import FOOT_CONTACTS
from core.errors import InputError, UsageError
from fusion.metrics import contact_runs, foot_skating_cm, joint_angle_error_deg, mean_jerk
from sim.capture import (
    Chair,
    InertialDefects,
    KinectDefects,
    chair_points,
    imu_in_scene,
    interpolate_motion,
    real_take,
    simulate_capture,
    sitting_motion,
)

NO_IMU_DEFECTS = InertialDefects(noise_deg=0.0, calibration_error_deg=0.0, yaw_drift_deg_per_min=0.0,
                                 position_drift_cm_per_min=0.0, contact_flip_fraction=0.0)
NO_KINECT_DEFECTS = KinectDefects(position_jitter_cm=0.0, rotation_jitter_deg=0.0, occluded_runs=0,
                                  bad_fit_fraction=0.0)
# mean of |v| for an isotropic Gaussian 3-vector of RMS norm s: s sqrt(8 / (3 pi)) (the Maxwell mean)
MAXWELL_MEAN = math.sqrt(8.0 / (3.0 * math.pi))
SKELETON = skeleton_from_height(1.75)


@pytest.fixture(scope="module")
def truth():
    return sitting_motion(60.0, 60.0, seed=3)


@pytest.fixture(scope="module")
def capture(truth):
    return simulate_capture(truth, seed=5)


def global_rotations(motion):
    return forward_kinematics(SKELETON, motion.poses, motion.trans).rotations


def angle_between(a, b):
    """(..., 3, 3) x (..., 3, 3) -> (...) rad."""
    rel = np.swapaxes(a, -1, -2) @ b
    return Rotation.from_matrix(rel.reshape(-1, 3, 3)).magnitude().reshape(rel.shape[:-2])


def to_chair_frame(points, chair=Chair()):
    return (points - chair.translation) @ chair.rotation


# ---- the procedural truth ---------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 7])
def test_truth_feet_do_not_move_while_flagged_in_contact(seed):
    m = sitting_motion(45.0, 60.0, seed=seed)
    worst = 0.0
    for k, joint in enumerate(CONTACT_JOINTS):
        for start, stop in contact_runs(m.foot_contacts[:, k]):
            p = m.joints[start:stop, joint]
            worst = max(worst, float(np.linalg.norm(p - p[0], axis=1).max()))
    assert worst < 1e-3
    assert foot_skating_cm(m.joints, m.foot_contacts) < 0.1
    assert m.foot_contacts.any(0).all() and not m.foot_contacts.all(0).any()  # steps happen on every flag


def test_truth_joints_follow_forward_kinematics(truth):
    assert np.allclose(forward_kinematics(SKELETON, truth.poses, truth.trans).positions, truth.joints, atol=1e-9)


def test_on_a_step_the_heel_leaves_before_the_toe_and_lands_before_it(truth):
    steps = 0
    for side in ("left", "right"):
        heel = truth.foot_contacts[:, FOOT_CONTACTS.index(f"{side}_heel")]
        toe = truth.foot_contacts[:, FOOT_CONTACTS.index(f"{side}_toe")]
        toe_off = np.flatnonzero(toe[:-1] & ~toe[1:]) + 1
        heel_strike = np.flatnonzero(~heel[:-1] & heel[1:]) + 1
        assert toe_off.size > 3 and heel_strike.size in (toe_off.size, toe_off.size - 1)  # the take may end mid-step
        assert not heel[toe_off - 1].any()  # the heel was already up when the toe left
        assert not toe[heel_strike].any()  # the toe is still up when the heel lands
        steps += toe_off.size
    assert steps > 10


def test_planted_feet_rest_on_the_floor(truth):
    both = {side: truth.foot_contacts[:, [FOOT_CONTACTS.index(f"{side}_heel"), FOOT_CONTACTS.index(f"{side}_toe")]].all(1)
            for side in ("left", "right")}
    heights = planted_heights(SKELETON)
    for k, (side, joint) in enumerate(zip(("left", "left", "right", "right"), CONTACT_JOINTS)):
        assert np.allclose(truth.joints[both[side], joint, 2], heights[k], atol=1e-9)
    assert truth.joints[..., 2].min() > heights.min() - 1e-6  # nothing below a planted foot joint


def test_the_body_sits_on_the_seat_and_stands_in_front_of_it(truth):
    chair = Chair()
    pelvis = to_chair_frame(truth.joints[:, 0], chair)
    seated = (np.abs(pelvis[:, 0]) < chair.seat_depth_m / 2) & (np.abs(pelvis[:, 1]) < chair.seat_width_m / 2) & \
             (np.abs(pelvis[:, 2] - (chair.seat_height_m + 0.09)) < 0.01)
    assert seated.mean() > 0.25
    standing = pelvis[:, 2] > 0.85
    assert standing.mean() > 0.25
    assert pelvis[standing, 0].min() > chair.seat_depth_m / 2  # standing happens in front of the seat


def test_a_higher_seat_raises_the_seated_pelvis():
    low = sitting_motion(20.0, 30.0, seed=1, chair_seat_height_m=0.40)
    high = sitting_motion(20.0, 30.0, seed=1, chair_seat_height_m=0.50)
    assert low.joints[:, 0, 2].min() == pytest.approx(0.40 + 0.09)
    assert high.joints[:, 0, 2].min() == pytest.approx(0.50 + 0.09)


def test_trajectories_are_c2_max_jerk_converges_as_the_frame_rate_grows():
    # an acceleration jump reads as a jerk spike that grows with the rate (x4 from 240 to 960 Hz);
    # on a C2 motion the finite-difference jerk converges to the true, bounded one
    from fusion.metrics import jerk

    def max_jerk(fps):
        m = sitting_motion(6.0, fps, seed=2)  # standing, then the first steps
        return float(np.linalg.norm(jerk(m.joints, m.time), axis=-1).max())

    assert max_jerk(960.0) < 1.3 * max_jerk(240.0)
    m = sitting_motion(30.0, 60.0, seed=2)
    assert np.abs(np.diff(m.joints, axis=0)).max() * 60.0 < 4.0  # no joint faster than 4 m/s
    assert 2.0 < mean_jerk(m.joints, m.time) < 50.0  # the reference jitter: small, never zero


def test_the_motion_is_deterministic_for_a_seed_and_varies_with_it():
    a, b, c = (sitting_motion(15.0, 30.0, seed=s) for s in (4, 4, 5))
    assert np.array_equal(a.joints, b.joints) and np.array_equal(a.foot_contacts, b.foot_contacts)
    assert not np.allclose(a.joints, c.joints)
    assert a.frame_count == 450 and a.time[1] == pytest.approx(1 / 30.0)


def test_bad_motion_arguments_are_usage_errors():
    for kwargs in ({"duration_s": 0.0}, {"fps": -1.0}, {"duration_s": 0.01}):
        with pytest.raises(UsageError):
            sitting_motion(**kwargs)


# ---- the inertial input ---------------------------------------------------------------------------
def test_without_defects_the_imu_is_the_truth_in_its_own_world_and_clock(truth):
    d = replace(NO_IMU_DEFECTS, clock_offset_s=0.25, world_yaw_deg=30.0, world_translation=(1.0, -2.0, 0.1))
    cap = simulate_capture(truth, d, NO_KINECT_DEFECTS)
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    assert np.allclose(cap.imu.joints, truth.joints @ rz.T + [1.0, -2.0, 0.1], atol=1e-9)
    assert np.allclose(cap.imu.time, truth.time + 0.25)
    assert np.array_equal(cap.imu.foot_contacts, truth.foot_contacts)
    back = imu_in_scene(cap)
    assert np.allclose(back.joints, cap.truth.joints, atol=1e-9) and np.allclose(back.time, cap.truth.time)


def test_calibration_error_turns_every_segment_by_the_stated_angle(truth):
    cap = simulate_capture(truth, replace(NO_IMU_DEFECTS, calibration_error_deg=5.0), NO_KINECT_DEFECTS)
    err = np.degrees(angle_between(global_rotations(cap.truth), global_rotations(imu_in_scene(cap))))
    assert np.allclose(err, 5.0, atol=1e-6)
    # the local joint angles are off by the combination of two segments' errors: between 0 and 10 deg
    assert 3.0 < joint_angle_error_deg(imu_in_scene(cap).poses, cap.truth.poses) < 10.0


def test_orientation_noise_has_the_stated_rms_and_is_smooth(truth):
    cap = simulate_capture(truth, replace(NO_IMU_DEFECTS, noise_deg=1.0), NO_KINECT_DEFECTS)
    err = angle_between(global_rotations(cap.truth), global_rotations(imu_in_scene(cap)))
    assert math.degrees(math.sqrt(np.mean(err ** 2))) == pytest.approx(1.0, rel=0.02)
    assert np.corrcoef(err[1:, 5], err[:-1, 5])[0, 1] > 0.9  # low-passed at 2 Hz: no frame-to-frame flicker


def test_heading_and_position_drift_grow_at_the_stated_rates(truth):
    yaw = simulate_capture(truth, replace(NO_IMU_DEFECTS, yaw_drift_deg_per_min=3.0), NO_KINECT_DEFECTS)
    root = angle_between(global_rotations(yaw.truth)[:, 0], global_rotations(imu_in_scene(yaw))[:, 0])
    elapsed = truth.time - truth.time[0]
    assert np.allclose(np.degrees(root), 3.0 * elapsed / 60.0, atol=1e-6)
    pos = simulate_capture(truth, replace(NO_IMU_DEFECTS, position_drift_cm_per_min=5.0), NO_KINECT_DEFECTS)
    shift = imu_in_scene(pos).joints[:, 0] - pos.truth.joints[:, 0]
    assert np.allclose(np.linalg.norm(shift, axis=1), 0.05 * elapsed / 60.0, atol=1e-9)
    assert np.allclose(shift[:, 2], 0.0, atol=1e-12)


def test_contact_flags_are_flipped_in_short_runs_on_the_stated_share(truth, capture):
    flipped = capture.imu.foot_contacts != truth.foot_contacts
    assert np.allclose(flipped.mean(0), 0.02, atol=0.001)
    longest = max(b - a for k in range(4) for a, b in contact_runs(flipped[:, k]))
    assert longest <= round(0.15 * 60) * 2  # at most two neighbouring flip runs touching


def test_imu_with_default_defects_is_off_by_centimetres_and_degrees(capture):
    from fusion.metrics import mpjpe_cm

    imu = imu_in_scene(capture)
    assert 1.0 < mpjpe_cm(imu.joints, capture.truth.joints) < 10.0
    assert 3.0 < joint_angle_error_deg(imu.poses, capture.truth.poses) < 10.0


# ---- the Kinect input -------------------------------------------------------------------------------
def test_kinect_fits_jitter_by_the_stated_amounts(capture):
    fits = capture.fits
    clean = fits.valid & ~capture.kinect_bad_fit
    truth = interpolate_motion(capture.truth, fits.time)
    trans_err = np.linalg.norm(fits.trans - truth.trans, axis=1)[clean]
    assert trans_err.mean() == pytest.approx(2.0e-2 * MAXWELL_MEAN, rel=0.06)
    angle = joint_angle_error_deg(fits.poses, truth.poses, valid=clean, joints=range(24))
    assert angle == pytest.approx(3.0 * MAXWELL_MEAN, rel=0.04)
    assert np.allclose(np.diff(fits.time), 1 / 30.0) and np.all(fits.betas == 0)


def test_kinect_time_offset_is_the_one_between_the_clocks(truth):
    # an offset on the 30 Hz grid puts Kinect frames on truth frames: the same instant, the same pose
    cap = simulate_capture(truth, replace(NO_IMU_DEFECTS, clock_offset_s=0.25),
                           replace(NO_KINECT_DEFECTS, time_offset_s=1.5))
    assert cap.true_time_offset_s == pytest.approx(1.25)
    k = 100
    i = int(np.argmin(np.abs(cap.imu.time + cap.true_time_offset_s - cap.fits.time[k])))
    assert cap.imu.time[i] + 1.25 == pytest.approx(cap.fits.time[k])
    assert np.allclose(cap.imu.poses[i, 3:], cap.fits.poses[k, 3:], atol=1e-9)  # the root differs by the IMU world
    assert np.allclose(cap.truth.time, truth.time + 1.5)


def test_occluded_runs_are_invalid_and_hold_the_nearest_valid_frame(capture):
    fits = capture.fits
    runs = contact_runs(~fits.valid)
    assert len(runs) == 3 and all(15 <= b - a <= 60 for a, b in runs)
    for a, b in runs:
        if a > 0:
            assert np.array_equal(fits.poses[a], fits.poses[a - 1])
        if b < fits.frame_count:
            assert np.array_equal(fits.poses[b - 1], fits.poses[b])
        assert all(s == "" for s in fits.source[a:b])


def test_bad_fits_are_grossly_wrong_yet_marked_valid(capture):
    fits, bad = capture.fits, capture.kinect_bad_fit
    assert np.all(fits.valid[bad])
    assert bad.sum() / fits.valid.sum() == pytest.approx(0.03, abs=0.003)
    truth = interpolate_motion(capture.truth, fits.time)
    joints = fits.to_motion(capture.skeleton).joints
    err = np.linalg.norm(joints - truth.joints, axis=-1).max(axis=1)  # the worst joint of each frame
    assert np.median(err[bad]) > 0.25 and np.median(err[fits.valid & ~bad]) < 0.12


def test_chair_poses_scatter_around_the_true_placement(capture):
    chair, poses = capture.chair, capture.chair_poses
    assert poses.valid.mean() == pytest.approx(0.95, abs=0.02)
    assert np.allclose(np.median(poses.translation[poses.valid], axis=0), chair.translation, atol=0.005)
    angle = np.degrees(angle_between(np.broadcast_to(chair.rotation, poses.rotation.shape), poses.rotation))
    assert np.median(angle[poses.valid]) < 2.0
    assert np.allclose(poses.rotation[~poses.valid], np.eye(3)) and np.all(poses.translation[~poses.valid] == 0)
    points = capture.chair_mesh_points
    assert points[:, 2].max() == pytest.approx(chair.seat_height_m + chair.backrest_height_m)
    seat = points[np.abs(points[:, 2] - chair.seat_height_m) < 1e-9]
    assert seat[:, 0].max() == pytest.approx(chair.seat_depth_m / 2) and len(seat) > 50
    assert chair_points(chair).shape == points.shape


def test_the_capture_is_deterministic_for_a_seed(truth, capture):
    again = simulate_capture(truth, seed=5)
    assert np.array_equal(again.imu.joints, capture.imu.joints)
    assert np.array_equal(again.fits.poses, capture.fits.poses)
    assert not np.array_equal(simulate_capture(truth, seed=6).fits.poses, capture.fits.poses)


def test_a_truth_on_another_skeleton_is_refused(truth):
    with pytest.raises(UsageError, match="skeleton"):
        simulate_capture(truth, skeleton=skeleton_from_height(1.6))


def test_a_truth_too_short_for_the_kinect_is_an_input_error(truth):
    short = replace(truth, poses=truth.poses[:4], trans=truth.trans[:4], joints=truth.joints[:4],
                    time=truth.time[:4], foot_contacts=truth.foot_contacts[:4], valid=None, provenance=None)
    with pytest.raises(InputError, match="Kinect"):
        simulate_capture(short)


# ---- interpolation and the real take ------------------------------------------------------------------
def test_interpolation_reproduces_the_frames_and_refuses_times_outside(truth):
    m = interpolate_motion(truth, truth.time[10:20])
    assert np.allclose(m.joints, truth.joints[10:20], atol=1e-12)
    assert np.allclose(m.poses, truth.poses[10:20], atol=1e-9)
    with pytest.raises(UsageError):
        interpolate_motion(truth, np.array([truth.time[-1] + 1.0]))


def test_the_real_take_has_detected_contacts_and_simulates(real_data):
    motion, skeleton = real_take(real_data / "xsens_upperbody_take.mvnx")
    assert "detected" in motion.source  # the UpperBody take writes a constant 1: unknown, not contact
    cap = simulate_capture(motion, kinect=KinectDefects(occluded_runs=1, occluded_s=(0.2, 0.3)), skeleton=skeleton)
    assert cap.fits.frame_count > 40 and (~cap.fits.valid).sum() >= 6


def test_defects_in_the_wrong_order_are_a_usage_error(truth):
    with pytest.raises(UsageError, match="InertialDefects then KinectDefects"):
        simulate_capture(truth, KinectDefects())


@pytest.mark.parametrize("height", [1.5, 2.0])
def test_other_body_heights_keep_their_feet_planted(height):
    m = sitting_motion(20.0, 30.0, seed=1, skeleton=skeleton_from_height(height))
    assert foot_skating_cm(m.joints, m.foot_contacts) < 0.1


def test_an_imu_rate_other_than_the_truth_s_is_resampled(truth):
    cap = simulate_capture(truth, replace(NO_IMU_DEFECTS, rate_hz=100.0), NO_KINECT_DEFECTS)
    assert np.allclose(np.diff(cap.imu.time), 0.01)
    assert cap.imu.time[-1] == pytest.approx(truth.time[-1], abs=0.01)
    at = interpolate_motion(cap.truth, cap.imu.time + cap.true_time_offset_s)
    from fusion.metrics import mpjpe_cm
    assert mpjpe_cm(imu_in_scene(cap).joints, at.joints) < 0.05  # interpolation only: well under a mm


def test_a_pelvis_carried_from_the_planted_feet_is_the_truths_without_noise_and_wanders_with_it():
    truth = sitting_motion(20.0, 60.0, seed=3)

    def pelvis_error_cm(defects):
        capture = simulate_capture(truth, defects, seed=3)
        imu = imu_in_scene(capture)
        at = interpolate_motion(capture.truth, np.clip(imu.time, capture.truth.time[0], capture.truth.time[-1]))
        return 100.0 * np.linalg.norm(imu.joints[:, 0] - at.joints[:, 0], axis=-1)

    # the procedural feet are exactly planted: hung from them through exact legs, the pelvis is the truth's
    assert pelvis_error_cm(replace(NO_IMU_DEFECTS, pelvis_from_feet=True)).max() < 1e-4
    # through noisy legs each handover keeps the error so far: well beyond the truth's pelvis with drift alone
    wandering, kept = pelvis_error_cm(InertialDefects(pelvis_from_feet=True)), pelvis_error_cm(InertialDefects())
    assert wandering.mean() > 3.0 * kept.mean() and wandering.mean() > 1.0  # 3.6 against 0.53 cm

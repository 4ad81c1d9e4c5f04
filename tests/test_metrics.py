"""fusion.metrics: hand-computed values for every measure, and clear errors for bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from body.contacts import CONTACT_JOINTS
from core.conventions import FOOT_CONTACTS
from core.errors import InputError, UsageError
from fusion.metrics import (
    contact_runs,
    deviation,
    foot_skating_cm,
    foot_slide_speed_cm_s,
    jitter_ratio,
    joint_angle_error_deg,
    mean_jerk,
    mpjpe_cm,
)

LEFT_TOE = FOOT_CONTACTS.index("left_toe")
LEFT_TOE_JOINT = CONTACT_JOINTS[LEFT_TOE]


def still(frames: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.broadcast_to(rng.normal(size=(24, 3)), (frames, 24, 3)).copy()


# ---- position and angle errors --------------------------------------------------------------------
def test_mpjpe_of_a_3_4_0_cm_shift_is_5_cm():
    a = still(10)
    assert mpjpe_cm(a, a + np.array([0.03, 0.04, 0.0])) == pytest.approx(5.0)


def test_mpjpe_ignores_invalid_frames():
    a = still(4)
    b = a.copy()
    b[2, :, 0] += 1.0  # one metre off on a frame marked invalid
    valid = np.array([True, True, False, True])
    assert mpjpe_cm(a, b, valid) == pytest.approx(0.0)
    assert mpjpe_cm(a, b) == pytest.approx(100.0 / 4)


def test_joint_angle_error_averages_one_joint_s_10_deg_over_the_23_non_root_joints():
    poses = np.zeros((3, 72))
    other = poses.copy()
    other[:, 3 * 5:3 * 5 + 3] = [math.radians(10.0), 0.0, 0.0]  # right knee turned by 10 deg
    other[:, 0:3] = [0.0, 0.0, 1.0]  # the root: excluded by default
    assert joint_angle_error_deg(poses, other) == pytest.approx(10.0 / 23)
    assert joint_angle_error_deg(poses, other, joints=[5]) == pytest.approx(10.0)
    assert joint_angle_error_deg(poses, other, joints=[0]) == pytest.approx(math.degrees(1.0))


def test_joint_angle_error_is_the_geodesic_angle_whatever_the_common_rotation():
    rng = np.random.default_rng(1)
    base = Rotation.random(24 * 5, random_state=2)
    turn = Rotation.from_rotvec(rng.normal(size=(24 * 5, 3)) * 1e-9 + [0.0, math.radians(30.0), 0.0])
    a = base.as_rotvec().reshape(5, 72)
    b = (base * turn).as_rotvec().reshape(5, 72)  # each rotation composed with 30 deg about its own y
    assert joint_angle_error_deg(a, b) == pytest.approx(30.0, abs=1e-6)


def test_deviation_reports_position_and_angle():
    a = still(2)
    poses = np.zeros((2, 72))
    d = deviation(a, a + [0.0, 0.0, 0.02], poses, poses)
    assert d == {"position_cm": pytest.approx(2.0), "angle_deg": pytest.approx(0.0)}


# ---- contact runs and skating -----------------------------------------------------------------------
def test_contact_runs_lists_every_run_with_exclusive_stops():
    assert contact_runs(np.array([0, 1, 1, 0, 1], bool)) == [(1, 3), (4, 5)]
    assert contact_runs(np.array([1, 1], bool)) == [(0, 2)]
    assert contact_runs(np.zeros(3, bool)) == []


def test_a_toe_moving_1_cm_linearly_over_a_3_frame_run_skates_one_third_cm():
    joints = still(5)
    joints[1:4, LEFT_TOE_JOINT, 0] += [0.0, 0.005, 0.01]  # 0, 0.5, 1 cm: mean 0.5, deviations .5, 0, .5
    contacts = np.zeros((5, 4), bool)
    contacts[1:4, LEFT_TOE] = True
    assert foot_skating_cm(joints, contacts) == pytest.approx(1.0 / 3.0)


def test_each_contact_run_has_its_own_mean_position():
    joints = still(6)
    joints[3:, LEFT_TOE_JOINT, 1] += 0.5  # the foot is put down elsewhere for the second run
    contacts = np.zeros((6, 4), bool)
    contacts[0:2, LEFT_TOE] = True
    contacts[3:6, LEFT_TOE] = True
    assert foot_skating_cm(joints, contacts) == pytest.approx(0.0, abs=1e-12)


def test_skating_without_any_contact_frame_is_nan():
    assert math.isnan(foot_skating_cm(still(4), np.zeros((4, 4), bool)))


def test_slide_speed_is_the_horizontal_speed_of_planted_points():
    t = np.arange(5) / 10.0
    joints = still(5)
    joints[:, LEFT_TOE_JOINT, 0] += 0.3 * t  # 0.3 m/s horizontally
    joints[:, LEFT_TOE_JOINT, 2] += 2.0 * t  # vertical motion does not count
    contacts = np.zeros((5, 4), bool)
    contacts[:, LEFT_TOE] = True
    assert foot_slide_speed_cm_s(joints, contacts, t) == pytest.approx(30.0)


# ---- jerk ---------------------------------------------------------------------------------------------
def test_mean_jerk_of_t_cubed_is_6_on_an_uneven_grid():
    t = np.cumsum(np.random.default_rng(3).uniform(0.005, 0.02, size=40))
    joints = np.zeros((40, 24, 3))
    joints[:, :, 2] = (t ** 3)[:, None]
    joints[:, :, 0] = (2.0 * t ** 2 - t)[:, None]  # a quadratic has no jerk
    assert mean_jerk(joints, t) == pytest.approx(6.0, rel=1e-6)


def test_jitter_ratio_of_a_doubled_motion_is_2():
    t = np.arange(30) / 60.0
    truth = np.zeros((30, 24, 3))
    truth[:, :, 1] = np.sin(3.0 * t)[:, None]
    assert jitter_ratio(2.0 * truth, truth, t) == pytest.approx(2.0)


# ---- bad input ----------------------------------------------------------------------------------------
def test_nan_joints_are_an_input_error_naming_the_frame():
    a = still(3)
    b = a.copy()
    b[1, 4, 0] = np.nan
    with pytest.raises(InputError, match="frame 1"):
        mpjpe_cm(a, b)


def test_mismatched_lengths_and_shapes_are_usage_errors():
    with pytest.raises(UsageError):
        mpjpe_cm(still(3), still(4))
    with pytest.raises(UsageError):
        joint_angle_error_deg(np.zeros((3, 72)), np.zeros((3, 69)))
    with pytest.raises(UsageError):
        foot_skating_cm(still(3), np.zeros((3, 2), bool))


def test_no_valid_frame_is_an_input_error():
    with pytest.raises(InputError, match="no valid frame"):
        mpjpe_cm(still(3), still(3), np.zeros(3, bool))
    with pytest.raises(InputError):
        mpjpe_cm(np.zeros((0, 24, 3)), np.zeros((0, 24, 3)))


def test_jerk_needs_four_frames_and_increasing_time():
    with pytest.raises(InputError, match="4 frames"):
        mean_jerk(still(3), np.arange(3.0))
    with pytest.raises(InputError, match="increase"):
        mean_jerk(still(5), np.array([0.0, 1.0, 1.0, 2.0, 3.0]))


def test_jitter_ratio_against_a_still_truth_is_an_input_error():
    with pytest.raises(InputError, match="undefined"):
        jitter_ratio(still(6), still(6), np.arange(6.0))

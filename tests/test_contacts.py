"""Foot-contact detection: hysteresis, the simulated heel raise, walking, noise, MVNX contacts."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from body.contacts import (
    CONTACT_JOINTS,
    ContactSettings,
    detect_contacts,
    horizontal_speed,
    hysteresis,
    motion_contacts,
    planted_heights,
)
from body.motion import Motion
from body.skeleton import JOINT_INDEX, skeleton_from_height
from core.conventions import FOOT_CONTACTS
from core.errors import InputError, UsageError
from core.rotations import quat_rotate
from ingest.mvnx_motion import contacts_from_mvnx
from sim.segment_motion import generate_motion

RATE_HZ = 120.0
RIGHT_HEEL = FOOT_CONTACTS.index("right_heel")


def simulated_feet(start_s: float, duration_s: float, rate_hz: float = RATE_HZ):
    """Heel and toe tip points of sim.segment_motion's motion (its own contact geometry), (T, 4, 3)."""
    m = generate_motion(duration_s=duration_s, rate_hz=rate_hz, start_s=start_s)
    q, p = m.quaternion, m.position
    heel = p[:, [21, 17]] + quat_rotate(q[:, [21, 17]], np.array([-0.05, 0.0, -0.08]))
    toe = p[:, [22, 18]] + quat_rotate(q[:, [22, 18]], np.array([0.05, 0.0, -0.02]))
    points = np.stack([heel[:, 0], toe[:, 0], heel[:, 1], toe[:, 1]], axis=1)
    return m.time_s, points


def transitions(flags: np.ndarray) -> int:
    return int(np.count_nonzero(flags[1:] != flags[:-1]))


# ---- hysteresis ---------------------------------------------------------------------------------
def test_hysteresis_holds_state_between_enter_and_leave_frames():
    enter = np.array([0, 1, 0, 0, 0, 1, 0], bool)[:, None]
    leave = np.array([0, 0, 0, 1, 0, 0, 0], bool)[:, None]
    assert hysteresis(enter, leave)[:, 0].tolist() == [False, True, True, False, False, True, True]


def test_hysteresis_initial_state_applies_until_the_first_event():
    enter = np.array([0, 0, 0, 1], bool)[:, None]
    leave = np.array([0, 1, 0, 0], bool)[:, None]
    assert hysteresis(enter, leave, initial=np.array([True]))[:, 0].tolist() == [True, False, False, True]


def test_horizontal_speed_of_a_point_moving_at_one_metre_per_second_ignores_vertical_motion():
    t = np.arange(50) / 100.0
    pts = np.zeros((50, 1, 3))
    pts[:, 0, 0] = 0.6 * t
    pts[:, 0, 1] = 0.8 * t
    pts[:, 0, 2] = 5.0 * t  # climbing fast: not horizontal
    assert np.allclose(horizontal_speed(pts, t, 0.1), 1.0)


# ---- the simulated heel raise -------------------------------------------------------------------
def test_right_heel_contact_drops_while_raised_and_returns_with_hysteresis():
    # 2.3..3.9 s of the simulated motion: standing, the right heel raised between ~2.6 and ~3.8 s
    # (the simulation's toe tips sink into the floor while the heel is up, so the points' planted
    # heights are taken from the first, standing frame rather than estimated from the percentile)
    t, points = simulated_feet(2.3, 1.6)
    planted = points[0, :, 2]
    result = detect_contacts(points, t, floor_height_m=0.0, planted_height_m=planted)
    h = points[:, RIGHT_HEEL, 2] - planted[RIGHT_HEEL]
    c = result.contacts[:, RIGHT_HEEL]
    assert c[0] and c[-1]
    assert transitions(c) == 2
    leave = int(np.argmin(c))  # the first frame out of contact
    back = leave + int(np.argmax(c[leave:]))  # the first in contact again
    # leaves at the first frame above off_height (3 cm), returns at the first frame below 2 cm
    assert leave == int(np.argmax(h > 0.03))
    peak = int(np.argmax(h))
    assert back == peak + int(np.argmax(h[peak:] < 0.02))
    # hysteresis: on the way down the heel passes 3 cm well before it is in contact again
    down_through_3cm = peak + int(np.argmax(h[peak:] < 0.03))
    assert (t[back] - t[down_through_3cm]) > 0.05
    # the other points stay planted throughout
    for k in range(4):
        if k != RIGHT_HEEL:
            assert result.contacts[:, k].all(), FOOT_CONTACTS[k]


def test_right_heel_contact_does_not_chatter_under_position_noise():
    t, points = simulated_feet(2.3, 1.6, rate_hz=240.0)
    rng = np.random.default_rng(4)
    noisy = points + rng.normal(scale=0.002, size=points.shape)  # 2 mm, an IMU/Kinect joint's wobble
    result = detect_contacts(noisy, t, floor_height_m=0.0, planted_height_m=points[0, :, 2])
    assert transitions(result.contacts[:, RIGHT_HEEL]) == 2
    for k in range(4):
        if k != RIGHT_HEEL:
            assert transitions(result.contacts[:, k]) == 0 and result.contacts[0, k], FOOT_CONTACTS[k]


def test_ground_truth_contacts_agree_with_detection_on_the_simulated_raise():
    # the simulation's own contacts use one 3 cm threshold from z = 0: the detector may lag them only
    # by its hysteresis, never flag a whole different phase
    m = generate_motion(duration_s=1.6, rate_hz=RATE_HZ, start_s=2.3)
    t, points = simulated_feet(2.3, 1.6)
    detected = detect_contacts(points, t, floor_height_m=0.0).contacts[:, RIGHT_HEEL]
    truth = m.contacts[:, RIGHT_HEEL]
    assert not truth.all() and not detected.all()
    assert np.mean(detected == truth) > 0.85


# ---- walking ------------------------------------------------------------------------------------
def walking_foot(rate_hz: float = 100.0, steps: int = 4, stance_s: float = 0.6, swing_s: float = 0.4,
                 stride_m: float = 0.6, clearance_m: float = 0.06):
    """A foot point that stands still for stance_s, then swings stride_m forward on a sine arc."""
    t_step = stance_s + swing_s
    t = np.arange(int(steps * t_step * rate_hz)) / rate_hz
    phase = t % t_step
    k = np.floor(t / t_step)
    u = np.clip((phase - stance_s) / swing_s, 0.0, 1.0)
    x = stride_m * (k + (u - np.sin(2 * np.pi * u) / (2 * np.pi)))  # smooth start and stop
    z = clearance_m * np.sin(np.pi * u) ** 2
    return t, np.stack([x, np.zeros_like(x), z], axis=-1), phase < stance_s


@pytest.mark.parametrize("floor", [0.0, None])
def test_walking_foot_is_in_contact_in_stance_and_free_in_swing(floor):
    t, foot, stance = walking_foot()
    points = np.repeat(foot[:, None], 4, axis=1)
    result = detect_contacts(points, t, floor_height_m=floor)
    assert np.allclose(result.reference_m, 0.0)  # the estimate finds the floor the foot stands on
    c = result.contacts[:, 0]
    # mid-stance and mid-swing frames are unambiguous
    phase = t % 1.0
    assert c[(phase > 0.15) & (phase < 0.5)].all()
    assert not c[(phase > 0.7) & (phase < 0.9)].any()
    assert transitions(c) == 2 * 4 - 1  # leaves and lands once per step (the last landing is past the end)
    assert np.mean(c == stance) > 0.85


def test_a_foot_sliding_fast_on_the_floor_is_not_in_contact():
    t = np.arange(100) / 100.0
    points = np.zeros((100, 4, 3))
    points[:, :, 0] = 1.0 * t[:, None]  # 1 m/s along the floor
    result = detect_contacts(points, t, floor_height_m=0.0)
    assert not result.contacts.any()
    assert np.allclose(result.speed_m_s, 1.0)


def test_given_floor_and_planted_heights_set_the_reference():
    t = np.arange(20) / 50.0
    points = np.zeros((20, 4, 3))
    points[:, :, 2] = 0.5 + np.array([0.08, 0.02, 0.08, 0.02])  # joints of a foot planted on a 0.5 m step
    result = detect_contacts(points, t, floor_height_m=0.5, planted_height_m=np.array([0.08, 0.02, 0.08, 0.02]))
    assert result.contacts.all() and not result.floor_estimated
    assert np.allclose(result.height_m, 0.0)
    lifted = detect_contacts(points, t, floor_height_m=0.4, planted_height_m=np.array([0.08, 0.02, 0.08, 0.02]))
    assert not lifted.contacts.any()  # 10 cm above where it would be planted


def test_motion_contacts_use_smpl_ankle_and_foot_joints_and_skeleton_planted_heights():
    skeleton = skeleton_from_height(1.75)
    planted = planted_heights(skeleton)
    # the ankle (heel) joint is above the ball-of-foot (toe) joint, both above the floor
    assert planted[0] > planted[1] > 0 and planted[2] > planted[3] > 0
    assert planted[0] == pytest.approx(planted[2]) and planted[0] < 0.15
    t = np.arange(30) / 30.0
    joints = np.zeros((30, 24, 3))
    joints[:, list(CONTACT_JOINTS), 2] = planted
    joints[15:, JOINT_INDEX["right_ankle"], 2] += 0.1  # the right heel lifts half way through
    motion = Motion(poses=np.zeros((30, 72)), trans=np.zeros((30, 3)), joints=joints, time=t)
    c = motion_contacts(motion, floor_height_m=0.0, skeleton=skeleton).contacts
    assert c[:, [0, 1, 3]].all()
    assert c[:15, RIGHT_HEEL].all() and not c[15:, RIGHT_HEEL].any()


@pytest.mark.parametrize("kwargs", [
    {"on_height_m": 0.05, "off_height_m": 0.03},
    {"on_speed_m_s": 0.5, "off_speed_m_s": 0.4},
    {"speed_window_s": 0.0},
    {"floor_percentile": 101.0},
    {"on_height_m": float("nan")},
])
def test_settings_out_of_range_are_refused(kwargs):
    with pytest.raises(UsageError):
        ContactSettings(**kwargs)


def test_points_of_the_wrong_shape_or_non_finite_are_refused():
    with pytest.raises(UsageError):
        detect_contacts(np.zeros((5, 3, 3)), np.arange(5.0))
    bad = np.zeros((5, 4, 3))
    bad[2, 1, 2] = np.nan
    with pytest.raises(UsageError):
        detect_contacts(bad, np.arange(5.0))


# ---- MVNX contacts ------------------------------------------------------------------------------
def fake_take(values: np.ndarray, configuration: str, definition):
    subject = SimpleNamespace(configuration=configuration, foot_contact_definition=definition)
    return SimpleNamespace(arrays={"foot_contacts": values}, file=SimpleNamespace(subject=subject, path="take.mvnx"))


def test_full_body_mvnx_contacts_are_reordered_by_their_definition():
    definition = (("RightFoot_Toe", 0), ("RightFoot_Heel", 1), ("LeftFoot_Toe", 2), ("LeftFoot_Heel", 3))
    values = np.array([[1, 0, 0, 0], [0, 0, 0, 1]], float)
    c = contacts_from_mvnx(fake_take(values, "FullBody", definition))
    # FOOT_CONTACTS order: left_heel, left_toe, right_heel, right_toe
    assert c.tolist() == [[False, False, False, True], [True, False, False, False]]


def test_mvnx_contact_definition_without_the_four_labels_is_an_input_error():
    with pytest.raises(InputError, match="take.mvnx"):
        contacts_from_mvnx(fake_take(np.ones((2, 4)), "FullBody", (("LeftFoot_Heel", 0),)))


def test_upper_body_take_constant_contacts_are_unknown_not_contact(real_data):
    from ingest.mvnx import load_mvnx

    take = load_mvnx(real_data / "xsens_upperbody_take.mvnx")
    assert take.file.subject.configuration == "UpperBody"
    assert np.all(take.arrays["foot_contacts"] == 1)  # what MVN writes without leg trackers
    assert contacts_from_mvnx(take) is None


def stepping_feet(seconds: float = 6.0, rate: float = 60.0):
    """Four foot points stepping in turn: 0.6 s planted on the floor, 0.4 s of swing 5 cm up at 1.5 m/s."""
    t = np.arange(int(seconds * rate)) / rate
    points = np.zeros((t.size, 4, 3))
    truth = np.zeros((t.size, 4), bool)
    for k in range(4):
        phase = (t + 0.5 * (k // 2)) % 1.0  # the left and the right foot half a cycle apart
        swing = phase >= 0.6
        progress = np.floor(t + 0.5 * (k // 2)) * 0.6 + np.where(swing, (phase - 0.6) / 0.4 * 0.6, 0.0)
        points[:, k, 0] = progress
        points[:, k, 1] = 0.1 * (k // 2)
        points[:, k, 2] = 0.08 * (k % 2 == 0) + np.where(swing, 0.05 * np.sin(np.pi * (phase - 0.6) / 0.4), 0.0)
        truth[:, k] = ~swing
    return t, points, truth


def test_the_online_contact_detector_agrees_with_the_offline_one_half_a_speed_window_late():
    from body.contacts import ContactSettings, OnlineContactDetector

    t, points, truth = stepping_feet()
    offline = detect_contacts(points, t).contacts
    detector = OnlineContactDetector()
    online = np.array([detector.update(time, p) for time, p in zip(t, points)])
    settle = t > 1.5  # the floor reference needs a few steps
    # two changes a second per point, each a few frames late: about 10% of frames differ, no more
    assert (online[settle] == offline[settle]).mean() > 0.85
    assert (online[settle] == truth[settle]).mean() > 0.85
    # each change comes at most half a speed window plus a frame after the offline one
    lag = ContactSettings().speed_window_s / 2 + 1 / 60
    for k in range(4):
        on_off = np.flatnonzero(np.diff(offline[settle, k].astype(int)) != 0)
        on_on = np.flatnonzero(np.diff(online[settle, k].astype(int)) != 0)
        for change in on_off:
            later = on_on[on_on >= change - 1]
            assert later.size and (later[0] - change) / 60 <= lag + 1e-9


def test_the_online_contact_detector_refuses_bad_shapes_and_keeps_state_on_a_nan_point():
    from body.contacts import OnlineContactDetector

    detector = OnlineContactDetector()
    with pytest.raises(UsageError, match=r"\(4, 3\)"):
        detector.update(0.0, np.zeros((3, 3)))
    t, points, _ = stepping_feet(2.0)
    for time, p in zip(t, points):
        state = detector.update(time, p)
    broken = points[-1].copy()
    broken[0] = np.nan
    after = detector.update(t[-1] + 1 / 60, broken)
    assert after[0] == state[0]

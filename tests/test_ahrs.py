"""devices.ahrs.OrientationFilter: tracks simulated ground truth, runs on x-io's real recording with
the period from its time column, and survives clock faults."""
from __future__ import annotations

import functools

import numpy as np
import pytest

from core.conventions import DEG, NS_PER_S, STANDARD_GRAVITY
from core.rotations import quat_angle_between, quat_conjugate, quat_rotate, quat_to_euler
from devices.ahrs import MAX_PERIOD_S, AhrsSettings, OrientationFilter
from sim.segment_motion import generate_motion

CONVERGED_AFTER_S = 4.0  # the Fusion start-up phase is 3 s; one more for the gain to settle
TRACKING_TOLERANCE_DEG = 5.0
STILL_GYRO_DPS = 2.0  # below this the x-io board is held still (its gyro noise is ~0.5 deg/s)
STILL_ACC_G = 0.02
TILT_TOLERANCE_DEG = 2.0
TILT_WORST_DEG = 6.0


def run_filter(times_s, gyro_rad_s, acc_m_s2, mag=None, settings=None):
    f = OrientationFilter(settings)
    out = np.empty((len(times_s), 4))
    for i, t in enumerate(times_s):
        out[i] = f.update(int(round(t * NS_PER_S)), gyro_rad_s[i], acc_m_s2[i], None if mag is None else mag[i])
    return f, out


class PeriodRecorder:
    """Stands in for the imufusion.Ahrs inside a filter and records the sample periods it is given."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.periods: list[float] = []

    def set_sample_period(self, period: float) -> None:
        self.periods.append(period)
        self.inner.set_sample_period(period)

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.fixture(scope="module")
def motion():
    return generate_motion(10.0, 100.0)


@pytest.mark.parametrize("segment", ["Pelvis", "RightForeArm", "LeftLowerLeg", "Head"])
def test_filter_tracks_simulated_segment_orientation_after_convergence(motion, segment):
    s = motion.segment_index(segment)
    f, q = run_filter(motion.time_s, motion.rate_of_turn[:, s], motion.acceleration[:, s], motion.magnetic_field[:, s])
    error_deg = quat_angle_between(q, motion.quaternion[:, s]) / DEG
    assert error_deg[motion.time_s >= CONVERGED_AFTER_S].max() < TRACKING_TOLERANCE_DEG
    assert not f.initialising
    assert f.clock_faults == 0


def test_filter_without_magnetometer_tracks_tilt_of_simulated_segment(motion):
    s = motion.segment_index("LeftLowerLeg")
    _, q = run_filter(motion.time_s, motion.rate_of_turn[:, s], motion.acceleration[:, s])
    # without a magnetometer the heading is free: compare where each puts the world's up axis
    up = np.array([0.0, 0.0, 1.0])
    up_est = quat_rotate(quat_conjugate(q), up)
    up_true = quat_rotate(quat_conjugate(motion.quaternion[:, s]), up)
    angle_deg = np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, axis=-1), -1.0, 1.0)))
    assert angle_deg[motion.time_s >= CONVERGED_AFTER_S].max() < TRACKING_TOLERANCE_DEG


def test_filter_integrates_at_the_device_rate_not_the_nominal_one():
    # a 50 Hz device turning about the vertical at a constant rate, the filter's nominal rate left
    # at 100 Hz, no magnetometer (nothing corrects heading; Fusion holds it at 0 while starting up,
    # for 3 s * the nominal rate in samples: 6 s here):
    # after start-up the heading grows per sample by the rate times the device clock's step
    rate_rad_s, device_hz, start, n = 0.2, 50.0, 350, 500
    f = OrientationFilter(AhrsSettings(nominal_rate_hz=100.0))
    yaw = []
    for i in range(n):
        q = f.update(int(i * NS_PER_S / device_hz), np.array([0.0, 0.0, rate_rad_s]),
                     np.array([0.0, 0.0, STANDARD_GRAVITY]))
        yaw.append(quat_to_euler("ZYX", q)[0])
    assert not f.initialising
    per_step = np.polyfit(np.arange(start, n), np.unwrap(yaw)[start:], 1)[0]
    assert per_step == pytest.approx(rate_rad_s / device_hz, rel=1e-3)  # not rate / nominal rate


@functools.lru_cache(maxsize=1)
def _ximu_table(path: str):
    table = np.loadtxt(path, delimiter=",", skiprows=1)
    return table[:, 0], table[:, 1:4], table[:, 4:7], table[:, 7:10]  # s, deg/s, g, uT


@functools.lru_cache(maxsize=1)
def _ximu_filtered(path: str):
    t, gyro_dps, acc_g, mag_ut = _ximu_table(path)
    f = OrientationFilter()
    f._ahrs = PeriodRecorder(f._ahrs)  # observe what the wrapper hands to Fusion
    q = np.empty((len(t), 4))
    for i in range(len(t)):
        q[i] = f.update(int(round(t[i] * NS_PER_S)), gyro_dps[i] * DEG, acc_g[i] * STANDARD_GRAVITY, mag_ut[i])
    return f, q


@pytest.fixture
def ximu(real_data):
    return _ximu_table(str(real_data / "ximu_sensor_data.csv"))


@pytest.fixture
def ximu_run(real_data):
    return _ximu_filtered(str(real_data / "ximu_sensor_data.csv"))


def test_real_recording_period_follows_the_file_time_column(ximu, ximu_run):
    t = ximu[0]
    f, _ = ximu_run
    periods = np.array(f._ahrs.periods)
    assert len(periods) == len(t)
    assert periods[0] == pytest.approx(1.0 / f.settings.nominal_rate_hz)  # nothing to difference yet
    steps = np.diff(t)
    assert steps.max() - steps.min() > 0.01  # the file's sample period really varies (7.6-30 ms)
    np.testing.assert_allclose(periods[1:], steps, atol=1e-9)
    assert f.clock_faults == 0


def test_real_recording_gives_finite_unit_quaternions(ximu_run):
    _, q = ximu_run
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)


def test_real_recording_roll_pitch_match_accelerometer_tilt_while_still(ximu, ximu_run):
    t, gyro_dps, acc_g, _ = ximu
    _, q = ximu_run
    # still: no rotation and no linear acceleration (|a| = 1 g), for the whole last second
    still = (np.linalg.norm(gyro_dps, axis=1) < STILL_GYRO_DPS) & (np.abs(np.linalg.norm(acc_g, axis=1) - 1.0) < STILL_ACC_G)
    window = 100
    run = np.convolve(still.astype(float), np.ones(window), mode="full")[: len(still)] >= window
    chosen = run & (t >= CONVERGED_AFTER_S)
    assert chosen.sum() > 1000  # the recording has long still phases (0-10 s, ~105-135 s)
    ax, ay, az = acc_g[chosen].T
    roll_acc = np.arctan2(ay, az)
    pitch_acc = np.arctan2(-ax, np.hypot(ay, az))
    _, pitch, roll = quat_to_euler("ZYX", q[chosen]).T
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    for error in (np.abs(wrap(roll - roll_acc)) / DEG, np.abs(wrap(pitch - pitch_acc)) / DEG):
        assert np.percentile(error, 99) < TILT_TOLERANCE_DEG  # accelerometer noise is ~1 deg
        assert error.max() < TILT_WORST_DEG  # Fusion's gain-0.5 correction lags a settling hand


def test_clock_jump_counts_a_fault_and_keeps_the_orientation():
    m = generate_motion(6.0, 100.0)
    s = m.segment_index("Pelvis")
    times = m.time_s.copy()
    jump_at = 450
    times[jump_at:] += 2 * MAX_PERIOD_S + 10.0  # the device clock leaps forward
    f = OrientationFilter()
    q = np.empty((len(times), 4))
    for i, t in enumerate(times):
        q[i] = f.update(int(round(t * NS_PER_S)), m.rate_of_turn[i, s], m.acceleration[i, s], m.magnetic_field[i, s])
        if i == jump_at - 1:
            assert f.clock_faults == 0
    assert f.clock_faults == 1
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    # the step across the jump used the nominal period, so the estimate did not lurch
    assert quat_angle_between(q[jump_at], q[jump_at - 1]) / DEG < 2.0
    error_deg = quat_angle_between(q, m.quaternion[:, s]) / DEG
    assert error_deg[int(CONVERGED_AFTER_S * 100):].max() < TRACKING_TOLERANCE_DEG


def test_clock_going_backwards_or_stalling_counts_faults_and_stays_finite():
    f = OrientationFilter()
    gyro = np.array([0.1, -0.2, 0.3])
    acc = np.array([0.0, 0.0, STANDARD_GRAVITY])
    times_ns = [0, 10_000_000, 20_000_000, 5_000_000, 5_000_000, 15_000_000]  # back, stall, on
    q = np.array([f.update(t, gyro, acc) for t in times_ns])
    assert f.clock_faults == 2  # the backwards step and the zero step
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)


def test_reset_keeps_settings_and_restarts_the_clock():
    settings = AhrsSettings(gain=1.0, nominal_rate_hz=50.0)
    f = OrientationFilter(settings)
    f.update(0, np.zeros(3), np.array([0.0, 0.0, STANDARD_GRAVITY]))
    f.update(20_000_000, np.zeros(3), np.array([0.0, 0.0, STANDARD_GRAVITY]))
    f.reset()
    assert f.settings is settings
    assert f.initialising
    assert f.period_s(123_000_000) == pytest.approx(1.0 / 50.0)  # first sample after reset: nominal


def test_filter_learns_the_sample_rate_from_the_device_clock_not_the_nominal_setting():
    from devices.ahrs import OrientationFilter
    from sim.segment_motion import generate_motion

    motion = generate_motion(2.0, 50.0)
    f = OrientationFilter()  # nominal 100 Hz
    for i, t in enumerate(motion.time_s):
        f.update(int(round(t * 1e9)), motion.rate_of_turn[i, 9], motion.acceleration[i, 9])
    assert abs(f.rate_hz - 50.0) < 0.5
    f.reset()
    assert f.rate_hz == f.settings.nominal_rate_hz

"""Orientation from raw inertial data (gyroscope, accelerometer, optional magnetometer).

Wraps imufusion (the x-io Fusion AHRS) in the ENU convention, i.e. our Z-up world. The sample
period is taken from the device clock of each sample, never assumed: a device that drops samples
or runs at another rate than its nominal one still integrates correctly.
"""
from __future__ import annotations

from dataclasses import dataclass

import imufusion
import numpy as np

from core.conventions import DEG, NS_PER_S, STANDARD_GRAVITY

# Outside these the step is a clock fault (a jump or a stall), not a sample period: the filter then
# integrates over the nominal period instead and counts the step as a clock fault.
MIN_PERIOD_S = 1e-4
MAX_PERIOD_S = 0.5
# imufusion counts its start-up ramp and rejection time-outs in samples at its configured rate, so
# the rate is learnt from the device clock: the median of the first steps, re-learnt whenever the
# median of a later window differs from the configured rate by more than RATE_TOLERANCE.
RATE_WINDOW = 16
RATE_TOLERANCE = 0.1

# the Sample extras key a codec sets on samples oriented by a filter that is still converging
INITIALISING_EXTRA = "ahrs_initialising"


@dataclass(frozen=True)
class AhrsSettings:
    """Fusion settings; the defaults are x-io's recommended ones for a body-worn IMU."""

    gain: float = 0.5
    gyro_range_dps: float = 2000.0
    acceleration_rejection_deg: float = 10.0
    magnetic_rejection_deg: float = 10.0
    rejection_timeout_s: float = 5.0
    nominal_rate_hz: float = 100.0  # until the rate is learnt from the device clock, and across clock faults


class OrientationFilter:
    """Feeds (device time, gyro, accel[, mag]) and returns orientations (w, x, y, z) in the world.

    Units in: rate of turn rad/s, acceleration m/s^2 (with gravity), magnetic field any unit.
    Flags: ``initialising`` while the filter converges after start or reset, ``clock_faults``.
    """

    def __init__(self, settings: AhrsSettings | None = None) -> None:
        self.settings = settings or AhrsSettings()
        self.clock_faults = 0
        self._ahrs = imufusion.Ahrs()
        self._last_time_ns: int | None = None
        self._steps: list[float] = []
        self.rate_hz = self.settings.nominal_rate_hz
        self.reset()

    def reset(self) -> None:
        """Restart the filter (keeps the settings; the rate is learnt again)."""
        self.rate_hz = self.settings.nominal_rate_hz
        self._apply_settings()
        self._ahrs.restart()
        self._last_time_ns = None
        self._steps = []

    def _apply_settings(self) -> None:
        s = self.settings
        fusion_settings = imufusion.AhrsSettings()
        fusion_settings.convention = imufusion.CONVENTION_ENU
        fusion_settings.gain = s.gain
        fusion_settings.gyroscope_range = s.gyro_range_dps
        fusion_settings.acceleration_rejection = s.acceleration_rejection_deg
        fusion_settings.magnetic_rejection = s.magnetic_rejection_deg
        fusion_settings.rejection_timeout = s.rejection_timeout_s
        fusion_settings.sample_rate = self.rate_hz
        self._ahrs.set_settings(fusion_settings)

    @property
    def initialising(self) -> bool:
        return bool(self._ahrs.get_flags().startup)

    def _learn_rate(self, step_s: float) -> None:
        self._steps.append(step_s)
        if len(self._steps) < RATE_WINDOW:
            return
        rate = 1.0 / float(np.median(self._steps))
        self._steps = []
        if abs(rate - self.rate_hz) > RATE_TOLERANCE * self.rate_hz:
            self.rate_hz = rate
            self._apply_settings()

    def period_s(self, device_time_ns: int) -> float:
        """The step since the previous sample from the device clock, or the nominal period."""
        nominal = 1.0 / self.rate_hz
        if self._last_time_ns is None:
            self._last_time_ns = device_time_ns
            return nominal
        step = (device_time_ns - self._last_time_ns) / NS_PER_S
        self._last_time_ns = device_time_ns
        if not MIN_PERIOD_S <= step <= MAX_PERIOD_S:
            self.clock_faults += 1
            return nominal
        self._learn_rate(step)
        return step

    def update(self, device_time_ns: int, rate_of_turn: np.ndarray, acceleration: np.ndarray,
               magnetic_field: np.ndarray | None = None) -> np.ndarray:
        """One step; returns the (4,) orientation (w, x, y, z) of the sensor in the world."""
        self._ahrs.set_sample_period(self.period_s(device_time_ns))
        gyro_dps = np.asarray(rate_of_turn, dtype=np.float64) / DEG
        accel_g = np.asarray(acceleration, dtype=np.float64) / STANDARD_GRAVITY
        if magnetic_field is None:
            self._ahrs.update_no_magnetometer(gyro_dps, accel_g)
        else:
            self._ahrs.update(gyro_dps, accel_g, np.asarray(magnetic_field, dtype=np.float64))
        return np.array(self._ahrs.get_quaternion(), dtype=np.float64)

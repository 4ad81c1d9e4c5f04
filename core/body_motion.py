"""Segment motion and the ideal signals of a sensor on each segment: what a codec's encoder is given.

Every device codec can turn a BodyMotion into the bytes its device would send (``encode_motion``);
the project's shipped streams are made that way from sim.segment_motion's procedural body. The type
lives here, below both, so that the codecs need not know where a motion comes from.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from core.errors import UsageError

# (duration_s, rate_hz, start_s) -> the same motion sampled anew
Evaluator = Callable[[float, float, float], "BodyMotion"]


@dataclass(frozen=True)
class BodyMotion:
    """Ground-truth segment motion and the ideal sensor signals of a sensor on each segment.

    Shapes: T frames, S segments. World Z up; quaternions (w, x, y, z); sensor frame = segment frame.
    rest_origins: (S, 3) m, each segment's origin with every orientation the identity (the T-pose),
    the body's own dimensions (MVN streams them in its scale packets); None where unknown.
    evaluate: how to sample the same motion at another rate exactly (a procedural motion is
    evaluated anew); None where the motion is only known at its own frames.
    """

    time_s: np.ndarray  # (T,)
    segments: tuple[str, ...]  # (S,)
    quaternion: np.ndarray  # (T, S, 4) segment orientation in the world
    position: np.ndarray  # (T, S, 3) m, segment origin in the world
    velocity: np.ndarray  # (T, S, 3) m/s world
    free_acceleration: np.ndarray  # (T, S, 3) m/s^2 world, gravity removed
    angular_velocity: np.ndarray  # (T, S, 3) rad/s world
    angular_acceleration: np.ndarray  # (T, S, 3) rad/s^2 world
    acceleration: np.ndarray  # (T, S, 3) m/s^2 sensor frame, with gravity (accelerometer)
    rate_of_turn: np.ndarray  # (T, S, 3) rad/s sensor frame (gyroscope)
    magnetic_field: np.ndarray  # (T, S, 3) sensor frame, normalised units
    contacts: np.ndarray  # (T, 4) bool, core.conventions.FOOT_CONTACTS order
    rest_origins: np.ndarray | None = None
    evaluate: Evaluator | None = field(default=None, compare=False, repr=False)

    @property
    def rate_hz(self) -> float:
        return float(1.0 / np.median(np.diff(self.time_s)))

    def segment_index(self, name: str) -> int:
        return self.segments.index(name)

    def at_rate(self, rate_hz: float) -> "BodyMotion":
        """The same motion at ``rate_hz`` over the same span (itself when the rate is its own)."""
        if abs(rate_hz - self.rate_hz) <= 1e-6 * rate_hz:
            return self
        if self.evaluate is None:
            raise UsageError(f"this motion is known at {self.rate_hz:g} Hz only; give it at {rate_hz:g} Hz")
        duration = float(self.time_s[-1] - self.time_s[0]) + 1.0 / self.rate_hz
        return self.evaluate(duration, rate_hz, float(self.time_s[0]))

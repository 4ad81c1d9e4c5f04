"""Bosch / CEVA (Hillcrest) BNO08x in UART-RVC ("robot vacuum cleaner") mode: a one-way 100 Hz stream.

Source: BNO080 datasheet 1000-3927 (Hillcrest, October 2017), section 1.3.5.2 "UART-RVC protocol".

Frame, 19 bytes: ``AA AA``, u8 index (counts 0-255 per report), int16 LE yaw, pitch, roll in
0.01 deg, int16 LE acceleration x, y, z in mg (gravity included), three bytes the 2017 datasheet
calls reserved (zero) and later BNO08x material names motion intent (MI), motion request (MR) and
reserved, then the checksum: the sum of the 16 bytes from index through the reserved bytes, mod 256.

Angles: yaw about Z "since reset" (range +-180 deg), pitch about Y (+-90 deg), roll about X
(+-180 deg), "applied in the order yaw, pitch then roll": R = Rz(yaw) Ry(pitch) Rx(roll) on the
board's right-handed axes. The reference frame is Z up (gravity) with a heading that is whatever
the board faced at reset (RVC uses no magnetometer for yaw), taken as our Z-up world as is.
Sources disagree on whether the second and third words are (pitch, roll) or (roll, pitch): the
option ``angle_order`` picks; the default is the datasheet's text, "ypr". Note that the
datasheet's own worked example (pitch -1.10, roll 20.85, acceleration -371, -20, 977 mg) shows the
20.85 deg tilt on the X accelerometer, which only the "yrp" reading explains.

The board has no clock: device time is the unwrapped index at the fixed 100 Hz rate, so it starts
at index * 10 ms of the first frame and stays on the board's own timeline across lost frames.

A frame repeating the last index is a duplicate, one with an older index (by less than half the
256 range) stale: neither is emitted, both are counted in ``duplicates`` / ``stale`` beside
``gaps``. Three stale frames in a row that count on from each other are an index that started again
(the board was reset): error "counter_restart", and the counter goes on from the last one emitted.
"""
from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np

from core.body_motion import BodyMotion
from core.conventions import DEG, FRAME_TO_WORLD, NS_PER_S, STANDARD_GRAVITY
from core.errors import UsageError
from core.rotations import matrix_to_quat, quat_from_zyx_euler, quat_multiply, quat_to_euler
from core.samples import DeviceMessage, Sample
from devices.base import COUNTER_RESTART_RUN, Decoded, DecoderBase, FixedFrameScanner, SequenceTracker

KIND = "bno08x-rvc"
DEFAULT_BAUD = 115200  # UART-RVC runs at 115200 8N1 (datasheet 1.3.5)
USB_IDS: tuple[tuple[int, int, str], ...] = ()  # a bare UART: whichever USB-serial bridge the user wires

HEADER = b"\xaa\xaa"
FRAME_LEN = 19
CHECKED = slice(2, 18)  # index through the reserved bytes
BODY = struct.Struct("<B6h3B")  # index, three angles, three accelerations, MI, MR, reserved
RVC_RATE_HZ = 100.0  # fixed in RVC mode (datasheet: "transmits the following data at a rate of 100Hz")
INDEX_MODULUS = 256
ANGLE_RAD_PER_COUNT = 0.01 * DEG
ACC_M_S2_PER_COUNT = 0.001 * STANDARD_GRAVITY
# Datasheet ranges of the angles, in counts; a frame outside them is corrupt even if its sum matches.
YAW_LIMIT = 18000
PITCH_LIMIT = 9000
ROLL_LIMIT = 18000
ANGLE_ORDERS = ("ypr", "yrp")

REFERENCE_TO_WORLD_Q = matrix_to_quat(FRAME_TO_WORLD["ENU"])  # Z-up reference: the world as is
# q_world = REFERENCE_TO_WORLD_Q * q as one 4x4 product (column j = the product with basis vector j).
REFERENCE_TO_WORLD_LEFT = quat_multiply(REFERENCE_TO_WORLD_Q, np.eye(4)).T


def checksum(body: bytes) -> int:
    return sum(body) & 0xFF


def _counts(value: float, per_count: float) -> int:
    """Physical value -> int16 count, clipped at the int16 range (no wrap)."""
    return int(np.clip(round(value / per_count), -32768, 32767))


def encode_frame(index: int, yaw_rad: float, pitch_rad: float, roll_rad: float, acceleration_m_s2: Any, *,
                 angle_order: str = "ypr", motion_intent: int = 0, motion_request: int = 0) -> bytes:
    """One 19-byte RVC frame; the angles are written in ``angle_order``."""
    if angle_order not in ANGLE_ORDERS:
        raise UsageError(f"angle_order must be one of {ANGLE_ORDERS}, not {angle_order!r}")
    yaw = _counts(yaw_rad, ANGLE_RAD_PER_COUNT)
    pitch = _counts(pitch_rad, ANGLE_RAD_PER_COUNT)
    roll = _counts(roll_rad, ANGLE_RAD_PER_COUNT)
    second, third = (pitch, roll) if angle_order == "ypr" else (roll, pitch)
    acc = [_counts(a, ACC_M_S2_PER_COUNT) for a in acceleration_m_s2]
    body = BODY.pack(index & 0xFF, yaw, second, third, *acc, motion_intent, motion_request, 0)
    return HEADER + body + bytes((checksum(body),))


class Decoder(DecoderBase):
    """Sans-I/O RVC decoder: serial bytes in, one Sample per frame out.

    Options: angle_order ("ypr" per the datasheet text, or "yrp"); rate_hz, the frame rate used for
    device time (fixed at 100 Hz by the board; change it only for a modified firmware).
    """

    KIND = KIND
    FRAMING = "stream"

    def __init__(self, *, device_id: str = "", angle_order: str = "ypr", rate_hz: float = RVC_RATE_HZ) -> None:
        if angle_order not in ANGLE_ORDERS:
            raise UsageError(f"angle_order must be one of {ANGLE_ORDERS}, not {angle_order!r}")
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
            raise UsageError(f"rate_hz must be a positive number, not {rate_hz!r}")
        super().__init__(device_id=device_id)
        self.angle_order = angle_order
        self.period_ns = NS_PER_S / float(rate_hz)
        self.tracker = SequenceTracker(modulus=INDEX_MODULUS, restart_after=COUNTER_RESTART_RUN, errors=self.errors,
                                       label=f"{KIND} {device_id}".rstrip())
        self._scanner = FixedFrameScanner(
            HEADER, FRAME_LEN, self.errors,
            valid=lambda frame: checksum(frame[CHECKED.start:CHECKED.stop]) == frame[FRAME_LEN - 1],
            describe=lambda frame: f"index {frame[2]}")
        self._pitch_second = angle_order == "ypr"

    def on_connect(self) -> None:
        """RVC is transmit-only: the board streams once powered with PS0 high; nothing to send."""

    @property
    def skipped_bytes(self) -> int:
        return self._scanner.skipped_bytes

    def feed(self, data: bytes) -> list[Decoded]:
        out: list[Decoded] = []
        for frame in self._scanner.feed(data):
            sample = self._frame(BODY.unpack_from(frame, 2))
            if sample is not None:
                out.append(sample)
        return out

    def finish(self) -> list[Decoded]:
        self._scanner.finish()
        return []

    def _frame(self, fields: tuple) -> Sample | None:
        index, yaw, second, third, ax, ay, az, intent, request, _reserved = fields
        pitch, roll = (second, third) if self._pitch_second else (third, second)
        if abs(yaw) > YAW_LIMIT or abs(pitch) > PITCH_LIMIT or abs(roll) > ROLL_LIMIT:
            self.errors.count("out_of_range", f"yaw {yaw} pitch {pitch} roll {roll}")
            return None
        counter = self.tracker.observe(index)
        if counter is None:
            return None  # a repeated or stale index: counted (and logged) by the tracker
        yaw_r, pitch_r, roll_r = yaw * ANGLE_RAD_PER_COUNT, pitch * ANGLE_RAD_PER_COUNT, roll * ANGLE_RAD_PER_COUNT
        # finite by construction (int16 angles) and unit up to rounding: renormalise, no validity test
        quat = REFERENCE_TO_WORLD_LEFT @ quat_from_zyx_euler(yaw_r, pitch_r, roll_r)
        quat /= math.sqrt(float(quat @ quat))
        return Sample(
            KIND, self.device_id, counter, int(round(counter * self.period_ns)), ("imu",), message="rvc",
            quaternion=quat, acceleration=np.array((ax, ay, az), dtype=np.float64) * ACC_M_S2_PER_COUNT,
            extras={"euler_angles": [roll_r, pitch_r, yaw_r], "motion_intent": intent, "motion_request": request},
        )


def to_json(item: Decoded) -> dict:
    """One line of `cli.py decode`: t (s), seq (unwrapped index), quaternion, acceleration, euler_angles."""
    t = None if item.device_time_ns is None else item.device_time_ns / NS_PER_S
    if isinstance(item, DeviceMessage):
        return {"t": t, "seq": item.counter, "message": item.message, **dict(item.content)}
    out: dict[str, Any] = {"t": t, "seq": item.counter, "message": item.message}
    for name, array in item.fields().items():
        out[name] = [float(v) for v in array.ravel()]
    for name, value in item.extras.items():
        out[name] = [float(v) for v in value] if isinstance(value, (list, tuple)) else value
    return out


def encode_motion(motion: BodyMotion, *, segment: str = "LeftLowerLeg", rate_hz: float = RVC_RATE_HZ,
                  angle_order: str = "ypr") -> list[tuple[int, bytes]]:
    """The board's stream for a sensor on ``segment``: one frame per unit, index from 0.

    Yaw is written relative to the world X axis (as if the board was reset facing it).
    """
    if not rate_hz > 0:
        raise UsageError(f"rate_hz must be positive, not {rate_hz}")
    if abs(motion.rate_hz - rate_hz) > 1e-6 * rate_hz:
        motion = motion.at_rate(rate_hz)
    s = motion.segment_index(segment)
    ypr = quat_to_euler("ZYX", motion.quaternion[:, s])
    acc = motion.acceleration[:, s]
    t0 = motion.time_s[0]
    return [
        (int(round((t - t0) * NS_PER_S)),
         encode_frame(i, ypr[i, 0], ypr[i, 1], ypr[i, 2], acc[i], angle_order=angle_order))
        for i, t in enumerate(motion.time_s)
    ]

"""WitMotion inertial boards (WT901, WT61, HWT905 ...) over serial: the "WIT standard protocol".

Sources: WitMotion datasheets WT901 v20-0702, WT901SDCL v20-0605, HWT905-TTL v20-0707 and the
"WIT Standard Communication Protocol" register map (register numbers, rate and baud codes).

Wire format: 11-byte packets ``55 type d0 .. d7 sum``; the data are four little-endian int16 words
(int32 or bytes for a few types) and ``sum`` is the low byte of the sum of bytes 0-9. The board
sends one packet per enabled type per output cycle, in ascending type order.

Cycle rule (how packets become one Sample): a cycle ends
  1. when its packet types equal the previous complete cycle's types in the same order (the board
     sends a fixed set every cycle, so the last one closes it without waiting), or
  2. when a packet type repeats within the open cycle, or a 0x50 time packet arrives (time leads
     the cycle). A cycle closed this way that lacks types of the learnt cycle counts
     "incomplete_cycle" (a packet was lost) and is emitted with what it has; the same smaller set
     twice in a row is taken as a new output configuration.

Frame: the board's axes as printed on it, right-handed, Z up out of the top face. The attitude
reference is WitMotion's "north-east-sky" (east, north, up) frame, i.e. our ENU world: yaw 0 means
the board's Y axis points north (X east); in 6-axis mode yaw is relative to the power-up heading.
Euler angles are roll about X, pitch about Y, yaw about Z, applied in Z-Y-X order (intrinsic:
R = Rz(yaw) Ry(pitch) Rx(roll)). The 0x59 quaternion (q0..q3 = w, x, y, z) uses the same frames.

Units in: acceleration counts of 16 g / 32768, angular rate 2000 deg/s / 32768, angle 180 deg / 32768,
quaternion 1 / 32768, temperature 0.01 degC, magnetic field in the board's counts (mG per the WT901
datasheets). Out: SI (m/s^2, rad/s, rad, Pa, m, m/s); the magnetic field stays in board counts.
"""
from __future__ import annotations

import math
import struct
from datetime import datetime, timezone
from enum import IntEnum
from typing import Any, Iterable

import numpy as np

from core.body_motion import BodyMotion
from core.conventions import DEG, FRAME_TO_WORLD, NS_PER_S, STANDARD_GRAVITY
from core.errors import UsageError
from core.rotations import matrix_to_quat, quat_from_zyx_euler, quat_multiply, quat_to_euler, quat_valid
from core.samples import DeviceMessage, Sample
from devices.ahrs import INITIALISING_EXTRA, OrientationFilter
from devices.base import COUNTER_RESTART_RUN, Decoded, DecoderBase, FixedFrameScanner, SequenceTracker

KIND = "witmotion"
DEFAULT_BAUD = 9600  # bare boards (WT901 datasheet default); enclosed / USB units ship at 115200
ENCLOSED_BAUD = 115200  # WT901C, HWT905 with USB-serial cable: factory setting
# WitMotion ships its USB units with these USB-serial bridges; the ids are the bridges' own.
USB_IDS: tuple[tuple[int, int, str], ...] = (
    (0x1A86, 0x7523, "WitMotion (CH340)"),
    (0x10C4, 0xEA60, "WitMotion (CP210x)"),
)

HEADER = 0x55
PACKET_LEN = 11  # header, type, 8 data bytes, checksum
DEFAULT_RATE_HZ = 10.0  # RRATE factory value 0x06 = 10 Hz (WT901 / HWT905 datasheets)
BITS_PER_BYTE_ON_WIRE = 10  # 8N1: start bit, 8 data bits, stop bit


class PacketType(IntEnum):
    TIME = 0x50
    ACCELERATION = 0x51
    ANGULAR_RATE = 0x52
    ANGLE = 0x53
    MAGNETIC = 0x54
    PORT_STATUS = 0x55
    PRESSURE = 0x56
    GPS_POSITION = 0x57
    GPS_MOTION = 0x58
    QUATERNION = 0x59
    GPS_ACCURACY = 0x5A
    REGISTER_VALUES = 0x5F  # reply to a read-register command: four consecutive registers


# ---- scales (WitMotion datasheets, "calculated formula" of each packet) --------------------------
ACC_M_S2_PER_COUNT = 16.0 / 32768.0 * STANDARD_GRAVITY
GYRO_RAD_S_PER_COUNT = 2000.0 / 32768.0 * DEG
ANGLE_RAD_PER_COUNT = 180.0 / 32768.0 * DEG
QUAT_PER_COUNT = 1.0 / 32768.0
CENTI = 0.01  # temperature (degC), voltage (V), altitude (cm -> m), heading (0.01 deg), DOP
GPS_HEIGHT_M_PER_COUNT = 0.1
GPS_SPEED_M_S_PER_COUNT = 0.001 / 3.6  # the board sends 0.001 km/h
NMEA_DEGREE_FACTOR = 10_000_000  # 0x57: ddmm.mmmmm as an integer: degrees * 1e7 + minutes * 1e5
NMEA_MINUTE_FACTOR = 100_000
MILLIGAUSS_PER_UNIT_FIELD = 500.0  # Earth's field, ~50 uT = 500 mG, for the simulated board

# ---- layouts as data ---------------------------------------------------------------------------
WORDS = struct.Struct("<4h")
UWORDS = struct.Struct("<4H")
TIME = struct.Struct("<6BH")  # YY MM DD hh mm ss, ms (u16)
TWO_INT32 = struct.Struct("<2i")  # 0x56 pressure Pa, altitude cm; 0x57 longitude, latitude
GPS_MOTION = struct.Struct("<hhi")  # height 0.1 m, heading 0.01 deg, ground speed 0.001 km/h
LAYOUTS: dict[int, struct.Struct] = {
    PacketType.TIME: TIME,
    PacketType.ACCELERATION: WORDS,
    PacketType.ANGULAR_RATE: WORDS,
    PacketType.ANGLE: WORDS,
    PacketType.MAGNETIC: WORDS,
    PacketType.PORT_STATUS: UWORDS,
    PacketType.PRESSURE: TWO_INT32,
    PacketType.GPS_POSITION: TWO_INT32,
    PacketType.GPS_MOTION: GPS_MOTION,
    PacketType.QUATERNION: WORDS,
    PacketType.GPS_ACCURACY: UWORDS,
    PacketType.REGISTER_VALUES: UWORDS,
}
MEASUREMENT_TYPES = frozenset(LAYOUTS) - {PacketType.REGISTER_VALUES}
# What the fourth word of 0x52 carries differs by model: supply voltage (WT901) or temperature (HWT905).
GYRO_WORD_MEANINGS = ("voltage", "temperature", "none")

# The attitude reference ("north-east-sky") as a rotation into our world: the identity, stated via
# the shared table so that a change of world convention reaches this codec too.
REFERENCE_TO_WORLD_Q = matrix_to_quat(FRAME_TO_WORLD["ENU"])
# q_world = REFERENCE_TO_WORLD_Q * q as one 4x4 product (column j = the product with basis vector j),
# so the hot path pays a matrix-vector product instead of a batched quaternion product.
REFERENCE_TO_WORLD_LEFT = quat_multiply(REFERENCE_TO_WORLD_Q, np.eye(4)).T

# ---- registers (WIT standard protocol register map) ---------------------------------------------
class Register(IntEnum):
    SAVE = 0x00  # 0 = save to flash, 1 = restore factory settings, 0xFF = restart
    CALSW = 0x01  # calibration mode
    RSW = 0x02  # output content: bit (type - 0x50) enables that packet
    RRATE = 0x03  # output rate code
    BAUD = 0x04  # baud rate code
    READADDR = 0x27  # read four registers starting at the value written
    KEY = 0x69  # unlock: writes are refused unless 0xB588 was written here within 10 s


UNLOCK_KEY = 0xB588
SAVE_TO_FLASH = 0x0000
RESTORE_FACTORY = 0x0001
CAL_NORMAL = 0x0000  # CALSW: leave calibration mode
CAL_ACCELEROMETER = 0x0001  # CALSW: accelerometer zero-offset calibration (board level and still)
CAL_MAGNETOMETER = 0x0007  # CALSW: magnetometer spherical-fit calibration
RATE_CODES: dict[float, int] = {
    0.2: 0x01, 0.5: 0x02, 1.0: 0x03, 2.0: 0x04, 5.0: 0x05, 10.0: 0x06, 20.0: 0x07,
    50.0: 0x08, 100.0: 0x09, 125.0: 0x0A, 200.0: 0x0B,
}
RATE_SINGLE = 0x0C  # one cycle on request
RATE_OFF = 0x0D  # no output
BAUD_CODES: dict[int, int] = {
    4800: 0x01, 9600: 0x02, 19200: 0x03, 38400: 0x04, 57600: 0x05,
    115200: 0x06, 230400: 0x07, 460800: 0x08, 921600: 0x09,
}
COMMAND_PREFIX = b"\xff\xaa"


# ---- commands ------------------------------------------------------------------------------------
def encode_write(register: int, value: int) -> bytes:
    """``FF AA reg dataL dataH``: write a 16-bit register."""
    if not 0 <= register <= 0xFF or not 0 <= value <= 0xFFFF:
        raise UsageError(f"register 0x{register:X} / value 0x{value:X} out of range")
    return COMMAND_PREFIX + bytes((register, value & 0xFF, value >> 8))


def encode_unlock() -> bytes:
    return encode_write(Register.KEY, UNLOCK_KEY)


def encode_save() -> bytes:
    return encode_write(Register.SAVE, SAVE_TO_FLASH)


def encode_restore_factory() -> bytes:
    return encode_write(Register.SAVE, RESTORE_FACTORY)


def encode_set_rate(rate_hz: float) -> bytes:
    code = RATE_CODES.get(float(rate_hz))
    if code is None:
        raise UsageError(f"WitMotion rates are {sorted(RATE_CODES)} Hz, not {rate_hz}")
    return encode_write(Register.RRATE, code)


def encode_set_baud(baud: int) -> bytes:
    code = BAUD_CODES.get(int(baud))
    if code is None:
        raise UsageError(f"WitMotion baud rates are {sorted(BAUD_CODES)}, not {baud}")
    return encode_write(Register.BAUD, code)


def encode_set_output(types: Iterable[int]) -> bytes:
    mask = 0
    for ptype in types:
        if ptype not in MEASUREMENT_TYPES:
            raise UsageError(f"0x{ptype:X} is not a WitMotion output packet type")
        mask |= 1 << (ptype - PacketType.TIME)
    return encode_write(Register.RSW, mask)


def encode_calibrate_accelerometer(start: bool = True) -> bytes:
    return encode_write(Register.CALSW, CAL_ACCELEROMETER if start else CAL_NORMAL)


def encode_read_registers(first: int) -> bytes:
    """Ask for four registers from ``first``; the board answers with a 0x5F packet."""
    return encode_write(Register.READADDR, first)


def configure(*, rate_hz: float | None = None, baud: int | None = None,
              types: Iterable[int] | None = None) -> list[bytes]:
    """The command sequence for a settings change: unlock, the writes, save to flash."""
    writes = []
    if types is not None:
        writes.append(encode_set_output(types))
    if rate_hz is not None:
        writes.append(encode_set_rate(rate_hz))
    if baud is not None:
        writes.append(encode_set_baud(baud))
    return [encode_unlock(), *writes, encode_save()] if writes else []


# ---- packet encoders ------------------------------------------------------------------------------
def encode_packet(ptype: int, payload: bytes) -> bytes:
    if len(payload) != PACKET_LEN - 3:
        raise UsageError(f"a WitMotion payload is 8 bytes, not {len(payload)}")
    head = bytes((HEADER, ptype)) + payload
    return head + bytes((sum(head) & 0xFF,))


def saturate_int16(values: Any, per_count: float) -> list[int]:
    """Physical values -> int16 counts, clipped at the int16 range as the board does (no wrap)."""
    counts = np.clip(np.round(np.asarray(values, dtype=np.float64) / per_count), -32768, 32767)
    return [int(c) for c in np.atleast_1d(counts)]


def encode_words(ptype: int, words: Iterable[int]) -> bytes:
    return encode_packet(ptype, WORDS.pack(*words))


def encode_time(year: int, month: int, day: int, hour: int, minute: int, second: int, ms: int) -> bytes:
    return encode_packet(PacketType.TIME, TIME.pack(year - 2000, month, day, hour, minute, second, ms))


def encode_acceleration(acceleration_m_s2: Any, temperature_c: float = 25.0) -> bytes:
    return encode_words(PacketType.ACCELERATION, saturate_int16(acceleration_m_s2, ACC_M_S2_PER_COUNT)
                        + saturate_int16(temperature_c, CENTI))


def encode_angular_rate(rate_rad_s: Any, fourth_word: float = 3.3) -> bytes:
    """fourth_word: supply voltage (V) or temperature (degC) per model, both in 0.01 units."""
    return encode_words(PacketType.ANGULAR_RATE, saturate_int16(rate_rad_s, GYRO_RAD_S_PER_COUNT)
                        + saturate_int16(fourth_word, CENTI))


def encode_angle(roll_pitch_yaw_rad: Any, version: int = 0) -> bytes:
    return encode_packet(PacketType.ANGLE, struct.pack(
        "<3hH", *saturate_int16(roll_pitch_yaw_rad, ANGLE_RAD_PER_COUNT), version & 0xFFFF))


def encode_magnetic(field_counts: Any, temperature_c: float = 25.0) -> bytes:
    return encode_words(PacketType.MAGNETIC, saturate_int16(field_counts, 1.0) + saturate_int16(temperature_c, CENTI))


def encode_port_status(levels: Iterable[int]) -> bytes:
    return encode_packet(PacketType.PORT_STATUS, UWORDS.pack(*levels))


def encode_pressure(pressure_pa: int, altitude_m: float) -> bytes:
    return encode_packet(PacketType.PRESSURE, TWO_INT32.pack(int(pressure_pa), int(round(altitude_m / CENTI))))


def _to_nmea(degrees: float) -> int:
    whole = int(abs(degrees))
    minutes = (abs(degrees) - whole) * 60.0
    value = whole * NMEA_DEGREE_FACTOR + int(round(minutes * NMEA_MINUTE_FACTOR))
    return value if degrees >= 0 else -value


def encode_gps_position(longitude_deg: float, latitude_deg: float) -> bytes:
    return encode_packet(PacketType.GPS_POSITION, TWO_INT32.pack(_to_nmea(longitude_deg), _to_nmea(latitude_deg)))


def encode_gps_motion(height_m: float, heading_rad: float, speed_m_s: float) -> bytes:
    return encode_packet(PacketType.GPS_MOTION, GPS_MOTION.pack(
        saturate_int16(height_m, GPS_HEIGHT_M_PER_COUNT)[0], saturate_int16(heading_rad / DEG, CENTI)[0],
        int(round(speed_m_s / GPS_SPEED_M_S_PER_COUNT))))


def encode_quaternion(q: Any) -> bytes:
    return encode_words(PacketType.QUATERNION, saturate_int16(q, QUAT_PER_COUNT))


def encode_gps_accuracy(satellites: int, pdop: float, hdop: float, vdop: float) -> bytes:
    dops = [int(round(v / CENTI)) for v in (pdop, hdop, vdop)]
    return encode_packet(PacketType.GPS_ACCURACY, UWORDS.pack(satellites, *dops))


def encode_register_values(values: Iterable[int]) -> bytes:
    return encode_packet(PacketType.REGISTER_VALUES, UWORDS.pack(*values))


# ---- orientation ------------------------------------------------------------------------------------
def _nmea_to_degrees(value: int) -> float:
    sign = -1.0 if value < 0 else 1.0
    value = abs(value)
    degrees, rest = divmod(value, NMEA_DEGREE_FACTOR)
    return sign * (degrees + rest / NMEA_MINUTE_FACTOR / 60.0)


_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)


def _time_ns(fields: tuple) -> int | None:
    """0x50 fields -> ns since 1970 on the board's clock (its zone unknown: read as UTC); None if invalid."""
    yy, month, day, hour, minute, second, ms = fields
    if ms >= 1000:
        return None
    try:
        stamp = datetime(2000 + yy, month, day, hour, minute, second, tzinfo=timezone.utc)
    except ValueError:
        return None
    return (int((stamp - _EPOCH).total_seconds()) * 1000 + ms) * 1_000_000


# ---- decoder ----------------------------------------------------------------------------------------
class Decoder(DecoderBase):
    """Sans-I/O WitMotion decoder: serial bytes in, one Sample per output cycle out.

    Options: rate_hz, the board's output rate, used for device time when no 0x50 time packet is
    enabled (the factory rate is 10 Hz); gyro_word, what the fourth word of 0x52 means on this model
    ("voltage", "temperature" or "none"); ahrs, whether to estimate orientation with
    devices.ahrs.OrientationFilter when the board sends neither quaternion nor angles (samples
    oriented by the filter while it is still initialising carry ``extras[INITIALISING_EXTRA] = True``).
    The board has no sample counter: ``counter`` counts cycles, advanced by the 0x50 clock where
    present, so cycles lost on the wire show as gaps.

    The 0x50 board time (1 ms resolution, the board's period at least 5 ms) is also what tells a
    repeated cycle: one with the same board time as the last cycle emitted is a duplicate, one with
    an earlier time is stale. Neither is emitted (each cycle once, in order); both are counted in
    ``duplicates`` / ``stale`` beside ``gaps``. A board whose clock was set back or reset keeps
    sending earlier times: COUNTER_RESTART_RUN cycles in a row whose times go on from each other
    are taken as the new clock (error "clock_backwards", once), the earlier ones of that run having
    been counted stale. Without 0x50 packets a repeated cycle cannot be told from a new one.
    """

    KIND = KIND
    FRAMING = "stream"

    def __init__(self, *, device_id: str = "", rate_hz: float = DEFAULT_RATE_HZ, gyro_word: str = "voltage",
                 ahrs: bool = True) -> None:
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
            raise UsageError(f"rate_hz must be a positive number, not {rate_hz!r}")
        if gyro_word not in GYRO_WORD_MEANINGS:
            raise UsageError(f"gyro_word must be one of {GYRO_WORD_MEANINGS}, not {gyro_word!r}")
        super().__init__(device_id=device_id)
        self.rate_hz = float(rate_hz)
        self.gyro_word = gyro_word
        self.tracker = SequenceTracker(label=f"{KIND} {device_id}".rstrip())
        self._filter = OrientationFilter() if ahrs else None
        self._scanner = FixedFrameScanner(
            bytes((HEADER,)), PACKET_LEN, self.errors,
            valid=lambda frame: sum(frame[:PACKET_LEN - 1]) & 0xFF == frame[PACKET_LEN - 1],
            describe=lambda frame: f"at type 0x{frame[1]:02X}")
        self._cycle: dict[int, tuple] = {}
        self._order: list[int] = []
        self._expected: list[int] = []  # the packet types of the board's cycle, in order, once learnt
        self._short: list[int] = []  # the last cycle that lacked some of them
        self._counter = -1
        self._last_time_ns: int | None = None
        self._min_period_ns: int | None = None
        self._last_time_real = False  # whether _last_time_ns came from a 0x50 packet
        self._back_run = 0  # cycles in a row dated before _last_time_ns, each after the one before
        self._back_last_ns = 0  # board time of the latest of them

    # -- protocol surface --
    def on_connect(self) -> None:
        """The board streams on power-up; nothing to send (configuration is the user's choice)."""

    @property
    def skipped_bytes(self) -> int:
        return self._scanner.skipped_bytes

    def feed(self, data: bytes) -> list[Decoded]:
        out: list[Decoded] = []
        for frame in self._scanner.feed(data):
            self._packet(frame[1], frame, 2, out)
        return out

    def finish(self) -> list[Decoded]:
        out: list[Decoded] = []
        self._scanner.finish()
        if self._order:
            if self._expected and len(self._order) < len(self._expected):
                self.errors.count("incomplete_cycle", "at the end of input")
            self._close_cycle(out)
        return out

    # -- internals --
    def _packet(self, ptype: int, buf: bytearray, offset: int, out: list[Decoded]) -> None:
        layout = LAYOUTS.get(ptype)
        if layout is None:
            self.errors.count("unknown_type", f"0x{ptype:02X}")
            return
        values = layout.unpack_from(buf, offset)
        if ptype == PacketType.REGISTER_VALUES:
            out.append(DeviceMessage(KIND, self.device_id, "register_values", {"values": list(values)}))
            return
        if ptype in self._cycle or (ptype == PacketType.TIME and self._order):
            self._learn_cycle()
            self._close_cycle(out)
        self._cycle[ptype] = values
        self._order.append(ptype)
        if self._order == self._expected:
            self._short = []  # a complete cycle: an earlier short one was a loss, not a new setting
            self._close_cycle(out)

    def _learn_cycle(self) -> None:
        """Remember the open cycle's types as the board's cycle, unless it merely lost a packet.

        A cycle with a strict subset of the known types lost a packet on the wire; the same smaller
        set twice in a row is a new output configuration and is learnt.
        """
        order = self._order
        if len(order) < len(self._expected) and set(order) <= set(self._expected):
            self.errors.count("incomplete_cycle", f"cycle of {len(order)} packets")
            if order != self._short:
                self._short = order
                return
        self._expected, self._short = order, []

    def _close_cycle(self, out: list[Decoded]) -> None:
        cycle, self._cycle, self._order = self._cycle, {}, []
        sample = self._sample(cycle)
        if sample is not None:
            out.append(sample)

    def _clock(self, cycle: dict[int, tuple]) -> tuple[int, int] | None:
        """(counter, device time ns) of a cycle: from the board clock where sent, else counted;
        None for a repeated or stale cycle (counted by the tracker), which is not emitted."""
        nominal_ns = int(round(NS_PER_S / self.rate_hz))
        time_fields = cycle.get(PacketType.TIME)
        time_ns = _time_ns(time_fields) if time_fields is not None else None
        if time_fields is not None and time_ns is None:
            self.errors.count("bad_time", repr(time_fields))
        step = 1
        if time_ns is not None and self._last_time_ns is not None:
            delta = time_ns - self._last_time_ns
            if delta > 0:
                self._back_run = 0
                # the smallest step seen is the board's own period: larger steps are lost cycles
                if self._last_time_real and (self._min_period_ns is None or delta < self._min_period_ns):
                    self._min_period_ns = delta
                step = max(1, int(round(delta / (self._min_period_ns or nominal_ns))))
            elif self._last_time_real and not self._clock_went_back(time_ns, delta):
                # an estimated time may overshoot; only the board's own time repeats or goes back
                return None
        self._last_time_real = time_ns is not None
        if time_ns is None:
            if self._last_time_ns is None:
                time_ns = (self._counter + 1) * nominal_ns
            else:
                time_ns = self._last_time_ns + (self._min_period_ns or nominal_ns)
        self._counter += step
        self._last_time_ns = time_ns
        return self._counter, time_ns

    def _clock_went_back(self, time_ns: int, delta: int) -> bool:
        """A cycle dated at or before the last one emitted (``delta`` <= 0 ns): counted as a
        duplicate or stale cycle (False: drop it), or True when it completes the run that shows
        the board clock was set back (see the class docstring): then it is emitted, one counter on."""
        if delta == 0 or (self._back_run and time_ns == self._back_last_ns):
            self.tracker.count_duplicate(f"board time {time_ns // 1_000_000} ms repeated")
            return False
        self._back_run = self._back_run + 1 if self._back_run and time_ns > self._back_last_ns else 1
        self._back_last_ns = time_ns
        if self._back_run < COUNTER_RESTART_RUN:
            self.tracker.count_stale(f"board time {-delta / 1e6:.0f} ms before the last cycle")
            return False
        self._back_run = 0
        self.errors.count("clock_backwards", f"board clock went back {-delta / 1e6:.0f} ms "
                          f"({COUNTER_RESTART_RUN} cycles in a row): following the new time")
        return True

    def _sample(self, cycle: dict[int, tuple]) -> Sample | None:
        clock = self._clock(cycle)
        if clock is None:
            return None  # a repeated or stale cycle: counted (and logged) by the tracker
        counter, time_ns = clock
        self.tracker.observe(counter)
        extras: dict[str, Any] = {}
        acc = gyro = mag = quat = None
        words = cycle.get(PacketType.ACCELERATION)
        if words is not None:
            acc = np.array(words[:3], dtype=np.float64) * ACC_M_S2_PER_COUNT
            extras["temperature"] = words[3] * CENTI
        words = cycle.get(PacketType.ANGULAR_RATE)
        if words is not None:
            gyro = np.array(words[:3], dtype=np.float64) * GYRO_RAD_S_PER_COUNT
            if self.gyro_word != "none":  # the accelerometer's temperature, where sent, takes precedence
                extras.setdefault(self.gyro_word, words[3] * CENTI)
        words = cycle.get(PacketType.MAGNETIC)
        if words is not None:
            mag = np.array(words[:3], dtype=np.float64)
            extras.setdefault("temperature", words[3] * CENTI)
        words = cycle.get(PacketType.QUATERNION)
        if words is not None:
            q = np.array(words, dtype=np.float64) * QUAT_PER_COUNT
            if quat_valid(q):
                quat = REFERENCE_TO_WORLD_LEFT @ q
            else:
                self.errors.count("non_unit_quaternion", repr(words))
        words = cycle.get(PacketType.ANGLE)
        if words is not None:
            roll, pitch, yaw = (w * ANGLE_RAD_PER_COUNT for w in words[:3])
            extras["euler_angles"] = [roll, pitch, yaw]
            extras["version"] = words[3] & 0xFFFF
            if quat is None:
                quat = REFERENCE_TO_WORLD_LEFT @ quat_from_zyx_euler(yaw, pitch, roll)
        if quat is None and self._filter is not None and acc is not None and gyro is not None:
            quat = self._filter.update(time_ns, gyro, acc, mag)
            if not quat_valid(quat):
                self.errors.count("non_unit_quaternion", "from the AHRS filter")
                quat = None
            elif self._filter.initialising:  # the orientation is still converging: the preview shows it
                extras[INITIALISING_EXTRA] = True
        if quat is not None:
            quat = quat / math.sqrt(float(quat @ quat))
        self._extras(cycle, extras)
        if acc is None and gyro is None and mag is None and quat is None and not extras:
            return None
        return Sample(KIND, self.device_id, counter, time_ns, ("imu",),
                      message="+".join(f"0x{t:02X}" for t in sorted(cycle)),
                      quaternion=quat, acceleration=acc, rate_of_turn=gyro, magnetic_field=mag, extras=extras)

    @staticmethod
    def _extras(cycle: dict[int, tuple], extras: dict[str, Any]) -> None:
        values = cycle.get(PacketType.PORT_STATUS)
        if values is not None:
            extras["port_status"] = list(values)
        values = cycle.get(PacketType.PRESSURE)
        if values is not None:
            extras["pressure_pa"] = float(values[0])
            extras["altitude_m"] = values[1] * CENTI
        values = cycle.get(PacketType.GPS_POSITION)
        if values is not None:
            extras["longitude_deg"] = _nmea_to_degrees(values[0])
            extras["latitude_deg"] = _nmea_to_degrees(values[1])
        values = cycle.get(PacketType.GPS_MOTION)
        if values is not None:
            extras["gps_height_m"] = values[0] * GPS_HEIGHT_M_PER_COUNT
            extras["gps_heading"] = values[1] * CENTI * DEG
            extras["gps_speed_m_s"] = values[2] * GPS_SPEED_M_S_PER_COUNT
        values = cycle.get(PacketType.GPS_ACCURACY)
        if values is not None:
            extras["satellites"] = values[0]
            extras["pdop"], extras["hdop"], extras["vdop"] = (v * CENTI for v in values[1:])


# ---- JSON ---------------------------------------------------------------------------------------------
def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return [float(v) for v in value.ravel()]
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


def to_json(item: Decoded) -> dict:
    """One line of `cli.py decode`: t (s) and seq, then the fields of the single "imu" sensor."""
    t = None if item.device_time_ns is None else item.device_time_ns / NS_PER_S
    if isinstance(item, DeviceMessage):
        return {"t": t, "seq": item.counter, "message": item.message, **{k: _jsonable(v) for k, v in item.content.items()}}
    out: dict[str, Any] = {"t": t, "seq": item.counter, "message": item.message}
    for name, array in item.fields().items():
        out[name] = _jsonable(array)
    for name, value in item.extras.items():
        out[name] = _jsonable(value)
    return out


# ---- the simulated board -------------------------------------------------------------------------------
DEFAULT_TYPES = (0x50, 0x51, 0x52, 0x53, 0x54, 0x59)
SIMULATED_START = (2024, 6, 1, 12, 0, 0)  # the board's RTC at the start of the simulated stream
SIMULATED_TEMPERATURE_C = 25.0
SIMULATED_VOLTAGE_V = 3.3
SIMULATED_VERSION = 0x1234


def encode_motion(motion: BodyMotion, *, segment: str = "RightForeArm", rate_hz: float = 100.0,
                  types: Iterable[int] = DEFAULT_TYPES, baud: int = ENCLOSED_BAUD) -> list[tuple[int, bytes]]:
    """The board's byte stream for a sensor on ``segment``: one burst (all packets of a cycle) per cycle.

    The rate must be one of the board's rates and the packets must fit the baud rate (9600 baud
    carries about 87 packets a second).
    """
    types = tuple(sorted(set(types)))
    for ptype in types:
        if ptype not in MEASUREMENT_TYPES:
            raise UsageError(f"0x{ptype:X} is not a WitMotion output packet type")
    if float(rate_hz) not in RATE_CODES:
        raise UsageError(f"WitMotion rates are {sorted(RATE_CODES)} Hz, not {rate_hz}")
    if rate_hz * len(types) * PACKET_LEN * BITS_PER_BYTE_ON_WIRE > baud:
        raise UsageError(f"{len(types)} packets at {rate_hz} Hz do not fit {baud} baud")
    if abs(motion.rate_hz - rate_hz) > 1e-6 * rate_hz:
        motion = motion.at_rate(rate_hz)
    s = motion.segment_index(segment)
    q = motion.quaternion[:, s]
    ypr = quat_to_euler("ZYX", q)
    start = datetime(*SIMULATED_START, tzinfo=timezone.utc)
    t0 = motion.time_s[0]
    units = []
    for i, t in enumerate(motion.time_s):
        elapsed_ms = int(round((t - t0) * 1000.0))
        packets = []
        for ptype in types:
            if ptype == PacketType.TIME:
                stamp = datetime.fromtimestamp(start.timestamp() + elapsed_ms // 1000, tz=timezone.utc)
                packets.append(encode_time(stamp.year, stamp.month, stamp.day, stamp.hour, stamp.minute,
                                           stamp.second, elapsed_ms % 1000))
            elif ptype == PacketType.ACCELERATION:
                packets.append(encode_acceleration(motion.acceleration[i, s], SIMULATED_TEMPERATURE_C))
            elif ptype == PacketType.ANGULAR_RATE:
                packets.append(encode_angular_rate(motion.rate_of_turn[i, s], SIMULATED_VOLTAGE_V))
            elif ptype == PacketType.ANGLE:
                packets.append(encode_angle(ypr[i, ::-1], SIMULATED_VERSION))
            elif ptype == PacketType.MAGNETIC:
                packets.append(encode_magnetic(motion.magnetic_field[i, s] * MILLIGAUSS_PER_UNIT_FIELD,
                                               SIMULATED_TEMPERATURE_C))
            elif ptype == PacketType.QUATERNION:
                packets.append(encode_quaternion(q[i]))
            elif ptype == PacketType.PORT_STATUS:
                packets.append(encode_port_status((0, 0, 0, 0)))
            elif ptype == PacketType.PRESSURE:
                height = motion.position[i, s, 2]
                packets.append(encode_pressure(int(round(101325.0 - 12.0 * height)), height))
            elif ptype == PacketType.GPS_POSITION:
                packets.append(encode_gps_position(13.4, 52.5))
            elif ptype == PacketType.GPS_MOTION:
                packets.append(encode_gps_motion(34.0, 0.0, 0.0))
            elif ptype == PacketType.GPS_ACCURACY:
                packets.append(encode_gps_accuracy(9, 1.2, 0.9, 0.8))
        units.append((int(round((t - t0) * NS_PER_S)), b"".join(packets)))
    return units

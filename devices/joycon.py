"""Nintendo Joy-Con (L/R) and Pro Controller over HID: a sans-I/O codec.

Sources: dekuNukem/Nintendo_Switch_Reverse_Engineering (bluetooth_hid_notes.md,
bluetooth_hid_subcommands_notes.md, imu_sensor_notes.md, spi_flash_notes.md), the Linux
hid-nintendo driver (axes, calibration arithmetic) and shared/docs/protocols.md.

Framing: one feed() = one HID input report, report id at byte 0.

Input reports
-------------
Every "standard" input report (0x21, 0x30-0x33) starts with the same 13 bytes:
  0 report id, 1 timer (u8), 2 battery (high nibble) / connection (low nibble),
  3-5 buttons (right, shared, left), 6-8 left stick, 9-11 right stick (two 12-bit values each),
  12 vibrator report.
- 0x30 standard full mode (what on_connect selects): bytes 13-48 hold three IMU frames of 12 bytes
  (accel x y z, gyro x y z, int16 little-endian), 5 ms apart, oldest first; one report every 15 ms.
- 0x31 NFC/IR mode: the same 49 bytes followed by NFC/IR MCU data (313 bytes, 362 in all).
- 0x32 and 0x33: undocumented modes that push the same standard report with the IMU block.
  All four carry the IMU block at bytes 13-48 and decode identically; the extra MCU bytes of 0x31
  are reported only by their length (``extras["mcu_data_len"]``).
- 0x21 subcommand reply: standard bytes, 13 ack (bit 7 set = ACK, low bits the reply data type),
  14 the subcommand id answered, 15.. reply data. Decoded into a DeviceMessage.

Timer and time
--------------
The timer byte's rate is not documented: hid-nintendo calls it "not entirely clear"; observers of
the Bluetooth link report about 200 ticks/s (dekuNukem issue #158), i.e. one tick per 5 ms IMU
sample, 3 ticks per 15 ms report. That reading is the default (``timer_ticks_per_report=3``);
``timer_ticks_per_report=1`` supports the other reading (one tick per report). Either way the timer
is unwrapped (modulus 256) and
  counter = sample index = unwrapped_timer * (3 // ticks_per_report) + k   (k = 0, 1, 2)
  device_time_ns = counter * 5 ms.
A link gap longer than half the timer range (128 ticks, 640 ms at 5 ms/tick) cannot be told from
a wrap; it is then under-counted, as with any modulo counter. A forward jump of more than 48 ticks
is followed only once the next report confirms it (counted "timer_jump"): reports arrive in order,
so an unconfirmed jump is a corrupt timer byte that would otherwise make later reports "stale".

Axes
----
The sensor frame is hid-nintendo's: X toward the triggers, Y to the left, Z up out of the face
(buttons/sticks), right-handed. The IMU chip of the right Joy-Con is mounted rotated 180 degrees
about X, so its Y and Z (accelerometer and gyroscope alike) are negated to match the left Joy-Con
and the Pro Controller. The side comes from the ``side`` option, or with ``side="auto"`` from the
device-info reply (until then samples use the left/Pro convention and ``extras["side"]`` says
"unknown").

Scale and calibration
---------------------
Until calibration is read: accel 0.000244 g/count (+-8 g), gyro 0.06103 deg/s per count
(+-2000 deg/s; 0.070 is the LSM6DS3 datasheet's figure, set ``gyro_raw_dps_per_count``).
SPI flash holds the factory calibration at 0x6020 (24 bytes) and a user calibration at 0x8026
(magic B2 A1, then 24 bytes at 0x8028, preferred when present). Each is 12 int16 LE:
accel origin xyz, accel sensitivity xyz (0x4000), gyro offset xyz, gyro sensitivity xyz (0x343B).
  accel g/count   = 4 / (sensitivity - origin)          (4 g at the sensitivity point)
  gyro dps/count  = 936 / (sensitivity - offset)        (936 dps at 13371 counts: 0.070 dps/count;
                                                         816 is the 0.061 reading, ``gyro_cal_dps``)
  gyro  = (raw - offset) * gyro dps/count
  accel = raw * accel g/count  (default), or (raw - origin) * accel g/count.
Conflict: protocols.md applies both to (raw - offset); dekuNukem's notes say the accel origin is
"not an origin position but" a scaling value, and hid-nintendo found subtracting it from the
accelerometer "decreased accuracy". The default follows those two (origin only in the scale);
``accel_subtract_origin=True`` gives protocols.md's reading. Non-default sensitivity ranges (set
with subcommand 0x41) scale the calibrated coefficients by range / default range.

Orientation: the Joy-Con gives raw inertial data only; each IMU sample goes through the shared AHRS
(devices.ahrs.OrientationFilter, no magnetometer: heading is relative to the start). Samples
decoded while the filter is still initialising carry ``extras["ahrs_initialising"] = True``.

Start-up: on_connect() starts the enable sequence (device info, SPI reads of both calibrations,
enable IMU, IMU sensitivity, input report mode 0x30) one subcommand at a time: each matching 0x21
reply releases the next. ``state`` and ``pending`` expose the progress; time-outs are the driver's
job (``resend()`` queues the command in flight again).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from core.body_motion import BodyMotion
from core.conventions import DEG, NS_PER_S, STANDARD_GRAVITY
from core.errors import UsageError
from core.rotations import quat_valid
from core.samples import DeviceMessage, Sample
from devices.ahrs import INITIALISING_EXTRA, AhrsSettings, OrientationFilter
from devices.base import Decoded, DecoderBase, ReplyTimeout, SequenceTracker

KIND = "joycon"
NINTENDO_VENDOR_ID = 0x057E
USB_IDS: tuple[tuple[int, int, str], ...] = (
    (NINTENDO_VENDOR_ID, 0x2006, "Joy-Con (L)"),
    (NINTENDO_VENDOR_ID, 0x2007, "Joy-Con (R)"),
    (NINTENDO_VENDOR_ID, 0x2009, "Pro Controller"),
)
PRODUCT_SIDES = {0x2006: "left", 0x2007: "right", 0x2009: "pro"}

# ---- report ids (bluetooth_hid_notes.md) --------------------------------------------------------
OUTPUT_RUMBLE_AND_SUBCOMMAND = 0x01
INPUT_SUBCOMMAND_REPLY = 0x21
INPUT_FULL = 0x30
IMU_REPORT_IDS = frozenset((0x30, 0x31, 0x32, 0x33))

# Neutral rumble (320 Hz / 160 Hz at amplitude 0), sent with every subcommand.
NEUTRAL_RUMBLE = bytes((0x00, 0x01, 0x40, 0x40, 0x00, 0x01, 0x40, 0x40))
OUTPUT_COUNTER_MODULUS = 16  # the output packet counter loops 0x0-0xF

# ---- subcommands (bluetooth_hid_subcommands_notes.md) -------------------------------------------
SUBCMD_DEVICE_INFO = 0x02
SUBCMD_SET_REPORT_MODE = 0x03
SUBCMD_SPI_READ = 0x10
SUBCMD_ENABLE_IMU = 0x40
SUBCMD_IMU_SENSITIVITY = 0x41
SPI_READ_MAX = 0x1D  # largest SPI read one subcommand may ask for

# ---- input report layout ------------------------------------------------------------------------
STANDARD_SIZE = 13  # id, timer, power, 3 button bytes, 2 x 3 stick bytes, vibrator
REPLY_ACK_OFFSET = 13
REPLY_SUBCMD_OFFSET = 14
REPLY_DATA_OFFSET = 15
IMU_OFFSET = 13
IMU_FRAMES = 3
IMU_VALUES_PER_FRAME = 6  # accel xyz, gyro xyz
IMU_END = IMU_OFFSET + IMU_FRAMES * IMU_VALUES_PER_FRAME * 2  # 49
INPUT_REPORT_SIZE = IMU_END  # 0x30 over Bluetooth: 49 bytes with the id (USB pads to 64)
NFC_IR_REPORT_SIZE = 362  # 0x31 carries 313 bytes of MCU data after the standard 49
REPLY_DATA_SIZE = INPUT_REPORT_SIZE - REPLY_DATA_OFFSET  # 34: SPI echo (5) + 29 data bytes
REPLY_ACK_BIT = 0x80
# Reply data type in the ack's low bits for the subcommands that return data.
REPLY_ACK = {SUBCMD_DEVICE_INFO: 0x82, SUBCMD_SPI_READ: 0x90}

IMU_SAMPLE_PERIOD_NS = 5_000_000  # three frames 5 ms apart per 15 ms report (imu_sensor_notes.md)
REPORT_PERIOD_NS = IMU_FRAMES * IMU_SAMPLE_PERIOD_NS
TIMER_MODULUS = 256
# A forward timer jump larger than this (240 ms at 5 ms ticks) is believed only when the next
# report continues from it: HID reports arrive in order, so an unconfirmed jump is a corrupt timer
# byte, which would otherwise make every later report look stale.
TIMER_JUMP_CONFIRM_TICKS = 48
TIMER_CONFIRM_WINDOW_TICKS = 6  # the confirming report: 1-2 reports (3-6 ticks) after the jump

_IMU_DTYPE = np.dtype("<i2")
_SPI_ECHO = struct.Struct("<IB")  # address, length

# ---- buttons (bluetooth_hid_notes.md "Standard input report - buttons") -------------------------
# (byte offset in the report, bit mask, name)
BUTTONS: tuple[tuple[int, int, str], ...] = (
    (3, 0x01, "y"), (3, 0x02, "x"), (3, 0x04, "b"), (3, 0x08, "a"),
    (3, 0x10, "sr_right"), (3, 0x20, "sl_right"), (3, 0x40, "r"), (3, 0x80, "zr"),
    (4, 0x01, "minus"), (4, 0x02, "plus"), (4, 0x04, "r_stick"), (4, 0x08, "l_stick"),
    (4, 0x10, "home"), (4, 0x20, "capture"), (4, 0x80, "charging_grip"),
    (5, 0x01, "down"), (5, 0x02, "up"), (5, 0x04, "right"), (5, 0x08, "left"),
    (5, 0x10, "sr_left"), (5, 0x20, "sl_left"), (5, 0x40, "l"), (5, 0x80, "zl"),
)
CONNECTION_KINDS = {3: "bluetooth", 0: "usb"}  # (con_info >> 1) & 3
DEVICE_TYPES = {1: "left", 2: "right", 3: "pro"}  # device info reply byte 2

# ---- scale (imu_sensor_notes.md, protocols.md) --------------------------------------------------
ACCEL_RAW_G_PER_COUNT = 0.000244  # 16000 mg / 65535 counts, +-8 g
GYRO_RAW_DPS_PER_COUNT = 0.06103  # 4000 dps / 65535 counts, +-2000 dps
GYRO_CAL_DPS = 936.0  # dps at the gyro sensitivity point (13371 counts): 0.070 dps/count
ACCEL_CAL_G = 4.0  # g at the accel sensitivity point (16384 counts)
DEFAULT_ACCEL_RANGE_G = 8
DEFAULT_GYRO_RANGE_DPS = 2000
# subcommand 0x41 argument codes
GYRO_RANGE_CODES = {250: 0, 500: 1, 1000: 2, 2000: 3}
ACCEL_RANGE_CODES = {8: 0, 4: 1, 2: 2, 16: 3}
GYRO_RATE_208HZ = 1  # default gyro performance rate code
ACCEL_FILTER_100HZ = 1  # default accel anti-aliasing code
# A calibrated coefficient further than this factor from the raw default is corrupt flash.
CALIBRATION_PLAUSIBLE_FACTOR = 2.0

# ---- SPI flash (spi_flash_notes.md) -------------------------------------------------------------
SPI_FACTORY_IMU_CAL = 0x6020
SPI_USER_IMU_CAL = 0x8026
USER_CAL_MAGIC = b"\xb2\xa1"
IMU_CAL_SIZE = 24
_IMU_CAL = struct.Struct("<12h")

# Joy-Con (R): the IMU is rotated 180 deg about X, so Y and Z are negated (hid-nintendo).
RIGHT_SIGN = np.array([1.0, -1.0, -1.0])
SIDES = ("auto", "left", "right", "pro")

# Decoder states
STATE_IDLE = "idle"  # on_connect not called yet
STATE_CONFIGURING = "configuring"  # subcommands still waiting for their replies
STATE_READY = "ready"  # all start-up subcommands acknowledged
STATE_FAILED = "failed"  # a subcommand went unanswered REPLY_ATTEMPTS times
# Replies come within a report or two (15-30 ms) over USB and Bluetooth; a busy radio takes longer.
REPLY_TIMEOUT_S = 0.3
REPLY_ATTEMPTS = 5


@dataclass(frozen=True)
class ImuCalibration:
    """The 6-axis calibration block of SPI flash (12 int16: 4 groups of x y z)."""

    accel_origin: tuple[int, int, int] = (0, 0, 0)
    accel_sensitivity: tuple[int, int, int] = (16384, 16384, 16384)
    gyro_offset: tuple[int, int, int] = (0, 0, 0)
    gyro_sensitivity: tuple[int, int, int] = (13371, 13371, 13371)

    @classmethod
    def from_bytes(cls, data: bytes) -> ImuCalibration:
        v = _IMU_CAL.unpack_from(data)
        return cls(tuple(v[0:3]), tuple(v[3:6]), tuple(v[6:9]), tuple(v[9:12]))  # type: ignore[arg-type]

    def to_bytes(self) -> bytes:
        return _IMU_CAL.pack(*self.accel_origin, *self.accel_sensitivity, *self.gyro_offset,
                             *self.gyro_sensitivity)

    def accel_g_per_count(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return ACCEL_CAL_G / (np.array(self.accel_sensitivity, float) - np.array(self.accel_origin, float))

    def gyro_dps_per_count(self, gyro_cal_dps: float = GYRO_CAL_DPS) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return gyro_cal_dps / (np.array(self.gyro_sensitivity, float) - np.array(self.gyro_offset, float))

    def plausible(self, gyro_cal_dps: float = GYRO_CAL_DPS) -> bool:
        """Coefficients within a factor of 2 of the datasheet ones: anything else is bad flash."""
        a = self.accel_g_per_count() / ACCEL_RAW_G_PER_COUNT
        g = self.gyro_dps_per_count(gyro_cal_dps) / GYRO_RAW_DPS_PER_COUNT
        lo, hi = 1.0 / CALIBRATION_PLAUSIBLE_FACTOR, CALIBRATION_PLAUSIBLE_FACTOR
        return bool(np.all(np.isfinite(a)) and np.all(np.isfinite(g)) and np.all((a > lo) & (a < hi))
                    and np.all((g > lo) & (g < hi)))


# ---- commands (output report 0x01) --------------------------------------------------------------
def encode_subcommand(counter: int, subcmd: int, args: bytes = b"") -> bytes:
    """Output report 0x01: [0x01, counter 0-15, neutral rumble, subcommand, args].

    Not padded: hid-nintendo sends exactly this length; a transport that needs the full report
    size pads it.
    """
    if not 0 <= subcmd <= 0xFF:
        raise UsageError(f"subcommand {subcmd:#x} is not a byte")
    return bytes((OUTPUT_RUMBLE_AND_SUBCOMMAND, counter % OUTPUT_COUNTER_MODULUS)) + NEUTRAL_RUMBLE + bytes((subcmd,)) + bytes(args)


def cmd_request_device_info(counter: int) -> bytes:
    return encode_subcommand(counter, SUBCMD_DEVICE_INFO)


def cmd_set_input_report_mode(counter: int, mode: int = INPUT_FULL) -> bytes:
    return encode_subcommand(counter, SUBCMD_SET_REPORT_MODE, bytes((mode,)))


def cmd_enable_imu(counter: int, enable: bool = True) -> bytes:
    return encode_subcommand(counter, SUBCMD_ENABLE_IMU, b"\x01" if enable else b"\x00")


def imu_sensitivity_args(gyro_range_dps: int = DEFAULT_GYRO_RANGE_DPS,
                         accel_range_g: int = DEFAULT_ACCEL_RANGE_G) -> bytes:
    if gyro_range_dps not in GYRO_RANGE_CODES or accel_range_g not in ACCEL_RANGE_CODES:
        raise UsageError(f"IMU ranges must be gyro {sorted(GYRO_RANGE_CODES)} dps and accel "
                         f"{sorted(ACCEL_RANGE_CODES)} g, not {gyro_range_dps} / {accel_range_g}")
    return bytes((GYRO_RANGE_CODES[gyro_range_dps], ACCEL_RANGE_CODES[accel_range_g],
                  GYRO_RATE_208HZ, ACCEL_FILTER_100HZ))


def cmd_set_imu_sensitivity(counter: int, gyro_range_dps: int = DEFAULT_GYRO_RANGE_DPS,
                            accel_range_g: int = DEFAULT_ACCEL_RANGE_G) -> bytes:
    return encode_subcommand(counter, SUBCMD_IMU_SENSITIVITY, imu_sensitivity_args(gyro_range_dps, accel_range_g))


def cmd_spi_read(counter: int, address: int, length: int) -> bytes:
    if not 0 < length <= SPI_READ_MAX:
        raise UsageError(f"SPI read length {length} outside 1..{SPI_READ_MAX}")
    return encode_subcommand(counter, SUBCMD_SPI_READ, _SPI_ECHO.pack(address, length))


# ---- input report encoders (tests, encode_motion) -----------------------------------------------
def _power_byte(battery_level: int, charging: bool, connection: str, powered: bool) -> int:
    con = {v: k for k, v in CONNECTION_KINDS.items()}.get(connection, 3)
    return ((battery_level & 0xE) | int(charging)) << 4 | (con << 1) | int(powered)


def _stick_bytes(h: int, v: int) -> bytes:
    return bytes((h & 0xFF, ((h >> 8) & 0x0F) | ((v & 0x0F) << 4), (v >> 4) & 0xFF))


def encode_standard(report_id: int, timer: int, *, battery_level: int = 8, charging: bool = False,
                    connection: str = "bluetooth", powered: bool = False,
                    buttons: tuple[int, int, int] = (0, 0, 0), left_stick: tuple[int, int] = (2048, 2048),
                    right_stick: tuple[int, int] = (2048, 2048), vibrator: int = 0) -> bytes:
    """The 13 standard bytes shared by all input reports."""
    return (bytes((report_id, timer & 0xFF, _power_byte(battery_level, charging, connection, powered)))
            + bytes(buttons) + _stick_bytes(*left_stick) + _stick_bytes(*right_stick) + bytes((vibrator,)))


def encode_input_report_0x30(timer: int, imu_raw: np.ndarray, *, report_id: int = INPUT_FULL,
                             **standard: Any) -> bytes:
    """Input report with three IMU frames; imu_raw (3, 6) int16 counts: accel xyz, gyro xyz."""
    raw = np.asarray(imu_raw)
    if raw.shape != (IMU_FRAMES, IMU_VALUES_PER_FRAME):
        raise UsageError(f"imu_raw must have shape (3, 6), not {raw.shape}")
    body = np.clip(np.round(raw), -32768, 32767).astype(_IMU_DTYPE).tobytes()
    report = encode_standard(report_id, timer, **standard) + body
    if report_id == 0x31:
        report += bytes(NFC_IR_REPORT_SIZE - len(report))
    return report


def encode_subcommand_reply(timer: int, subcmd: int, data: bytes = b"", *, ack: int | None = None,
                            **standard: Any) -> bytes:
    """Input report 0x21 answering ``subcmd``, padded to the 49-byte report."""
    if len(data) > REPLY_DATA_SIZE:
        raise UsageError(f"reply data of {len(data)} bytes exceeds {REPLY_DATA_SIZE}")
    ack_byte = REPLY_ACK.get(subcmd, REPLY_ACK_BIT) if ack is None else ack
    report = encode_standard(INPUT_SUBCOMMAND_REPLY, timer, **standard) + bytes((ack_byte, subcmd)) + bytes(data)
    return report + bytes(INPUT_REPORT_SIZE - len(report))


def encode_device_info_reply(timer: int, side: str, *, firmware: tuple[int, int] = (3, 72),
                             mac: bytes = b"\x98\xb6\xe9\x12\x34\x56", **standard: Any) -> bytes:
    kind = {v: k for k, v in DEVICE_TYPES.items()}[side]
    data = bytes(firmware) + bytes((kind, 0x02)) + mac + b"\x01\x01"
    return encode_subcommand_reply(timer, SUBCMD_DEVICE_INFO, data, **standard)


def encode_spi_read_reply(timer: int, address: int, data: bytes, **standard: Any) -> bytes:
    return encode_subcommand_reply(timer, SUBCMD_SPI_READ, _SPI_ECHO.pack(address, len(data)) + data, **standard)


# ---- decoding helpers ---------------------------------------------------------------------------
def parse_sticks(report: bytes) -> dict[str, list[int]]:
    """Raw 12-bit stick values (uncalibrated), [horizontal, vertical] per stick."""
    out = {}
    for name, o in (("left_stick", 6), ("right_stick", 9)):
        b0, b1, b2 = report[o], report[o + 1], report[o + 2]
        out[name] = [b0 | ((b1 & 0x0F) << 8), (b1 >> 4) | (b2 << 4)]
    return out


def parse_power(byte: int) -> dict[str, Any]:
    high, low = byte >> 4, byte & 0x0F
    return {"battery_level": high & 0xE, "charging": bool(high & 1),
            "connection": CONNECTION_KINDS.get((low >> 1) & 3, "unknown"), "powered": bool(low & 1)}


def _buttons(report: bytes) -> dict[str, bool]:
    return {name: bool(report[offset] & mask) for offset, mask, name in BUTTONS}


@dataclass(frozen=True)
class _Command:
    subcmd: int
    args: bytes
    spi_address: int | None = None


class Decoder(DecoderBase):
    """Joy-Con / Pro Controller input reports -> Samples (3 per IMU report) and DeviceMessages."""

    KIND = KIND
    FRAMING = "report"

    def __init__(self, *, device_id: str = "", side: str = "auto", accel_range_g: int = DEFAULT_ACCEL_RANGE_G,
                 gyro_range_dps: int = DEFAULT_GYRO_RANGE_DPS, accel_subtract_origin: bool = False,
                 gyro_cal_dps: float = GYRO_CAL_DPS, gyro_raw_dps_per_count: float = GYRO_RAW_DPS_PER_COUNT,
                 timer_ticks_per_report: int = 3, ahrs: AhrsSettings | None = None,
                 pipelined: bool = False) -> None:
        if side not in SIDES:
            raise UsageError(f"side must be one of {SIDES}, not {side!r}")
        if timer_ticks_per_report not in (1, 3):
            raise UsageError("timer_ticks_per_report must be 3 (5 ms ticks) or 1 (one tick per report)")
        if not gyro_cal_dps > 0 or not gyro_raw_dps_per_count > 0:
            raise UsageError("gyro scale settings must be positive")
        self._sensitivity_args = imu_sensitivity_args(gyro_range_dps, accel_range_g)  # validates
        super().__init__(device_id=device_id)
        self.side = side if side != "auto" else "unknown"
        self._auto_side = side == "auto"
        self.accel_range_g = accel_range_g
        self.gyro_range_dps = gyro_range_dps
        self.accel_subtract_origin = accel_subtract_origin
        self.gyro_cal_dps = gyro_cal_dps
        self.gyro_raw_dps_per_count = gyro_raw_dps_per_count
        self.ticks_per_report = timer_ticks_per_report
        self._samples_per_tick = IMU_FRAMES // timer_ticks_per_report
        self.tracker = SequenceTracker(modulus=TIMER_MODULUS, step=timer_ticks_per_report)
        self.ahrs = OrientationFilter(ahrs or AhrsSettings(nominal_rate_hz=NS_PER_S / IMU_SAMPLE_PERIOD_NS))
        self.pipelined = pipelined
        self.factory_calibration: ImuCalibration | None = None
        self.user_calibration: ImuCalibration | None = None
        self.device_info: dict[str, Any] = {}
        self.state = STATE_IDLE
        self._queue: list[_Command] = []
        self._reply_timeout = ReplyTimeout(REPLY_TIMEOUT_S, REPLY_ATTEMPTS)
        self._out_counter = 0
        self._button_cache: dict[bytes, Mapping[str, bool]] = {}
        self._suspect_timer: int | None = None
        self._update_scale()

    # ---- surface ---------------------------------------------------------------------------------
    @property
    def pending(self) -> tuple[int, ...]:
        """Subcommand ids still to be acknowledged, the one in flight first."""
        return tuple(c.subcmd for c in self._queue)

    @property
    def calibration(self) -> ImuCalibration | None:
        """The calibration in use: the user one where present, else the factory one."""
        return self.user_calibration or self.factory_calibration

    def on_connect(self) -> None:
        spi = SUBCMD_SPI_READ
        self._queue = [
            _Command(SUBCMD_DEVICE_INFO, b""),
            _Command(spi, _SPI_ECHO.pack(SPI_FACTORY_IMU_CAL, IMU_CAL_SIZE), SPI_FACTORY_IMU_CAL),
            _Command(spi, _SPI_ECHO.pack(SPI_USER_IMU_CAL, len(USER_CAL_MAGIC) + IMU_CAL_SIZE), SPI_USER_IMU_CAL),
            # enabling the IMU resets its configuration, so the sensitivity goes after it
            _Command(SUBCMD_ENABLE_IMU, b"\x01"),
            _Command(SUBCMD_IMU_SENSITIVITY, self._sensitivity_args),
            _Command(SUBCMD_SET_REPORT_MODE, bytes((INPUT_FULL,))),
        ]
        self.state = STATE_CONFIGURING
        if self.pipelined:
            for command in self._queue:
                self._send(command)
        else:
            self._send(self._queue[0])

    def resend(self) -> None:
        """Queue the command in flight again (the answer to a reply time-out)."""
        if self._queue:
            self._send(self._queue[0], retry=True)

    def tick(self, now_s: float) -> None:
        """The driver's clock: re-send an unanswered subcommand, give up after REPLY_ATTEMPTS sends."""
        if not self._queue or self.state != STATE_CONFIGURING:
            return
        verdict = self._reply_timeout.check(now_s)
        if verdict == "resend":
            self.resend()
        elif verdict == "give_up":
            self.errors.count("reply_timeout", f"subcommand {self._queue[0].subcmd:#04x}")
            self.state = STATE_FAILED

    def finish(self) -> list[Decoded]:
        if self._queue:
            return [DeviceMessage(KIND, self.device_id, "startup_incomplete",
                                  {"pending": [f"{s:#04x}" for s in self.pending]})]
        return []

    def feed(self, data: bytes) -> list[Decoded]:
        if not data:
            self.errors.count("bad_length", "empty report")
            return []
        report_id = data[0]
        if report_id in IMU_REPORT_IDS:
            if len(data) < INPUT_REPORT_SIZE:
                self.errors.count("bad_length", f"report {report_id:#04x} of {len(data)} bytes")
                return []
            return self._imu_report(data)
        if report_id == INPUT_SUBCOMMAND_REPLY:
            if len(data) < REPLY_DATA_OFFSET:
                self.errors.count("bad_length", f"reply of {len(data)} bytes")
                return []
            return self._reply(data)
        self.errors.count("unknown_report", f"report id {report_id:#04x}")
        return []

    # ---- internals -------------------------------------------------------------------------------
    def _send(self, command: _Command, *, retry: bool = False) -> None:
        if not retry:
            self._reply_timeout.start()
        self._outgoing.append(encode_subcommand(self._out_counter, command.subcmd, command.args))
        self._out_counter = (self._out_counter + 1) % OUTPUT_COUNTER_MODULUS

    def _update_scale(self) -> None:
        cal = self.calibration
        accel_ratio = self.accel_range_g / DEFAULT_ACCEL_RANGE_G
        gyro_ratio = self.gyro_range_dps / DEFAULT_GYRO_RANGE_DPS
        if cal is None:
            accel_g = np.full(3, ACCEL_RAW_G_PER_COUNT)
            gyro_dps = np.full(3, self.gyro_raw_dps_per_count)
            self._accel_offset = np.zeros(3)
            self._gyro_offset = np.zeros(3)
        else:
            accel_g = cal.accel_g_per_count()
            gyro_dps = cal.gyro_dps_per_count(self.gyro_cal_dps)
            self._accel_offset = np.array(cal.accel_origin, float) if self.accel_subtract_origin else np.zeros(3)
            self._gyro_offset = np.array(cal.gyro_offset, float)
        sign = RIGHT_SIGN if self.side == "right" else np.ones(3)
        # raw counts -> SI units in the common (left/Pro) axes, one multiply per axis
        self._accel_scale = accel_g * accel_ratio * STANDARD_GRAVITY * sign
        self._gyro_scale = gyro_dps * gyro_ratio * DEG * sign

    def _standard_extras(self, data: bytes) -> Mapping[str, Any]:
        key = bytes(data[2:12])  # power, buttons and sticks
        cached = self._button_cache.get(key)
        if cached is None:
            if len(self._button_cache) > 4096:  # stick noise makes keys many; keep the cache bounded
                self._button_cache.clear()
            extras = {"buttons": _buttons(data), **parse_sticks(data), **parse_power(data[2]),
                      "side": self.side}
            cached = self._button_cache[key] = MappingProxyType(extras)
        return cached

    def _imu_report(self, data: bytes) -> list[Decoded]:
        raw = np.frombuffer(data, _IMU_DTYPE, IMU_FRAMES * IMU_VALUES_PER_FRAME, IMU_OFFSET)
        if not raw.any():
            # the IMU is off (subcommand 0x40 not yet acknowledged): the report has no motion
            self.errors.count("imu_disabled", "all-zero IMU block")
            return []
        if not self._timer_plausible(data[1]):
            return []
        timer = self.tracker.observe(data[1])
        if timer is None:
            return []  # duplicate or stale report; counted by the tracker
        raw = raw.reshape(IMU_FRAMES, IMU_VALUES_PER_FRAME).astype(np.float64)
        accel = (raw[:, :3] - self._accel_offset) * self._accel_scale
        gyro = (raw[:, 3:] - self._gyro_offset) * self._gyro_scale
        extras = self._standard_extras(data)
        if len(data) > INPUT_REPORT_SIZE:
            extras = MappingProxyType({**extras, "mcu_data_len": len(data) - INPUT_REPORT_SIZE})
        message = f"{data[0]:#04x}"
        base = timer * self._samples_per_tick
        out: list[Decoded] = []
        initialising_extras: Mapping[str, Any] | None = None  # built once per report, only while needed
        for k in range(IMU_FRAMES):
            counter = base + k
            t_ns = counter * IMU_SAMPLE_PERIOD_NS
            q = self.ahrs.update(t_ns, gyro[k], accel[k])
            if not quat_valid(q):
                self.errors.count("non_unit_quaternion", "AHRS output")
                continue
            q = q / np.linalg.norm(q)
            sample_extras = extras
            if self.ahrs.initialising:  # the orientation is still converging: the preview shows it
                if initialising_extras is None:
                    initialising_extras = MappingProxyType({**extras, INITIALISING_EXTRA: True})
                sample_extras = initialising_extras
            out.append(Sample(KIND, self.device_id, counter, t_ns, ("imu",), message, quaternion=q,
                              acceleration=accel[k], rate_of_turn=gyro[k], extras=sample_extras))
        return out

    def _timer_plausible(self, raw: int) -> bool:
        last = self.tracker.last
        if last is None:
            return True
        suspect, self._suspect_timer = self._suspect_timer, None
        if suspect is not None and 0 < (raw - suspect) % TIMER_MODULUS <= TIMER_CONFIRM_WINDOW_TICKS:
            return True  # the jump was real (a link dropout): follow it
        step = (raw - last) % TIMER_MODULUS
        if TIMER_JUMP_CONFIRM_TICKS < step <= TIMER_MODULUS // 2:
            self._suspect_timer = raw
            self.errors.count("timer_jump", f"timer {last % TIMER_MODULUS} -> {raw}")
            return False
        return True

    def _reply(self, data: bytes) -> list[Decoded]:
        ack, subcmd = data[REPLY_ACK_OFFSET], data[REPLY_SUBCMD_OFFSET]
        payload = bytes(data[REPLY_DATA_OFFSET:])
        acked = bool(ack & REPLY_ACK_BIT)
        content: dict[str, Any] = {"subcommand": subcmd, "ack": acked, "ack_byte": ack,
                                   "buttons": _buttons(data), **parse_power(data[2])}
        spi_address = None
        if acked and subcmd == SUBCMD_DEVICE_INFO:
            content.update(self._device_info(payload))
        elif acked and subcmd == SUBCMD_SPI_READ:
            spi = self._spi_read(payload)
            if spi is None:
                return []
            spi_address = spi["address"]
            content.update(spi)
        elif payload.rstrip(b"\x00"):
            content["data"] = payload.rstrip(b"\x00").hex()
        if acked:
            self._acknowledge(subcmd, spi_address)
        content["state"] = self.state
        return [DeviceMessage(KIND, self.device_id, "subcommand_reply", content)]

    def _acknowledge(self, subcmd: int, spi_address: int | None) -> None:
        if not self._queue:
            return
        head = self._queue[0]
        if head.subcmd != subcmd or (head.spi_address is not None and head.spi_address != spi_address):
            return  # a reply to something else (another host, an earlier retry): not ours
        self._queue.pop(0)
        if not self._queue:
            self.state = STATE_READY
        elif not self.pipelined:
            self._send(self._queue[0])

    def _device_info(self, payload: bytes) -> dict[str, Any]:
        if len(payload) < 10:
            self.errors.count("bad_length", "device info reply")
            return {}
        info = {"firmware": f"{payload[0]}.{payload[1]:02x}",
                "controller": DEVICE_TYPES.get(payload[2], "unknown"),
                "mac": ":".join(f"{b:02X}" for b in payload[4:10])}  # big-endian in current notes
        self.device_info = info
        if self._auto_side and info["controller"] != "unknown":
            self.side = info["controller"]
            self._button_cache.clear()
            self._update_scale()
        return info

    def _spi_read(self, payload: bytes) -> dict[str, Any] | None:
        if len(payload) < _SPI_ECHO.size:
            self.errors.count("bad_length", "SPI reply without address echo")
            return None
        address, length = _SPI_ECHO.unpack_from(payload)
        flash = payload[_SPI_ECHO.size:_SPI_ECHO.size + length]
        if len(flash) < length:
            self.errors.count("bad_length", f"SPI reply of {len(flash)} bytes, echo says {length}")
            return None
        out: dict[str, Any] = {"address": address, "length": length, "data": flash.hex()}
        cal_bytes = None
        if address == SPI_FACTORY_IMU_CAL and length >= IMU_CAL_SIZE:
            cal_bytes = flash[:IMU_CAL_SIZE]
        elif address == SPI_USER_IMU_CAL and length >= len(USER_CAL_MAGIC) + IMU_CAL_SIZE:
            if flash[:2] == USER_CAL_MAGIC:
                cal_bytes = flash[2:2 + IMU_CAL_SIZE]
            else:
                out["user_calibration"] = False  # no user calibration stored (erased flash reads FF)
        if cal_bytes is not None:
            cal = ImuCalibration.from_bytes(cal_bytes)
            if not cal.plausible(self.gyro_cal_dps):
                self.errors.count("bad_calibration", f"SPI {address:#06x}: {cal}")
            else:
                if address == SPI_FACTORY_IMU_CAL:
                    self.factory_calibration = cal
                else:
                    self.user_calibration = cal
                    out["user_calibration"] = True
                self._update_scale()
                out["calibration"] = {"accel_origin": list(cal.accel_origin),
                                      "accel_sensitivity": list(cal.accel_sensitivity),
                                      "gyro_offset": list(cal.gyro_offset),
                                      "gyro_sensitivity": list(cal.gyro_sensitivity)}
        return out



def to_json(item: Sample | DeviceMessage) -> dict:
    t = None if item.device_time_ns is None else item.device_time_ns / NS_PER_S
    if isinstance(item, DeviceMessage):
        return {"t": t, "seq": item.counter, "message": item.message, **item.content}
    out: dict[str, Any] = {"t": t, "seq": item.counter, "report": item.message}
    for name, values in item.fields().items():
        out[name] = values[0].tolist()
    out.update(item.extras)
    out["buttons"] = dict(item.extras.get("buttons", {}))
    return out


# ---- recorded streams ---------------------------------------------------------------------------
# The calibration encode_motion writes: factory values like a real unit's (spi_flash_notes.md and
# CTCaer's dump in jc_toolkit#2), and a user calibration that differs, so a decoder that ignores
# either the calibration or the user-over-factory precedence gets the scale visibly wrong.
FACTORY_CALIBRATION = ImuCalibration((-80, -327, 224), (16384, 16384, 16384), (14, -33, -48), (13371, 13371, 13371))
USER_CALIBRATION = ImuCalibration((118, 0, -90), (16384, 16384, 16384), (12, -30, -50), (13371, 13371, 13371))


def imu_counts(acceleration: np.ndarray, rate_of_turn: np.ndarray, calibration: ImuCalibration | None, *,
               side: str = "left", accel_subtract_origin: bool = False,
               gyro_cal_dps: float = GYRO_CAL_DPS) -> np.ndarray:
    """(N, 3) m/s^2 and rad/s in the common sensor frame -> (N, 6) raw counts as the device sends them.

    calibration None: the uncalibrated default scale (what a decoder uses before SPI is read).
    """
    sign = RIGHT_SIGN if side == "right" else np.ones(3)
    if calibration is None:
        accel_g, gyro_dps = ACCEL_RAW_G_PER_COUNT, GYRO_RAW_DPS_PER_COUNT
        accel_origin = gyro_offset = np.zeros(3)
    else:
        accel_g, gyro_dps = calibration.accel_g_per_count(), calibration.gyro_dps_per_count(gyro_cal_dps)
        accel_origin = np.array(calibration.accel_origin, float) if accel_subtract_origin else np.zeros(3)
        gyro_offset = np.array(calibration.gyro_offset, float)
    accel = np.asarray(acceleration) * sign / STANDARD_GRAVITY / accel_g + accel_origin
    gyro = np.asarray(rate_of_turn) * sign / DEG / gyro_dps + gyro_offset
    return np.clip(np.round(np.concatenate([accel, gyro], axis=-1)), -32768, 32767)


def encode_motion(motion: BodyMotion, *, segment: str = "RightHand", side: str = "right",
                  include_calibration_replies: bool = True, user_calibration: bool = True,
                  start_timer: int = 0) -> list[tuple[int, bytes]]:
    """A Joy-Con strapped to ``segment`` (sensor axes = segment axes): (t_ns, input report) pairs.

    With include_calibration_replies the stream opens with the 0x21 replies to the start-up
    subcommands (device info, factory and user calibration, IMU enable, sensitivity, report mode),
    one every 15 ms; the 0x30 reports that follow (every 15 ms, 3 IMU frames 5 ms apart) are
    scaled with the calibration those replies carry.
    """
    if side not in ("left", "right", "pro"):
        raise UsageError(f"side must be left, right or pro, not {side!r}")
    rate = NS_PER_S / IMU_SAMPLE_PERIOD_NS
    if abs(motion.rate_hz - rate) > 1e-6:
        motion = motion.at_rate(rate)
    s = motion.segment_index(segment)
    if include_calibration_replies:
        cal: ImuCalibration | None = USER_CALIBRATION if user_calibration else FACTORY_CALIBRATION
    else:
        cal = None  # no replies: the stream is scaled as an uncalibrated decoder reads it
    counts = imu_counts(motion.acceleration[:, s], motion.rate_of_turn[:, s], cal, side=side)
    out: list[tuple[int, bytes]] = []
    timer = start_timer
    t_ns = 0
    if include_calibration_replies:
        user = (USER_CAL_MAGIC + USER_CALIBRATION.to_bytes()) if user_calibration else b"\xff" * (2 + IMU_CAL_SIZE)
        replies = [
            encode_device_info_reply(timer, side),
            encode_spi_read_reply(timer, SPI_FACTORY_IMU_CAL, FACTORY_CALIBRATION.to_bytes()),
            encode_spi_read_reply(timer, SPI_USER_IMU_CAL, user),
            encode_subcommand_reply(timer, SUBCMD_ENABLE_IMU),
            encode_subcommand_reply(timer, SUBCMD_IMU_SENSITIVITY),
            encode_subcommand_reply(timer, SUBCMD_SET_REPORT_MODE),
        ]
        for reply in replies:
            out.append((t_ns, reply[:1] + bytes((timer & 0xFF,)) + reply[2:]))
            timer += IMU_FRAMES
            t_ns += REPORT_PERIOD_NS
    n_reports = counts.shape[0] // IMU_FRAMES
    battery = 8
    for i in range(n_reports):
        frames = counts[i * IMU_FRAMES:(i + 1) * IMU_FRAMES]
        if i and i % 4000 == 0:  # a minute of reports per battery step: slow, realistic drain
            battery = max(2, battery - 2)
        out.append((t_ns, encode_input_report_0x30(timer, frames, battery_level=battery)))
        timer += IMU_FRAMES
        t_ns += REPORT_PERIOD_NS
    return out

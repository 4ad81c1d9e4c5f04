"""Xsens MTi over serial: the Xbus protocol (MTData2 measurements, control messages, handshake).

Sans-I/O: ``Decoder.feed(bytes)`` returns samples and messages, the command builders return bytes.
Nothing here opens a port.

Frame (Xsens "MT Low Level Communication Protocol Documentation"): 0xFA preamble, 0xFF bus id,
message id, length byte, data, checksum; a length byte of 0xFF announces an extended length (u16
big-endian) with the data at offset 6. Bus id through checksum sum to 0 modulo 256.

Units and frames of what the decoder emits (the project's conventions, core.conventions):
- quaternion (w, x, y, z): sensor frame S in the world (ENU). Xsens outputs in NED or NWU are moved
  to ENU by a left multiplication, q_enu = q_(frame->enu) * q_frame: the sensor axes S do not change
  with the chosen earth frame, only the reference frame L does. That is how the Xsens Device API
  converts between its own frames (xsdatapacket.c, preRotFromXdi: "rotate from coordinate system
  actual to desired when used as the left side in a quaternion multiplication"; q_ned2enu =
  (0, sqrt(1/2), sqrt(1/2), 0), q_nwu2enu = (sqrt(1/2), 0, 0, sqrt(1/2))), and what the MTi User
  Manual says: NWU and NED are a different local frame L applied through RotLocal, the sensor-fixed
  frame S stays the one drawn on the housing. Those quaternions are exactly
  core.conventions.FRAME_TO_WORLD["NED"/"NWU"], applied with core.rotations.quat_to_world.
- acceleration, rate_of_turn, magnetic_field, delta_v, delta_q: sensor frame S (so never converted),
  m/s^2, rad/s, Xsens arbitrary units (normalised to ~1), m/s, unit quaternion.
- free_acceleration: m/s^2 in the world (the earth frame L converted to ENU, gravity removed).
  Sources differ on the frame bits here: protocols.md gives bits 2-3 as the frame for every data id,
  the MT Low Level Communication Protocol (rev. W: "ENU/NWU/NED mask is available for orientation
  only") for orientations alone. Both readings are served: 0x4030 is ENU, and 0x4034/0x4038 (which a
  device following the LL document never sends) are read as NED/NWU. Sensor-frame data ids with
  frame bits set are unknown data ids.
- extras["rotation_matrix"]: 3x3 row-major matrix R with v_world = R v_sensor (world = ENU).
  Xsens sends the nine values column by column (a, b, c = first column; the Device API reads them
  with "remember to use column major order in the xbus message"); the decoder transposes them.
- extras["euler_angles"]: (roll, pitch, yaw) in RADIANS (SI) in the ENU world, Xsens' aerospace
  sequence R = Rz(yaw) Ry(pitch) Rx(roll). The device sends degrees.
- extras["temperature"] degC, extras["baro_pressure"] Pa (int), extras["status_word"] (int bit field),
  extras["packet_counter"] and extras["sample_time_fine"] raw as sent.

Sample.counter is PacketCounter unwrapped across its 65536 wrap (without a PacketCounter, the
decoder's own count of MTData2 messages); device_time_ns is SampleTimeFine (100 us ticks) unwrapped
across its u32 wrap, or None without one.

An MTData2 message that repeats the last PacketCounter is a duplicate and one with an older
PacketCounter is stale: neither is emitted (a sample is emitted once, in order), and both are
counted in ``duplicates`` and ``stale`` beside ``gaps`` (devices.base.SequenceTracker). Three stale
messages in a row that count on from each other are a PacketCounter that started again (the MTi was
reset): counted as error "counter_restart", and the counter goes on from the last one emitted.

Decode errors counted in ``Decoder.errors``: "checksum", "bad_length" (length field above the
protocol maximum, an item size that does not fit its data id or overruns the payload, a control
message of the wrong size), "resync" (one per run of skipped bytes), "truncated" (finish() with a
partial frame), "unknown_data_id", "unknown_message", "non_finite" (the item is dropped, the rest of
the sample kept), "non_unit_quaternion" (dropped), "bad_rotation_matrix" (dropped), "handshake"
(an output-configuration echo that differs from what was sent), "counter_restart" (see above).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from core.conventions import DEG, FRAME_TO_WORLD, NS_PER_S, QUATERNION_NORM_TOLERANCE
from core.errors import UsageError
from core.rotations import (
    matrix_to_quat,
    quat_conjugate,
    quat_from_axis_angle,
    quat_from_euler,
    quat_multiply,
    quat_to_euler,
    quat_to_matrix,
)
from core.samples import DeviceMessage, Sample
from devices.base import COUNTER_RESTART_RUN, DecoderBase, ReplyTimeout, SequenceTracker

KIND = "xbus"

# Factory setting: 115200 bps, 8 data bits, no parity, 1 stop bit, no flow control (MTi and MTx User
# Manual MT0100P, 5.7 "Default Serial Connection Settings"; Xsens FAQ "What serial communication
# settings are used by Xsens products"). 921600 is what 400 Hz with several outputs needs.
DEFAULT_BAUD = 115200

# USB ids for discovery, (vendor, product, description).
# Direct-USB MTi: Linux drivers/usb/serial/xsens_mt.c (written by Xsens).
# Converters and boards: Linux drivers/usb/serial/ftdi_sio_ids.h ("Xsens Technologies BV products"
# and "Xsens devices using FTDI VID").
XSENS_VID = 0x2639
FTDI_VID = 0x0403
USB_IDS: tuple[tuple[int, int, str], ...] = (
    (XSENS_VID, 0x0001, "Xsens MTi-10 IMU"),
    (XSENS_VID, 0x0002, "Xsens MTi-20 VRU"),
    (XSENS_VID, 0x0003, "Xsens MTi-30 AHRS"),
    (XSENS_VID, 0x0011, "Xsens MTi-100 IMU"),
    (XSENS_VID, 0x0012, "Xsens MTi-200 VRU"),
    (XSENS_VID, 0x0013, "Xsens MTi-300 AHRS"),
    (XSENS_VID, 0x0017, "Xsens MTi-G-700 GPS/INS"),
    (XSENS_VID, 0x0300, "Xsens Motion Tracker Development Board"),
    (XSENS_VID, 0x0301, "Xsens MTi USB converter"),
    (XSENS_VID, 0xD00D, "Xsens USB-serial converter"),
    (FTDI_VID, 0xD388, "Xsens USB converter (FTDI)"),
    (FTDI_VID, 0xD38B, "Xsens USB-serial converter (FTDI)"),
)

# ---- framing --------------------------------------------------------------------------------------
PREAMBLE = 0xFA
BUS_ID_MASTER = 0xFF  # the MTi answers as the bus master; the only bus id a stand-alone MTi uses
EXTENDED_LENGTH = 0xFF  # a length byte of 0xFF: a u16 length follows
MAX_STANDARD_LENGTH = 254  # the largest length one byte can carry, 0xFF being the escape
# MT Low Level Communication Protocol: an extended message carries at most 2048 data bytes. Longer
# length fields are corrupt; refusing them keeps a false preamble from stalling the stream.
MAX_DATA_LENGTH = 2048
STANDARD_HEADER = 4  # FA FF mid len
EXTENDED_HEADER = 6  # FA FF mid FF lenH lenL

# ---- message ids (MT Low Level Communication Protocol; protocols.md) -------------------------------
MID_REQ_DID = 0x00
MID_DEVICE_ID = 0x01
MID_INIT_MT = 0x02
MID_INIT_MT_RESULTS = 0x03
MID_REQ_CONFIGURATION = 0x0C
MID_CONFIGURATION = 0x0D
MID_GOTO_MEASUREMENT = 0x10
MID_GOTO_MEASUREMENT_ACK = 0x11
MID_REQ_FW_REV = 0x12
MID_FIRMWARE_REV = 0x13
MID_SET_BAUDRATE = 0x18
MID_SET_BAUDRATE_ACK = 0x19
MID_GOTO_CONFIG = 0x30
MID_GOTO_CONFIG_ACK = 0x31
MID_MTDATA2 = 0x36
MID_WAKEUP = 0x3E
MID_WAKEUP_ACK = 0x3F
MID_RESET = 0x40
MID_RESET_ACK = 0x41
MID_ERROR = 0x42
MID_REQ_FILTER_PROFILES = 0x62
MID_AVAILABLE_FILTER_PROFILES = 0x63
MID_SET_STRING_OUTPUT_TYPE = 0x8E
MID_SET_STRING_OUTPUT_TYPE_ACK = 0x8F
MID_SET_OUTPUT_CONFIGURATION = 0xC0
MID_OUTPUT_CONFIGURATION = 0xC1

# Error codes of the Error message (0x42): Xsens XsResultValue (xsresultvalue.h), the values a
# device itself sends. 0x28 (device error) carries a u32 XsDeviceErrorType after the code.
ERROR_CODES: dict[int, tuple[str, str]] = {
    0x01: ("no_bus", "no bus communication possible"),
    0x02: ("bus_not_ready", "InitBus and/or SetBID are not issued"),
    0x03: ("invalid_period", "period sent is invalid"),
    0x04: ("invalid_message", "the message is invalid or not implemented"),
    0x10: ("init_bus_fail_1", "a slave did not respond to WaitForSetBID"),
    0x11: ("init_bus_fail_2", "an incorrect answer received after WaitForSetBID"),
    0x12: ("init_bus_fail_3", "after four bus-scans still undetected Motion Trackers"),
    0x14: ("set_bid_fail_1", "no reply to SetBID message during SetBID procedure"),
    0x15: ("set_bid_fail_2", "other than SetBIDAck received"),
    0x18: ("measurement_fail_1", "timer overflow: period too short to collect all data"),
    0x19: ("measurement_fail_2", "Motion Tracker responds with other than SlaveData message"),
    0x1A: ("measurement_fail_3", "total bytes of data exceed 255 bytes"),
    0x1B: ("measurement_fail_4", "timer overflows during measurement"),
    0x1C: ("measurement_fail_5", "timer overflows during measurement"),
    0x1D: ("measurement_fail_6", "no correct response from Motion Tracker during measurement"),
    0x1E: ("timer_overflow", "timer overflows during measurement"),
    0x20: ("baudrate_invalid", "baud rate does not comply with valid range"),
    0x21: ("invalid_parameter", "an invalid parameter is supplied"),
    0x23: ("measurement_fail_7", "TX PC buffer is full"),
    0x24: ("measurement_fail_8", "TX PC buffer overflow, cannot fit full message"),
    0x25: ("wireless_fail", "wireless subsystem failed"),
    0x28: ("device_error", "the device generated an error, try updating the firmware"),
    0x29: ("data_overflow", "the device generates more data than the bus can carry (baud rate too low)"),
    0x2A: ("buffer_overflow", "the sample buffer of the device was full during a communication outage"),
    0x2B: ("external_trigger_error", "the external trigger is not behaving as configured"),
    0x2C: ("sample_stream_error", "the sample stream detected an error in the ordering of sample data"),
    0x2D: ("power_dip", "a dip in the power supply was detected and recovered from"),
    0x2E: ("power_overcurrent", "a current limiter has been activated, shutting down the device"),
    0x2F: ("overheating", "device temperature is not within operational limits"),
    0x30: ("battery_low", "battery level reached lower limit"),
    0x31: ("invalid_filter_profile", "specified filter profile is not available on the device"),
    0x32: ("invalid_stored_settings", "the settings stored in non-volatile memory are invalid"),
    0x33: ("access_denied", "request for control of the device was denied"),
    0x34: ("file_error", "failure reading, writing, opening or closing a file"),
    0x35: ("output_config_error", "erroneous output configuration, device can not go to measurement"),
}
ERROR_DEVICE_ERROR = 0x28
# XsDeviceErrorType, the u32 after code 0x28.
DEVICE_ERROR_TYPES = {
    0: "unknown", 1: "imcu_timeout", 2: "imcu_settings_invalid", 3: "imcu_settings_failure",
    4: "imcu_emts_write_failure", 5: "imcu_emts_read_failure", 6: "dsp_crashed",
    7: "dsp_booting_timeout", 8: "dsp_settings_invalid",
}

# SetBaudrate codes (Xsens XsBaudCode, xsbaudcode.h). 0x80 is the legacy code for 921600.
BAUD_CODES: dict[int, int] = {
    4800: 0x0B, 9600: 0x09, 19200: 0x07, 38400: 0x05, 57600: 0x04, 115200: 0x02, 230400: 0x01,
    460800: 0x00, 921600: 0x0A, 2000000: 0x0C, 3500000: 0x0E, 4000000: 0x0D,
}
BAUD_FROM_CODE: dict[int, int] = {code: baud for baud, code in BAUD_CODES.items()} | {0x80: 921600}

# ---- MTData2 data ids --------------------------------------------------------------------------
PRECISION_MASK = 0x0003
FRAME_MASK = 0x000C
PRECISIONS = {"float32": 0x0, "fp1220": 0x1, "fp1632": 0x2, "float64": 0x3}
FRAMES = {"ENU": 0x0, "NED": 0x4, "NWU": 0x8}
OUTPUT_RATE_EVERY_SAMPLE = 0xFFFF  # SetOutputConfiguration rate: output with every sample
FP1220_SCALE = 1 << 20  # fixed 12.20: i32 / 2^20
FP1632_SCALE = 1 << 32  # fixed 16.32: i16 integer part, u32 fraction / 2^32
FP1220_LIMIT = 2048.0  # 12 signed integer bits
FP1632_LIMIT = 32768.0  # 16 signed integer bits
SAMPLE_TIME_FINE_HZ = 10_000  # SampleTimeFine ticks per second (100 us; confirmed by the real recording)
SAMPLE_TIME_FINE_NS = NS_PER_S // SAMPLE_TIME_FINE_HZ
PACKET_COUNTER_MODULUS = 1 << 16
SAMPLE_TIME_FINE_MODULUS = 1 << 32


@dataclass(frozen=True)
class DataType:
    """One MTData2 quantity: its group id, JSON/extras name, value count and how its frame works.

    kind: "u16"/"u32" (integers, no format bits), "real" (sensor frame: precision bits only),
    "world" (a vector in the earth frame: precision and frame bits), "quaternion", "matrix",
    "euler" (orientation: precision and frame bits).
    """

    group: int
    name: str
    count: int
    kind: str


DATA_TYPES: tuple[DataType, ...] = (
    DataType(0x0810, "temperature", 1, "real"),  # degC
    DataType(0x1020, "packet_counter", 1, "u16"),
    DataType(0x1060, "sample_time_fine", 1, "u32"),
    DataType(0x2010, "quaternion", 4, "quaternion"),
    DataType(0x2020, "rotation_matrix", 9, "matrix"),
    DataType(0x2030, "euler_angles", 3, "euler"),  # wire: degrees roll, pitch, yaw
    DataType(0x3010, "baro_pressure", 1, "u32"),  # Pa
    DataType(0x4010, "delta_v", 3, "real"),  # m/s, sensor frame
    DataType(0x4020, "acceleration", 3, "real"),  # m/s^2, sensor frame
    DataType(0x4030, "free_acceleration", 3, "world"),  # m/s^2, earth frame
    DataType(0x8020, "rate_of_turn", 3, "real"),  # rad/s, sensor frame
    DataType(0x8030, "delta_q", 4, "real"),  # unit quaternion, sensor frame
    DataType(0xC020, "magnetic_field", 3, "real"),  # arbitrary units, sensor frame
    DataType(0xE020, "status_word", 1, "u32"),
)
DATA_TYPE_BY_NAME = {t.name: t for t in DATA_TYPES}
DATA_TYPE_BY_GROUP = {t.group: t for t in DATA_TYPES}

# Frame -> ENU, as a quaternion (for orientations) and a matrix (for earth-frame vectors).
_FRAME_MATRIX = {code: FRAME_TO_WORLD[name] for name, code in FRAMES.items()}
_FRAME_QUAT = {code: tuple(float(v) for v in matrix_to_quat(m)) for code, m in _FRAME_MATRIX.items()}

_ITEM_HEADER = struct.Struct(">HB")


def _value_format(precision: str, count: int) -> str:
    return {"float32": "f", "fp1220": "i", "fp1632": "Ih", "float64": "d"}[precision] * count


def data_id(name: str, *, precision: str = "float32", frame: str = "ENU") -> int:
    """The full MTData2 data id of quantity ``name`` in ``precision`` and ``frame``."""
    try:
        dtype = DATA_TYPE_BY_NAME[name]
    except KeyError:
        raise UsageError(f"unknown MTData2 quantity {name!r}; known: {', '.join(DATA_TYPE_BY_NAME)}") from None
    if precision not in PRECISIONS:
        raise UsageError(f"unknown precision {precision!r}; known: {', '.join(PRECISIONS)}")
    if frame not in FRAMES:
        raise UsageError(f"unknown frame {frame!r}; known: {', '.join(FRAMES)}")
    if dtype.kind in ("u16", "u32"):
        return dtype.group
    if dtype.kind == "real":
        return dtype.group | PRECISIONS[precision]  # sensor-frame data: the frame does not apply
    return dtype.group | PRECISIONS[precision] | FRAMES[frame]


# ---- the per-data-id decode table ---------------------------------------------------------------
@dataclass(frozen=True)
class _ItemCodec:
    dtype: DataType
    size: int
    unpack: Callable[[bytes, int], tuple]  # precompiled Struct.unpack_from
    precision: str | None
    frame: int
    # 0: needs _item_value; fast paths for floats that need no frame change nor scaling:
    # 1 integer, 2 float scalar, 3 float vector, 4 float unit quaternion
    fast: int = 0


def _fast_path(dtype: DataType, precision: str | None, frame: int = 0) -> int:
    if precision is None:
        return 1
    if precision not in ("float32", "float64") or frame or dtype.kind in ("matrix", "euler"):
        return 0
    if dtype.kind == "quaternion" or dtype.name == "delta_q":
        return 4
    return 2 if dtype.count == 1 else 3


def _build_item_table() -> dict[int, _ItemCodec]:
    table: dict[int, _ItemCodec] = {}
    for dtype in DATA_TYPES:
        if dtype.kind in ("u16", "u32"):
            s = struct.Struct(">H" if dtype.kind == "u16" else ">I")
            table[dtype.group] = _ItemCodec(dtype, s.size, s.unpack_from, None, 0, _fast_path(dtype, None))
            continue
        frames = (0,) if dtype.kind == "real" else tuple(FRAMES.values())
        for precision, pcode in PRECISIONS.items():
            s = struct.Struct(">" + _value_format(precision, dtype.count))
            for fcode in frames:
                table[dtype.group | pcode | fcode] = _ItemCodec(dtype, s.size, s.unpack_from, precision, fcode,
                                                                _fast_path(dtype, precision, fcode))
    return table


ITEM_TABLE = _build_item_table()


def _reals(codec: _ItemCodec, raw: tuple) -> tuple[float, ...]:
    """Raw struct values -> floats for the codec's precision."""
    precision = codec.precision
    if precision == "float32" or precision == "float64":
        return raw
    if precision == "fp1220":
        return tuple(v / FP1220_SCALE for v in raw)
    # fp1632: (u32 fraction, i16 integer) pairs; value = integer + fraction / 2^32
    return tuple(raw[i + 1] + raw[i] / FP1632_SCALE for i in range(0, len(raw), 2))


def _finite(values: Sequence[float]) -> bool:
    isfinite = math.isfinite
    for v in values:
        if not isfinite(v):
            return False
    return True


def _qmul(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    """Hamilton product of two single quaternions, without numpy's per-call overhead."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


# Quaternions already unit to the resolution of the wire format (fixed 12.20 gives ~1e-6) are kept
# bit-exact, so that re-encoding reproduces the device's bytes; others within the project tolerance
# are renormalised.
_QUAT_EXACT_TOLERANCE = 1e-5


def _unit_quaternion(q: Sequence[float]) -> tuple[float, ...] | None:
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    error = abs(norm - 1.0)
    if error <= _QUAT_EXACT_TOLERANCE:
        return tuple(q)
    if error <= QUATERNION_NORM_TOLERANCE:
        return tuple(v / norm for v in q)
    return None


def _euler_to_quat(euler_rad: Sequence[float]) -> np.ndarray:
    """Xsens (roll, pitch, yaw), R = Rz(yaw) Ry(pitch) Rx(roll) -> (w, x, y, z)."""
    roll, pitch, yaw = euler_rad
    return quat_from_euler("ZYX", np.array([yaw, pitch, roll]))


def _quat_to_euler(q: Sequence[float]) -> tuple[float, float, float]:
    yaw, pitch, roll = quat_to_euler("ZYX", np.asarray(q, dtype=np.float64))
    return float(roll), float(pitch), float(yaw)


def _rotation_valid(r: np.ndarray) -> bool:
    return bool(np.allclose(r @ r.T, np.eye(3), atol=QUATERNION_NORM_TOLERANCE)
                and abs(np.linalg.det(r) - 1.0) <= QUATERNION_NORM_TOLERANCE)


# ---- framing and message encoders ---------------------------------------------------------------
def checksum(body: bytes) -> int:
    """Checksum byte for ``body`` = bus id, mid, length byte(s) and data."""
    return (-sum(body)) & 0xFF


def encode_message(mid: int, data: bytes = b"", *, bus_id: int = BUS_ID_MASTER) -> bytes:
    """One Xbus frame; the extended length form is used for more than 254 data bytes."""
    if not 0 <= mid <= 0xFF:
        raise UsageError(f"message id {mid} is not a byte")
    if len(data) > MAX_DATA_LENGTH:
        raise UsageError(f"{len(data)} data bytes exceed the Xbus maximum of {MAX_DATA_LENGTH}")
    if len(data) <= MAX_STANDARD_LENGTH:
        body = bytes((bus_id, mid, len(data))) + data
    else:
        body = bytes((bus_id, mid, EXTENDED_LENGTH)) + struct.pack(">H", len(data)) + data
    return bytes((PREAMBLE,)) + body + bytes((checksum(body),))


def _encode_reals(values: Sequence[float], precision: str) -> bytes:
    n = len(values)
    if precision == "float32":
        return struct.pack(f">{n}f", *values)
    if precision == "float64":
        return struct.pack(f">{n}d", *values)
    if precision == "fp1220":
        if any(abs(v) >= FP1220_LIMIT for v in values):
            raise UsageError(f"value out of the fixed 12.20 range +-{FP1220_LIMIT}: {values}")
        return struct.pack(f">{n}i", *(int(round(v * FP1220_SCALE)) for v in values))
    if precision == "fp1632":
        if any(abs(v) >= FP1632_LIMIT for v in values):
            raise UsageError(f"value out of the fixed 16.32 range +-{FP1632_LIMIT}: {values}")
        out = bytearray()
        for v in values:
            fixed = int(round(v * FP1632_SCALE))  # 48-bit two's complement: integer part = high 16 bits
            out += struct.pack(">Ih", fixed & 0xFFFFFFFF, fixed >> 32)
        return bytes(out)
    raise UsageError(f"unknown precision {precision!r}")


def encode_item(did: int, value: Any) -> bytes:
    """One MTData2 item (data id, size, data) for ``value`` given in the project's conventions.

    Orientations and earth-frame vectors are given in the ENU world and converted into the frame the
    data id names; rotation_matrix is a 3x3 row-major world matrix; euler_angles are radians.
    """
    codec = ITEM_TABLE.get(did)
    if codec is None:
        raise UsageError(f"data id 0x{did:04X} is not one this codec knows")
    dtype = codec.dtype
    if dtype.kind == "u16":
        data = struct.pack(">H", int(value) & 0xFFFF)
    elif dtype.kind == "u32":
        data = struct.pack(">I", int(value) & 0xFFFFFFFF)
    else:
        frame = codec.frame
        if dtype.kind == "quaternion":
            q = np.asarray(value, dtype=np.float64).reshape(4)
            if frame:
                q = np.asarray(_qmul(quat_conjugate(np.array(_FRAME_QUAT[frame])), q))
            values = [float(v) for v in q]
        elif dtype.kind == "matrix":
            r = np.asarray(value, dtype=np.float64).reshape(3, 3)
            if frame:
                r = _FRAME_MATRIX[frame].T @ r
            values = [float(v) for v in r.T.reshape(9)]  # column-major on the wire
        elif dtype.kind == "euler":
            e = [float(v) for v in np.asarray(value, dtype=np.float64).reshape(3)]
            if frame:
                q = _qmul(quat_conjugate(np.array(_FRAME_QUAT[frame])), _euler_to_quat(e))
                e = list(_quat_to_euler(q))
            values = [v / DEG for v in e]
        elif dtype.kind == "world":
            v = np.asarray(value, dtype=np.float64).reshape(3)
            if frame:
                v = _FRAME_MATRIX[frame].T @ v
            values = [float(x) for x in v]
        else:
            values = [float(x) for x in np.asarray(value, dtype=np.float64).reshape(dtype.count)]
        data = _encode_reals(values, codec.precision)
    return _ITEM_HEADER.pack(did, len(data)) + data


def encode_mtdata2_payload(items: Iterable[tuple[int | str, Any]], *, precision: str = "float32",
                           frame: str = "ENU") -> bytes:
    """The MTData2 payload of ``items``: (data id or quantity name, value); names take the
    precision and frame given here, numeric data ids carry their own."""
    out = bytearray()
    for key, value in items:
        did = data_id(key, precision=precision, frame=frame) if isinstance(key, str) else int(key)
        out += encode_item(did, value)
    return bytes(out)


def encode_mtdata2(items: Iterable[tuple[int | str, Any]] | Mapping[str, Any], *, precision: str = "float32",
                   frame: str = "ENU") -> bytes:
    """A whole MTData2 frame (0x36) of ``items`` (see encode_mtdata2_payload); a mapping of
    quantity name -> value is accepted too and encoded in its order."""
    pairs = items.items() if isinstance(items, Mapping) else items
    return encode_message(MID_MTDATA2, encode_mtdata2_payload(pairs, precision=precision, frame=frame))


# ---- command builders ---------------------------------------------------------------------------
def go_to_config() -> bytes:
    return encode_message(MID_GOTO_CONFIG)


def go_to_measurement() -> bytes:
    return encode_message(MID_GOTO_MEASUREMENT)


def req_device_id() -> bytes:
    return encode_message(MID_REQ_DID)


def init_mt() -> bytes:
    return encode_message(MID_INIT_MT)


def req_configuration() -> bytes:
    return encode_message(MID_REQ_CONFIGURATION)


def req_firmware_revision() -> bytes:
    return encode_message(MID_REQ_FW_REV)


def wake_up_ack() -> bytes:
    """The answer to the device's WakeUp: keeps it in configuration mode instead of measuring."""
    return encode_message(MID_WAKEUP_ACK)


def reset() -> bytes:
    return encode_message(MID_RESET)


def req_available_filter_profiles() -> bytes:
    return encode_message(MID_REQ_FILTER_PROFILES)


def set_baudrate(baud: int) -> bytes:
    """SetBaudrate; takes effect after a Reset (or on leaving configuration mode, per device)."""
    try:
        return encode_message(MID_SET_BAUDRATE, bytes((BAUD_CODES[baud],)))
    except KeyError:
        raise UsageError(f"baud rate {baud} is not an Xbus rate; known: {sorted(BAUD_CODES)}") from None


def set_string_output_type(output_type: int) -> bytes:
    """SetStringOutputType (u16 bit field of NMEA strings; 0 = none, binary Xbus only)."""
    if not 0 <= output_type <= 0xFFFF:
        raise UsageError(f"string output type {output_type} is not a u16")
    return encode_message(MID_SET_STRING_OUTPUT_TYPE, struct.pack(">H", output_type))


def output_configuration_payload(configuration: Iterable[tuple[int, int]]) -> bytes:
    out = bytearray()
    for did, rate in configuration:
        if not (0 <= did <= 0xFFFF and 0 <= rate <= 0xFFFF):
            raise UsageError(f"output configuration entry ({did}, {rate}) is not two u16 values")
        out += struct.pack(">HH", did, rate)
    return bytes(out)


def set_output_configuration(configuration: Iterable[tuple[int, int]]) -> bytes:
    """SetOutputConfiguration: (data id, rate in Hz) pairs; OUTPUT_RATE_EVERY_SAMPLE = with every sample."""
    return encode_message(MID_SET_OUTPUT_CONFIGURATION, output_configuration_payload(configuration))


# ---- control message decoders (data bytes -> JSON-ready content) --------------------------------
def _hex(data: bytes) -> str:
    return data.hex(" ").upper()


def _device_id_content(data: bytes) -> dict:
    if len(data) not in (4, 8):
        raise ValueError("device id is 4 or 8 bytes")
    value = int.from_bytes(data, "big")
    return {"device_id": f"{value:0{2 * len(data)}X}"}


def _configuration_content(data: bytes) -> dict:
    # MT Low Level Communication Protocol, Configuration (0x0D): master device id u32, sampling
    # period u16 (115.2 kHz ticks), output skip factor u16, SyncIn mode/skip/offset, 8-byte date and
    # time strings, reserved, number of devices u16 at 96, then per device its id and output mode.
    content: dict[str, Any] = {"data_hex": _hex(data)}
    if len(data) >= 98:
        master, period, skip = struct.unpack_from(">IHH", data, 0)
        content.update(master_device_id=f"{master:08X}", sampling_period=period, output_skip_factor=skip,
                       date=data[16:24].decode("ascii", "replace").strip("\x00 "),
                       time=data[24:32].decode("ascii", "replace").strip("\x00 "),
                       number_of_devices=struct.unpack_from(">H", data, 96)[0])
    return content


def _firmware_content(data: bytes) -> dict:
    if len(data) < 3:
        raise ValueError("firmware revision is at least 3 bytes")
    content: dict[str, Any] = {"major": data[0], "minor": data[1], "revision": data[2],
                               "version": f"{data[0]}.{data[1]}.{data[2]}"}
    if len(data) >= 11:  # newer firmware adds build number and source revision (u32 each)
        content["build"], content["scm_revision"] = struct.unpack_from(">II", data, 3)
    return content


def _baudrate_content(data: bytes) -> dict:
    if not data:
        return {}  # a request (ReqBaudrate) or a bare acknowledgement
    if len(data) != 1:
        raise ValueError("baud rate code is one byte")
    return {"baud_code": data[0], "baudrate": BAUD_FROM_CODE.get(data[0])}


def _error_content(data: bytes) -> dict:
    if not data:
        raise ValueError("error message without a code")
    code = data[0]
    name, description = ERROR_CODES.get(code, ("unknown", f"error code 0x{code:02X}"))
    content: dict[str, Any] = {"code": code, "name": name, "description": description}
    if code == ERROR_DEVICE_ERROR and len(data) >= 5:
        kind = struct.unpack_from(">I", data, 1)[0]
        content["device_error"] = DEVICE_ERROR_TYPES.get(kind, f"0x{kind:08X}")
    return content


FILTER_PROFILE_SIZE = 22  # type u8, version u8, 20-byte ASCII label


def _filter_profiles_content(data: bytes) -> dict:
    if len(data) % FILTER_PROFILE_SIZE:
        raise ValueError("filter profile list is not a whole number of 22-byte entries")
    profiles = []
    for off in range(0, len(data), FILTER_PROFILE_SIZE):
        label = data[off + 2:off + FILTER_PROFILE_SIZE].decode("ascii", "replace").rstrip("\x00 ")
        profiles.append({"type": data[off], "version": data[off + 1], "label": label})
    return {"profiles": profiles}


def _string_output_content(data: bytes) -> dict:
    if not data:
        return {}
    if len(data) != 2:
        raise ValueError("string output type is a u16")
    return {"string_output_type": struct.unpack(">H", data)[0]}


def _data_id_name(did: int) -> str:
    dtype = DATA_TYPE_BY_GROUP.get(did & ~(PRECISION_MASK | FRAME_MASK)) or DATA_TYPE_BY_GROUP.get(did)
    return dtype.name if dtype else f"0x{did:04X}"


def parse_output_configuration(data: bytes) -> list[tuple[int, int]]:
    if len(data) % 4:
        raise ValueError("output configuration is a list of (u16, u16)")
    return [struct.unpack_from(">HH", data, off) for off in range(0, len(data), 4)]


def _output_configuration_content(data: bytes) -> dict:
    entries = parse_output_configuration(data)
    return {"configuration": [{"data_id": f"0x{did:04X}", "name": _data_id_name(did), "rate_hz": rate}
                              for did, rate in entries]}


def _empty(data: bytes) -> dict:
    return {"data_hex": _hex(data)} if data else {}


# mid -> (message name, content decoder). Decoders raise ValueError on a payload of the wrong form;
# the Decoder counts that as "bad_length" and drops the message.
CONTROL_MESSAGES: dict[int, tuple[str, Callable[[bytes], dict]]] = {
    MID_REQ_DID: ("ReqDID", _empty),
    MID_DEVICE_ID: ("DeviceID", _device_id_content),
    MID_INIT_MT: ("InitMT", _empty),
    MID_INIT_MT_RESULTS: ("InitMTResults", lambda d: _device_id_content(d) if d else {}),
    MID_REQ_CONFIGURATION: ("ReqConfiguration", _empty),
    MID_CONFIGURATION: ("Configuration", _configuration_content),
    MID_GOTO_MEASUREMENT: ("GoToMeasurement", _empty),
    MID_GOTO_MEASUREMENT_ACK: ("GoToMeasurementAck", _empty),
    MID_REQ_FW_REV: ("ReqFWRev", _empty),
    MID_FIRMWARE_REV: ("FirmwareRevision", _firmware_content),
    MID_SET_BAUDRATE: ("SetBaudrate", _baudrate_content),
    MID_SET_BAUDRATE_ACK: ("SetBaudrateAck", _baudrate_content),
    MID_GOTO_CONFIG: ("GoToConfig", _empty),
    MID_GOTO_CONFIG_ACK: ("GoToConfigAck", _empty),
    MID_WAKEUP: ("WakeUp", _empty),
    MID_WAKEUP_ACK: ("WakeUpAck", _empty),
    MID_RESET: ("Reset", _empty),
    MID_RESET_ACK: ("ResetAck", _empty),
    MID_ERROR: ("Error", _error_content),
    MID_REQ_FILTER_PROFILES: ("ReqAvailableFilterProfiles", _empty),
    MID_AVAILABLE_FILTER_PROFILES: ("AvailableFilterProfiles", _filter_profiles_content),
    MID_SET_STRING_OUTPUT_TYPE: ("SetStringOutputType", _string_output_content),
    MID_SET_STRING_OUTPUT_TYPE_ACK: ("SetStringOutputTypeAck", _string_output_content),
    MID_SET_OUTPUT_CONFIGURATION: ("SetOutputConfiguration", _output_configuration_content),
    MID_OUTPUT_CONFIGURATION: ("OutputConfiguration", _output_configuration_content),
}

# ---- handshake states ----------------------------------------------------------------------------
STATE_PASSIVE = "passive"  # no output configuration given: decode only, send nothing
STATE_IDLE = "idle"  # configuration given, transport not opened yet
STATE_GOING_TO_CONFIG = "going_to_config"
STATE_CONFIGURING = "configuring"
STATE_GOING_TO_MEASUREMENT = "going_to_measurement"
STATE_MEASURING = "measuring"
STATE_FAILED = "failed"
# MTi acknowledgements come within milliseconds; a device still booting can take a few hundred.
REPLY_TIMEOUT_S = 0.5
REPLY_ATTEMPTS = 3
_HANDSHAKE_STATES = (STATE_GOING_TO_CONFIG, STATE_CONFIGURING, STATE_GOING_TO_MEASUREMENT)


class _Unwrap:
    """Unwraps a free-running counter of ``modulus`` (SampleTimeFine) to a monotonic integer."""

    __slots__ = ("modulus", "last", "offset")

    def __init__(self, modulus: int) -> None:
        self.modulus = modulus
        self.last: int | None = None
        self.offset = 0

    def __call__(self, raw: int) -> int:
        last = self.last
        if last is not None and raw < last and last - raw > self.modulus // 2:
            self.offset += self.modulus
        self.last = raw
        return self.offset + raw


class Decoder(DecoderBase):
    """Xbus stream decoder and (optionally) the MTi configuration handshake.

    Options (keyword-only):
      device_id: names this device in the samples.
      output_configuration: [(data id, rate Hz), ...]. Given, the decoder drives the handshake:
        on_connect() queues GoToConfig; GoToConfigAck (or the device's WakeUp, answered with
        WakeUpAck) -> SetOutputConfiguration; its echo, checked against what was sent ->
        GoToMeasurement; GoToMeasurementAck -> state "measuring". An Error message during the
        handshake -> state "failed" (the Error DeviceMessage carries the code). Without it the
        decoder is passive and on_connect() sends nothing. MTData2 decode in every state.

    Time-outs: ``pending_command`` is the command awaiting its acknowledgement. The driver's
    ``tick(now_s)`` re-sends it every REPLY_TIMEOUT_S, REPLY_ATTEMPTS sends in all, then gives up
    (state "failed", error "reply_timeout"); ``resend_pending()`` re-sends at once.
    """

    KIND = KIND
    FRAMING = "stream"

    def __init__(self, *, device_id: str = "", output_configuration: Sequence[tuple[int, int]] | None = None) -> None:
        super().__init__(device_id=device_id)
        self.tracker = SequenceTracker(modulus=PACKET_COUNTER_MODULUS, restart_after=COUNTER_RESTART_RUN,
                                       errors=self.errors, label=f"{KIND} {device_id}".rstrip())
        self._time = _Unwrap(SAMPLE_TIME_FINE_MODULUS)
        self._buffer = bytearray()
        self._discarded = 0  # bytes skipped since the last good frame
        self._message_count = 0  # MTData2 messages decoded (the counter when there is no PacketCounter)
        self.configuration: tuple[tuple[int, int], ...] | None = None
        if output_configuration is not None:
            self.configuration = tuple((int(d), int(r)) for d, r in output_configuration)
            output_configuration_payload(self.configuration)  # validates: UsageError at construction
        self.state = STATE_IDLE if self.configuration is not None else STATE_PASSIVE
        self.pending_command: bytes | None = None
        self.failure: dict | None = None
        self._reply = ReplyTimeout(REPLY_TIMEOUT_S, REPLY_ATTEMPTS)

    # ---- the Decoder surface --------------------------------------------------------------------
    def on_connect(self) -> None:
        if self.configuration is None:
            return
        self.failure = None
        self._send(go_to_config(), STATE_GOING_TO_CONFIG)

    def tick(self, now_s: float) -> None:
        """Re-send an unacknowledged handshake command, or give up after REPLY_ATTEMPTS sends."""
        if self.pending_command is None:
            return
        verdict = self._reply.check(now_s)
        if verdict == "resend":
            self.resend_pending()
        elif verdict == "give_up":
            self.errors.count("reply_timeout", f"no acknowledgement in state {self.state}")
            self.failure = {"reason": "no reply", "command": self.pending_command.hex(), "during": self.state}
            self.pending_command = None
            self.state = STATE_FAILED

    def resend_pending(self) -> bool:
        """Queue the unacknowledged handshake command again (the driver calls this on its time-out)."""
        if self.pending_command is None:
            return False
        self._outgoing.append(self.pending_command)
        return True

    def feed(self, data: bytes) -> list[Sample | DeviceMessage]:
        buf = self._buffer
        buf += data
        out: list[Sample | DeviceMessage] = []
        pos = 0
        end = len(buf)
        find = buf.find
        while True:
            start = find(PREAMBLE, pos)
            if start < 0:
                self._discarded += end - pos
                pos = end
                break
            self._discarded += start - pos
            pos = start
            if end - pos < STANDARD_HEADER:
                break
            if buf[pos + 1] != BUS_ID_MASTER:
                self._discarded += 1
                pos += 1
                continue
            length = buf[pos + 3]
            header = STANDARD_HEADER
            if length == EXTENDED_LENGTH:
                if end - pos < EXTENDED_HEADER:
                    break
                length = (buf[pos + 4] << 8) | buf[pos + 5]
                header = EXTENDED_HEADER
                if length > MAX_DATA_LENGTH:
                    self.errors.count("bad_length", f"extended length {length} > {MAX_DATA_LENGTH}")
                    self._discarded += 1
                    pos += 1
                    continue
            total = header + length + 1
            if end - pos < total:
                break
            if sum(buf[pos + 1:pos + total]) & 0xFF:
                self.errors.count("checksum", f"mid 0x{buf[pos + 2]:02X} length {length}")
                self._discarded += 1  # retry from the next byte: a real frame may start inside
                pos += 1
                continue
            if self._discarded:
                self.errors.count("resync", f"{self._discarded} bytes skipped")
                self._discarded = 0
            self._dispatch(buf[pos + 2], bytes(buf[pos + header:pos + header + length]), out)
            pos += total
        del buf[:pos]
        return out

    def finish(self) -> list[Sample | DeviceMessage]:
        buf = self._buffer
        if buf:
            if buf[0] == PREAMBLE:
                self.errors.count("truncated", f"{len(buf)} bytes of an incomplete frame at the end")
            else:
                self._discarded += len(buf)
            buf.clear()
        if self._discarded:
            self.errors.count("resync", f"{self._discarded} bytes skipped")
            self._discarded = 0
        return []

    # ---- dispatch --------------------------------------------------------------------------------
    def _dispatch(self, mid: int, data: bytes, out: list) -> None:
        if mid == MID_MTDATA2:
            sample = self._mtdata2(data)
            if sample is not None:
                out.append(sample)
            return
        entry = CONTROL_MESSAGES.get(mid)
        if entry is None:
            self.errors.count("unknown_message", f"mid 0x{mid:02X}")
            out.append(self._message(f"0x{mid:02X}", {"mid": mid, "data_hex": _hex(data)}))
            return
        name, decode = entry
        try:
            content = decode(data)
        except (ValueError, UnicodeDecodeError) as exc:
            self.errors.count("bad_length", f"{name}: {exc}")
            return
        if self.configuration is not None:
            content = self._advance_handshake(mid, data, content)
        out.append(self._message(name, content))

    def _message(self, name: str, content: Mapping[str, Any]) -> DeviceMessage:
        return DeviceMessage(device_kind=KIND, device_id=self.device_id, message=name, content=content)

    # ---- handshake -------------------------------------------------------------------------------
    def _send(self, command: bytes, state: str) -> None:
        self._outgoing.append(command)
        self.pending_command = command
        self.state = state
        self._reply.start()

    def _advance_handshake(self, mid: int, data: bytes, content: dict) -> dict:
        state = self.state
        if mid == MID_ERROR and state in _HANDSHAKE_STATES:
            self.failure = dict(content, during=state)
            self.pending_command = None
            self.state = STATE_FAILED
            return dict(content, handshake_state=state)
        if mid == MID_WAKEUP and state in (STATE_IDLE, STATE_GOING_TO_CONFIG):
            # the device just powered up: acknowledging keeps it in configuration mode
            self._outgoing.append(wake_up_ack())
            self._send(set_output_configuration(self.configuration), STATE_CONFIGURING)
        elif mid == MID_GOTO_CONFIG_ACK and state == STATE_GOING_TO_CONFIG:
            self._send(set_output_configuration(self.configuration), STATE_CONFIGURING)
        elif mid == MID_OUTPUT_CONFIGURATION and state == STATE_CONFIGURING:
            echoed = tuple(parse_output_configuration(data))
            if echoed != self.configuration:
                self.errors.count("handshake", "output configuration echo differs from what was sent")
                self.failure = {"reason": "output configuration echo differs", "during": state}
                self.pending_command = None
                self.state = STATE_FAILED
                return dict(content, handshake_state=state, matches=False)
            self._send(go_to_measurement(), STATE_GOING_TO_MEASUREMENT)
            return dict(content, matches=True)
        elif mid == MID_GOTO_MEASUREMENT_ACK and state == STATE_GOING_TO_MEASUREMENT:
            self.pending_command = None
            self.state = STATE_MEASURING
        return content

    # ---- MTData2 ---------------------------------------------------------------------------------
    def _mtdata2(self, payload: bytes) -> Sample | None:
        values: dict[str, Any] = {}
        ids: list[int] = []
        count_error = self.errors.count
        table = ITEM_TABLE
        n = len(payload)
        off = 0
        while off < n:
            # items that do not tile the payload mean a corrupt frame (bytes lost inside a frame whose
            # 8-bit checksum still passed): none of its items can be trusted, so no sample
            if n - off < 3:
                count_error("bad_length", f"{n - off} stray bytes at the end of an MTData2 payload; frame dropped")
                return None
            did, size = _ITEM_HEADER.unpack_from(payload, off)
            off += 3
            if off + size > n:
                count_error("bad_length", f"data id 0x{did:04X} size {size} overruns the payload; frame dropped")
                return None
            codec = table.get(did)
            if codec is None:
                count_error("unknown_data_id", f"0x{did:04X}")
                off += size
                continue
            if size != codec.size:
                count_error("bad_length", f"data id 0x{did:04X} size {size}, expected {codec.size}")
                off += size
                continue
            raw = codec.unpack(payload, off)
            off += size
            fast = codec.fast
            if fast == 1:
                value = raw[0]
            elif fast:
                if not _finite(raw):
                    count_error("non_finite", codec.dtype.name)
                    continue
                if fast == 3:
                    value = raw
                elif fast == 4:
                    value = _unit_quaternion(raw)
                    if value is None:
                        count_error("non_unit_quaternion", codec.dtype.name)
                        continue
                else:
                    value = raw[0]
            else:
                value = self._item_value(codec, raw)
                if value is None:
                    continue
            values[codec.dtype.name] = value
            ids.append(did)
        return self._sample(values, ids)

    def _item_value(self, codec: _ItemCodec, raw: tuple) -> Any:
        """Decoded raw values -> the value in project conventions, or None (counted) to drop it."""
        kind = codec.dtype.kind
        if codec.precision is None:
            return raw[0]
        reals = _reals(codec, raw)
        if not _finite(reals):
            self.errors.count("non_finite", codec.dtype.name)
            return None
        frame = codec.frame
        if kind == "real":
            if codec.dtype.count == 1:
                return reals[0]
            if codec.dtype.name == "delta_q":
                q = _unit_quaternion(reals)
                if q is None:
                    self.errors.count("non_unit_quaternion", "delta_q")
                return q
            return reals
        if kind == "quaternion":
            q = _unit_quaternion(reals)
            if q is None:
                self.errors.count("non_unit_quaternion", "quaternion")
                return None
            return _qmul(_FRAME_QUAT[frame], q) if frame else q
        if kind == "world":
            return tuple(_FRAME_MATRIX[frame] @ np.array(reals)) if frame else reals
        if kind == "matrix":
            r = np.array(reals).reshape(3, 3).T  # column-major on the wire
            if not _rotation_valid(r):
                self.errors.count("bad_rotation_matrix", "not orthonormal")
                return None
            if frame:
                r = _FRAME_MATRIX[frame] @ r
            r.setflags(write=False)
            return r
        # euler: degrees on the wire, radians inside
        e = tuple(v * DEG for v in reals)
        if frame:
            e = _quat_to_euler(_qmul(_FRAME_QUAT[frame], _euler_to_quat(e)))
        return e

    def _sample(self, values: dict[str, Any], ids: list[int]) -> Sample | None:
        self._message_count += 1
        raw_counter = values.get("packet_counter")
        if raw_counter is not None:
            counter = self.tracker.observe(raw_counter)
            if counter is None:
                return None  # a duplicate or stale packet: counted (and logged) by the tracker
        else:
            counter = self._message_count - 1
        ticks = values.get("sample_time_fine")
        device_time_ns = None if ticks is None else self._time(ticks) * SAMPLE_TIME_FINE_NS

        quaternion = values.get("quaternion")
        if quaternion is None:
            if "rotation_matrix" in values:
                quaternion = matrix_to_quat(values["rotation_matrix"])
            elif "euler_angles" in values:
                quaternion = _euler_to_quat(values["euler_angles"])
        extras: dict[str, Any] = {name: values[name] for name in _EXTRA_NAMES if name in values}
        extras["data_ids"] = tuple(ids)
        return Sample.trusted(
            device_kind=KIND,
            device_id=self.device_id,
            counter=counter,
            device_time_ns=device_time_ns,
            sensors=_SENSORS,
            message="MTData2",
            quaternion=_row(quaternion),
            acceleration=_row(values.get("acceleration")),
            free_acceleration=_row(values.get("free_acceleration")),
            rate_of_turn=_row(values.get("rate_of_turn")),
            magnetic_field=_row(values.get("magnetic_field")),
            extras=extras,
        )


def _row(value: Sequence[float] | np.ndarray | None) -> np.ndarray | None:
    """One sensor's vector as the read-only (1, width) float64 row a trusted Sample takes."""
    if value is None:
        return None
    row = np.array(value, dtype=np.float64).reshape(1, -1)
    row.flags.writeable = False
    return row


_SENSORS = ("mti",)
_EXTRA_NAMES = ("packet_counter", "sample_time_fine", "rotation_matrix", "euler_angles", "delta_v", "delta_q",
                "temperature", "baro_pressure", "status_word")


# ---- JSON ----------------------------------------------------------------------------------------
def _json_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return [float(v) for v in value]
    return value


def to_json(item: Sample | DeviceMessage) -> dict:
    """The JSON object for one decoded item.

    Samples: {"t": SampleTimeFine in seconds or null, "seq": unwrapped PacketCounter, then one key per
    data id in the packet, in packet order}: packet_counter and sample_time_fine raw, quaternion
    [w, x, y, z] (ENU), rotation_matrix as 3 rows (row-major, v_world = R v_sensor, ENU), euler_angles
    [roll, pitch, yaw] in RADIANS (ENU), acceleration, delta_v, free_acceleration (ENU), rate_of_turn,
    delta_q [w, x, y, z], magnetic_field, temperature (degC), baro_pressure (Pa), status_word.
    Messages: {"t": null, "seq": null, "message": name, ...content}.
    """
    t = None if item.device_time_ns is None else item.device_time_ns / NS_PER_S
    if isinstance(item, DeviceMessage):
        return {"t": t, "seq": item.counter, "message": item.message, **item.content}
    out: dict[str, Any] = {"t": t, "seq": item.counter}
    extras = item.extras
    for did in extras.get("data_ids", ()):
        name = ITEM_TABLE[did].dtype.name
        if name in _EXTRA_NAMES:
            out[name] = _json_value(extras[name])
        else:
            out[name] = getattr(item, name)[0].tolist()
    return out


# ---- recorded streams from simulated motion ------------------------------------------------------
DEFAULT_FIELDS = ("packet_counter", "sample_time_fine", "quaternion", "acceleration", "delta_v",
                  "free_acceleration", "rate_of_turn", "delta_q", "magnetic_field", "temperature",
                  "baro_pressure", "status_word")
# The status word of the real MTi-300 recording (shared/data/real): self test and filter valid set.
STATUS_WORD_NOMINAL = 0x00400003
PRESSURE_SEA_LEVEL_PA = 100062.0  # the real recording's barometer reading
PRESSURE_GRADIENT_PA_PER_M = -12.0  # near sea level the air pressure drops about 12 Pa per metre
TEMPERATURE_DEGC = 37.6  # the MTi-300's internal temperature in the real recording
# Start values chosen so that a few seconds of stream cross both counters' wraps.
COUNTER_START = 65536 - 600
SAMPLE_TIME_FINE_START = (1 << 32) - 2 * SAMPLE_TIME_FINE_HZ


def encode_motion(motion, *, segment: str = "Pelvis", rate_hz: float = 400.0, precision: str = "float32",
                  frame: str = "ENU", fields: Sequence[str] = DEFAULT_FIELDS,
                  counter_start: int = COUNTER_START,
                  sample_time_fine_start: int = SAMPLE_TIME_FINE_START) -> list[tuple[int, bytes]]:
    """MTData2 frames of an MTi on ``segment`` of ``motion`` (core.body_motion.BodyMotion), at
    ``rate_hz``, in the device's ``frame`` and ``precision``: [(time_ns since start, frame bytes)].

    delta_q is the sensor-frame rotation over one period (q_{k-1}^-1 q_k); delta_v the specific
    force integrated over the period (the MTi's strapdown increments, as in the real recording where
    delta_v = acceleration / 400 Hz).
    """
    for name in fields:
        data_id(name, precision=precision, frame=frame)  # validates names, precision and frame
    if abs(motion.rate_hz - rate_hz) > 1e-6 * rate_hz:
        motion = motion.at_rate(rate_hz)
    s = motion.segment_index(segment)
    dt = 1.0 / rate_hz
    quat = motion.quaternion[:, s]
    previous = np.concatenate([quat[:1], quat[:-1]])
    delta_q = quat_multiply(quat_conjugate(previous), quat)
    delta_q[0] = quat_from_axis_angle(motion.rate_of_turn[0, s] * dt)  # no previous frame: from the gyro
    delta_q *= np.where(delta_q[:, :1] < 0, -1.0, 1.0)
    height = motion.position[:, s, 2]
    series: dict[str, np.ndarray] = {
        "quaternion": quat,
        "rotation_matrix": quat_to_matrix(quat),
        "euler_angles": np.stack([np.array(_quat_to_euler(q)) for q in quat]) if "euler_angles" in fields else None,
        "acceleration": motion.acceleration[:, s],
        "delta_v": motion.acceleration[:, s] * dt,
        "free_acceleration": motion.free_acceleration[:, s],
        "rate_of_turn": motion.rate_of_turn[:, s],
        "delta_q": delta_q,
        "magnetic_field": motion.magnetic_field[:, s],
        "temperature": TEMPERATURE_DEGC + 0.05 * np.sin(2 * np.pi * motion.time_s / 60.0),
        "baro_pressure": np.round(PRESSURE_SEA_LEVEL_PA + PRESSURE_GRADIENT_PA_PER_M * height).astype(np.int64),
    }
    ids = [data_id(name, precision=precision, frame=frame) for name in fields]
    ticks_per_sample = SAMPLE_TIME_FINE_HZ / rate_hz
    out: list[tuple[int, bytes]] = []
    t0 = motion.time_s[0]
    for k in range(len(motion.time_s)):
        items = []
        for name, did in zip(fields, ids):
            if name == "packet_counter":
                value = (counter_start + k) % PACKET_COUNTER_MODULUS
            elif name == "sample_time_fine":
                value = (sample_time_fine_start + int(round(k * ticks_per_sample))) % SAMPLE_TIME_FINE_MODULUS
            elif name == "status_word":
                value = STATUS_WORD_NOMINAL
            else:
                value = series[name][k]
            items.append((did, value))
        out.append((int(round((motion.time_s[k] - t0) * NS_PER_S)), encode_mtdata2(items)))
    return out

"""The session file format: the binary sample schema, the raw-bytes framing, the JSON events and
clock schemas, and the constants the writer (ingest/session.py) and the reader
(ingest/session_reader.py) share. The layout as a whole is described in ingest/session.py.
"""
from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping
from typing import Any

import numpy as np
from mcap.writer import CompressionType

from core.errors import InputError, UsageError
from core.samples import DeviceMessage, LinkEvent, Sample

FORMAT = "couch-session"
FORMAT_VERSION = 1
PROFILE = "couch"
MCAP_MAGIC = b"\x89MCAP0\r\n"  # MCAP specification, "Magic": 0x89 "MCAP" "0" "\r\n"

RAW_ENCODING = "couch-raw-v1"
SAMPLE_ENCODING = "couch-sample-v1"
STREAMS = ("raw", "samples", "events", "clock")

# ---------------------------------------------------------------------------------------------
# The binary sample schema (couch-sample-v1)

SAMPLE_VERSION = 1
NO_DEVICE_TIME = -(1 << 63)  # INT64_MIN stands for device_time_ns None (no device clock)
CONTACTS_PRESENT = 0x80  # contacts byte: bit 7 set = contacts given; bits 0-3 = FOOT_CONTACTS order
# Field mask bits, frozen for version 1 (not derived from SENSOR_FIELDS' order, which may grow).
SAMPLE_FIELDS: tuple[tuple[int, str, int], ...] = (
    (0, "quaternion", 4), (1, "position", 3), (2, "velocity", 3), (3, "acceleration", 3),
    (4, "free_acceleration", 3), (5, "rate_of_turn", 3), (6, "angular_velocity", 3),
    (7, "angular_acceleration", 3), (8, "magnetic_field", 3),
)
KNOWN_FIELD_MASK = sum(1 << bit for bit, _, _ in SAMPLE_FIELDS)
# version u16, n_sensors u16, field_mask u32, counter i64, device_time_ns i64, session_time_ns i64,
# arrival_ns i64, contacts u8, message_len u8, device_id_len u16, names_len u32, extras_len u32
SAMPLE_HEADER = struct.Struct("<HHIqqqqBBHII")
MAX_MESSAGE_LEN = 0xFF  # message_len is a u8
MAX_DEVICE_ID_LEN = 0xFFFF  # device_id_len is a u16
MAX_SENSORS = 0xFFFF  # n_sensors is a u16
FLOAT64_LE = np.dtype("<f8")

SAMPLE_SCHEMA_TEXT = f"""couch-sample-v1: one core.samples.Sample, little-endian.
offset size type  field
0      2    u16   format version ({SAMPLE_VERSION})
2      2    u16   n = number of sensors (segments)
4      4    u32   field mask: bit i set = field i present (0 quaternion[4] w,x,y,z; 1 position[3] m;
                  2 velocity[3] m/s; 3 acceleration[3] m/s^2 sensor frame; 4 free_acceleration[3]
                  m/s^2 world; 5 rate_of_turn[3] rad/s sensor frame; 6 angular_velocity[3] rad/s world;
                  7 angular_acceleration[3] rad/s^2 world; 8 magnetic_field[3])
8      8    i64   counter (device counter, unwrapped)
16     8    i64   device_time_ns (INT64_MIN = the device has no clock)
24     8    i64   session_time_ns
32     8    i64   arrival_ns (session clock)
40     1    u8    contacts: bit 7 = present; bits 0..3 = left_heel, left_toe, right_heel, right_toe
41     1    u8    M = message type length
42     2    u16   D = device id length (0 = the channel's device id)
44     4    u32   N = sensor names length
48     4    u32   X = extras length
52     M    utf-8 message type ("02", "MTData2", ...)
       D    utf-8 device id of the sample
       N    utf-8 sensor names joined by NUL
       0-7  zero padding to a multiple of 8 bytes from the start
       ...  float64 arrays of the present fields in bit order, each n x width, row-major
       X    utf-8 JSON object: extras (arrays and tuples as lists, non-finite numbers as null)
"""

RAW_SCHEMA_TEXT = """couch-raw-v1: the bytes of one transport read, datagram or HID report as they arrived.
offset size type  field
0      1    u8    P = peer address length (0: no peer, e.g. serial)
1      P    utf-8 peer address "host:port" (UDP sender)
1+P    ...  the data
"""

EVENT_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "couch.Event",
    "description": "A link event, device message, drop count, counter gap or dropped repeated/stale packets of one device",
    "type": "object",
    "properties": {
        "type": {"type": "string", "description": "link | message | drops | gap | duplicate | stale | clock_jump | ..."},
        "event": {"type": "string", "description": "link: connected, disconnected, silent, resumed, reconnect_failed"},
        "message": {"type": "string", "description": "message: the device's message type"},
        "content": {"type": "object"},
        "count": {"type": "integer", "description": "drops: how many were lost; gap, duplicate, stale, clock_jump: "
                                                    "how many since the previous event of the type"},
        "total": {"type": "integer", "description": "gap, duplicate, stale, drops, clock_jump: how many so far"},
        "reason": {"type": "string"},
        "missing": {"type": "integer", "description": "gap: counter values skipped"},
    },
    "required": ["type"],
}

CLOCK_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "couch.ClockEstimate",
    "description": "session_ns = device_ns + offset_ns + drift_ppm * 1e-6 * (device_ns - reference_device_ns), "
                   "fitted online to the lower envelope of arrival times (ingest/clock.py)",
    "type": "object",
    "properties": {
        "offset_ns": {"type": "integer", "description": "session minus device time at reference_device_ns"},
        "drift_ppm": {"type": "number"},
        "reference_device_ns": {"type": ["integer", "null"]},
        "offset_now_ns": {"type": "integer", "description": "session minus device time at the latest device time"},
        "points": {"type": "integer"},
        "windows": {"type": "integer"},
        "residual_ns": {"type": "number"},
        "jumps": {"type": "integer"},
        "outliers": {"type": "integer"},
        "confidence": {"type": "number"},
        "device_clock": {"type": "boolean"},
        "first_device_ns": {"type": ["integer", "null"],
                            "description": "device time of the first sample the estimate was given (kept across jumps)"},
        "first_offset_ns": {"type": ["integer", "null"],
                            "description": "session minus device time of that first sample"},
    },
}

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE,
                "": CompressionType.NONE}
_CONTACTS = tuple(np.array([(bits >> i) & 1 for i in range(4)], dtype=bool) for bits in range(16))
for _array in _CONTACTS:
    _array.flags.writeable = False
_NAMES_OUT: dict[tuple[str, ...], bytes] = {}
_NAMES_IN: dict[bytes, tuple[str, ...]] = {}
_NAME_CACHE_LIMIT = 1024  # distinct sensor sets remembered; a session has a handful


def _sensor_names_bytes(sensors: tuple[str, ...]) -> bytes:
    names = _NAMES_OUT.get(sensors)
    if names is None:
        names = "\0".join(sensors).encode()
        if len(_NAMES_OUT) < _NAME_CACHE_LIMIT:
            _NAMES_OUT[sensors] = names
    return names


def _sensor_names(raw: bytes, count: int) -> tuple[str, ...]:
    names = _NAMES_IN.get(raw)
    if names is None:
        names = tuple(raw.decode().split("\0")) if count else ()
        if len(names) != count:
            raise InputError(f"sample names {count} sensors but its name list holds {len(names)}")
        if len(_NAMES_IN) < _NAME_CACHE_LIMIT:
            _NAMES_IN[raw] = names
    return names


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON values: arrays and tuples as lists, numpy scalars as numbers,
    non-finite floats as None (strict JSON has no NaN), bytes as hex, other objects as str."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (str, int, bool)):
        return value
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        items = sorted(value, key=repr) if isinstance(value, (set, frozenset)) else value
        return [jsonable(v) for v in items]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value).hex()
    return str(value)


def _dumps(value: Any) -> bytes:
    try:  # fast path: already plain, finite JSON (the usual case)
        return json.dumps(value, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError):
        return json.dumps(jsonable(value), separators=(",", ":"), allow_nan=False).encode()


def encode_sample(sample: Sample, arrival_ns: int) -> bytes:
    """The couch-sample-v1 bytes of ``sample`` (session_time_ns must be set) arriving at ``arrival_ns``."""
    if sample.session_time_ns is None:
        raise UsageError("a sample needs its session_time_ns before it is written to a session")
    values = sample.__dict__
    count = len(sample.sensors)
    if count > MAX_SENSORS:
        raise UsageError(f"a sample holds at most {MAX_SENSORS} sensors, this one {count}")
    mask = 0
    arrays: list[bytes] = []
    for bit, name, width in SAMPLE_FIELDS:
        array = values[name]
        if array is not None:
            if array.size != count * width:
                raise UsageError(f"{name} of a {count}-sensor sample has shape {array.shape}, not ({count}, {width})")
            if array.dtype != FLOAT64_LE:
                array = array.astype(FLOAT64_LE)
            mask |= 1 << bit
            arrays.append(array.tobytes())
    contacts = 0
    if sample.contacts is not None:
        contacts = CONTACTS_PRESENT
        for i, touching in enumerate(sample.contacts):
            if touching:
                contacts |= 1 << i
    message = sample.message.encode()
    device_id = sample.device_id.encode()
    if len(message) > MAX_MESSAGE_LEN or len(device_id) > MAX_DEVICE_ID_LEN:
        raise UsageError(f"message type ({len(message)} bytes) or device id ({len(device_id)} bytes) too long")
    names = _sensor_names_bytes(sample.sensors)
    extras = _dumps(sample.extras) if sample.extras else b""
    device_time = NO_DEVICE_TIME if sample.device_time_ns is None else sample.device_time_ns
    header = SAMPLE_HEADER.pack(SAMPLE_VERSION, count, mask, sample.counter, device_time,
                                sample.session_time_ns, arrival_ns, contacts, len(message), len(device_id),
                                len(names), len(extras))
    pad = -(SAMPLE_HEADER.size + len(message) + len(device_id) + len(names)) % 8
    return b"".join((header, message, device_id, names, b"\0" * pad, *arrays, extras))


def decode_sample(data: bytes, *, device_kind: str, device_id: str) -> tuple[Sample, int]:
    """The Sample and its arrival time from couch-sample-v1 bytes; InputError when they are not that.

    Arrays are read-only float64 views of ``data``. ``device_id`` stands in where the sample's own
    device id was empty."""
    size = len(data)
    if size < SAMPLE_HEADER.size:
        raise InputError(f"sample message of {size} bytes is shorter than its {SAMPLE_HEADER.size}-byte header")
    (version, count, mask, counter, device_time, session_time, arrival, contacts, message_len, id_len,
     names_len, extras_len) = SAMPLE_HEADER.unpack_from(data)
    if version != SAMPLE_VERSION:
        raise InputError(f"sample message format version {version}; this reader knows {SAMPLE_VERSION}")
    if mask & ~KNOWN_FIELD_MASK:
        raise InputError(f"sample field mask {mask:#x} has bits this version does not define")
    if contacts & ~CONTACTS_PRESENT & ~0x0F:
        raise InputError(f"sample contacts byte {contacts:#04x} has undefined bits")
    pos = SAMPLE_HEADER.size
    text_end = pos + message_len + id_len + names_len
    arrays_at = text_end + (-text_end % 8)
    widths = sum(width for bit, _, width in SAMPLE_FIELDS if mask >> bit & 1)
    expected = arrays_at + 8 * count * widths + extras_len
    if size != expected:
        raise InputError(f"sample message is {size} bytes; its header describes {expected}")
    try:
        message = data[pos:pos + message_len].decode()
        own_id = data[pos + message_len:pos + message_len + id_len].decode()
        sensors = _sensor_names(bytes(data[pos + message_len + id_len:text_end]), count)
        extras = json.loads(data[expected - extras_len:]) if extras_len else {}
    except (UnicodeDecodeError, ValueError) as error:
        raise InputError(f"sample message text is not valid: {error}") from None
    if not isinstance(extras, dict):
        raise InputError("sample extras are not a JSON object")
    values: dict[str, Any] = {}
    offset = arrays_at
    for bit, name, width in SAMPLE_FIELDS:
        if mask >> bit & 1:
            array = np.frombuffer(data, FLOAT64_LE, count * width, offset).reshape(count, width)
            if array.flags.writeable:
                array.flags.writeable = False
            values[name] = array
            offset += 8 * count * width
    sample = Sample.trusted(
        device_kind=device_kind, device_id=own_id or device_id, counter=counter,
        device_time_ns=None if device_time == NO_DEVICE_TIME else device_time, sensors=sensors,
        message=message, contacts=_CONTACTS[contacts & 0x0F] if contacts & CONTACTS_PRESENT else None,
        extras=extras, session_time_ns=session_time, **values)
    return sample, arrival


def encode_raw(data: bytes, peer: str | None = None) -> bytes:
    """The couch-raw-v1 message: u8 peer length, peer UTF-8, data."""
    address = peer.encode() if peer else b""
    if len(address) > 0xFF:
        raise UsageError(f"peer address {peer!r} is longer than 255 bytes")
    return bytes((len(address),)) + address + data


def decode_raw(message: bytes) -> tuple[str | None, bytes]:
    """(peer, data) from a couch-raw-v1 message; InputError when the peer length runs past the end."""
    if not message or 1 + message[0] > len(message):
        raise InputError(f"raw message of {len(message)} bytes is shorter than its peer prefix")
    length = message[0]
    try:
        peer = message[1:1 + length].decode() if length else None
    except UnicodeDecodeError:
        raise InputError("raw message peer address is not UTF-8") from None
    return peer, message[1 + length:]


def link_event_json(event: LinkEvent) -> dict:
    """The events-channel object of a transport link event."""
    return {"type": "link", "event": event.event, "device_kind": event.device_kind, "device_id": event.device_id,
            "host_time_ns": event.host_time_ns, "detail": event.detail}


def device_message_json(message: DeviceMessage) -> dict:
    """The events-channel object of a decoded non-measurement message."""
    return {"type": "message", "message": message.message, "device_kind": message.device_kind,
            "device_id": message.device_id, "counter": message.counter, "device_time_ns": message.device_time_ns,
            "content": jsonable(message.content)}

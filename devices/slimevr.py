"""SlimeVR trackers over UDP (the SlimeVR "extended owoTrack" protocol): a sans-I/O codec.

Sources: SlimeVR-Server (UDPProtocolParser.kt, UDPPacket.kt, TrackersUDPServer.kt, UDPDevice.kt,
FeatureFlags.kt), SlimeVR-Tracker-ESP (src/network/connection.cpp) and shared/docs/protocols.md.

Framing: one feed() = one UDP datagram. One Decoder serves ONE tracker (one remote address); the
driver keeps one decoder per peer address and sends what outgoing() returns back to that peer.

Datagrams
---------
Tracker -> server: u32 type, u64 packet number, body; all big-endian.
- The handshake (3) always carries packet number 0 (connection.cpp: "Packet number is always 0
  for handshake"), and the tracker's answer to a server ping (10) is the server's own datagram
  echoed, packet number 0 too. Packet number 0 therefore bypasses the sequence tracking (the
  server's UDPDevice.isNextPacket accepts 0 always); a handshake also resets it, since a tracker
  that handshakes again has usually rebooted and numbers from 1 again. A forward jump of more
  than 1000 is followed only when the next datagram confirms it ("number_jump"), and 50 stale
  datagrams in a row re-synchronise ("resync"): a numbering restart without a handshake.
- Bundle (100): u32 100, u64 packet number, then inner packets, each a u16 length followed by
  u32 type + body: inner packets carry NO packet number of their own. Compact bundle (101):
  u8 length, u8 type, body. A bundle inside a bundle is not valid (the server ignores it); it is
  counted "nested_bundle" and skipped. An inner length that runs past the datagram is counted
  "truncated" and ends the bundle; a zero length is padding and skipped (as the server does).
Server -> tracker: the handshake reply is special: no u32 type, no packet number, byte 0 = 3
followed by ASCII "Hey OVR =D 5", 64 bytes in all (the server's HANDSHAKE_BUFFER). Other server
packets are u32 type + u64 packet number 0 + body: heartbeat (1), ping (10, i32 id), sensor info
ack (15: u32 15, u8 sensor id, u8 status, no packet number), feature flags (22).

Keep-alive: a tracker drops the link after 3 s without server traffic (connection.cpp TIMEOUT);
the server sends a heartbeat every 500 ms. ``keepalive_due(now_s)`` says when one is due and
``tick(now_s)`` queues it into outgoing(); ``heartbeat()`` is the encoder. The decoder also
queues, unasked, the handshake reply, the sensor-info ack and the server feature flags, which
the firmware waits for (it resends them every second otherwise).

Samples
-------
- device_time_ns = None: trackers send no clock. counter = the datagram's packet number.
- Rotation data (17, data type 1): Sample(sensors=(f"sensor{id}",)), quaternion converted from
  the wire order (x, y, z, w) to (w, x, y, z). Frame: the firmware's fusion world is Z-up and
  right-handed (the server turns it into its Y-up frame with a -90 deg rotation about X,
  AXES_OFFSET); with a magnetometer it is East-North-Up (BNO08x rotation vector), without one
  the heading is arbitrary. It is used as our ENU world directly (FRAME_TO_WORLD["ENU"]).
  Data type 2 (magnetometer correction) is a DeviceMessage.
- Acceleration (4; 23 carries both): the firmware sends linear acceleration, m/s^2, in the
  sensor frame with gravity removed. It is merged with the rotation of the same sensor from the
  same datagram (firmware bundles them together), or else the last rotation seen, into
  free_acceleration (world, q * a) and acceleration (sensor frame with gravity, what our
  vocabulary means: a + q^-1 * (0, 0, g)). Without any rotation yet it is only in
  extras["linear_acceleration"].
- Everything else (heartbeat, handshake, battery, signal strength, temperature, error, sensor
  info, feature flags, ping, magnetometer accuracy, tap, user action, serial) -> DeviceMessage.
"""
from __future__ import annotations

import math
import struct
from typing import Any, Callable

import numpy as np

from core.body_motion import BodyMotion
from core.conventions import FRAME_TO_WORLD, QUATERNION_NORM_TOLERANCE, STANDARD_GRAVITY
from core.errors import UsageError
from core.rotations import matrix_to_quat, quat_conjugate, quat_multiply, quat_rotate
from core.samples import DeviceMessage, Sample
from devices.base import Decoded, DecoderBase, SequenceTracker

KIND = "slimevr"
DEFAULT_PORT = 6969  # SlimeVR-Server trackers port
USB_IDS: tuple[tuple[int, int, str], ...] = ()

# ---- packet types (UDPProtocolParser.kt) --------------------------------------------------------
PACKET_HEARTBEAT = 0
PACKET_ROTATION = 1  # deprecated: sensor 0 quaternion; server -> tracker it is the heartbeat
PACKET_HANDSHAKE = 3
PACKET_ACCEL = 4
PACKET_PING_PONG = 10
PACKET_SERIAL = 11
PACKET_BATTERY_LEVEL = 12
PACKET_TAP = 13
PACKET_ERROR = 14
PACKET_SENSOR_INFO = 15
PACKET_ROTATION_2 = 16  # deprecated: sensor 1 quaternion
PACKET_ROTATION_DATA = 17
PACKET_MAGNETOMETER_ACCURACY = 18
PACKET_SIGNAL_STRENGTH = 19
PACKET_TEMPERATURE = 20
PACKET_USER_ACTION = 21
PACKET_FEATURE_FLAGS = 22
PACKET_ROTATION_AND_ACCELERATION = 23
PACKET_BUNDLE = 100
PACKET_BUNDLE_COMPACT = 101

SERVER_HEARTBEAT = 1  # server -> tracker heartbeat id (UDPPacket1Heartbeat)
ROTATION_DATA_NORMAL = 1
ROTATION_DATA_CORRECTION = 2
GLOBAL_SENSOR_ID = 255  # "the whole device" (signal strength)

_HEADER = struct.Struct(">IQ")
HEADER_SIZE = _HEADER.size  # 12
_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
_I32 = struct.Struct(">i")
_F32 = struct.Struct(">f")
_ROTATION_DATA = struct.Struct(">BBffffB")
_QUAT = struct.Struct(">ffff")
_ACCEL = struct.Struct(">fff")
_ROT_ACCEL = struct.Struct(">B7h")
_HANDSHAKE_INTS = struct.Struct(">7i")  # board, imu, mcu, 3 unused, firmware build
_SENSOR_U8_F32 = struct.Struct(">Bf")
_TWO_U8 = struct.Struct(">BB")
_SIGNAL = struct.Struct(">Bb")

HANDSHAKE_REPLY_TEXT = b"Hey OVR =D 5"
HANDSHAKE_REPLY_SIZE = 64  # UDPProtocolParser.HANDSHAKE_BUFFER = ByteArray(64)
MAX_DATAGRAM = 1472  # the server's receive buffer: 1500 MTU - 20 IPv4 - 8 UDP
KEEPALIVE_INTERVAL_S = 0.5  # server heartbeat cadence (TrackersUDPServer lastKeepup + 500 ms)
TRACKER_TIMEOUT_S = 3.0  # the tracker gives up on the server after this (connection.cpp TIMEOUT)
# Server feature flags (FeatureFlags.kt): bit 0 bundles, bit 1 compact bundles + packet 23.
SERVER_FEATURE_BUNDLE = 0x01
SERVER_FEATURE_BUNDLE_COMPACT = 0x02
# Q15 quaternion and 1/128 m/s^2 acceleration of packet 23 (UDPPacket23RotationAndAcceleration)
Q15_SCALE = 1.0 / (1 << 15)
PACKET23_ACCEL_SCALE = 1.0 / (1 << 7)
# After this many stale datagrams in a row the tracker's numbering restarted without a handshake
# (or one corrupt number jumped far ahead): re-synchronise instead of dropping everything.
STALE_RESYNC_RUN = 50
# A forward jump of the packet number beyond this (10 s at 100 packets/s) is believed only when the
# next datagram continues from it; otherwise it is one corrupt number that would stall the stream.
PACKET_JUMP_CONFIRM = 1000
PACKET_CONFIRM_WINDOW = 16

# SlimeVR's fusion world is Z-up right-handed, ENU where a magnetometer fixes the heading.
_WORLD_FROM_TRACKER = matrix_to_quat(FRAME_TO_WORLD["ENU"])
_WORLD_ROTATES = not np.allclose(_WORLD_FROM_TRACKER, (1.0, 0.0, 0.0, 0.0))
_GRAVITY_UP = np.array([0.0, 0.0, STANDARD_GRAVITY])

# enum names the firmware sends (FirmwareConstants.kt); unknown values are reported as numbers
SENSOR_STATUS = {0: "offline", 1: "ok", 2: "error"}


_CONJUGATE = np.array([1.0, -1.0, -1.0, -1.0])


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """q * v * q^-1 for one unit quaternion: v + 2w(u x v) + 2u x (u x v); scalar maths, hot path."""
    w, x, y, z = (float(c) for c in q)
    vx, vy, vz = (float(c) for c in v)
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return np.array((vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz, vz + w * tz + x * ty - y * tx))


class _Short(Exception):
    """Internal: a body shorter than its layout (never escapes the decoder)."""


# ---- body parsers: (body) -> dict of values ------------------------------------------------------
def _need(body: bytes, n: int) -> None:
    if len(body) < n:
        raise _Short(f"{len(body)} < {n} bytes")


def _f(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _parse_handshake(body: bytes) -> dict[str, Any]:
    # Every field is optional on the wire (UDPPacket3Handshake.readData checks what remains).
    out: dict[str, Any] = {}
    ints = [_I32.unpack_from(body, 4 * i)[0] for i in range(min(7, len(body) // 4))]
    for name, index in (("board", 0), ("imu", 1), ("mcu", 2), ("firmware_build", 6)):
        if index < len(ints):
            out[name] = ints[index]
    pos = 4 * 7
    if len(body) > pos:
        n = body[pos]
        raw = body[pos + 1:pos + 1 + n]
        out["firmware"] = raw.split(b"\x00", 1)[0].decode("ascii", "replace")
        pos += 1 + n
        mac = body[pos:pos + 6]
        if len(mac) == 6 and any(mac):
            out["mac"] = ":".join(f"{b:02X}" for b in mac)
    return out


def _parse_battery(body: bytes) -> dict[str, Any]:
    _need(body, 4)
    if len(body) >= 8:
        voltage, level = struct.unpack_from(">ff", body)
    else:  # old firmware sends the level alone
        voltage, level = math.nan, _F32.unpack_from(body)[0]
    return {"battery_voltage": _f(voltage), "battery_level": _f(level)}


def _parse_sensor_info(body: bytes) -> dict[str, Any]:
    _need(body, 2)
    out: dict[str, Any] = {"sensor": f"sensor{body[0]}", "sensor_id": body[0], "status": body[1],
                           "status_name": SENSOR_STATUS.get(body[1], "unknown")}
    if len(body) > 2:
        out["imu"] = body[2]
    if len(body) > 3:
        out["more"] = body[3:].hex()  # newer firmware: sensor config, position, data type ...
    return out


def _parse_serial(body: bytes) -> dict[str, Any]:
    _need(body, 4)
    n = max(0, _I32.unpack_from(body)[0])
    return {"text": body[4:4 + n].decode("latin-1")}


def _sensor_byte(name: str) -> Callable[[bytes], dict[str, Any]]:
    def parse(body: bytes) -> dict[str, Any]:
        _need(body, _TWO_U8.size)
        sid, value = _TWO_U8.unpack_from(body)
        return {"sensor": f"sensor{sid}", "sensor_id": sid, name: value}
    return parse


def _sensor_float(name: str) -> Callable[[bytes], dict[str, Any]]:
    def parse(body: bytes) -> dict[str, Any]:
        _need(body, _SENSOR_U8_F32.size)
        sid, value = _SENSOR_U8_F32.unpack_from(body)
        return {"sensor": f"sensor{sid}", "sensor_id": sid, name: _f(value)}
    return parse


def _parse_signal(body: bytes) -> dict[str, Any]:
    _need(body, _SIGNAL.size)
    sid, dbm = _SIGNAL.unpack_from(body)
    return {"sensor_id": sid, "signal_strength": dbm}  # dBm, signed


def _parse_ping(body: bytes) -> dict[str, Any]:
    _need(body, 4)
    return {"ping_id": _I32.unpack_from(body)[0]}


def _parse_flags(body: bytes) -> dict[str, Any]:
    bits = [i for i in range(len(body) * 8) if body[i // 8] >> (i % 8) & 1]
    return {"flags": body.hex(), "bits": bits}


def _parse_user_action(body: bytes) -> dict[str, Any]:
    _need(body, 1)
    return {"action": body[0]}


# type -> (message name, body parser) for the packets that become DeviceMessages
MESSAGE_TYPES: dict[int, tuple[str, Callable[[bytes], dict[str, Any]]]] = {
    PACKET_HEARTBEAT: ("heartbeat", lambda body: {}),
    PACKET_HANDSHAKE: ("handshake", _parse_handshake),
    PACKET_PING_PONG: ("ping", _parse_ping),
    PACKET_SERIAL: ("serial", _parse_serial),
    PACKET_BATTERY_LEVEL: ("battery", _parse_battery),
    PACKET_TAP: ("tap", _sensor_byte("tap")),
    PACKET_ERROR: ("error", _sensor_byte("error")),
    PACKET_SENSOR_INFO: ("sensor_info", _parse_sensor_info),
    PACKET_MAGNETOMETER_ACCURACY: ("magnetometer_accuracy", _sensor_float("accuracy")),
    PACKET_SIGNAL_STRENGTH: ("signal_strength", _parse_signal),
    PACKET_TEMPERATURE: ("temperature", _sensor_float("temperature")),
    PACKET_USER_ACTION: ("user_action", _parse_user_action),
    PACKET_FEATURE_FLAGS: ("feature_flags", _parse_flags),
}
MEASUREMENT_TYPES = frozenset((PACKET_ROTATION, PACKET_ROTATION_2, PACKET_ROTATION_DATA, PACKET_ACCEL,
                               PACKET_ROTATION_AND_ACCELERATION))


# ---- server -> tracker encoders -----------------------------------------------------------------
def handshake_reply() -> bytes:
    """The server's answer to a handshake: 3, "Hey OVR =D 5", zero padding to 64 bytes."""
    return (bytes((PACKET_HANDSHAKE,)) + HANDSHAKE_REPLY_TEXT).ljust(HANDSHAKE_REPLY_SIZE, b"\x00")


def heartbeat() -> bytes:
    """The server's keep-alive (type 1, packet number 0); send one every 0.5 s, at most 3 s apart."""
    return _HEADER.pack(SERVER_HEARTBEAT, 0)


def encode_server_ping(ping_id: int) -> bytes:
    return _HEADER.pack(PACKET_PING_PONG, 0) + _I32.pack(ping_id)


def encode_sensor_info_ack(sensor_id: int, status: int) -> bytes:
    """Ack of a sensor-info packet: u32 15, sensor id, status; no packet number (firmware reads [4], [5])."""
    return _U32.pack(PACKET_SENSOR_INFO) + bytes((sensor_id & 0xFF, status & 0xFF))


def encode_server_feature_flags(flags: int = SERVER_FEATURE_BUNDLE | SERVER_FEATURE_BUNDLE_COMPACT) -> bytes:
    return _HEADER.pack(PACKET_FEATURE_FLAGS, 0) + bytes((flags & 0xFF,))


# ---- tracker -> server encoders (tests, encode_motion) ------------------------------------------
def encode_packet(packet_type: int, packet_number: int, body: bytes = b"") -> bytes:
    return _HEADER.pack(packet_type, packet_number) + body


def body_handshake(*, board: int = 4, imu: int = 8, mcu: int = 2, firmware_build: int = 17,
                   firmware: str = "0.5.3", mac: bytes = b"\x3c\x71\xbf\x12\x34\x56") -> bytes:
    fw = firmware.encode("ascii")
    return _HANDSHAKE_INTS.pack(board, imu, mcu, 0, 0, 0, firmware_build) + bytes((len(fw),)) + fw + bytes(mac)


def encode_handshake(**fields: Any) -> bytes:
    """Tracker discovery/handshake; the packet number is always 0."""
    return encode_packet(PACKET_HANDSHAKE, 0, body_handshake(**fields))


def body_rotation_data(sensor_id: int, quaternion_wxyz: np.ndarray, *, data_type: int = ROTATION_DATA_NORMAL,
                       accuracy: int = 0) -> bytes:
    w, x, y, z = (float(v) for v in quaternion_wxyz)
    return _ROTATION_DATA.pack(sensor_id, data_type, x, y, z, w, accuracy)


def body_accel(sensor_id: int, linear_acceleration: np.ndarray) -> bytes:
    return _ACCEL.pack(*(float(v) for v in linear_acceleration)) + bytes((sensor_id,))


def body_battery(voltage: float, level: float) -> bytes:
    return struct.pack(">ff", voltage, level)


def body_sensor_info(sensor_id: int, status: int = 1, imu: int = 8) -> bytes:
    return bytes((sensor_id, status, imu))


def body_signal_strength(dbm: int) -> bytes:
    return _SIGNAL.pack(GLOBAL_SENSOR_ID, dbm)


def body_temperature(sensor_id: int, celsius: float) -> bytes:
    return _SENSOR_U8_F32.pack(sensor_id, celsius)


def body_error(sensor_id: int, error: int) -> bytes:
    return _TWO_U8.pack(sensor_id, error)


def body_feature_flags(flags: bytes = b"\x07") -> bytes:
    return bytes(flags)


def encode_bundle(packet_number: int, inner: list[tuple[int, bytes]]) -> bytes:
    """Bundle (100): inner (type, body) pairs, each u16 length + u32 type + body (no packet number)."""
    parts = [_HEADER.pack(PACKET_BUNDLE, packet_number)]
    for packet_type, body in inner:
        parts.append(_U16.pack(4 + len(body)) + _U32.pack(packet_type) + body)
    return b"".join(parts)


def encode_compact_bundle(packet_number: int, inner: list[tuple[int, bytes]]) -> bytes:
    """Compact bundle (101): u8 length + u8 type + body per inner packet."""
    parts = [_HEADER.pack(PACKET_BUNDLE_COMPACT, packet_number)]
    for packet_type, body in inner:
        parts.append(bytes((1 + len(body), packet_type)) + body)
    return b"".join(parts)


# ---- decoder ------------------------------------------------------------------------------------
class Decoder(DecoderBase):
    """Datagrams of one SlimeVR tracker -> Samples per sensor and DeviceMessages."""

    KIND = KIND
    FRAMING = "datagram"

    def __init__(self, *, device_id: str = "", reply: bool = True,
                 server_features: int = SERVER_FEATURE_BUNDLE | SERVER_FEATURE_BUNDLE_COMPACT) -> None:
        if not 0 <= server_features <= 0xFF:
            raise UsageError("server_features must fit in one byte")
        super().__init__(device_id=device_id)
        self.reply = reply
        self.server_features = server_features
        self.tracker = SequenceTracker(modulus=None)
        self.handshakes = 0
        self.tracker_info: dict[str, Any] = {}
        self._last_quaternion: dict[int, np.ndarray] = {}
        self._last_keepalive_s: float | None = None
        self._heard = False
        self._stale_run = 0
        self._suspect_number: int | None = None

    def on_connect(self) -> None:
        """UDP has no connection: the tracker speaks first (its handshake), so nothing to queue."""

    def finish(self) -> list[Decoded]:
        return []  # every datagram is complete in itself

    def keepalive_due(self, now_s: float) -> bool:
        """True when the server should send a heartbeat (monotonic seconds, the driver's clock)."""
        if not self._heard:
            return False
        return self._last_keepalive_s is None or now_s - self._last_keepalive_s >= KEEPALIVE_INTERVAL_S

    def tick(self, now_s: float) -> None:
        """Queue a heartbeat into outgoing() if one is due; call it from the driver's loop."""
        if self.keepalive_due(now_s):
            self._outgoing.append(heartbeat())
            self._last_keepalive_s = now_s

    def feed(self, data: bytes) -> list[Decoded]:
        if len(data) < HEADER_SIZE:
            self.errors.count("bad_length", f"datagram of {len(data)} bytes")
            return []
        if len(data) > MAX_DATAGRAM:
            self.errors.count("bad_length", f"datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}")
            return []
        packet_type, number = _HEADER.unpack_from(data)
        body = bytes(data[HEADER_SIZE:])
        if packet_type not in MESSAGE_TYPES and packet_type not in MEASUREMENT_TYPES \
                and packet_type not in (PACKET_BUNDLE, PACKET_BUNDLE_COMPACT):
            self.errors.count("unknown_type", f"packet type {packet_type}")
            return []
        self._heard = True
        if packet_type == PACKET_HANDSHAKE:
            self.tracker.reset()
            self._stale_run = 0
        elif number != 0:
            if not self._number_plausible(number):
                return []
            if self.tracker.observe(number) is None:
                self._stale_run += 1
                if self._stale_run >= STALE_RESYNC_RUN:
                    self.errors.count("resync", f"{self._stale_run} stale packets, numbering restarted")
                    self.tracker.reset()
                    self.tracker.observe(number)
                    self._stale_run = 0
                else:
                    return []  # duplicate or stale (reordered) datagram; counted by the tracker
            self._stale_run = 0
        inner: list[tuple[int, bytes]]
        if packet_type == PACKET_BUNDLE:
            inner = self._unbundle(body, compact=False)
        elif packet_type == PACKET_BUNDLE_COMPACT:
            inner = self._unbundle(body, compact=True)
        else:
            inner = [(packet_type, body)]
        return self._decode_packets(inner, number)

    # ---- internals -------------------------------------------------------------------------------
    def _number_plausible(self, number: int) -> bool:
        last = self.tracker.last
        if last is None:
            return True
        suspect, self._suspect_number = self._suspect_number, None
        if suspect is not None and 0 < number - suspect <= PACKET_CONFIRM_WINDOW:
            return True  # a real jump (a long outage without reboot): follow it
        if number - last > PACKET_JUMP_CONFIRM:
            self._suspect_number = number
            self.errors.count("number_jump", f"packet number {last} -> {number}")
            return False
        return True

    def _unbundle(self, body: bytes, *, compact: bool) -> list[tuple[int, bytes]]:
        out: list[tuple[int, bytes]] = []
        pos, end = 0, len(body)
        length_size, type_size = (1, 1) if compact else (2, 4)
        while pos < end:
            if end - pos < length_size:
                self.errors.count("truncated", "bundle length field cut off")
                break
            length = body[pos] if compact else _U16.unpack_from(body, pos)[0]
            pos += length_size
            if length == 0:
                continue  # padding
            if pos + length > end:
                self.errors.count("truncated", f"inner packet of {length} bytes, {end - pos} left")
                break
            if length < type_size:
                self.errors.count("bad_length", f"inner packet of {length} bytes has no type")
                pos += length
                continue
            packet_type = body[pos] if compact else _U32.unpack_from(body, pos)[0]
            if packet_type in (PACKET_BUNDLE, PACKET_BUNDLE_COMPACT):
                self.errors.count("nested_bundle", "bundle inside a bundle")
            else:
                out.append((packet_type, body[pos + type_size:pos + length]))
            pos += length
        return out

    def _decode_packets(self, packets: list[tuple[int, bytes]], number: int) -> list[Decoded]:
        counter = number if number != 0 else None
        out: list[Decoded] = []
        # sensor id -> [quaternion or None, linear acceleration or None, extras]; merged per datagram
        measured: dict[int, list[Any]] = {}
        for packet_type, body in packets:
            try:
                if packet_type in MEASUREMENT_TYPES:
                    self._measurement(packet_type, body, measured, out, counter)
                elif packet_type in MESSAGE_TYPES:
                    out.append(self._message(packet_type, body, counter))
                else:
                    self.errors.count("unknown_type", f"inner packet type {packet_type}")
            except _Short as short:
                self.errors.count("bad_length", f"packet type {packet_type}: {short}")
        for sensor_id, (q, lin, extras) in measured.items():
            out.append(self._sample(sensor_id, q, lin, extras, number))
        return out

    def _measurement(self, packet_type: int, body: bytes, measured: dict[int, list[Any]],
                     out: list[Decoded], counter: int | None) -> None:
        lin = None
        extras: dict[str, Any] = {}
        if packet_type == PACKET_ROTATION_DATA:
            _need(body, _ROTATION_DATA.size)
            sensor_id, data_type, x, y, z, w, accuracy = _ROTATION_DATA.unpack_from(body)
            if data_type != ROTATION_DATA_NORMAL:
                q = self._quaternion(w, x, y, z)
                content = {"sensor": f"sensor{sensor_id}", "sensor_id": sensor_id, "data_type": data_type,
                           "accuracy": accuracy, "quaternion": None if q is None else q.tolist()}
                out.append(DeviceMessage(KIND, self.device_id, "rotation_correction", content, counter))
                return
            extras = {"accuracy": accuracy}
        elif packet_type in (PACKET_ROTATION, PACKET_ROTATION_2):
            _need(body, _QUAT.size)
            x, y, z, w = _QUAT.unpack_from(body)
            sensor_id = 0 if packet_type == PACKET_ROTATION else 1
        elif packet_type == PACKET_ROTATION_AND_ACCELERATION:
            _need(body, _ROT_ACCEL.size)
            sensor_id, qx, qy, qz, qw, ax, ay, az = _ROT_ACCEL.unpack_from(body)
            x, y, z, w = qx * Q15_SCALE, qy * Q15_SCALE, qz * Q15_SCALE, qw * Q15_SCALE
            lin = np.array((ax, ay, az)) * PACKET23_ACCEL_SCALE
        else:  # PACKET_ACCEL: f32 xyz, then a sensor id that owoTrack leaves out
            _need(body, _ACCEL.size)
            lin = np.array(_ACCEL.unpack_from(body))
            sensor_id = body[_ACCEL.size] if len(body) > _ACCEL.size else 0
            if not np.all(np.isfinite(lin)):
                self.errors.count("non_finite", "acceleration")
                return
            entry = measured.setdefault(sensor_id, [None, None, {}])
            entry[1] = lin
            return
        q = self._quaternion(w, x, y, z)
        if q is None:
            return
        entry = measured.setdefault(sensor_id, [None, None, {}])
        entry[0] = q
        entry[2].update(extras)
        if lin is not None:
            entry[1] = lin

    def _quaternion(self, w: float, x: float, y: float, z: float) -> np.ndarray | None:
        q = np.array((w, x, y, z))
        if not np.all(np.isfinite(q)):
            self.errors.count("non_finite", "quaternion")
            return None
        norm = math.sqrt(float(q @ q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            self.errors.count("non_unit_quaternion", f"norm {norm:.4g}")
            return None
        q = q / norm
        return quat_multiply(_WORLD_FROM_TRACKER, q) if _WORLD_ROTATES else q

    def _sample(self, sensor_id: int, q: np.ndarray | None, lin: np.ndarray | None,
                extras: dict[str, Any], number: int) -> Sample:
        if q is not None:
            self._last_quaternion[sensor_id] = q
        fields: dict[str, np.ndarray] = {}
        if q is not None:
            fields["quaternion"] = q
        if lin is not None:
            ref = q if q is not None else self._last_quaternion.get(sensor_id)
            if ref is None:
                extras = {**extras, "linear_acceleration": lin.tolist()}
            else:
                fields["free_acceleration"] = _rotate(ref, lin)
                fields["acceleration"] = lin + _rotate(ref * _CONJUGATE, _GRAVITY_UP)
        message = "rotation_data" if q is not None else "accel"
        return Sample(KIND, self.device_id, number, None, (f"sensor{sensor_id}",), message,
                      extras=extras, **fields)

    def _message(self, packet_type: int, body: bytes, counter: int | None) -> DeviceMessage:
        name, parse = MESSAGE_TYPES[packet_type]
        content = parse(body)
        if packet_type == PACKET_HANDSHAKE:
            self.handshakes += 1
            self.tracker_info = dict(content)
            if self.reply:
                self._outgoing.append(handshake_reply())
        elif packet_type == PACKET_SENSOR_INFO and self.reply:
            self._outgoing.append(encode_sensor_info_ack(content["sensor_id"], content["status"]))
        elif packet_type == PACKET_FEATURE_FLAGS and self.reply:
            self._outgoing.append(encode_server_feature_flags(self.server_features))
        return DeviceMessage(KIND, self.device_id, name, content, counter)


def to_json(item: Sample | DeviceMessage) -> dict:
    if isinstance(item, DeviceMessage):
        return {"t": None, "seq": item.counter, "message": item.message, **item.content}
    out: dict[str, Any] = {"t": None, "seq": item.counter, "message": item.message, "sensor": item.sensors[0]}
    for name, values in item.fields().items():
        out[name] = values[0].tolist()
    out.update(item.extras)
    return out


# ---- recorded streams ---------------------------------------------------------------------------
STATUS_PERIOD_S = 1.0  # battery, heartbeat, signal strength and temperature once a second
BATTERY_FULL_V = 4.15  # Li-ion cell as SlimeVR boards report it (charged) ...
BATTERY_EMPTY_V = 3.3  # ... and where the firmware calls it empty
BATTERY_DRAIN_V_PER_S = 0.0005  # a 1000 mAh cell at ~100 mA: hours, not minutes


def encode_motion(motion: BodyMotion, *, segments: tuple[str, ...] = ("Pelvis", "LeftUpperLeg", "RightUpperLeg"),
                  rate_hz: float = 100, bundle: bool = True) -> list[tuple[int, bytes]]:
    """One tracker board with a sensor per segment (sensor id = index in ``segments``).

    Opens with the handshake, sensor info per sensor and the feature flags; then per frame the
    rotation data and linear acceleration of every sensor (in one bundle, or as separate packets),
    a battery report and a heartbeat every second, a signal-strength and temperature report
    every second. (time_ns since stream start, datagram) pairs.
    """
    if not segments:
        raise UsageError("encode_motion needs at least one segment")
    if abs(motion.rate_hz - rate_hz) > 1e-6:
        motion = motion.at_rate(rate_hz)
    idx = [motion.segment_index(s) for s in segments]
    q = motion.quaternion[:, idx]  # (T, S, 4), world = the firmware's Z-up frame
    lin = quat_rotate(quat_conjugate(q), motion.free_acceleration[:, idx])  # sensor frame, no gravity
    t0 = float(motion.time_s[0])
    out: list[tuple[int, bytes]] = [(0, encode_handshake())]
    number = 1
    for sid in range(len(segments)):
        out.append((0, encode_packet(PACKET_SENSOR_INFO, number, body_sensor_info(sid))))
        number += 1
    out.append((0, encode_packet(PACKET_FEATURE_FLAGS, number, body_feature_flags())))
    number += 1
    next_second = 0.0
    for i, t in enumerate(motion.time_s):
        t_rel = float(t) - t0
        t_ns = int(round(t_rel * 1e9))
        inner = []
        for sid in range(len(segments)):
            inner.append((PACKET_ROTATION_DATA, body_rotation_data(sid, q[i, sid])))
            inner.append((PACKET_ACCEL, body_accel(sid, lin[i, sid])))
        if bundle:
            out.append((t_ns, encode_bundle(number, inner)))
            number += 1
        else:
            for packet_type, body in inner:
                out.append((t_ns, encode_packet(packet_type, number, body)))
                number += 1
        if t_rel >= next_second:
            voltage = BATTERY_FULL_V - BATTERY_DRAIN_V_PER_S * t_rel
            level = min(1.0, max(0.0, (voltage - BATTERY_EMPTY_V) / (BATTERY_FULL_V - BATTERY_EMPTY_V)))
            for packet_type, body in ((PACKET_BATTERY_LEVEL, body_battery(voltage, level)),
                                      (PACKET_HEARTBEAT, b""),
                                      (PACKET_SIGNAL_STRENGTH, body_signal_strength(-52 - int(t_rel) % 5)),
                                      (PACKET_TEMPERATURE, body_temperature(0, 31.5 + 0.01 * t_rel))):
                out.append((t_ns, encode_packet(packet_type, number, body)))
                number += 1
            next_second += STATUS_PERIOD_S
    return out

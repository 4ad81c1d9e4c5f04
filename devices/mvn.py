"""Xsens MVN real-time network stream (UDP): a sans-I/O codec.

Source: Xsens "MVN real-time network streaming Protocol Specification", revision N (September
2018), summarised in shared/docs/protocols.md. Every datagram is a 24-byte big-endian header and a
payload of fixed-size items (or a variable structure for types 12, 13 and 25). One ``feed()`` is
one UDP datagram.

What the decoder emits, in the project's conventions (metres, radians, world Z up, (w, x, y, z)):

- 01 pose Euler, 02 pose quaternion, 05 Unity pose, 21 linear, 22 angular, 23 tracker kinematics:
  ``Sample`` (message = the two-digit type). Sensor names are core.conventions.MVN_SEGMENTS, then
  "Prop1".."Prop4", then finger segments ("LeftCarpus", "LeftFirstMetacarpal", ...).
- 03 points, 12 meta data, 13 scale, 20 joint angles, 24 centre of mass, 25 time code:
  ``DeviceMessage`` whose content holds one key ("points", "meta_data", ...) plus "character".
- A sample split over several datagrams whose parts did not all arrive: ``DeviceMessage(message=
  "incomplete")`` once a newer sample of that character and type supersedes it, or at finish().

Frames. Types 02, 13, 20, 21, 22, 23, 24 are Z-up right-handed: the world itself. Types 01 and 03
are MVN's Y-up frame, which is the Z-up frame with the axes relabelled (x, y, z) -> (y, z, x)
(core.conventions.FRAME_TO_WORLD["YUP"]); segment axes are relabelled the same way, so
orientations convert by a change of basis R_world = M R_yup M^T (as the MVN BVH export shows).

Euler angles of type 01. The specification names no rotation order. Type 01 exists for the
MotionBuilder/Maya plug-ins (spec section 2.4.1.1, 2.5.2) and both hosts' default rotation order is
"XYZ": rotate about x, then y, then z, each about the fixed parent axes, i.e. R = Rz Ry Rx (scipy
extrinsic "xyz"). That is the default here; ``euler_sequence`` selects another scipy sequence.

Type 05 (Unity3D). Unity's frame is Y-up LEFT-handed: x right, y up, z forward. MVN's Y-up frame
is x left, y up, z forward, so Unity = MVN Y-up with x mirrored. Vectors map into the world with
M_u = YUP @ diag(-1, 1, 1) (det -1); a rotation maps by R_world = M_u R_unity M_u^T, which is a
proper rotation again. Items follow the Unity segment order (spec table 3; the item's id is the
Unity index + 1). The pelvis and props are global; every other segment carries its rotation
relative to its parent segment and its position relative to the parent's origin, in the parent's
axes. The Sample says which in ``extras["global_segments"]``; nothing is composed here.

Units. Positions are cm per the specification (2.5.6); several MVN releases send metres. Option
``position_unit``: "cm" (default), "m", or "auto": decided once, from the first datagram that
carries several positions of one body (a pose, linear kinematics, points or the scale packet):
the largest distance of any item from the first item (the pelvis, or the first point) is measured;
a body's segments lie 0.3-1.3 m from its pelvis, i.e. 30-130 in cm. Above AUTO_CM_THRESHOLD (5
units) the stream is cm, else metres. A single position (centre of mass) uses its distance from the
origin the same way. All-zero positions decide nothing. The choice sticks for the decoder's life.
Velocities and accelerations of type 21 are derivatives of those positions and get the same unit
factor; type 23 free acceleration is a sensor quantity in m/s^2 and is not scaled. Angular rates
(22, 23) are rad/s and joint angles (20) are degrees on the wire, radians here.

Type 23 has two layouts: 44 bytes per tracker in spec revision N (quaternion, free acceleration,
magnetic field) and 68 bytes in other receivers (quaternion, free acceleration, sensor acceleration,
sensor angular velocity, magnetic field). The payload size divided by the item count picks one; the
Sample says which in ``extras["tracker_layout"]`` (44 or 68).

Type 21's acceleration is MVN's "segment global acceleration": the second derivative of the segment
position in the world, gravity not included, which is this project's free_acceleration.

Point ids (03, 20) are 256 * segment id + local point id, per the worked example of spec 2.5.10
(Pelvis sacrum = 269); spec 2.5.4 says 100x. ``point_id_multiplier`` selects the reading (256).
"""
from __future__ import annotations

import math
import re
import struct
from collections import OrderedDict
from typing import Any, Iterable, NamedTuple, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from core.body_motion import BodyMotion
from core.conventions import (
    CM,
    DEG,
    FRAME_TO_WORLD,
    MVN_PARENTS,
    MVN_SEGMENTS,
    NS_PER_S,
    QUATERNION_NORM_TOLERANCE,
)
from core.errors import UsageError
from core.rotations import quat_change_basis, quat_conjugate, quat_multiply, quat_rotate
from core.samples import DeviceMessage, Sample
from devices.base import Decoded, DecoderBase, ErrorCounts, SequenceTracker

KIND = "xsens-mvn"
DEFAULT_PORT = 9763  # spec 2.3: "9 = X, M = 6, E = 3"
USB_IDS: tuple[tuple[int, int, str], ...] = ()  # a network stream: no USB device

# ---- wire constants (spec 2.4) ----------------------------------------------------------------
ID_PREFIX = b"MXTP"  # spec 2.4.1.1: "M X T P" then two ASCII digits of message type
# 6s id, u32 sample counter, u8 datagram counter, u8 item count, u32 time code (ms), u8 character,
# u8 body segments, u8 props, u8 finger segments, 2 reserved, u16 payload size = 24 bytes
HEADER = struct.Struct(">6sIBBIBBBB2xH")
HEADER_SIZE = HEADER.size
LAST_DATAGRAM = 0x80  # spec 2.4.1.3: bit 7 marks the last datagram of a sample
DATAGRAM_INDEX_MASK = 0x7F
COUNTER_MODULUS = 1 << 32  # u32 sample counter
MAX_DATAGRAM = 65_535  # the u16 payload size field (plus the header) bounds one datagram
DEFAULT_MTU_DATAGRAM = 1500  # spec 2.4.1.3: "approx. 1500 bytes" Ethernet MTU
BODY_SEGMENTS = 23  # spec 2.4.1.7: "always 23"
FINGER_SEGMENTS = 40  # spec 2.4.1.9: 0 or 40, both hands
MAX_PROPS = 4  # spec 2.4.1.8
STRING_LENGTH = struct.Struct(">i")  # spec 2.5.12: i32 length, UTF-8, no terminator
TIME_CODE_LENGTH = 12  # spec 2.7.6: "HH:MM:SS.mmm"
TIME_CODE_PATTERN = re.compile(r"^(\d{2}):(\d{2}):(\d{2})\.(\d{3})$")

# ---- limits -----------------------------------------------------------------------------------
# A full-body sample with props and fingers is under 70 items x 68 B = 5 kB; allowing 1 MiB of
# parts waiting for their siblings keeps hundreds of such samples and still bounds what garbage
# with ever-new counters can hold.
MAX_PENDING_BYTES = 1 << 20
MAX_PENDING_SAMPLES = 256  # incomplete samples held at once (all characters and types)
MAX_NAME_CACHE = 256  # distinct segment-id layouts remembered for naming

# ---- position unit detection (see the module docstring) ---------------------------------------
AUTO_CM_THRESHOLD = 5.0  # raw units: no body part is 5 m from the pelvis; every cm body is > 5 cm
AUTO_MIN_EXTENT = 1e-3  # raw units: below this all positions coincide and decide nothing
POSITION_UNITS = {"cm": CM, "m": 1.0}

# ---- segment names ----------------------------------------------------------------------------
PROP_NAMES = ("Prop1", "Prop2", "Prop3", "Prop4")  # ids 24-27 (spec table 1)
_FINGER_PARTS = (
    "Carpus",
    "FirstMetacarpal", "FirstProximalPhalange", "FirstDistalPhalange",
    "SecondMetacarpal", "SecondProximalPhalange", "SecondMiddlePhalange", "SecondDistalPhalange",
    "ThirdMetacarpal", "ThirdProximalPhalange", "ThirdMiddlePhalange", "ThirdDistalPhalange",
    "FourthMetacarpal", "FourthProximalPhalange", "FourthMiddlePhalange", "FourthDistalPhalange",
    "FifthMetacarpal", "FifthProximalPhalange", "FifthMiddlePhalange", "FifthDistalPhalange",
)  # spec table 2, 20 per hand
FINGER_NAMES = tuple(f"Left{p}" for p in _FINGER_PARTS) + tuple(f"Right{p}" for p in _FINGER_PARTS)
# spec table 3: the Unity3D protocol's segment order (index; id = index + 1)
UNITY_SEGMENTS = (
    "Pelvis", "RightUpperLeg", "RightLowerLeg", "RightFoot", "RightToe",
    "LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "LeftToe",
    "L5", "L3", "T12", "T8",
    "LeftShoulder", "LeftUpperArm", "LeftForeArm", "LeftHand",
    "RightShoulder", "RightUpperArm", "RightForeArm", "RightHand",
    "Neck", "Head",
)
# The MVNX joint label of the joint between each segment and its parent; local point 1 of a segment
# in our scale packets is its origin (that joint), local points 2.. are its children's joints.
JOINT_OF_SEGMENT = {
    "L5": "jL5S1", "L3": "jL4L3", "T12": "jL1T12", "T8": "jT9T8", "Neck": "jT1C7", "Head": "jC1Head",
    "RightShoulder": "jRightT4Shoulder", "RightUpperArm": "jRightShoulder", "RightForeArm": "jRightElbow",
    "RightHand": "jRightWrist", "LeftShoulder": "jLeftT4Shoulder", "LeftUpperArm": "jLeftShoulder",
    "LeftForeArm": "jLeftElbow", "LeftHand": "jLeftWrist", "RightUpperLeg": "jRightHip",
    "RightLowerLeg": "jRightKnee", "RightFoot": "jRightAnkle", "RightToe": "jRightBallFoot",
    "LeftUpperLeg": "jLeftHip", "LeftLowerLeg": "jLeftKnee", "LeftFoot": "jLeftAnkle", "LeftToe": "jLeftBallFoot",
}
# The 17 trackers of a full-body MVN Link/Awinda suit (type 23 sends only segments with a tracker).
FULL_BODY_TRACKERS = (
    "Pelvis", "T8", "Head", "RightShoulder", "RightUpperArm", "RightForeArm", "RightHand",
    "LeftShoulder", "LeftUpperArm", "LeftForeArm", "LeftHand",
    "RightUpperLeg", "RightLowerLeg", "RightFoot", "LeftUpperLeg", "LeftLowerLeg", "LeftFoot",
)

# ---- frames -----------------------------------------------------------------------------------
YUP_TO_WORLD = FRAME_TO_WORLD["YUP"]
UNITY_TO_WORLD = YUP_TO_WORLD @ np.diag([-1.0, 1.0, 1.0])  # Unity = MVN Y-up with x mirrored
DEFAULT_EULER_SEQUENCE = "xyz"  # MotionBuilder/Maya default "XYZ" order (see the docstring)

# ---- item layouts: one big-endian numpy dtype per message type ----------------------------------
_I4, _F4 = ">i4", ">f4"
LAYOUTS: dict[str, np.dtype] = {
    "01": np.dtype([("id", _I4), ("position", _F4, 3), ("euler", _F4, 3)]),  # 28 B
    "02": np.dtype([("id", _I4), ("position", _F4, 3), ("quaternion", _F4, 4)]),  # 32 B
    "03": np.dtype([("id", _I4), ("position", _F4, 3)]),  # 16 B
    "05": np.dtype([("id", _I4), ("position", _F4, 3), ("quaternion", _F4, 4)]),  # 32 B
    "20": np.dtype([("parent", _I4), ("child", _I4), ("rotation", _F4, 3)]),  # 20 B
    "21": np.dtype([("id", _I4), ("position", _F4, 3), ("velocity", _F4, 3), ("acceleration", _F4, 3)]),  # 40 B
    "22": np.dtype([("id", _I4), ("quaternion", _F4, 4), ("angular_velocity", _F4, 3),
                    ("angular_acceleration", _F4, 3)]),  # 44 B
    "24": np.dtype([("position", _F4, 3)]),  # 12 B, one item
}
TRACKER_LAYOUTS: dict[int, np.dtype] = {
    44: np.dtype([("id", _I4), ("quaternion", _F4, 4), ("free_acceleration", _F4, 3),
                  ("magnetic_field", _F4, 3)]),  # spec revision N
    68: np.dtype([("id", _I4), ("quaternion", _F4, 4), ("free_acceleration", _F4, 3),
                  ("acceleration", _F4, 3), ("rate_of_turn", _F4, 3), ("magnetic_field", _F4, 3)]),
}
POSE_ITEM_SIZE = LAYOUTS["02"].itemsize
VARIABLE_TYPES = ("12", "13", "25")
# bytes per item of the item-list types (type 23: either layout)
ITEM_SIZES = {t: (dt.itemsize,) for t, dt in LAYOUTS.items() if t != "24"}
ITEM_SIZES["23"] = tuple(TRACKER_LAYOUTS)
SINGLE_ITEM_SIZES = {"24": LAYOUTS["24"].itemsize, "25": TIME_CODE_LENGTH}  # one fixed block, any item count  # no fixed item size
KNOWN_TYPES = frozenset(LAYOUTS) | {"23"} | frozenset(VARIABLE_TYPES)
UNTRACKED_TYPES = frozenset({"12", "13"})  # character information: not one per frame
POSE_TYPES = ("01", "02", "05")
CONTENT_KEY = {"03": "points", "12": "meta_data", "13": "scale", "20": "joint_angles",
               "21": "linear_kinematics", "22": "angular_kinematics", "23": "tracker_kinematics",
               "24": "center_of_mass", "25": "time_code", "incomplete": "incomplete"}
SCALE_SEGMENT = struct.Struct(">3f")
SCALE_POINT_HEAD = struct.Struct(">HH")
SCALE_POINT_TAIL = struct.Struct(">I3f")
COUNT = struct.Struct(">I")


class Header(NamedTuple):
    """The 24-byte datagram header, as sent (a NamedTuple: built once per datagram, so cheap)."""

    message_type: str
    sample_counter: int
    datagram_counter: int
    item_count: int
    time_code_ms: int
    character_id: int
    body_segments: int
    props: int
    finger_segments: int
    payload_size: int

    @property
    def is_last(self) -> bool:
        return bool(self.datagram_counter & LAST_DATAGRAM)

    @property
    def index(self) -> int:
        return self.datagram_counter & DATAGRAM_INDEX_MASK


def parse_header(data: bytes) -> Header | None:
    """The header of a datagram, or None when it is not an MVN datagram header."""
    if len(data) < HEADER_SIZE:
        return None
    ident, counter, dgram, items, tc, char, body, props, fingers, size = HEADER.unpack_from(data)
    if ident[:4] != ID_PREFIX or not (48 <= ident[4] <= 57 and 48 <= ident[5] <= 57):
        return None
    return Header(ident[4:].decode("ascii"), counter, dgram, items, tc, char, body, props, fingers, size)


def segment_name(segment_id: int, props: int = MAX_PROPS) -> str:
    """Name of an MVN segment id (spec 3.1): body 1-23, props 24.., then left and right fingers."""
    if 1 <= segment_id <= BODY_SEGMENTS:
        return MVN_SEGMENTS[segment_id - 1]
    k = segment_id - BODY_SEGMENTS - 1
    if 0 <= k < props:
        return PROP_NAMES[k]
    k -= props
    if 0 <= k < FINGER_SEGMENTS:
        return FINGER_NAMES[k]
    return f"Segment{segment_id}"


def unity_segment_name(segment_id: int) -> str:
    """Name of an item id of type 05 (spec table 3: Unity index + 1; props 24-27)."""
    if 1 <= segment_id <= len(UNITY_SEGMENTS):
        return UNITY_SEGMENTS[segment_id - 1]
    if 24 <= segment_id < 24 + MAX_PROPS:
        return PROP_NAMES[segment_id - 24]
    return f"Segment{segment_id}"


def decide_position_unit(raw: np.ndarray) -> str | None:
    """The unit of raw positions (N, 3) of one body: "cm", "m" or None (undecidable).

    Several positions: the largest distance from the first one (pelvis); one: its distance from the
    origin. Above AUTO_CM_THRESHOLD raw units it is cm (see the module docstring).
    """
    raw = np.asarray(raw, dtype=np.float64).reshape(-1, 3)
    if raw.shape[0] == 0 or not np.all(np.isfinite(raw)):
        return None
    ref = raw[0] if raw.shape[0] > 1 else np.zeros(3)
    extent = float(np.max(np.linalg.norm(raw - ref, axis=-1)))
    if extent < AUTO_MIN_EXTENT:
        return None
    return "cm" if extent > AUTO_CM_THRESHOLD else "m"


def parse_time_code(text: str) -> float | None:
    """Seconds of an "HH:MM:SS.mmm" time code (spec 2.7.6), None when malformed."""
    m = TIME_CODE_PATTERN.match(text)
    if not m:
        return None
    h, mi, s, ms = (int(g) for g in m.groups())
    if mi >= 60 or s >= 60:
        return None
    return h * 3600.0 + mi * 60.0 + s + ms / 1000.0


def format_time_code(seconds: float) -> str:
    total_ms = int(round(seconds * 1000.0))
    h, rest = divmod(total_ms, 3_600_000)
    mi, rest = divmod(rest, 60_000)
    s, ms = divmod(rest, 1000)
    return f"{h % 100:02d}:{mi:02d}:{s:02d}.{ms:03d}"


def _unit_quaternions(q: np.ndarray) -> tuple[np.ndarray | None, str]:
    """(N, 4) float64 -> (normalised, "") or (None, error kind)."""
    n2 = np.einsum("ij,ij->i", q, q)
    # |norm - 1| <= tol as bounds on the squared norm; NaN fails both comparisons
    if not (n2.min() >= _NORM2_LOW and n2.max() <= _NORM2_HIGH):
        return None, ("non_unit_quaternion" if np.isfinite(n2).all() else "non_finite")
    return q / np.sqrt(n2)[:, None], ""


_NORM2_LOW = (1.0 - QUATERNION_NORM_TOLERANCE) ** 2
_NORM2_HIGH = (1.0 + QUATERNION_NORM_TOLERANCE) ** 2
# A float32 quaternion that MVN normalised before sending is unit to ~1e-7 (norm^2 within 2e-7);
# inside this band the renormalisation (a sqrt and a divide per datagram) changes nothing float32 carried.
_NORM2_EXACT = 2e-7


# Sample's own constructor costs about 5 us (18 frozen-field assignments and a pass over every
# sensor field), a quarter of the 20 us a type-02 datagram may take at the 50,000/s target. The hot
# path therefore fills the dataclass's fields directly, with arrays that already are what
# __post_init__ would make (float64, (S, width), read-only); tests check both ways give equal samples.
def _finite(*arrays: np.ndarray) -> bool:
    return all(np.isfinite(a).all() for a in arrays)


def _change_basis_rotations(q: np.ndarray, m: np.ndarray) -> np.ndarray:
    """R_world = M R M^T for unit quaternions q (N, 4) and any orthogonal M (det +-1)."""
    r = Rotation.from_quat(q, scalar_first=True).as_matrix()
    out = np.einsum("ij,njk,lk->nil", m, r, m)
    return Rotation.from_matrix(out).as_quat(scalar_first=True)


class Decoder(DecoderBase):
    """Sans-I/O decoder of MVN network stream datagrams (one feed() = one datagram).

    Options (keyword-only): device_id (prefix of each character's device id, "" -> "char0"),
    position_unit "cm" | "m" | "auto", euler_sequence (scipy notation, type 01), point_id_multiplier
    (256 per the spec's example, or 100).
    """

    KIND = KIND
    FRAMING = "datagram"

    def __init__(self, *, device_id: str = "", position_unit: str = "cm",
                 euler_sequence: str = DEFAULT_EULER_SEQUENCE, point_id_multiplier: int = 256) -> None:
        if position_unit not in ("cm", "m", "auto"):
            raise UsageError(f"position_unit must be 'cm', 'm' or 'auto', not {position_unit!r}")
        if point_id_multiplier not in (100, 256):
            raise UsageError(f"point_id_multiplier must be 256 or 100, not {point_id_multiplier!r}")
        try:
            Rotation.from_euler(euler_sequence, [0.0, 0.0, 0.0])
        except ValueError:
            raise UsageError(f"euler_sequence {euler_sequence!r} is not a scipy Euler sequence") from None
        super().__init__(device_id=device_id)
        self.position_unit_option = position_unit
        self.position_unit: str | None = None if position_unit == "auto" else position_unit
        self.euler_sequence = euler_sequence
        self.point_id_multiplier = point_id_multiplier
        self.trackers: dict[tuple[int, str], SequenceTracker] = {}
        self._pending: OrderedDict[tuple[int, str, int], _Pending] = OrderedDict()
        self._pending_bytes = 0
        self._names: dict[tuple, tuple[str, ...]] = {}
        self._device_ids: dict[int, str] = {}
        self._handlers = {
            "01": self._pose_euler, "02": self._pose_quaternion, "03": self._points,
            "05": self._pose_unity, "12": self._meta_data, "13": self._scale, "20": self._joint_angles,
            "21": self._linear, "22": self._angular, "23": self._trackers, "24": self._center_of_mass,
            "25": self._time_code,
        }

    # ---- the decoder surface ------------------------------------------------------------------
    def on_connect(self) -> None:
        """MVN streams without a handshake: nothing to send."""

    @property
    def gaps(self) -> int:
        return sum(t.gaps for t in self.trackers.values())

    @property
    def missing(self) -> int:
        return sum(t.missing for t in self.trackers.values())

    @property
    def duplicates(self) -> int:
        return sum(t.duplicates for t in self.trackers.values())

    @property
    def stale(self) -> int:
        return sum(t.stale for t in self.trackers.values())

    def feed(self, data: bytes) -> list[Decoded]:
        if type(data) is not bytes:  # bytearray / memoryview from a transport: freeze a copy
            data = bytes(data)
        if len(data) < HEADER_SIZE:
            self.errors.count("truncated", f"{len(data)} bytes, header needs {HEADER_SIZE}")
            return []
        header = parse_header(data)
        if header is None:
            self.errors.count("bad_magic", repr(data[:6]))
            return []
        if header.message_type not in KNOWN_TYPES:
            self.errors.count("unknown_type", header.message_type)
            return []
        if len(data) - HEADER_SIZE != header.payload_size:
            self.errors.count("bad_length", f"type {header.message_type}: payload {len(data) - HEADER_SIZE} B, "
                                            f"header says {header.payload_size}")
            return []
        # a signalling NaN in the payload sets the invalid flag when cast to float64; such values are
        # counted and dropped, so numpy's warning would only be noise
        with np.errstate(invalid="ignore", over="ignore"):
            if header.datagram_counter == LAST_DATAGRAM:  # the usual case: one datagram per sample
                return self._decode(header, data, HEADER_SIZE, header.item_count)
            return self._reassemble(header, data)

    def finish(self) -> list[Decoded]:
        out = [self._incomplete(key, p) for key, p in self._pending.items()]
        self._pending.clear()
        self._pending_bytes = 0
        return out

    # ---- reassembly of multi-datagram samples ---------------------------------------------------
    def _reassemble(self, header: Header, data: bytes) -> list[Decoded]:
        out: list[Decoded] = []
        char, mtype, counter = header.character_id, header.message_type, header.sample_counter
        key = (char, mtype, counter)
        pending = self._pending.get(key)
        if pending is None:
            # a newer sample of the same character and type supersedes older incomplete ones
            for old in [k for k in self._pending if k[0] == char and k[1] == mtype
                        and 0 < (counter - k[2]) % COUNTER_MODULUS < COUNTER_MODULUS // 2]:
                out.append(self._incomplete(old, self._drop_pending(old)))
            pending = _Pending(header)
            self._pending[key] = pending
        if header.index in pending.parts:
            self.errors.count("duplicate_datagram", f"sample {counter} part {header.index}")
            return out
        if (pending.last_index is not None and header.index > pending.last_index) or (
                header.is_last and any(i > header.index for i in pending.parts)):
            self.errors.count("bad_datagram_index", f"sample {counter} part {header.index}")
            return out
        payload = data[HEADER_SIZE:]
        pending.parts[header.index] = (payload, header.item_count)
        pending.nbytes += len(payload)
        self._pending_bytes += len(payload)
        if header.index == 0:
            pending.header = header
        if header.is_last:
            pending.last_index = header.index
        if pending.last_index is not None and len(pending.parts) == pending.last_index + 1:
            self._drop_pending(key)
            parts = [pending.parts[i] for i in range(pending.last_index + 1)]
            blob = b"".join(p for p, _ in parts)
            out += self._decode(pending.header, blob, 0, sum(n for _, n in parts))
            return out
        while self._pending and (self._pending_bytes > MAX_PENDING_BYTES or len(self._pending) > MAX_PENDING_SAMPLES):
            oldest = next(iter(self._pending))
            self.errors.count("reassembly_overflow", f"sample {oldest[2]}")
            out.append(self._incomplete(oldest, self._drop_pending(oldest)))
        return out

    def _drop_pending(self, key: tuple[int, str, int]) -> _Pending:
        pending = self._pending.pop(key)
        self._pending_bytes -= pending.nbytes
        return pending

    def _incomplete(self, key: tuple[int, str, int], pending: _Pending) -> DeviceMessage:
        self.errors.count("incomplete_sample", f"character {key[0]} type {key[1]} sample {key[2]}")
        content = {"character": key[0], "type": key[1], "received": sorted(pending.parts),
                   "expected": None if pending.last_index is None else pending.last_index + 1}
        return DeviceMessage(KIND, self._device_id(key[0]), "incomplete", {"incomplete": content},
                             counter=key[2], device_time_ns=pending.header.time_code_ms * 1_000_000)

    # ---- one complete sample --------------------------------------------------------------------
    def _decode(self, header: Header, data: bytes, offset: int, items: int) -> list[Decoded]:
        mtype = header.message_type
        counter: int | None = header.sample_counter
        if mtype not in UNTRACKED_TYPES:
            # sizes first, so that a malformed datagram does not mark its counter as seen
            size = len(data) - offset
            sizes = ITEM_SIZES.get(mtype)
            if sizes is not None and (items == 0 or all(size != items * n for n in sizes)):
                self.errors.count("bad_length", f"type {mtype}: {size} B for {items} items of {sizes} B")
                return []
            if mtype in SINGLE_ITEM_SIZES and size != SINGLE_ITEM_SIZES[mtype]:
                self.errors.count("bad_length", f"type {mtype}: {size} B, expected {SINGLE_ITEM_SIZES[mtype]}")
                return []
            stream = (header.character_id, mtype)
            tracker = self.trackers.get(stream)
            if tracker is None:
                tracker = self.trackers[stream] = SequenceTracker(modulus=COUNTER_MODULUS)
            counter = tracker.observe(header.sample_counter)
            if counter is None:  # a duplicate or a stale, reordered datagram: counted by the tracker
                return []
        item = self._handlers[mtype](header, data, offset, items, counter)
        return [] if item is None else [item]

    def _items(self, dtype: np.dtype, header: Header, data: bytes, offset: int, items: int) -> np.ndarray | None:
        size = len(data) - offset
        if items == 0 or size != items * dtype.itemsize:
            self.errors.count("bad_length", f"type {header.message_type}: {size} B for {items} items "
                                            f"of {dtype.itemsize} B")
            return None
        return np.frombuffer(data, dtype=dtype, count=items, offset=offset)

    def _device_id(self, character: int) -> str:
        name = self._device_ids.get(character)
        if name is None:
            name = f"{self.device_id}/char{character}" if self.device_id else f"char{character}"
            self._device_ids[character] = name
        return name

    def _sensor_names(self, ids: np.ndarray, header: Header, unity: bool = False) -> tuple[str, ...]:
        # header counts exist from MVN 2019 on; before that the bytes are 0 and ids 24-27 are props
        props = header.props if header.body_segments else MAX_PROPS
        key = (ids.tobytes(), props, unity)
        names = self._names.get(key)
        if names is None:
            if len(self._names) >= MAX_NAME_CACHE:
                self._names.clear()
            name_of = unity_segment_name if unity else (lambda i: segment_name(i, props))
            names = self._names[key] = tuple(name_of(int(i)) for i in ids)
        return names

    def _scale(self, header: Header, data: bytes, offset: int, items: int, counter: int | None) -> DeviceMessage | None:
        content = _parse_scale(data, offset, self.errors)
        if content is None:
            return None
        segs, points = content
        if segs and self.position_unit is None:
            self.position_unit = decide_position_unit(np.array([s["origin"] for s in segs]))
        f = self._unit_factor()
        for s in segs:
            s["origin"] = [v * f for v in s["origin"]]
        for p in points:
            p["position"] = [v * f for v in p["position"]]
        return self._message(header, counter, {"segments": segs, "points": points})

    def _unit_factor(self, raw: np.ndarray | None = None) -> float:
        if self.position_unit is None and raw is not None:
            self.position_unit = decide_position_unit(raw)
        # undecided (auto, nothing seen yet): the specification's cm
        return POSITION_UNITS[self.position_unit or "cm"]

    def _message(self, header: Header, counter: int | None, value: Any) -> DeviceMessage:
        mtype = header.message_type
        return DeviceMessage(KIND, self._device_id(header.character_id), mtype,
                             {"character": header.character_id, CONTENT_KEY[mtype]: value},
                             counter=counter, device_time_ns=header.time_code_ms * 1_000_000)

    def _sample(self, header: Header, counter: int, sensors: tuple[str, ...], extras: dict | None = None,
                **fields: np.ndarray) -> Sample:
        base = {"character": header.character_id}
        if extras:
            base.update(extras)
        return Sample(KIND, self._device_id(header.character_id), counter, header.time_code_ms * 1_000_000,
                      sensors, message=header.message_type, extras=base, **fields)

    # ---- per-type payloads ----------------------------------------------------------------------
    def _pose_quaternion(self, header, data, offset, items, counter):
        # the hot path: one float64 conversion of the whole payload viewed as (N, 8) big-endian f4
        # (column 0, the i4 segment id, is read separately for naming)
        if items == 0 or len(data) - offset != items * POSE_ITEM_SIZE:
            self.errors.count("bad_length", f"type 02: {len(data) - offset} B for {items} items of {POSE_ITEM_SIZE} B")
            return None
        block = np.frombuffer(data, ">f4", items * 8, offset).reshape(items, 8).astype(np.float64)
        q = block[:, 4:8]
        norms2 = (q * q).sum(axis=1).tolist()  # Python's min/max over 23 floats beat numpy's reductions
        low, high = min(norms2), max(norms2)
        pos = block[:, 1:4]
        # Python's min/max skip NaN, so NaN and inf are caught by the sums, which propagate them
        if not (low >= _NORM2_LOW and high <= _NORM2_HIGH and math.isfinite(sum(norms2) + pos.sum())):
            self.errors.count("non_unit_quaternion" if np.isfinite(block[:, 1:]).all() else "non_finite",
                              f"type 02 sample {counter}")
            return None
        if low < 1.0 - _NORM2_EXACT or high > 1.0 + _NORM2_EXACT:
            q = q / np.sqrt(np.array(norms2))[:, None]
        if self.position_unit is None:
            self._unit_factor(pos)
        unit = self.position_unit or "cm"
        if unit != "m":
            pos *= POSITION_UNITS[unit]
        ids = np.frombuffer(data, ">i4", items * 8, offset)[::8]
        char = header.character_id
        pos.setflags(write=False)
        q.setflags(write=False)
        return Sample.trusted(device_kind=KIND, device_id=self._device_id(char), counter=counter,
                               device_time_ns=header.time_code_ms * 1_000_000,
                               sensors=self._sensor_names(ids, header), message="02",
                               extras={"character": char, "position_unit": unit}, quaternion=q, position=pos)

    def _pose_euler(self, header, data, offset, items, counter):
        arr = self._items(LAYOUTS["01"], header, data, offset, items)
        if arr is None:
            return None
        pos = arr["position"].astype(np.float64)
        euler = arr["euler"].astype(np.float64)
        # a rotation angle beyond 1e6 degrees is not a pose, and scipy would lose all precision
        if not _finite(pos, euler) or (np.abs(euler) > 1e6).any():
            self.errors.count("non_finite", f"type 01 sample {counter}")
            return None
        q_yup = Rotation.from_euler(self.euler_sequence, euler, degrees=True).as_quat(scalar_first=True)
        q = quat_change_basis(q_yup, YUP_TO_WORLD)
        pos = pos @ YUP_TO_WORLD.T
        pos *= self._unit_factor(pos)
        return self._sample(header, counter, self._sensor_names(arr["id"], header),
                            {"position_unit": self.position_unit or "cm", "euler_sequence": self.euler_sequence},
                            quaternion=q, position=pos)

    def _pose_unity(self, header, data, offset, items, counter):
        arr = self._items(LAYOUTS["05"], header, data, offset, items)
        if arr is None:
            return None
        pos = arr["position"].astype(np.float64)
        q, err = _unit_quaternions(arr["quaternion"].astype(np.float64))
        if q is None or not np.isfinite(pos).all():
            self.errors.count(err or "non_finite", f"type 05 sample {counter}")
            return None
        names = self._sensor_names(arr["id"], header, unity=True)
        q = _change_basis_rotations(q, UNITY_TO_WORLD)
        pos = pos @ UNITY_TO_WORLD.T
        # only the pelvis and props are global positions: decide the unit from the item spread as usual
        pos *= self._unit_factor(pos)
        global_segments = tuple(n for n in names if n == "Pelvis" or n in PROP_NAMES)
        return self._sample(header, counter, names,
                            {"position_unit": self.position_unit or "cm", "global_segments": global_segments},
                            quaternion=q, position=pos)

    def _linear(self, header, data, offset, items, counter):
        arr = self._items(LAYOUTS["21"], header, data, offset, items)
        if arr is None:
            return None
        pos, vel, acc = (arr[k].astype(np.float64) for k in ("position", "velocity", "acceleration"))
        if not _finite(pos, vel, acc):
            self.errors.count("non_finite", f"type 21 sample {counter}")
            return None
        f = self._unit_factor(pos)
        return self._sample(header, counter, self._sensor_names(arr["id"], header),
                            {"position_unit": self.position_unit or "cm"},
                            position=pos * f, velocity=vel * f, free_acceleration=acc * f)

    def _angular(self, header, data, offset, items, counter):
        arr = self._items(LAYOUTS["22"], header, data, offset, items)
        if arr is None:
            return None
        q, err = _unit_quaternions(arr["quaternion"].astype(np.float64))
        w, a = arr["angular_velocity"].astype(np.float64), arr["angular_acceleration"].astype(np.float64)
        if q is None or not _finite(w, a):
            self.errors.count(err or "non_finite", f"type 22 sample {counter}")
            return None
        return self._sample(header, counter, self._sensor_names(arr["id"], header),
                            quaternion=q, angular_velocity=w, angular_acceleration=a)

    def _trackers(self, header, data, offset, items, counter):
        size = len(data) - offset
        layout = next((n for n in TRACKER_LAYOUTS if items and size == items * n), None)
        if layout is None:
            self.errors.count("bad_length", f"type 23: {size} B for {items} trackers (44 or 68 B each)")
            return None
        arr = np.frombuffer(data, dtype=TRACKER_LAYOUTS[layout], count=items, offset=offset)
        q, err = _unit_quaternions(arr["quaternion"].astype(np.float64))
        fields = {k: arr[k].astype(np.float64) for k in arr.dtype.names if k not in ("id", "quaternion")}
        if q is None or not _finite(*fields.values()):
            self.errors.count(err or "non_finite", f"type 23 sample {counter}")
            return None
        return self._sample(header, counter, self._sensor_names(arr["id"], header), {"tracker_layout": layout},
                            quaternion=q, **fields)

    def _points(self, header, data, offset, items, counter):
        arr = self._items(LAYOUTS["03"], header, data, offset, items)
        if arr is None:
            return None
        pos = arr["position"].astype(np.float64)
        if not np.isfinite(pos).all():
            self.errors.count("non_finite", f"type 03 sample {counter}")
            return None
        pos = pos @ YUP_TO_WORLD.T
        pos *= self._unit_factor(pos)
        mult = self.point_id_multiplier
        points = [{"id": int(i), "segment": segment_name(int(i) // mult), "local_id": int(i) % mult,
                   "position": p.tolist()} for i, p in zip(arr["id"], pos)]
        return self._message(header, counter, points)

    def _joint_angles(self, header, data, offset, items, counter):
        arr = self._items(LAYOUTS["20"], header, data, offset, items)
        if arr is None:
            return None
        rot = arr["rotation"].astype(np.float64)
        if not np.isfinite(rot).all():
            self.errors.count("non_finite", f"type 20 sample {counter}")
            return None
        mult = self.point_id_multiplier
        joints = [{"parent_point_id": int(p), "child_point_id": int(c),
                   "parent_segment": segment_name(int(p) // mult), "child_segment": segment_name(int(c) // mult),
                   "rotation": (r * DEG).tolist()} for p, c, r in zip(arr["parent"], arr["child"], rot)]
        return self._message(header, counter, joints)

    def _center_of_mass(self, header, data, offset, items, counter):
        arr = self._items(LAYOUTS["24"], header, data, offset, max(items, 1))
        if arr is None:
            return None
        pos = arr["position"][0].astype(np.float64)
        if not np.isfinite(pos).all():
            self.errors.count("non_finite", f"type 24 sample {counter}")
            return None
        return self._message(header, counter, (pos * self._unit_factor()).tolist())

    def _time_code(self, header, data, offset, items, counter):
        raw = data[offset:]
        if len(raw) != TIME_CODE_LENGTH:
            self.errors.count("bad_length", f"type 25: {len(raw)} B, time code is {TIME_CODE_LENGTH}")
            return None
        text = raw.decode("ascii", errors="replace")
        seconds = parse_time_code(text)
        if seconds is None:
            self.errors.count("bad_time_code", repr(raw))
            return None
        return self._message(header, counter, {"text": text, "seconds": seconds})

    def _meta_data(self, header, data, offset, items, counter):
        text = data[offset:].decode("utf-8", errors="replace")
        tags: dict[str, str] = {}
        for line in text.splitlines():
            tag, sep, value = line.partition(":")
            if sep and tag.strip():  # spec 2.6.1: "tagname:value" lines; unknown tags are kept as text
                tags[tag.strip()] = value.strip()
        return self._message(header, counter, tags)


class _Pending:
    """The parts of one multi-datagram sample received so far."""

    __slots__ = ("header", "parts", "last_index", "nbytes")

    def __init__(self, header: Header) -> None:
        self.header = header
        self.parts: dict[int, tuple[bytes, int]] = {}
        self.last_index: int | None = None
        self.nbytes = 0


def _read_string(data: bytes, pos: int) -> tuple[str, int] | None:
    if pos + 4 > len(data):
        return None
    (length,) = STRING_LENGTH.unpack_from(data, pos)
    pos += 4
    if length < 0 or pos + length > len(data):
        return None
    return data[pos:pos + length].decode("utf-8", errors="replace"), pos + length


def _parse_scale(data: bytes, offset: int, errors: ErrorCounts) -> tuple[list, list] | None:
    """Type 13 (spec 2.6.2): segment origins and points; raw units. None (counted) when malformed."""
    pos = offset
    segs: list[dict] = []
    points: list[dict] = []
    if pos + 4 > len(data):
        errors.count("bad_length", "type 13: no segment count")
        return None
    (n_segs,) = COUNT.unpack_from(data, pos)
    pos += 4
    if n_segs * (4 + SCALE_SEGMENT.size) > len(data) - pos:  # each needs at least its length and xyz
        errors.count("bad_length", f"type 13: {n_segs} segments cannot fit")
        return None
    for _ in range(n_segs):
        got = _read_string(data, pos)
        if got is None or got[1] + SCALE_SEGMENT.size > len(data):
            errors.count("bad_length", "type 13: segment runs past the payload")
            return None
        name, pos = got
        xyz = SCALE_SEGMENT.unpack_from(data, pos)
        pos += SCALE_SEGMENT.size
        segs.append({"name": name, "origin": list(xyz)})
    if pos + 4 > len(data):
        errors.count("bad_length", "type 13: no point count")
        return None
    (n_points,) = COUNT.unpack_from(data, pos)
    pos += 4
    if n_points * (SCALE_POINT_HEAD.size + 4 + SCALE_POINT_TAIL.size) > len(data) - pos:
        errors.count("bad_length", f"type 13: {n_points} points cannot fit")
        return None
    for _ in range(n_points):
        if pos + SCALE_POINT_HEAD.size > len(data):
            errors.count("bad_length", "type 13: point runs past the payload")
            return None
        seg_id, point_id = SCALE_POINT_HEAD.unpack_from(data, pos)
        got = _read_string(data, pos + SCALE_POINT_HEAD.size)
        if got is None or got[1] + SCALE_POINT_TAIL.size > len(data):
            errors.count("bad_length", "type 13: point runs past the payload")
            return None
        name, pos = got
        flags, x, y, z = SCALE_POINT_TAIL.unpack_from(data, pos)
        pos += SCALE_POINT_TAIL.size
        points.append({"segment_id": seg_id, "point_id": point_id, "name": name, "flags": flags,
                       "position": [x, y, z]})
    if pos != len(data):
        errors.count("bad_length", f"type 13: {len(data) - pos} bytes after the last point")
        return None
    values = [v for s in segs for v in s["origin"]] + [v for p in points for v in p["position"]]
    if not all(math.isfinite(v) for v in values):
        errors.count("non_finite", "type 13")
        return None
    return segs, points


# ---- JSON ---------------------------------------------------------------------------------------
_SAMPLE_KEYS = {
    "01": ("segments", ("position", "quaternion")),
    "02": ("segments", ("position", "quaternion")),
    "05": ("segments", ("position", "quaternion")),
    "21": ("linear_kinematics", ("position", "velocity", "free_acceleration")),
    "22": ("angular_kinematics", ("quaternion", "angular_velocity", "angular_acceleration")),
    "23": ("tracker_kinematics", ("quaternion", "free_acceleration", "acceleration", "rate_of_turn", "magnetic_field")),
}


def to_json(item: Sample | DeviceMessage) -> dict:
    """The JSON object ``cli.py decode`` prints for one decoded item."""
    t = None if item.device_time_ns is None else item.device_time_ns / NS_PER_S
    if isinstance(item, Sample):
        out: dict[str, Any] = {"t": t, "seq": item.counter, "character": item.extras.get("character"),
                               "type": item.message}
        key, names = _SAMPLE_KEYS.get(item.message, ("segments", tuple(item.fields())))
        arrays = {n: getattr(item, n) for n in names if getattr(item, n) is not None}
        lists = {n: a.tolist() for n, a in arrays.items()}
        out[key] = {s: {n: lists[n][i] for n in lists} for i, s in enumerate(item.sensors)}
        for extra in ("position_unit", "tracker_layout", "global_segments", "euler_sequence"):
            if extra in item.extras:
                value = item.extras[extra]
                out[extra] = list(value) if isinstance(value, tuple) else value
        return out
    content = dict(item.content)
    out = {"t": t, "seq": item.counter, "character": content.pop("character", None), "type": item.message}
    if item.message == "incomplete":
        inner = dict(content["incomplete"])
        out["character"] = inner.pop("character", None)
        out["incomplete"] = inner
        return out
    out.update(content)
    return out


# ---- encoders -----------------------------------------------------------------------------------
def encode_header(message_type: str, *, sample_counter: int, datagram_counter: int = LAST_DATAGRAM,
                  item_count: int, time_code_ms: int, character_id: int = 0, body_segments: int = BODY_SEGMENTS,
                  props: int = 0, finger_segments: int = 0, payload_size: int) -> bytes:
    if len(message_type) != 2 or not message_type.isdigit():
        raise UsageError(f"message type must be two digits, not {message_type!r}")
    return HEADER.pack(ID_PREFIX + message_type.encode("ascii"), sample_counter % COUNTER_MODULUS,
                       datagram_counter, item_count, time_code_ms % COUNTER_MODULUS, character_id,
                       body_segments, props, finger_segments, payload_size)


def _pack(dtype: np.dtype, **columns: Any) -> bytes:
    n = len(next(iter(columns.values())))
    arr = np.zeros(n, dtype=dtype)
    for name, values in columns.items():
        arr[name] = np.asarray(values).reshape(arr[name].shape)
    return arr.tobytes()


def encode_pose_euler(ids: Sequence[int], positions: np.ndarray, euler_deg: np.ndarray) -> bytes:
    """Type 01 payload: positions (N, 3) and Euler angles (N, 3) degrees, Y-up, device units."""
    return _pack(LAYOUTS["01"], id=ids, position=positions, euler=euler_deg)


def encode_pose_quaternion(ids: Sequence[int], positions: np.ndarray, quaternions: np.ndarray) -> bytes:
    """Type 02 payload: positions (N, 3) in device units, Z-up; quaternions (N, 4) (w, x, y, z)."""
    return _pack(LAYOUTS["02"], id=ids, position=positions, quaternion=quaternions)


def encode_points(ids: Sequence[int], positions: np.ndarray) -> bytes:
    """Type 03 payload: point ids (256 * segment id + local id) and positions (N, 3), Y-up."""
    return _pack(LAYOUTS["03"], id=ids, position=positions)


def encode_pose_unity(ids: Sequence[int], positions: np.ndarray, quaternions: np.ndarray) -> bytes:
    """Type 05 payload, already in Unity's frame and segment order (ids = Unity index + 1)."""
    return _pack(LAYOUTS["05"], id=ids, position=positions, quaternion=quaternions)


def encode_meta_data(tags: dict[str, str]) -> bytes:
    """Type 12 payload: "tag:value" lines, each ended by a newline."""
    return "".join(f"{k}:{v}\n" for k, v in tags.items()).encode("utf-8")


def _string(text: str) -> bytes:
    raw = text.encode("utf-8")
    return STRING_LENGTH.pack(len(raw)) + raw


def encode_scale(segments: Iterable[tuple[str, Sequence[float]]] = (),
                 points: Iterable[tuple[int, int, str, int, Sequence[float]]] = ()) -> bytes:
    """Type 13 payload: (name, origin xyz) segments, then (segment id, point id, name, flags, xyz) points."""
    segments, points = list(segments), list(points)
    out = [COUNT.pack(len(segments))]
    out += [_string(name) + SCALE_SEGMENT.pack(*xyz) for name, xyz in segments]
    out.append(COUNT.pack(len(points)))
    out += [SCALE_POINT_HEAD.pack(s, p) + _string(name) + SCALE_POINT_TAIL.pack(flags, *xyz)
            for s, p, name, flags, xyz in points]
    return b"".join(out)


def encode_joint_angles(parent_ids: Sequence[int], child_ids: Sequence[int], rotations_deg: np.ndarray) -> bytes:
    """Type 20 payload: parent and child point ids, rotation about x, y, z in degrees."""
    return _pack(LAYOUTS["20"], parent=parent_ids, child=child_ids, rotation=rotations_deg)


def encode_linear_kinematics(ids, positions, velocities, accelerations) -> bytes:
    """Type 21 payload (device units, Z-up)."""
    return _pack(LAYOUTS["21"], id=ids, position=positions, velocity=velocities, acceleration=accelerations)


def encode_angular_kinematics(ids, quaternions, angular_velocities, angular_accelerations) -> bytes:
    """Type 22 payload (rad/s, rad/s^2, Z-up)."""
    return _pack(LAYOUTS["22"], id=ids, quaternion=quaternions, angular_velocity=angular_velocities,
                 angular_acceleration=angular_accelerations)


def encode_tracker_kinematics(ids, quaternions, free_accelerations, magnetic_fields,
                              accelerations=None, rates_of_turn=None) -> bytes:
    """Type 23 payload: the 44-byte layout, or the 68-byte one when accelerations and rates are given."""
    if (accelerations is None) != (rates_of_turn is None):
        raise UsageError("the 68-byte type 23 layout needs both accelerations and rates_of_turn")
    if accelerations is None:
        return _pack(TRACKER_LAYOUTS[44], id=ids, quaternion=quaternions, free_acceleration=free_accelerations,
                     magnetic_field=magnetic_fields)
    return _pack(TRACKER_LAYOUTS[68], id=ids, quaternion=quaternions, free_acceleration=free_accelerations,
                 acceleration=accelerations, rate_of_turn=rates_of_turn, magnetic_field=magnetic_fields)


def encode_center_of_mass(position: Sequence[float]) -> bytes:
    return _pack(LAYOUTS["24"], position=[position])


def encode_time_code(text: str) -> bytes:
    raw = text.encode("ascii")
    if len(raw) != TIME_CODE_LENGTH:
        raise UsageError(f"a time code is {TIME_CODE_LENGTH} characters HH:MM:SS.mmm, not {text!r}")
    return raw


def encode_datagrams(message_type: str, payload: bytes, item_count: int, *, sample_counter: int,
                     time_code_ms: int, character_id: int = 0, body_segments: int = BODY_SEGMENTS,
                     props: int = 0, finger_segments: int = 0,
                     max_datagram_size: int = DEFAULT_MTU_DATAGRAM) -> list[bytes]:
    """One sample as datagrams of at most max_datagram_size bytes, split between whole items.

    Fixed-size item types are split as the spec's datagram counter describes (0, 1, .. 0x80|last);
    variable types (12, 13, 25) must fit one datagram.
    """
    common = dict(sample_counter=sample_counter, time_code_ms=time_code_ms, character_id=character_id,
                  body_segments=body_segments, props=props, finger_segments=finger_segments)
    room = min(max_datagram_size, MAX_DATAGRAM) - HEADER_SIZE
    if len(payload) <= room:
        return [encode_header(message_type, datagram_counter=LAST_DATAGRAM, item_count=item_count,
                              payload_size=len(payload), **common) + payload]
    if message_type in VARIABLE_TYPES or item_count == 0 or len(payload) % item_count:
        raise UsageError(f"a type {message_type} payload of {len(payload)} B does not fit {max_datagram_size} B")
    item_size = len(payload) // item_count
    per = room // item_size
    if per == 0:
        raise UsageError(f"max_datagram_size {max_datagram_size} cannot hold one {item_size}-byte item")
    chunks = [(i, min(per, item_count - i)) for i in range(0, item_count, per)]
    if len(chunks) > DATAGRAM_INDEX_MASK + 1:
        raise UsageError(f"{len(chunks)} datagrams exceed the 7-bit datagram counter")
    out = []
    for k, (start, n) in enumerate(chunks):
        part = payload[start * item_size:(start + n) * item_size]
        flag = LAST_DATAGRAM if k == len(chunks) - 1 else 0
        out.append(encode_header(message_type, datagram_counter=flag | k, item_count=n,
                                 payload_size=len(part), **common) + part)
    return out


def _tpose_origins(motion: BodyMotion) -> np.ndarray:
    """(23, 3) m: segment origins with every orientation identity (spec 2.6.2's T-pose), Z-up: the
    motion's own body."""
    if motion.rest_origins is None:
        raise UsageError("an MVN stream carries the body's T-pose (its scale packets): this motion has no rest_origins")
    origins = np.asarray(motion.rest_origins, dtype=np.float64)
    if origins.shape != (len(MVN_SEGMENTS), 3):
        raise UsageError(f"rest_origins are ({len(MVN_SEGMENTS)}, 3) for the MVN segments, not {origins.shape}")
    return origins


def _scale_points(origins: np.ndarray) -> list[tuple[int, int, str, int, np.ndarray]]:
    """Points of each segment relative to its origin: local id 1 = the origin (its joint to the parent),
    then the joints to its children, in MVNX order (so Pelvis's local ids follow MVNX's point list)."""
    points = []
    for s, name in enumerate(MVN_SEGMENTS):
        own = JOINT_OF_SEGMENT.get(name, "pHipOrigin")
        entries = [(own, np.zeros(3))]
        entries += [(JOINT_OF_SEGMENT[MVN_SEGMENTS[c]], origins[c] - origins[s])
                    for c in range(len(MVN_SEGMENTS)) if MVN_PARENTS[c] == s]
        points += [(s + 1, local + 1, label, 0, xyz) for local, (label, xyz) in enumerate(entries)]
    return points


def _joint_point_ids(origins: np.ndarray, multiplier: int = 256) -> tuple[list[int], list[int], list[int]]:
    """Per joint (child segment index): parent point id, child point id (local 1 = origin)."""
    pts = _scale_points(origins)
    lookup = {(seg, label): local for seg, local, label, _, _ in pts}
    parents, children, child_index = [], [], []
    for c in range(1, len(MVN_SEGMENTS)):
        p = MVN_PARENTS[c]
        label = JOINT_OF_SEGMENT[MVN_SEGMENTS[c]]
        parents.append(multiplier * (p + 1) + lookup[(p + 1, label)])
        children.append(multiplier * (c + 1) + 1)
        child_index.append(c)
    return parents, children, child_index


def encode_motion(motion: BodyMotion, *, types: Sequence[str] = ("02",), rate_hz: float | None = None,
                  characters: int = 1, position_unit: str = "cm", character_info: bool = True,
                  tracker_layout: int = 44, trackers: Sequence[str] = FULL_BODY_TRACKERS,
                  max_datagram_size: int = DEFAULT_MTU_DATAGRAM, character_spacing_m: float = 1.5,
                  names: Sequence[str] | None = None) -> list[tuple[int, bytes]]:
    """The datagrams MVN would stream for ``motion``: (time ns since stream start, datagram).

    Like MVN Analyze: type 12 meta data and the type 13 scale packets (segments first, then points)
    once at the start per character, then at every frame one sample of each requested type per
    character. rate_hz: MVN streams at 60-240 Hz; None keeps the motion's own rate. Character c is
    the same motion shifted by c * character_spacing_m along world y. Positions in position_unit.
    """
    unknown = [t for t in types if t not in KNOWN_TYPES or t in ("12", "13")]
    if unknown:
        raise UsageError(f"cannot encode message types {unknown}; per-frame types: 01 02 03 05 20 21 22 23 24 25")
    if position_unit not in POSITION_UNITS:
        raise UsageError(f"position_unit must be 'cm' or 'm', not {position_unit!r}")
    if tracker_layout not in TRACKER_LAYOUTS:
        raise UsageError(f"tracker_layout must be 44 or 68, not {tracker_layout!r}")
    if rate_hz is not None and abs(rate_hz - motion.rate_hz) > 1e-6 * rate_hz:
        motion = motion.at_rate(rate_hz)
    unit = 1.0 / POSITION_UNITS[position_unit]
    S = len(MVN_SEGMENTS)
    ids = np.arange(1, S + 1)
    tracker_idx = [MVN_SEGMENTS.index(n) for n in trackers]
    origins = _tpose_origins(motion)
    parents_pid, children_pid, joint_child = _joint_point_ids(origins)
    t0 = float(motion.time_s[0])
    out: list[tuple[int, bytes]] = []

    for c in range(characters):
        common = dict(character_id=c, max_datagram_size=max_datagram_size)
        if character_info:
            name = names[c] if names and c < len(names) else f"Actor {c + 1}"
            meta = encode_meta_data({"name": name, "xmid": f"{0x00B0_0000 + c:08X}", "color": "E96417"})
            out.append((0, encode_datagrams("12", meta, 1, sample_counter=0, time_code_ms=0, **common)[0]))
            segs = [(n, origins[i] * unit) for i, n in enumerate(MVN_SEGMENTS)]
            out.append((0, encode_datagrams("13", encode_scale(segs, ()), len(segs), sample_counter=0,
                                            time_code_ms=0, **common)[0]))
            pts = _scale_points(origins)
            for start in range(0, len(pts), 12):  # point subsets small enough for one datagram each
                chunk = [(s, p, n, f, xyz * unit) for s, p, n, f, xyz in pts[start:start + 12]]
                out += [(0, d) for d in encode_datagrams("13", encode_scale((), chunk), len(chunk), sample_counter=0,
                                                         time_code_ms=0, **common)]

    offsets = [np.array([0.0, c * character_spacing_m, 0.0]) for c in range(characters)]
    for k, t in enumerate(motion.time_s):
        time_ns = int(round((t - t0) * NS_PER_S))
        tc = int(round((t - t0) * 1000.0))
        q = motion.quaternion[k]
        for c in range(characters):
            p_world = motion.position[k] + offsets[c]
            frame = dict(sample_counter=k, time_code_ms=tc, character_id=c, max_datagram_size=max_datagram_size)
            for mtype in types:
                payload, n = _frame_payload(mtype, motion, k, q, p_world, unit, ids, tracker_idx,
                                            parents_pid, children_pid, joint_child, tracker_layout, t - t0)
                out += [(time_ns, d) for d in encode_datagrams(mtype, payload, n, **frame)]
    return out


def _frame_payload(mtype, motion, k, q, p_world, unit, ids, tracker_idx, parents_pid, children_pid,
                   joint_child, tracker_layout, t_rel) -> tuple[bytes, int]:
    S = len(ids)
    if mtype == "02":
        return encode_pose_quaternion(ids, p_world * unit, q), S
    if mtype == "01":
        q_yup = quat_change_basis(q, YUP_TO_WORLD.T)
        euler = Rotation.from_quat(q_yup, scalar_first=True).as_euler(DEFAULT_EULER_SEQUENCE, degrees=True)
        return encode_pose_euler(ids, (p_world @ YUP_TO_WORLD) * unit, euler), S
    if mtype == "03":
        pid = [256 * i + 1 for i in ids]  # each segment's origin point (local id 1)
        return encode_points(pid, (p_world @ YUP_TO_WORLD) * unit), S
    if mtype == "05":
        return _unity_payload(q, p_world, unit), S
    if mtype == "20":
        parents = np.array([MVN_PARENTS[c] for c in joint_child])
        rel = quat_multiply(quat_conjugate(q[parents]), q[joint_child])
        zxy = Rotation.from_quat(rel, scalar_first=True).as_euler("ZXY", degrees=True)  # MVN joint angle order
        return encode_joint_angles(parents_pid, children_pid, zxy[:, [1, 2, 0]]), len(joint_child)
    if mtype == "21":
        return encode_linear_kinematics(ids, p_world * unit, motion.velocity[k] * unit,
                                        motion.free_acceleration[k] * unit), S
    if mtype == "22":
        return encode_angular_kinematics(ids, q, motion.angular_velocity[k], motion.angular_acceleration[k]), S
    if mtype == "23":
        ti = tracker_idx
        extra = {} if tracker_layout == 44 else {"accelerations": motion.acceleration[k][ti],
                                                 "rates_of_turn": motion.rate_of_turn[k][ti]}
        return encode_tracker_kinematics(ids[ti], q[ti], motion.free_acceleration[k][ti],
                                         motion.magnetic_field[k][ti], **extra), len(ti)
    if mtype == "24":
        return encode_center_of_mass(np.mean(p_world, axis=0) * unit), 1
    return encode_time_code(format_time_code(t_rel)), 1  # "25"


def _unity_payload(q: np.ndarray, p_world: np.ndarray, unit: float) -> bytes:
    """Type 05 for one frame: Unity order, pelvis global, other segments relative to their parent."""
    order = [MVN_SEGMENTS.index(n) for n in UNITY_SEGMENTS]
    parents = np.array([max(MVN_PARENTS[s], 0) for s in range(len(MVN_SEGMENTS))])
    q_rel = quat_multiply(quat_conjugate(q[parents]), q)
    p_rel = quat_rotate(quat_conjugate(q[parents]), p_world - p_world[parents])
    q_rel[0], p_rel[0] = q[0], p_world[0]
    m = UNITY_TO_WORLD.T  # world -> Unity
    q_u = _change_basis_rotations(q_rel[order], m)
    p_u = p_rel[order] @ m.T * unit
    return encode_pose_unity(np.arange(1, len(order) + 1), p_u, q_u)


__all__ = [
    "KIND", "DEFAULT_PORT", "USB_IDS", "Decoder", "to_json", "encode_motion", "encode_datagrams",
    "encode_header", "encode_pose_euler", "encode_pose_quaternion", "encode_points", "encode_pose_unity",
    "encode_meta_data", "encode_scale", "encode_joint_angles", "encode_linear_kinematics",
    "encode_angular_kinematics", "encode_tracker_kinematics", "encode_center_of_mass", "encode_time_code",
    "parse_header", "decide_position_unit", "segment_name", "unity_segment_name",
]

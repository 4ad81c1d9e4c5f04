"""Loose-tracker calibration: sensor-to-segment mounting from a still N-pose or T-pose, heading reset,
per-tracker yaw reset, and untracked SMPL joints filled along the chain.

Body segments
    A tracker is assigned to one of the 23 Xsens MVN segments (core.conventions.MVN_SEGMENTS). The
    session's device metadata may name it by the MVN segment ("RightForeArm") or by the SMPL joint
    that segment drives ("right_elbow", body.skeleton.MVN_TO_SMPL); both resolve to the MVN
    segment (``segment_name``). SMPL joints driven by two segments take the first (spine1 -> L5).
    Segment orientations use MVN's segment frames, as sim.segment_motion and MVNX do: at the identity
    rotation a segment's axes are x forward, y left, z up, and all-identity is the T-pose facing world
    +x. This is body/skeleton.py's rest convention seen from MVN: the SMPL global rotation of the
    joint a segment drives is G = R_segment REST_TO_WORLD, so the T-pose (SMPL's rest) facing +x has
    G = REST_TO_WORLD for every joint.

Poses (``pose_orientations``)
    T-pose: every segment at the identity. N-pose: standing, arms straight down by the sides: the
    upper arm, forearm and hand of each side turned 90 deg about the forward axis (world x) from the
    T-pose (right arm +90 deg, left arm -90 deg); all else as in the T-pose.

Calibration (``calibrate``)
    Per tracker, the window's mean sensor orientation q_s (eigenvector average, ``quat_average``)
    and its spread (95th percentile angle of the window's samples from the mean, deg; above
    ``max_spread_deg`` it is an InputError naming the tracker). Capture model:
        R_segment(t) = H_k R_sensor(t) R_mount^-1,   R_mount = R_pose^-1 H_k q_s,
    where H_k is a yaw about world z. One static pose shows the mounting's tilt but not its yaw
    about the vertical, so each heading comes from an assumption (stated here, and the reason a
    second tracker kind exists):
    - Body heading: the most central tracked segment among trackers with a shared magnetic north
      (Pelvis first, then up the spine, then out along the limbs: MVN tree depth, then MVN order) is
      assumed to be worn with no yaw between sensor and segment; H_body turns that sensor's heading
      (``heading_of``: the twist of its orientation about world z) to 0, so the body faces +x in
      the pose. Every shared-north tracker then uses H_body and may be mounted at any rotation.
    - Per-tracker yaw reset, for trackers without a shared north (``PER_TRACKER_YAW_KINDS``:
      SlimeVR, Joy-Con, BNO08x RVC: 6-axis fusion whose yaw starts wherever the tracker was
      switched on): H_k turns that tracker's own heading to the body heading, assuming it too is
      worn with no yaw between sensor and segment in the pose. ``yaw_offset_rad`` is H_k's angle
      relative to H_body (0 for shared-north trackers). With no shared-north tracker at all, the
      body heading is 0 and every tracker is reset on its own.

Untracked joints (``fill_untracked``)
    On the SMPL tree, in tree order: a joint between its (tracked or already filled) parent p and
    the nearest tracked joint d below it takes G_p (G_p^-1 G_d)^(1/n), n = depth(d) - depth(p): the
    relative rotation split evenly over the n local rotations of the chain. A joint with no tracked
    joint below it keeps its parent's orientation (local rotation identity). An untracked pelvis
    takes the orientation of the nearest tracked joint (tree depth, then SMPL order).

Trackers as a Motion (``tracker_motion``; a session's: ingest.session_motion.motion_from_session_trackers)
    Every tracker of the session's stored calibration (the "calibration" metadata record) gives its
    first sensor's orientations with their session times. They are put on one uniform grid of
    session time (``rate_hz``; default the slowest tracker's measured rate, to whole Hz) over the
    span every tracker covers, by slerp between each tracker's neighbouring samples; a grid frame
    where some tracker's neighbouring samples lie more than MAX_GAP_S apart is marked invalid (its
    values are still the interpolation, so every array stays finite; provenance "gap"). Then
    apply_calibration (segment orientations), fill_untracked (SMPL global rotations), local
    rotations and joints by FK on the given skeleton. Orientation-only trackers carry no position:
    the root stays at one fixed place, the skeleton's upright standing pelvis (Skeleton.
    standing_trans: x = y = 0, feet on z = 0) on every frame, so the body turns and bends in place
    and never walks or sits down. Foot contacts: none (all False).
"""
from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from body.motion import Motion
from body.sampling import sample_quaternions, sampling
from body.skeleton import MVN_TO_SMPL, REST_TO_WORLD, forward_kinematics, local_from_global
from core.conventions import MVN_PARENTS, MVN_SEGMENTS, SMPL_JOINTS, SMPL_PARENTS
from core.errors import InputError, UsageError
from core.rotations import (
    matrix_to_quat,
    quat_canonical,
    quat_conjugate,
    quat_from_axis_angle,
    quat_multiply,
    quat_normalize,
    quat_to_axis_angle,
    quat_to_matrix,
    quat_valid,
)

POSES = ("npose", "tpose")
# Device kinds whose orientation has no shared magnetic north (yaw from gyro integration only), so
# each needs its own yaw reset; the others (xbus, witmotion, xsens-mvn) fuse a magnetometer.
PER_TRACKER_YAW_KINDS = frozenset({"slimevr", "joycon", "bno08x-rvc"})
# A person holding a pose sways by 1-3 deg (Xsens MVN manual: "stand still" during calibration);
# 8 deg at the 95th percentile is clearly movement, not sway or sensor noise.
MAX_SPREAD_DEG = 8.0
SPREAD_PERCENTILE = 95.0  # a single spike (a bumped sensor) does not fail the check
CALIBRATION_FORMAT = "couch-calibration-v1"
MIN_WINDOW_SAMPLES = 3  # fewer samples give no meaningful spread

_SEGMENT_INDEX = {name: i for i, name in enumerate(MVN_SEGMENTS)}
_SEGMENT_LOWER = {name.lower(): name for name in MVN_SEGMENTS}
_JOINT_INDEX = {name: i for i, name in enumerate(SMPL_JOINTS)}
_REST_TO_WORLD_Q = matrix_to_quat(REST_TO_WORLD)
_N_POSE_ARM_DEG = {"Right": 90.0, "Left": -90.0}  # about world x (forward): arms from out to down
_ARM_PARTS = ("UpperArm", "ForeArm", "Hand")


def _depth(parents: tuple[int, ...], i: int) -> int:
    d = 0
    while parents[i] >= 0:
        i = parents[i]
        d += 1
    return d


_MVN_DEPTH = tuple(_depth(MVN_PARENTS, i) for i in range(len(MVN_SEGMENTS)))
_SMPL_DEPTH = tuple(_depth(SMPL_PARENTS, i) for i in range(len(SMPL_JOINTS)))
# SMPL joints each MVN segment drives (inverse of MVN_TO_SMPL); spine1 is driven by L5 and L3.
_SEGMENT_JOINTS: dict[str, tuple[str, ...]] = {
    seg: tuple(j for j in SMPL_JOINTS if seg in MVN_TO_SMPL[j][0]) for seg in MVN_SEGMENTS}


# ---- names and poses ----------------------------------------------------------------------------
def segment_name(name: str) -> str:
    """An MVN segment name or SMPL joint name (case-insensitive) -> the MVN segment name."""
    key = str(name).strip()
    if key.lower() in _SEGMENT_LOWER:
        return _SEGMENT_LOWER[key.lower()]
    if key.lower() in _JOINT_INDEX:
        return MVN_TO_SMPL[key.lower()][0][0]
    raise UsageError(f"unknown body segment {name!r}: use an MVN segment ({', '.join(MVN_SEGMENTS)}) "
                     f"or an SMPL joint ({', '.join(SMPL_JOINTS)})")


def _axis_angle_x(deg: float) -> np.ndarray:
    return quat_from_axis_angle(np.array([math.radians(deg), 0.0, 0.0]))


def pose_orientations(pose: str) -> dict[str, np.ndarray]:
    """MVN segment -> (4,) world orientation in the standing ``pose`` ("npose"/"tpose") facing +x."""
    if pose not in POSES:
        raise UsageError(f"pose must be one of {', '.join(POSES)}, not {pose!r}")
    out = {name: np.array([1.0, 0.0, 0.0, 0.0]) for name in MVN_SEGMENTS}
    if pose == "npose":
        for side, deg in _N_POSE_ARM_DEG.items():
            for part in _ARM_PARTS:
                out[side + part] = _axis_angle_x(deg)
    return out


def smpl_pose_rotations(pose: str) -> np.ndarray:
    """(24, 4) SMPL global rotations (body frame -> world) of the standing ``pose`` facing +x."""
    seg = pose_orientations(pose)
    return np.stack([quat_multiply(seg[MVN_TO_SMPL[j][0][0]], _REST_TO_WORLD_Q) for j in SMPL_JOINTS])


# ---- quaternion helpers -------------------------------------------------------------------------
def quat_average(q: np.ndarray) -> np.ndarray:
    """(N, 4) -> (4,) mean rotation: the principal eigenvector of sum q q^T (Markley et al. 2007,
    "Averaging Quaternions"), insensitive to the samples' signs; returned with w >= 0."""
    q = quat_normalize(q)
    m = q.T @ q  # 4x4, sum of outer products
    _, vectors = np.linalg.eigh(m)
    return quat_canonical(vectors[:, -1])


def heading_of(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> (...) rad: the angle of q's twist about z (swing-twist decomposition: the twist
    is (w, 0, 0, z) normalised). A yaw about world z on either side adds its angle, which is what
    makes it the heading to reset. Undefined only for a half turn about a horizontal axis."""
    q = np.asarray(q, dtype=np.float64)
    return 2.0 * np.arctan2(q[..., 3], q[..., 0])


def yaw_quat(angle: np.ndarray | float) -> np.ndarray:
    """(...) rad -> (..., 4) rotation about world z."""
    half = 0.5 * np.asarray(angle, dtype=np.float64)
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


def _wrap(angle: float) -> float:
    return float((angle + math.pi) % (2.0 * math.pi) - math.pi)


def quat_power(q: np.ndarray, fraction: float) -> np.ndarray:
    """(..., 4) -> q^fraction: the same axis, ``fraction`` of the (shortest) angle."""
    return quat_from_axis_angle(fraction * quat_to_axis_angle(quat_canonical(q)))


def spread_deg(q: np.ndarray, mean: np.ndarray) -> float:
    """The SPREAD_PERCENTILE angle (deg) between the samples q (N, 4) and their mean (4,)."""
    d = np.abs(quat_normalize(q) @ mean)
    angles = np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))
    return float(np.percentile(angles, SPREAD_PERCENTILE))


# ---- calibration --------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrackerWindow:
    """One tracker's input: its sensor orientations (N, 4) over the still window."""

    device_id: str
    segment: str  # MVN segment or SMPL joint name
    quaternions: np.ndarray
    sensor: str = ""
    kind: str = ""
    shared_heading: bool | None = None  # None: from kind (PER_TRACKER_YAW_KINDS)


@dataclass(frozen=True)
class TrackerCalibration:
    device_id: str
    sensor: str
    segment: str  # MVN segment name
    kind: str
    mount: np.ndarray  # (4,) R_mount, sensor -> segment axes: R_segment = H R_sensor R_mount^-1
    yaw_offset_rad: float  # this tracker's yaw reset on top of the body heading (0: shared north)
    shared_heading: bool
    spread_deg: float
    samples: int

    def to_json(self) -> dict:
        return {"device_id": self.device_id, "sensor": self.sensor, "segment": self.segment, "kind": self.kind,
                "mount_quaternion": [float(v) for v in self.mount], "yaw_offset_rad": self.yaw_offset_rad,
                "shared_heading": self.shared_heading, "spread_deg": self.spread_deg, "samples": self.samples}

    @classmethod
    def from_json(cls, value: Mapping) -> TrackerCalibration:
        try:
            mount = np.array(value["mount_quaternion"], dtype=np.float64)
            if mount.shape != (4,) or not quat_valid(mount):
                raise ValueError(f"mount_quaternion {value['mount_quaternion']!r} is no unit quaternion")
            return cls(str(value["device_id"]), str(value.get("sensor", "")), segment_name(value["segment"]),
                       str(value.get("kind", "")), quat_normalize(mount), float(value["yaw_offset_rad"]),
                       bool(value["shared_heading"]), float(value["spread_deg"]), int(value.get("samples", 0)))
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"calibration of tracker {value.get('device_id', '?') if isinstance(value, Mapping) else '?'}"
                             f" unreadable: {error}") from None

    def heading_quat(self, heading_rad: float) -> np.ndarray:
        return yaw_quat(heading_rad + self.yaw_offset_rad)


@dataclass(frozen=True)
class Calibration:
    pose: str
    heading_rad: float  # H_body: the yaw applied to shared-north trackers
    central: str  # device id whose segment set the body heading ("" when none shares a north)
    start_s: float
    end_s: float
    trackers: tuple[TrackerCalibration, ...]

    def tracker(self, device_id: str) -> TrackerCalibration:
        for t in self.trackers:
            if t.device_id == device_id:
                return t
        raise UsageError(f"no tracker {device_id!r} in the calibration; trackers: "
                         f"{', '.join(t.device_id for t in self.trackers)}")

    def to_json(self) -> dict:
        return {"format": CALIBRATION_FORMAT, "pose": self.pose, "heading_rad": self.heading_rad,
                "central": self.central, "window_s": [self.start_s, self.end_s],
                "trackers": [t.to_json() for t in self.trackers]}

    @classmethod
    def from_json(cls, value: Mapping) -> Calibration:
        if not isinstance(value, Mapping) or value.get("format") != CALIBRATION_FORMAT:
            raise InputError(f"not a {CALIBRATION_FORMAT} calibration: {str(value)[:80]!r}")
        try:
            start, end = (float(v) for v in value["window_s"])
            return cls(str(value["pose"]), float(value["heading_rad"]), str(value.get("central", "")), start, end,
                       tuple(TrackerCalibration.from_json(t) for t in value["trackers"]))
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"calibration unreadable: {error}") from None

    # The session's "calibration" metadata record: map<str, str>, one JSON value per key.
    def to_metadata(self) -> dict[str, str]:
        meta = {"format": CALIBRATION_FORMAT, "pose": self.pose, "heading_rad": repr(self.heading_rad),
                "central": self.central, "window_s": json.dumps([self.start_s, self.end_s]),
                "trackers": json.dumps([t.device_id for t in self.trackers])}
        meta.update({f"tracker/{t.device_id}": json.dumps(t.to_json()) for t in self.trackers})
        return meta

    @classmethod
    def from_metadata(cls, meta: Mapping[str, str]) -> Calibration:
        """Read the record back; only the trackers its "trackers" key lists (an older calibration's
        other trackers, merged into the same record name, are ignored)."""
        try:
            ids = json.loads(meta["trackers"])
            value = {"format": meta.get("format"), "pose": meta["pose"], "heading_rad": float(meta["heading_rad"]),
                     "central": meta.get("central", ""), "window_s": json.loads(meta["window_s"]),
                     "trackers": [json.loads(meta[f"tracker/{i}"]) for i in ids]}
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"calibration metadata unreadable: {error}") from None
        return cls.from_json(value)


def _central_key(segment: str) -> tuple[int, int]:
    i = _SEGMENT_INDEX[segment]
    return _MVN_DEPTH[i], i


def calibrate(windows: Iterable[TrackerWindow], pose: str, *, start_s: float = 0.0, end_s: float = 0.0,
              max_spread_deg: float = MAX_SPREAD_DEG) -> Calibration:
    """Calibrate every tracker from its still window (see the module docstring for the model)."""
    targets = pose_orientations(pose)
    windows = list(windows)
    if not windows:
        raise UsageError("calibration needs at least one tracker")
    prepared = []
    seen: dict[str, str] = {}
    for w in windows:
        segment = segment_name(w.segment)
        if segment in seen:
            raise UsageError(f"trackers {seen[segment]!r} and {w.device_id!r} are both on segment {segment}")
        seen[segment] = w.device_id
        q = np.asarray(w.quaternions, dtype=np.float64).reshape(-1, 4)
        q = q[quat_valid(q)]
        if len(q) < MIN_WINDOW_SAMPLES:
            raise InputError(f"tracker {w.device_id!r} has {len(q)} valid orientations in the window "
                             f"{start_s:g}-{end_s:g} s; at least {MIN_WINDOW_SAMPLES} are needed")
        mean = quat_average(q)
        spread = spread_deg(q, mean)
        if spread > max_spread_deg:
            raise InputError(f"tracker {w.device_id!r} ({segment}) moved during the {pose} window "
                             f"{start_s:g}-{end_s:g} s: angular spread {spread:.1f} deg > {max_spread_deg:g} deg; "
                             f"calibrate on a window where the subject stands still")
        shared = (w.kind not in PER_TRACKER_YAW_KINDS) if w.shared_heading is None else bool(w.shared_heading)
        prepared.append((w, segment, mean, spread, shared, len(q)))
    shared_ones = [p for p in prepared if p[4]]
    central = min(shared_ones, key=lambda p: _central_key(p[1]), default=None)
    # H_body turns the central sensor's heading to 0 (its segment's heading in the pose, facing +x)
    heading = _wrap(-float(heading_of(central[2]))) if central is not None else 0.0
    trackers = []
    for w, segment, mean, spread, shared, n in prepared:
        yaw_offset = 0.0 if shared else _wrap(-float(heading_of(mean)) - heading)
        h = yaw_quat(heading + yaw_offset)
        # R_mount = R_pose^-1 H q_s
        mount = quat_canonical(quat_normalize(quat_multiply(quat_conjugate(targets[segment]), quat_multiply(h, mean))))
        trackers.append(TrackerCalibration(w.device_id, w.sensor, segment, w.kind, mount, yaw_offset, shared,
                                           spread, n))
    return Calibration(pose, heading, central[0].device_id if central is not None else "", float(start_s),
                       float(end_s), tuple(trackers))


def apply_calibration(calibration: Calibration, orientations: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Sensor orientations per tracker (device id -> (T, 4)) -> segment orientations per MVN segment
    (T, 4): R_segment = H_k R_sensor R_mount^-1. Trackers absent from ``orientations`` are skipped."""
    out = {}
    for device_id, q in orientations.items():
        t = calibration.tracker(device_id)
        q = np.asarray(q, dtype=np.float64)
        h = t.heading_quat(calibration.heading_rad)
        out[t.segment] = quat_multiply(quat_multiply(h, q), quat_conjugate(t.mount))
    return out


# ---- untracked joints ---------------------------------------------------------------------------
def _tracked_joints(segments: Mapping[str, np.ndarray]) -> dict[int, np.ndarray]:
    """SMPL joint index -> (T, 4) global rotation G = R_segment REST_TO_WORLD of the tracked joints."""
    per_joint: dict[int, list[np.ndarray]] = {}
    for name, q in segments.items():
        segment = segment_name(name)
        g = quat_multiply(np.asarray(q, dtype=np.float64), _REST_TO_WORLD_Q)
        for joint in _SEGMENT_JOINTS[segment]:
            per_joint.setdefault(_JOINT_INDEX[joint], []).append(g)
    tracked = {}
    for j, gs in per_joint.items():
        total = gs[0].copy()
        for other in gs[1:]:  # spine1 from L5 and L3: normalised mean, signs aligned
            total += np.where(np.sum(other * gs[0], axis=-1, keepdims=True) < 0, -other, other)
        tracked[j] = quat_normalize(total)
    return tracked


def _descendants(j: int) -> list[int]:
    out, frontier = [], [j]
    while frontier:
        nxt = [c for c in range(len(SMPL_PARENTS)) if SMPL_PARENTS[c] in frontier]
        out.extend(nxt)
        frontier = nxt
    return out


_DESCENDANTS = tuple(_descendants(j) for j in range(len(SMPL_JOINTS)))


def fill_untracked(segments: Mapping[str, np.ndarray]) -> np.ndarray:
    """Segment orientations (MVN segment or SMPL joint name -> (T, 4)) -> (T, 24, 4) SMPL global
    rotations with the untracked joints filled along the chain (module docstring)."""
    tracked = _tracked_joints(segments)
    if not tracked:
        raise UsageError("no tracked segment to fill the body from")
    nearest = lambda joints: min((j for j in joints if j in tracked), key=lambda j: (_SMPL_DEPTH[j], j), default=None)
    result: dict[int, np.ndarray] = {0: tracked.get(0, tracked[nearest(range(len(SMPL_JOINTS)))])}
    for j in range(1, len(SMPL_JOINTS)):  # SMPL order lists parents before children
        p = SMPL_PARENTS[j]
        if j in tracked:
            result[j] = tracked[j]
            continue
        d = nearest(_DESCENDANTS[j])
        if d is None:
            result[j] = result[p]
            continue
        n = _SMPL_DEPTH[d] - _SMPL_DEPTH[p]
        relative = quat_multiply(quat_conjugate(result[p]), tracked[d])  # G_p^-1 G_d
        result[j] = quat_normalize(quat_multiply(result[p], quat_power(relative, 1.0 / n)))
    return np.stack([result[j] for j in range(len(SMPL_JOINTS))], axis=-2)


# ---- a session's trackers as a Motion ---------------------------------------------------------
# A tracker's neighbouring samples further apart than this leave the frames between them invalid:
# 0.25 s is several dropped samples even at 30 Hz, and a limb moves tens of degrees in it.
MAX_GAP_S = 0.25
TRACKER_PROVENANCE = ("measured", "gap")


@dataclass(frozen=True)
class TrackerStream:
    """One tracker's orientations over the session: time (N,) s, strictly increasing; quaternion (N, 4)."""

    device_id: str
    time_s: np.ndarray
    quaternion: np.ndarray

    @property
    def rate_hz(self) -> float:
        return float(1.0 / np.median(np.diff(self.time_s))) if len(self.time_s) > 1 else 0.0


def resample_stream(stream: TrackerStream, grid_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(quaternions (T, 4) slerped onto ``grid_s`` (inside the stream's span), (T,) True where the two
    samples around a grid time are at most MAX_GAP_S apart)."""
    s = sampling(stream.time_s, grid_s)
    # the span test alone: the grid may end a rounding step past the last sample (tracker_motion)
    return sample_quaternions(stream.quaternion, s), stream.time_s[s.i1] - stream.time_s[s.i0] <= MAX_GAP_S


def tracker_motion(calibration: Calibration, streams: Mapping[str, TrackerStream], skeleton, *,
                   rate_hz: float | None = None, where: str = "session", source: str = ""):
    """Calibrated tracker streams {device_id: TrackerStream} as a Motion on ``skeleton`` (module
    docstring); returns (Motion, summary dict). rate_hz: the grid rate (default: the slowest
    tracker's, to whole Hz)."""
    start = max(s.time_s[0] for s in streams.values())
    end = min(s.time_s[-1] for s in streams.values())
    if not end > start:
        raise InputError(f"{where}: the trackers' recordings do not overlap in session time "
                         f"(latest start {start:.3f} s, earliest end {end:.3f} s)")
    if rate_hz is None:
        rate_hz = max(1.0, float(round(min(s.rate_hz for s in streams.values()))))
    elif not (math.isfinite(rate_hz) and rate_hz > 0):
        raise UsageError(f"the frame rate must be positive, not {rate_hz}")
    # session times are whole ns: a span of 179 periods may read 178.99999998 of them
    grid = start + np.arange(int(np.floor((end - start) * rate_hz + 1e-6)) + 1) / rate_hz
    sensors, valid = {}, np.ones(len(grid), bool)
    for device_id, stream in streams.items():
        q, ok = resample_stream(stream, grid)
        sensors[device_id] = q
        valid &= ok
    glob = fill_untracked(apply_calibration(calibration, sensors))  # (T, 24, 4)
    local = local_from_global(quat_to_matrix(glob))
    # standing_trans places the rigid rest figure (world = REST_TO_WORLD rest + st); FK puts the pelvis at
    # trans + offsets[0], so the same placement needs trans = REST_TO_WORLD offsets[0] + st - offsets[0]
    standing = REST_TO_WORLD @ skeleton.offsets[0] + skeleton.standing_trans() - skeleton.offsets[0]
    trans = np.broadcast_to(standing, (len(grid), 3)).copy()
    joints = forward_kinematics(skeleton, local, trans).positions
    motion = Motion(poses=quat_to_axis_angle(matrix_to_quat(local)).reshape(len(grid), -1), trans=trans,
                    joints=np.array(joints), time=grid, mocap_framerate=float(rate_hz), valid=valid,
                    source=source, provenance=(~valid).astype(np.int8), provenance_names=TRACKER_PROVENANCE)
    summary = {"frames": motion.frame_count, "rate_hz": float(rate_hz), "trackers": list(streams),
               "tracked_segments": [t.segment for t in calibration.trackers], "skeleton": skeleton.source,
               "invalid_frames": int((~valid).sum())}
    return motion, summary

"""Foot contacts for sources that do not report them: heel and toe contact from height and speed.

A foot point (heel = SMPL ankle joint, toe = SMPL foot joint, or any heel/toe end site) is in
contact when it is near its planted height and barely moves horizontally. Hysteresis keeps the
flag from chattering: a point enters contact below ``on_height_m`` *and* ``on_speed_m_s``, and
leaves only above ``off_height_m`` *or* ``off_speed_m_s``; between the two bands it keeps its state.

Height is measured from each point's *reference*: the floor plus the height that point has when the
foot is planted (an ankle joint sits ~8 cm above the sole, a heel end site at 0). Without a given
floor, each point's reference is a low percentile of its own heights over the take: robust to the
few frames where a point dips under the floor (marker noise, foot penetration) and right for any
take in which the foot is planted for more than that fraction of the frames.

MVNX files carry the contacts MVN computed (ingest.mvnx_motion.contacts_from_mvnx reads them).

Output order is core.conventions.FOOT_CONTACTS: (left_heel, left_toe, right_heel, right_toe).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from body.skeleton import JOINT_INDEX, REST_TO_WORLD, Skeleton
from core.conventions import FOOT_CONTACTS
from core.errors import UsageError

# SMPL joints standing in for the heel and toe of each foot, in FOOT_CONTACTS order.
CONTACT_JOINTS = tuple(JOINT_INDEX[name] for name in ("left_ankle", "left_foot", "right_ankle", "right_foot"))
# MVNX footContactDefinition labels (MVN 2019+, as the real take shows) -> FOOT_CONTACTS names.

@dataclass(frozen=True)
class ContactSettings:
    """Thresholds of the contact detector.

    Defaults, and why:
    - on_height_m 0.02 / off_height_m 0.03: a planted foot's joint estimate wobbles by about 1 cm
      (skin and soft tissue under IMU or Kinect fits), a foot in swing clears the floor by 2-5 cm at
      mid-swing of normal walking; entering at 2 cm and leaving at 3 cm flags a heel raise or a
      swing as soon as it is clear of the wobble.
    - on_speed_m_s 0.2 / off_speed_m_s 0.4: a stance foot is still (a few cm/s of estimate drift and
      the roll-over of the foot), a swing foot moves at 2-5 m/s in walking (about twice the walking
      speed); sliding a planted foot while turning or sitting down stays below 0.4 m/s.
    - speed_window_s 0.1: the horizontal speed is the displacement over this centred window; over
      neighbouring frames, 2 mm of position noise at 240 Hz would already read as ~0.7 m/s.
    - floor_percentile 5: the reference height of a point (without a given floor) is this low
      percentile of its heights, so a planted time share above 5 % suffices and the lowest 5 % of
      frames (noise, penetration) do not pull it down.
    """

    on_height_m: float = 0.02
    off_height_m: float = 0.03
    on_speed_m_s: float = 0.2
    off_speed_m_s: float = 0.4
    speed_window_s: float = 0.1
    floor_percentile: float = 5.0

    def __post_init__(self) -> None:
        values = (self.on_height_m, self.off_height_m, self.on_speed_m_s, self.off_speed_m_s,
                  self.speed_window_s, self.floor_percentile)
        if not all(np.isfinite(v) for v in values):
            raise UsageError(f"contact settings must be finite: {self}")
        if not self.off_height_m >= self.on_height_m:
            raise UsageError(f"off_height_m {self.off_height_m} is below on_height_m {self.on_height_m}")
        if not self.off_speed_m_s >= self.on_speed_m_s > 0:
            raise UsageError(f"speeds must satisfy off_speed_m_s >= on_speed_m_s > 0, not {self.off_speed_m_s}, "
                             f"{self.on_speed_m_s}")
        if self.speed_window_s <= 0 or not 0 <= self.floor_percentile <= 100:
            raise UsageError("speed_window_s must be positive and floor_percentile within 0..100")


@dataclass(frozen=True)
class ContactResult:
    """The detector's output and internal state, per frame and point (T frames, 4 points).

    contacts: (T, 4) bool, FOOT_CONTACTS order.
    height_m: (T, 4) height of each point above its reference.
    speed_m_s: (T, 4) horizontal speed over the settings' window.
    entering / leaving: (T, 4) bool, where the enter / leave condition holds (the hysteresis input);
      frames where neither holds keep the previous state.
    reference_m: (4,) the reference height (world z) of each point.
    floor_estimated: True where the references came from the percentile, not from a given floor.
    """

    contacts: np.ndarray
    height_m: np.ndarray
    speed_m_s: np.ndarray
    entering: np.ndarray
    leaving: np.ndarray
    reference_m: np.ndarray
    floor_estimated: bool
    settings: ContactSettings


def horizontal_speed(points: np.ndarray, time_s: np.ndarray, window_s: float) -> np.ndarray:
    """(T, P, 3) world points, (T,) s -> (T, P) horizontal speed m/s: |dp_xy| / dt across frames
    i - k .. i + k with k = window / 2 in frames (clipped at the ends)."""
    t = time_s.shape[0]
    if t < 2:
        return np.zeros(points.shape[:2])
    step = float(np.median(np.diff(time_s)))
    half = max(1, int(round(window_s / (2.0 * step))))
    idx = np.arange(t)
    lo, hi = np.maximum(idx - half, 0), np.minimum(idx + half, t - 1)
    dxy = points[hi, :, :2] - points[lo, :, :2]
    return np.linalg.norm(dxy, axis=-1) / (time_s[hi] - time_s[lo])[:, None]


def hysteresis(entering: np.ndarray, leaving: np.ndarray, initial: np.ndarray | None = None) -> np.ndarray:
    """(T, P) bool state: True after a frame where ``entering`` holds, until one where ``leaving`` does.

    Frames where neither holds keep the state, starting from ``initial`` (P,) (default False).
    Computed without a Python loop: the state is "the last enter frame is after the last leave".
    """
    t = entering.shape[0]
    frames = np.arange(t)[:, None]
    last_enter = np.maximum.accumulate(np.where(entering, frames, -1), axis=0)
    last_leave = np.maximum.accumulate(np.where(leaving, frames, -1), axis=0)
    state = last_enter > last_leave
    if initial is not None:
        untouched = (last_enter < 0) & (last_leave < 0)
        state = np.where(untouched, np.asarray(initial, bool)[None, :], state)
    return state


def detect_contacts(points: np.ndarray, time_s: np.ndarray, settings: ContactSettings = ContactSettings(), *,
                    floor_height_m: float | None = None, planted_height_m: np.ndarray | None = None) -> ContactResult:
    """Contacts of four foot points.

    points: (T, 4, 3) m, world Z up, FOOT_CONTACTS order; time_s: (T,) s, increasing.
    floor_height_m: the floor's z; None: each point's reference is its settings.floor_percentile
      height. planted_height_m: (4,) height of each point above the floor when the foot is planted
      (see planted_heights); None: 0 (the points are on the sole). Used only with a given floor.
    """
    points = np.asarray(points, dtype=np.float64)
    time_s = np.asarray(time_s, dtype=np.float64)
    if points.ndim != 3 or points.shape[1:] != (len(FOOT_CONTACTS), 3) or time_s.shape != points.shape[:1]:
        raise UsageError(f"points must be (T, 4, 3) with time (T,), not {points.shape} and {time_s.shape}")
    if points.shape[0] == 0:
        raise UsageError("no frames to detect contacts in")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(time_s))):
        raise UsageError("foot points and times must be finite (mark invalid frames out before detecting)")
    if points.shape[0] > 1 and not np.all(np.diff(time_s) > 0):
        raise UsageError("time_s must increase strictly")
    z = points[..., 2]
    if floor_height_m is None:
        reference = np.percentile(z, settings.floor_percentile, axis=0)
    else:
        planted = np.zeros(4) if planted_height_m is None else np.asarray(planted_height_m, dtype=np.float64)
        if planted.shape != (4,):
            raise UsageError(f"planted_height_m must be (4,), not {planted.shape}")
        reference = float(floor_height_m) + planted
    height = z - reference
    speed = horizontal_speed(points, time_s, settings.speed_window_s)
    entering = (height < settings.on_height_m) & (speed < settings.on_speed_m_s)
    leaving = (height > settings.off_height_m) | (speed > settings.off_speed_m_s)
    contacts = hysteresis(entering, leaving)
    return ContactResult(contacts, height, speed, entering, leaving, reference, floor_height_m is None, settings)


class OnlineContactDetector:
    """detect_contacts one frame at a time, causal, for a live view: the same thresholds, with each
    point's floor reference the settings.floor_percentile height over the last ``floor_window_s`` and the
    horizontal speed measured backwards over settings.speed_window_s (offline it is centred), so a
    contact is flagged half a speed window later than offline. Frames must come in time order; a
    non-finite point keeps its previous state."""

    def __init__(self, settings: ContactSettings = ContactSettings(), *, floor_window_s: float = 5.0):
        if not floor_window_s > 0:
            raise UsageError(f"floor_window_s must be positive, not {floor_window_s}")
        self.settings, self.floor_window_s = settings, float(floor_window_s)
        self._times: list[float] = []
        self._points: list[np.ndarray] = []
        self.state = np.zeros(len(FOOT_CONTACTS), bool)

    def update(self, time_s: float, points: np.ndarray) -> np.ndarray:
        """(4, 3) foot points (FOOT_CONTACTS order) at ``time_s`` -> the (4,) contact state after it."""
        points = np.asarray(points, dtype=np.float64)
        if points.shape != (len(FOOT_CONTACTS), 3):
            raise UsageError(f"foot points must be (4, 3), not {points.shape}")
        if self._times and time_s <= self._times[-1]:
            return self.state.copy()
        self._times.append(float(time_s))
        self._points.append(points)
        while self._times[0] < time_s - self.floor_window_s:
            self._times.pop(0)
            self._points.pop(0)
        history = np.stack(self._points)
        finite = np.isfinite(points).all(axis=1)
        z = history[..., 2]
        reference = np.array([np.percentile(z[np.isfinite(z[:, k]), k], self.settings.floor_percentile)
                              if finite[k] else np.nan for k in range(len(FOOT_CONTACTS))])
        height = points[:, 2] - reference
        back = next((i for i, t in enumerate(self._times) if t >= time_s - self.settings.speed_window_s), len(self._times) - 1)
        dt = time_s - self._times[back]
        speed = (np.linalg.norm(points[:, :2] - history[back, :, :2], axis=-1) / dt) if dt > 0 else np.zeros(len(FOOT_CONTACTS))
        entering = finite & (height < self.settings.on_height_m) & (speed < self.settings.on_speed_m_s)
        leaving = finite & ((height > self.settings.off_height_m) | (speed > self.settings.off_speed_m_s))
        self.state = np.where(entering, True, np.where(leaving, False, self.state))
        return self.state.copy()


def contact_points(joints: np.ndarray) -> np.ndarray:
    """(T, 24, 3) SMPL joint positions -> (T, 4, 3) heel (ankle) and toe (foot joint) points."""
    return np.asarray(joints)[:, list(CONTACT_JOINTS)]


def planted_heights(skeleton: Skeleton) -> np.ndarray:
    """(4,) height above the floor of the ankle and foot joints when this skeleton stands in its
    rest pose on the floor (the lowest of its joints and end sites at z = 0)."""
    rest = skeleton.rest_joints() @ REST_TO_WORLD.T + skeleton.standing_trans()
    return rest[list(CONTACT_JOINTS), 2]


def motion_contacts(motion, settings: ContactSettings = ContactSettings(), *, floor_height_m: float | None = None,
                    skeleton: Skeleton | None = None) -> ContactResult:
    """Contacts of a body.motion.Motion from its SMPL joints; with a floor height, the skeleton
    (when given) supplies the joints' planted heights. Invalid frames are detected like the others
    (their joints are interpolated or held by whoever marked them)."""
    planted = planted_heights(skeleton) if skeleton is not None and floor_height_m is not None else None
    return detect_contacts(contact_points(motion.joints), motion.time, settings,
                           floor_height_m=floor_height_m, planted_height_m=planted)

"""The live preview's pipeline: samples in, a view refreshed at a fixed rate out.

    recorder (Recorder.preview, bounded, drops oldest)  --+
    or a session played on its own time base            --+--> LivePreview.feed() --> state
                                                                     |
    Kinect fits (preview.fits_source: UDP JSON lines, a folder) -----+
                                                                     +--> LivePreview.tick(): every 1/refresh_hz
                                                                          of session time, the newest state
                                                                          is logged to the view (preview.view)

What the state holds:
- per device, its health (preview.monitor.DeviceMonitor: rate, latency, drops, link, silent);
- the body of the first Xsens MVN stream: its 23 segment positions (the device skeleton), and the
  SMPL body retargeted from its segment orientations (body.retarget, MVN_TO_SMPL) on a skeleton of
  the subject's height, with its toe/heel flags;
- the Kinect fit, and the online-fused body (LiveFusion): the inertial body placed in the scene by a
  rigid fit to the Kinect joints (re-estimated over a sliding window), merged with the newest fit
  (fusion.merge) and smoothed by the fixed-lag smoother (fusion.solve), lag_s behind the newest frame.

Only the newest state is shown: the view is refreshed at refresh_hz whatever the device rates, so
the preview's cost does not grow with them; the fused body is computed at fuse_hz. Nothing here
reads a clock: times come in with the items (session ns), so a session played faster than real time
gives the same view as live.
"""
from __future__ import annotations

import heapq
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from body.contacts import OnlineContactDetector, contact_points
from body.skeleton import Skeleton, forward_kinematics, local_from_global, pose_to_matrices, smpl_rotations_from_mvn
from core.conventions import MVN_SEGMENTS, NS_PER_S, SMPL_JOINTS
from core.errors import InputError, UsageError
from core.samples import LinkEvent, Sample
from fusion import merge as merging
from fusion.align import estimate_rigid
from fusion.fuse import transform_body
from fusion.solve import FixedLagSmoother, OnlineFrame
from preview.health import AlgorithmFlag

HANDS = (SMPL_JOINTS.index("left_hand"), SMPL_JOINTS.index("right_hand"))


@dataclass(frozen=True)
class PreviewSettings:
    """refresh_hz: how often the view is refreshed (session time). panel_hz: how often the device panels
    (rates, latencies, drops, acceleration ...) are, at most refresh_hz: a person reads a time series at
    10 Hz as well as at 30, and the panels are most of a refresh's cost. fuse_hz: the online fusion's rate.
    lag_s: the fixed-lag smoother's lag. offset_s: kinect time = session time + offset_s (fits sent
    with session times: 0). kinect_max_gap_s: fits further apart than this are not interpolated across,
    and a fit further than this from a frame is not used. fit_wait_s: how long (inertial time) a frame
    waits for the fit after it, which a live fitter delivers late. sync_window_s / sync_every_s: the
    clock check (fusion.sync over the last sync_window_s of both, every sync_every_s) that says whether
    the fits' clock agrees with offset_s.
    align_min_s / align_window_s / realign_every_s: the rigid placement of the inertial body in the
    scene needs align_min_s of paired frames, is fitted over the last align_window_s and refitted every
    realign_every_s. height_m: the subject's standing height (the retargeting skeleton)."""

    refresh_hz: float = 30.0
    panel_hz: float = 10.0
    fuse_hz: float = 30.0
    lag_s: float = 0.1
    offset_s: float = 0.0
    kinect_max_gap_s: float = 0.1
    fit_wait_s: float = 0.1
    sync_window_s: float = 10.0
    sync_every_s: float = 30.0
    align_min_s: float = 1.0
    align_window_s: float = 10.0
    realign_every_s: float = 2.0
    height_m: float = 1.75

    def __post_init__(self) -> None:
        for name in ("refresh_hz", "panel_hz", "fuse_hz", "lag_s", "kinect_max_gap_s", "fit_wait_s", "sync_window_s",
                     "sync_every_s", "align_min_s", "align_window_s",
                     "realign_every_s", "height_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise UsageError(f"the preview's {name} must be a positive number, not {value}")
        if not np.isfinite(self.offset_s):
            raise UsageError(f"the preview's offset must be a number of seconds, not {self.offset_s}")


# ---- the body of an Xsens MVN stream ------------------------------------------------------------------
@dataclass(frozen=True)
class BodyFrame:
    """One frame of a body device: time_s (session), segments (23, 3) MVN segment positions (m),
    local (24, 3, 3) SMPL local rotations, trans (3,), joints (24, 3) SMPL joints, contacts (4,) or None."""

    time_s: float
    segments: np.ndarray
    local: np.ndarray
    trans: np.ndarray
    joints: np.ndarray
    contacts: np.ndarray | None


def segment_rows(sensors: tuple[str, ...]) -> np.ndarray | None:
    """Rows of the 23 MVN body segments in a sample's sensors, MVN_SEGMENTS order; None when any is missing
    (a prop-only or finger-only packet)."""
    index = {name: i for i, name in enumerate(sensors)}
    rows = [index.get(name) for name in MVN_SEGMENTS]
    return None if any(r is None for r in rows) else np.array(rows)


def mvn_body_frame(sample: Sample, skeleton: Skeleton) -> BodyFrame | None:
    """An MVN pose sample (quaternions and positions of the 23 segments) as a BodyFrame, or None when the
    sample is not a full body pose or holds a non-finite value."""
    if sample.quaternion is None or sample.position is None or sample.session_time_ns is None:
        return None
    rows = segment_rows(sample.sensors)
    if rows is None:
        return None
    quaternion, segments = sample.quaternion[rows], sample.position[rows]
    if not (np.isfinite(quaternion).all() and np.isfinite(segments).all()):
        return None
    local = local_from_global(smpl_rotations_from_mvn(quaternion[None]))[0]
    trans = segments[0] - skeleton.offsets[0]  # SMPL: pelvis = trans + offsets[0]
    joints = forward_kinematics(skeleton, local[None], trans[None]).positions[0]
    return BodyFrame(time_s=sample.session_time_ns / NS_PER_S, segments=np.array(segments), local=local,
                     trans=trans, joints=np.array(joints),
                     contacts=None if sample.contacts is None else np.asarray(sample.contacts, bool))


# ---- the online fusion ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class FusedFrame:
    time_s: float
    joints: np.ndarray  # (24, 3) scene frame
    contacts_used: np.ndarray  # (4,) which Eq. 2 targets held the feet


@dataclass
class LiveFusion:
    """Inertial body frames and Kinect fits in (session time), fused frames out, lag_s late.

    Placement: pairs of an inertial frame and the fit nearest in time (within kinect_max_gap_s) are
    kept for align_window_s; once they span align_min_s the yaw-and-translation fit of fusion.align
    (robust, on the placement joints) maps the inertial world into the scene, and it is refitted every
    realign_every_s. Until then nothing is fused, and the flag "fusion_waiting" says why. A fit pose
    with a non-finite value is skipped and counted."""

    skeleton: Skeleton
    settings: PreviewSettings = field(default_factory=PreviewSettings)

    def __post_init__(self) -> None:
        s = self.settings
        self.dt = 1.0 / s.fuse_hz
        self.lag_frames = max(1, int(round(s.lag_s * s.fuse_hz)))
        self.smoother = FixedLagSmoother(self.skeleton.offsets, self.dt, lag_frames=self.lag_frames).stream()
        self.fits: deque = deque()  # (kinect-as-session time, local (24,3,3), trans (3,), joints (24,3))
        self.pairs: deque = deque()  # (time, inertial placement joints, kinect placement joints)
        self.transform = None
        self.aligned_at: float | None = None
        self.times: list[float] = []  # session time of each pushed frame, by smoother index
        self.next_time: float | None = None
        self.waiting: deque = deque()  # inertial frames taken, waiting for the fit after them
        self.sync_body: deque = deque()  # (session time, local, joints) of the frames taken, for the clock check
        self.sync_fits: deque = deque()  # (kinect time, local, joints) of the fits
        self.synced_at: float | None = None
        self.sync = None  # the last fusion.sync.TimeSync
        self.rejected_fits = 0
        self.newest: FusedFrame | None = None
        self._flags: list[AlgorithmFlag] = []
        self._waiting_said = False

    # inputs
    def add_fit(self, time_s: float, poses: np.ndarray, trans: np.ndarray) -> np.ndarray | None:
        """One Kinect fit; returns its joints (24, 3), or None when it is refused (counted)."""
        poses, trans = np.asarray(poses, np.float64), np.asarray(trans, np.float64)
        if poses.shape[-1] < 72 or trans.shape != (3,) or not (np.isfinite(poses).all() and np.isfinite(trans).all()):
            self.rejected_fits += 1
            return None
        t = float(time_s) - self.settings.offset_s
        if self.fits and t <= self.fits[-1][0]:
            self.rejected_fits += 1  # a fit that does not advance in time: a resent or reordered datagram
            return None
        local = pose_to_matrices(poses[:72])
        joints = np.array(forward_kinematics(self.skeleton, local[None], trans[None]).positions[0])
        self.fits.append((t, local, trans, joints))
        self.sync_fits.append((float(time_s), local, joints))
        while self.sync_fits and self.sync_fits[0][0] < float(time_s) - self.settings.sync_window_s:
            self.sync_fits.popleft()
        # fits older than the frames still to come are no longer needed
        while len(self.fits) > 2 and self.fits[1][0] < (self.next_time or -np.inf) - self.dt - self.settings.fit_wait_s \
                - self.settings.kinect_max_gap_s:
            self.fits.popleft()
        return joints

    def fit_at(self, time_s: float):
        """The Kinect body at ``time_s``: (local, trans, joints) interpolated between the fits either side
        (joints and translation linearly, rotations of the nearer one) when they are at most
        kinect_max_gap_s apart, else the nearest fit within kinect_max_gap_s, else None."""
        gap = self.settings.kinect_max_gap_s
        after = next((k for k, fit in enumerate(self.fits) if fit[0] >= time_s - 1e-9), None)
        before = (len(self.fits) - 1) if after is None else after - 1
        if after is not None and before >= 0:
            f0, f1 = self.fits[before], self.fits[after]
            span = f1[0] - f0[0]
            if 0 < span <= gap:
                alpha = (time_s - f0[0]) / span
                near = f0 if alpha < 0.5 else f1
                return near[1], f0[2] + alpha * (f1[2] - f0[2]), f0[3] + alpha * (f1[3] - f0[3])
        candidates = [self.fits[k] for k in (before, after) if k is not None and 0 <= k < len(self.fits)]
        if not candidates:
            return None
        nearest = min(candidates, key=lambda fit: abs(fit[0] - time_s))
        return (nearest[1], nearest[2], nearest[3]) if abs(nearest[0] - time_s) <= gap else None

    def add_body(self, frame: BodyFrame) -> list[FusedFrame]:
        """One inertial frame (those closer than 1/fuse_hz to the last one taken are skipped); returns the
        fused frames that became final. A frame waits until a fit at or after its time has arrived (so
        that the fits either side of it are known), at most fit_wait_s of inertial time."""
        if self.next_time is not None and frame.time_s < self.next_time - 1e-9:
            return []
        self.next_time = frame.time_s + self.dt if self.next_time is None else max(self.next_time + self.dt, frame.time_s)
        self.waiting.append(frame)
        self.sync_body.append((frame.time_s, frame.local, frame.joints))
        while self.sync_body and self.sync_body[0][0] < frame.time_s - self.settings.sync_window_s:
            self.sync_body.popleft()
        self._check_sync(frame.time_s)
        out: list[FusedFrame] = []
        newest_fit = self.fits[-1][0] if self.fits else -np.inf
        while self.waiting and (self.waiting[0].time_s <= newest_fit + 1e-9 or
                                frame.time_s - self.waiting[0].time_s >= self.settings.fit_wait_s - 1e-9):
            out.extend(self._take(self.waiting.popleft()))
        return out

    def _take(self, frame: BodyFrame) -> list[FusedFrame]:
        fit = self.fit_at(frame.time_s)
        placement = list(merging.PLACEMENT_JOINTS)
        if fit is not None:
            self.pairs.append((frame.time_s, frame.joints[placement], fit[2][placement]))
            while self.pairs and self.pairs[0][0] < frame.time_s - self.settings.align_window_s:
                self.pairs.popleft()
        self._realign(frame.time_s)
        if self.transform is None:
            if not self._waiting_said:
                self._flags.append(AlgorithmFlag("fusion_waiting", "info",
                                                 f"online fusion waits for {self.settings.align_min_s:g} s of Kinect fits "
                                                 "paired with the inertial body to place it in the scene"))
                self._waiting_said = True
            return []
        return self._push(frame, fit)

    def _check_sync(self, now: float) -> None:
        """Every sync_every_s, once sync_window_s of both are buffered: the offset of the fits' clock found
        by cross-correlation (fusion.sync, as `fuse` runs it) against the given offset_s, as a flag: a
        warning when it is sure and more than 10 ms away, else its confidence."""
        from fusion.sync import CONFIDENCE_THRESHOLD, estimate_time_sync

        s = self.settings
        if self.synced_at is not None and now - self.synced_at < s.sync_every_s:
            return
        if len(self.sync_body) < 3 or len(self.sync_fits) < 3 or \
                self.sync_body[-1][0] - self.sync_body[0][0] < 0.9 * s.sync_window_s or \
                self.sync_fits[-1][0] - self.sync_fits[0][0] < 0.9 * s.sync_window_s:
            return
        self.synced_at = now
        body_t = np.array([b[0] for b in self.sync_body])
        fit_t = np.array([f[0] for f in self.sync_fits])
        try:
            sync = estimate_time_sync(body_t, np.stack([b[1] for b in self.sync_body]), fit_t,
                                      np.stack([f[1] for f in self.sync_fits]), np.ones(fit_t.size, bool),
                                      imu_joints=np.stack([b[2] for b in self.sync_body]),
                                      fit_joints=np.stack([f[2] for f in self.sync_fits]),
                                      max_offset_s=2.0, fit_drift=False, initial_offset_s=s.offset_s)
        except (InputError, UsageError) as error:
            self._flags.append(AlgorithmFlag("sync_confidence", "info", f"clock check not possible: {error}"))
            return
        self.sync = sync
        off_ms = (sync.offset_s - s.offset_s) * 1000.0
        if sync.confidence >= CONFIDENCE_THRESHOLD and abs(off_ms) > 10.0:
            self._flags.append(AlgorithmFlag(
                "sync_confidence", "warning",
                f"the fits' clock is {off_ms:+.0f} ms off the given offset (confidence {sync.confidence:.2f}): "
                f"restart with --fits-offset {sync.offset_s:.3f}", value=sync.confidence))
        else:
            sure = "sure" if sync.confidence >= CONFIDENCE_THRESHOLD else "not sure"
            self._flags.append(AlgorithmFlag(
                "sync_confidence", "info",
                f"clock check over {s.sync_window_s:g} s: fits {off_ms:+.0f} ms from the given offset, confidence "
                f"{sync.confidence:.2f} ({sure}; at or above {CONFIDENCE_THRESHOLD:.2f} the benchmark's offsets were "
                "within 10 ms)", value=sync.confidence))

    def _realign(self, now: float) -> None:
        if len(self.pairs) < 3 or self.pairs[-1][0] - self.pairs[0][0] < self.settings.align_min_s:
            return
        if self.aligned_at is not None and now - self.aligned_at < self.settings.realign_every_s:
            return
        source = np.concatenate([p[1] for p in self.pairs])
        target = np.concatenate([p[2] for p in self.pairs])
        try:
            fit = estimate_rigid(source, target, yaw_only=True)
        except InputError as error:
            self._flags.append(AlgorithmFlag("alignment_failed", "warning", f"placement not fitted: {error}"))
            return
        first = self.transform is None
        self.transform, self.aligned_at = fit.transform, now
        if first:
            self._flags.append(AlgorithmFlag("fusion_aligned", "info",
                                             f"inertial body placed in the scene: {fit.median_m * 100:.1f} cm median "
                                             f"residual over {len(self.pairs)} frames", value=fit.median_m))

    def _push(self, frame: BodyFrame, fit) -> list[FusedFrame]:
        rotation, translation = self.transform.rotation, self.transform.translation
        local, trans = transform_body(frame.local[None], frame.trans[None], self.skeleton.offsets, rotation, translation)
        joints = forward_kinematics(self.skeleton, local, trans).positions
        ok = fit is not None
        kinect_local = fit[0][None] if ok else local
        kinect_joints = fit[2][None] if ok else joints
        merged = merging.merge(local, np.ones(1, bool), kinect_local, kinect_joints, np.array([ok]),
                               imu_pelvis=joints[:, 0])
        contacts = frame.contacts if frame.contacts is not None else np.zeros(4, bool)
        observation = OnlineFrame(rotations=merged.rotations[0], rotation_weight=merged.rotation_weight[0],
                                  positions=merged.positions[0], position_weight=merged.position_weight[0],
                                  init_rotation=merged.rotations[0], init_trans=trans[0], contacts=contacts,
                                  feet=contact_points(joints)[0])
        self.times.append(frame.time_s)
        return self._finals(self.smoother.push(observation))

    def _finals(self, smoothed) -> list[FusedFrame]:
        out = []
        for s in smoothed:
            joints = forward_kinematics(self.skeleton, s.local[None], s.trans[None]).positions[0]
            out.append(FusedFrame(self.times[s.index], np.array(joints), np.asarray(s.target_used, bool)))
        if out:
            self.newest = out[-1]
        return out

    def flags(self) -> list[AlgorithmFlag]:
        out, self._flags = self._flags, []
        return out


# ---- the preview ---------------------------------------------------------------------------------------
@dataclass
class PreviewCounts:
    items: int = 0
    ticks: int = 0  # view refreshes logged
    body_frames: int = 0
    fused_frames: int = 0
    fits: int = 0
    dropped_upstream: int = 0  # entries the bounded queue before the preview dropped
    busy_s: float = 0.0  # seconds spent in feed() and tick()


class LivePreview:
    """The state of the preview and its refresh: feed() items in session time, tick() logs to the view.

    view: a preview.view.PreviewView (or anything with its methods). monitor: a
    preview.monitor.DeviceMonitor. chair: (vertices, faces or None, rotation, translation, surface points),
    the mesh in its frame and its pose, logged once, and points on its surface (ingest.chairs.load_chair_mesh:
    the vertices alone miss the middle of a large face) that the hands' contacts are found against."""

    def __init__(self, view: Any, monitor: Any, skeleton: Skeleton, settings: PreviewSettings = PreviewSettings(),
                 *, fits: Any = None, chair: tuple | None = None, fuse: bool = True):
        self.view, self.monitor, self.skeleton, self.settings = view, monitor, skeleton, settings
        self.fit_source = fits
        self.fusion = LiveFusion(skeleton, settings) if fuse else None
        self.counts = PreviewCounts()
        self.body_device: str | None = None
        self.body: BodyFrame | None = None
        self._pending: Sample | None = None  # the newest body sample, not yet retargeted
        self.contact_detector = OnlineContactDetector()
        self._flags: list[AlgorithmFlag] = []
        self._flags_said_detection = False
        self.kinect_joints: np.ndarray | None = None
        self.chair_surface = None  # fusion.chair.ChairSurface in the scene: the hands' contacts
        self.next_tick_s: float | None = None
        self.next_panel_s: float | None = None
        if chair is not None:
            from fusion.chair import ChairSurface

            vertices, faces, rotation, translation, surface = chair
            view.chair(vertices, faces, rotation, translation)
            self.chair_surface = ChairSurface(np.asarray(surface, np.float64) @ np.asarray(rotation).T
                                              + np.asarray(translation))
        if self.fusion is not None:
            view.fused_lag(0.0, self.fusion.lag_frames / settings.fuse_hz)

    def feed(self, device_id: str, item: Any, now_ns: int) -> None:
        """One recorder entry (a Sample or a LinkEvent) that reached the preview at session time now_ns."""
        began = time.perf_counter()
        self.counts.items += 1
        if isinstance(item, LinkEvent):
            self.monitor.observe_link(device_id, item, now_ns)
        elif isinstance(item, Sample):
            self.monitor.observe(device_id, item, now_ns)
            if item.device_kind == "xsens-mvn" and self.body_device in (None, device_id):
                self._body_sample(device_id, item)
        self.counts.busy_s += time.perf_counter() - began

    def _body_sample(self, device_id: str, sample: Sample) -> None:
        # retargeting costs more than the rest of feed(): done for the frames the fusion takes (fuse_hz)
        # and, at refresh time, for the newest one only
        wanted = self.fusion is not None and (self.fusion.next_time is None or
                                              sample.session_time_ns / NS_PER_S >= self.fusion.next_time - 1e-9)
        if not wanted:
            if segment_rows(sample.sensors) is not None:
                self.body_device, self._pending = device_id, sample
            return
        frame = self._with_contacts(mvn_body_frame(sample, self.skeleton))
        if frame is None:
            return
        self.body_device, self.body, self._pending = device_id, frame, None
        self.counts.body_frames += 1
        self.counts.fused_frames += len(self.fusion.add_body(frame))

    def _with_contacts(self, frame: BodyFrame | None) -> BodyFrame | None:
        """The device's toe/heel flags, or where it sends none, the online detector's (flagged once)."""
        if frame is None or frame.contacts is not None:
            return frame
        if not self._flags_said_detection:
            self._flags.append(AlgorithmFlag("contacts_detected", "info",
                                             "the body stream sends no toe/heel flags: contacts are detected from "
                                             "the foot heights and speeds (body.contacts.OnlineContactDetector)"))
            self._flags_said_detection = True
        return replace(frame, contacts=self.contact_detector.update(frame.time_s, contact_points(frame.joints[None])[0]))

    def _newest_body(self) -> BodyFrame | None:
        if self._pending is not None:
            frame = self._with_contacts(mvn_body_frame(self._pending, self.skeleton))
            self._pending = None
            if frame is not None:
                self.body = frame
                self.counts.body_frames += 1
        return self.body

    def poll_fits(self) -> None:
        if self.fit_source is None:
            return
        fits = self.fit_source.poll()
        self.counts.fits += len(fits)
        if self.fusion is not None:
            for fit in fits:
                joints = self.fusion.add_fit(fit.time_s, fit.poses, fit.trans)
                self.kinect_joints = self.kinect_joints if joints is None else joints
        elif fits:  # only the newest is shown
            local = pose_to_matrices(np.asarray(fits[-1].poses, np.float64)[:72])
            self.kinect_joints = np.array(forward_kinematics(self.skeleton, local[None],
                                                             np.asarray(fits[-1].trans, np.float64)[None]).positions[0])

    def due(self, now_ns: int) -> bool:
        now_s = now_ns / NS_PER_S
        return self.next_tick_s is None or now_s >= self.next_tick_s - 1e-9

    def tick(self, now_ns: int, *, force: bool = False) -> bool:
        """Log the newest state when a refresh is due (or ``force``); True when it logged."""
        if not (force or self.due(now_ns)):
            return False
        began = time.perf_counter()
        t = now_ns / NS_PER_S
        step = 1.0 / self.settings.refresh_hz
        self.next_tick_s = t + step if self.next_tick_s is None else max(self.next_tick_s + step, t)
        self.poll_fits()
        view = self.view
        body = self._newest_body()
        if body is not None:
            view.device_skeleton(t, body.segments)
            view.body(t, "inertial", body.joints)
            feet = contact_points(body.joints[None])[0]
            flags = body.contacts if body.contacts is not None else np.zeros(4, bool)
            hands = hand_flags = None
            if self.chair_surface is not None:
                touching = self.chair_surface.contacts(body.joints[None])[0]
                hands, hand_flags = body.joints[list(HANDS)], touching[list(HANDS)]
            view.contacts(t, feet, flags, hands, hand_flags)
        if self.kinect_joints is not None:
            view.body(t, "kinect", self.kinect_joints)
        if self.fusion is not None and self.fusion.newest is not None:
            view.body(t, "fused", self.fusion.newest.joints)
        if self.next_panel_s is None or t >= self.next_panel_s - 1e-9:
            panel_step = 1.0 / min(self.settings.panel_hz, self.settings.refresh_hz)
            self.next_panel_s = t + panel_step if self.next_panel_s is None else max(self.next_panel_s + panel_step, t)
            for health in self.monitor.health(now_ns).values():
                view.device_health(t, health)
        for flag in self.monitor.flags(now_ns):
            view.flag(t, flag)
        if self.fusion is not None:
            self._flags.extend(self.fusion.flags())
        for flag in self._flags:
            view.flag(t, flag)
        self._flags.clear()
        self.counts.ticks += 1
        view.preview_stats(t, self.counts.ticks, self.counts.dropped_upstream)
        self.counts.busy_s += time.perf_counter() - began
        return True


# ---- where items come from -----------------------------------------------------------------------------
def session_items(session) -> Iterator[tuple[str, Sample]]:
    """Every sample of an ingest.session.Session, all devices merged in session-time order."""
    def stream(device_id: str):
        for sample in session.samples(device_id):
            if sample.session_time_ns is not None:
                yield sample.session_time_ns, device_id, sample

    merged = heapq.merge(*(stream(d) for d in session.devices), key=lambda entry: entry[0])
    for _, device_id, sample in merged:
        yield device_id, sample


def play(items: Iterable[tuple[str, Sample]], preview: LivePreview, *, speed: float = 1.0,
         stop: Callable[[], bool] = lambda: False, sleep: Callable[[float], None] = time.sleep) -> None:
    """Feed recorded samples to the preview on their own time base: at ``speed`` times real time (0: as
    fast as possible), ticking the view as session time passes."""
    if speed < 0:
        raise UsageError(f"--speed must be >= 0, not {speed}")
    started_wall = time.monotonic()
    first_ns = None
    last_ns = 0
    for device_id, sample in items:
        if stop():
            break
        now_ns = sample.session_time_ns
        if first_ns is None:
            first_ns = now_ns
        if speed > 0:
            ahead = (now_ns - first_ns) / NS_PER_S / speed - (time.monotonic() - started_wall)
            if ahead > 0:
                sleep(ahead)
        preview.feed(device_id, sample, now_ns)
        if preview.due(now_ns):
            preview.tick(now_ns)  # shows every sample up to and including now
        last_ns = now_ns
    preview.tick(last_ns, force=True)


def drain_recorder(recorder: Any, preview: LivePreview, stop: Callable[[], bool], *,
                   wait_s: float = 0.01) -> None:
    """The preview thread of `record --preview`: take what the recorder's preview queue holds, feed it,
    refresh the view on the session clock; the queue drops its oldest entries while this thread is
    slow, and those drops are shown."""
    queue = recorder.preview
    while not stop():
        entry = queue.get(timeout_s=wait_s)
        start_ns = recorder.session_start_ns
        if start_ns is None:
            continue
        now_ns = time.monotonic_ns() - start_ns
        if entry is not None:
            device_id, item = entry
            preview.feed(device_id, item, now_ns)
            for device_id, item in queue.drain():
                preview.feed(device_id, item, now_ns)
        if preview.due(now_ns):
            counts = recorder.drop_counts()
            preview.counts.dropped_upstream = sum(c["preview"] for c in counts.values())
            for device_id, drops in counts.items():
                preview.monitor.observe_stats(device_id, drops)
            preview.tick(now_ns)
    start_ns = recorder.session_start_ns or time.monotonic_ns()
    preview.tick(time.monotonic_ns() - start_ns, force=True)

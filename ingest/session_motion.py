"""A session's body data as body-model objects: its calibrated loose trackers or its Xsens MVN stream
as a Motion, and its trackers' orientation streams.

The maths is body/'s (body.calibration.tracker_motion, resample_stream; body.retarget's MVN -> SMPL);
this module reads the session (ingest.session_reader) and names it in its errors.
"""
from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from body.calibration import Calibration, TrackerStream, tracker_motion
from body.motion import Motion
from body.skeleton import Skeleton, skeleton_from_height
from core.conventions import NS_PER_S
from core.errors import InputError
from core.rotations import quat_normalize, quat_valid
from ingest.mvnx import load_mvnx
from ingest.mvnx_motion import motion_from_mvnx, skeleton_from_mvnx
from ingest.mvnx_writer import write_session_mvnx


# ---- loose trackers -----------------------------------------------------------------------------
def window_orientations(session, device_id: str, start_ns: int, end_ns: int) -> tuple[np.ndarray, str]:
    """The device's first sensor's orientations with session time in [start_ns, end_ns]."""
    rows, sensor = [], ""
    for sample in session.samples(device_id):
        t = sample.session_time_ns
        if sample.quaternion is None or t is None or not start_ns <= t <= end_ns:
            continue
        rows.append(sample.quaternion[0])
        sensor = sample.sensors[0]
    return np.array(rows, dtype=np.float64).reshape(-1, 4), sensor


def tracker_stream(session, device_id: str) -> TrackerStream:
    """The device's first-sensor orientations by session time; invalid quaternions and samples whose
    time does not increase are dropped (a duplicated datagram, a clock step back)."""
    times, rows = [], []
    for sample in session.samples(device_id):
        if sample.quaternion is None or sample.session_time_ns is None:
            continue
        times.append(sample.session_time_ns)
        rows.append(sample.quaternion[0])
    t = np.array(times, dtype=np.int64)
    q = np.array(rows, dtype=np.float64).reshape(-1, 4)
    keep = quat_valid(q)
    t, q = t[keep], q[keep]
    order = np.argsort(t, kind="stable")
    t, q = t[order], q[order]
    rising = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    return TrackerStream(device_id, t[rising] / NS_PER_S, quat_normalize(q[rising]))


def session_calibration(session) -> Calibration:
    """The session's stored calibration; InputError saying how to make one when there is none."""
    meta = session.metadata.get("calibration")
    if not meta:
        raise InputError(f"{session.path}: no calibration stored; run `cli.py calibrate {session.path} "
                         "--pose npose --at SECONDS` on a still pose first")
    try:
        return Calibration.from_metadata(meta)
    except InputError as error:
        raise InputError(f"{session.path}: {error}") from None


def motion_from_session_trackers(session, skeleton, *, rate_hz: float | None = None):
    """The session's calibrated trackers as a Motion on ``skeleton`` (body.calibration.tracker_motion);
    returns (Motion, summary dict). rate_hz: the grid rate (default: the slowest tracker's, to whole Hz)."""
    calibration = session_calibration(session)
    streams = {}
    for t in calibration.trackers:
        if t.device_id not in session.devices:
            raise InputError(f"{session.path}: calibrated tracker {t.device_id!r} is not a device of the session")
        stream = tracker_stream(session, t.device_id)
        if len(stream.time_s) < 2:
            raise InputError(f"{session.path}: tracker {t.device_id!r} has {len(stream.time_s)} orientation "
                             "samples with session times; at least 2 are needed")
        streams[t.device_id] = stream
    return tracker_motion(calibration, streams, skeleton, rate_hz=rate_hz, where=str(session.path),
                          source=f"session:{session.path} trackers {', '.join(streams)}")


# ---- the Xsens MVN stream -------------------------------------------------------------------------
def motion_from_session_mvn(session, skeleton: Skeleton | None = None, *, device_id: str | None = None,
                            character: int | None = None, require_own: bool = False,
                            fallback: Skeleton | None = None) -> tuple[Motion, dict]:
    """A session's xsens-mvn stream as a Motion: the stream is written as MVNX (ingest.mvnx_writer, in a
    temporary folder: segment points from its type-13 scale packets, one normal frame per pose) and
    retargeted as an MVNX take (``motion_from_mvnx``, MVN_TO_SMPL). Skeleton: ``skeleton`` when
    given, else the stream's own (its scale packets' points, ``skeleton_from_mvnx``), else
    ``fallback`` (a 1.75 m body when None) where the stream lacks some points; ``require_own``
    makes that lack an InputError. Time: seconds from the stream's first pose on the device clock.
    Returns (Motion, summary)."""
    with tempfile.TemporaryDirectory(prefix="couch-mvn-") as tmp:
        path = Path(tmp) / "stream.mvnx"
        written = write_session_mvnx(session, path, device_id=device_id, character=character)
        where = f"{session.path} device {written['device_id']}"
        try:
            take = load_mvnx(path)
            sk, own = skeleton, False
            if sk is None:
                try:
                    sk, own = skeleton_from_mvnx(take), True
                except InputError:
                    if require_own:
                        raise
                    sk = fallback or skeleton_from_height(1.75)
            motion = motion_from_mvnx(take, sk)
        except InputError as error:  # name the session, not the temporary file
            raise InputError(str(error).replace(str(path), where)) from None
    motion = replace(motion, source=f"session:{session.path} xsens-mvn {written['device_id']}")
    return motion, {"frames": motion.frame_count, "device_id": written["device_id"],
                    "character": written["character"], "rate_hz": motion.mocap_framerate,
                    "skeleton": "stream segment points" if own else sk.source}

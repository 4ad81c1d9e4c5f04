"""``calibrate SESSION --pose npose|tpose --at S``: loose-tracker calibration stored in the session.

The maths is body.calibration.calibrate; this job reads the still window out of the session and
writes the result as the session's "calibration" metadata record.
"""
from __future__ import annotations

import json
import math

from body.calibration import POSES, TrackerWindow, calibrate
from core.conventions import NS_PER_S
from core.errors import InputError, UsageError
from ingest.session_edit import add_session_metadata
from ingest.session_motion import window_orientations
from ingest.session_reader import open_session


def calibrate_session(path, *, pose: str, at_s: float, window_s: float = 1.0) -> dict:
    """Calibrate every device with a "segment" in the session at ``path`` on the still window
    [at_s, at_s + window_s] of session time, store the result as the session's "calibration"
    metadata record (ingest.session_edit.add_session_metadata) and return its summary.

    A device that carries several sensors is calibrated on its first sensor (its "segment" names
    one body segment)."""
    if pose not in POSES:
        raise UsageError(f"pose must be one of {', '.join(POSES)}, not {pose!r}")
    if not (math.isfinite(at_s) and at_s >= 0):
        raise UsageError(f"--at must be a time >= 0 s in the session, got {at_s}")
    if not (math.isfinite(window_s) and window_s > 0):
        raise UsageError(f"the window must be > 0 s, got {window_s}")
    session = open_session(path)
    if session.recovered:
        raise UsageError(f"{path} needs recovery (the recorder did not finish it) and is not edited: "
                         f"`cli.py inspect {path}` shows what it holds")
    devices = [d for d in session.devices.values() if d.segment]
    if not devices:
        raise InputError(f"{path}: no device has a body segment; record trackers with ?segment=NAME")
    start_ns, end_ns = round(at_s * NS_PER_S), round((at_s + window_s) * NS_PER_S)
    windows = []
    for d in devices:
        q, sensor = window_orientations(session, d.device_id, start_ns, end_ns)
        if len(q) == 0:
            raise InputError(f"{path}: device {d.device_id!r} ({d.segment}) has no orientation samples "
                             f"between {at_s:g} and {at_s + window_s:g} s of session time")
        windows.append(TrackerWindow(d.device_id, d.segment, q, sensor=sensor, kind=d.kind))
    try:
        calibration = calibrate(windows, pose, start_s=at_s, end_s=at_s + window_s)
    except InputError as error:
        raise InputError(f"{path}: {error}") from None
    add_session_metadata(path, "calibration", calibration.to_metadata())
    return {
        "path": str(path), "pose": pose, "window_s": [at_s, at_s + window_s],
        "heading_deg": math.degrees(calibration.heading_rad), "central": calibration.central,
        "trackers": [{"device_id": t.device_id, "segment": t.segment, "kind": t.kind, "samples": t.samples,
                      "spread_deg": round(t.spread_deg, 3), "yaw_reset": not t.shared_heading,
                      "yaw_offset_deg": math.degrees(t.yaw_offset_rad),
                      "mount_quaternion": [float(v) for v in t.mount]} for t in calibration.trackers],
    }


def run(args) -> int:
    if args.window <= 0:
        raise UsageError("--window must be positive")
    print(json.dumps(calibrate_session(args.session, pose=args.pose, at_s=args.at, window_s=args.window), indent=2))
    return 0

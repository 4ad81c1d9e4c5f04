"""`cli.py preview SOURCE...` and `record ... --preview`: what the devices and the fusion show, live, in rerun.

SOURCE is either device specs as for `record` (KIND@URL...: they are recorded while previewed, into
--out or a session file in the temporary folder whose path is printed: what the preview saw is never
lost), or one session file (.mcap), played on its own time base at --speed (0: as fast as possible,
for --save). The view goes to the native rerun viewer when a display exists, to the web viewer served
on 127.0.0.1 (URL printed) under --web or without a display, and to an .rrd file under --save.

--fits udp://HOST:PORT receives Kinect SMPL fits as JSON lines (preview.fits_source documents the
format); --fits FOLDER watches a folder the fitter writes frame by frame (BEHAVE layout). With fits,
the online-fused body is shown beside the inertial one and the fit, --lag seconds behind.
--chair MESH [--chair-pose P] shows the chair at its averaged pose, and hands touching it.
"""
from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from body.skeleton import skeleton_from_height
from core.errors import UsageError
from jobs.common import is_session

PREVIEW_STOP_S = 5.0  # the preview thread's last refresh and flush after the recording ends


@dataclass(frozen=True)
class PreviewOptions:
    save: Path | None = None
    web: bool = False
    fits: str | None = None
    chair: Path | None = None
    chair_pose: Path | None = None
    lag_s: float = 0.1
    height_m: float = 1.75
    refresh_hz: float = 30.0
    offset_s: float = 0.0

    @staticmethod
    def from_args(args) -> PreviewOptions:
        from jobs.record import CHAIR_MESHES

        chair = getattr(args, "chair", None)  # record's --chair is a name or a mesh: only a mesh is shown
        chair = Path(chair) if chair and Path(chair).suffix.lower() in CHAIR_MESHES else None
        return PreviewOptions(save=getattr(args, "save", None), web=getattr(args, "web", False),
                              fits=getattr(args, "fits", None), chair=chair,
                              chair_pose=getattr(args, "chair_pose", None), lag_s=getattr(args, "lag", 0.1),
                              height_m=getattr(args, "height", None) or 1.75,
                              refresh_hz=getattr(args, "refresh", None) or 30.0,
                              offset_s=getattr(args, "fits_offset", None) or 0.0)


def load_chair(mesh: Path, pose: Path | None) -> tuple:
    """(vertices, faces, rotation, translation, surface points): the mesh in its frame, its averaged pose
    (identity without --chair-pose: the mesh is then taken as placed in the scene) and points sampled on
    its surface, as `fuse` finds contacts against."""
    from fusion.chair import average_chair_pose
    from ingest.chairs import load_chair_mesh, load_chair_poses, load_chair_triangles

    vertices, faces = load_chair_triangles(mesh)
    surface = load_chair_mesh(mesh)
    if pose is None:
        return vertices, faces, np.eye(3), np.zeros(3), surface
    averaged = average_chair_pose(load_chair_poses(pose))
    return vertices, faces, averaged.rotation, averaged.translation, surface


def fit_source(spec: str | None):
    if spec is None:
        return None
    from preview.fits_source import FitFolderWatcher, UdpFitSource

    if spec.startswith("udp://"):
        from devices.transports import parse_udp_url

        host, port = parse_udp_url(spec)
        return UdpFitSource(host or "127.0.0.1", port)
    folder = Path(spec)
    if not folder.is_dir():
        raise UsageError(f"--fits takes udp://HOST:PORT or a folder the fitter writes; {spec} is neither")
    return FitFolderWatcher(folder)


class PreviewRun:
    """The view, the monitor and the live state of one preview; close() flushes and ends the view."""

    def __init__(self, options: PreviewOptions, *, application: str = "couch-mocap preview"):
        from preview.live import LivePreview, PreviewSettings
        from preview.monitor import DeviceMonitor
        from preview.view import PreviewView, choose_target

        self.options = options
        self.target = choose_target(options.save, options.web)
        self.view = PreviewView(self.target, application_id=application)
        self.fits = fit_source(options.fits)
        chair = None if options.chair is None else load_chair(options.chair, options.chair_pose)
        settings = PreviewSettings(lag_s=options.lag_s, height_m=options.height_m, refresh_hz=options.refresh_hz,
                                   offset_s=options.offset_s)
        self.monitor = DeviceMonitor()
        self.live = LivePreview(self.view, self.monitor, skeleton_from_height(options.height_m), settings,
                                fits=self.fits, chair=chair, fuse=self.fits is not None)
        self.started = time.perf_counter()

    def describe(self) -> dict:
        target = getattr(self.view, "target", self.target)  # the view may have fallen back from native to web
        out: dict[str, Any] = {"viewer": target.mode}
        if getattr(self.view, "url", None):
            out["url"] = self.view.url
        if self.options.save is not None:
            out["rrd"] = str(self.options.save)
        return out

    def summary(self) -> dict:
        counts = self.live.counts
        wall = max(time.perf_counter() - self.started, 1e-9)
        return {**self.describe(), "items": counts.items, "refreshes": counts.ticks,
                "body_frames": counts.body_frames, "fused_frames": counts.fused_frames, "fits": counts.fits,
                "dropped_before_preview": counts.dropped_upstream,
                "rejected_fits": None if self.fits is None else dict(self.fits.rejected),
                "preview_busy_share": round(counts.busy_s / wall, 4)}

    def close(self) -> None:
        if self.fits is not None and hasattr(self.fits, "close"):
            self.fits.close()
        self.view.close()

    def hold_web_view(self, wait=None) -> None:
        """A web view dies with this process: when a person is at the terminal, keep serving it after the
        source ended, until Ctrl-C (``wait`` blocks until then; a test passes its own)."""
        url = getattr(self.view, "url", None)
        if not url or not sys.stdin.isatty():
            return
        print(f"the source ended; the view stays at {url} until Ctrl-C", file=sys.stderr, flush=True)
        try:
            (wait or threading.Event().wait)()
        except KeyboardInterrupt:
            pass


def attach_to_recorder(run: PreviewRun):
    """A record_session hook: the preview thread drains the recorder's preview queue until the
    recording ends. Returns (start(recorder), stop())."""
    from preview.live import drain_recorder

    done = threading.Event()
    thread: list[threading.Thread] = []

    def start(recorder) -> None:
        from preview.monitor import kind_nominal_hz

        for device_id, device in recorder.devices.items():
            spec = device.spec
            run.monitor.expect(device_id, spec.kind, kind_nominal_hz(spec.kind, spec.options))
        worker = threading.Thread(target=drain_recorder, args=(recorder, run.live, done.is_set),
                                  name="preview", daemon=True)
        worker.start()
        thread.append(worker)

    def stop() -> None:
        done.set()
        for worker in thread:
            worker.join(PREVIEW_STOP_S)

    return start, stop


def recorded_with_preview(options: PreviewOptions, record: Callable[[Callable, Callable], dict], *,
                          recording_to: Path | None = None, application: str = "couch-mocap preview") -> dict:
    """`record --preview` and `preview KIND@URL...`: ``record(on_start, on_end)`` runs record_session with the
    preview's hooks; the view is flushed, kept served at a terminal (hold_web_view) and closed, and the
    preview's summary goes into the returned report under "preview"."""
    preview = PreviewRun(options, application=application)
    extra = {} if recording_to is None else {"recording_to": str(recording_to)}
    print(json.dumps({**preview.describe(), **extra}), file=sys.stderr, flush=True)
    start, stop = attach_to_recorder(preview)
    try:
        report = record(start, stop)
        preview.view.flush()
        preview.hold_web_view()
    finally:
        stop()
        preview.close()
    report["preview"] = preview.summary()
    return report


def preview_session(path: Path, options: PreviewOptions, speed: float) -> dict:
    from ingest.session import open_session
    from preview.live import play, session_items
    from preview.monitor import kind_nominal_hz

    session = open_session(path)
    run = PreviewRun(options)
    print(json.dumps(run.describe()), file=sys.stderr, flush=True)
    for device_id, info in session.devices.items():
        run.monitor.expect(device_id, info.kind, kind_nominal_hz(info.kind, info.options))
    try:
        play(session_items(session), run.live, speed=speed)
        run.view.flush()
        run.hold_web_view()
    finally:
        run.close()
    return run.summary()


def default_session_path() -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path(tempfile.gettempdir()) / f"couch-preview-{stamp}.mcap"


def run(args) -> int:
    from jobs.record import record_session

    options = PreviewOptions.from_args(args)
    if len(args.source) == 1 and Path(args.source[0]).is_file() and is_session(Path(args.source[0])):
        summary = preview_session(Path(args.source[0]), options, args.speed)
        print(json.dumps({"preview": summary}, indent=2))
        return 0
    if any(Path(s).is_file() for s in args.source):
        raise UsageError("preview takes one session file (.mcap) or device specs KIND@URL, not both or several files")
    out = args.out or default_session_path()
    report = recorded_with_preview(options, lambda start, end: record_session(
        args.source, out, duration_s=args.duration, on_status=lambda line: print(line, file=sys.stderr, flush=True),
        on_start=start, on_end=end), recording_to=out)
    print(json.dumps(report, indent=2))
    return 1 if report.get("failure") else 0

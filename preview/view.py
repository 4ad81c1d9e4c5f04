"""The preview's view: the one module that talks to rerun (nothing else in the project imports it).

Where the view goes (ViewerTarget, chosen by choose_target from ``--save``/``--web`` and the
environment):
- "save": the recording is written to an .rrd file and no viewer is opened. ``--save`` wins over
  ``--web`` and over a display, and is not combined with a live viewer: a saved run is for a machine
  nobody watches (``make demo``, a headless recorder), and one sink keeps the preview's cost at its
  lowest. To watch it anyway, open the file while it is written (``rerun FILE.rrd`` follows it).
- "native": the rerun viewer spawned as a process (or an already running one on NATIVE_VIEWER_PORT
  reused), when a display exists (DISPLAY or WAYLAND_DISPLAY) and the viewer binary is found.
- "web": a relay and the web viewer served on 127.0.0.1 (free ports unless given); ``url`` is the
  address to open in a browser, which the caller prints. Chosen under ``--web`` or without a display,
  and taken instead of "native" when spawning the viewer fails (a warning says so: the preview must
  not stop a recording). rerun cannot stop its web server: it lives until the process ends.

Entity paths (the job, the tests and the README refer to these constants):
  WORLD                       view coordinates of the 3D view (Z up, metres), static
  SKELETON                    the device's MVN segments: Points3D + LineStrips3D along MVN_PARENTS
  BODIES[name]                "world/body/<name>" for name in BODY_NAMES: SMPL joints, lines along
                              SMPL_PARENTS, a fixed colour and label per name (static)
  CHAIR                       the chair at its pose: Mesh3D, or Points3D without faces (static)
  FEET, HANDS                 contact markers (FOOT_CONTACTS order; left, right hand), lit in contact
  device_path(q, id)          "devices/<q>/<id>" for q in DEVICE_SERIES (Scalars) and LINK (StateChange)
  FLAGS + "/<flag name>"      the algorithms' flags (TextLog)
  FUSED_LAG, FRAMES_LOGGED, FRAMES_DROPPED   the preview's own figures (Scalars)
Quantity first, then device: each panel of the blueprint is then the subtree of one path.

Every temporal method takes the time in session seconds first, on the TIMELINE timeline. Colours,
labels and series names are logged once as static data beside the temporal positions, so a frame
sends only its arrays. Bad arguments raise UsageError here (and in tests); the caller that feeds a
live recording (preview.live) is where a failure becomes a warning.
"""
from __future__ import annotations

import logging
import math
import os
import shutil
import socket
import sys
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Self
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from core.conventions import FOOT_CONTACTS, MVN_PARENTS, MVN_SEGMENTS, SMPL_JOINTS, SMPL_PARENTS
from core.errors import InputError, UsageError
from preview.health import LINK_STATES, AlgorithmFlag, DeviceHealth

log = logging.getLogger(__name__)

APPLICATION_ID = "couch_mocap_preview"
TIMELINE = "session"
LOCALHOST = "127.0.0.1"
NATIVE_VIEWER_PORT = 9876  # rerun's default: a viewer already open there is reused
# The viewer and the relay share the recording machine: bounded, the oldest data dropped first.
VIEWER_MEMORY_LIMIT = "25%"
RELAY_MEMORY_LIMIT = "1GiB"  # rerun's default; about an hour of preview at 30 Hz
DISPLAY_VARIABLES = ("DISPLAY", "WAYLAND_DISPLAY")
VIEWER_EXECUTABLE = "rerun"
TIME_WINDOW_S = 10.0  # what the time-series panels show: the last seconds before the cursor

# ---- entity paths ---------------------------------------------------------------------------------
WORLD = "world"
SKELETON = "world/skeleton"
BODY_NAMES = ("inertial", "fused", "kinect")
BODIES = {name: f"world/body/{name}" for name in BODY_NAMES}
CHAIR = "world/chair"
FEET = "world/contacts/feet"
HANDS = "world/contacts/hands"
DEVICES = "devices"
DEVICE_SERIES = ("rate_hz", "latency_ms", "drops", "acceleration", "rate_of_turn", "contacts")
LINK = "link"
FLAGS = "log/flags"
LOG = "log"
PREVIEW = "preview"
FUSED_LAG = "preview/fused_lag_s"
FRAMES_LOGGED = "preview/frames_logged"
FRAMES_DROPPED = "preview/frames_dropped"


def device_path(quantity: str, device_id: str) -> str:
    """The entity path of one device's quantity (DEVICE_SERIES or LINK); the id is escaped, so any
    device id (a port name with slashes) is one path part."""
    if quantity not in DEVICE_SERIES and quantity != LINK:
        raise UsageError(f"no device quantity {quantity!r}: one of {DEVICE_SERIES + (LINK,)}")
    return f"{DEVICES}/{quantity}/{rr.escape_entity_path_part(device_id)}"


# ---- colours (RGB, uint8) and sizes (m) -----------------------------------------------------------
SKELETON_COLOR = (120, 120, 135)
BODY_COLORS = {"inertial": (235, 130, 20), "fused": (30, 100, 230), "kinect": (30, 170, 70)}
CHAIR_COLOR = (150, 115, 80)
CONTACT_LIT = (230, 20, 150)
CONTACT_DIM = (190, 190, 190)
LINK_COLORS = {"waiting": (150, 150, 150), "streaming": (30, 170, 60), "silent": (220, 30, 30),
               "unplugged": (220, 30, 30)}
JOINT_RADIUS_M = 0.02
BONE_RADIUS_M = 0.008
CONTACT_RADIUS_M = (0.02, 0.035)  # off, in contact
FLAG_LEVELS = {"info": rr.TextLogLevel.INFO, "warning": rr.TextLogLevel.WARN, "error": rr.TextLogLevel.ERROR}

_MVN_BONES = np.array([(i, p) for i, p in enumerate(MVN_PARENTS) if p >= 0], dtype=np.intp)
_SMPL_BONES = np.array([(i, p) for i, p in enumerate(SMPL_PARENTS) if p >= 0], dtype=np.intp)
_CONTACT_COLORS = np.array([CONTACT_DIM, CONTACT_LIT], dtype=np.uint8)
_CONTACT_RADII = np.array(CONTACT_RADIUS_M, dtype=np.float32)
_HAND_LABELS = ("left_hand", "right_hand")


# ---- where the view goes --------------------------------------------------------------------------
MODES = ("native", "web", "save")


@dataclass(frozen=True)
class ViewerTarget:
    """Where the preview is shown. path: the .rrd of "save". web_port, grpc_port: the web viewer's and
    the relay's ports for "web" (0: a free one, picked when the view opens). viewer_executable: the
    viewer binary "native" spawns."""

    mode: str
    path: Path | None = None
    web_port: int = 0
    grpc_port: int = 0
    viewer_executable: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise UsageError(f"the viewer mode must be one of {MODES}, not {self.mode!r}")
        if (self.mode == "save") != (self.path is not None):
            raise UsageError("a saved preview needs a path, and only a saved preview takes one")
        for name in ("web_port", "grpc_port"):
            port = getattr(self, name)
            if not isinstance(port, int) or not 0 <= port <= 65535:
                raise UsageError(f"the {name} must be a port number 0..65535 (0: a free one), not {port!r}")


def find_viewer_executable(env: Mapping[str, str] = os.environ) -> str | None:
    """The rerun viewer binary: on the environment's PATH, else beside this Python (the virtual
    environment's bin, where rerun-sdk installs it, even when that is not on PATH); None if absent."""
    found = shutil.which(VIEWER_EXECUTABLE, path=env.get("PATH", ""))
    if found is None:
        found = shutil.which(VIEWER_EXECUTABLE, path=str(Path(sys.executable).parent))
    return found


def has_display(env: Mapping[str, str]) -> bool:
    return any(env.get(name) for name in DISPLAY_VARIABLES)


def choose_target(save: Path | None, web: bool, env: Mapping[str, str] = os.environ, *,
                  find_viewer: Callable[[Mapping[str, str]], str | None] = find_viewer_executable) -> ViewerTarget:
    """--save wins (a file, no viewer); --web or no display: the web viewer; else the native viewer
    when its binary is found, the web viewer when it is not."""
    if save is not None:
        return ViewerTarget("save", path=Path(save))
    if web or not has_display(env):
        return ViewerTarget("web")
    executable = find_viewer(env)
    if executable is None:
        return ViewerTarget("web")
    return ViewerTarget("native", viewer_executable=executable)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (rerun's web server does not report the one it picks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((LOCALHOST, 0))
        return probe.getsockname()[1]


def port_listening(port: int, timeout_s: float = 1.0) -> bool:
    """Whether something accepts connections on 127.0.0.1:port."""
    try:
        with socket.create_connection((LOCALHOST, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def web_viewer_url(web_port: int, relay_uri: str) -> str:
    """The address that opens the web viewer connected to the relay."""
    return f"http://{LOCALHOST}:{web_port}/?url={quote(relay_uri, safe='')}"


# ---- the blueprint --------------------------------------------------------------------------------
def preview_blueprint() -> rrb.Blueprint:
    """Left (3/5 of the width): the 3D view above the text log, which gets the width its lines need.
    Right: the devices' link states above a grid of time series (the last TIME_WINDOW_S seconds).
    All visible at once, with the side panels collapsed."""
    window = rr.VisibleTimeRange(TIMELINE, start=rr.TimeRangeBoundary.cursor_relative(seconds=-TIME_WINDOW_S),
                                 end=rr.TimeRangeBoundary.cursor_relative())
    series = [rrb.TimeSeriesView(origin=f"{DEVICES}/{q}", name=q, time_ranges=window) for q in DEVICE_SERIES]
    series.append(rrb.TimeSeriesView(origin=PREVIEW, name="preview", time_ranges=window))
    left = rrb.Vertical(rrb.Spatial3DView(origin=WORLD, name="body"), rrb.TextLogView(origin=LOG, name="log"),
                        row_shares=[3, 1])
    right = rrb.Vertical(rrb.StateTimelineView(origin=f"{DEVICES}/{LINK}", name="links", time_ranges=window),
                         rrb.Grid(*series, grid_columns=2), row_shares=[1, 2])
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]), collapse_panels=True)


# ---- the view -------------------------------------------------------------------------------------
def _points(values: object, shape: tuple[int, ...], what: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float32)
    if array.shape != shape:
        raise UsageError(f"{what} must have shape {shape}, not {array.shape}")
    return array


def _flags(values: object, count: int, what: str) -> np.ndarray:
    array = np.asarray(values)
    if array.shape != (count,):
        raise UsageError(f"{what} must be {count} contact flags, not shape {array.shape}")
    return array.astype(bool)


class PreviewView:
    """One preview's recording stream (its own, not rerun's global one) opened on a target, with the
    blueprint sent; one method per thing shown. ``target`` is the target in use (web when a native
    viewer could not be spawned), ``url`` the web viewer's address when served. One thread logs to a
    view: the session time set by a method applies to the calls it makes."""

    def __init__(self, target: ViewerTarget, *, application_id: str = APPLICATION_ID,
                 recording_id: str | None = None) -> None:
        live = target.mode != "save"
        self.recording = rr.RecordingStream(
            application_id, recording_id=recording_id or uuid.uuid4().hex,
            # a live view gets each frame within ms; a file takes bigger chunks, cheaper to write
            batcher_config=rr.ChunkBatcherConfig.LOW_LATENCY() if live else rr.ChunkBatcherConfig.DEFAULT())
        self.recording.set_log_time_enabled(False)  # the session timeline is the only clock shown
        self.url: str | None = None
        self.target = self._open(target, preview_blueprint())
        self._body_style: dict[str, tuple[tuple[int, int, int], str]] = {}
        self._devices: dict[str, dict[str, str]] = {}  # device id -> quantity -> path
        self._links: dict[str, str] = {}
        self._closed = False
        self._log_static_scene()

    # ---- opening and closing ------------------------------------------------------------------------
    def _open(self, target: ViewerTarget, blueprint: rrb.Blueprint) -> ViewerTarget:
        rec = self.recording
        if target.mode == "save":
            target.path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(target.path, default_blueprint=blueprint)
            return target
        if target.mode == "native":
            # rerun's spawn only warns when the viewer never listens: connect once it is seen listening
            try:
                rr.spawn(port=NATIVE_VIEWER_PORT, connect=False, memory_limit=VIEWER_MEMORY_LIMIT,
                         hide_welcome_screen=True, executable_path=target.viewer_executable, recording=rec)
                spawned = port_listening(NATIVE_VIEWER_PORT)
            except (RuntimeError, OSError):
                spawned = False
            if spawned:
                rec.connect_grpc(f"rerun+http://{LOCALHOST}:{NATIVE_VIEWER_PORT}/relay", default_blueprint=blueprint)
                return target
            log.warning("the native viewer (%s) did not start: serving the web viewer instead",
                        target.viewer_executable)
            target = ViewerTarget("web")
        relay = rec.serve_relay(bind_ip=LOCALHOST, grpc_port=target.grpc_port, default_blueprint=blueprint,
                                server_memory_limit=RELAY_MEMORY_LIMIT)
        web_port = target.web_port or free_port()
        rr.serve_web_viewer(bind_ip=LOCALHOST, web_port=web_port, open_browser=False, connect_to=relay)
        self.url = web_viewer_url(web_port, relay)
        return target

    def flush(self) -> None:
        """Wait until everything logged so far reached the sink (the file, the viewer, the relay)."""
        self.recording.flush()

    def close(self) -> None:
        """Flush and close the sink: a saved .rrd is complete (footer written) when this returns. A live
        viewer that went away (the operator closed it) loses what it had not received: a warning."""
        if self._closed:
            return
        self._closed = True
        try:
            self.recording.flush()
        except RuntimeError as error:
            if self.target.mode == "save":
                raise
            log.warning("the preview's viewer did not receive its last data: %s", error)
        self.recording.disconnect()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _at(self, t: float) -> None:
        if self._closed:
            raise UsageError("the preview view is closed")
        if not math.isfinite(t):
            raise UsageError(f"the session time must be a finite number of seconds, not {t!r}")
        self.recording.set_time(TIMELINE, duration=float(t))

    def _log_static_scene(self) -> None:
        rec = self.recording
        rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(SKELETON, rr.Points3D.from_fields(colors=SKELETON_COLOR, radii=JOINT_RADIUS_M, labels=MVN_SEGMENTS,
                                                  show_labels=False),
                rr.LineStrips3D.from_fields(colors=SKELETON_COLOR, radii=BONE_RADIUS_M), static=True)
        rec.log(FEET, rr.Points3D.from_fields(labels=FOOT_CONTACTS, show_labels=False), static=True)
        rec.log(HANDS, rr.Points3D.from_fields(labels=_HAND_LABELS, show_labels=False), static=True)

    # ---- the 3D view ------------------------------------------------------------------------------------
    def device_skeleton(self, t: float, positions: np.ndarray) -> None:
        """(23, 3) MVN segment positions (m, world), joined along MVN_PARENTS."""
        p = _points(positions, (len(MVN_SEGMENTS), 3), "the device skeleton")
        self._at(t)
        self.recording.log(SKELETON, rr.Points3D.from_fields(positions=p),
                           rr.LineStrips3D.from_fields(strips=p[_MVN_BONES]))

    def body(self, t: float, name: str, joints: np.ndarray, color: tuple[int, int, int] | None = None) -> None:
        """(24, 3) SMPL joints (m, world) of the "inertial" (retargeted), "fused" (online fused) or
        "kinect" (the fit) body, joined along SMPL_PARENTS, in its name's colour unless ``color``."""
        if name not in BODIES:
            raise UsageError(f"no body {name!r} in the preview: one of {BODY_NAMES}")
        j = _points(joints, (len(SMPL_JOINTS), 3), f"the {name} body's joints")
        self._at(t)
        rgb = BODY_COLORS[name] if color is None else tuple(int(c) for c in color)
        self._style_body(name, rgb, self._body_style.get(name, (None, name))[1])
        self.recording.log(BODIES[name], rr.Points3D.from_fields(positions=j),
                           rr.LineStrips3D.from_fields(strips=j[_SMPL_BONES]))

    def _style_body(self, name: str, rgb: tuple[int, int, int], label: str) -> None:
        """The body's colour and its one label (shown at its centre), static: logged when they change."""
        if self._body_style.get(name) == (rgb, label):
            return
        self._body_style[name] = (rgb, label)
        self.recording.log(BODIES[name], rr.Points3D.from_fields(colors=rgb, radii=JOINT_RADIUS_M, labels=label),
                           rr.LineStrips3D.from_fields(colors=rgb, radii=BONE_RADIUS_M), static=True)

    def fused_lag(self, t: float, lag_s: float) -> None:
        """The fused body is shown lag_s behind the others (the fixed-lag smoother): in its label, as a
        scalar, and once in the log."""
        if not math.isfinite(lag_s) or lag_s < 0:
            raise UsageError(f"the fused lag must be a non-negative number of seconds, not {lag_s!r}")
        self._at(t)
        label = f"fused ({lag_s:.2f} s behind)"
        rgb = self._body_style.get("fused", (BODY_COLORS["fused"], ""))[0]
        self._style_body("fused", rgb, label)
        self.recording.log(FUSED_LAG, rr.Scalars(lag_s))
        self.recording.log(f"{LOG}/preview", rr.TextLog(f"the fused body is shown {lag_s:.2f} s behind",
                                                        level=rr.TextLogLevel.INFO))

    def chair(self, vertices: np.ndarray, faces: np.ndarray | None, rotation: np.ndarray,
              translation: np.ndarray) -> None:
        """The chair (V, 3) vertices in its own frame placed at its pose (v_world = R v + t), static; a
        mesh with (F, 3) faces, points without."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise UsageError(f"the chair's vertices must have shape (V, 3), not {v.shape}")
        r = _points(rotation, (3, 3), "the chair's rotation").astype(np.float64)
        tr = _points(translation, (3,), "the chair's translation").astype(np.float64)
        world = (v @ r.T + tr).astype(np.float32)
        if faces is None:
            self.recording.log(CHAIR, rr.Points3D(world, colors=CHAIR_COLOR, radii=BONE_RADIUS_M), static=True)
            return
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise UsageError(f"the chair's faces must be (F, 3) vertex indices, not {f.dtype} {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise InputError(f"the chair's faces index vertices {f.min()}..{f.max()} of {len(v)}")
        self.recording.log(CHAIR, rr.Mesh3D(vertex_positions=world, triangle_indices=f.astype(np.uint32),
                                            albedo_factor=CHAIR_COLOR), static=True)

    def contacts(self, t: float, feet: np.ndarray, flags: np.ndarray, hands: np.ndarray | None = None,
                 hand_flags: np.ndarray | None = None) -> None:
        """Toe/heel markers (4, 3) in FOOT_CONTACTS order and their (4,) contact flags, and optionally the
        (2, 3) hands (left, right) with theirs: a lit, larger marker where in contact."""
        p = _points(feet, (len(FOOT_CONTACTS), 3), "the foot contact points")
        lit = _flags(flags, len(FOOT_CONTACTS), "the foot contacts").astype(np.intp)
        if (hands is None) != (hand_flags is None):
            raise UsageError("hand contacts need both the hands' positions and their flags")
        self._at(t)
        self.recording.log(FEET, rr.Points3D(p, colors=_CONTACT_COLORS[lit], radii=_CONTACT_RADII[lit]))
        if hands is not None:
            h = _points(hands, (2, 3), "the hands")
            h_lit = _flags(hand_flags, 2, "the hand contacts").astype(np.intp)
            self.recording.log(HANDS, rr.Points3D(h, colors=_CONTACT_COLORS[h_lit], radii=_CONTACT_RADII[h_lit]))

    # ---- the device panels --------------------------------------------------------------------------
    def device_health(self, t: float, health: DeviceHealth) -> None:
        """One device's figures as time series (what is not known yet is not logged) and its link as a
        state lane: red when silent or unplugged, green when streaming."""
        if health.link not in LINK_STATES:
            raise UsageError(f"{health.device_id}'s link state must be one of {LINK_STATES}, not {health.link!r}")
        self._at(t)
        rec = self.recording
        paths = self._devices.get(health.device_id) or self._register_device(health.device_id)
        if health.rate_hz is not None:
            rec.log(paths["rate_hz"], rr.Scalars(health.rate_hz))
        if health.latency_ms is not None:
            rec.log(paths["latency_ms"], rr.Scalars(health.latency_ms))
        rec.log(paths["drops"], rr.Scalars(sum(health.drops.values())))
        if health.acceleration is not None:
            rec.log(paths["acceleration"], rr.Scalars(health.acceleration))
        if health.rate_of_turn is not None:
            rec.log(paths["rate_of_turn"], rr.Scalars(health.rate_of_turn))
        if health.contacts is not None:
            rec.log(paths["contacts"], rr.Scalars(np.asarray(health.contacts, dtype=np.float64)))
        if self._links.get(health.device_id) != health.link:
            self._links[health.device_id] = health.link
            rec.log(paths[LINK], rr.StateChange(state=health.link))

    def _register_device(self, device_id: str) -> dict[str, str]:
        """A device's paths, its series' names and its link states' colours (static), on first sight."""
        paths = {q: device_path(q, device_id) for q in DEVICE_SERIES + (LINK,)}
        names = {"acceleration": [f"{device_id} a{axis}" for axis in "xyz"],
                 "rate_of_turn": [f"{device_id} w{axis}" for axis in "xyz"],
                 "contacts": [f"{device_id} {c}" for c in FOOT_CONTACTS]}
        for q in DEVICE_SERIES:
            self.recording.log(paths[q], rr.SeriesLines.from_fields(names=names.get(q, [device_id])), static=True)
        self.recording.log(paths[LINK], rr.StateConfiguration(
            values=LINK_STATES, labels=[f"{device_id} {s}" for s in LINK_STATES],
            colors=[LINK_COLORS[s] for s in LINK_STATES]), static=True)
        self._devices[device_id] = paths
        return paths

    def flag(self, t: float, flag: AlgorithmFlag) -> None:
        """One algorithm flag as a log line at its level, under FLAGS/<its name>."""
        level = FLAG_LEVELS.get(flag.level)
        if level is None:
            raise UsageError(f"the flag {flag.name!r} has level {flag.level!r}: one of {tuple(FLAG_LEVELS)}")
        self._at(t)
        named = flag.device_id is None or flag.device_id in flag.text  # the monitor's texts name the device
        text = flag.text if named else f"{flag.device_id}: {flag.text}"
        if flag.value is not None:
            text += f" ({flag.value:g})"
        self.recording.log(f"{FLAGS}/{rr.escape_entity_path_part(flag.name)}", rr.TextLog(text, level=level))

    def preview_stats(self, t: float, frames_logged: int, frames_dropped: int) -> None:
        """The preview's own counters: frames it logged, entries dropped before it (its queue full)."""
        self._at(t)
        self.recording.log(FRAMES_LOGGED, rr.Scalars(frames_logged))
        self.recording.log(FRAMES_DROPPED, rr.Scalars(frames_dropped))

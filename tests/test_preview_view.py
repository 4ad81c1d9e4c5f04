"""preview.view: what the preview logs to rerun, read back with rerun's own reader (rerun.chunk.RrdReader),
where it chooses to show it, and the web viewer rendered in a real browser (headless Chromium)."""
from __future__ import annotations

import base64
import fcntl
import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from body.skeleton import REST_TO_WORLD, forward_kinematics, skeleton_from_height
from core.conventions import FOOT_CONTACTS, MVN_SEGMENTS, SMPL_JOINTS
from core.errors import InputError, UsageError
from preview.health import AlgorithmFlag, DeviceHealth
from preview.view import (
    BODIES,
    BODY_COLORS,
    CHAIR,
    DEVICE_SERIES,
    FEET,
    FLAGS,
    FRAMES_DROPPED,
    FRAMES_LOGGED,
    FUSED_LAG,
    HANDS,
    LINK,
    NATIVE_VIEWER_PORT,
    SKELETON,
    TIMELINE,
    WORLD,
    PreviewView,
    ViewerTarget,
    choose_target,
    device_path,
    port_listening,
)

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "out" / "test-artifacts"  # /out/ is git-ignored: kept after the run, never committed
FRAMES = 60
RATE_HZ = 30.0
HEAD = SMPL_JOINTS.index("head")
NECK = SMPL_JOINTS.index("neck")


# ---- reading an .rrd back with rerun's own chunk reader -------------------------------------------
@dataclass
class Entity:
    static: dict[str, object]  # component -> its latest static value
    session_ns: list[int]  # the temporal rows' session times, sorted
    rows: list[dict[str, object]]  # the temporal rows' components, in that order


def read_recording(path: Path) -> dict[str, Entity]:
    """Every entity of the file's recording (paths without the leading "/"), static and temporal."""
    static: dict[str, dict[str, tuple[bytes, object]]] = {}
    temporal: dict[str, list[tuple[int, bytes, dict[str, object]]]] = {}
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        entity = chunk.entity_path.lstrip("/")
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n]  # components are "Archetype:field"
        row_ids = batch.column("rerun.controls.RowId").to_pylist()
        values = {n: batch.column(n).to_pylist() for n in names}
        if chunk.is_static:
            latest = static.setdefault(entity, {})
            for i, row_id in enumerate(row_ids):
                for n in names:
                    if values[n][i] is not None and (n not in latest or latest[n][0] < row_id):
                        latest[n] = (row_id, values[n][i])
            continue
        times = batch.column(TIMELINE).cast(pa.int64()).to_pylist()
        rows = temporal.setdefault(entity, [])
        rows.extend((times[i], row_ids[i], {n: values[n][i] for n in names}) for i in range(len(times)))
    out = {}
    for entity in static.keys() | temporal.keys():
        rows = sorted(temporal.get(entity, []), key=lambda r: (r[0], r[1]))
        out[entity] = Entity({n: v for n, (_, v) in static.get(entity, {}).items()},
                             [r[0] for r in rows], [r[2] for r in rows])
    return out


def rgb(packed: int) -> tuple[int, int, int]:
    """rerun's Rgba32 (0xRRGGBBAA) as (r, g, b)."""
    return (packed >> 24) & 0xFF, (packed >> 16) & 0xFF, (packed >> 8) & 0xFF


def health(device_id: str, link: str, **fields) -> DeviceHealth:
    return DeviceHealth(device_id, "xbus", link, **fields)


def sine_frames(frames: int = FRAMES):
    """Known poses: every joint at a fixed point, the head's x a sine of time; the device skeleton's
    head likewise on z."""
    rng = np.random.default_rng(7)
    joints = np.repeat(rng.uniform(-1, 1, (1, 24, 3)), frames, axis=0)
    segments = np.repeat(rng.uniform(-1, 1, (1, 23, 3)), frames, axis=0)
    t = np.arange(frames) / RATE_HZ
    joints[:, HEAD, 0] = 1.6 + 0.2 * np.sin(2 * np.pi * t)
    segments[:, MVN_SEGMENTS.index("Head"), 2] = 1.7 + 0.1 * np.sin(2 * np.pi * t)
    return t, joints, segments


# ---- what is logged, read back ----------------------------------------------------------------------
def test_a_saved_preview_reads_back_with_its_paths_row_counts_and_logged_joint_values(tmp_path):
    t, joints, segments = sine_frames()
    path = tmp_path / "preview.rrd"
    quarter_turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    with PreviewView(ViewerTarget("save", path=path)) as view:
        view.chair(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), np.array([[0, 1, 2]]),
                   quarter_turn, np.array([2.0, 0.0, 0.5]))
        view.fused_lag(0.0, 0.25)
        for i in range(FRAMES):
            view.device_skeleton(t[i], segments[i])
            view.body(t[i], "inertial", joints[i])
            view.body(t[i], "fused", joints[i] + 0.01)
            view.contacts(t[i], joints[i, :4], [i % 2 == 0, False, True, False], joints[i, 22:24], [True, False])
            view.device_health(t[i], health("xsens/1", "streaming", rate_hz=240.0 - i, latency_ms=4.0,
                                            drops={"gaps": i, "preview": 1}, contacts=(True, False, True, False),
                                            acceleration=(0.0, 0.1, 9.8), rate_of_turn=(0.0, 0.0, 0.5)))
            view.preview_stats(t[i], i + 1, 0)
        view.flag(t[-1], AlgorithmFlag("contact_latched", "warning", "left heel latched.", "xsens/1", 3.0))
    recording = read_recording(path)

    per_frame = [SKELETON, BODIES["inertial"], BODIES["fused"], FEET, HANDS, FRAMES_LOGGED, FRAMES_DROPPED,
                 *(device_path(q, "xsens/1") for q in DEVICE_SERIES)]
    expected = set(per_frame) | {WORLD, CHAIR, FUSED_LAG, device_path(LINK, "xsens/1"), f"{FLAGS}/contact_latched",
                                 "log/preview", "__properties"}
    assert set(recording) == expected
    assert BODIES["kinect"] not in recording  # no fit arrived: nothing logged for it
    for entity in per_frame:
        assert len(recording[entity].rows) == FRAMES, entity
        assert recording[entity].session_ns == [round(x * 1e9) for x in t], entity
    assert len(recording[device_path(LINK, "xsens/1")].rows) == 1  # streaming throughout: one state change

    inertial = recording[BODIES["inertial"]]
    positions = np.array([row["Points3D:positions"] for row in inertial.rows])
    assert positions.shape == (FRAMES, 24, 3)
    np.testing.assert_array_equal(positions[:, HEAD, 0], joints[:, HEAD, 0].astype(np.float32))
    np.testing.assert_array_equal(positions, joints.astype(np.float32))
    # the bone from the head to its parent, the neck, is one of the strips
    strips = inertial.rows[5]["LineStrips3D:strips"]
    assert [list(map(np.float32, joints[5, HEAD])), list(map(np.float32, joints[5, NECK]))] in [
        [list(map(np.float32, p)) for p in s] for s in strips]
    skeleton = np.array([row["Points3D:positions"] for row in recording[SKELETON].rows])
    head = MVN_SEGMENTS.index("Head")
    np.testing.assert_array_equal(skeleton[:, head, 2], segments[:, head, 2].astype(np.float32))
    assert len(recording[SKELETON].rows[0]["LineStrips3D:strips"]) == len(MVN_SEGMENTS) - 1

    assert rgb(inertial.static["Points3D:colors"][0]) != rgb(recording[BODIES["fused"]].static["Points3D:colors"][0])
    assert recording[BODIES["fused"]].static["Points3D:labels"] == ["fused (0.25 s behind)"]
    assert recording[FUSED_LAG].rows[0]["Scalars:scalars"] == [0.25]

    chair = recording[CHAIR].static["Mesh3D:vertex_positions"]
    np.testing.assert_allclose(chair, [[2.0, 1.0, 0.5], [1.0, 0.0, 0.5], [2.0, 0.0, 1.5]], atol=1e-6)
    assert recording[CHAIR].static["Mesh3D:triangle_indices"] == [[0, 1, 2]]

    feet = recording[FEET]
    assert feet.static["Points3D:labels"] == list(FOOT_CONTACTS)
    lit, unlit = (rgb(c) for c in feet.rows[0]["Points3D:colors"][:2])  # frame 0: left heel in contact, toe not
    assert lit != unlit and rgb(feet.rows[1]["Points3D:colors"][0]) == unlit
    assert feet.rows[0]["Points3D:radii"][0] > feet.rows[0]["Points3D:radii"][1]

    rate = [row["Scalars:scalars"] for row in recording[device_path("rate_hz", "xsens/1")].rows]
    assert rate == [[240.0 - i] for i in range(FRAMES)]
    drops = [row["Scalars:scalars"] for row in recording[device_path("drops", "xsens/1")].rows]
    assert drops == [[i + 1.0] for i in range(FRAMES)]  # the total over where they were lost
    assert recording[device_path("contacts", "xsens/1")].rows[0]["Scalars:scalars"] == [1.0, 0.0, 1.0, 0.0]
    assert recording[device_path("acceleration", "xsens/1")].static["SeriesLines:names"] == [
        "xsens/1 ax", "xsens/1 ay", "xsens/1 az"]
    assert recording[FRAMES_LOGGED].rows[-1]["Scalars:scalars"] == [float(FRAMES)]

    flag = recording[f"{FLAGS}/contact_latched"].rows[0]
    assert flag["TextLog:level"] == ["WARN"] and flag["TextLog:text"] == ["xsens/1: left heel latched. (3)"]


def test_a_silent_or_unplugged_device_is_logged_red_and_a_streaming_one_green(tmp_path):
    path = tmp_path / "links.rrd"
    with PreviewView(ViewerTarget("save", path=path)) as view:
        for i in range(5):
            view.device_health(i / 30, health("a", "streaming", rate_hz=60.0))
            view.device_health(i / 30, health("b", "streaming" if i < 2 else "silent"))
            view.device_health(i / 30, health("c", "waiting" if i < 3 else "unplugged"))
    recording = read_recording(path)

    def states(device_id):
        entity = recording[device_path(LINK, device_id)]
        config = entity.static
        colours = dict(zip(config["StateConfiguration:values"], map(rgb, config["StateConfiguration:colors"])))
        return [(ns, row["StateChange:state"][0], colours[row["StateChange:state"][0]])
                for ns, row in zip(entity.session_ns, entity.rows)]

    def red(c):
        return c[0] > 180 and c[1] < 80 and c[2] < 80

    def green(c):
        return c[1] > 120 and c[1] > 2 * c[0] and c[1] > 2 * c[2]

    a, b, c = states("a"), states("b"), states("c")
    assert [s for _, s, _ in a] == ["streaming"] and green(a[0][2])  # one change: logged once
    assert [s for _, s, _ in b] == ["streaming", "silent"] and green(b[0][2]) and red(b[1][2])
    assert b[1][0] == round(2 / 30 * 1e9)  # the change is placed when it was seen
    assert [s for _, s, _ in c] == ["waiting", "unplugged"] and red(c[1][2]) and not red(c[0][2])


def test_two_views_in_one_process_write_separate_recordings(tmp_path):
    first, second = PreviewView(ViewerTarget("save", path=tmp_path / "a.rrd")), \
        PreviewView(ViewerTarget("save", path=tmp_path / "b.rrd"))
    first.body(0.0, "inertial", np.zeros((24, 3)))
    second.body(0.0, "kinect", np.ones((24, 3)))
    second.body(0.1, "kinect", np.ones((24, 3)))
    first.close()
    second.close()
    a, b = read_recording(tmp_path / "a.rrd"), read_recording(tmp_path / "b.rrd")
    assert BODIES["inertial"] in a and BODIES["kinect"] not in a
    assert BODIES["kinect"] in b and BODIES["inertial"] not in b and len(b[BODIES["kinect"]].rows) == 2


@pytest.mark.parametrize("call, error", [
    (lambda v: v.body(0.0, "smpl", np.zeros((24, 3))), UsageError),
    (lambda v: v.body(0.0, "fused", np.zeros((23, 3))), UsageError),
    (lambda v: v.device_skeleton(0.0, np.zeros((24, 3))), UsageError),
    (lambda v: v.device_skeleton(float("nan"), np.zeros((23, 3))), UsageError),
    (lambda v: v.contacts(0.0, np.zeros((4, 3)), [True] * 3), UsageError),
    (lambda v: v.contacts(0.0, np.zeros((4, 3)), [True] * 4, np.zeros((2, 3))), UsageError),
    (lambda v: v.flag(0.0, AlgorithmFlag("x", "fatal", "?")), UsageError),
    (lambda v: v.device_health(0.0, health("a", "asleep")), UsageError),
    (lambda v: v.fused_lag(0.0, -0.1), UsageError),
    (lambda v: v.chair(np.zeros((3, 3)), np.array([[0, 1, 3]]), np.eye(3), np.zeros(3)), InputError),
    (lambda v: v.chair(np.zeros((3, 2)), None, np.eye(3), np.zeros(3)), UsageError),
])
def test_misuse_and_bad_data_raise_at_once(tmp_path, call, error):
    with PreviewView(ViewerTarget("save", path=tmp_path / "x.rrd")) as view, pytest.raises(error):
        call(view)


def test_a_chair_without_faces_is_logged_as_points(tmp_path):
    with PreviewView(ViewerTarget("save", path=tmp_path / "c.rrd")) as view:
        view.chair(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), None, np.eye(3), np.array([0.0, 0.0, 1.0]))
    chair = read_recording(tmp_path / "c.rrd")[CHAIR].static
    assert "Mesh3D:vertex_positions" not in chair
    np.testing.assert_array_equal(chair["Points3D:positions"], [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])


def test_logging_after_close_is_refused(tmp_path):
    view = PreviewView(ViewerTarget("save", path=tmp_path / "x.rrd"))
    view.close()
    with pytest.raises(UsageError):
        view.preview_stats(0.0, 1, 0)


# ---- where the view goes ----------------------------------------------------------------------------
def found(_env):
    return "/usr/bin/rerun"


def test_save_wins_over_web_and_a_display(tmp_path):
    target = choose_target(tmp_path / "p.rrd", True, {"DISPLAY": ":0"}, find_viewer=found)
    assert target == ViewerTarget("save", path=tmp_path / "p.rrd")


def test_without_a_display_the_web_viewer_is_served():
    assert choose_target(None, False, {}, find_viewer=found).mode == "web"
    assert choose_target(None, False, {"DISPLAY": ""}, find_viewer=found).mode == "web"


def test_a_display_without_the_viewer_binary_gets_the_web_viewer():
    assert choose_target(None, False, {"DISPLAY": ":0"}, find_viewer=lambda env: None).mode == "web"


def test_web_is_chosen_under_the_web_option_even_with_a_display():
    assert choose_target(None, True, {"WAYLAND_DISPLAY": "wayland-0"}, find_viewer=found).mode == "web"


def test_a_display_and_a_viewer_on_the_path_get_the_native_viewer(tmp_path):
    viewer = tmp_path / "rerun"
    viewer.write_text("#!/bin/sh\n")
    viewer.chmod(0o755)
    target = choose_target(None, False, {"WAYLAND_DISPLAY": "wayland-0", "PATH": str(tmp_path)})
    assert target == ViewerTarget("native", viewer_executable=str(viewer))


@pytest.mark.skipif(port_listening(NATIVE_VIEWER_PORT), reason="a rerun viewer already listens on its port here")
def test_a_native_viewer_that_does_not_start_falls_back_to_the_web_viewer(tmp_path, caplog):
    view = PreviewView(ViewerTarget("native", viewer_executable=str(tmp_path / "missing" / "rerun")))
    try:
        assert view.target.mode == "web" and view.url.startswith("http://127.0.0.1:")
        assert "serving the web viewer instead" in caplog.text
    finally:
        view.close()


@pytest.mark.parametrize("fields", [{"mode": "save"}, {"mode": "web", "path": Path("x.rrd")}, {"mode": "tv"},
                                    {"mode": "web", "web_port": 70000}, {"mode": "web", "grpc_port": -1}])
def test_impossible_targets_are_refused(fields):
    with pytest.raises(UsageError):
        ViewerTarget(**fields)


# ---- the web viewer in a real browser -----------------------------------------------------------------
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BROWSER_DEADLINE_S = 40.0
VIEWPORT = (1280, 800)


class HeadlessChromium:
    """Headless Chromium driven over the DevTools protocol on a pipe (--remote-debugging-pipe: it reads
    commands on fd 3 and answers on fd 4, NUL-separated JSON), so no extra package is needed. Its
    --screenshot option shoots at the load event, before the viewer's Wasm has started."""

    def __init__(self, profile: Path) -> None:
        to_browser, self._commands = os.pipe()
        self._replies, from_browser = os.pipe()
        # the child's ends above fd 9, so that bash (dash takes only fds 0-9) moves them onto fds 3 and 4
        # without clobbering one with the other (no preexec_fn: rerun runs threads in this process)
        child = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (to_browser, from_browser)]
        os.close(to_browser)
        os.close(from_browser)
        wiring = f'exec "$0" "$@" 3<&{child[0]} 4>&{child[1]} {child[0]}<&- {child[1]}>&-'
        self.process = subprocess.Popen(
            ["bash", "-c", wiring, CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
             "--enable-unsafe-swiftshader", "--remote-debugging-pipe", f"--user-data-dir={profile}", "about:blank"],
            pass_fds=child, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for fd in child:
            os.close(fd)
        self._buffer, self._next_id = b"", 0

    def call(self, method: str, session: str | None = None, **params) -> dict:
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params}
        if session is not None:
            message["sessionId"] = session
        os.write(self._commands, json.dumps(message).encode() + b"\0")
        while True:
            while b"\0" not in self._buffer:
                data = os.read(self._replies, 1 << 20)
                if not data:
                    raise RuntimeError("chromium closed its DevTools pipe")
                self._buffer += data
            raw, self._buffer = self._buffer.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._next_id:  # events (no id) are skipped
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def open(self, url: str) -> str:
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        self.call("Emulation.setDeviceMetricsOverride", session, width=VIEWPORT[0], height=VIEWPORT[1],
                  deviceScaleFactor=1, mobile=False)
        self.call("Page.navigate", session, url=url)
        return session

    def screenshot(self, session: str) -> np.ndarray:
        png = base64.b64decode(self.call("Page.captureScreenshot", session, format="png")["data"])
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]  # RGB

    def close(self) -> None:
        try:
            self.call("Browser.close")
            self.process.wait(timeout=10)
        except (RuntimeError, OSError, subprocess.TimeoutExpired):
            self.process.kill()
            self.process.wait()
        finally:
            os.close(self._commands)
            os.close(self._replies)


def world_view_pixels(image: np.ndarray) -> np.ndarray:
    """The inside of the 3D view: the left 3/5 of the window and the top 3/4 of the viewport (the
    blueprint's shares), below the viewer's top bar and the view's title, with a margin."""
    h, w = image.shape[:2]
    return image[int(0.10 * h):int(0.65 * h), int(0.02 * w):int(0.55 * w)]


def colour_fraction(pixels: np.ndarray, colour: tuple[int, int, int], tolerance: int = 60) -> float:
    """The share of pixels within ``tolerance`` (each channel) of a colour: a body's, drawn flat for the
    lines and shaded for the joints. The 3D view's background is white (255, 255, 255) with light grey
    grid lines, the loading screen near-white (250, 250, 250) with a small logo: none of them is near
    a body colour."""
    return float((np.abs(pixels.astype(np.int16) - np.array(colour)).max(axis=-1) < tolerance).mean())


def background(pixels: np.ndarray) -> tuple[int, ...]:
    values, counts = np.unique(pixels.reshape(-1, 3), axis=0, return_counts=True)
    return tuple(int(v) for v in values[counts.argmax()])


DRAWN = 0.002  # of the 3D view's area: a standing body covers about 0.5-1 % of it at the default camera


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian package: chromium); "
                                             "the Makefile installs it for `make test`")
def test_the_web_viewer_served_on_localhost_shows_the_bodies_in_headless_chromium(tmp_path):
    rest = forward_kinematics(skeleton_from_height(1.75), np.zeros((24, 3))).positions  # (24, 3), SMPL's Y up
    standing = rest @ REST_TO_WORLD.T
    standing[:, 2] -= standing[:, 2].min()  # on the floor, Z up
    view = PreviewView(ViewerTarget("web"))
    assert view.url is not None and view.url.startswith("http://127.0.0.1:")
    print(f"web viewer: {view.url}")
    for i in range(30):
        t = i / RATE_HZ
        sway = np.array([0.05 * np.sin(2 * np.pi * t), 0.0, 0.0])
        view.body(t, "inertial", standing + sway)
        view.body(t, "fused", standing + sway + np.array([0.0, 0.6, 0.0]))
        view.contacts(t, standing[[7, 10, 8, 11]], [True, True, False, False])
        view.device_health(t, health("xsens", "streaming", rate_hz=240.0, latency_ms=3.0))
        view.device_health(t, health("witmotion", "silent" if i > 10 else "streaming"))
    view.fused_lag(0.0, 0.25)
    view.flag(0.5, AlgorithmFlag("device_silent", "error", "witmotion is silent.", "witmotion"))
    view.flush()
    browser = HeadlessChromium(tmp_path / "chromium-profile")
    try:
        session = browser.open(view.url)
        deadline = time.monotonic() + BROWSER_DEADLINE_S
        while True:
            time.sleep(2.0)
            image = browser.screenshot(session)
            shown = {name: colour_fraction(world_view_pixels(image), BODY_COLORS[name]) for name in BODY_COLORS}
            if min(shown["inertial"], shown["fused"]) > DRAWN or time.monotonic() > deadline:
                break
    finally:
        browser.close()
        view.close()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "preview_web_viewer.png"
    cv2.imwrite(str(shot), image[:, :, ::-1])
    print(f"screenshot: {shot}; share of the 3D view in each body's colour: "
          + ", ".join(f"{name} {share:.2%}" for name, share in shown.items()))
    assert image.shape[:2] == (VIEWPORT[1], VIEWPORT[0])
    assert shown["inertial"] > DRAWN and shown["fused"] > DRAWN, f"the 3D view shows no bodies: see {shot}"
    assert shown["kinect"] < DRAWN / 10  # not logged, not drawn: the measure sees the bodies, not noise
    assert background(world_view_pixels(image)) == (255, 255, 255)

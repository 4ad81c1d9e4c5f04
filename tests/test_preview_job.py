"""`cli.py preview` and `record --preview` end to end: a session played into a saved .rrd read back with
rerun's own reader, Kinect fits over UDP fused live, and the demo's preview."""
from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest

import cli
from body.skeleton import skeleton_from_height
from body.so3 import matrices_to_axis_angle
from core.conventions import NS_PER_S
from core.samples import Sample
from devices.transports import free_udp_port
from ingest.session import SessionWriter, open_session
from preview.live import mvn_body_frame
from preview.view import BODIES, SKELETON, device_path
from tests.test_preview_view import read_recording
from tests.test_session_report import write_imu, write_suit


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """The shipped MVN stream, a 100 Hz MTi that stops early, and a device that never delivers."""
    path = tmp_path_factory.mktemp("preview") / "take.mcap"
    with SessionWriter(path) as writer:
        write_suit(writer)
        write_imu(writer, count=200, skipped=range(0))
        writer.add_device("idle", "witmotion", url="serial:///dev/ttyUSB1")
    return path


def suit_samples(path) -> list[Sample]:
    return list(open_session(path).samples("suit"))


def test_a_played_session_saved_as_rrd_holds_the_bodies_the_device_panels_and_the_streamed_pelvis(session, tmp_path, capsys):
    rrd = tmp_path / "take.rrd"
    assert cli.main(["preview", str(session), "--speed", "0", "--save", str(rrd)]) == 0
    summary = json.loads(capsys.readouterr().out)["preview"]
    assert summary["viewer"] == "save" and summary["refreshes"] > 0
    entities = read_recording(rrd)
    for path in (SKELETON, BODIES["inertial"], device_path("link", "suit"), device_path("link", "imu"),
                 device_path("link", "idle"), device_path("rate_hz", "suit")):
        assert path in entities, f"{path} missing; have {sorted(entities)}"
    samples = suit_samples(session)
    span_s = (samples[-1].session_time_ns - samples[0].session_time_ns) / NS_PER_S
    body = entities[BODIES["inertial"]]
    assert abs(len(body.rows) - span_s * 30) <= 3  # one body per refresh at 30 Hz
    # the pelvis shown at each refresh is the newest streamed pelvis segment at that time
    times = np.array([s.session_time_ns for s in samples])
    checked = 0
    for t_ns, row in zip(body.session_ns, body.rows):
        positions = next((v for k, v in row.items() if k.endswith("positions") and v is not None), None)
        if positions is None:
            continue
        k = np.searchsorted(times, t_ns, side="right") - 1
        np.testing.assert_allclose(positions[0], samples[k].position[0], atol=1e-5)
        checked += 1
    assert checked > 0.9 * len(body.rows)
    # the device that never delivered is never shown streaming (waiting: the take is shorter than the
    # monitor's 5 s start-up limit); the MTi that stopped ends silent; the suit streams
    last_state = {d: [v for row in entities[device_path("link", d)].rows for k, v in row.items()
                      if v is not None and "state" in k.lower()] for d in ("idle", "imu", "suit")}
    assert "streaming" not in str(last_state["idle"]) and "waiting" in str(last_state["idle"][0])
    assert "silent" in str(last_state["imu"][-1]) and "streaming" in str(last_state["imu"])
    assert "streaming" in str(last_state["suit"][-1])


def fit_lines(samples: list[Sample], skeleton) -> list[bytes]:
    """Kinect fits of the streamed body at 30 Hz, stamped with the samples' session times, as JSON lines."""
    lines = []
    for sample in samples[::2]:
        frame = mvn_body_frame(sample, skeleton)
        lines.append(json.dumps({"t": sample.session_time_ns / NS_PER_S,
                                 "pose": matrices_to_axis_angle(frame.local[None])[0].tolist(),
                                 "trans": frame.trans.tolist()}).encode() + b"\n")
    return lines


def test_a_session_previewed_with_fits_over_udp_shows_the_fused_body_and_the_fit(session, tmp_path, capsys):
    port = free_udp_port()
    rrd = tmp_path / "fused.rrd"
    samples = suit_samples(session)
    result = {}
    job = threading.Thread(target=lambda: result.update(code=cli.main(
        ["preview", str(session), "--speed", "1", "--save", str(rrd), "--fits", f"udp://127.0.0.1:{port}"])))
    job.start()
    time.sleep(0.5)  # the source's socket is open once the job has parsed its options
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        for line in fit_lines(samples, skeleton_from_height(1.75)):
            sender.sendto(line, ("127.0.0.1", port))
            time.sleep(0.002)
    job.join(30)
    assert result.get("code") == 0
    summary = json.loads(capsys.readouterr().out)["preview"]
    assert summary["fits"] > 50 and summary["fused_frames"] > 50
    entities = read_recording(rrd)
    assert BODIES["fused"] in entities and BODIES["kinect"] in entities


def test_record_with_the_preview_keeps_every_sample_and_saves_the_view_with_the_chair(tmp_path, capsys):
    from ingest.chairs import save_chair_triangles
    from preview.view import CHAIR
    from sim.chairs import ChairParameters, chair_mesh
    from tests.test_recorder import MVN_RATE_HZ, mvn_frames, send_paced

    chair = tmp_path / "chair.ply"
    save_chair_triangles(*chair_mesh(ChairParameters()), chair)
    port = free_udp_port()
    out, rrd = tmp_path / "live.mcap", tmp_path / "live.rrd"
    result = {}
    job = threading.Thread(target=lambda: result.update(code=cli.main(
        ["record", f"xsens-mvn@udp://127.0.0.1:{port}#suit", "--out", str(out), "--duration", "3",
         "--preview", "--save", str(rrd), "--chair", str(chair)])))
    job.start()
    time.sleep(1.0)  # the recorder's socket is open
    datagrams = mvn_frames(1.0)
    send_paced(datagrams, port, MVN_RATE_HZ, time.monotonic_ns())
    job.join(30)
    assert result.get("code") == 0
    report = json.loads(capsys.readouterr().out)
    assert report["devices"]["suit"]["samples"] == len(datagrams)  # the preview cost the recording nothing
    assert report["preview"]["refreshes"] > 30
    entities = read_recording(rrd)
    assert CHAIR in entities and BODIES["inertial"] in entities and SKELETON in entities
    assert device_path("link", "suit") in entities


def test_a_hand_on_the_middle_of_a_large_chair_face_is_lit_though_no_vertex_is_near(tmp_path):
    """The hands' contacts are found against points sampled on the chair's surface, as `fuse` does: a
    seat of two triangles 0.8 m wide has no vertex within 0.5 m of its middle."""
    from ingest.chairs import save_chair_triangles
    from jobs.preview import load_chair
    from preview.live import HANDS, LivePreview
    from tests.test_preview_live import QuietMonitor, RecordingView, mvn_samples

    sample = mvn_samples()[0]
    skeleton = skeleton_from_height(1.75)
    hand = mvn_body_frame(sample, skeleton).joints[HANDS[1]]
    corners = hand + np.array([[-0.4, -0.4, 0.0], [0.4, -0.4, 0.0], [0.4, 0.4, 0.0], [-0.4, 0.4, 0.0]])
    mesh = tmp_path / "seat.ply"
    save_chair_triangles(corners, np.array([[0, 1, 2], [0, 2, 3]]), mesh)
    chair = load_chair(mesh, None)
    assert np.linalg.norm(chair[0] - hand, axis=1).min() > 0.5  # no vertex near the hand
    view = RecordingView()
    live = LivePreview(view, QuietMonitor(), skeleton, fuse=False, chair=chair)
    live.feed("suit", sample, sample.session_time_ns)
    live.tick(sample.session_time_ns, force=True)
    _, args, _ = view.named("contacts")[-1]
    hand_flags = args[4]
    assert list(hand_flags) == [False, True]

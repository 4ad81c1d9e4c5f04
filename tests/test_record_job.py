"""`cli.py record`, `inspect`, `convert` and session `replay` as a user runs them: subprocesses,
real transports, a SIGKILL mid-stream, and a recorded session played back into a new recording."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

import cli
from core.samples import Sample
from devices import mvn
from devices.captures import read_capture
from devices.decoding import decode_capture
from devices.registry import KINDS
from devices.replay import open_pty_replay, replay_udp
from devices.transports import free_udp_port
from ingest.session import open_session, summarize
from ingest.session_replay import replay_session
from jobs.record import record_session
from sim.segment_motion import generate_motion
from sim.streams import stream_path
from tests.conftest import ROOT, STREAMS

MVN_RATE_HZ = 60.0


def shipped_samples(kind_name: str) -> list[Sample]:
    return [i for i in decode_capture(KINDS[kind_name], stream_path(STREAMS, KINDS[kind_name])) if isinstance(i, Sample)]


def start_recorder(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / "cli.py"), "record", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_udp_listener(port: int, process: subprocess.Popen, limit_s: float = 20.0) -> None:
    """The recorder has bound its socket once binding the same port fails."""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        assert process.poll() is None, process.communicate()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                return
        time.sleep(0.05)
    raise AssertionError("the recorder never bound its UDP port")


def test_record_two_devices_over_udp_and_a_pty_then_inspect_and_convert(tmp_path):
    out = tmp_path / "session.mcap"
    port = free_udp_port()
    pty = open_pty_replay(stream_path(STREAMS, KINDS["xbus"]).read_bytes(), kind="xbus", start=False, wait_for_reader=True)
    recorder = start_recorder([f"xsens-mvn@udp://127.0.0.1:{port}#suit", f"xbus@serial://{pty.path}?baud=921600#mti",
                               "--out", str(out), "--duration", "8", "--subject", "P01", "--meta", "room=lab2",
                               "--chair", "armchair-3", "--body", "height=1.78"])
    try:
        wait_for_udp_listener(port, recorder)
        pty.start()
        replay_udp(read_capture(stream_path(STREAMS, KINDS["xsens-mvn"])).records, "127.0.0.1", port)
        stdout, stderr = recorder.communicate(timeout=30)
    finally:
        pty.close()
        if recorder.poll() is None:
            recorder.kill()
    assert recorder.returncode == 0, stderr
    report = json.loads(stdout)
    assert report["devices"]["suit"]["samples"] == len(shipped_samples("xsens-mvn")) == 240
    assert report["devices"]["mti"]["samples"] == len(shipped_samples("xbus")) == 1600
    assert report["devices"]["suit"]["rate_hz"] == pytest.approx(60.0, rel=0.02)
    assert report["devices"]["mti"]["rate_hz"] == pytest.approx(400.0, rel=0.02)
    assert not report["recovered"]

    inspected = subprocess.run([sys.executable, "cli.py", "inspect", str(out), "--check"], cwd=ROOT,
                               capture_output=True, text=True)
    assert inspected.returncode == 0, inspected.stdout
    summary = json.loads(inspected.stdout)
    metadata = summary["metadata"]
    assert summary["check"] == [] and metadata["user"]["room"] == "lab2"
    assert metadata["session"]["subject"] == "P01" and metadata["chair"]["name"] == "armchair-3"
    assert float(metadata["subject"]["height_m"]) == 1.78

    npz = tmp_path / "session.npz"
    assert cli.main(["convert", str(out), str(npz)]) == 0
    arrays = np.load(npz)
    truth = shipped_samples("xsens-mvn")
    assert arrays["suit/02/quaternion"].shape == (240, 23, 4)
    np.testing.assert_array_equal(arrays["suit/02/quaternion"][7], truth[7].quaternion)
    assert list(arrays["suit/02/sensors"][:2]) == ["Pelvis", "L5"]
    assert arrays["mti/MTData2/counter"].tolist() == [s.counter for s in shipped_samples("xbus")]


def test_a_recorder_killed_with_sigkill_keeps_every_sample_older_than_half_a_second(tmp_path):
    out = tmp_path / "killed.mcap"
    port = free_udp_port()
    recorder = start_recorder([f"xsens-mvn@udp://127.0.0.1:{port}#suit", "--out", str(out)])
    motion = generate_motion(6.0, 240.0)
    datagrams = [d for _, d in mvn.encode_motion(motion, rate_hz=MVN_RATE_HZ) if d[4:6] == b"02"]
    sent_at: dict[int, int] = {}  # sample counter -> monotonic ns it left
    try:
        wait_for_udp_listener(port, recorder)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            start = time.monotonic()
            for k, datagram in enumerate(datagrams[: int(3.0 * MVN_RATE_HZ)]):
                while time.monotonic() < start + k / MVN_RATE_HZ:
                    time.sleep(0.001)
                sender.sendto(datagram, ("127.0.0.1", port))
                sent_at[mvn.parse_header(datagram).sample_counter] = time.monotonic_ns()
        killed_ns = time.monotonic_ns()
        os.kill(recorder.pid, signal.SIGKILL)
        recorder.wait(timeout=10)
    finally:
        if recorder.poll() is None:
            recorder.kill()
    session = open_session(out)
    assert session.recovered
    kept = {s.counter for s in session.samples("suit")}
    old_enough = {c for c, t in sent_at.items() if t <= killed_ns - 500_000_000}
    assert len(old_enough) > 100
    assert old_enough <= kept
    assert summarize(session)["devices"]["suit"]["samples"] == len(kept)


def test_a_recorded_session_replays_into_a_new_recording_with_its_timing(tmp_path):
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    mvn_port, xbus_pty = free_udp_port(), open_pty_replay(
        stream_path(STREAMS, KINDS["xbus"]).read_bytes(), kind="xbus", start=False, wait_for_reader=True)

    def record_into(path, specs, duration_s, result):
        result["summary"] = record_session(specs, path, duration_s=duration_s)

    result: dict = {}
    specs = [f"xsens-mvn@udp://127.0.0.1:{mvn_port}#suit", f"xbus@serial://{xbus_pty.path}?baud=921600#mti"]
    thread = threading.Thread(target=record_into, args=(first, specs, 6.0, result))
    thread.start()
    time.sleep(1.0)
    xbus_pty.start()
    replay_udp(read_capture(stream_path(STREAMS, KINDS["xsens-mvn"])).records, "127.0.0.1", mvn_port)
    thread.join()
    xbus_pty.close()
    original = open_session(first)

    links = tmp_path / "ports"
    links.mkdir()
    new_port = free_udp_port()
    again: dict = {}
    player = threading.Thread(target=replay_session, args=(original,),
                              kwargs={"udp_targets": {"suit": f"udp://127.0.0.1:{new_port}"}, "link_dir": links})
    player.start()
    deadline = time.monotonic() + 5
    while not (links / "mti").exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    record_into(second, [f"xsens-mvn@udp://127.0.0.1:{new_port}#suit", f"xbus@serial://{links / 'mti'}?baud=921600#mti"],
                9.0, again)  # the playback takes ~5 s after the ports open: room for a slow start
    player.join(timeout=10)
    replayed = open_session(second)
    for device in ("suit", "mti"):
        assert [s.counter for s in replayed.samples(device)] == [s.counter for s in original.samples(device)]
    before, after = summarize(original)["devices"], summarize(replayed)["devices"]
    for device in ("suit", "mti"):
        assert after[device]["rate_hz"] == pytest.approx(before[device]["rate_hz"], rel=0.02)
    # the two devices keep their relative start: MVN began about 1 s after the MTi in both sessions
    lag_before = before["suit"]["first_s"] - before["mti"]["first_s"]
    lag_after = after["suit"]["first_s"] - after["mti"]["first_s"]
    assert lag_after == pytest.approx(lag_before, abs=0.05)


def test_the_demo_records_every_shipped_device_through_its_transport_while_the_preview_watches(tmp_path):
    from jobs.demo import record_demo

    report = record_demo(STREAMS, tmp_path / "demo.mcap", preview_rrd=tmp_path / "demo.rrd")
    assert set(report["devices"]) == set(KINDS)
    assert report["all_samples_recorded"], report["devices"]  # the preview in the same process cost nothing
    assert report["preview"]["refreshes"] > 100 and (tmp_path / "demo.rrd").stat().st_size > 0
    assert report["problems"] == []
    devices = report["devices"]
    assert all(d["duplicates"] == d["stale"] == 0 for d in devices.values())
    # the board's RTC date and the MTi's SampleTimeFine count from far away: the estimate is kept as
    # it is, and beside it the device clock's start in words and small offsets relative to it
    board, mti = devices["witmotion"], devices["xbus"]
    assert abs(board["clock_offset_ms"]) > 1e12 and abs(mti["clock_offset_ms"]) > 1e8
    assert board["device_clock_start"].startswith("2024-06-01 12:00:00.000 UTC")
    assert mti["device_clock_start"].endswith("since the device clock's zero")
    for device in (board, mti):
        # below the clock's jump threshold (0.5 s): the first sample's delay, and the drift of 4 s
        assert abs(device["clock_offset_vs_first_ms"]) < 250 and abs(device["clock_offset_now_vs_first_ms"]) < 250
    assert devices["slimevr"]["device_clock_start"] is None  # no device clock: placed at arrival


def test_inspect_check_exits_1_on_a_truncated_session_and_2_on_a_file_that_is_not_one(tmp_path, capsys):
    from ingest.session import SessionWriter

    path = tmp_path / "cut.mcap"
    writer = SessionWriter(path)
    writer.add_device("imu", "xbus")
    for k, sample in enumerate(shipped_samples("xbus")[:400]):
        writer.write_sample("imu", replace(sample, session_time_ns=k * 2_500_000), k * 2_500_000)
    writer.finish()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert cli.main(["inspect", str(path), "--check"]) == 1
    assert json.loads(capsys.readouterr().out)["recovered"]
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a session at all")
    assert cli.main(["inspect", str(junk)]) == 2
    assert "junk.mcap" in capsys.readouterr().err


@pytest.fixture
def tiny_disk(tmp_path):
    """A 256 KiB tmpfs: a real full disk (needs root and mount; skipped where not allowed)."""
    mount_point = tmp_path / "tiny"
    mount_point.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount_point)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs to fill ({done.stderr.strip() or 'mount failed'})")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], capture_output=True)


def test_a_full_disk_stops_the_recording_with_a_clear_message_and_a_readable_file(tiny_disk):
    out = tiny_disk / "full.mcap"
    port = free_udp_port()
    recorder = start_recorder([f"xsens-mvn@udp://127.0.0.1:{port}#suit", "--out", str(out), "--duration", "30"])
    try:
        wait_for_udp_listener(port, recorder)
        records = read_capture(stream_path(STREAMS, KINDS["xsens-mvn"])).records
        for _ in range(6):  # ~1.4 MB of raw bytes and samples: several times the disk
            if recorder.poll() is not None:
                break
            replay_udp(records, "127.0.0.1", port, speed=4.0)
        stdout, stderr = recorder.communicate(timeout=30)
    finally:
        if recorder.poll() is None:
            recorder.kill()
    assert recorder.returncode == 1
    report = json.loads(stdout)
    assert "full.mcap" in report["failure"] and "space" in report["failure"].lower()
    session = open_session(out)
    kept = [s.counter for s in session.samples("suit")]
    assert len(kept) > 20 and kept == sorted(kept)


def test_ctrl_c_ends_the_recording_cleanly_with_a_finished_file(tmp_path):
    out = tmp_path / "interrupted.mcap"
    port = free_udp_port()
    recorder = start_recorder([f"xsens-mvn@udp://127.0.0.1:{port}#suit", "--out", str(out)])
    try:
        wait_for_udp_listener(port, recorder)
        records = read_capture(stream_path(STREAMS, KINDS["xsens-mvn"])).records
        replay_udp(records[:60], "127.0.0.1", port, speed=0)
        time.sleep(0.5)
        recorder.send_signal(signal.SIGINT)
        stdout, stderr = recorder.communicate(timeout=20)
    finally:
        if recorder.poll() is None:
            recorder.kill()
    assert recorder.returncode == 0, stderr
    session = open_session(out)
    assert not session.recovered and "stats" in session.metadata
    assert json.loads(stdout)["devices"]["suit"]["samples"] == sum(1 for _ in session.samples("suit")) > 40


def test_a_serial_port_that_vanishes_mid_recording_is_marked_and_nothing_before_it_is_lost(tmp_path):
    out = tmp_path / "unplugged.mcap"
    link = tmp_path / "ttyXSENS"
    data = stream_path(STREAMS, KINDS["xbus"]).read_bytes()
    pty = open_pty_replay(data, kind="xbus", link=link, start=False, wait_for_reader=True)
    truth = shipped_samples("xbus")
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(summary=record_session(
        [f"xbus@serial://{link}?baud=921600#mti"], out, duration_s=9.0)))
    thread.start()
    try:
        pty.start()
        time.sleep(1.5)
        before = pty.position
        pty.unplug()
        time.sleep(1.0)
        pty.replug()
        thread.join(timeout=20)
    finally:
        pty.close()
    session = open_session(out)
    links = [e for e in session.events("mti") if e.get("type") == "link"]
    assert [e["event"] for e in links if e["event"] != "reconnect_failed"][:3] == ["connected", "disconnected", "connected"]
    unplugged = next(e for e in links if e["event"] == "disconnected")
    replugged = [e for e in links if e["event"] == "connected"][1]
    assert 0.5e9 < replugged["session_time_ns"] - unplugged["session_time_ns"] < 3e9  # reported with their times
    counters = [s.counter for s in session.samples("mti")]
    assert counters == sorted(counters) and len(counters) == len(set(counters))
    # everything written before the cable was pulled (minus the frame cut in half) is in the file
    sent_before = sum(1 for _ in decode_capture_bytes("xbus", b"".join(c for _, c in pty.schedule[:before])))
    assert set(s.counter for s in truth[: sent_before - 1]) <= set(counters)
    assert len(counters) > sent_before  # and recording went on after the device came back


def decode_capture_bytes(kind_name: str, data: bytes):
    decoder = KINDS[kind_name].decoder()
    return [i for i in decoder.feed(data) if isinstance(i, Sample)]

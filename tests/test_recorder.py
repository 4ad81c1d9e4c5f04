"""The live recording pipeline: device specs, the driver's on_raw tap, bounded queues that drop
and count instead of stalling, a writer that fails (disk full), and, with the real SessionWriter,
two devices over real transports (loopback UDP and a pty) recorded at once and read back."""
from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from core.errors import SessionWriteError, UsageError
from core.samples import Sample
from devices import mvn
from devices.driver import DeviceDriver
from devices.transports import free_udp_port
from ingest.recorder import (
    BoundedQueue,
    DeviceSpec,
    PreviewQueue,
    Recorder,
    parse_device_spec,
    parse_device_specs,
)
from sim.segment_motion import generate_motion
from tests.test_e2e_serial import step_until

MVN_RATE_HZ = 240.0  # MVN Analyze streams at up to 240 Hz
TIME_CODE_START_MS = 36_000_000  # the suit's time code reads 10:00:00.000 at the first frame


# --- helpers --------------------------------------------------------------------------------------


class MemoryWriter:
    """A SessionWriter double with the real one's signatures, keeping every call in memory."""

    def __init__(self) -> None:
        self.devices: dict[str, dict] = {}
        self.raw: list[tuple] = []
        self.samples: list[tuple] = []
        self.events: list[tuple] = []
        self.clock: list[tuple] = []
        self.metadata: dict[str, dict] = {}
        self.flush_checks = 0
        self.finished_with: dict | None = None
        self.bytes_written = 0

    def add_device(self, device_id, kind, *, url="", options=None, segment=None):
        self.devices[device_id] = {"kind": kind, "url": url, "options": options, "segment": segment}

    def write_raw(self, device_id, session_time_ns, data, peer=None):
        self.raw.append((device_id, session_time_ns, data, peer))
        self.bytes_written += len(data)

    def write_sample(self, device_id, sample, arrival_ns):
        if sample.session_time_ns is None:
            raise UsageError("sample without session time")
        self.samples.append((device_id, sample, arrival_ns))

    def write_event(self, device_id, session_time_ns, event):
        assert "type" in event
        self.events.append((device_id, session_time_ns, event))

    def write_clock(self, device_id, session_time_ns, estimate):
        self.clock.append((device_id, session_time_ns, estimate))

    def add_metadata(self, name, values):
        self.metadata[name] = dict(values)

    def flush_if_due(self, now_ns):
        self.flush_checks += 1
        return False

    def flush(self):
        pass

    def finish(self, *, final_metadata=None):
        self.finished_with = {k: dict(v) for k, v in (final_metadata or {}).items()}


class SlowWriter(MemoryWriter):
    """A writer that needs ``delay_s`` per sample: far slower than the devices deliver."""

    def __init__(self, delay_s: float) -> None:
        super().__init__()
        self.delay_s = delay_s

    def write_sample(self, device_id, sample, arrival_ns):
        time.sleep(self.delay_s)
        super().write_sample(device_id, sample, arrival_ns)


class FullDiskWriter(MemoryWriter):
    """Raises SessionWriteError (ENOSPC) from the ``fail_after``-th raw chunk on."""

    def __init__(self, fail_after: int) -> None:
        super().__init__()
        self.fail_after = fail_after

    def write_raw(self, device_id, session_time_ns, data, peer=None):
        if len(self.raw) >= self.fail_after:
            raise SessionWriteError("writing /tmp/full.mcap failed: No space left on device")
        super().write_raw(device_id, session_time_ns, data, peer)


def mvn_frames(duration_s: float, *, time_code_start_ms: int = TIME_CODE_START_MS) -> list[bytes]:
    """One type-02 pose datagram per frame at 240 Hz, the header time code starting where asked."""
    motion = generate_motion(duration_s, MVN_RATE_HZ)
    ids = np.arange(1, mvn.BODY_SEGMENTS + 1)
    out = []
    for k in range(len(motion.time_s)):
        payload = mvn.encode_pose_quaternion(ids, motion.position[k] * 100.0, motion.quaternion[k])  # cm
        time_code = time_code_start_ms + int(round(k * 1000.0 / MVN_RATE_HZ))
        out += mvn.encode_datagrams("02", payload, mvn.BODY_SEGMENTS, sample_counter=k, time_code_ms=time_code)
    return out


def send_paced(datagrams: list[bytes], port: int, rate_hz: float, start_ns: int) -> list[int]:
    """Send datagram k at start_ns + k / rate_hz (monotonic); returns the monotonic ns each was due."""
    due = [start_ns + int(round(k * 1e9 / rate_hz)) for k in range(len(datagrams))]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        for at, datagram in zip(due, datagrams):
            wait = (at - time.monotonic_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            sender.sendto(datagram, ("127.0.0.1", port))
    return due


def wait_open(recorder: Recorder, limit_s: float = 3.0) -> None:
    for device in recorder.devices.values():
        assert device.driver.wait_open(limit_s), f"{device.spec.device_id} did not open"


def wait_for(condition, limit_s: float = 3.0) -> None:
    deadline = time.monotonic() + limit_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def mvn_spec(port: int, name: str = "suit") -> DeviceSpec:
    return parse_device_spec(f"xsens-mvn@udp://127.0.0.1:{port}#{name}")


# --- device specs ---------------------------------------------------------------------------------


def test_a_spec_is_kind_at_url_with_transport_options_kept_in_the_url_and_others_as_decoder_options():
    spec = parse_device_spec("xsens-mvn@udp://0.0.0.0:9763?position_unit=m&rcvbuf=1000000", index=3)
    assert (spec.kind, spec.url, spec.device_id) == ("xsens-mvn", "udp://0.0.0.0:9763?rcvbuf=1000000", "xsens-mvn-3")
    assert spec.options == {"position_unit": "m"}
    serial = parse_device_spec("xbus@serial:///dev/ttyUSB0?baud=921600#mti_pelvis")
    assert serial.url == "serial:///dev/ttyUSB0?baud=921600" and serial.device_id == "mti_pelvis"
    joycon = parse_device_spec("joycon@hid://057e:2007?segment=RightHand")
    assert joycon.segment == "RightHand" and joycon.options == {} and joycon.url == "hid://057e:2007"


def test_unnamed_specs_are_numbered_per_kind_and_duplicate_names_are_refused():
    specs = parse_device_specs(["xsens-mvn@udp://:9763", "xbus@serial:///dev/ttyUSB0", "xsens-mvn@udp://:9764"])
    assert [s.device_id for s in specs] == ["xsens-mvn-0", "xbus-0", "xsens-mvn-1"]
    with pytest.raises(UsageError, match="#NAME"):
        parse_device_specs(["xbus@serial:///dev/a#imu", "xbus@serial:///dev/b#imu"])


@pytest.mark.parametrize("text, message", [
    ("nosuchkind@udp://:9763", "known kinds: xsens-mvn"),
    ("xbus", "KIND@URL"),
    ("xbus@udp://:9763", "serial device"),
    ("xsens-mvn@ftp://host", "unknown transport scheme"),
    ("xsens-mvn@udp://:9763?no_such_option=1", "no such option"),
    ("xsens-mvn@udp://:9763?position_unit=inch", "position_unit"),
    ("xbus@serial:///dev/ttyUSB0#a/b", "device name"),
    ("xbus@serial:///dev/ttyUSB0?baud=fast", "baud"),
])
def test_bad_specs_are_refused_with_a_message_naming_the_problem(text, message):
    with pytest.raises(UsageError, match=message):
        spec = parse_device_spec(text)
        Recorder([spec], MemoryWriter())  # the transport options are checked by the driver at construction


# --- the driver's raw tap -------------------------------------------------------------------------


def test_driver_on_raw_sees_every_datagram_as_sent_before_the_items_decoded_from_it():
    calls: list = []
    port = free_udp_port()
    driver = DeviceDriver("xsens-mvn", f"udp://127.0.0.1:{port}", on_item=lambda i: calls.append(("item", i)),
                          on_event=lambda e: None, on_raw=lambda d, p, t: calls.append(("raw", d, p, t)))
    step_until(driver, lambda: driver.connected)
    datagrams = mvn_frames(0.05)
    before = time.monotonic_ns()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        for datagram in datagrams:
            sender.sendto(datagram, ("127.0.0.1", port))
        step_until(driver, lambda: driver.counts.chunks_in == len(datagrams))
        sender_port = sender.getsockname()[1]
    driver.close()
    raws = [c for c in calls if c[0] == "raw"]
    assert [c[1] for c in raws] == datagrams
    assert all(c[2] == ("127.0.0.1", sender_port) for c in raws)
    times = [c[3] for c in raws]
    assert times == sorted(times) and before <= times[0] <= time.monotonic_ns()
    # each sample comes right after the datagram that carried it
    kinds = [c[0] for c in calls]
    assert kinds == ["raw", "item"] * len(datagrams)


# --- queues ---------------------------------------------------------------------------------------


def test_a_full_bounded_queue_refuses_without_blocking_and_take_all_empties_it():
    wake = threading.Event()
    queue = BoundedQueue(3, wake)
    assert [queue.put((i,)) for i in range(5)] == [True, True, True, False, False]
    assert queue.put((9,), headroom=1) and wake.is_set()
    assert list(queue.take_all()) == [(0,), (1,), (2,), (9,)] and len(queue) == 0 and queue.peak == 4


def test_the_preview_queue_drops_its_oldest_samples_and_counts_them_per_device():
    preview = PreviewQueue(2)
    samples = [Sample("xbus", "a", k, None, ("s",)) for k in range(5)]
    for sample in samples:
        preview.put("imu", sample)
    assert preview.dropped == {"imu": 3}
    assert [s.counter for _, s in preview.drain()] == [3, 4]
    assert preview.get(timeout_s=0.01) is None


# --- the pipeline with a writer double ------------------------------------------------------------


def test_every_sample_and_datagram_is_written_with_a_session_time_and_clock_updates():
    port = free_udp_port()
    writer = MemoryWriter()
    recorder = Recorder([mvn_spec(port)], writer, status_interval_s=0.1)
    recorder.start()
    wait_open(recorder)
    datagrams = mvn_frames(0.5)
    send_paced(datagrams, port, MVN_RATE_HZ, time.monotonic_ns())
    wait_for(lambda: recorder.devices["suit"].stats.samples == len(datagrams))
    stats = recorder.stop()
    assert writer.devices == {"suit": {"kind": "xsens-mvn", "url": f"udp://127.0.0.1:{port}", "options": {},
                                       "segment": None}}
    assert [r[2] for r in writer.raw] == datagrams and all(r[0] == "suit" for r in writer.raw)
    assert len(writer.samples) == len(datagrams)
    counters = [s.counter for _, s, _ in writer.samples]
    assert counters == list(range(len(datagrams)))
    session = [s.session_time_ns for _, s, _ in writer.samples]
    assert session == sorted(session) and session[0] >= 0
    # each sample is placed no later than it arrived (the fit removes delay, never adds it)
    assert all(s.session_time_ns <= arrival + 1_000_000 for _, s, arrival in writer.samples)
    assert writer.clock and writer.clock[-1][2]["points"] == len(datagrams)
    assert [e["event"] for _, _, e in writer.events if e["type"] == "link"] == ["connected"]
    assert stats.devices["suit"]["samples"] == len(datagrams) and stats.devices["suit"]["drops"] == {}
    assert stats.failure is None and writer.flush_checks > 0
    final = writer.finished_with
    assert set(final) == {"clock", "stats"} and f'"samples": {len(datagrams)}' in final["stats"]["suit"]


def test_a_slow_writer_never_stalls_the_device_and_every_overflow_is_counted_and_written():
    port = free_udp_port()
    writer = SlowWriter(delay_s=0.004)  # 4 ms per sample: a third of the 720 Hz the devices deliver
    recorder = Recorder([mvn_spec(port)], writer, queue_size=50, status_interval_s=0.1)
    recorder.start()
    wait_open(recorder)
    datagrams = mvn_frames(0.5)
    started = time.monotonic()
    send_paced(datagrams, port, 3 * MVN_RATE_HZ, time.monotonic_ns())
    driver = recorder.devices["suit"].driver
    wait_for(lambda: driver.counts.chunks_in == len(datagrams), limit_s=1.0)
    read_in = time.monotonic() - started
    stats = recorder.stop()
    device = stats.devices["suit"]
    # the reader kept pace with the device: everything was read within the sending time
    assert read_in < len(datagrams) / (3 * MVN_RATE_HZ) + 0.5
    lost = device["drops"]["queue_full"]
    assert lost > 0
    assert device["samples"] + device["dropped"].get("sample", 0) == len(datagrams)
    assert device["raw_chunks"] + device["dropped"].get("raw", 0) == len(datagrams)
    written = [e for _, _, e in writer.events if e["type"] == "drops"]
    assert written and written[-1]["total"] == lost == sum(e["count"] for e in written)


def test_a_slow_preview_consumer_loses_preview_samples_only():
    port = free_udp_port()
    writer = MemoryWriter()
    recorder = Recorder([mvn_spec(port)], writer, preview_queue_size=8)
    recorder.start()
    wait_open(recorder)
    datagrams = mvn_frames(0.3)
    send_paced(datagrams, port, 2 * MVN_RATE_HZ, time.monotonic_ns())
    wait_for(lambda: recorder.devices["suit"].stats.samples == len(datagrams))
    stats = recorder.stop()
    assert len(writer.samples) == len(datagrams)  # nobody read the preview: the file lost nothing
    assert len(recorder.preview) == 8
    # the preview queue holds samples and link events (the "connected" one came first)
    assert stats.devices["suit"]["preview_drops"] == len(datagrams) + stats.devices["suit"]["link_events"] - 8


def test_a_full_disk_stops_the_recording_cleanly_with_the_writers_message():
    port = free_udp_port()
    writer = FullDiskWriter(fail_after=20)
    recorder = Recorder([mvn_spec(port)], writer)
    stop = threading.Event()
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(stats=recorder.run(30.0, stop)))
    runner.start()
    wait_for(lambda: recorder.session_start_ns is not None)
    wait_open(recorder)
    started = time.monotonic()
    send_paced(mvn_frames(0.3), port, MVN_RATE_HZ, time.monotonic_ns())
    runner.join(timeout=5.0)
    assert not runner.is_alive(), "the recording went on after the disk was full"
    assert time.monotonic() - started < 3.0
    stats = result["stats"]
    assert "No space left on device" in stats.failure
    assert len(writer.raw) == 20
    assert all(not device.thread.is_alive() for device in recorder.devices.values())
    assert not recorder.devices["suit"].driver.connected  # the device was let go


def test_a_device_that_falls_silent_is_marked_and_the_other_device_goes_on():
    port_a, port_b = free_udp_port(), free_udp_port()
    writer = MemoryWriter()
    recorder = Recorder([mvn_spec(port_a, "a"), mvn_spec(port_b, "b")], writer,
                        driver_options={"silence_timeout_s": 0.2})
    recorder.start()
    wait_open(recorder)
    frames = mvn_frames(0.8)
    start = time.monotonic_ns()
    sender_a = threading.Thread(target=send_paced, args=(frames[:48], port_a, MVN_RATE_HZ, start))  # a stops at 0.2 s
    sender_a.start()
    send_paced(frames, port_b, MVN_RATE_HZ, start)
    sender_a.join()
    wait_for(lambda: recorder.devices["b"].stats.samples == len(frames))
    wait_for(lambda: any(e.get("event") == "silent" for d, _, e in writer.events if d == "a"))
    recorder.stop()
    assert recorder.devices["a"].stats.samples == 48 and recorder.devices["b"].stats.samples == len(frames)
    silent = [t for d, t, e in writer.events if d == "a" and e.get("event") == "silent"]
    last_a = max(s.session_time_ns for d, s, _ in writer.samples if d == "a")
    assert silent[0] > last_a


def test_counter_gaps_are_written_as_gap_events_with_their_count():
    port = free_udp_port()
    writer = MemoryWriter()
    recorder = Recorder([mvn_spec(port)], writer, status_interval_s=0.05)
    recorder.start()
    wait_open(recorder)
    frames = mvn_frames(0.3)
    kept = [f for k, f in enumerate(frames) if k not in (10, 11, 40)]  # two gaps: 2 and 1 frames lost
    send_paced(kept, port, MVN_RATE_HZ, time.monotonic_ns())
    wait_for(lambda: recorder.devices["suit"].stats.samples == len(kept))
    stats = recorder.stop()
    gaps = [e for _, _, e in writer.events if e["type"] == "gap"]
    assert sum(e["count"] for e in gaps) == 2 == gaps[-1]["total"] == stats.devices["suit"]["gaps"]


def test_repeated_and_stale_datagrams_are_written_as_events_and_counted_in_the_stats():
    port = free_udp_port()
    writer = MemoryWriter()
    recorder = Recorder([mvn_spec(port)], writer, status_interval_s=0.05)
    recorder.start()
    wait_open(recorder)
    frames = mvn_frames(0.3)
    # frame 19 arrives twice, frame 25 once more after frame 29: neither may become a second sample
    sent = frames[:20] + [frames[19]] + frames[20:30] + [frames[25]] + frames[30:]
    send_paced(sent, port, MVN_RATE_HZ, time.monotonic_ns())
    wait_for(lambda: recorder.devices["suit"].stats.samples == len(frames))
    stats = recorder.stop()
    counters = [s.counter for _, s, _ in writer.samples]
    assert counters == sorted(set(counters)) and len(counters) == len(frames)
    suit = stats.devices["suit"]
    assert (suit["duplicates"], suit["stale"], suit["gaps"]) == (1, 1, 0)
    for kind in ("duplicate", "stale"):
        events = [e for _, _, e in writer.events if e["type"] == kind]
        assert sum(e["count"] for e in events) == 1 == events[-1]["total"]
    assert '"duplicates": 1' in writer.finished_with["stats"]["suit"]


def test_run_records_for_the_duration_and_reports_status_lines():
    port = free_udp_port()
    writer = MemoryWriter()
    recorder = Recorder([mvn_spec(port)], writer, status_interval_s=0.1)
    lines: list[str] = []
    started = time.monotonic()
    stats = recorder.run(0.35, threading.Event(), on_status=lines.append)
    assert 0.35 <= time.monotonic() - started < 1.5
    assert 2 <= len(lines) <= 4 and all("suit: 0 samples" in line for line in lines)
    assert stats.duration_s == pytest.approx(0.35, abs=0.3) and stats.failure is None
    assert writer.finished_with is not None


def test_the_recorder_refuses_misuse():
    with pytest.raises(UsageError):
        Recorder([], MemoryWriter())
    spec = mvn_spec(free_udp_port())
    with pytest.raises(UsageError, match="share the name"):
        Recorder([spec, spec], MemoryWriter())
    with pytest.raises(UsageError):
        Recorder([spec], MemoryWriter(), queue_size=0)
    recorder = Recorder([spec], MemoryWriter())
    with pytest.raises(UsageError):
        recorder.stop()


# --- end to end with the real session file --------------------------------------------------------


def test_two_devices_over_udp_and_a_pty_are_recorded_into_one_session_with_the_injected_clock_offset(tmp_path):
    session_module = pytest.importorskip("ingest.session")
    from devices.registry import get_kind
    from devices.replay import open_pty_replay
    from tests.test_e2e_serial import direct_decode, samples_of

    xbus_bytes = b"".join(unit for _, unit in get_kind("xbus").codec().encode_motion(generate_motion(1.5, 400.0)))
    xbus_expected = samples_of(direct_decode("xbus", xbus_bytes))
    frames = mvn_frames(1.5)
    port = free_udp_port()
    path = tmp_path / "session.mcap"
    writer = session_module.SessionWriter(path)
    with open_pty_replay(xbus_bytes, kind="xbus", speed=1.0, start=False) as pty:
        specs = [mvn_spec(port, "suit"), parse_device_spec(f"xbus@serial://{pty.path}#mti")]
        recorder = Recorder(specs, writer, status_interval_s=0.2)
        recorder.start()
        wait_open(recorder)
        pty.start()
        first_due = time.monotonic_ns() + 20_000_000
        send_paced(frames, port, MVN_RATE_HZ, first_due)
        wait_for(lambda: pty.done.is_set() and recorder.devices["mti"].stats.samples >= len(xbus_expected))
        wait_for(lambda: recorder.devices["suit"].stats.samples == len(frames))
        stats = recorder.stop()
    # the suit's frame k was due at first_due + k / 240 s with time code start + k / 240 s:
    # session minus device time is the same for every frame
    injected_offset = (first_due - recorder.session_start_ns) - TIME_CODE_START_MS * 1_000_000
    session = session_module.open_session(path)
    assert not session.recovered and not session.problems
    assert set(session.devices) == {"suit", "mti"}
    suit = list(session.samples("suit"))
    mti = list(session.samples("mti"))
    assert [s.counter for s in suit] == list(range(len(frames)))
    assert [s.counter for s in mti] == [s.counter for s in xbus_expected]
    assert all(np.array_equal(a.quaternion, b.quaternion) for a, b in zip(mti, xbus_expected))
    for samples, rate in ((suit, MVN_RATE_HZ), (mti, 400.0)):
        times = np.array([s.session_time_ns for s in samples])
        assert np.all(np.diff(times) >= 0)
        assert (len(times) - 1) / ((times[-1] - times[0]) / 1e9) == pytest.approx(rate, rel=0.01)
    assert sum(len(r.data) for r in session.raw("mti")) == len(xbus_bytes)
    assert [r.data for r in session.raw("suit")] == frames
    clock = stats.devices["suit"]["clock"]
    assert abs(clock["offset_ns"] - injected_offset) < 2_000_000
    assert abs(clock["drift_ppm"]) < 1000
    # each placed sample sits within 2 ms of when its frame was due
    due = np.array([first_due - recorder.session_start_ns + int(round(k * 1e9 / MVN_RATE_HZ)) for k in range(len(frames))])
    assert np.max(np.abs(np.array([s.session_time_ns for s in suit]) - due)) < 2_000_000
    summary = session_module.summarize(session)
    assert summary is not None
    assert session_module.check_session(path) == []

"""UDP devices end to end over loopback: MVN datagrams replayed with their timing and SlimeVR
trackers played by the test on its own socket, through the DeviceDriver's real UDP transport."""
from __future__ import annotations

import socket
import threading
import time

import pytest

from core.samples import DeviceMessage, LinkEvent
from devices.captures import CaptureRecord, format_pcap, parse_capture
from devices.driver import DeviceDriver
from devices.registry import get_kind
from devices.replay import replay_udp
from sim.segment_motion import generate_motion
from tests.test_e2e_serial import assert_same_samples, samples_of, step_until


def direct_decode(kind: str, datagrams: list[bytes], **options) -> list:
    decoder = get_kind(kind).decoder(**options)
    out = []
    for datagram in datagrams:
        out += decoder.feed(datagram)
    return out + decoder.finish()


def listening_driver(kind: str, items: list, events: list, **options) -> DeviceDriver:
    driver = DeviceDriver(kind, "udp://127.0.0.1:0", on_item=items.append, on_event=events.append, **options)
    step_until(driver, lambda: driver.connected)
    return driver


def test_every_mvn_datagram_replayed_over_loopback_arrives_and_decodes_like_the_capture():
    records = get_kind("xsens-mvn").codec().encode_motion(generate_motion(0.5, 60.0))
    # through a pcap and back, as a recorded capture would be replayed
    capture = parse_capture(format_pcap(records, dst=("127.0.0.1", 9763)))
    datagrams = [r.data for r in capture.records]
    expected = direct_decode("xsens-mvn", datagrams)
    items: list = []
    events: list[LinkEvent] = []
    driver = listening_driver("xsens-mvn", items, events)
    port = driver.transport.local_address[1]
    sender = threading.Thread(target=replay_udp, args=(capture.records, "127.0.0.1", port, 8.0))
    sender.start()
    try:
        step_until(driver, lambda: driver.counts.chunks_in >= len(datagrams))
    finally:
        sender.join()
    driver.close()
    assert driver.counts.chunks_in == len(datagrams) and driver.counts.bytes_in == sum(map(len, datagrams))
    assert_same_samples(samples_of(items), samples_of(expected))
    assert [m.message for m in items if isinstance(m, DeviceMessage)] == [m.message for m in expected if isinstance(m, DeviceMessage)]
    assert not driver.errors


def test_udp_replay_keeps_the_recorded_timing_scaled_by_speed():
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(1.0)
    try:
        records = [(i * 50_000_000, bytes([i])) for i in range(5)]  # 200 ms of stream
        start = time.monotonic()
        assert replay_udp(records, *receiver.getsockname(), speed=2.0) == 5
        assert time.monotonic() - start >= 0.2 / 2.0 - 0.005
        assert [receiver.recv(10) for _ in range(5)] == [bytes([i]) for i in range(5)]
    finally:
        receiver.close()


def test_udp_silence_and_resume_are_reported_as_link_events():
    items: list = []
    events: list[LinkEvent] = []
    records = get_kind("xsens-mvn").codec().encode_motion(generate_motion(0.1, 60.0))
    driver = listening_driver("xsens-mvn", items, events, silence_timeout_s=0.15)
    address = driver.transport.local_address
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sender.sendto(records[0][1], address)
        step_until(driver, lambda: driver.counts.chunks_in == 1)
        step_until(driver, lambda: any(e.event == "silent" for e in events), limit_s=1.0)
        silent_at = time.monotonic()
        sender.sendto(records[1][1], address)
        step_until(driver, lambda: any(e.event == "resumed" for e in events), limit_s=1.0)
    finally:
        sender.close()
        driver.close()
    names = [e.event for e in events]
    assert names == ["connected", "silent", "resumed"]
    silent, resumed = events[1], events[2]
    assert resumed.host_time_ns > silent.host_time_ns and time.monotonic() >= silent_at


def slimevr_stream():
    codec = pytest.importorskip("devices.slimevr")
    return codec, codec.encode_motion(generate_motion(0.3, 100.0))


def test_slimevr_handshake_is_answered_through_the_socket_to_the_trackers_address():
    codec, records = slimevr_stream()
    items: list = []
    events: list[LinkEvent] = []
    driver = listening_driver("slimevr", items, events)
    address = driver.transport.local_address
    tracker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tracker.bind(("127.0.0.1", 0))
    tracker.settimeout(1.0)
    tracker_id = f"127.0.0.1:{tracker.getsockname()[1]}"
    try:
        handshake = records[0][1]
        assert int.from_bytes(handshake[:4], "big") == 3  # the stream opens with the tracker's handshake
        tracker.sendto(handshake, address)
        step_until(driver, lambda: driver.counts.chunks_in == 1)
        reply, sender = tracker.recvfrom(1024)
        assert sender == address
        assert reply[0] == 3 and reply[1:13] == b"Hey OVR =D 5"  # protocols.md: 3 then the ASCII text
        for _, datagram in records[1:]:
            tracker.sendto(datagram, address)
        step_until(driver, lambda: driver.counts.chunks_in == len(records))
    finally:
        tracker.close()
        driver.close()
    expected = direct_decode("slimevr", [d for _, d in records])
    got = samples_of(items)
    assert_same_samples(got, samples_of(expected))
    assert {s.device_id for s in got} == {tracker_id}  # per-peer kind: the tracker's address names it


def test_slimevr_trackers_on_two_addresses_get_a_decoder_each():
    codec, records = slimevr_stream()
    items: list = []
    events: list[LinkEvent] = []
    driver = listening_driver("slimevr", items, events)
    address = driver.transport.local_address
    trackers = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        for tracker in trackers:
            tracker.bind(("127.0.0.1", 0))
        for _, datagram in records:
            for tracker in trackers:
                tracker.sendto(datagram, address)
        step_until(driver, lambda: driver.counts.chunks_in == 2 * len(records))
        ids = {f"127.0.0.1:{t.getsockname()[1]}" for t in trackers}
    finally:
        for tracker in trackers:
            tracker.close()
        driver.close()
    assert len(driver.decoders) == 2
    per_tracker = len(samples_of(direct_decode("slimevr", [d for _, d in records])))
    got = samples_of(items)
    assert {s.device_id for s in got} == ids
    assert all(sum(s.device_id == i for s in got) == per_tracker for i in ids)


def test_udp_replay_of_a_capture_with_two_trackers_shows_two_peers_to_the_driver():
    codec, records = slimevr_stream()
    capture = []
    for t_ns, datagram in records:
        for tracker_port in (40001, 40002):
            capture.append(CaptureRecord(t_ns, datagram, src=("192.168.1.50", tracker_port), dst=("192.168.1.2", 6969)))
    items: list = []
    driver = listening_driver("slimevr", items, [])
    port = driver.transport.local_address[1]
    sender = threading.Thread(target=replay_udp, args=(capture, "127.0.0.1", port, 10.0))
    sender.start()
    try:
        step_until(driver, lambda: driver.counts.chunks_in == len(capture))
    finally:
        sender.join()
    driver.close()
    assert len(driver.decoders) == 2
    assert len({s.device_id for s in samples_of(items)}) == 2


def test_a_full_speed_replay_into_the_driver_loses_no_datagram():
    import threading
    import time as _time

    from devices.captures import read_capture
    from devices.driver import DeviceDriver
    from devices.replay import replay_udp
    from devices.transports import free_udp_port
    from tests.conftest import STREAMS

    port = free_udp_port()
    items = []
    driver = DeviceDriver("xsens-mvn", f"udp://127.0.0.1:{port}", on_item=items.append, on_event=lambda e: None)
    stop = threading.Event()
    thread = threading.Thread(target=driver.run, args=(stop,), daemon=True)
    thread.start()
    try:
        driver.wait_open(timeout_s=5.0)
        records = read_capture(STREAMS / "xsens-mvn.pcap").records
        # three passes back to back: ~740 datagrams in one burst, far beyond Linux's default buffer
        sent = sum(replay_udp(records, "127.0.0.1", port, speed=0) for _ in range(3))
        deadline = _time.monotonic() + 3.0
        while driver.counts.chunks_in < sent and _time.monotonic() < deadline:
            _time.sleep(0.02)
    finally:
        stop.set()
        thread.join(timeout=5.0)
    assert driver.counts.chunks_in == sent

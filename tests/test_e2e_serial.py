"""Serial devices end to end: each codec's encode_motion bytes played on a real pseudo-terminal
(paced by device time), opened with pyserial by the DeviceDriver and decoded; and a device
unplugged and plugged back mid-stream at a stable link path."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
import pytest

from core.samples import LinkEvent, Sample
from devices.driver import DeviceDriver
from devices.registry import get_kind
from devices.replay import open_pty_replay, pace_stream, replay_pty
from devices.transports import open_transport
from sim.segment_motion import generate_motion

SERIAL_KINDS = {"xbus": 400.0, "witmotion": 100.0, "bno08x-rvc": 100.0}  # kind -> native rate (Hz)
SPEED = 4.0  # four times real time: 1 s of motion in 0.25 s


# --- helpers shared by the end-to-end tests -------------------------------------------------------


def samples_of(items) -> list[Sample]:
    return [item for item in items if isinstance(item, Sample)]


def same_sample(a: Sample, b: Sample) -> bool:
    """Equal measurement content; device_id may differ (the driver names the port or peer)."""
    head = lambda s: (s.device_kind, s.counter, s.device_time_ns, s.sensors, s.message)  # noqa: E731
    if head(a) != head(b):
        return False
    fa, fb = a.fields(), b.fields()
    return fa.keys() == fb.keys() and all(np.array_equal(fa[k], fb[k]) for k in fa)


def assert_same_samples(got: list[Sample], expected: list[Sample]) -> None:
    assert len(got) == len(expected), f"{len(got)} samples arrived, {len(expected)} were sent"
    for n, (a, b) in enumerate(zip(got, expected)):
        assert same_sample(a, b), f"sample {n} differs (counter {a.counter} vs {b.counter})"


def step_until(driver: DeviceDriver, condition: Callable[[], bool], *, limit_s: float = 2.5, step_s: float = 0.01) -> None:
    deadline = time.monotonic() + limit_s
    while not condition():
        assert time.monotonic() < deadline, "timed out waiting for the driver"
        driver.step(step_s)


def direct_decode(kind: str, data: bytes, **options) -> list:
    decoder = get_kind(kind).decoder(**options)
    return decoder.feed(data) + decoder.finish()


def encoded_stream(kind: str, duration_s: float = 1.0) -> bytes:
    motion = generate_motion(duration_s, SERIAL_KINDS[kind])
    return b"".join(unit for _, unit in get_kind(kind).codec().encode_motion(motion))


# --- tests ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(SERIAL_KINDS))
def test_every_sample_sent_over_a_pty_arrives_equal_to_decoding_the_bytes_directly(kind):
    data = encoded_stream(kind)
    expected = samples_of(direct_decode(kind, data))
    assert expected, "the codec's encoder produced no samples"
    items: list = []
    events: list[LinkEvent] = []
    with open_pty_replay(data, kind=kind, speed=SPEED, start=False) as replay:
        driver = DeviceDriver(kind, f"serial://{replay.path}", on_item=items.append, on_event=events.append)
        step_until(driver, lambda: driver.connected)
        replay.start()
        step_until(driver, lambda: replay.done.is_set() and len(samples_of(items)) >= len(expected))
        driver.close()
    assert_same_samples(samples_of(items), expected)
    assert [e.event for e in events] == ["connected"]
    assert driver.counts.bytes_in == len(data)
    assert not driver.errors


def test_pty_playback_is_paced_by_the_device_clock_not_the_byte_count():
    data = encoded_stream("xbus", duration_s=1.0)
    schedule = pace_stream(data, kind="xbus", speed=2.0)
    times = [t for t, _ in schedule]
    assert times == sorted(times)
    # 400 samples at 400 Hz: the last completes at 0.9975 s of device time, 0.49875 s at speed 2
    assert times[-1] == pytest.approx(399 / 400 / 2.0, abs=1e-6)
    assert b"".join(chunk for _, chunk in schedule) == data
    with open_pty_replay(data, kind="xbus", speed=8.0, start=False) as replay:
        port = open_transport(f"serial://{replay.path}")
        start = time.monotonic()
        replay.start()
        received = b""
        while len(received) < len(data) and time.monotonic() - start < 2.0:
            received += b"".join(chunk for chunk, _ in port.read(0.05))
        elapsed = time.monotonic() - start
        port.close()
    assert received == data
    assert elapsed >= 399 / 400 / 8.0 - 0.01


def test_serial_unplug_and_replug_at_the_same_link_loses_no_decoded_sample_and_decoding_resumes(tmp_path):
    kind = "xbus"
    data = encoded_stream(kind, duration_s=1.0)
    expected = samples_of(direct_decode(kind, data))
    items: list = []
    events: list[LinkEvent] = []
    link = tmp_path / "usb-Xsens_MTi-300-if00"  # like a /dev/serial/by-id name
    with open_pty_replay(data, kind=kind, speed=SPEED, link=link, start=False) as replay:
        driver = DeviceDriver(kind, f"serial://{link}", on_item=items.append, on_event=events.append, reconnect_interval_s=0.05)
        step_until(driver, lambda: driver.connected)
        replay.start()
        step_until(driver, lambda: len(samples_of(items)) >= 100)
        replay.unplug()
        step_until(driver, lambda: any(e.event == "disconnected" for e in events))
        before_fault = samples_of(items)
        step_until(driver, lambda: any(e.event == "reconnect_failed" for e in events))
        replay.replug()
        step_until(driver, lambda: [e.event for e in events].count("connected") == 2)
        step_until(driver, lambda: replay.done.is_set() and samples_of(items) and samples_of(items)[-1].counter == expected[-1].counter)
        driver.close()
    names = [e.event for e in events]
    assert names[:3] == ["connected", "disconnected", "reconnect_failed"] and names[-1] == "connected"
    times = [e.host_time_ns for e in events]
    assert times == sorted(times)
    assert "reconnects=1" in events[-1].detail and driver.counts.reconnects == 1
    got = samples_of(items)
    # everything decoded before the fault was delivered, in order, equal to direct decoding
    assert_same_samples(got[: len(before_fault)], expected[: len(before_fault)])
    # after the replug the stream goes on: a contiguous run of later samples up to the last one
    after = got[len(before_fault) :]
    assert after, "nothing decoded after the device came back"
    first = next(i for i, s in enumerate(expected) if s.counter == after[0].counter)
    assert first >= len(before_fault)
    assert_same_samples(after, expected[first:])


def test_driver_start_up_commands_reach_the_serial_device():
    data = encoded_stream("xbus", duration_s=0.2)
    with open_pty_replay(data, kind="xbus", speed=SPEED, start=False) as replay:
        driver = DeviceDriver(
            "xbus", f"serial://{replay.path}", on_item=lambda item: None, on_event=lambda event: None,
            decoder_options={"output_configuration": [(0x2010, 100)]},
        )
        step_until(driver, lambda: driver.connected)
        deadline = time.monotonic() + 1.0
        while len(replay.received) < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        driver.close()
    assert bytes(replay.received[:5]) == bytes.fromhex("FA FF 30 00 D1")  # GoToConfig, the spec's example frame


def test_blocking_pty_replay_waits_for_the_port_to_be_opened_and_every_sample_arrives():
    import threading

    kind = "witmotion"
    data = encoded_stream(kind, duration_s=0.5)
    expected = samples_of(direct_decode(kind, data))
    opened: list[str] = []
    result: dict = {}
    player = threading.Thread(
        target=lambda: result.update(replay_pty(data, kind=kind, speed=SPEED, on_open=opened.append, linger_s=0.2))
    )
    player.start()
    try:
        deadline = time.monotonic() + 1.0
        while not opened and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(0.1)  # nobody reads yet: a device that streamed now would lose these bytes
        items: list = []
        driver = DeviceDriver(kind, f"serial://{opened[0]}", on_item=items.append, on_event=lambda event: None)
        step_until(driver, lambda: len(samples_of(items)) >= len(expected))
        driver.close()
    finally:
        player.join(timeout=3.0)
    assert_same_samples(samples_of(items), expected)
    assert result["bytes_sent"] == result["bytes_total"] == len(data) and not result["interrupted"]


def test_driver_started_before_the_device_reports_one_failure_then_connects_when_it_appears(tmp_path):
    link = tmp_path / "ttyWIT"
    events: list[LinkEvent] = []
    items: list = []
    driver = DeviceDriver("witmotion", f"serial://{link}", on_item=items.append, on_event=events.append, reconnect_interval_s=0.02)
    step_until(driver, lambda: driver.counts.failed_opens >= 3)
    assert [e.event for e in events] == ["reconnect_failed"]  # once per outage, not once per attempt
    assert "not found" in events[0].detail
    data = encoded_stream("witmotion", duration_s=0.2)
    with open_pty_replay(data, kind="witmotion", speed=SPEED, link=link, start=False) as replay:
        step_until(driver, lambda: driver.connected)
        replay.start()
        step_until(driver, lambda: len(samples_of(items)) == len(samples_of(direct_decode("witmotion", data))))
        driver.close()
    assert [e.event for e in events] == ["reconnect_failed", "connected"]


def test_driver_refuses_a_url_of_another_transport_than_the_kind_uses():
    from core.errors import UsageError

    with pytest.raises(UsageError, match="serial"):
        DeviceDriver("xbus", "udp://:9763", on_item=print, on_event=print)
    with pytest.raises(UsageError):
        DeviceDriver("xbus", "serial:///dev/ttyUSB0?parity=N", on_item=print, on_event=print)

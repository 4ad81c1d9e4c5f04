"""HID devices end to end: a Joy-Con played by the hidreplay:// fake (hidapi's device surface), the
DeviceDriver sending the start-up subcommands and decoding the IMU reports that follow."""
from __future__ import annotations

import pytest

from core.samples import LinkEvent
from devices.captures import CaptureRecord
from devices.driver import DeviceDriver
from devices.replay import replay_hid
from sim.segment_motion import generate_motion
from tests.test_e2e_serial import assert_same_samples, samples_of, step_until

SUBCOMMAND_REPLY = 0x21  # protocols.md: replies to subcommands arrive as input report 0x21
IMU_REPORT = 0x30
NEUTRAL_RUMBLE = bytes.fromhex("00 01 40 40 00 01 40 40")  # protocols.md: the neutral rumble bytes


def joycon_dump(tmp_path, duration_s: float = 0.3, *, speed: float = 4.0, end: str = "silent"):
    """A hidreplay URL of a Joy-Con stream where each reply waits for the host's next command."""
    codec = pytest.importorskip("devices.joycon")
    reports = codec.encode_motion(generate_motion(duration_s, 200.0), side="right")
    records = []
    for t_ns, report in reports:
        if report[0] == SUBCOMMAND_REPLY:  # the device answers only once the host has asked
            records.append(CaptureRecord(t_ns, b"\x01", direction="out"))
        records.append(CaptureRecord(t_ns, report))
    url = replay_hid(records, tmp_path / "joycon.hid.jsonl", speed=speed, end=end, meta={"vid": 0x057E, "pid": 0x2007, "product": "Joy-Con (R)"})
    return codec, reports, url


def direct_decode(codec, reports):
    decoder = codec.Decoder()
    decoder.on_connect()
    decoder.outgoing()
    out = []
    for _, report in reports:
        out += decoder.feed(report)
    return out + decoder.finish()


def test_driver_sends_the_enable_subcommands_and_decodes_the_joycon_imu_reports(tmp_path):
    codec, reports, url = joycon_dump(tmp_path)
    imu_reports = sum(1 for _, r in reports if r[0] == IMU_REPORT)
    items: list = []
    events: list[LinkEvent] = []
    driver = DeviceDriver("joycon", url, on_item=items.append, on_event=events.append)
    step_until(driver, lambda: driver.counts.chunks_in == len(reports))
    written = list(driver.transport.device.written)
    driver.close()
    # every command is output report 0x01: [0x01, counter 0-15, neutral rumble, subcommand, args]
    assert all(w[0] == 0x01 and w[2:10] == NEUTRAL_RUMBLE for w in written)
    assert [w[1] for w in written] == list(range(len(written)))
    commands = [(w[10], w[11:]) for w in written]
    assert (0x40, b"\x01") in [(c, a[:1]) for c, a in commands]  # enable the IMU
    assert (0x03, b"\x30") in [(c, a[:1]) for c, a in commands]  # standard full mode: report 0x30
    assert any(c == 0x41 for c, _ in commands)  # sensitivity
    enable = [c for c, _ in commands].index(0x40)
    assert [c for c, _ in commands].index(0x41) > enable  # enabling resets the sensitivity: set it after
    got = samples_of(items)
    assert len(got) == 3 * imu_reports  # three IMU samples per report, 5 ms apart
    assert_same_samples(got, samples_of(direct_decode(codec, reports)))
    assert [e.event for e in events] == ["connected"]


def test_joycon_reports_wait_for_the_driver_commands(tmp_path):
    codec, reports, url = joycon_dump(tmp_path, duration_s=0.1, speed=0)
    items: list = []
    driver = DeviceDriver("joycon", url, on_item=items.append, on_event=lambda event: None)
    step_until(driver, lambda: driver.connected)
    fake = driver.transport.device
    step_until(driver, lambda: driver.counts.chunks_in == len(reports))
    replies = sum(1 for _, r in reports if r[0] == SUBCOMMAND_REPLY)
    assert len(fake.written) == replies  # one command per reply, each sent after the previous reply
    driver.close()


def test_unplugged_hid_device_is_reported_and_reopened(tmp_path):
    codec, reports, url = joycon_dump(tmp_path, duration_s=0.1, speed=0, end="unplug")
    events: list[LinkEvent] = []
    driver = DeviceDriver("joycon", url, on_item=lambda item: None, on_event=events.append, reconnect_interval_s=0.02)
    step_until(driver, lambda: [e.event for e in events].count("connected") == 2)
    driver.close()
    names = [e.event for e in events]
    assert names[:3] == ["connected", "disconnected", "connected"]
    assert driver.counts.reconnects == 1

"""DeviceDriver against a scripted transport: what a cable pull in the middle of a frame does."""
from __future__ import annotations

import pytest

import devices.driver as driver_module
from core.errors import DeviceError
from core.samples import Sample
from devices.driver import DeviceDriver
from devices.registry import get_kind
from sim.segment_motion import generate_motion

# A cut found by search: the first part of frame 146 joined to bytes from inside frame 225 makes a
# frame whose 8-bit checksum passes (one splice in 256 does); only its item layout gives it away.
CUT_START, CUT_RESUME = 22176, 34060


class ScriptedTransport:
    """Serves one connection's chunks, then fails like an unplugged port."""

    def __init__(self, chunks: list[bytes]) -> None:
        self.chunks = list(chunks)
        self.is_open = True

    def read(self, timeout_s: float) -> list:
        if not self.chunks:
            raise DeviceError("serial port unplugged")
        return [(self.chunks.pop(0), None)]

    def write(self, data: bytes, peer=None) -> None:
        pass

    def close(self) -> None:
        pass


def xbus_stream() -> bytes:
    motion = generate_motion(1.0, 400.0)
    return b"".join(unit for _, unit in get_kind("xbus").codec().encode_motion(motion))


def decode_directly(data: bytes) -> list[Sample]:
    decoder = get_kind("xbus").decoder()
    return [i for i in decoder.feed(data) + decoder.finish() if isinstance(i, Sample)]


def test_a_spliced_xbus_frame_that_passes_its_checksum_is_dropped_whole_for_items_not_tiling_its_payload():
    data = xbus_stream()
    expected = decode_directly(data)
    decoder = get_kind("xbus").decoder()
    spliced = [i for i in decoder.feed(data[:CUT_START] + data[CUT_RESUME:]) if isinstance(i, Sample)]
    assert decoder.errors["bad_length"] == 1
    assert [s.counter for s in spliced] == [s.counter for s in expected[:146] + expected[226:]]


def test_a_frame_cut_by_a_disconnect_is_counted_truncated_and_never_joined_to_bytes_after_the_reconnect(monkeypatch):
    data = xbus_stream()
    expected = decode_directly(data)
    connections = [
        [data[i:min(i + 1000, CUT_START)] for i in range(0, CUT_START, 1000)],
        [data[i:i + 1000] for i in range(CUT_RESUME, len(data), 1000)],
    ]
    monkeypatch.setattr(driver_module, "open_transport", lambda url, **kw: ScriptedTransport(connections.pop(0)))
    items, events = [], []
    driver = DeviceDriver("xbus", "serial:///dev/ttyFAKE", on_item=items.append, on_event=events.append,
                          reconnect_interval_s=0.001)
    for _ in range(200):
        if not connections and not driver.connected:
            break
        driver.step(0.001)
    names = [e.event for e in events]
    assert names[:3] == ["connected", "disconnected", "connected"]
    got = [i for i in items if isinstance(i, Sample)]
    first_after = next(i for i, s in enumerate(expected) if s.counter == got[146].counter)
    assert [s.counter for s in got] == [s.counter for s in expected[:146] + expected[first_after:]]
    assert first_after == 226  # frame 225 was cut by the resume point: dropped, not spliced
    errors = driver.decoders[None].errors
    assert errors["truncated"] == 1 and errors["bad_length"] == 0  # cut at the disconnect, not spliced
    for a, b in zip(got[146:], expected[first_after:]):
        assert a.device_time_ns == b.device_time_ns
        assert a.quaternion.tobytes() == b.quaternion.tobytes()


@pytest.mark.parametrize("kind", ["witmotion", "bno08x-rvc"])
def test_every_byte_stream_decoder_can_be_fed_again_after_finish(kind):
    rate = 100.0
    motion = generate_motion(0.5, rate)
    data = b"".join(unit for _, unit in get_kind(kind).codec().encode_motion(motion))
    decoder = get_kind(kind).decoder()
    first = [i for i in decoder.feed(data[: len(data) // 2 + 3]) + decoder.finish() if isinstance(i, Sample)]
    again = [i for i in decoder.feed(data[len(data) // 2 + 3:]) + decoder.finish() if isinstance(i, Sample)]
    assert first and again
    assert decoder.errors["truncated"] >= 1

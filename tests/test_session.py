"""Session files: the binary sample schema against hand-built bytes, round trips of every codec's
samples, what the mcap library itself reads from our files, recovery of killed, truncated and
corrupted files, a full disk, the flush interval, summary and check."""
from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from core.errors import InputError, SessionWriteError, UsageError
from core.samples import SENSOR_FIELDS, DeviceMessage, LinkEvent, Sample
from devices.captures import read_capture
from devices.decoding import decode_capture
from devices.registry import KINDS
from ingest.session import SessionWriter, check_session, open_session, summarize
from ingest.session_format import (
    MCAP_MAGIC,
    SAMPLE_FIELDS,
    decode_raw,
    decode_sample,
    device_message_json,
    encode_raw,
    encode_sample,
    link_event_json,
)

STREAMS = Path(__file__).resolve().parent.parent / "data" / "streams"
CLEAN_STREAMS = {"xsens-mvn": "xsens-mvn.pcap", "xbus": "xbus.bin", "witmotion": "witmotion.bin",
                 "bno08x-rvc": "bno08x-rvc.bin", "joycon": "joycon.hidlog", "slimevr": "slimevr.pcap"}
MS = 1_000_000


def imu_sample(counter: int, session_time_ns: int, device_id: str = "imu") -> Sample:
    angle = counter * 0.01
    return Sample(device_kind="xbus", device_id=device_id, counter=counter, device_time_ns=counter * 2_500_000,
                  sensors=("imu",), message="MTData2",
                  quaternion=[[np.cos(angle), 0.0, 0.0, np.sin(angle)]],
                  acceleration=[[0.1 * counter, 0.0, 9.81]], session_time_ns=session_time_ns)


def write_imu_session(path: Path, count: int, *, flush_every: int | None = None, **options) -> SessionWriter:
    """A one-device session with ``count`` samples 2.5 ms apart; flushed every ``flush_every`` writes."""
    writer = SessionWriter(path, **options)
    writer.add_device("imu", "xbus", url="serial:///dev/ttyUSB0")
    for i in range(count):
        t = i * 2_500_000
        writer.write_raw("imu", t, bytes([0xFA, 0xFF, i % 256]))
        writer.write_sample("imu", imu_sample(i, t), t + 100_000)
        if flush_every and (i + 1) % flush_every == 0:
            writer.flush()
    return writer


def chunk_ends_and_counts(path: Path) -> list[tuple[int, dict[int, int]]]:
    """(end offset, messages per channel) of every chunk, as the mcap library's own index says."""
    with open(path, "rb") as handle:
        reader = SeekingReader(handle)
        out = []
        for index in reader.get_summary().chunk_indexes:
            handle.seek(index.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(handle))
            counts: dict[int, int] = {}
            for record in breakup_chunk(chunk):
                if isinstance(record, Message):
                    counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
            out.append((index.chunk_start_offset + index.chunk_length, counts))
    return out


# -- the binary sample schema ---------------------------------------------------------------


def test_sample_bytes_match_the_documented_layout_built_by_hand():
    sample = Sample(device_kind="xbus", device_id="d", counter=7, device_time_ns=None, sensors=("a", "b"),
                    message="m", quaternion=[[1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]],
                    rate_of_turn=[[0.1, 0.2, 0.3], [-1, -2, -3]], contacts=[True, False, False, True],
                    extras={"k": 1}, session_time_ns=1000)
    header = struct.pack("<HHIqqqqBBHII", 1, 2, 0b100001, 7, -(2 ** 63), 1000, 1500, 0x80 | 0b1001, 1, 1, 3, 7)
    text = b"m" + b"d" + b"a\x00b"
    assert len(header) == 52
    expected = (header + text + b"\x00" * 7  # 52 + 5 = 57 bytes, padded to 64
                + struct.pack("<8d", 1, 0, 0, 0, 0.5, 0.5, 0.5, 0.5)
                + struct.pack("<6d", 0.1, 0.2, 0.3, -1, -2, -3) + b'{"k":1}')
    assert encode_sample(sample, 1500) == expected
    back, arrival = decode_sample(expected, device_kind="xbus", device_id="channel-id")
    assert arrival == 1500
    assert (back.counter, back.device_time_ns, back.session_time_ns) == (7, None, 1000)
    assert back.sensors == ("a", "b") and back.message == "m" and back.device_id == "d"
    assert back.quaternion.tolist() == [[1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]]
    assert back.rate_of_turn.tolist() == [[0.1, 0.2, 0.3], [-1, -2, -3]]
    assert back.contacts.tolist() == [True, False, False, True]
    assert back.extras == {"k": 1}
    assert back.acceleration is None and back.position is None


def test_sample_without_fields_or_own_id_takes_the_channel_id_and_keeps_its_device_clock():
    sample = Sample(device_kind="slimevr", device_id="", counter=-3, device_time_ns=123_456_789_012,
                    sensors=(), session_time_ns=-5)
    data = encode_sample(sample, 0)
    assert data == struct.pack("<HHIqqqqBBHII", 1, 0, 0, -3, 123_456_789_012, -5, 0, 0, 0, 0, 0, 0) + b"\x00" * 4
    back, _ = decode_sample(data, device_kind="slimevr", device_id="tracker-0")
    assert (back.device_id, back.device_time_ns, back.session_time_ns, back.sensors) == ("tracker-0", 123_456_789_012, -5, ())
    assert back.contacts is None and back.extras == {}


def test_field_mask_table_covers_every_sensor_field_with_its_width():
    assert {name: width for _, name, width in SAMPLE_FIELDS} == {n: w for n, (w, _) in SENSOR_FIELDS.items()}
    assert sorted(bit for bit, _, _ in SAMPLE_FIELDS) == list(range(len(SAMPLE_FIELDS)))


def test_extras_become_plain_json_and_non_finite_numbers_null():
    sample = Sample(device_kind="xbus", device_id="d", counter=0, device_time_ns=0, sensors=("s",),
                    extras={"t": (1, 2), "a": np.array([1.5, 2.5]), "i": np.int64(4), "nan": float("nan")},
                    session_time_ns=0)
    back, _ = decode_sample(encode_sample(sample, 0), device_kind="xbus", device_id="d")
    assert back.extras == {"t": [1, 2], "a": [1.5, 2.5], "i": 4, "nan": None}


def test_sample_without_session_time_is_refused():
    sample = Sample(device_kind="xbus", device_id="d", counter=0, device_time_ns=0, sensors=())
    with pytest.raises(UsageError):
        encode_sample(sample, 0)


def test_damaged_sample_bytes_are_input_errors():
    good = encode_sample(imu_sample(1, 0), 0)
    for bad in (good[:51], good[:-1], good + b"\x00", struct.pack("<H", 2) + good[2:],
                good[:4] + struct.pack("<I", 1 << 20) + good[8:], good[:40] + b"\x40" + good[41:]):
        with pytest.raises(InputError):
            decode_sample(bad, device_kind="xbus", device_id="d")


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_decode_to_anything_but_a_sample_or_an_input_error(data):
    try:
        sample, _ = decode_sample(data, device_kind="xbus", device_id="d")
    except InputError:
        return
    assert isinstance(sample, Sample)


def test_raw_messages_carry_the_peer_in_a_length_prefix():
    assert encode_raw(b"\x01\x02", "10.0.0.1:9") == b"\x0a10.0.0.1:9\x01\x02"
    assert encode_raw(b"\x01", None) == b"\x00\x01"
    assert decode_raw(b"\x0a10.0.0.1:9\x01\x02") == ("10.0.0.1:9", b"\x01\x02")
    assert decode_raw(b"\x00") == (None, b"")
    with pytest.raises(InputError):
        decode_raw(b"\x05ab")
    with pytest.raises(UsageError):
        encode_raw(b"", "x" * 256)


# -- round trips of real codec output -------------------------------------------------------


def plain(value):
    """Extras as JSON carries them: tuples and arrays as lists."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    return value


@pytest.mark.parametrize("kind", sorted(CLEAN_STREAMS))
def test_every_codecs_samples_raw_bytes_and_messages_come_back_exactly(kind, tmp_path):
    stream = STREAMS / CLEAN_STREAMS[kind]
    items = list(decode_capture(KINDS[kind], stream))
    records = [r for r in read_capture(stream).records if r.direction == "in"]
    path = tmp_path / "s.mcap"
    written, messages = [], []
    with SessionWriter(path, flush_interval_s=0.1) as writer:
        writer.add_device("dev", kind, url="test://", options={"a": 1}, segment="pelvis")
        for i, record in enumerate(records):
            writer.write_raw("dev", i * MS, record.data, None if record.src is None else f"{record.src[0]}:{record.src[1]}")
        for i, item in enumerate(items):
            t = i * MS
            if isinstance(item, Sample):
                sample = dataclasses.replace(item, session_time_ns=t)
                writer.write_sample("dev", sample, t + 7)
                written.append(sample)
            else:
                writer.write_event("dev", t, device_message_json(item))
                messages.append(item)
    session = open_session(path)
    assert not session.recovered and session.problems == []
    assert session.devices["dev"].kind == kind and session.devices["dev"].segment == "pelvis"
    assert session.devices["dev"].options == {"a": 1}
    raw = list(session.raw("dev"))
    assert [r.data for r in raw] == [r.data for r in records]
    assert [r.session_time_ns for r in raw] == [i * MS for i in range(len(records))]
    back = list(session.sample_records("dev"))
    assert len(back) == len(written) > 0
    for original, (copy, arrival) in zip(written, back):
        assert arrival == original.session_time_ns + 7
        assert (copy.device_kind, copy.device_id, copy.counter, copy.device_time_ns, copy.sensors, copy.message,
                copy.session_time_ns) == (original.device_kind, original.device_id, original.counter,
                                          original.device_time_ns, original.sensors, original.message,
                                          original.session_time_ns)
        for name in SENSOR_FIELDS:
            a, b = getattr(original, name), getattr(copy, name)
            assert (a is None) == (b is None), name
            if a is not None:
                assert b.dtype == np.float64 and np.array_equal(a, b), name
        assert (original.contacts is None) == (copy.contacts is None)
        if original.contacts is not None:
            assert np.array_equal(original.contacts, copy.contacts)
        assert copy.extras == plain(dict(original.extras))
    events = list(session.events("dev"))
    assert [(e["message"], e["device_id"]) for e in events] == [(m.message, m.device_id) for m in messages]
    assert [e["content"] for e in events] == [plain(dict(m.content)) for m in messages]


# -- other MCAP tools -----------------------------------------------------------------------


def test_finished_file_is_read_by_the_mcap_librarys_own_readers(tmp_path):
    path = tmp_path / "s.mcap"
    writer = write_imu_session(path, 50, flush_every=20)
    writer.add_device("suit", "xsens-mvn", url="udp://0.0.0.0:9763")
    writer.write_event("imu", 10 * MS, link_event_json(LinkEvent("xbus", "imu", "disconnected", 10 * MS, "EIO")))
    writer.write_clock("imu", 11 * MS, {"offset_ns": 5, "drift_ppm": 1.5})
    writer.add_metadata("chair", {"name": "armchair-3"})
    writer.finish()
    with open(path, "rb") as handle:
        reader = SeekingReader(handle, validate_crcs=True)
        summary = reader.get_summary()
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas == {"couch.Raw": "couch-raw-v1", "couch.Sample": "couch-sample-v1",
                           "couch.Event": "jsonschema", "couch.ClockEstimate": "jsonschema"}
        json.loads(next(s for s in summary.schemas.values() if s.name == "couch.Event").data)
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {f"/devices/{d}/{s}" for d in ("imu", "suit") for s in ("raw", "samples", "events", "clock")}
        assert channels["/devices/imu/raw"].message_encoding == "couch-raw-v1"
        assert channels["/devices/imu/raw"].metadata["framing"] == "stream"
        assert channels["/devices/suit/raw"].metadata["framing"] == "datagram"
        assert channels["/devices/imu/samples"].message_encoding == "couch-sample-v1"
        assert channels["/devices/imu/events"].message_encoding == "json"
        counts = summary.statistics.channel_message_counts
        assert counts[channels["/devices/imu/raw"].id] == 50
        assert counts[channels["/devices/imu/samples"].id] == 50
        assert counts[channels["/devices/imu/events"].id] == 1
        assert counts[channels["/devices/imu/clock"].id] == 1
        assert summary.statistics.message_count == 102
        assert sum(1 for _ in reader.iter_messages(topics=["/devices/imu/samples"])) == 50
        names = [m.name for m in reader.iter_metadata()]
        assert {"session", "devices", "chair", "stats"} <= set(names)
    with open(path, "rb") as handle:
        assert sum(1 for _ in NonSeekingReader(handle, validate_crcs=True).iter_messages()) == 102
    assert check_session(path) == []


# -- durability and recovery ----------------------------------------------------------------


def test_a_killed_writer_leaves_everything_it_flushed_readable(tmp_path):
    path, killed = tmp_path / "live.mcap", tmp_path / "killed.mcap"
    writer = write_imu_session(path, 40, flush_every=None, flush_interval_s=1000)
    writer.flush()
    for i in range(40, 60):  # written but never flushed: lost with the process
        writer.write_sample("imu", imu_sample(i, i * 2_500_000), 0)
    shutil.copyfile(path, killed)  # the bytes on disk as a SIGKILL would leave them
    session = open_session(killed)
    assert session.recovered
    assert any("no footer" in p for p in session.problems)
    assert [s.counter for s in session.samples("imu")] == list(range(40))
    assert len(list(session.raw("imu"))) == 40
    assert session.devices["imu"].url == "serial:///dev/ttyUSB0"
    assert session.metadata["session"]["format"] == "couch-session"
    summary = summarize(session)
    assert summary["recovered"] and summary["devices"]["imu"]["samples"] == 40
    assert check_session(killed) != []
    writer.finish()


def test_truncation_at_every_offset_recovers_every_complete_chunk(tmp_path):
    path = tmp_path / "full.mcap"
    write_imu_session(path, 10, flush_every=2).finish()
    ends = chunk_ends_and_counts(path)
    assert len(ends) == 5
    samples_channel = 2  # the order add_device registers: raw 1, samples 2
    data = path.read_bytes()
    data_end = ends[-1][0] + 200  # past the last chunk's message indexes and the DataEnd record
    # every offset of the data section; the summary behind it (all chunks complete) sparsely
    cuts = list(range(len(MCAP_MAGIC), data_end)) + list(range(data_end, len(data), 41))
    cut_path = tmp_path / "cut.mcap"
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        session = open_session(cut_path)
        expected = sum(counts.get(samples_channel, 0) for end, counts in ends if end <= cut)
        got = len(list(session.samples("imu"))) if "imu" in session.devices else 0
        assert got == expected, cut
        assert session.recovered and session.problems, cut


def test_flipped_bytes_inside_a_chunk_are_counted_and_the_other_chunks_still_read(tmp_path):
    path = tmp_path / "s.mcap"
    write_imu_session(path, 30, flush_every=10).finish()
    with open(path, "rb") as handle:
        index = SeekingReader(handle).get_summary().chunk_indexes[1]
    data = bytearray(path.read_bytes())
    middle = index.chunk_start_offset + index.chunk_length // 2
    data[middle:middle + 4] = bytes(b ^ 0xFF for b in data[middle:middle + 4])
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    for variant in (damaged, tmp_path / "damaged-killed.mcap"):
        if variant != damaged:  # the same damage in a file without its summary: the scanning path
            variant.write_bytes(bytes(data[:index.chunk_start_offset + index.chunk_length + 2000]))
        session = open_session(variant)
        counters = [s.counter for s in session.samples("imu")]
        assert counters[:10] == list(range(10)) and 10 not in counters
        assert session.errors["chunk_crc"] + session.errors["chunk_decompress"] == 1
        assert any(f"offset {index.chunk_start_offset}" in p for p in session.problems)
    assert [s.counter for s in open_session(damaged).samples("imu")] == list(range(10)) + list(range(20, 30))
    problems = check_session(damaged)
    assert any("CRC" in p or "decompress" in p for p in problems)
    assert any("statistics count" in p for p in problems)


def test_a_damaged_chunk_length_is_skipped_by_resynchronising_on_the_next_chunk(tmp_path):
    path = tmp_path / "s.mcap"
    write_imu_session(path, 30, flush_every=10).finish()
    with open(path, "rb") as handle:
        summary = SeekingReader(handle).get_summary()
        first, last = summary.chunk_indexes[1], summary.chunk_indexes[-1]
    data = bytearray(path.read_bytes()[:last.chunk_start_offset + last.chunk_length])  # no footer
    data[first.chunk_start_offset + 1:first.chunk_start_offset + 9] = struct.pack("<Q", 10 ** 6)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    session = open_session(broken)
    assert [s.counter for s in session.samples("imu")] == list(range(10)) + list(range(20, 30))
    assert session.errors["resync"] == 1
    assert any(f"bad record at offset {first.chunk_start_offset}" in p for p in session.problems)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_random_damage_anywhere_never_raises_past_the_good_data(tmp_path_factory, data):
    path = tmp_path_factory.getbasetemp() / "random-damage-source.mcap"
    if not path.exists():
        write_imu_session(path, 12, flush_every=3).finish()
    blob = bytearray(path.read_bytes())
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(len(MCAP_MAGIC), len(blob) - 1))
        blob[at] ^= data.draw(st.integers(1, 255))
    cut = data.draw(st.integers(len(MCAP_MAGIC), len(blob)))
    damaged = tmp_path_factory.getbasetemp() / "random-damage.mcap"
    damaged.write_bytes(bytes(blob[:cut]))
    session = open_session(damaged)
    for device_id in session.devices:
        for sample in session.samples(device_id):
            assert isinstance(sample, Sample)
        list(session.raw(device_id))
        list(session.events(device_id))
    summarize(session)
    assert isinstance(check_session(damaged), list)


def test_input_that_is_not_mcap_is_an_input_error_naming_the_file_and_offset(tmp_path):
    for name, content in (("text.mcap", b"hello, this is not a session"), ("empty.mcap", b"")):
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(InputError, match=rf"{name}.*offset 0"):
            open_session(path)
        assert len(check_session(path)) == 1
    with pytest.raises(InputError, match="missing.mcap"):
        open_session(tmp_path / "missing.mcap")


def test_magic_followed_by_garbage_opens_with_problems_and_no_data(tmp_path):
    path = tmp_path / "garbage.mcap"
    path.write_bytes(MCAP_MAGIC + bytes(range(256)) * 4)
    session = open_session(path)
    assert session.recovered and session.devices == {} and session.problems


# -- a full disk ----------------------------------------------------------------------------


class FullDisk:
    """os.write that accepts ``room`` more bytes, then writes what fits and fails with ENOSPC."""

    def __init__(self, room: int) -> None:
        self.room = room

    def __call__(self, fd: int, data) -> int:
        if self.room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = min(len(data), self.room)
        self.room -= n
        return os.write(fd, bytes(data[:n]))


def test_a_full_disk_raises_a_clear_error_and_leaves_a_readable_file(tmp_path):
    path = tmp_path / "s.mcap"
    writer = write_imu_session(path, 20, flush_every=20, flush_interval_s=1000)
    flushed = writer.bytes_written
    writer._file._os_write = FullDisk(room=300)  # the next chunk only partly fits
    with pytest.raises(SessionWriteError, match=r"s\.mcap.*disk is full") as caught:
        for i in range(20, 2000):
            writer.write_sample("imu", imu_sample(i, i * 2_500_000), 0)
        writer.flush()
    assert "inspect" in str(caught.value)
    with pytest.raises(SessionWriteError):
        writer.write_raw("imu", 0, b"x")
    writer.finish()  # closes what it can; the error was already reported
    assert os.path.getsize(path) == flushed  # the partial chunk was cut back
    session = open_session(path)
    assert [s.counter for s in session.samples("imu")] == list(range(20))
    assert [p for p in session.problems if "truncated" in p] == []


def test_a_failing_fsync_is_a_session_write_error(tmp_path):
    writer = write_imu_session(tmp_path / "s.mcap", 3)

    def fail(fd):
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    writer._file._os_fsync = fail
    with pytest.raises(SessionWriteError, match="Input/output error"):
        writer.flush()
    writer.finish()
    assert [s.counter for s in open_session(tmp_path / "s.mcap").samples("imu")] == [0, 1, 2]


def test_a_session_that_cannot_be_created_is_a_session_write_error(tmp_path):
    with pytest.raises(SessionWriteError, match="no-such-dir"):
        SessionWriter(tmp_path / "no-such-dir" / "s.mcap")


# -- flushing -------------------------------------------------------------------------------


def test_flush_if_due_honours_the_interval_and_fsyncs(tmp_path):
    writer = SessionWriter(tmp_path / "s.mcap", flush_interval_s=0.5)
    writer.add_device("imu", "xbus")
    syncs = []
    writer._file._os_fsync = lambda fd: syncs.append(fd)
    assert writer.flush_if_due(400 * MS) is False
    assert writer.flush_if_due(500 * MS) is True
    assert writer.flush_if_due(999 * MS) is False
    assert writer.flush_if_due(1000 * MS) is True
    assert len(syncs) == 2
    size = writer.bytes_written
    writer.write_sample("imu", imu_sample(0, 1100 * MS), 1100 * MS)  # 0.1 s after the last flush: held
    assert writer.bytes_written == size
    writer.write_sample("imu", imu_sample(1, 1500 * MS), 1500 * MS)  # 0.5 s: the chunk goes out
    assert writer.bytes_written > size and len(syncs) == 3
    writer.finish()


# -- summary and check ----------------------------------------------------------------------


def test_summarize_reports_counts_rates_gaps_drops_clock_and_metadata(tmp_path):
    path = tmp_path / "s.mcap"
    writer = SessionWriter(path)
    writer.add_device("suit", "xsens-mvn", url="udp://0.0.0.0:9763")
    writer.add_device("imu", "xbus", url="serial:///dev/ttyUSB0")
    writer.add_metadata("user", {"chair": "armchair-3"})
    for i in range(241):  # 240 Hz for one second
        t = 1_000 * MS + round(i * 1e9 / 240)
        writer.write_sample("suit", imu_sample(i, t, "suit"), t)
    for i in range(101):  # 100 Hz
        t = 1_000 * MS + i * 10 * MS
        writer.write_sample("imu", imu_sample(i, t), t)
        writer.write_raw("imu", t, b"\xfa\xff\x36")
    writer.write_event("suit", 1_200 * MS, {"type": "drops", "count": 3, "reason": "queue_overflow"})
    writer.write_event("suit", 1_300 * MS, {"type": "gap", "missing": 2})
    writer.write_event("suit", 1_400 * MS, link_event_json(LinkEvent("xsens-mvn", "suit", "silent", 1_400 * MS)))
    writer.write_clock("suit", 1_500 * MS, {"offset_ns": 111, "drift_ppm": 2.0})
    writer.write_clock("suit", 1_900 * MS, {"offset_ns": 222, "drift_ppm": 3.0})
    writer.write_clock("imu", 1_900 * MS, {"offset_ns": 7, "drift_ppm": 0.0})
    writer.finish(final_metadata={"clock": {"imu": json.dumps({"offset_ns": 8, "drift_ppm": 0.5})},
                                  "stats": {"imu": json.dumps({"drops": {"queue": 4, "decode": 1}})}})
    summary = summarize(open_session(path))
    suit, imu = summary["devices"]["suit"], summary["devices"]["imu"]
    assert (suit["kind"], suit["url"], suit["samples"], suit["rate_hz"]) == ("xsens-mvn", "udp://0.0.0.0:9763", 241, 240.0)
    assert (imu["samples"], imu["rate_hz"], imu["raw_chunks"], imu["raw_bytes"]) == (101, 100.0, 101, 303)
    assert (suit["drops"], suit["gaps"], suit["link_events"]) == (3, 1, 1)
    assert suit["clock"] == {"offset_ns": 222, "drift_ppm": 3.0}  # no final estimate: the last update
    assert imu["clock"] == {"offset_ns": 8, "drift_ppm": 0.5}  # the final estimate wins
    assert imu["drops"] == 5 and imu["drops_by_reason"] == {"queue": 4, "decode": 1}
    assert (summary["start_s"], summary["end_s"], summary["duration_s"]) == (1.0, 2.0, 1.0)
    assert summary["metadata"]["user"] == {"chair": "armchair-3"}
    stats = summary["metadata"]["stats"]
    assert stats["suit"]["samples"] == 241 and stats["imu"]["raw_chunks"] == 101 and stats["imu"]["drops"]["queue"] == 4
    assert summary["recovered"] is False and summary["problems"] == []
    json.dumps(summary)  # what inspect prints


RTC_START_NS = 1_717_243_200 * 10**9  # a WitMotion board's clock: 2024-06-01 12:00:00 UTC, as ns since 1970
SAMPLE_TIME_FINE_START_NS = ((1 << 32) - 20_000) * 100_000  # an MTi's SampleTimeFine 2 s before its u32 wrap


def record_clocked(writer: SessionWriter, device_id: str, kind: str, device_start_ns: int, *, first_delay_ns: int,
                   drift_ppm: float, count: int = 200, period_ns: int = 10 * MS) -> tuple[int, int]:
    """Samples placed by a real ClockEstimator, as the recorder does: the device clock starts at
    ``device_start_ns``, the first sample arrives ``first_delay_ns`` late, later ones 0.2 ms late.
    Returns the first sample's (device time, arrival); writes the final estimate as "clock" metadata."""
    from ingest.clock import ClockEstimator

    estimator = ClockEstimator()
    writer.add_device(device_id, kind)
    start_ns = 1_000 * MS  # the device's first sample reaches the session one second in
    for i in range(count):
        device = device_start_ns + i * period_ns
        arrival = start_ns + round(i * period_ns * (1 + drift_ppm * 1e-6)) + (first_delay_ns if i == 0 else 200_000)
        sample = dataclasses.replace(imu_sample(i, 0, device_id), device_kind=kind, device_time_ns=device,
                                     session_time_ns=estimator.place(device, arrival))
        writer.write_sample(device_id, sample, arrival)
    writer.finish(final_metadata={"clock": {device_id: json.dumps(estimator.estimate().to_json())}})
    return device_start_ns, start_ns + first_delay_ns


@pytest.mark.parametrize("device_start_ns, readable", [
    (RTC_START_NS, "2024-06-01 12:00:00.000 UTC (a calendar clock)"),
    (SAMPLE_TIME_FINE_START_NS, "4 d 23 h 18 min 14.730 s since the device clock's zero"),
])
def test_a_device_clock_far_from_the_session_gets_a_readable_start_and_small_relative_offsets(
        tmp_path, device_start_ns, readable):
    path = tmp_path / "s.mcap"
    device, arrival = record_clocked(SessionWriter(path), "board", "witmotion", device_start_ns,
                                     first_delay_ns=3 * MS, drift_ppm=20.0)
    board = summarize(open_session(path))["devices"]["board"]
    assert board["clock"]["offset_ns"] < -400_000 * 10**9  # the estimate is kept as it is: huge
    assert board["device_clock_start"] == readable
    assert board["first_sample_offset_ns"] == arrival - device
    # the first sample came 3 ms late, the others 0.2 ms: the fit sits about 2.8 ms below it
    assert board["clock_offset_vs_first_ms"] == pytest.approx(-2.8, abs=0.1)
    # plus 20 ppm over the 1.99 s of the recording
    drift_ms = board["clock_offset_now_vs_first_ms"] - board["clock_offset_vs_first_ms"]
    assert drift_ms == pytest.approx(20e-6 * 1990, abs=0.005)
    json.dumps(board)


def test_a_clock_estimate_without_its_first_point_is_read_against_the_first_sample_in_the_file(tmp_path):
    path = tmp_path / "s.mcap"
    writer = SessionWriter(path)
    writer.add_device("imu", "xbus")
    for i in range(10):
        sample = dataclasses.replace(imu_sample(i, 0), device_time_ns=RTC_START_NS + i * 10 * MS,
                                     session_time_ns=500 * MS + i * 10 * MS)
        writer.write_sample("imu", sample, sample.session_time_ns)
    first_offset = 500 * MS - RTC_START_NS
    writer.write_clock("imu", 600 * MS, {"offset_ns": first_offset - 1_500_000, "drift_ppm": 0.0,
                                         "offset_now_ns": first_offset - 1_000_000})  # written before first_*
    writer.finish()
    imu = summarize(open_session(path))["devices"]["imu"]
    assert imu["device_clock_start"].startswith("2024-06-01 12:00:00.000 UTC")
    assert imu["first_sample_offset_ns"] == first_offset
    assert (imu["clock_offset_vs_first_ms"], imu["clock_offset_now_vs_first_ms"]) == (-1.5, -1.0)


def test_a_device_without_a_clock_has_no_clock_start(tmp_path):
    path = tmp_path / "s.mcap"
    writer = SessionWriter(path)
    writer.add_device("tracker", "slimevr")
    writer.write_sample("tracker", dataclasses.replace(imu_sample(0, 5 * MS, "tracker"), device_kind="slimevr",
                                                       device_time_ns=None), 5 * MS)
    writer.finish(final_metadata={"clock": {"tracker": json.dumps({"offset_ns": 0, "drift_ppm": 0.0,
                                                                   "device_clock": False})}})
    tracker = summarize(open_session(path))["devices"]["tracker"]
    assert tracker["device_clock_start"] is None and tracker["first_sample_offset_ns"] is None
    assert tracker["clock_offset_vs_first_ms"] is None and tracker["clock_offset_now_vs_first_ms"] is None


def test_summarize_counts_duplicates_and_stale_packets_from_the_stats_or_else_the_events(tmp_path):
    path = tmp_path / "s.mcap"
    writer = SessionWriter(path)
    writer.add_device("a", "xbus")
    writer.add_device("b", "xbus")
    for device_id in ("a", "b"):
        writer.write_event(device_id, 10 * MS, {"type": "duplicate", "count": 2, "total": 2})
        writer.write_event(device_id, 20 * MS, {"type": "stale", "count": 1, "total": 1})
        writer.write_event(device_id, 30 * MS, {"type": "duplicate", "count": 1, "total": 3})
    writer.finish(final_metadata={"stats": {"a": json.dumps({"duplicates": 7, "stale": 5})}})
    devices = summarize(open_session(path))["devices"]
    assert (devices["a"]["duplicates"], devices["a"]["stale"]) == (7, 5)  # the recorder's final counts
    assert (devices["b"]["duplicates"], devices["b"]["stale"]) == (3, 1)  # a killed recorder: the events


def test_check_reports_messages_out_of_order_and_undecodable_samples(tmp_path):
    path = tmp_path / "s.mcap"
    writer = SessionWriter(path)
    writer.add_device("imu", "xbus")
    writer.write_sample("imu", imu_sample(0, 20 * MS), 0)
    writer.write_sample("imu", imu_sample(1, 10 * MS), 0)  # earlier than the one before
    samples_channel = writer._devices["imu"].samples
    writer._mcap.add_message(samples_channel, 30 * MS, b"\x01\x00 not a sample", 0, 0)
    writer.finish()
    problems = check_session(path)
    assert any("/devices/imu/samples: 1 messages out of log-time order" in p for p in problems)
    assert any("1 undecodable samples" in p for p in problems)
    session = open_session(path)
    assert len(list(session.samples("imu"))) == 2 and session.errors["bad_sample"] == 1


# -- misuse ---------------------------------------------------------------------------------


def test_misuse_is_a_usage_error(tmp_path):
    writer = SessionWriter(tmp_path / "s.mcap")
    writer.add_device("imu", "xbus")
    with pytest.raises(UsageError, match="known kinds"):
        writer.add_device("x", "no-such-kind")
    for bad_id in ("", "a/b", " imu"):
        with pytest.raises(UsageError):
            writer.add_device(bad_id, "xbus")
    with pytest.raises(UsageError, match="already"):
        writer.add_device("imu", "xbus")
    with pytest.raises(UsageError, match="imu"):
        writer.write_raw("other", 0, b"")
    with pytest.raises(UsageError):
        writer.write_raw("imu", -1, b"")
    with pytest.raises(UsageError):
        writer.write_event("imu", 0, {"no": "type"})
    with pytest.raises(UsageError):
        writer.add_metadata("user", {"k": 1})
    writer.finish()
    with pytest.raises(UsageError, match="finished"):
        writer.write_raw("imu", 0, b"")
    with pytest.raises(UsageError):
        open_session(tmp_path / "s.mcap").samples("nobody").__next__()
    for options in ({"flush_interval_s": -1}, {"chunk_size": 0}, {"compression": "brotli"}):
        with pytest.raises(UsageError):
            SessionWriter(tmp_path / "t.mcap", **options)


def test_device_messages_and_link_events_are_plain_json_events():
    message = DeviceMessage("joycon", "jc", "subcommand_reply", {"ack": True, "data": (1, 2)}, counter=None)
    assert device_message_json(message) == {"type": "message", "message": "subcommand_reply", "device_kind": "joycon",
                                            "device_id": "jc", "counter": None, "device_time_ns": None,
                                            "content": {"ack": True, "data": [1, 2]}}
    assert link_event_json(LinkEvent("xbus", "imu", "disconnected", 5, "EIO"))["event"] == "disconnected"


@pytest.mark.parametrize("size_field", [1 << 40, "off_by_one"])
def test_a_damaged_uncompressed_size_is_refused_without_allocating_it(tmp_path, size_field):
    path = tmp_path / "s.mcap"
    write_imu_session(path, 30, flush_every=10).finish()
    with open(path, "rb") as handle:
        index = SeekingReader(handle).get_summary().chunk_indexes[1]
    data = bytearray(path.read_bytes())
    at = index.chunk_start_offset + 9 + 16  # opcode, length, start and end times, then the size
    size = index.uncompressed_size + 1 if size_field == "off_by_one" else size_field
    data[at:at + 8] = struct.pack("<Q", size)
    path.write_bytes(bytes(data))
    session = open_session(path)
    assert [s.counter for s in session.samples("imu")] == list(range(10)) + list(range(20, 30))
    assert session.errors["bad_chunk"] + session.errors["chunk_decompress"] == 1


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_other_chunk_compressions_round_trip(tmp_path, compression):
    if compression == "lz4":
        pytest.importorskip("lz4.frame")
    path = tmp_path / "s.mcap"
    write_imu_session(path, 25, flush_every=10, compression=compression).finish()
    assert [s.counter for s in open_session(path).samples("imu")] == list(range(25))
    assert check_session(path) == []

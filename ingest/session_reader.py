"""Reading session files: indexed through the summary when the file has one, else recovered by
scanning its records (a killed recorder); and what `cli.py inspect` prints (summary and check).
"""
from __future__ import annotations

import io
import json
import struct
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)

from core.errors import InputError, UsageError
from core.samples import Sample
from ingest.clock import describe_device_clock
from ingest.session_format import MCAP_MAGIC, NO_DEVICE_TIME, SAMPLE_HEADER, STREAMS, decode_raw, decode_sample

# ---------------------------------------------------------------------------------------------
# Reading

_RECORD_HEAD = struct.Struct("<BQ")  # every MCAP record: opcode u8, content length u64
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # + message start/end time, uncompressed size, crc, compression len
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_FOOTER = struct.Struct("<BQQQI")  # opcode, length 20, summary start, summary offset start, summary crc
_FOOTER_LENGTH = 20  # MCAP specification: the Footer record's content is 8 + 8 + 4 bytes
MAX_CHUNK_BYTES = 1 << 30  # a larger uncompressed size is a damaged header (ours are ~chunk_size): never allocate it
MAX_COMPRESSION_NAME = 32  # longer compression names in a chunk header mean the header is garbage
RESYNC_BLOCK = 1 << 20  # bytes read at a time while looking for the next chunk after damage
# A chunk's compression field as it appears in the file; found by resync (the data-section opcodes
# and lengths around it are checked before the candidate is taken).
_CHUNK_SIGNATURES = (b"\x04\x00\x00\x00zstd", b"\x03\x00\x00\x00lz4")
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
_USER_OPCODES = range(0x80, 0x100)  # MCAP reserves 0x80-0xFF for private records: skipped


@dataclass(frozen=True)
class DeviceEntry:
    device_id: str
    kind: str
    url: str = ""
    options: dict = field(default_factory=dict)
    segment: str | None = None


@dataclass(frozen=True)
class RawRecord:
    session_time_ns: int
    data: bytes
    peer: str | None


@dataclass(frozen=True)
class _ChunkRef:
    offset: int
    channels: frozenset[int] | None = None  # from the chunk index; None: unknown (scan every chunk)


@dataclass(frozen=True)
class _ChunkHead:
    offset: int
    end: int
    compression: str
    uncompressed_size: int
    crc: int
    data_offset: int
    data_length: int


def _parse(record_class, body: bytes):
    """A record parsed from its content bytes with the mcap library, or ValueError if it does not
    fill its length exactly."""
    stream = ReadDataStream(io.BytesIO(body))
    try:
        record = record_class.read(stream)
    except (McapError, struct.error, ValueError) as error:  # EndOfFile, short fields, bad UTF-8
        raise ValueError(f"{record_class.__name__} record does not parse: {error}") from None
    if stream.count != len(body):
        raise ValueError(f"{record_class.__name__} record holds {len(body)} bytes, its fields {stream.count}")
    return record


def _chunk_head(handle, offset: int, size: int) -> _ChunkHead | None:
    """The chunk record header at ``offset`` if it is self-consistent and fits in the file."""
    handle.seek(offset)
    head = handle.read(_CHUNK_HEAD.size)
    if len(head) < _CHUNK_HEAD.size:
        return None
    opcode, length, start, end, usize, crc, name_len = _CHUNK_HEAD.unpack(head)
    if opcode != Opcode.CHUNK or name_len > MAX_COMPRESSION_NAME or start > end or usize > MAX_CHUNK_BYTES:
        return None
    name = handle.read(name_len + 8)
    if len(name) < name_len + 8:
        return None
    (data_length,) = struct.unpack_from("<Q", name, name_len)
    # content = start, end, size (8 each), crc (4), compression (4 + name), records length (8), records
    if length != 8 + 8 + 8 + 4 + 4 + name_len + 8 + data_length or offset + 9 + length > size:
        return None
    try:
        compression = name[:name_len].decode()
    except UnicodeDecodeError:
        return None
    data_offset = offset + _CHUNK_HEAD.size + name_len + 8
    return _ChunkHead(offset, offset + 9 + length, compression, usize, crc, data_offset, data_length)


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        # the frame's own content size is trusted by zstandard for its allocation: check it first
        framed = zstandard.get_frame_parameters(data).content_size
        if framed not in (size, zstandard.CONTENTSIZE_UNKNOWN):
            raise ValueError(f"zstd frame holds {framed} bytes, the chunk header says {size}")
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame  # type: ignore

        return lz4.frame.decompress(data)
    raise ValueError(f"unknown compression {compression!r}")


class Session:
    """A session file opened for reading (use open_session). Iterators re-read the file each time,
    so several can run at once; problems found on the way (a damaged chunk) are added to
    ``problems`` and ``errors`` once each."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.recovered = False
        self.problems: list[str] = []
        self.errors: Counter = Counter()
        self.metadata: dict[str, dict[str, str]] = {}
        self.devices: dict[str, DeviceEntry] = {}
        self.statistics: Statistics | None = None
        self._channels: dict[int, Channel] = {}
        self._device_channels: dict[str, dict[str, int]] = {}
        self._chunks: list[_ChunkRef] = []
        self._reported: set[tuple[str, int]] = set()
        self._size = 0

    def __repr__(self) -> str:
        return f"Session({str(self.path)!r}, devices={list(self.devices)}, recovered={self.recovered})"

    # -- problems

    def _problem(self, kind: str, offset: int, text: str) -> None:
        if (kind, offset) in self._reported:
            return
        self._reported.add((kind, offset))
        self.errors[kind] += 1
        self.problems.append(f"{self.path}: {text}")

    # -- opening

    def _load(self, handle) -> None:
        handle.seek(0, io.SEEK_END)
        self._size = handle.tell()
        summary_problem = self._load_summary(handle)
        if summary_problem is not None:
            self.recovered = True
            kind, text = summary_problem
            self._problem(kind, self._size, text)
            self._scan(handle)
            # Without a summary the channel records are only inside the chunks: read them all now
            # (this also reports every damaged chunk at open), so no device appears mid-iteration.
            for ref in self._chunks:
                for _ in self._chunk_messages(handle, ref, channels_only=True):
                    pass
        self._build_devices()

    def _load_summary(self, handle) -> tuple[str, str] | None:
        """Read the summary; None when it is usable, else (error kind, why) for recovery."""
        size = self._size
        footer_at = size - len(MCAP_MAGIC) - _FOOTER.size
        if footer_at < len(MCAP_MAGIC):
            return "missing_footer", f"no footer (file of {size} bytes): the recorder did not finish it; recovered by scanning"
        handle.seek(footer_at)
        tail = handle.read(_FOOTER.size + len(MCAP_MAGIC))
        opcode, length, summary_start, _, summary_crc = _FOOTER.unpack_from(tail)
        if tail[_FOOTER.size:] != MCAP_MAGIC or opcode != Opcode.FOOTER or length != _FOOTER_LENGTH:
            return "missing_footer", "no footer: the recorder did not finish this file (killed?); recovered by scanning"
        if summary_start == 0 or not len(MCAP_MAGIC) <= summary_start <= footer_at:
            return "corrupt_summary", f"footer at offset {footer_at} names no usable summary (start {summary_start})"
        handle.seek(summary_start)
        summary = handle.read(footer_at - summary_start)
        if summary_crc and zlib.crc32(tail[:_FOOTER.size - 4], zlib.crc32(summary)) != summary_crc:
            return "corrupt_summary", f"summary at offset {summary_start} fails its CRC; recovered by scanning"
        channels, schemas, chunk_indexes, metadata_indexes = {}, {}, [], []
        pos = 0
        try:
            while pos < len(summary):
                opcode, length = _RECORD_HEAD.unpack_from(summary, pos)
                body = summary[pos + 9:pos + 9 + length]
                if len(body) != length:
                    raise ValueError(f"summary record at offset {summary_start + pos} runs past the footer")
                if opcode == Opcode.CHANNEL:
                    channel = _parse(Channel, body)
                    channels[channel.id] = channel
                elif opcode == Opcode.SCHEMA:
                    schema = _parse(Schema, body)
                    schemas[schema.id] = schema
                elif opcode == Opcode.CHUNK_INDEX:
                    chunk_indexes.append(_parse(ChunkIndex, body))
                elif opcode == Opcode.METADATA_INDEX:
                    metadata_indexes.append(_parse(MetadataIndex, body))
                elif opcode == Opcode.STATISTICS:
                    self.statistics = _parse(Statistics, body)
                pos += 9 + length
        except (ValueError, struct.error) as error:
            self.statistics = None
            return "corrupt_summary", f"summary does not parse ({error}); recovered by scanning"
        self._channels.update(channels)
        self._chunks = [_ChunkRef(index.chunk_start_offset, frozenset(index.message_index_offsets) or None)
                        for index in chunk_indexes]
        for index in metadata_indexes:
            handle.seek(index.offset)
            head = handle.read(9)
            body = handle.read(index.length - 9) if len(head) == 9 else b""
            try:
                opcode, length = _RECORD_HEAD.unpack(head)
                if opcode != Opcode.METADATA or length != len(body):
                    raise ValueError("the index points at no metadata record")
                self._add_metadata(_parse(Metadata, body))
            except (ValueError, struct.error) as error:
                self._problem("bad_metadata", index.offset, f"metadata record at offset {index.offset} unreadable: {error}")
        return None

    def _scan(self, handle) -> None:
        """Walk the data section record by record (no summary): chunks are noted, metadata read."""
        size = self._size
        pos = len(MCAP_MAGIC)
        while pos < size:
            handle.seek(pos)
            head = handle.read(9)
            if len(head) < 9:
                self._problem("truncated", pos, f"truncated record header at offset {pos} ({len(head)} of 9 bytes) dropped")
                return
            opcode, length = _RECORD_HEAD.unpack(head)
            end = pos + 9 + length
            fault = None
            if opcode not in _KNOWN_OPCODES and opcode not in _USER_OPCODES:
                fault = f"unknown record opcode {opcode:#04x}"
            elif end > size:
                fault = "truncated"
            elif opcode == Opcode.CHUNK:
                if _chunk_head(handle, pos, size) is None:
                    fault = "inconsistent chunk header"
                else:
                    self._chunks.append(_ChunkRef(pos))
            elif opcode in (Opcode.METADATA, Opcode.CHANNEL, Opcode.SCHEMA, Opcode.MESSAGE_INDEX):
                body = handle.read(length)
                try:
                    if opcode == Opcode.METADATA:
                        self._add_metadata(_parse(Metadata, body))
                    elif opcode == Opcode.CHANNEL:
                        channel = _parse(Channel, body)
                        self._channels[channel.id] = channel
                    elif opcode == Opcode.SCHEMA:
                        _parse(Schema, body)
                    elif length < 6 or 6 + struct.unpack_from("<I", body, 2)[0] != length:
                        raise ValueError("message index length does not match its entries")
                except ValueError as error:
                    fault = str(error)
            elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                return  # the data section ends; a summary may follow
            if fault is None:
                pos = end
                continue
            resume = self._resync(handle, pos + 1, size)
            if resume is None:
                if fault == "truncated":
                    self._problem("truncated", pos, f"truncated {self._opcode_name(opcode)} record at offset {pos} "
                                  f"dropped: it needs {length} bytes, the file has {size - pos - 9} more")
                else:
                    self._problem("bad_record", pos, f"bad record at offset {pos} ({fault}); nothing readable after it")
                return
            self._problem("bad_record", pos, f"bad record at offset {pos} ({fault}); resumed at the chunk at offset {resume}")
            self.errors["resync"] += 1
            pos = resume

    @staticmethod
    def _opcode_name(opcode: int) -> str:
        try:
            return Opcode(opcode).name.lower()
        except ValueError:
            return f"opcode {opcode:#04x}"

    def _resync(self, handle, start: int, size: int) -> int | None:
        """Offset of the next well-formed chunk record at or after ``start``, or None."""
        back = _CHUNK_HEAD.size - 4  # from a record's start to its compression-name length field
        block_start = start + back
        overlap = max(len(s) for s in _CHUNK_SIGNATURES) - 1
        while block_start < size:
            handle.seek(block_start)
            block = handle.read(RESYNC_BLOCK + overlap)
            hits = []
            for signature in _CHUNK_SIGNATURES:
                at = block.find(signature)
                while at != -1:
                    hits.append(block_start + at - back)
                    at = block.find(signature, at + 1)
            for candidate in sorted(hits):
                if candidate >= start and _chunk_head(handle, candidate, size) is not None:
                    return candidate
            block_start += RESYNC_BLOCK
        return None

    def _add_metadata(self, record: Metadata) -> None:
        self.metadata.setdefault(record.name, {}).update(record.metadata)

    def _build_devices(self) -> None:
        for device_id, text in self.metadata.get("devices", {}).items():
            entry = _json_value(text)
            if not isinstance(entry, dict) or not isinstance(entry.get("kind"), str):
                self._problem("bad_metadata", 0, f"devices metadata for {device_id!r} unreadable: {text[:80]!r}")
                continue
            options, segment = entry.get("options"), entry.get("segment")
            self.devices[device_id] = DeviceEntry(device_id, entry["kind"], str(entry.get("url") or ""),
                                                  options if isinstance(options, dict) else {},
                                                  segment if isinstance(segment, str) else None)
            channels = entry.get("channels")
            if isinstance(channels, dict):
                self._device_channels[device_id] = {k: v for k, v in channels.items() if isinstance(v, int)}
        for channel in list(self._channels.values()):
            self._learn_channel(channel)

    def _learn_channel(self, channel: Channel) -> None:
        self._channels[channel.id] = channel
        parts = channel.topic.split("/")
        if len(parts) != 4 or parts[0] != "" or parts[1] != "devices" or parts[3] not in STREAMS:
            return
        device_id, stream = parts[2], parts[3]
        self._device_channels.setdefault(device_id, {})[stream] = channel.id
        if device_id not in self.devices and "kind" in channel.metadata:
            self.devices[device_id] = DeviceEntry(device_id, channel.metadata["kind"], channel.metadata.get("url", ""))

    # -- messages

    def _chunk_messages(self, handle, ref: _ChunkRef, *, channels_only: bool = False
                        ) -> Iterator[tuple[int, int, int, bytes]]:
        """The messages of one chunk; with ``channels_only`` (at open) none, but its channel records learnt."""
        head = _chunk_head(handle, ref.offset, self._size)
        if head is None:
            self._problem("bad_chunk", ref.offset, f"no well-formed chunk at offset {ref.offset} (index points at garbage)")
            return
        handle.seek(head.data_offset)
        compressed = handle.read(head.data_length)
        try:
            data = _decompress(head.compression, compressed, head.uncompressed_size)
        except (zstandard.ZstdError, RuntimeError, ValueError) as error:  # lz4 raises RuntimeError
            self._problem("chunk_decompress", ref.offset, f"chunk at offset {ref.offset} does not decompress ({error}); skipped")
            return
        if len(data) != head.uncompressed_size or (head.crc and zlib.crc32(data) != head.crc):
            self._problem("chunk_crc", ref.offset, f"chunk at offset {ref.offset} fails its CRC; its messages are skipped")
            return
        pos, end = 0, len(data)
        unpack_head, unpack_message = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
        while pos < end:
            if end - pos < 9:
                self._problem("bad_chunk_record", ref.offset, f"chunk at offset {ref.offset} ends inside a record header")
                return
            opcode, length = unpack_head(data, pos)
            body_at, next_pos = pos + 9, pos + 9 + length
            if next_pos > end:
                self._problem("bad_chunk_record", ref.offset, f"record inside the chunk at offset {ref.offset} runs past it")
                return
            if opcode == Opcode.MESSAGE and not channels_only:
                if length < _MESSAGE_HEAD.size:
                    self._problem("bad_chunk_record", ref.offset, f"short message inside the chunk at offset {ref.offset}")
                else:
                    channel_id, _, log_time, publish_time = unpack_message(data, body_at)
                    yield channel_id, log_time, publish_time, data[body_at + _MESSAGE_HEAD.size:next_pos]
            elif opcode == Opcode.CHANNEL and channels_only:
                try:
                    channel = _parse(Channel, data[body_at:next_pos])
                    self._channels[channel.id] = channel
                except ValueError as error:
                    self._problem("bad_chunk_record", ref.offset, f"channel record in the chunk at offset {ref.offset}: {error}")
            pos = next_pos

    def messages(self, channel_ids: set[int] | None = None) -> Iterator[tuple[int, int, int, bytes]]:
        """(channel id, log time, publish time, data) of every message (on ``channel_ids``) in file order."""
        with open(self.path, "rb") as handle:
            for ref in self._chunks:
                if channel_ids is not None and ref.channels is not None and not ref.channels & channel_ids:
                    continue
                for message in self._chunk_messages(handle, ref):
                    if channel_ids is None or message[0] in channel_ids:
                        yield message

    def channel_topic(self, channel_id: int) -> str | None:
        channel = self._channels.get(channel_id)
        return channel.topic if channel is not None else None

    def _channel(self, device_id: str, stream: str) -> set[int]:
        if device_id not in self.devices:
            raise UsageError(f"no device {device_id!r} in {self.path}; devices: {', '.join(self.devices) or 'none'}")
        channel = self._device_channels.get(device_id, {}).get(stream)
        return set() if channel is None else {channel}

    def raw(self, device_id: str) -> Iterator[RawRecord]:
        for _, log_time, _, data in self.messages(self._channel(device_id, "raw")):
            try:
                peer, payload = decode_raw(data)
            except InputError:
                self.errors["bad_raw"] += 1
                continue
            yield RawRecord(log_time, payload, peer)

    def sample_records(self, device_id: str) -> Iterator[tuple[Sample, int]]:
        """(sample, arrival_ns) of the device, in the order written."""
        kind = self.devices[device_id].kind if device_id in self.devices else ""
        for _, log_time, _, data in self.messages(self._channel(device_id, "samples")):
            try:
                yield decode_sample(data, device_kind=kind, device_id=device_id)
            except InputError as error:
                self.errors["bad_sample"] += 1
                if self.errors["bad_sample"] <= 3:
                    self.problems.append(f"{self.path}: {device_id} sample at session time {log_time} ns undecodable: {error}")

    def samples(self, device_id: str) -> Iterator[Sample]:
        for sample, _ in self.sample_records(device_id):
            yield sample

    def _json(self, device_id: str, stream: str) -> Iterator[dict]:
        """The JSON objects of a channel, each with its log time as "session_time_ns" (when it happened)."""
        for _, log_time, _, data in self.messages(self._channel(device_id, stream)):
            value = _json_value(data)
            if isinstance(value, dict):
                value.setdefault("session_time_ns", log_time)
                yield value
            else:
                self.errors["bad_json"] += 1

    def events(self, device_id: str) -> Iterator[dict]:
        return self._json(device_id, "events")

    def clock_updates(self, device_id: str) -> Iterator[dict]:
        return self._json(device_id, "clock")


def open_session(path: str | Path) -> Session:
    """Open a session file: indexed when it has a usable summary, else recovered by scanning."""
    path = Path(path)
    session = Session(path)
    try:
        with open(path, "rb") as handle:
            magic = handle.read(len(MCAP_MAGIC))
            if magic != MCAP_MAGIC:
                raise InputError(f"{path} is not an MCAP file: offset 0 holds {magic.hex() or 'nothing'}, "
                                 f"not the MCAP magic {MCAP_MAGIC.hex()}")
            session._load(handle)
    except OSError as error:
        raise InputError(f"cannot read {path}: {error.strerror}") from None
    return session



# ---------------------------------------------------------------------------------------------
# Summary and check


def _json_value(text: str | bytes | None) -> Any:
    """The JSON value of ``text``; the text itself where it is not JSON (None stays None)."""
    if text is None:
        return None
    try:
        return json.loads(text)
    except ValueError:  # also bad UTF-8 in bytes (UnicodeDecodeError)
        return text


def _total(value: Any) -> int:
    if isinstance(value, dict):
        return sum(_total(v) for v in value.values())
    return int(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else 0


def _device_counts() -> dict:
    return {"samples": 0, "first": None, "last": None, "raw_chunks": 0, "raw_bytes": 0, "events": Counter(),
            "drops": 0, "gaps": 0, "duplicates": 0, "stale": 0, "clock": None, "first_clocked": None}


def summarize(session: Session) -> dict:
    """What `cli.py inspect` prints: per device counts, rates, times, gaps, drops and clock; metadata.

    Per device: kind, url, segment; samples, rate_hz, first_s / last_s (session times); raw_chunks,
    raw_bytes; events by type, link_events, messages; gaps (counter jumps), duplicates (packets
    dropped as repeats of the last one) and stale (packets dropped as older than the last one),
    drops (entries lost before the writer) with drops_by_reason where the recorder gave reasons:
    from the final "stats" metadata where present, else summed from the events. clock: the final
    clock estimate (else the last clock update), as ingest.clock.ClockEstimate.to_json writes it.

    Beside it, because a device clock may count from anywhere (offset_ns like -1.7e18 ns for a
    board that keeps the date), ingest.clock.describe_device_clock's keys: device_clock_start (the
    device time of the first sample, in words: a date or a span since the device's zero),
    first_sample_offset_ns (that sample's session minus device time), clock_offset_vs_first_ms and
    clock_offset_now_vs_first_ms (the fitted offsets relative to it, in ms: small numbers, where a
    drift or a jump is seen). The first sample is the clock estimate's own first point where it
    records one, else the earliest sample in the file with a device time.
    """
    streams = {}
    for device_id, ids in session._device_channels.items():
        for stream, channel_id in ids.items():
            streams[channel_id] = (device_id, stream)
    per: dict[str, dict] = {d: _device_counts() for d in session.devices}
    start = end = None
    unknown = 0
    for channel_id, log_time, _, data in session.messages():
        where = streams.get(channel_id)
        if where is None:
            unknown += 1
            continue
        device_id, stream = where
        counts = per.get(device_id)
        if counts is None:
            counts = per[device_id] = _device_counts()
        if stream == "samples":
            if len(data) < SAMPLE_HEADER.size:
                session.errors["bad_sample"] += 1
                continue
            header = SAMPLE_HEADER.unpack_from(data)
            device_t, t = header[4], header[5]  # device_time_ns, session_time_ns
            counts["samples"] += 1
            counts["first"] = t if counts["first"] is None else min(counts["first"], t)
            counts["last"] = t if counts["last"] is None else max(counts["last"], t)
            clocked = counts["first_clocked"]
            if device_t != NO_DEVICE_TIME and (clocked is None or t < clocked[1]):
                counts["first_clocked"] = (device_t, t)
        elif stream == "raw":
            counts["raw_chunks"] += 1
            counts["raw_bytes"] += max(len(data) - 1 - (data[0] if data else 0), 0)
        else:
            value = _json_value(data)
            if not isinstance(value, dict):
                session.errors["bad_json"] += 1
                continue
            if stream == "clock":
                counts["clock"] = value
            else:
                kind = str(value.get("type"))
                counts["events"][kind] += 1
                if kind in ("drops", "overflow"):
                    counts["drops"] += _total(value.get("count", 1))
                elif kind in ("gap", "gaps"):
                    counts["gaps"] += _total(value.get("count", 1))
                elif kind in ("duplicate", "stale"):
                    counts["duplicates" if kind == "duplicate" else "stale"] += _total(value.get("count", 1))
        start = log_time if start is None else min(start, log_time)
        end = log_time if end is None else max(end, log_time)
    final_clock = session.metadata.get("clock", {})
    final_stats = session.metadata.get("stats", {})
    devices = {}
    for device_id, counts in per.items():
        entry = session.devices.get(device_id)
        stats = _json_value(final_stats.get(device_id))
        stats = stats if isinstance(stats, dict) else {}
        first, last, n = counts["first"], counts["last"], counts["samples"]
        span = (last - first) / 1e9 if n > 1 else 0.0
        clock = _json_value(final_clock.get(device_id)) if device_id in final_clock else counts["clock"]
        clocked = counts["first_clocked"]
        devices[device_id] = {
            "kind": entry.kind if entry else None, "url": entry.url if entry else None,
            "segment": entry.segment if entry else None,
            "samples": n, "rate_hz": round((n - 1) / span, 3) if span > 0 else None,
            "first_s": None if first is None else first / 1e9, "last_s": None if last is None else last / 1e9,
            "raw_chunks": counts["raw_chunks"], "raw_bytes": counts["raw_bytes"],
            "events": dict(counts["events"]), "link_events": counts["events"].get("link", 0),
            "messages": counts["events"].get("message", 0),
            "gaps": _total(stats["gaps"]) if "gaps" in stats else counts["gaps"],
            "duplicates": _total(stats["duplicates"]) if "duplicates" in stats else counts["duplicates"],
            "stale": _total(stats["stale"]) if "stale" in stats else counts["stale"],
            "drops": _total(stats["drops"]) if "drops" in stats else counts["drops"],
            "clock": clock,
            **describe_device_clock(clock if isinstance(clock, dict) else None,
                                    *((clocked[0], clocked[1] - clocked[0]) if clocked else (None, None))),
        }
        if isinstance(stats.get("drops"), dict):
            devices[device_id]["drops_by_reason"] = stats["drops"]
    if unknown:
        session.errors["unknown_channel"] += unknown
    return {
        "path": str(session.path),
        "recovered": session.recovered,
        "start_s": None if start is None else start / 1e9,
        "end_s": None if end is None else end / 1e9,
        "duration_s": 0.0 if start is None else (end - start) / 1e9,
        "devices": devices,
        "metadata": {name: {k: _json_value(v) for k, v in values.items()} for name, values in session.metadata.items()},
        "errors": dict(session.errors),
        "problems": list(session.problems),
    }


def check_session(path: str | Path) -> list[str]:
    """Every problem found in the file: unreadable, truncated, no footer, damaged chunks, messages out
    of log-time order per channel, undecodable messages, statistics that disagree. Empty = sound."""
    try:
        session = open_session(path)
    except InputError as error:
        return [str(error)]
    streams = {}
    kinds = {}
    for device_id, ids in session._device_channels.items():
        for stream, channel_id in ids.items():
            streams[channel_id] = (device_id, stream)
        kinds[device_id] = session.devices[device_id].kind if device_id in session.devices else ""
    last: dict[int, int] = {}
    disorder: Counter = Counter()
    bad: Counter = Counter()
    counted: Counter = Counter()
    for channel_id, log_time, _, data in session.messages():
        counted[channel_id] += 1
        if log_time < last.get(channel_id, 0):
            disorder[channel_id] += 1
        last[channel_id] = max(log_time, last.get(channel_id, 0))
        device_id, stream = streams.get(channel_id, (None, None))
        try:
            if stream == "samples":
                decode_sample(data, device_kind=kinds[device_id], device_id=device_id)
            elif stream == "raw":
                decode_raw(data)
            elif stream in ("events", "clock"):
                if not isinstance(_json_value(data), dict):
                    bad[(stream, channel_id)] += 1
            else:
                bad[("unknown channel", channel_id)] += 1
        except (InputError, ValueError):
            bad[(stream, channel_id)] += 1
    problems = list(session.problems)
    for channel_id, n in sorted(disorder.items()):
        problems.append(f"{session.path}: {session.channel_topic(channel_id)}: {n} messages out of log-time order")
    for (what, channel_id), n in sorted(bad.items(), key=str):
        problems.append(f"{session.path}: {session.channel_topic(channel_id) or f'channel {channel_id}'}: "
                        f"{n} undecodable {what} messages")
    if session.statistics is not None:
        for channel_id, expected in sorted(session.statistics.channel_message_counts.items()):
            if counted[channel_id] != expected:
                problems.append(f"{session.path}: {session.channel_topic(channel_id)}: statistics count {expected} "
                                f"messages, {counted[channel_id]} were read")
    return problems


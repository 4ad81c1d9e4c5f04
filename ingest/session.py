"""Session files: several devices on one clock in one crash-safe MCAP file; writing, recovery, summary.

Session clock
    Integer nanoseconds since the session start on the host's ``time.monotonic_ns()``. Every MCAP
    ``log_time`` / ``publish_time`` in the file is on this clock (u64; a sample mapped to before the
    start has log_time 0 and keeps its true, signed time in its payload).

File layout (MCAP, written with the ``mcap`` library, zstd chunks, profile "couch")
    Schemas (one record each):
        "couch.Raw"            encoding "couch-raw-v1"     data: RAW_SCHEMA_TEXT (the layout below)
        "couch.Sample"         encoding "couch-sample-v1"  data: SAMPLE_SCHEMA_TEXT (the layout below)
        "couch.Event"          encoding "jsonschema"       data: EVENT_SCHEMA
        "couch.ClockEstimate"  encoding "jsonschema"       data: CLOCK_SCHEMA
    Per device id D (no "/" in D), four channels:
        "/devices/D/raw"      message encoding "couch-raw-v1"; channel metadata kind, url, framing.
                              One message per transport read (serial), datagram (UDP) or report (HID),
                              log_time = publish_time = arrival. Message = u8 peer length P, P bytes
                              of peer address in UTF-8 ("host:port"; P = 0: no peer), then the bytes
                              exactly as they arrived.
        "/devices/D/samples"  message encoding "couch-sample-v1"; log_time = the sample's session time,
                              publish_time = its arrival. Layout: SAMPLE_SCHEMA_TEXT below.
        "/devices/D/events"   message encoding "json": one JSON object with a "type" key:
                              "link" (link_event_json: a transport went away / came back / fell
                              silent), "message" (device_message_json: metadata, acks, incomplete
                              samples), "drops" {"count": n, "reason": "..."} (samples or data lost
                              before the writer, e.g. a full queue), "gap" {"count": n, "total": n}
                              (a device counter jumped), "duplicate" / "stale" {"count", "total"}
                              (packets the decoder dropped: a repeat of the last one, or one older
                              than it), "clock_jump"; other types may be added and are kept.
        "/devices/D/clock"    message encoding "json": the device clock estimate as ingest.clock
                              produces it ({"offset_ns", "drift_ppm", ...}), about once a second.
    Metadata records (map<str, str>; structured values are JSON strings). Records of the same name
    merge in file order, later keys winning, so that a killed recorder leaves what it knew:
        "session"     format, format_version, library, started_utc, host (written at open), and what
                      the recorder adds: tool, subject, ...
        "devices"     one key per device id -> {"kind", "url", "options", "segment", "channels":
                      {"raw": id, "samples": id, "events": id, "clock": id}} (written by add_device,
                      so a file whose first chunk is lost still knows its channels)
        "subject", "calibration", "chair", "user" (free --meta k=v pairs): as the recorder gives them
        "clock" (at finish): device id -> final clock estimate JSON
        "stats" (at finish): device id -> {"samples", "raw_chunks", "raw_bytes", "events",
                      "clock_updates"} counted by the writer, merged with the recorder's (drops,
                      gaps, duplicates, stale, decode_errors ...)

Durability
    Chunks are closed, written and fsync()ed at least every ``flush_interval_s`` (default 0.5 s) of
    session time and whenever they reach ``chunk_size``. A file whose writer was killed has no
    summary or footer: ``open_session`` then scans the data section record by record, drops a
    truncated last record (reported), skips a chunk whose CRC or compression fails (counted,
    reported) and resynchronises on the next chunk after a damaged record header. A write that
    fails (disk full) raises SessionWriteError; the file is cut back to its last complete record.
"""
from __future__ import annotations

import errno as errno_names
import json
import os
import platform
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Self

from mcap.exceptions import UnsupportedCompressionError
from mcap.writer import LIBRARY_IDENTIFIER, Writer

from core.errors import SessionWriteError, UsageError
from core.samples import Sample
from core.version import tool_version
from ingest.session_format import (
    _COMPRESSION,
    CLOCK_SCHEMA,
    EVENT_SCHEMA,
    FORMAT,
    FORMAT_VERSION,
    PROFILE,
    RAW_ENCODING,
    RAW_SCHEMA_TEXT,
    SAMPLE_ENCODING,
    SAMPLE_SCHEMA_TEXT,
    _dumps,
    encode_raw,
    encode_sample,
    jsonable,
)

# ---------------------------------------------------------------------------------------------
# Writing


class _SessionFile:
    """The file under the MCAP writer: unbuffered writes that complete or raise, each ending on a
    record boundary, so a failed write is cut back and the file ends on a whole record."""

    _os_write = staticmethod(os.write)  # seams for fault injection in tests (a full disk)
    _os_fsync = staticmethod(os.fsync)

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_BINARY", 0), 0o644)
        self.offset = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        start = self.offset
        try:
            while view:
                written = self._os_write(self.fd, view)
                view = view[written:]
                self.offset += written
        except OSError:
            try:  # cutting back needs no space; if even that fails the reader drops the partial record
                os.ftruncate(self.fd, start)
                self.offset = start
            except OSError:
                pass
            raise
        return len(data)

    def tell(self) -> int:
        return self.offset

    def flush(self) -> None:
        """Nothing buffered here; durability is sync()."""

    def sync(self) -> None:
        self._os_fsync(self.fd)

    def close(self) -> None:
        if self.fd >= 0:
            fd, self.fd = self.fd, -1
            os.close(fd)


@dataclass
class _DeviceChannels:
    kind: str
    raw: int
    samples: int
    events: int
    clock: int
    counts: Counter = field(default_factory=Counter)


class SessionWriter:
    """Writes one session file: start (open), register devices, add messages, finish.

    Every write calls flush_if_due with its own session time; the recorder also calls it when idle
    so the last data before a pause is flushed in time. Not thread-safe: one writer thread."""

    def __init__(self, path: str | Path, *, flush_interval_s: float = 0.5, chunk_size: int = 1 << 20,
                 compression: str = "zstd") -> None:
        if not flush_interval_s >= 0:
            raise UsageError(f"flush_interval_s must be >= 0, got {flush_interval_s}")
        if chunk_size <= 0:
            raise UsageError(f"chunk_size must be positive, got {chunk_size}")
        if compression not in _COMPRESSION:
            raise UsageError(f"compression must be one of zstd, lz4, none; got {compression!r}")
        self.path = Path(path)
        self._interval_ns = int(flush_interval_s * 1e9)
        self._devices: dict[str, _DeviceChannels] = {}
        self._failure: SessionWriteError | None = None
        self._finished = False
        self._last_flush_ns = 0
        self._latest_ns = 0
        self._durable = (0, 0)  # (bytes, session time) at the last fsync
        try:
            self._file = _SessionFile(self.path)
        except OSError as error:
            raise SessionWriteError(f"cannot create session file {self.path}: {error.strerror}") from None
        try:
            self._mcap = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        except UnsupportedCompressionError as error:  # lz4 is an optional package of the mcap library
            self._file.close()
            raise UsageError(f"cannot write {compression} chunks: {error}") from None
        try:
            self._guarded(self._mcap.start, PROFILE, f"couch-mocap/{tool_version()}; {LIBRARY_IDENTIFIER}")
        except SessionWriteError:
            self._file.close()
            raise
        self._schemas = {
            "raw": self._mcap.register_schema("couch.Raw", RAW_ENCODING, RAW_SCHEMA_TEXT.encode()),
            "samples": self._mcap.register_schema("couch.Sample", SAMPLE_ENCODING, SAMPLE_SCHEMA_TEXT.encode()),
            "events": self._mcap.register_schema("couch.Event", "jsonschema", json.dumps(EVENT_SCHEMA).encode()),
            "clock": self._mcap.register_schema("couch.ClockEstimate", "jsonschema", json.dumps(CLOCK_SCHEMA).encode()),
        }
        self.add_metadata("session", {
            "format": FORMAT, "format_version": str(FORMAT_VERSION), "library": LIBRARY_IDENTIFIER,
            "tool_version": tool_version(), "host": platform.node(),
            "started_utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
            "clock": "ns since the session start on the host's monotonic clock"})
        self._sync()

    # -- failure handling

    def _fail(self, error: OSError) -> SessionWriteError:
        reason = error.strerror or str(error)
        if error.errno == errno_names.ENOSPC:
            reason += " (the disk is full)"
        durable_bytes, durable_ns = self._durable
        self._failure = SessionWriteError(
            f"cannot write session file {self.path}: {reason}; recording stopped. The file keeps what "
            f"was flushed before ({durable_bytes} bytes, session time up to {durable_ns / 1e9:.3f} s) "
            f"and opens with `cli.py inspect`")
        return self._failure

    def _guarded(self, call, *args):
        if self._failure is not None:
            raise self._failure
        if self._finished:
            raise UsageError(f"session {self.path} is already finished")
        try:
            return call(*args)
        except OSError as error:
            raise self._fail(error) from error

    def _sync(self) -> None:
        try:
            self._file.sync()
        except OSError as error:
            raise self._fail(error) from error
        self._durable = (self._file.offset, self._latest_ns)

    def _channels(self, device_id: str) -> _DeviceChannels:
        try:
            return self._devices[device_id]
        except KeyError:
            raise UsageError(f"no device {device_id!r} in this session; added: {', '.join(self._devices) or 'none'}") from None

    # -- the API

    def add_device(self, device_id: str, kind: str, *, url: str = "", options: dict | None = None,
                   segment: str | None = None) -> None:
        """Register the device's four channels and its "devices" metadata entry."""
        from devices.registry import get_kind

        if not device_id or "/" in device_id or device_id.strip() != device_id:
            raise UsageError(f"device id {device_id!r} must be non-empty, without '/' or surrounding spaces")
        if device_id in self._devices:
            raise UsageError(f"device {device_id!r} is already in this session")
        framing = get_kind(kind).codec().Decoder.FRAMING
        topic = f"/devices/{device_id}"
        ids = {}
        for stream, encoding, meta in (
                ("raw", RAW_ENCODING, {"kind": kind, "url": url, "framing": framing}),
                ("samples", SAMPLE_ENCODING, {"kind": kind}),
                ("events", "json", {"kind": kind}),
                ("clock", "json", {"kind": kind})):
            ids[stream] = self._guarded(self._mcap.register_channel, f"{topic}/{stream}", encoding,
                                        self._schemas[stream], {"device_id": device_id, **meta})
        self._devices[device_id] = _DeviceChannels(kind, **ids)
        entry = {"kind": kind, "url": url, "options": jsonable(options or {}), "segment": segment, "channels": ids}
        self.add_metadata("devices", {device_id: json.dumps(entry)})

    def write_raw(self, device_id: str, session_time_ns: int, data: bytes, peer: str | None = None) -> None:
        channels = self._channels(device_id)
        if session_time_ns < 0:
            raise UsageError(f"session time {session_time_ns} ns is before the session start")
        counts = channels.counts
        self._guarded(self._mcap.add_message, channels.raw, session_time_ns, encode_raw(data, peer),
                      session_time_ns, counts["raw_chunks"] & 0xFFFFFFFF)
        counts["raw_chunks"] += 1
        counts["raw_bytes"] += len(data)
        self.flush_if_due(session_time_ns)

    def write_sample(self, device_id: str, sample: Sample, arrival_ns: int) -> None:
        channels = self._channels(device_id)
        data = encode_sample(sample, arrival_ns)  # UsageError without a session time
        counts = channels.counts
        self._guarded(self._mcap.add_message, channels.samples, max(sample.session_time_ns, 0), data,
                      max(arrival_ns, 0), counts["samples"] & 0xFFFFFFFF)
        counts["samples"] += 1
        self.flush_if_due(arrival_ns)

    def write_event(self, device_id: str, session_time_ns: int, event: dict) -> None:
        channels = self._channels(device_id)
        if not isinstance(event.get("type"), str):
            raise UsageError(f"an event needs a string 'type', got {event!r:.80}")
        self._write_json(channels.events, channels.counts, "events", session_time_ns, event)

    def write_clock(self, device_id: str, session_time_ns: int, estimate: dict) -> None:
        channels = self._channels(device_id)
        self._write_json(channels.clock, channels.counts, "clock_updates", session_time_ns, estimate)

    def _write_json(self, channel: int, counts: Counter, key: str, session_time_ns: int, value: dict) -> None:
        if session_time_ns < 0:
            raise UsageError(f"session time {session_time_ns} ns is before the session start")
        self._guarded(self._mcap.add_message, channel, session_time_ns, _dumps(value), session_time_ns,
                      counts[key] & 0xFFFFFFFF)
        counts[key] += 1
        self.flush_if_due(session_time_ns)

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """A metadata record, written at once (outside chunks); same-name records merge on reading."""
        bad = [k for k, v in values.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise UsageError(f"metadata {name!r} values must be strings (JSON for structured ones): {bad[:3]}")
        self._guarded(self._mcap.add_metadata, name, dict(values))

    def flush_if_due(self, now_ns: int) -> bool:
        """Flush when ``flush_interval_s`` of session time passed since the last flush."""
        self._latest_ns = max(self._latest_ns, now_ns)
        if now_ns - self._last_flush_ns < self._interval_ns:
            return False
        self.flush()
        self._last_flush_ns = now_ns
        return True

    def flush(self) -> None:
        """Close and write the open chunk, then fsync the file."""
        self._guarded(self._mcap.flush)
        self._sync()

    def _final_stats(self, given: Mapping[str, str] | None) -> dict[str, str]:
        stats = {}
        for device_id, channels in self._devices.items():
            counts = {k: channels.counts[k] for k in ("samples", "raw_chunks", "raw_bytes", "events", "clock_updates")}
            extra = (given or {}).get(device_id)
            if extra is not None:
                try:
                    parsed = json.loads(extra)
                except ValueError:
                    raise UsageError(f"stats for {device_id!r} must be a JSON object string") from None
                counts.update(parsed if isinstance(parsed, dict) else {"recorder": parsed})
            stats[device_id] = json.dumps(jsonable(counts))
        for key, value in (given or {}).items():
            stats.setdefault(key, value)
        return stats

    def finish(self, *, final_metadata: Mapping[str, Mapping[str, str]] | None = None) -> None:
        """Write the final metadata ("stats" merged with the writer's own counts), the summary and
        the footer; close the file. After a write failure it only closes the file (the error was raised)."""
        if self._finished:
            return
        try:
            if self._failure is None:
                final = dict(final_metadata or {})
                self.add_metadata("stats", self._final_stats(final.pop("stats", None)))
                for name, values in final.items():
                    self.add_metadata(name, values)
                self._guarded(self._mcap.finish)
                self._sync()
        finally:
            self._finished = True
            self._file.close()

    @property
    def bytes_written(self) -> int:
        return self._file.offset

    @property
    def failed(self) -> SessionWriteError | None:
        return self._failure

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.finish()


# The session API in one place: the format's pure functions and the reader, next to the writer.
from ingest.session_format import (  # noqa: E402
    MCAP_MAGIC,
    SAMPLE_HEADER,
    decode_raw,
    decode_sample,
    device_message_json,
    link_event_json,
)
from ingest.session_reader import DeviceEntry, RawRecord, Session, check_session, open_session, summarize  # noqa: E402

__all__ = [
    "SessionWriter", "Session", "DeviceEntry", "RawRecord", "open_session", "summarize", "check_session",
    "encode_sample", "decode_sample", "encode_raw", "decode_raw", "device_message_json", "link_event_json",
    "jsonable", "MCAP_MAGIC", "SAMPLE_HEADER",
]

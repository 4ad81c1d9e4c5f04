"""The live recording pipeline: several devices on one session clock, into one SessionWriter.

Threads and queues::

    device A: DeviceDriver.step() loop --put_nowait--> bounded queue A --+
    device B: DeviceDriver.step() loop --put_nowait--> bounded queue B --+--> writer thread --> SessionWriter
                                                                         |         |
                                                                         |         +--> preview queue (drops oldest)

- One reader thread per device runs its DeviceDriver (devices/driver.py). The driver's callbacks
  only append to that device's bounded queue: a reader never waits for the writer. When a queue is
  full the entry is dropped and counted per device and kind of entry; the writer thread writes the
  count as a "drops" event, so an overflow is never silent. Link events (rare, and the record of a
  device dropping out) may exceed the bound by EVENT_HEADROOM.
- One writer thread owns the SessionWriter and the session clock: session time is
  time.monotonic_ns() minus ``session_start_ns`` (taken at start()). For each raw chunk it writes
  the bytes at their arrival time; for each Sample it places the device time on the session clock
  with that device's ClockEstimator (ingest/clock.py) and writes it; DeviceMessages and link events
  go to the events channel. Every ``status_interval_s`` it writes each device's clock estimate,
  and "gap" / "duplicate" / "stale" / "drops" / "clock_jump" events (with "count" and "total")
  when those counts grew: "duplicate" and "stale" count the packets the decoder dropped because
  they repeated the last one or were older than it (devices.base.SequenceTracker), so a dropped
  repeat is on record beside the gaps.
  It calls writer.flush_if_due() on every round, so chunks reach the disk within the writer's
  flush interval even while devices are quiet.
- Session times of one device never go backwards: a correction of the clock fit that would place
  a sample before the previous one places it at the previous one's time instead (the file's
  channels stay in time order, which `inspect --check` verifies).
- The preview queue (``Recorder.preview``) receives every written sample and link event (a live view
  shows a device dropping out); it is bounded and drops
  its oldest entry when a consumer is slow, counting what it dropped: a preview never stalls the
  writer or the devices.
- A SessionWriteError (disk full, I/O error) ends the recording cleanly: the readers stop, the
  message is kept in RecordingStats.failure, and the file keeps everything flushed before.

Device specs (``parse_device_spec``) are ``KIND@URL[#NAME]``: KIND one of devices.registry.KINDS,
URL a transport URL (devices/transports.py). Query options the transport does not know are
decoder options of the kind (``xsens-mvn@udp://:9763?position_unit=m``), except ``segment=NAME``
(the body segment the device is strapped to, stored in the session's device metadata). ``#NAME``
names the device in the session (letters, digits, ``_ . -``); without it the name is the kind and
the spec's index, e.g. ``xsens-mvn-0``.
"""
from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Mapping, Sequence
from urllib.parse import parse_qsl, urlencode, urlsplit

from core.errors import SessionWriteError, UsageError
from core.samples import LinkEvent, Sample
from devices.driver import SCHEME_FOR_TRANSPORT, STEP_TIMEOUT_S, DeviceDriver
from devices.registry import get_kind
from devices.transports import SCHEME_OPTIONS, open_transport, parse_url
from ingest.clock import ClockEstimator, ClockSettings
from ingest.session import device_message_json, link_event_json

log = logging.getLogger("ingest.recorder")

NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")  # a device name is one MCAP topic level
SPEC_OPTIONS = ("segment",)  # query options the recorder takes for itself (not the transport's or decoder's)
EVENT_HEADROOM = 1000  # link events admitted beyond a full queue: a flapping cable at 0.5 s retries for minutes
WRITER_WAIT_S = 0.05  # longest the writer thread sleeps without data: bounds flush and stop latency
RUN_POLL_S = 0.05  # run(): how often the calling thread looks for a write failure
JOIN_TIMEOUT_S = 5.0  # a reader's step ends within STEP_TIMEOUT_S; this only guards against a hung transport

RAW, ITEM, EVENT = 0, 1, 2  # queue entry tags: (tag, payload, peer, arrival monotonic ns)


# --- device specs ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DeviceSpec:
    """One device to record: its kind, transport URL, name in the session and decoder options."""

    kind: str
    url: str
    device_id: str
    options: dict = field(default_factory=dict)
    segment: str | None = None


def _option_value(text: str) -> Any:
    """A decoder option from a URL query: int, float, true/false, else the text itself."""
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return text


def parse_device_spec(text: str, *, index: int = 0) -> DeviceSpec:
    """``KIND@URL[#NAME]`` -> DeviceSpec (see the module docstring); UsageError naming what is wrong."""
    kind_name, at, rest = text.partition("@")
    if not at or not kind_name or not rest:
        raise UsageError(f"device spec {text!r} is not KIND@URL, e.g. xsens-mvn@udp://0.0.0.0:9763")
    kind = get_kind(kind_name)  # unknown kinds: UsageError naming the known ones
    url, hash_, name = rest.partition("#")
    if hash_ and not NAME_PATTERN.match(name):
        raise UsageError(f"device name {name!r} in {text!r}: use letters, digits, '_', '.' and '-'")
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme not in SCHEME_OPTIONS:
        parse_url(url)  # raises the transport layer's message for an unknown scheme
    if scheme not in SCHEME_FOR_TRANSPORT[kind.transport]:
        raise UsageError(f"{kind.name} is a {kind.transport} device; {url!r} is a {scheme}:// URL")
    try:
        pairs = parse_qsl(parts.query, keep_blank_values=True, strict_parsing=bool(parts.query))
    except ValueError:
        raise UsageError(f"malformed options {parts.query!r} in {text!r}") from None
    transport_pairs, options, segment = [], {}, None
    for key, value in pairs:
        if key in SCHEME_OPTIONS[scheme]:
            transport_pairs.append((key, value))
        elif key == "segment":
            segment = value
        elif key == "device_id":
            raise UsageError(f"{text!r}: name the device with #NAME, not device_id=")
        else:
            options[key] = _option_value(value)
    base = url.partition("?")[0]
    url = base + ("?" + urlencode(transport_pairs) if transport_pairs else "")
    open_transport(url, do_open=False)  # bad targets and option values fail here, with the transport's message
    try:
        kind.decoder(**options)  # unknown or out-of-range decoder options fail now, not in a thread
    except TypeError as exc:
        raise UsageError(f"{text!r}: {kind.name} has no such option ({exc})") from None
    return DeviceSpec(kind.name, url, name if hash_ else f"{kind.name}-{index}", options, segment)


def parse_device_specs(texts: Sequence[str]) -> list[DeviceSpec]:
    """Several specs, unnamed ones numbered per kind (xbus-0, xbus-1, ...); duplicate names refused."""
    per_kind: Counter = Counter()
    specs = []
    for text in texts:
        kind = text.partition("@")[0]
        specs.append(parse_device_spec(text, index=per_kind[kind]))
        per_kind[kind] += 1
    _check_unique(specs)
    return specs


def _check_unique(specs: Sequence[DeviceSpec]) -> None:
    names = [spec.device_id for spec in specs]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise UsageError(f"two devices share the name {', '.join(repeated)}: name them with #NAME")


# --- bounded queues -------------------------------------------------------------------------------


class BoundedQueue:
    """A reader-to-writer queue that never blocks the reader: put() refuses when full.

    The writer takes everything at once with take_all() (one lock round per batch, not per entry).
    """

    def __init__(self, capacity: int, wake: threading.Event) -> None:
        if capacity < 1:
            raise UsageError(f"queue_size must be at least 1, got {capacity}")
        self.capacity = capacity
        self._items: deque = deque()
        self._lock = threading.Lock()
        self._wake = wake
        self.peak = 0

    def put(self, entry: tuple, *, headroom: int = 0) -> bool:
        with self._lock:
            size = len(self._items)
            if size >= self.capacity + headroom:
                return False
            self._items.append(entry)
            if size >= self.peak:
                self.peak = size + 1
        self._wake.set()
        return True

    def take_all(self) -> deque:
        with self._lock:
            items, self._items = self._items, deque()
        return items

    def __len__(self) -> int:
        return len(self._items)


class PreviewQueue:
    """Latest samples for a live view: bounded, drops the OLDEST when full (counted), never blocks."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise UsageError(f"preview_queue_size must be at least 1, got {capacity}")
        self.capacity = capacity
        self._items: deque[tuple[str, Sample]] = deque()
        self._ready = threading.Condition(threading.Lock())
        self.dropped: Counter = Counter()  # by device id

    def put(self, device_id: str, sample: Sample) -> None:
        with self._ready:
            if len(self._items) >= self.capacity:
                old_id, _ = self._items.popleft()
                self.dropped[old_id] += 1
            self._items.append((device_id, sample))
            self._ready.notify()

    def get(self, timeout_s: float | None = None) -> tuple[str, Sample] | None:
        """The oldest queued (device id, sample), waiting up to ``timeout_s``; None on time-out."""
        with self._ready:
            if not self._items and not self._ready.wait_for(lambda: bool(self._items), timeout_s):
                return None
            return self._items.popleft()

    def drain(self) -> list[tuple[str, Sample]]:
        with self._ready:
            items = list(self._items)
            self._items.clear()
        return items

    def __len__(self) -> int:
        return len(self._items)


# --- statistics -----------------------------------------------------------------------------------


@dataclass
class DeviceStats:
    """What one device delivered: counts written to the file, and what was lost and why."""

    kind: str
    url: str
    raw_chunks: int = 0
    raw_bytes: int = 0
    samples: int = 0
    messages: int = 0
    link_events: int = 0
    drops: dict = field(default_factory=dict)  # reason -> entries lost ("queue_full")
    dropped: dict = field(default_factory=dict)  # entry kind ("raw", "sample", "message") -> lost
    preview_drops: int = 0
    gaps: int = 0
    duplicates: int = 0  # packets that repeated the last one's counter: dropped, the sample was already written
    stale: int = 0  # packets older than the last one emitted (reordered, corrupted counter): dropped
    decode_errors: dict = field(default_factory=dict)
    queue_peak: int = 0
    clock: dict | None = None


@dataclass
class RecordingStats:
    """The outcome of a recording: per-device counts, the writer's load, and a failure if one ended it."""

    duration_s: float
    devices: dict[str, dict]
    bytes_written: int
    writer_busy_s: float  # time the writer thread spent writing (the rest it waited for data)
    failure: str | None = None

    def to_json(self) -> dict:
        return asdict(self)


class _Device:
    """One device's reader side (driver, queue, drop counts) and writer side (clock, counts)."""

    def __init__(self, spec: DeviceSpec, queue: BoundedQueue, clock: ClockEstimator) -> None:
        self.spec = spec
        self.queue = queue
        self.clock = clock
        self.stats = DeviceStats(spec.kind, spec.url)
        self.arrival_ns = 0  # arrival of the chunk the items being delivered came from (reader thread)
        # reader-thread counters, read by the writer thread (ints: a read sees the old or the new value)
        self.drops: Counter = Counter()
        self.dropped: Counter = Counter()
        self.gaps_seen = 0
        self.duplicates_seen = 0
        self.stale_seen = 0
        self.errors_seen: dict = {}
        # writer-thread state
        self.drops_written = 0
        self.gaps_written = 0
        self.duplicates_written = 0
        self.stale_written = 0
        self.last_session_ns = -(1 << 62)
        self.clock_points_written = -1
        self.jumps_written = 0
        self.driver: DeviceDriver | None = None
        self.thread: threading.Thread | None = None

    def put(self, entry: tuple, what: str) -> None:
        if not self.queue.put(entry, headroom=EVENT_HEADROOM if entry[0] == EVENT else 0):
            self.drops["queue_full"] += 1
            self.dropped[what] += 1


# --- the recorder ---------------------------------------------------------------------------------


def _peer_text(peer: Any) -> str | None:
    if peer is None:
        return None
    if isinstance(peer, tuple) and len(peer) >= 2:
        return f"{peer[0]}:{peer[1]}"
    return str(peer)


class Recorder:
    """Records ``devices`` into ``writer`` (an ingest.session.SessionWriter): start(), stop(), or run().

    Options (keyword-only): queue_size (entries per device queue), preview_queue_size,
    clock_settings (ClockSettings for every device), status_interval_s (clock updates, gap/drop
    events and status lines), finish_writer (stop() finishes the writer with the final "clock" and
    "stats" metadata; False leaves that to the caller, see final_metadata()), driver_options
    (passed to every DeviceDriver: reconnect_interval_s, silence_timeout_s).
    """

    def __init__(self, devices: Sequence[DeviceSpec], writer: Any, *, queue_size: int = 10000,
                 preview_queue_size: int = 256, clock_settings: ClockSettings | None = None,
                 status_interval_s: float = 1.0, finish_writer: bool = True,
                 driver_options: Mapping[str, Any] | None = None) -> None:
        if not devices:
            raise UsageError("nothing to record: give at least one device")
        _check_unique(devices)
        if not status_interval_s > 0:
            raise UsageError(f"status_interval_s must be positive, got {status_interval_s}")
        self.writer = writer
        self.status_interval_s = status_interval_s
        self.finish_writer = finish_writer
        self.preview = PreviewQueue(preview_queue_size)
        self._wake = threading.Event()
        self._stop_readers = threading.Event()
        self._stop_writer = threading.Event()
        self._lock = threading.Lock()
        self.devices: dict[str, _Device] = {}
        for spec in devices:
            device = _Device(spec, BoundedQueue(queue_size, self._wake), ClockEstimator(clock_settings))
            device.driver = self._driver(device, dict(driver_options or {}))  # bad URLs fail here
            self.devices[spec.device_id] = device
        self.session_start_ns: int | None = None
        self.failure: str | None = None
        self.writer_busy_ns = 0
        self._writer_thread: threading.Thread | None = None
        self._started = self._stopped = False
        self._stopped_at_ns: int | None = None
        self._last_status_ns = 0

    # --- life cycle -----------------------------------------------------------------------------

    def start(self) -> None:
        """Register the devices with the writer, take the session start, start the threads."""
        with self._lock:
            if self._started:
                raise UsageError("recorder already started")
            self._started = True
        for device in self.devices.values():
            spec = device.spec
            self.writer.add_device(spec.device_id, spec.kind, url=spec.url, options=dict(spec.options),
                                   segment=spec.segment)
        self.session_start_ns = time.monotonic_ns()
        self._writer_thread = threading.Thread(target=self._write_loop, name="session-writer", daemon=True)
        self._writer_thread.start()
        for device in self.devices.values():
            device.thread = threading.Thread(target=self._read_loop, args=(device,), daemon=True,
                                             name=f"reader-{device.spec.device_id}")
            device.thread.start()

    def stop(self) -> RecordingStats:
        """Stop the devices, write what they delivered, the final clock estimates and counts; finish
        the writer (unless finish_writer is False). Safe to call twice."""
        if not self._started:
            raise UsageError("recorder not started")
        with self._lock:
            already, self._stopped = self._stopped, True
        if not already:
            self._stop_readers.set()
            for device in self.devices.values():
                if device.thread is not None:
                    device.thread.join(JOIN_TIMEOUT_S)
            self._stop_writer.set()
            self._wake.set()
            if self._writer_thread is not None:
                self._writer_thread.join()
            self._stopped_at_ns = time.monotonic_ns()
            if self.finish_writer:
                try:
                    self.writer.finish(final_metadata=self.final_metadata())
                except SessionWriteError as exc:
                    self.failure = self.failure or str(exc)
                    log.error("%s", exc)
        return self.recording_stats()

    def run(self, duration_s: float | None, stop_event: threading.Event, *,
            on_status: Callable[[str], None] | None = None) -> RecordingStats:
        """start(), record until ``duration_s`` passed (None: no limit), ``stop_event`` is set or a
        write failed, then stop(). ``on_status`` gets a one-line summary every status_interval_s."""
        if duration_s is not None and duration_s < 0:
            raise UsageError(f"duration must be >= 0 seconds, got {duration_s}")
        self.start()
        assert self.session_start_ns is not None
        end_ns = None if duration_s is None else self.session_start_ns + int(duration_s * 1e9)
        next_status = self.session_start_ns + int(self.status_interval_s * 1e9)
        try:
            while not stop_event.is_set() and self.failure is None:
                now = time.monotonic_ns()
                if end_ns is not None and now >= end_ns:
                    break
                if now >= next_status:
                    next_status += int(self.status_interval_s * 1e9)
                    if on_status is not None:
                        on_status(self.status_line())
                wake = min(next_status, end_ns) if end_ns is not None else next_status
                # a write failure is noticed within RUN_POLL_S, not at the next status line
                stop_event.wait(max(0.0, min(RUN_POLL_S, (wake - now) / 1e9)))
        finally:
            stats = self.stop()
        return stats

    # --- reporting ------------------------------------------------------------------------------

    def stats(self) -> dict[str, dict]:
        """Per device, JSON-ready: counts written, drops by reason, gaps, duplicates, stale packets,
        decode errors, clock estimate."""
        out = {}
        for device_id, device in self.devices.items():
            stats = device.stats
            stats.drops = dict(device.drops)
            stats.dropped = dict(device.dropped)
            stats.preview_drops = self.preview.dropped.get(device_id, 0)
            stats.gaps = device.gaps_seen
            stats.duplicates = device.duplicates_seen
            stats.stale = device.stale_seen
            stats.decode_errors = dict(device.errors_seen)
            stats.queue_peak = device.queue.peak
            estimate = device.clock.estimate()
            stats.clock = None if estimate is None else estimate.to_json()
            out[device_id] = asdict(stats)
        return out

    def drop_counts(self) -> dict[str, dict[str, int]]:
        """Per device, entries lost so far by where: "queue_full" (the device queue, before the file) and
        "preview" (the preview queue; the file has them). Safe to call from any thread while recording."""
        out = {}
        for device_id, device in self.devices.items():
            # one dict look-up is atomic under the GIL; iterating a Counter a reader thread grows is not
            out[device_id] = {"queue_full": int(device.drops.get("queue_full", 0)), "preview": self.preview.dropped.get(device_id, 0)}
        return out

    def recording_stats(self) -> RecordingStats:
        start = self.session_start_ns or time.monotonic_ns()
        end = self._stopped_at_ns or time.monotonic_ns()
        return RecordingStats(
            duration_s=(end - start) / 1e9,
            devices=self.stats(),
            bytes_written=int(getattr(self.writer, "bytes_written", 0)),
            writer_busy_s=self.writer_busy_ns / 1e9,
            failure=self.failure,
        )

    def final_metadata(self) -> dict[str, dict[str, str]]:
        """The "clock" and "stats" metadata records: one JSON string per device id."""
        stats = self.stats()
        return {
            "clock": {device_id: json.dumps(s["clock"]) for device_id, s in stats.items()},
            "stats": {device_id: json.dumps({k: v for k, v in s.items() if k != "clock"}) for device_id, s in stats.items()},
        }

    def status_line(self) -> str:
        now = time.monotonic_ns()
        elapsed = (now - (self.session_start_ns or now)) / 1e9
        parts = [f"{elapsed:7.1f} s"]
        for device_id, device in self.devices.items():
            lost = sum(device.drops.values())
            parts.append(f"{device_id}: {device.stats.samples} samples"
                         + (f", {lost} dropped" if lost else "") + (f", {device.gaps_seen} gaps" if device.gaps_seen else "")
                         + (f", {device.duplicates_seen} duplicates" if device.duplicates_seen else "")
                         + (f", {device.stale_seen} stale" if device.stale_seen else ""))
        parts.append(f"{int(getattr(self.writer, 'bytes_written', 0)) / 1e6:.1f} MB")
        return "  ".join(parts)

    # --- reader threads -------------------------------------------------------------------------

    def _driver(self, device: _Device, options: dict) -> DeviceDriver:
        def on_raw(data: bytes, peer: Any, arrival_ns: int) -> None:
            device.arrival_ns = arrival_ns
            device.put((RAW, data, peer, arrival_ns), "raw")

        def on_item(item: Any) -> None:
            device.put((ITEM, item, None, device.arrival_ns), "sample" if isinstance(item, Sample) else "message")

        def on_event(event: LinkEvent) -> None:
            device.put((EVENT, event, None, event.host_time_ns), "event")

        spec = device.spec
        return DeviceDriver(spec.kind, spec.url, on_item=on_item, on_event=on_event, on_raw=on_raw,
                            decoder_options={**spec.options, "device_id": spec.device_id}, **options)

    def _read_loop(self, device: _Device) -> None:
        driver = device.driver
        assert driver is not None
        try:
            while not self._stop_readers.is_set():
                driver.step(STEP_TIMEOUT_S)
                self._take_counts(device, driver)
        except Exception as exc:  # a bug in a codec or transport ends this device, not the session
            log.exception("reader of %s failed", device.spec.device_id)
            device.put((EVENT, LinkEvent(device.spec.kind, device.spec.device_id, "failed", time.monotonic_ns(),
                                         f"reader stopped: {exc!r}"), None, time.monotonic_ns()), "event")
        finally:
            device.arrival_ns = time.monotonic_ns()  # items the decoders finish with arrive now
            try:
                driver.close()
            except Exception:
                log.exception("closing %s failed", device.spec.device_id)
            self._take_counts(device, driver)

    @staticmethod
    def _take_counts(device: _Device, driver: DeviceDriver) -> None:
        """The driver's sequence and error counts, for the writer thread (reader thread)."""
        device.gaps_seen = driver.gaps
        device.duplicates_seen = driver.duplicates
        device.stale_seen = driver.stale
        device.errors_seen = driver.errors

    # --- the writer thread ----------------------------------------------------------------------

    def _write_loop(self) -> None:
        try:
            while True:
                stopping = self._stop_writer.is_set()
                self._wake.wait(WRITER_WAIT_S)
                self._wake.clear()
                began = time.monotonic_ns()
                for device in self.devices.values():
                    batch = device.queue.take_all()
                    if batch:
                        self._write_batch(device, batch)
                now = time.monotonic_ns()
                if stopping or now - self._last_status_ns >= self.status_interval_s * 1e9:
                    self._last_status_ns = now
                    self._write_periodic(now - self.session_start_ns, final=stopping)  # type: ignore[operator]
                self.writer.flush_if_due(now - self.session_start_ns)  # type: ignore[operator]
                self.writer_busy_ns += time.monotonic_ns() - began
                if stopping:
                    break
        except SessionWriteError as exc:
            self.failure = str(exc)
            log.error("recording stopped: %s", exc)
            self._stop_readers.set()
        except Exception as exc:
            self.failure = f"session writer thread failed: {exc!r}"
            log.exception("session writer thread failed")
            self._stop_readers.set()

    def _write_batch(self, device: _Device, batch: deque) -> None:
        writer, start, device_id = self.writer, self.session_start_ns, device.spec.device_id
        stats, place, preview = device.stats, device.clock.place, self.preview.put
        for tag, payload, peer, arrival in batch:
            arrival_s = arrival - start  # type: ignore[operator]
            if tag == RAW:
                writer.write_raw(device_id, arrival_s, payload, _peer_text(peer))
                stats.raw_chunks += 1
                stats.raw_bytes += len(payload)
            elif tag == ITEM:
                if isinstance(payload, Sample):
                    session_ns = max(place(payload.device_time_ns, arrival_s), device.last_session_ns)
                    device.last_session_ns = session_ns
                    state = payload.__dict__.copy()
                    state["session_time_ns"] = session_ns
                    sample = Sample.trusted(**state)
                    writer.write_sample(device_id, sample, arrival_s)
                    stats.samples += 1
                    preview(device_id, sample)
                else:
                    writer.write_event(device_id, arrival_s, device_message_json(payload))
                    stats.messages += 1
            else:
                event: LinkEvent = payload
                writer.write_event(device_id, arrival_s, link_event_json(event))
                stats.link_events += 1
                preview(device_id, event)

    def _write_periodic(self, now_s: int, *, final: bool) -> None:
        """Drops, gap, duplicate and stale events where the counts grew; clock updates where the
        estimate moved."""
        for device_id, device in self.devices.items():
            lost = sum(device.drops.values())
            if lost != device.drops_written:
                self.writer.write_event(device_id, now_s, {
                    "type": "drops", "reason": "queue_full", "count": lost - device.drops_written, "total": lost,
                    "by_kind": dict(device.dropped)})
                device.drops_written = lost
            for kind, seen, written in (("gap", "gaps_seen", "gaps_written"),
                                        ("duplicate", "duplicates_seen", "duplicates_written"),
                                        ("stale", "stale_seen", "stale_written")):
                total, before = getattr(device, seen), getattr(device, written)
                if total != before:
                    self.writer.write_event(device_id, now_s, {"type": kind, "count": total - before, "total": total})
                    setattr(device, written, total)
            estimate = device.clock.estimate()
            if estimate is None:
                continue
            if estimate.jumps != device.jumps_written:
                self.writer.write_event(device_id, now_s, {"type": "clock_jump", "count": estimate.jumps - device.jumps_written,
                                                           "total": estimate.jumps})
                device.jumps_written = estimate.jumps
            points = estimate.points + device.clock.outliers
            if points != device.clock_points_written or final:
                self.writer.write_clock(device_id, now_s, estimate.to_json())
                device.clock_points_written = points

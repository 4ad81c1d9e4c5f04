"""Play recorded streams through real transports, so a driver reads them as it reads hardware.

- ``replay_udp(records, host, port, speed=1.0)``: sends each datagram over loopback with its
  recorded timing (t_ns), scaled by ``speed`` (0 or inf: as fast as possible).
- ``replay_pty(data, kind=..., speed=1.0, on_open=print)``: a pseudo-terminal pair in raw mode
  (blocking until the stream ends; ``open_pty_replay`` is the same in a background thread, with
  a ``PtyReplay`` handle); a driver opens its ``path`` with pyserial exactly like a real port. Bytes are released at the DEVICE time of the
  last sample they complete (found by running that kind's own decoder over the stream), relative to
  the first sample and divided by ``speed``; a stream whose samples carry no device time is paced at
  the serial line rate (baud / 10 bytes per second: 8 data bits plus start and stop bit). With
  ``link=PATH`` a stable symlink points at the current pty (like /dev/serial/by-id), and
  ``unplug()`` / ``replug()`` take the device away and bring it back at the same link.
- ``replay_hid(records, path, speed=1.0)``: writes a couch-hid-dump and returns the
  ``hidreplay://`` URL whose FakeHidDevice paces the reports by their recorded t_ns.

``python cli.py replay`` serves a capture file to a separate program this way.
"""
from __future__ import annotations

import math
import os
import select
import socket
import threading
import time
import tty
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from core.errors import UsageError
from core.samples import Sample
from devices.captures import RecordLike, as_record, write_hid_dump
from devices.registry import get_kind

PACE_CHUNK = 32  # bytes per release: small enough that one frame rarely shares a chunk with the next
BITS_PER_BYTE = 10  # 8N1 serial: start bit, 8 data bits, stop bit
PTY_WRITE_WAIT_S = 0.05  # how long one write waits for room in the pty before re-checking for stop
MASTER_READ_MAX = 4096  # bytes drained from the master per poll (commands the driver sends)
READER_SETTLE_S = 0.05  # after a program opens the port: pyserial's open() flushes the input queue
LINGER_S = 0.5  # replay_pty: time left to the reader to take the last bytes before the pty closes


def _fast(speed: float) -> bool:
    if speed < 0 or math.isnan(speed):
        raise UsageError(f"speed must be >= 0 (0 or inf = as fast as possible), got {speed}")
    return speed == 0 or math.isinf(speed)


def _sleep_until(deadline: float, stop: threading.Event | None = None) -> bool:
    """Sleep on the monotonic clock until ``deadline``; False if ``stop`` was set meanwhile."""
    while True:
        remaining = deadline - time.monotonic()
        if stop is not None and stop.is_set():
            return False
        if remaining <= 0:
            return True
        if stop is not None:
            stop.wait(min(remaining, 0.05))
        else:
            time.sleep(remaining)


# --- UDP ------------------------------------------------------------------------------------------


def replay_udp(
    records: Iterable[RecordLike],
    host: str,
    port: int,
    speed: float = 1.0,
    *,
    sock: socket.socket | None = None,
    stop: threading.Event | None = None,
) -> int:
    """Send the "in" datagrams of ``records`` to (host, port) with their recorded timing.

    Records from different source addresses (several SlimeVR trackers in one capture) are sent
    from one socket each, so the receiver sees as many peers as the capture had. ``sock``: send
    everything from this socket instead (so the caller can also receive the receiver's answers).
    Returns the number of datagrams sent; ones refused (nobody listening yet) are not counted.
    """
    fast = _fast(speed)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sockets: dict[Any, socket.socket] = {}
    sent = 0
    start = time.monotonic()
    first_ns: int | None = None
    try:
        for item in records:
            record = as_record(item)
            if record.direction != "in":
                continue
            if not fast and record.t_ns is not None:
                first_ns = record.t_ns if first_ns is None else first_ns
                if not _sleep_until(start + (record.t_ns - first_ns) / 1e9 / speed, stop):
                    break
            elif stop is not None and stop.is_set():
                break
            sender = sock or sockets.get(record.src)
            if sender is None:
                sender = sockets[record.src] = socket.socket(family, socket.SOCK_DGRAM)
            try:
                sender.sendto(record.data, (host, port))
            except ConnectionRefusedError:
                # Linux reports an earlier datagram's ICMP "port unreachable" here: that one was lost
                continue
            sent += 1
    finally:
        for own in sockets.values():
            own.close()
    return sent


# --- serial over a pseudo-terminal ----------------------------------------------------------------


def pace_stream(
    data: bytes,
    *,
    kind: str,
    speed: float = 1.0,
    baud: int | None = None,
    chunk: int = PACE_CHUNK,
    decoder_options: Mapping[str, Any] | None = None,
) -> list[tuple[float, bytes]]:
    """(release time in s from the start, bytes) for a serial stream, paced by its device time.

    Each chunk is released at the device time of the last sample it completes, relative to the
    first sample's, divided by ``speed``; a chunk completing none goes with the one before. If any
    sample lacks a device time, the whole stream is paced at ``baud`` / 10 bytes per second.
    """
    if chunk <= 0:
        raise UsageError(f"chunk must be positive, got {chunk}")
    fast = _fast(speed)
    codec = get_kind(kind).codec()
    decoder = codec.Decoder(**dict(decoder_options or {}))
    pieces = [bytes(data[i : i + chunk]) for i in range(0, len(data), chunk)]
    times: list[int | None] = []
    timed = True
    for piece in pieces:
        last: int | None = None
        for item in decoder.feed(piece):
            if isinstance(item, Sample):
                if item.device_time_ns is None:
                    timed = False
                last = item.device_time_ns
        times.append(last)
    if fast:
        return [(0.0, piece) for piece in pieces]
    if not timed or all(t is None for t in times):
        rate = (baud or getattr(codec, "DEFAULT_BAUD", 115200)) / BITS_PER_BYTE
        schedule, sent = [], 0
        for piece in pieces:
            sent += len(piece)
            schedule.append((sent / rate / speed, piece))
        return schedule
    first = next(t for t in times if t is not None)
    schedule, at = [], 0.0
    for piece, t in zip(pieces, times):
        if t is not None:
            at = max(at, (t - first) / 1e9 / speed)  # a device clock that steps back must not reorder bytes
        schedule.append((at, piece))
    return schedule


class PtyReplay:
    """A serial device played on a pseudo-terminal; use as a context manager or call close().

    ``path`` is what a driver opens: the stable link if one was asked for, else the pty's slave.
    ``received`` collects the bytes the driver wrote to the "device" (commands).
    ``start()`` begins the playback (so a test can open the port first and miss nothing);
    ``done`` is set when every byte has been written.
    """

    def __init__(self, schedule: Sequence[tuple[float, bytes]], *, link: str | Path | None = None,
                 wait_for_reader: bool = False) -> None:
        self.schedule = list(schedule)
        self.link = Path(link) if link is not None else None
        self.wait_for_reader = wait_for_reader
        self.bytes_written = 0
        self._paused_at: float | None = None
        self.received = bytearray()
        self.position = 0  # index of the next chunk to write
        self.done = threading.Event()
        self._stop = threading.Event()
        self._go = threading.Event()
        self._lock = threading.Lock()
        self._master = -1
        self._slave = -1
        self.slave_name = ""
        self._time_base = 0.0  # monotonic time that schedule time 0 maps to
        self._plugged = threading.Event()
        self._plug()
        self._thread = threading.Thread(target=self._run, name="pty-replay", daemon=True)
        self._thread.start()

    @property
    def path(self) -> str:
        return str(self.link) if self.link is not None else self.slave_name

    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.slave_name = os.ttyname(slave)
        if self.wait_for_reader:
            # without our own slave fd the master polls POLLHUP until a program opens the port
            os.close(slave)
            slave = -1
        self._master, self._slave = master, slave
        if self.link is not None:
            try:
                self.link.unlink()
            except FileNotFoundError:
                pass
            self.link.symlink_to(self.slave_name)
        self._plugged.set()

    def start(self) -> "PtyReplay":
        with self._lock:
            self._time_base = time.monotonic() - (self.schedule[self.position][0] if self.position < len(self.schedule) else 0.0)
        self._go.set()
        return self

    def unplug(self) -> None:
        """The device goes away: the pty closes (a reader gets EIO) and the link disappears."""
        with self._lock:
            self._plugged.clear()
            if self.link is not None:
                try:
                    self.link.unlink()
                except FileNotFoundError:
                    pass
            for fd in (self._master, self._slave):
                if fd >= 0:
                    os.close(fd)
            self._master = self._slave = -1

    def replug(self) -> None:
        """The device comes back on a new pty at the same link; playback goes on where it stopped."""
        with self._lock:
            if self._master >= 0:
                return
            self._plug()
            if self.position < len(self.schedule):
                self._time_base = time.monotonic() - self.schedule[self.position][0]

    def close(self) -> None:
        self._stop.set()
        self._go.set()
        self._thread.join(timeout=2.0)
        self.unplug()

    def __enter__(self) -> "PtyReplay":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def reader_present(self) -> bool:
        """Whether some program has the slave side open (always true while we hold it ourselves)."""
        if self._master < 0:
            return False
        if self._slave >= 0:
            return True
        poller = select.poll()
        poller.register(self._master, select.POLLOUT)
        return not any(events & select.POLLHUP for _, events in poller.poll(0))

    def _hold_for_reader(self) -> bool:
        """wait_for_reader: pause the playback clock while nobody has the port open. True = paused."""
        if not self.wait_for_reader:
            return False
        now = time.monotonic()
        with self._lock:
            present = self.reader_present()
            if not present:
                if self._paused_at is None:
                    self._paused_at = now
                return True
            if self._paused_at is not None:
                # pyserial flushes the input queue right after opening the port: let it, then resume
                self._time_base += now - self._paused_at + READER_SETTLE_S
                self._paused_at = None
                resume = True
            else:
                resume = False
        if resume:
            self._stop.wait(READER_SETTLE_S)
        return False

    def _drain_master(self) -> None:
        if self._master < 0:
            return
        try:
            while True:
                data = os.read(self._master, MASTER_READ_MAX)
                if not data:
                    break
                self.received += data
        except (BlockingIOError, OSError):
            pass  # nothing queued, or no reader on the slave side yet (EIO)

    def _run(self) -> None:
        pending = b""
        while not self._stop.is_set():
            if not self._plugged.is_set():
                self._stop.wait(0.01)
                continue
            if not self._go.is_set():  # not started: only take what the driver sends
                with self._lock:
                    self._drain_master()
                self._go.wait(0.005)
                continue
            if not pending and self._hold_for_reader():
                self._stop.wait(0.01)
                continue
            with self._lock:
                self._drain_master()
                if not pending:
                    if self.position >= len(self.schedule):
                        self.done.set()
                        due = None
                    else:
                        due = self._time_base + self.schedule[self.position][0]
                        now = time.monotonic()
                        if due <= now:
                            # everything due goes in one write: a player that fell behind (its thread
                            # waited for the GIL) catches up instead of staying late by a chunk per wake-up
                            parts = []
                            while (self.position < len(self.schedule)
                                   and self._time_base + self.schedule[self.position][0] <= now):
                                parts.append(self.schedule[self.position][1])
                                self.position += 1
                            pending = b"".join(parts)
                            due = None
                master = self._master
            if pending and master >= 0:
                try:
                    _, writable, _ = select.select([], [master], [], PTY_WRITE_WAIT_S)
                    if writable:
                        written = os.write(master, pending)
                        self.bytes_written += written
                        pending = pending[written:]
                except (BlockingIOError, InterruptedError):
                    pass
                except (OSError, ValueError):
                    pending = b""  # unplugged while writing: those bytes were in flight, like a real cable pull
                continue
            if due is not None:
                self._stop.wait(min(max(0.0, due - time.monotonic()), 0.01))
            else:
                self._stop.wait(0.005)


def _serial_bytes(data: bytes | Iterable[RecordLike]) -> bytes:
    if isinstance(data, (bytes, bytearray, memoryview)):
        return bytes(data)
    return b"".join(record.data for record in map(as_record, data) if record.direction == "in")


def open_pty_replay(
    data: bytes | Iterable[RecordLike],
    *,
    kind: str,
    speed: float = 1.0,
    baud: int | None = None,
    link: str | Path | None = None,
    start: bool = True,
    wait_for_reader: bool = False,
    decoder_options: Mapping[str, Any] | None = None,
) -> PtyReplay:
    """Serve a serial stream on a pty paced by its device time, in a background thread.

    ``data``: the raw bytes, or records (the bytes of the "in" ones are joined). ``start=False``
    waits for start(); ``wait_for_reader`` pauses the playback while no program has the port open.
    """
    kind_info = get_kind(kind)
    if kind_info.transport != "serial":
        raise UsageError(f"{kind} is a {kind_info.transport} device, not a serial one")
    schedule = pace_stream(_serial_bytes(data), kind=kind, speed=speed, baud=baud, decoder_options=decoder_options)
    replay = PtyReplay(schedule, link=link, wait_for_reader=wait_for_reader)
    return replay.start() if start else replay


def replay_pty(
    data: bytes | Iterable[RecordLike],
    *,
    kind: str,
    speed: float = 1.0,
    baud: int | None = None,
    link: str | Path | None = None,
    on_open: Callable[[str], None] | None = None,
    decoder_options: Mapping[str, Any] | None = None,
    linger_s: float = LINGER_S,
) -> dict:
    """Play a serial stream on a pty until it ends (blocking); returns what was sent, JSON-ready.

    ``on_open(path)`` is called with the port path (the link if given) once the pty exists; the
    playback starts when a program opens that port and pauses while none has it open.
    Ctrl-C ends the playback early (reported as "interrupted").
    """
    replay = open_pty_replay(data, kind=kind, speed=speed, baud=baud, link=link, start=False,
                             wait_for_reader=True, decoder_options=decoder_options)
    interrupted = False
    started = time.monotonic()
    try:
        if on_open is not None:
            on_open(replay.path)
        replay.start()
        while not replay.done.wait(0.1):
            pass
        deadline = time.monotonic() + linger_s
        while replay.reader_present() and time.monotonic() < deadline:
            time.sleep(0.02)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        replay.close()
    return {
        "path": replay.path,
        "kind": kind,
        "bytes_sent": replay.bytes_written,
        "bytes_total": sum(len(chunk) for _, chunk in replay.schedule),
        "bytes_received": len(replay.received),
        "wall_s": round(time.monotonic() - started, 3),
        "interrupted": interrupted,
    }


# --- HID ------------------------------------------------------------------------------------------


def replay_hid(
    records: Iterable[RecordLike],
    path: str | Path,
    *,
    speed: float = 1.0,
    meta: Mapping[str, Any] | None = None,
    end: str = "silent",
) -> str:
    """Write ``records`` as a couch-hid-dump at ``path``; returns the hidreplay:// URL to open."""
    _fast(speed)
    write_hid_dump(path, records, meta=dict(meta or {}))
    speed_text = "0" if math.isinf(speed) else repr(float(speed))
    return f"hidreplay://{Path(path).resolve()}?speed={speed_text}&end={end}"

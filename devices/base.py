"""What every sans-I/O device codec shares: the decoder surface, error counts, counter tracking.

A decoder is fed bytes and returns decoded items; it never touches a port or socket. How a call to
``feed`` is framed depends on the transport, and each decoder states it in ``FRAMING``:

- "stream": serial bytes; a call may hold part of a frame, several frames, or garbage.
- "datagram": one call is exactly one UDP datagram.
- "report": one call is exactly one HID input report (report id at byte 0).

Decoders never raise on device data: bad bytes are counted in ``errors`` by kind and logged at
debug level; decoding goes on at the next plausible frame. They raise UsageError on API misuse.
"""
from __future__ import annotations

import logging
from collections import Counter
from typing import ClassVar, Literal, Protocol, Union

from core.errors import UsageError
from core.samples import DeviceMessage, Sample

Framing = Literal["stream", "datagram", "report"]
Decoded = Union[Sample, DeviceMessage]

log = logging.getLogger("devices")


class ErrorCounts(Counter):
    """Decode errors by kind ("checksum", "bad_length", "resync", "non_finite", ...)."""

    def count(self, kind: str, detail: str = "", n: int = 1) -> None:  # type: ignore[override]
        self[kind] += n
        if _worth_logging(self[kind]):
            log.debug("decode error %s (#%d) %s", kind, self[kind], detail)


def _worth_logging(n: int) -> bool:
    """The first few of a kind and then every 1000th: a flood of one fault never buries the log."""
    return n <= 3 or n % 1000 == 0


# Stale packets in a row, each following the one before, that mean a serial device's counter started
# again (the device was reset or re-entered measurement). A serial line neither reorders nor repeats
# blocks, so a stale packet there is a corrupted counter that passed the checksum or a restart; three
# in a row that count on from each other are a restart. Datagram kinds, whose packets do arrive late,
# do not use it.
COUNTER_RESTART_RUN = 3


class SequenceTracker:
    """Unwraps a device counter that wraps at ``modulus`` and counts gaps, duplicates and stale packets.

    observe(raw) returns the unwrapped counter, or None for a packet that must not be emitted:

    - a duplicate (the same counter as the last packet emitted): counted in ``duplicates``; its
      sample was already emitted once, so emitting it again would double it;
    - a stale packet (older than the last one emitted: reordered on the network, or a corrupted
      counter): counted in ``stale``; emitting it would put the stream out of order.

    A jump forward counts one gap and ``missing`` the samples skipped. A jump backwards by more than
    half the modulus range is a wrap; a smaller backwards step is stale. Duplicates and stale
    packets are logged at debug level (the first few, then every 1000th, as ErrorCounts does), and
    a decoder reports them beside ``gaps`` (DecoderBase.duplicates / .stale), so none vanishes
    without a count.

    A counter that starts again (a device reset) would make every later packet stale until it
    caught up with the old numbering: with ``restart_after`` = n, n stale packets in a row that
    each follow the one before are taken as a restart. The n-th is emitted, counted in
    ``restarts`` (and as error "counter_restart" in ``errors`` when given, logged at info level),
    and the counter goes on from the last emitted value, so Sample.counter keeps increasing; the
    n - 1 packets before it were counted stale and not emitted (their place was not known yet).
    None (the default) never restarts: for datagram transports, where late packets are normal.

    Codecs whose packets carry no counter but a clock (WitMotion's board time) judge repeats
    themselves and report them with count_duplicate() and count_stale().
    """

    def __init__(self, modulus: int | None = None, step: int = 1, *, restart_after: int | None = None,
                 errors: ErrorCounts | None = None, label: str = "") -> None:
        if restart_after is not None and restart_after < 1:
            raise UsageError(f"restart_after must be at least 1 or None, got {restart_after}")
        self.modulus = modulus
        self.step = step
        self.restart_after = restart_after
        self.errors = errors
        self.label = label
        self.last: int | None = None
        self.gaps = 0
        self.missing = 0
        self.duplicates = 0
        self.stale = 0
        self.restarts = 0
        self._offset = 0  # emitted value = the device's unwrapped numbering + _offset (moved by a restart)
        self._run = 0  # stale packets in a row, each following the one before (a restarted counter?)
        self._run_last = 0  # the raw counter of the latest of them

    def reset(self) -> None:
        """Forget the numbering: the next packet is taken as it comes (a handshake restarts it)."""
        self.last = None
        self._offset = 0
        self._run = 0

    def counts(self) -> dict[str, int]:
        """JSON-ready: gaps, missing, duplicates, stale, restarts."""
        return {"gaps": self.gaps, "missing": self.missing, "duplicates": self.duplicates,
                "stale": self.stale, "restarts": self.restarts}

    def count_duplicate(self, detail: str = "") -> None:
        """Count (and log) a packet repeating the last one emitted, which the caller drops."""
        self.duplicates += 1
        if _worth_logging(self.duplicates):
            log.debug("%sduplicate packet (#%d) %s", self._prefix(), self.duplicates, detail)

    def count_stale(self, detail: str = "") -> None:
        """Count (and log) a packet older than the last one emitted, which the caller drops."""
        self.stale += 1
        if _worth_logging(self.stale):
            log.debug("%sstale packet (#%d) %s", self._prefix(), self.stale, detail)

    def _prefix(self) -> str:
        return f"{self.label}: " if self.label else ""

    def observe(self, raw: int) -> int | None:
        last = self.last
        if last is None:
            self.last = raw
            return raw
        device_last = last - self._offset
        modulus = self.modulus
        if modulus is None:
            unwrapped = raw
        else:
            unwrapped = device_last - (device_last % modulus) + raw
            # choose the candidate nearest to the expected next value
            if unwrapped < device_last - modulus // 2:
                unwrapped += modulus
            elif unwrapped > device_last + modulus // 2:
                unwrapped -= modulus
        delta = unwrapped - device_last
        if delta > 0:
            self._run = 0
            if delta > self.step:
                self.gaps += 1
                self.missing += delta // self.step - 1
            self.last = last = unwrapped + self._offset
            return last
        if delta == 0:
            self.count_duplicate(f"counter {raw}")
            return None
        if self.restart_after is not None and self._restarted(raw):
            return self.last
        self.count_stale(f"counter {raw}, {-delta} behind the last")
        return None

    def _restarted(self, raw: int) -> bool:
        """Whether this stale ``raw`` completes a run that shows the counter started again; if so
        the numbering goes on from it (see the class docstring)."""
        if self.modulus is None:
            follows = raw > self._run_last
        else:
            follows = 0 < (raw - self._run_last) % self.modulus <= self.modulus // 2
        self._run = self._run + 1 if self._run and follows else 1
        self._run_last = raw
        if self._run < self.restart_after:  # type: ignore[operator]
            return False
        last = self.last  # type: ignore[assignment]
        self.restarts += 1
        self._run = 0
        self._offset = last + 1 - raw
        self.last = last + 1
        detail = f"counter went back to {raw} ({self.restart_after} packets in a row); numbering goes on at {last + 1}"
        if self.errors is not None:
            self.errors.count("counter_restart", detail)
        log.info("%scounter restart (#%d): %s", self._prefix(), self.restarts, detail)
        return True


class FixedFrameScanner:
    """Finds fixed-length frames in a serial byte stream: a header, a body, a check (sans-I/O).

    feed(data) returns the complete frames (bytes, header included) that pass ``valid``, in order.
    Bytes before a header are skipped: one "resync" per run of skipped bytes, however the stream is
    chunked, and ``skipped_bytes`` counts them. A frame failing ``valid`` counts "checksum"
    (``describe(frame)`` names it) and the search goes on one byte after its header, so a real
    frame hidden behind a false header is still found. A partial frame, or a trailing prefix of the
    header, waits for the next feed; finish() counts what is left as "truncated".
    """

    def __init__(self, header: bytes, length: int, errors: ErrorCounts, valid, describe=lambda frame: "") -> None:
        self.header = header
        self.length = length
        self.errors = errors
        self.valid = valid  # (frame: bytes) -> bool
        self.describe = describe
        self.skipped_bytes = 0
        self._buffer = bytearray()
        self._in_garbage = False

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buffer
        buf += data
        frames: list[bytes] = []
        header, length = self.header, self.length
        pos, end = 0, len(buf)
        while True:
            start = buf.find(header, pos)
            if start < 0:
                keep = self._header_prefix_at_end(pos, end)
                self._discard(end - pos - keep)
                pos = end - keep
                break
            self._discard(start - pos)
            if end - start < length:
                pos = start
                break
            frame = bytes(buf[start:start + length])
            if not self.valid(frame):
                self.errors.count("checksum", self.describe(frame))
                self._discard(1)
                pos = start + 1
                continue
            self._in_garbage = False
            frames.append(frame)
            pos = start + length
        del buf[:pos]
        return frames

    def finish(self) -> None:
        if self._buffer:
            self.errors.count("truncated", f"{len(self._buffer)} bytes of a frame at the end")
            self._buffer.clear()

    def _header_prefix_at_end(self, pos: int, end: int) -> int:
        """How many trailing bytes could be the start of a header split across two feeds."""
        for keep in range(min(len(self.header) - 1, end - pos), 0, -1):
            if self._buffer[end - keep:end] == self.header[:keep]:
                return keep
        return 0

    def _discard(self, n: int) -> None:
        if n <= 0:
            return
        self.skipped_bytes += n
        if not self._in_garbage:
            self._in_garbage = True
            self.errors.count("resync", f"{n} bytes skipped")


class ReplyTimeout:
    """When to re-send a command that awaits its reply, with the clock passed in (sans-I/O).

    start() when a command goes out, stop() when its reply arrives; check(now_s) answers "wait",
    "resend" (the time-out passed: send it again) or "give_up" (after ``attempts`` sends). The
    deadline runs from the first check after start(), since a command is queued without a clock.
    """

    def __init__(self, timeout_s: float, attempts: int) -> None:
        self.timeout_s = timeout_s
        self.attempts = attempts
        self.sent = 0
        self._deadline: float | None = None
        self.armed = False

    def start(self) -> None:
        self.armed, self.sent, self._deadline = True, 1, None

    def stop(self) -> None:
        self.armed = False

    def check(self, now_s: float) -> str:
        if not self.armed:
            return "wait"
        if self._deadline is None:
            self._deadline = now_s + self.timeout_s
            return "wait"
        if now_s < self._deadline:
            return "wait"
        if self.sent >= self.attempts:
            self.armed = False
            return "give_up"
        self.sent += 1
        self._deadline = now_s + self.timeout_s
        return "resend"


class DecoderBase:
    """What every codec's Decoder shares: its id, error counts, the queue behind outgoing(), and
    gaps, missing, duplicates and stale from ``self.tracker`` (a SequenceTracker the codec sets
    up). A codec overrides what differs (several trackers, as MVN keeps one per stream)."""

    def __init__(self, *, device_id: str = "") -> None:
        self.device_id = device_id
        self.errors = ErrorCounts()
        self.tracker = SequenceTracker()
        self._outgoing: list[bytes] = []

    @property
    def gaps(self) -> int:
        return self.tracker.gaps

    @property
    def missing(self) -> int:
        return self.tracker.missing

    @property
    def duplicates(self) -> int:
        return self.tracker.duplicates

    @property
    def stale(self) -> int:
        return self.tracker.stale

    def on_connect(self) -> None:
        """Nothing to send: the device streams by itself."""

    def outgoing(self) -> list[bytes]:
        out, self._outgoing = self._outgoing, []
        return out


class Decoder(Protocol):
    """The surface every device decoder offers."""

    KIND: ClassVar[str]
    FRAMING: ClassVar[Framing]
    errors: ErrorCounts

    def feed(self, data: bytes) -> list[Decoded]:
        """Decode ``data`` (framed as FRAMING says) into samples and messages, in arrival order."""

    def finish(self) -> list[Decoded]:
        """End of input: count what was left incomplete; return anything still decodable."""

    def outgoing(self) -> list[bytes]:
        """Bytes the decoder wants sent back to the device (handshake answers), drained on call."""

    @property
    def gaps(self) -> int:
        """Counter discontinuities seen so far."""

    @property
    def duplicates(self) -> int:
        """Packets dropped because they repeated the last one emitted (never emitted twice)."""

    @property
    def stale(self) -> int:
        """Packets dropped because they were older than the last one emitted (out of order)."""

    # Optional: tick(now_s: float) -> None. The driver calls it on every step with the monotonic
    # clock; decoders that send commands or keep-alives use it for reply time-outs (ReplyTimeout)
    # and heartbeats, queueing bytes for outgoing(). The clock comes in; the decoder reads none.

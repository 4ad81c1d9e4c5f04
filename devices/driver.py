"""The live device driver: a transport opened by URL, a sans-I/O decoder, and survival of unplugging.

``DeviceDriver`` owns one transport and the decoders fed from it. Each ``step()`` reads what
arrived within a time-out, feeds it to the decoder (one decoder per remote address for per-peer
UDP kinds such as SlimeVR), sends the decoder's outgoing bytes back (over UDP to the datagram's
sender) and hands every decoded item to ``on_item`` at once, so nothing decoded is held back when
a fault follows. ``run(stop_event)`` loops ``step()`` for a thread.

``on_raw(data, peer, arrival_ns)``, when given, receives every chunk exactly as the transport
delivered it (serial bytes, one datagram, one HID report) before it is decoded, with the
time.monotonic_ns() at which the read returned: what a session records to replay byte for byte,
and the arrival time its clock estimate needs. Items decoded from a chunk follow its on_raw call.

Link events go to ``on_event`` as core.samples.LinkEvent:

- "disconnected" when the transport fails (serial port or HID device unplugged). The decoders are
  finished first (their partial frames counted as truncated): bytes read after the link comes back
  never continue a frame begun before it, as a spliced frame can pass an 8-bit checksum. The driver then
  tries to reopen it every ``reconnect_interval_s``, reporting "reconnect_failed" once per outage;
- "connected" when the transport opens (detail says how many reconnects so far); the decoders'
  ``on_connect()`` runs again so a device that needs start-up commands gets them again;
  decoders with a ``tick(now_s)`` method (keep-alive heartbeats) are ticked every step;
- "silent" when a device that was sending has sent nothing for ``silence_timeout_s``, and
  "resumed" at its next data (per remote address for per-peer kinds).
"""
from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass
from typing import Any, Callable, Hashable, Mapping

from core.errors import DeviceError, UsageError
from core.samples import DeviceMessage, LinkEvent, Sample
from devices.registry import get_kind
from devices.transports import Transport, open_transport, parse_url

log = logging.getLogger("devices.driver")

Item = Sample | DeviceMessage
STEP_TIMEOUT_S = 0.05  # run(): read time-out per step; bounds how late a stop request is seen
SCHEME_FOR_TRANSPORT = {"serial": ("serial",), "udp": ("udp",), "hid": ("hid", "hidreplay")}


@dataclass
class DriverStats:
    """Counts of what the driver moved (DeviceDriver.counts); decode errors are in DeviceDriver.errors."""

    bytes_in: int = 0
    chunks_in: int = 0  # serial reads, datagrams or reports
    bytes_out: int = 0
    writes: int = 0
    write_failures: int = 0  # UDP answers that could not be sent (the listener stays up)
    samples: int = 0
    messages: int = 0
    connects: int = 0
    reconnects: int = 0
    disconnects: int = 0
    failed_opens: int = 0


class DeviceDriver:
    """Reads one device (or, for per-peer kinds, every tracker on one port) and survives unplugging."""

    def __init__(
        self,
        kind_name: str,
        url: str,
        *,
        on_item: Callable[[Item], None],
        on_event: Callable[[LinkEvent], None],
        on_raw: Callable[[bytes, Any, int], None] | None = None,
        decoder_options: Mapping[str, Any] | None = None,
        reconnect_interval_s: float = 0.5,
        silence_timeout_s: float | None = 1.0,
    ) -> None:
        self.kind = get_kind(kind_name)
        self.codec = self.kind.codec()
        self.url = url
        parsed = parse_url(url)  # bad URLs fail here, at construction
        if parsed.scheme not in SCHEME_FOR_TRANSPORT[self.kind.transport]:
            raise UsageError(f"{kind_name} is a {self.kind.transport} device; {url!r} is a {parsed.scheme}:// URL")
        if reconnect_interval_s <= 0:
            raise UsageError(f"reconnect_interval_s must be positive, got {reconnect_interval_s}")
        if silence_timeout_s is not None and silence_timeout_s <= 0:
            raise UsageError(f"silence_timeout_s must be positive or None, got {silence_timeout_s}")
        self.on_item = on_item
        self.on_event = on_event
        self.on_raw = on_raw
        self.decoder_options = dict(decoder_options or {})
        self.device_id = str(self.decoder_options.pop("device_id", "") or parsed.target)
        self.reconnect_interval_s = reconnect_interval_s
        self.silence_timeout_s = silence_timeout_s
        self.counts = DriverStats()
        self._open_event = threading.Event()
        self.transport: Transport | None = None
        self.decoders: dict[Hashable, Any] = {}
        self._device_ids: dict[Hashable, str] = {}
        self._last_data: dict[Hashable, float] = {}
        self._silent: set[Hashable] = set()
        self._next_open = 0.0  # monotonic time of the next open attempt
        self._outage_reported = False
        self._ever_connected = False
        self._closed = False
        self._fault: str | None = None  # a write that failed during this step, reported at its end

    # --- public -----------------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self.transport is not None and self.transport.is_open

    @property
    def errors(self) -> Counter:
        """Decode errors of all decoders, by kind."""
        total: Counter = Counter()
        for decoder in self.decoders.values():
            total.update(decoder.errors)
        return total

    @property
    def gaps(self) -> int:
        """Counter jumps forward over all decoders (samples the device sent that never arrived)."""
        return sum(decoder.gaps for decoder in self.decoders.values())

    @property
    def duplicates(self) -> int:
        """Packets dropped over all decoders because they repeated the last one (emitted once only)."""
        return sum(decoder.duplicates for decoder in self.decoders.values())

    @property
    def stale(self) -> int:
        """Packets dropped over all decoders because they were older than the last one emitted."""
        return sum(decoder.stale for decoder in self.decoders.values())

    def stats(self) -> dict:
        """JSON-ready counts: what was moved, decode errors by kind, counter gaps, duplicates, stale."""
        return {**asdict(self.counts), "errors": dict(self.errors), "gaps": self.gaps,
                "duplicates": self.duplicates, "stale": self.stale}

    def wait_open(self, timeout_s: float) -> bool:
        """Block until the transport is open (another thread runs run()); False on time-out."""
        return self._open_event.wait(timeout_s)

    def step(self, timeout_s: float = STEP_TIMEOUT_S) -> list[Item | LinkEvent]:
        """One round: (re)open if needed, read for up to ``timeout_s``, decode, answer, report.

        Returns what was handed to on_item and on_event in this step, in order.
        """
        if self._closed:
            raise UsageError("driver is closed")
        out: list[Item | LinkEvent] = []
        if not self.connected:
            self._try_open(timeout_s, out)
            return out
        try:
            chunks = self.transport.read(timeout_s)  # type: ignore[union-attr]
        except DeviceError as exc:
            self._lost(str(exc), out)
            return out
        now_ns = time.monotonic_ns()
        now = now_ns / 1e9
        on_raw = self.on_raw
        for data, peer in chunks:
            self.counts.chunks_in += 1
            self.counts.bytes_in += len(data)
            if on_raw is not None:
                on_raw(data, peer, now_ns)
            key = peer if self.kind.per_peer else None
            decoder = self._decoder(key, peer)
            self._last_data[key] = now
            if key in self._silent:
                self._silent.discard(key)
                self._event("resumed", out, device_id=self._device_ids[key])
            # a failed answer does not stop decoding what was already read: it is reported after
            for item in decoder.feed(data):
                self._deliver(item, out)
            self._send_outgoing(decoder, peer)
        self._tick(now)
        self._check_silence(now, out)
        self._report_fault(out)
        return out

    def run(self, stop_event: threading.Event, *, timeout_s: float = STEP_TIMEOUT_S) -> None:
        """Loop step() until ``stop_event`` is set, then close()."""
        try:
            while not stop_event.is_set():
                self.step(timeout_s)
        finally:
            self.close()

    def close(self) -> list[Item]:
        """Close the transport and finish the decoders; returns (and delivers) their last items."""
        if self._closed:
            return []
        self._closed = True
        out: list[Any] = []
        for decoder in self.decoders.values():
            for item in decoder.finish():
                self._deliver(item, out)
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        self._open_event.clear()
        return out

    # --- internals --------------------------------------------------------------------------------

    def _event(self, name: str, out: list, *, detail: str = "", device_id: str | None = None) -> None:
        event = LinkEvent(self.kind.name, self.device_id if device_id is None else device_id, name, time.monotonic_ns(), detail)
        log.info("%s %s %s %s", event.device_kind, event.device_id, name, detail)
        out.append(event)
        self.on_event(event)

    def _deliver(self, item: Item, out: list) -> None:
        if isinstance(item, Sample):
            self.counts.samples += 1
        else:
            self.counts.messages += 1
        out.append(item)
        self.on_item(item)

    def _try_open(self, timeout_s: float, out: list) -> None:
        now = time.monotonic()
        if now < self._next_open:
            time.sleep(min(timeout_s, self._next_open - now))
            if time.monotonic() < self._next_open:
                return
        default_baud = getattr(self.codec, "DEFAULT_BAUD", None)
        try:
            kwargs = {"default_baud": default_baud} if default_baud else {}
            self.transport = open_transport(self.url, **kwargs)
        except DeviceError as exc:
            self.counts.failed_opens += 1
            self._next_open = time.monotonic() + self.reconnect_interval_s
            if not self._outage_reported:
                self._outage_reported = True
                self._event("reconnect_failed", out, detail=str(exc))
            return
        if self._ever_connected:
            self.counts.reconnects += 1
        self._ever_connected = True
        self.counts.connects += 1
        self._outage_reported = False
        self._silent.clear()
        self._last_data.clear()
        self._open_event.set()
        self._event("connected", out, detail=f"{self.url} reconnects={self.counts.reconnects}")
        for key, decoder in list(self.decoders.items()):
            decoder.on_connect()
            self._send_outgoing(decoder, key if self.kind.per_peer else None)
        if not self.kind.per_peer and None not in self.decoders:
            self._decoder(None, None)
        self._report_fault(out)

    def _decoder(self, key: Hashable, peer: Any) -> Any:
        decoder = self.decoders.get(key)
        if decoder is not None:
            return decoder
        device_id = f"{peer[0]}:{peer[1]}" if self.kind.per_peer and peer else self.device_id
        decoder = self.kind.decoder(device_id=device_id, **self.decoder_options)
        self.decoders[key] = decoder
        self._device_ids[key] = device_id
        decoder.on_connect()
        # the first decoder of a non-per-peer UDP kind has no peer yet: its start-up bytes wait for one
        if peer is not None or self.kind.transport != "udp":
            self._send_outgoing(decoder, peer)
        return decoder

    def _send_outgoing(self, decoder: Any, peer: Any) -> None:
        """Write what the decoder wants sent; a failure is kept in _fault and reported by _report_fault."""
        pending = decoder.outgoing()
        if not pending or self._fault is not None:
            return
        if peer is None and self.kind.transport == "udp":
            peer = getattr(self.transport, "last_peer", None)
            if peer is None:
                log.debug("%s: %d outgoing message(s) dropped: no peer yet", self.url, len(pending))
                return
        for data in pending:
            try:
                self.transport.write(data, peer)  # type: ignore[union-attr]
            except DeviceError as exc:
                if self.kind.transport == "udp":
                    # a listener stays up when one answer cannot be sent (an unreachable peer)
                    self.counts.write_failures += 1
                    log.debug("%s: %s", self.url, exc)
                    continue
                self._fault = str(exc)
                return
            self.counts.writes += 1
            self.counts.bytes_out += len(data)

    def _report_fault(self, out: list) -> None:
        if self._fault is not None:
            detail, self._fault = self._fault, None
            self._lost(detail, out)

    def _lost(self, detail: str, out: list) -> None:
        self._open_event.clear()
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        for decoder in self.decoders.values():
            for item in decoder.finish():
                self._deliver(item, out)
        self.counts.disconnects += 1
        self._next_open = time.monotonic() + self.reconnect_interval_s
        self._event("disconnected", out, detail=detail)

    def _tick(self, now: float) -> None:
        """Let decoders that keep a link alive (SlimeVR heartbeats) queue their periodic messages."""
        for key, decoder in list(self.decoders.items()):
            tick = getattr(decoder, "tick", None)
            if tick is not None:
                tick(now)
                self._send_outgoing(decoder, key if self.kind.per_peer else None)

    def _check_silence(self, now: float, out: list) -> None:
        if self.silence_timeout_s is None:
            return
        for key, last in self._last_data.items():
            if key not in self._silent and now - last >= self.silence_timeout_s:
                self._silent.add(key)
                self._event("silent", out, detail=f"no data for {now - last:.2f} s", device_id=self._device_ids[key])

"""Offline decoding of a capture file with a kind's codec: what `cli.py decode` does.

The capture's records are fed the way the live transport would feed them: serial bytes as a
stream, UDP payloads one datagram per feed (one decoder per sender for per-peer kinds), HID input
reports one per feed. Items stream out as they are decoded, so memory stays bounded on long files.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Iterator

from core.errors import InputError, UsageError
from core.samples import DeviceMessage, Sample
from devices.base import Decoded
from devices.registry import DeviceKind

# Which capture formats can carry which transport's data.
FORMATS_FOR_TRANSPORT = {"serial": {"serial"}, "udp": {"pcap", "pcapng"}, "hid": {"hid-dump"}}


class CaptureDecoding:
    """Iterate to get the decoded items; afterwards summary() gives counts, errors, gaps, duplicates
    and stale packets."""

    def __init__(self, kind: DeviceKind, path: Path, options: dict | None = None) -> None:
        from devices.captures import read_capture

        self.kind = kind
        self.path = Path(path)
        self.options = dict(options or {})
        try:
            kind.decoder(**self.options)  # refuse bad options before reading anything
        except TypeError as error:
            raise UsageError(f"{kind.name} does not take these options: {error}") from None
        self.capture = read_capture(self.path)
        allowed = FORMATS_FOR_TRANSPORT[kind.transport]
        if self.capture.format not in allowed:
            raise InputError(
                f"{self.path} is a {self.capture.format} capture, but {kind.name} is a {kind.transport} device "
                f"(expected {' or '.join(sorted(allowed))})")
        self.decoders: dict[str, object] = {}
        self.samples = 0
        self.messages = 0

    def _decoder_for(self, peer: str):
        decoder = self.decoders.get(peer)
        if decoder is None:
            decoder = self.kind.decoder(device_id=peer, **self.options)
            self.decoders[peer] = decoder
        return decoder

    def _count(self, items: list[Decoded]) -> list[Decoded]:
        for item in items:
            if isinstance(item, Sample):
                self.samples += 1
            elif isinstance(item, DeviceMessage):
                self.messages += 1
        return items

    def __iter__(self) -> Iterator[Decoded]:
        default_id = self.path.name
        for record in self.capture.records:
            if record.direction != "in":
                continue  # commands the host sent are in HID dumps for replay, not for decoding
            if self.kind.per_peer and record.src is not None:
                peer = f"{record.src[0]}:{record.src[1]}"
            else:
                peer = default_id
            yield from self._count(self._decoder_for(peer).feed(record.data))
        if not self.decoders:
            self._decoder_for(default_id)
        for decoder in self.decoders.values():
            yield from self._count(decoder.finish())

    @property
    def items(self) -> Iterator[Decoded]:
        return iter(self)

    def summary(self) -> dict:
        """{"samples", "messages", "errors": {kind: n}, "gaps", "duplicates", "stale"}, over every decoder.

        gaps: counter jumps forward (samples lost before the decoder). duplicates: units that repeated
        the last one's counter (or board time) and were dropped, so each sample is emitted once.
        stale: units older than the last one emitted (reordered, or a corrupted counter), dropped
        to keep the output in order. Both are counted beside the gaps, not among the decode errors:
        the bytes were sound, the sequence was not.
        """
        errors: Counter = Counter()
        gaps = duplicates = stale = 0
        for decoder in self.decoders.values():
            errors.update(decoder.errors)
            gaps += decoder.gaps
            duplicates += decoder.duplicates
            stale += decoder.stale
        errors.update({f"capture_{k}": v for k, v in self.capture.errors.items()})
        return {"samples": self.samples, "messages": self.messages,
                "errors": dict(sorted((k, v) for k, v in errors.items() if v)), "gaps": gaps,
                "duplicates": duplicates, "stale": stale}


def decode_capture(kind: DeviceKind, path: Path, options: dict | None = None) -> CaptureDecoding:
    return CaptureDecoding(kind, path, options)

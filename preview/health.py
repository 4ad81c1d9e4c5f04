"""The typed seam between the preview's device monitor (preview.monitor) and its view (preview.view):
one device's health at one instant, and one algorithm flag."""
from __future__ import annotations

from dataclasses import dataclass, field

LINK_STATES = ("waiting", "streaming", "silent", "unplugged")  # "silent" and "unplugged" are shown red


@dataclass(frozen=True)
class DeviceHealth:
    """What the operator sees of one device.

    link: one of LINK_STATES. "waiting": no sample yet; "silent": samples stopped for longer than
    the monitor's silence limit while the link is up; "unplugged": the transport reported the link
    down (a LinkEvent), or the device never delivered within the start-up limit.
    rate_hz: samples per second over the monitor's recent window (None before two samples).
    nominal_hz: the rate the device should deliver (its kind's), None when unknown.
    latency_ms: how late samples reach the preview after their session time (median of the recent
    window), None before the first sample. drops: samples lost, by where they were lost ("queue_full"
    in the recorder, "preview" in the preview queue, "gaps" in the device's own counter).
    contacts: the latest toe/heel flags (FOOT_CONTACTS order) where the device sends them.
    acceleration / rate_of_turn: the latest values of the device's first sensor (m/s^2, rad/s).
    """

    device_id: str
    kind: str
    link: str
    samples: int = 0
    rate_hz: float | None = None
    nominal_hz: float | None = None
    latency_ms: float | None = None
    silent_s: float | None = None  # seconds since the last sample
    drops: dict[str, int] = field(default_factory=dict)
    contacts: tuple[bool, ...] | None = None
    acceleration: tuple[float, float, float] | None = None
    rate_of_turn: tuple[float, float, float] | None = None

    @property
    def alarm(self) -> bool:
        return self.link in ("silent", "unplugged")


@dataclass(frozen=True)
class AlgorithmFlag:
    """A state of one of the algorithms, shown in the view's log and state panel.

    name: a short key ("ahrs_initialising", "contact_latched", "sync_confidence", "contacts_detected",
    "fusion_waiting"). level: "info", "warning" or "error". text: one sentence for the operator.
    value: a number where the flag has one (a confidence, a count).
    """

    name: str
    level: str
    text: str
    device_id: str | None = None
    value: float | None = None

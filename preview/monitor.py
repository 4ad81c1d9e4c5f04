"""The preview's device monitor: what each device is doing, from the samples the recorder forwards.

Sans-I/O: the caller passes every time in (``now_ns``: the preview's monotonic time in the session
clock's base, i.e. nanoseconds since the session start at which a sample or event reached the
preview); nothing here reads a clock, so replayed sessions and tests drive it exactly.

Per device it keeps a window of the last ``window_s`` of arrivals and derives (preview.health):

- link: "waiting" until the first sample (or the first after a reconnect), "unplugged" when the
  transport reported the link down or nothing came within ``startup_s`` of the start (``expect``)
  or of the reconnect, "silent" when samples stopped for longer than the silence limit (or the
  driver said so), else "streaming".
- rate_hz: (n - 1) / span of the sample times in the window (session time where the recorder set
  it, else arrival): bursts of a batched transport do not make it jitter. With fewer than two
  samples left in the window the rate is 0, not the stale figure of a stream that stopped.
- latency_ms: median over the window of arrival - Sample.session_time_ns.
- drops["gaps"]: samples missing from the device's own counter (a jump of k > 1 counts k - 1),
  per stream (device id of the sample and message type: MVN numbers each message type on its own);
  merged with the recorder's counts given to ``observe_stats`` (ingest.recorder.Recorder.drop_counts).
  Kinds whose counter numbers datagrams rather than samples (SlimeVR: heartbeats and battery
  reports take packet numbers too) count no gaps here; the recorder's own tracker does.
- silence limit: ``silence_s`` when given, else max(MIN_SILENCE_S, SILENCE_PERIODS nominal periods),
  MIN_SILENCE_S where the nominal rate is unknown.

``flags(now_ns)`` returns the algorithm flags raised since the previous call, edge-triggered:
"ahrs_initialising" when a device's samples start and stop carrying extras["ahrs_initialising"]
(devices.ahrs.OrientationFilter still converging), "contact_latched" when one of its contact flags
turns on or off, "device_silent" when its link turns silent or unplugged and "device_back" when it
streams again.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from statistics import median

from core.conventions import FOOT_CONTACTS, NS_PER_S
from core.errors import UsageError
from core.samples import LinkEvent, Sample
from devices import bno08x, joycon, slimevr, witmotion
from devices.ahrs import INITIALISING_EXTRA
from preview.health import AlgorithmFlag, DeviceHealth

MIN_SILENCE_S = 0.5  # shortest silence limit: below it a serial read time-out or a GC pause raises alarms
SILENCE_PERIODS = 5  # nominal periods without a sample before a device counts as silent
# A device that delivers nothing this long after the start (or a reconnect) is shown unplugged. The
# slowest start-up of the known kinds is the Joy-Con's (six subcommands, each answered within tens
# of ms); 5 s also covers a serial port that opens late, without leaving a dead device "waiting" long.
DEFAULT_STARTUP_S = 5.0
DEFAULT_WINDOW_S = 1.0
AHRS_INITIALISING = INITIALISING_EXTRA  # the extras key devices.joycon / devices.witmotion set
LINK_DOWN_EVENTS = ("disconnected", "reconnect_failed", "failed")  # "failed": the recorder's reader stopped
COUNTER_NUMBERS_DATAGRAMS = frozenset({slimevr.KIND})  # devices/slimevr.py: counter = the datagram's packet number


def kind_nominal_hz(kind: str, options: Mapping[str, object] | None = None) -> float | None:
    """The rate a device of ``kind`` delivers, from its codec's constants (or its decoder's
    ``rate_hz`` option, where the kind takes one); None where the kind's rate is configured on the
    device (MVN, Xbus) or not fixed (SlimeVR), so nothing here is guessed."""
    options = options or {}
    if kind == joycon.KIND:
        return NS_PER_S / joycon.IMU_SAMPLE_PERIOD_NS
    if kind == witmotion.KIND:
        return float(options.get("rate_hz", witmotion.DEFAULT_RATE_HZ))  # type: ignore[arg-type]
    if kind == bno08x.KIND:
        return float(options.get("rate_hz", bno08x.RVC_RATE_HZ))  # type: ignore[arg-type]
    return None


@dataclass(frozen=True)
class _Arrival:
    arrival_ns: int
    sample_ns: int  # session time where set, else the arrival
    latency_ns: int | None


@dataclass
class _Track:
    """One device's monitor state (mutable; only DeviceHealth leaves the monitor)."""

    kind: str
    nominal_hz: float | None
    start_ns: int  # when it was expected, or reconnected: the start-up limit counts from here
    samples: int = 0
    samples_since_start: int = 0
    last_arrival_ns: int | None = None
    window: deque = field(default_factory=deque)
    link_down: bool = False
    driver_silent: bool = False
    counters: dict = field(default_factory=dict)  # (sample device id, message) -> last counter
    gaps: int = 0
    recorder: dict = field(default_factory=dict)
    contacts: tuple[bool, ...] | None = None
    acceleration: tuple[float, float, float] | None = None
    rate_of_turn: tuple[float, float, float] | None = None
    ahrs_initialising: bool = False
    reported_link: str = "waiting"  # the link state flags() last saw
    alarmed: bool = False  # a device_silent flag was raised and no device_back since


def _first_row(array) -> tuple[float, float, float] | None:
    return None if array is None or len(array) == 0 else (float(array[0, 0]), float(array[0, 1]), float(array[0, 2]))


class DeviceMonitor:
    """Device health for the preview from samples, link events and the recorder's drop counts.

    silence_s: the silence limit for every device (None: per device, see the module docstring).
    startup_s: how long an expected (or reconnected) device may stay "waiting" before "unplugged".
    window_s: the recent window of rate and latency.
    """

    def __init__(self, silence_s: float | None = None, startup_s: float = DEFAULT_STARTUP_S,
                 window_s: float = DEFAULT_WINDOW_S) -> None:
        for name, value in (("silence_s", silence_s), ("startup_s", startup_s), ("window_s", window_s)):
            if value is not None and not value > 0:
                raise UsageError(f"{name} must be a positive number of seconds, got {value!r}")
        self.silence_s = silence_s
        self.startup_ns = int(startup_s * NS_PER_S)
        self.window_ns = int(window_s * NS_PER_S)
        self._tracks: dict[str, _Track] = {}
        self._pending: list[AlgorithmFlag] = []

    # ---- input -----------------------------------------------------------------------------------
    def expect(self, device_id: str, kind: str, nominal_hz: float | None = None, *, since_ns: int = 0) -> None:
        """A device that should deliver: "waiting" from ``since_ns`` (default the session start),
        "unplugged" once startup_s passed without a sample. nominal_hz None: the kind's own
        (kind_nominal_hz; a kind this version does not know, say from a newer session file, has none)."""
        if nominal_hz is not None and not nominal_hz > 0:
            raise UsageError(f"nominal_hz of {device_id!r} must be positive, got {nominal_hz!r}")
        hz = nominal_hz if nominal_hz is not None else kind_nominal_hz(kind)
        track = self._tracks.get(device_id)
        if track is None:
            self._tracks[device_id] = _Track(kind, hz, since_ns)
        else:
            track.kind, track.nominal_hz = kind, hz

    def observe(self, device_id: str, sample: Sample, now_ns: int) -> None:
        """One sample that reached the preview at ``now_ns`` (session ns)."""
        track = self._track(device_id, sample.device_kind, now_ns)
        track.samples += 1
        track.samples_since_start += 1
        track.last_arrival_ns = now_ns
        track.driver_silent = False
        session_ns = sample.session_time_ns
        track.window.append(_Arrival(now_ns, now_ns if session_ns is None else session_ns,
                                     None if session_ns is None else now_ns - session_ns))
        self._trim(track, now_ns)
        if track.kind not in COUNTER_NUMBERS_DATAGRAMS:
            self._count_gaps(track, sample)
        if sample.acceleration is not None:
            track.acceleration = _first_row(sample.acceleration)
        if sample.rate_of_turn is not None:
            track.rate_of_turn = _first_row(sample.rate_of_turn)
        if sample.contacts is not None:
            self._contacts(device_id, track, tuple(bool(c) for c in sample.contacts))
        self._ahrs(device_id, track, bool(sample.extras.get(AHRS_INITIALISING, False)))

    def observe_link(self, device_id: str, event: LinkEvent, now_ns: int) -> None:
        """A transport event (devices.driver): link down, back up, or silent per the driver."""
        track = self._track(device_id, event.device_kind, now_ns)
        if event.event in LINK_DOWN_EVENTS:
            track.link_down = True
        elif event.event == "connected":
            if track.link_down:  # a reconnect: the device starts up again, from waiting
                track.start_ns, track.samples_since_start = now_ns, 0
            track.link_down = False
        elif event.event == "silent":
            track.driver_silent = True
        elif event.event == "resumed":
            track.driver_silent = False
        # other events carry nothing the monitor shows

    def observe_stats(self, device_id: str, drops: Mapping[str, int]) -> None:
        """The recorder's drop counts of ``device_id``, totals so far by where they were lost
        (Recorder.drop_counts: "queue_full", "preview"); they replace the previous ones."""
        track = self._tracks.get(device_id)
        if track is None:
            raise UsageError(f"no device {device_id!r} is expected or observed by the monitor")
        track.recorder = {str(k): int(v) for k, v in drops.items()}

    # ---- output ----------------------------------------------------------------------------------
    def health(self, now_ns: int) -> dict[str, DeviceHealth]:
        """Every known device's health at ``now_ns``, by device id (in the order they became known)."""
        return {device_id: self._health(device_id, track, now_ns) for device_id, track in self._tracks.items()}

    def flags(self, now_ns: int) -> list[AlgorithmFlag]:
        """The flags raised since the previous call (see the module docstring): the AHRS and contact
        changes in the order the samples showed them, then the link changes seen at ``now_ns``."""
        out, self._pending = self._pending, []
        for device_id, track in self._tracks.items():
            link = self._link(track, now_ns)
            before, track.reported_link = track.reported_link, link
            if link == before:
                continue
            if link in ("silent", "unplugged"):
                track.alarmed = True
                out.append(AlgorithmFlag("device_silent", "error", _alarm_text(device_id, track, link, now_ns),
                                         device_id))
            elif link == "streaming" and track.alarmed:  # also after unplugged -> waiting -> streaming
                track.alarmed = False
                out.append(AlgorithmFlag("device_back", "info", f"{device_id} is streaming again.", device_id))
        return out

    # ---- internals -------------------------------------------------------------------------------
    def _track(self, device_id: str, kind: str, now_ns: int) -> _Track:
        track = self._tracks.get(device_id)
        if track is None:  # not expected: it is known from its first sample or event on
            track = self._tracks[device_id] = _Track(kind, kind_nominal_hz(kind), now_ns)
        return track

    def _trim(self, track: _Track, now_ns: int) -> None:
        window, oldest = track.window, now_ns - self.window_ns
        while window and window[0].arrival_ns <= oldest:
            window.popleft()

    @staticmethod
    def _count_gaps(track: _Track, sample: Sample) -> None:
        key = (sample.device_id, sample.message)
        last = track.counters.get(key)
        track.counters[key] = sample.counter
        if last is not None and sample.counter - last > 1:
            track.gaps += sample.counter - last - 1
        # a counter that goes back is a device restart: counting starts again from it

    def _contacts(self, device_id: str, track: _Track, contacts: tuple[bool, ...]) -> None:
        before, track.contacts = track.contacts, contacts
        for name, was, now in zip(FOOT_CONTACTS, before or (False,) * len(contacts), contacts):
            if was != now:
                self._pending.append(AlgorithmFlag(
                    "contact_latched", "info", f"{device_id}: {name} contact {'on' if now else 'off'}.",
                    device_id, 1.0 if now else 0.0))

    def _ahrs(self, device_id: str, track: _Track, initialising: bool) -> None:
        if initialising == track.ahrs_initialising:
            return
        track.ahrs_initialising = initialising
        text = (f"{device_id}: the orientation filter is initialising; its orientation is not settled yet."
                if initialising else f"{device_id}: the orientation filter has converged.")
        self._pending.append(AlgorithmFlag(AHRS_INITIALISING, "warning" if initialising else "info", text,
                                           device_id, 1.0 if initialising else 0.0))

    def _silence_limit_ns(self, track: _Track) -> int:
        if self.silence_s is not None:
            return int(self.silence_s * NS_PER_S)
        if track.nominal_hz is None:
            return int(MIN_SILENCE_S * NS_PER_S)
        return int(max(MIN_SILENCE_S, SILENCE_PERIODS / track.nominal_hz) * NS_PER_S)

    def _link(self, track: _Track, now_ns: int) -> str:
        if track.link_down:
            return "unplugged"
        if track.samples_since_start == 0:
            return "waiting" if now_ns - track.start_ns < self.startup_ns else "unplugged"
        assert track.last_arrival_ns is not None
        if track.driver_silent or now_ns - track.last_arrival_ns > self._silence_limit_ns(track):
            return "silent"
        return "streaming"

    def _health(self, device_id: str, track: _Track, now_ns: int) -> DeviceHealth:
        recent = [a for a in track.window if a.arrival_ns > now_ns - self.window_ns]
        drops = dict(track.recorder)
        if track.kind not in COUNTER_NUMBERS_DATAGRAMS:
            drops["gaps"] = track.gaps
        return DeviceHealth(
            device_id=device_id, kind=track.kind, link=self._link(track, now_ns), samples=track.samples,
            rate_hz=_rate_hz(recent, track.samples), nominal_hz=track.nominal_hz,
            latency_ms=_latency_ms(recent, track.window),
            silent_s=None if track.last_arrival_ns is None else (now_ns - track.last_arrival_ns) / NS_PER_S,
            drops=drops, contacts=track.contacts, acceleration=track.acceleration, rate_of_turn=track.rate_of_turn)


def _rate_hz(recent: list[_Arrival], samples: int) -> float | None:
    if samples < 2:
        return None
    if len(recent) < 2:
        return 0.0
    span = recent[-1].sample_ns - recent[0].sample_ns
    return (len(recent) - 1) * NS_PER_S / span if span > 0 else None


def _latency_ms(recent: list[_Arrival], window: deque) -> float | None:
    """Median latency of the window; of the latest sample once the window emptied (a silent device
    keeps showing how late it was, not nothing)."""
    values = [a.latency_ns for a in recent if a.latency_ns is not None]
    if not values:
        values = [a.latency_ns for a in list(window)[-1:] if a.latency_ns is not None]
    return median(values) / 1e6 if values else None


def _alarm_text(device_id: str, track: _Track, link: str, now_ns: int) -> str:
    if link == "unplugged" and track.link_down:
        return f"{device_id} is unplugged: its transport reported the link down."
    if link == "unplugged":
        return f"{device_id} delivered nothing within {(now_ns - track.start_ns) / NS_PER_S:.1f} s of its start."
    assert track.last_arrival_ns is not None
    return f"{device_id} fell silent: no sample for {(now_ns - track.last_arrival_ns) / NS_PER_S:.2f} s."

"""Online estimate of a device clock against the session clock, robust to network jitter.

Model: a sample stamped ``d`` by the device (ns) arrives at session time

    arrival = d + offset + drift * (d - reference) + delay,        delay >= 0, heavy-tailed

where ``reference`` is the device time of the first point since the estimator (re)started. The
delay (transport latency, a descheduled reader, a serial chunk that completes late) only ever adds
time, so the true line is the LOWER ENVELOPE of the points ``r = arrival - d`` over ``x = d -
reference``, not their mean. The estimator keeps, per window of ``window_s`` device seconds, the
single point of least ``r`` (the least-delayed sample of that window), and fits a line through
those window minima by Theil-Sen (median of pairwise slopes, median intercept): a window whose
every sample was late moves neither the slope nor the intercept while fewer than half the windows
are. Memory is bounded: at most ``max_windows`` minima and MAX_CANDIDATES jump candidates.

A device clock that jumps (a reset, a wrap the codec did not unwrap) puts every later point far off
the line, on either side. A point off by more than ``jump_threshold_s`` is a jump candidate; it is
placed at its arrival time and kept out of the fit. When candidates have kept coming for
``jump_confirm_s`` of arrival time (at least ``jump_confirm_points`` of them) with no point back on
the line in between, the jump is confirmed: counted in ``jumps``, and the fit restarts from the
first candidate. A run of late points that ends (a stalled network delivering its backlog) is
forgotten without a restart.

Devices without a clock (``device_time_ns`` None, e.g. SlimeVR) are placed at their arrival time.
The clock arrives as arguments (sans-I/O): nothing here reads time.

Reading offsets. A device clock need not start anywhere near the session's zero: the WitMotion
board's time is its RTC date (ns since 1970), the MTi's SampleTimeFine counts from its power-up,
so ``offset_ns`` is often a number like -1.7e18 ns that says nothing by itself. The estimate
therefore also keeps its first point (``first_device_ns``, ``first_offset_ns``: the first sample's
device time and its session minus device time, kept across jumps), and describe_device_clock()
gives a summary the device clock's start in words (a date, or a span since the device's zero) and
the fitted offsets relative to that first-sample offset, in ms: the first sample's delay, the
drift over the session, and any jump show there as the small numbers they are.
"""
from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np

from core.errors import UsageError

NS_PER_S = 1_000_000_000
PPM = 1e-6
# Jump candidates kept to restart the fit from: jump_confirm_s (0.2 s) of a 400 Hz device is 80; the
# cap only bounds memory if the settings ask for very long confirmations.
MAX_CANDIDATES = 1024


@dataclass(frozen=True)
class ClockSettings:
    """How the estimator fits and when it decides a device clock jumped.

    window_s: device seconds per window; each keeps its least-delayed point. Half a second holds
      50-200 samples at the rates of the supported devices (60-400 Hz), enough that the least delayed
      of them is within tens of microseconds of the envelope under millisecond jitter.
    max_windows: window minima kept for the fit (bounded memory): 120 x 0.5 s = the last minute,
      long enough to resolve a few ppm of crystal drift, short enough to follow its temperature drift.
    settle_windows: closed windows after which the estimate counts as fully confident.
    jump_threshold_s: a point this far off the fitted line (either side) is a jump candidate. Above
      any plausible network delay (Wi-Fi stalls of a few hundred ms), far below a clock reset.
    jump_confirm_s / jump_confirm_points: how long (arrival time) and how many candidates in a row
      confirm a jump, so that a burst of backlog after a stall is not mistaken for one.
    """

    window_s: float = 0.5
    max_windows: int = 120
    settle_windows: int = 6
    jump_threshold_s: float = 0.5
    jump_confirm_s: float = 0.2
    jump_confirm_points: int = 5

    def __post_init__(self) -> None:
        if not self.window_s > 0:
            raise UsageError(f"window_s must be positive, got {self.window_s}")
        if self.max_windows < 2:
            raise UsageError(f"max_windows must be at least 2 (a line needs two points), got {self.max_windows}")
        if self.settle_windows < 1:
            raise UsageError(f"settle_windows must be at least 1, got {self.settle_windows}")
        if not self.jump_threshold_s > 0:
            raise UsageError(f"jump_threshold_s must be positive, got {self.jump_threshold_s}")
        if self.jump_confirm_s < 0:
            raise UsageError(f"jump_confirm_s must be >= 0, got {self.jump_confirm_s}")
        if self.jump_confirm_points < 1:
            raise UsageError(f"jump_confirm_points must be at least 1, got {self.jump_confirm_points}")


@dataclass(frozen=True)
class ClockEstimate:
    """The fitted relation session = device + offset_ns + drift_ppm * 1e-6 * (device - reference_device_ns).

    offset_ns: session minus device time at the reference (the first device time since the last
      (re)start of the fit); offset_now_ns: the same at the latest device time seen.
    residual_ns: robust spread (1.4826 x median absolute deviation) of the window minima about the line.
    points: points added since the (re)start; windows: closed windows in the fit;
    jumps: confirmed device clock jumps; outliers: points kept out of the fit as jump candidates;
    confidence: 0..1, closed windows over settings.settle_windows;
    device_clock: False for a device without a clock (then session time = arrival time);
    first_device_ns / first_offset_ns: the device time of the very first point given (kept across
      jumps and restarts of the fit) and its session (arrival) minus device time: the offset as the
      first sample alone shows it, the reference that describe_device_clock() reads offsets
      against. None for a device without a clock (and in estimates written before they existed).
    """

    offset_ns: int
    drift_ppm: float
    reference_device_ns: int | None
    offset_now_ns: int
    points: int
    windows: int
    residual_ns: float
    jumps: int
    outliers: int
    confidence: float
    device_clock: bool = True
    first_device_ns: int | None = None
    first_offset_ns: int | None = None

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class _Window:
    index: int
    x: float = 0.0  # device ns since the reference of the least-delayed point
    r: float = float("inf")  # its arrival minus device time, ns, less the estimator's _base_ns


@dataclass
class _Fit:
    intercept: float  # r at x = 0, ns (relative to the estimator's _base_ns, as the windows' r)
    slope: float  # dimensionless (ns per ns)
    residual: float = 0.0


def theil_sen(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """(intercept, slope, robust residual spread) of the Theil-Sen line through (x, y).

    Slope: the median of the slopes of all pairs with distinct x; intercept: the median of
    y - slope * x; spread: 1.4826 x the median absolute residual (a normal sigma's estimate).
    """
    if len(x) < 2:
        raise UsageError("a line needs at least two points")
    i, j = np.triu_indices(len(x), k=1)
    dx = x[j] - x[i]
    keep = dx != 0
    slope = float(np.median((y[j] - y[i])[keep] / dx[keep])) if keep.any() else 0.0
    residual = y - slope * x
    intercept = float(np.median(residual))
    spread = float(1.4826 * np.median(np.abs(residual - intercept)))
    return intercept, slope, spread


class ClockEstimator:
    """One device clock against the session clock (see the module docstring); O(1) memory."""

    def __init__(self, settings: ClockSettings | None = None) -> None:
        self.settings = settings or ClockSettings()
        self._window_ns = self.settings.window_s * NS_PER_S
        self._threshold_ns = self.settings.jump_threshold_s * NS_PER_S
        self._confirm_ns = self.settings.jump_confirm_s * NS_PER_S
        self.jumps = 0
        self.outliers = 0
        self.clockless_points = 0
        self.first_device_ns: int | None = None  # the first point ever given (see ClockEstimate)
        self.first_offset_ns: int | None = None
        self._last_device_ns: int | None = None
        self._candidates: deque[tuple[int, int]] = deque(maxlen=MAX_CANDIDATES)
        self._candidate_start_ns = 0  # arrival of the first candidate of the current run
        self._restart()

    def _restart(self) -> None:
        self.reference_device_ns: int | None = None
        # arrival minus device time of the reference point, exact: the fit works on r less this, so
        # its floats stay small (a calendar device clock makes r about -1.7e18 ns, where a float64
        # resolves only 256 ns) and offsets come back as exact integers plus a small fitted part
        self._base_ns = 0
        self.points = 0
        self._windows: deque[_Window] = deque(maxlen=self.settings.max_windows)
        self._current: _Window | None = None
        self._fit: _Fit | None = None

    # --- input --------------------------------------------------------------------------------

    def add(self, device_time_ns: int | None, arrival_ns: int) -> None:
        """One sample: its device time (None: the device has no clock) and its arrival session time."""
        self.place(device_time_ns, arrival_ns)

    def place(self, device_time_ns: int | None, arrival_ns: int) -> int:
        """add() the point and return its session time: on the fitted line, or the arrival time for
        a device without a clock and for a jump candidate (whose device time cannot be trusted yet)."""
        if device_time_ns is None:
            self.clockless_points += 1
            return arrival_ns
        if self.first_device_ns is None:
            self.first_device_ns, self.first_offset_ns = device_time_ns, arrival_ns - device_time_ns
        fit = self._fit
        if fit is not None:
            x = device_time_ns - self.reference_device_ns  # type: ignore[operator]
            off = (arrival_ns - device_time_ns - self._base_ns) - (fit.intercept + fit.slope * x)
            if off > self._threshold_ns or off < -self._threshold_ns:
                self._candidate(device_time_ns, arrival_ns)
                return arrival_ns
            if self._candidates:
                self._candidates.clear()  # a point back on the line: the run was late traffic, not a jump
            self._take(device_time_ns, arrival_ns, x)
            return device_time_ns + self._base_ns + int(round(fit.intercept + fit.slope * x))
        self._take(device_time_ns, arrival_ns, 0 if self.reference_device_ns is None
                   else device_time_ns - self.reference_device_ns)
        return self.to_session(device_time_ns)

    def _take(self, device_time_ns: int, arrival_ns: int, x: int) -> None:
        if self.reference_device_ns is None:
            self.reference_device_ns = device_time_ns
            self._base_ns = arrival_ns - device_time_ns
            x = 0
        self.points += 1
        self._last_device_ns = device_time_ns
        r = arrival_ns - device_time_ns - self._base_ns
        index = int(x // self._window_ns)
        current = self._current
        if current is None:
            current = self._current = _Window(index)
        elif index > current.index:
            self._windows.append(current)
            current = self._current = _Window(index)
            self._refit()
        # a reordered point of an older window is folded into the open one: its (x, r) pair is kept whole
        if r < current.r:
            current.x, current.r = float(x), float(r)
            if self._fit is None or len(self._windows) < 2:
                self._refit()

    def _candidate(self, device_time_ns: int, arrival_ns: int) -> None:
        self.outliers += 1
        if not self._candidates:
            self._candidate_start_ns = arrival_ns
        self._candidates.append((device_time_ns, arrival_ns))
        if (len(self._candidates) >= self.settings.jump_confirm_points
                and arrival_ns - self._candidate_start_ns >= self._confirm_ns):
            self.jumps += 1
            run = list(self._candidates)
            self._candidates.clear()
            self._restart()
            for d, a in run:
                self._take(d, a, 0 if self.reference_device_ns is None else d - self.reference_device_ns)

    def _refit(self) -> None:
        """Line through the closed windows' minima; before two are closed, a flat line at the least r."""
        windows = list(self._windows)
        if len(windows) >= 2:
            x = np.fromiter((w.x for w in windows), float, len(windows))
            r = np.fromiter((w.r for w in windows), float, len(windows))
            self._fit = _Fit(*theil_sen(x, r))
            return
        least = min((w.r for w in windows + [self._current] if w is not None), default=None)
        if least is not None and least != float("inf"):
            self._fit = _Fit(least, 0.0)

    # --- output -------------------------------------------------------------------------------

    def to_session(self, device_time_ns: int) -> int:
        """Session time of a device time on the current line (UsageError before any point)."""
        fit = self._fit
        if fit is None or self.reference_device_ns is None:
            raise UsageError("no clock estimate yet: add() a point with a device time first")
        x = device_time_ns - self.reference_device_ns
        return device_time_ns + self._base_ns + int(round(fit.intercept + fit.slope * x))

    def estimate(self) -> ClockEstimate | None:
        """The current fit, or None before any point; a device without a clock gets device_clock False."""
        fit = self._fit
        if fit is None or self.reference_device_ns is None:
            if self.clockless_points:
                return ClockEstimate(0, 0.0, None, 0, self.clockless_points, 0, 0.0, self.jumps,
                                     self.outliers, 0.0, device_clock=False)
            return None
        last_x = (self._last_device_ns or self.reference_device_ns) - self.reference_device_ns
        return ClockEstimate(
            offset_ns=self._base_ns + int(round(fit.intercept)),
            drift_ppm=fit.slope / PPM,
            reference_device_ns=self.reference_device_ns,
            offset_now_ns=self._base_ns + int(round(fit.intercept + fit.slope * last_x)),
            points=self.points,
            windows=len(self._windows),
            residual_ns=fit.residual,
            jumps=self.jumps,
            outliers=self.outliers,
            confidence=min(1.0, len(self._windows) / self.settings.settle_windows),
            first_device_ns=self.first_device_ns,
            first_offset_ns=self.first_offset_ns,
        )

    def buffer_sizes(self) -> dict[str, int]:
        """Lengths of the internal buffers (bounded whatever the number of points)."""
        return {"windows": len(self._windows), "candidates": len(self._candidates)}


# --- offsets for people ----------------------------------------------------------------------------

# Device times in this range are read as calendar dates (ns since 1970, UTC): 2000-01-01 to 2100-01-01.
# A counter since power-up never reaches 30 years; a board RTC that was never set starts in 2000.
CALENDAR_FROM_NS = 946_684_800 * NS_PER_S
CALENDAR_TO_NS = 4_102_444_800 * NS_PER_S
NS_PER_MS = 1_000_000


def readable_span(ns: int) -> str:
    """A signed duration for people, largest unit first, to the millisecond: "4 d 23 h 18 min 40.000 s"."""
    sign = "-" if ns < 0 else ""
    ms = (abs(int(ns)) + NS_PER_MS // 2) // NS_PER_MS
    days, ms = divmod(ms, 86_400_000)
    hours, ms = divmod(ms, 3_600_000)
    minutes, ms = divmod(ms, 60_000)
    parts = [f"{days} d"] if days else []
    if days or hours:
        parts.append(f"{hours} h")
    if days or hours or minutes:
        parts.append(f"{minutes} min")
    parts.append(f"{ms / 1000:.3f} s")
    return sign + " ".join(parts)


def readable_device_time(device_ns: int) -> str:
    """A device time for people: a UTC date where it reads as one (CALENDAR_FROM_NS..CALENDAR_TO_NS,
    e.g. a WitMotion board's RTC), else the span since the device clock's zero (a counter since
    power-up, e.g. the MTi's SampleTimeFine)."""
    device_ns = int(device_ns)
    if CALENDAR_FROM_NS <= device_ns < CALENDAR_TO_NS:
        seconds, rest = divmod(device_ns, NS_PER_S)
        stamp = datetime.fromtimestamp(seconds, tz=UTC)
        return f"{stamp:%Y-%m-%d %H:%M:%S}.{rest // NS_PER_MS:03d} UTC (a calendar clock)"
    return f"{readable_span(device_ns)} since the device clock's zero"


def describe_device_clock(estimate: dict | None, first_device_ns: int | None = None,
                          first_offset_ns: int | None = None) -> dict[str, Any]:
    """What a summary prints about a device clock beside its estimate (the JSON of a ClockEstimate).

    The first point is the estimate's own (first_device_ns / first_offset_ns) where it has one,
    else the one given (a session's first sample with a device time: its device time and session
    minus device time). Returns, all None for a device without a clock or without any point:

    - device_clock_start: the device time of the first sample in words (readable_device_time): when
      the device's clock stood at the session's first sample;
    - first_sample_offset_ns: session minus device time of that sample, exact: the offset as one
      sample shows it, huge whenever the device clock counts from far away;
    - clock_offset_vs_first_ms: the fitted offset_ns minus first_sample_offset_ns, in ms. Without a
      jump the fit's reference is that same sample, so this is minus its delay over the fitted line
      (small: a fraction of a ms on serial, a few ms over Wi-Fi); after a jump it shows the jump;
    - clock_offset_now_vs_first_ms: offset_now_ns (the fit at the latest device time) minus
      first_sample_offset_ns, in ms: the above plus the drift over the session.
    """
    out: dict[str, Any] = {"device_clock_start": None, "first_sample_offset_ns": None,
                           "clock_offset_vs_first_ms": None, "clock_offset_now_vs_first_ms": None}
    estimate = estimate if isinstance(estimate, dict) else {}
    if estimate.get("device_clock") is False:
        return out
    own_device, own_offset = estimate.get("first_device_ns"), estimate.get("first_offset_ns")
    if _is_int(own_device) and _is_int(own_offset):
        first_device_ns, first_offset_ns = own_device, own_offset
    if not (_is_int(first_device_ns) and _is_int(first_offset_ns)):
        return out
    out["device_clock_start"] = readable_device_time(first_device_ns)  # type: ignore[arg-type]
    out["first_sample_offset_ns"] = int(first_offset_ns)  # type: ignore[arg-type]
    for key, name in (("offset_ns", "clock_offset_vs_first_ms"), ("offset_now_ns", "clock_offset_now_vs_first_ms")):
        value = estimate.get(key)
        if _is_int(value):
            out[name] = round((value - first_offset_ns) / NS_PER_MS, 3)  # type: ignore[operator]
    return out


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)

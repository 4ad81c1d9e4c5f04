"""``inspect SESSION --report OUT.html``: a session's quality on one self-contained HTML page.

The page is meant to travel by e-mail: the PNG plots are inlined as base64 data URIs, every text is
HTML-escaped, there is no external asset. It holds:

- a header: the session file, the tool that recorded it and the one that wrote the report, start
  time, subject, duration, whether the file had to be recovered, the reader's problems;
- per device the numbers of ingest.session_reader.summarize (samples, measured rate, counter gaps,
  duplicates, stale packets, drops by reason, link events) beside what this module measures on the
  samples themselves (``device_timing``): the nominal rate (the device clock's typical sample
  interval), gaps in the sample times and the samples they lost, decode errors (the recorder's
  final stats), samples with non-finite values; one PNG per device: the inter-sample interval over
  session time (gaps stand out as spikes) and the clock, i.e. the recorded clock estimates' fitted
  offset relative to the first sample's offset (ingest.clock.describe_device_clock), in ms, with
  every sample's arrival minus device time (the estimate is their lower envelope);
- body data where the session has some (ingest.motion_files.motion_from_session: the calibrated
  trackers, else the xsens-mvn stream): foot skating per foot (fusion.metrics.foot_skating_cm on
  the contact frames: the stream's own contacts, else body.contacts' detected ones) and jitter per
  joint group as the mean |jerk| (fusion.metrics.jerk: the third time derivative of the joint
  positions, m/s^3), with a PNG of the foot heights and contact flags; else one sentence;
- findings in words with a severity (error, warning, info), so an operator sees at a glance what
  is wrong.

``write_session_report`` returns the report's numbers as a JSON-able dict (no NaN: a number that
cannot be computed is None and a finding says why). Gaps are judged on the device clock where the
device has one: its ticks are whole sample periods, so an interval over GAP_FACTOR periods lost
round(interval / period) - 1 samples. A device without a clock (SlimeVR) has only arrival times,
which bunch and stall on a network without any loss: there, long intervals are reported as arrival
stalls and no loss is claimed.
"""
from __future__ import annotations

import base64
import html
import io
import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.conventions import FOOT_CONTACTS, NS_PER_S, SMPL_JOINTS
from core.errors import InputError, UsageError
from core.files import atomic_output
from core.samples import SENSOR_FIELDS
from core.version import tool_version
from ingest.clock import ClockSettings, describe_device_clock

# ---- thresholds, and where each number comes from ----------------------------------------------
# An interval over this many nominal periods on the device clock lost at least one sample: device
# clocks tick whole periods (MVN's ms-rounded 16/17 ms at 60 Hz stays far below 1.5 x 16.7 ms).
GAP_FACTOR = 1.5
# Without a device clock only arrival times exist: SlimeVR bundles and Wi-Fi bursts deliver samples
# 0 to 3 periods apart with nothing lost; an interval over 4 mean periods is reported as a stall.
STALL_FACTOR = 4.0
# Measured against nominal rate: the recorder's own tests accept 2 % (a second of start-up in a
# minute's recording); more means samples were lost or the session clock was stretched.
RATE_TOLERANCE = 0.02
# Crystal oscillators hold about +-50..100 ppm; beyond that the device's stated rate or the host's
# clock is off. The fit corrects it, but it says so. 1 % is no crystal tolerance at all: the device
# sends at another rate than its clock says (or the transport delays data progressively).
DRIFT_WARNING_PPM = 100.0
DRIFT_ERROR_PPM = 10_000.0
# Robust scatter of the clock fit: above 5 ms (a sixth of a 30 Hz Kinect frame) the samples'
# session times are uncertain enough to matter for the time sync with the Kinect fits.
CLOCK_RESIDUAL_WARNING_MS = 5.0
# Mean foot skating above the 3.6-3.8 cm that the COUCH supplementary's table 3 reports for
# synthesized motion: a recording should not slide more than synthesis.
SKATING_WARNING_CM = 4.0
# Points per plotted series: beyond it the series is thinned evenly (a 240 Hz hour is 864,000).
MAX_PLOT_POINTS = 20_000
MAX_LABELLED_STREAMS = 6  # legend entries per interval plot; further streams are drawn unlabelled
SEVERITIES = ("error", "warning", "info")
LINK_TROUBLE = ("disconnected", "silent", "reconnect_failed")  # link events that mean missing data
JITTER_GROUPS: dict[str, tuple[str, ...]] = {
    "spine and head": ("pelvis", "spine1", "spine2", "spine3", "neck", "head"),
    "left leg": ("left_hip", "left_knee", "left_ankle", "left_foot"),
    "right leg": ("right_hip", "right_knee", "right_ankle", "right_foot"),
    "left arm": ("left_collar", "left_shoulder", "left_elbow", "left_wrist", "left_hand"),
    "right arm": ("right_collar", "right_shoulder", "right_elbow", "right_wrist", "right_hand"),
}
FEET = {"left": ("left_heel", "left_toe"), "right": ("right_heel", "right_toe")}
JITTER_MEASURE = ("mean |jerk| over frames and the group's joints: the third time derivative of the "
                  "joint positions (fusion.metrics.jerk), m/s^3")
TRACKER_NOTE = ("loose trackers give orientations only: the root is held at a standing height, so foot skating "
                "here is the foot motion that the joint rotations make, not a slide over the floor")
SKATING_MEASURE = ("mean 3-D distance of each planted heel (ankle joint) and toe (foot joint) from the "
                   "mean position of its contact run, over the contact frames (fusion.metrics.foot_skating_cm), cm")


# ---- the typed seams ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Finding:
    """One thing an operator should know: severity (SEVERITIES), what it is about, in words."""

    severity: str
    subject: str
    text: str

    def __post_init__(self) -> None:
        if self.severity not in SEVERITIES:
            raise UsageError(f"severity must be one of {', '.join(SEVERITIES)}, not {self.severity!r}")


@dataclass(frozen=True)
class StreamTiming:
    """The sample times of one stream of a device (one sub-device, message type and sensor set).

    clock: "device" (intervals on the device clock) or "arrival" (no device clock: session times,
    which are arrival times). period_s: the typical interval (the mean of the intervals within half
    and one and a half times their median), None with fewer than two samples. gaps: intervals over
    GAP_FACTOR periods ("device") or STALL_FACTOR periods ("arrival", stalls). lost: samples lost in
    the gaps (None on arrival times: a stall need not lose anything). backward_steps: intervals
    that do not advance (a clock step back, samples of one datagram). clock_steps: device-clock
    intervals that the session clock did not see pass (a device clock jump forward, not a gap).
    """

    name: str
    samples: int
    clock: str
    period_s: float | None
    gaps: int
    lost: int | None
    longest_s: float | None
    backward_steps: int
    clock_steps: int


@dataclass(frozen=True)
class DeviceTiming:
    """The streams of a device together: nominal rate (the sum of its streams' 1/period on the
    device clock; None for a device without a clock), gaps and lost samples summed over the clocked
    streams, arrival stalls (the most of any stream without a clock), the longest interval."""

    streams: tuple[StreamTiming, ...]
    nominal_rate_hz: float | None
    gaps: int
    lost: int | None
    stalls: int
    longest_interval_ms: float | None

    def to_json(self) -> dict:
        out = asdict(self)
        out["streams"] = [asdict(s) for s in self.streams]
        return _clean(out)


@dataclass(frozen=True)
class DeviceData:
    """What the report reads from a device's channels beyond summarize's counts.

    streams: stream name -> (device_ns or None, session_ns, arrival_ns) int64 arrays in file order;
    first_clocked: (device ns, session minus device ns) of the earliest sample with a device time;
    clock_updates: the recorded estimates (each with its "session_time_ns"); link_events: (session
    ns, event name); non_finite: samples holding a NaN or infinite value."""

    streams: Mapping[str, tuple[np.ndarray | None, np.ndarray, np.ndarray]]
    first_clocked: tuple[int, int] | None
    clock_updates: tuple[dict, ...]
    link_events: tuple[tuple[int, str], ...]
    non_finite: int


# ---- small helpers --------------------------------------------------------------------------------
def _number(value: Any, digits: int = 3) -> float | None:
    """A finite float rounded for people, else None (what JSON and the page show as unknown)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return None
    value = float(value)
    return round(value, digits) if math.isfinite(value) else None


def _clean(value: Any) -> Any:
    """``value`` with numpy scalars as Python numbers and non-finite floats as None (JSON-able)."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


# ---- timing: pure ---------------------------------------------------------------------------------
def typical_period(intervals: np.ndarray) -> float | None:
    """The typical of positive intervals: the mean of those within 0.5..1.5 x their median (so a
    ms-rounded 16/17 ms clock reads 16.67 ms and gaps do not pull it); None when none is positive."""
    positive = np.asarray(intervals, dtype=np.float64)
    positive = positive[np.isfinite(positive) & (positive > 0)]
    if positive.size == 0:
        return None
    median = float(np.median(positive))
    core = positive[(positive >= 0.5 * median) & (positive <= 1.5 * median)]
    return float(core.mean())


def stream_timing(name: str, device_ns: np.ndarray | None, session_ns: np.ndarray) -> StreamTiming:
    """The timing of one stream (StreamTiming) from its samples' device times (None: no device
    clock) and session times, both int ns in file order."""
    session = np.asarray(session_ns, dtype=np.int64)
    count = int(session.size)
    if count < 2:
        return StreamTiming(name, count, "arrival" if device_ns is None else "device", None, 0,
                            None if device_ns is None else 0, None, 0, 0)
    if device_ns is None:
        intervals = np.diff(session) / NS_PER_S
        period = float((session.max() - session.min()) / NS_PER_S / (count - 1)) or None
        stalls = intervals > STALL_FACTOR * period if period else np.zeros(intervals.shape, bool)
        return StreamTiming(name, count, "arrival", period, int(stalls.sum()), None,
                            float(intervals.max()), int((intervals <= 0).sum()), 0)
    device = np.asarray(device_ns, dtype=np.int64)
    if device.shape != session.shape:
        raise UsageError(f"stream {name}: {device.size} device times for {count} session times")
    intervals = np.diff(device) / NS_PER_S
    session_intervals = np.diff(session) / NS_PER_S
    period = typical_period(intervals)
    # a forward jump of the device clock is no gap: the session clock did not see that time pass (by
    # more than the clock estimator's jump threshold; smaller differences are the recorder holding a
    # sample at its predecessor's session time so that the channel stays in order)
    clock_steps = (intervals > 0) & (intervals - session_intervals > ClockSettings().jump_threshold_s)
    forward = (intervals > 0) & ~clock_steps
    if period is None:
        gaps = np.zeros(intervals.shape, bool)
        lost = 0
    else:
        gaps = forward & (intervals > GAP_FACTOR * period)
        lost = int(np.maximum(np.round(intervals[gaps] / period) - 1, 0).sum())
    longest = float(intervals[forward].max()) if forward.any() else None
    return StreamTiming(name, count, "device", period, int(gaps.sum()), lost, longest,
                        int((intervals <= 0).sum()), int(clock_steps.sum()))


def device_timing(streams: Mapping[str, tuple[np.ndarray | None, np.ndarray]]) -> DeviceTiming:
    """A device's timing from its streams {name: (device_ns or None, session_ns)}."""
    timings = tuple(stream_timing(name, device, session) for name, (device, session) in streams.items())
    clocked = [t for t in timings if t.clock == "device"]
    rates = [1.0 / t.period_s for t in clocked if t.period_s]
    longest = [t.longest_s for t in timings if t.longest_s is not None]
    return DeviceTiming(
        streams=timings,
        nominal_rate_hz=float(sum(rates)) if rates else None,
        gaps=sum(t.gaps for t in clocked),
        lost=sum(t.lost or 0 for t in clocked) if clocked else None,
        # a device's arrival streams come in the same datagrams: their stalls coincide, count them once
        stalls=max((t.gaps for t in timings if t.clock == "arrival"), default=0),
        longest_interval_ms=max(longest) * 1e3 if longest else None,
    )


def clock_series(updates: Iterable[Mapping], first_device_ns: int | None = None,
                 first_offset_ns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(session time s, fitted offset at the latest sample relative to the first sample's offset,
    ms) of every recorded clock estimate that has one (ingest.clock.describe_device_clock's
    clock_offset_now_vs_first_ms): a drift is a slope, a jump a step."""
    times, offsets = [], []
    for update in updates:
        at = update.get("session_time_ns")
        described = describe_device_clock(dict(update), first_device_ns, first_offset_ns)
        value = described["clock_offset_now_vs_first_ms"]
        if isinstance(at, int) and value is not None and math.isfinite(value):
            times.append(at / NS_PER_S)
            offsets.append(value)
    return np.asarray(times, dtype=np.float64), np.asarray(offsets, dtype=np.float64)


# ---- findings: pure -------------------------------------------------------------------------------
def session_findings(summary: Mapping) -> list[Finding]:
    """What is wrong with the file as a whole (summarize's output)."""
    out = []
    if summary.get("recovered"):
        out.append(Finding("warning", "session", "the file was not finished (the recorder was killed or crashed): "
                           "it was recovered by scanning its records, and data after its last flushed chunk is lost"))
    for problem in summary.get("problems", ()):
        out.append(Finding("warning", "session", str(problem)))
    if not summary.get("devices"):
        out.append(Finding("error", "session", "the session holds no device"))
    return out


def _clock_findings(device_id: str, clock: Any) -> list[Finding]:
    if not isinstance(clock, Mapping) or clock.get("device_clock") is False:
        return []
    out = []
    drift = clock.get("drift_ppm")
    if isinstance(drift, (int, float)) and not isinstance(drift, bool):
        if not math.isfinite(drift):
            out.append(Finding("warning", device_id, f"{device_id}: the clock estimate's drift is {drift}, not a number"))
        else:
            severity = ("error" if abs(drift) > DRIFT_ERROR_PPM else "warning" if abs(drift) > DRIFT_WARNING_PPM
                        else "info")
            out.append(Finding(severity, device_id, f"{device_id}: clock drift {drift:.0f} ppm"
                               + ("" if severity == "info" else f" (beyond the {DRIFT_WARNING_PPM:.0f} ppm of a crystal: "
                                  "the device's rate or the host clock is off)")))
    jumps = clock.get("jumps")
    if isinstance(jumps, int) and jumps > 0:
        out.append(Finding("warning", device_id, f"{device_id}: the device clock jumped {_plural(jumps, 'time')} "
                                                 "(a reset or an unwrapped counter): the fit restarted after each"))
    residual = clock.get("residual_ns")
    if isinstance(residual, (int, float)) and math.isfinite(residual) and residual / 1e6 > CLOCK_RESIDUAL_WARNING_MS:
        out.append(Finding("warning", device_id, f"{device_id}: clock fit scatter {residual / 1e6:.1f} ms (over "
                                                 f"{CLOCK_RESIDUAL_WARNING_MS:.0f} ms): its samples' session times are uncertain"))
    return out


def _timing_findings(device_id: str, info: Mapping, timing: DeviceTiming) -> list[Finding]:
    out = []
    counter_gaps = int(info.get("gaps") or 0)
    if timing.gaps or counter_gaps:
        text = f"{device_id}: {_plural(timing.gaps or counter_gaps, 'gap')}"
        if timing.lost:
            text += f", {timing.lost} samples lost"
        if timing.longest_interval_ms is not None and timing.gaps:
            text += f" (longest interval {timing.longest_interval_ms:.0f} ms)"
        if timing.gaps and counter_gaps != timing.gaps:
            text += f"; the decoder counted {_plural(counter_gaps, 'counter gap')}"
        out.append(Finding("warning", device_id, text))
    if timing.stalls:
        out.append(Finding("info", device_id, f"{device_id}: {_plural(timing.stalls, 'arrival stall')} up to "
                           f"{timing.longest_interval_ms:.0f} ms (no device clock: whether samples were lost is not known)"))
    rate, nominal, samples = info.get("rate_hz"), timing.nominal_rate_hz, int(info.get("samples") or 0)
    if isinstance(rate, (int, float)) and nominal and samples > 1:
        sent = rate * (samples - 1 + (timing.lost or 0)) / (samples - 1)  # the lost samples explain their share
        if abs(sent / nominal - 1) > RATE_TOLERANCE:
            out.append(Finding("warning", device_id, f"{device_id}: measured {rate:.1f} samples/s in session time, its "
                               f"own clock says {nominal:.1f}/s ({abs(sent / nominal - 1):.0%} apart, lost samples "
                               "counted): the session clock ran at another rate than the device's"))
    steps = sum(s.clock_steps for s in timing.streams)
    if steps:
        out.append(Finding("warning", device_id, f"{device_id}: the device clock stepped forward "
                                                 f"{_plural(steps, 'time')} without the session seeing the time pass"))
    return out


def device_findings(device_id: str, info: Mapping, timing: DeviceTiming, *, decode_errors: Mapping | None = None,
                    non_finite: int = 0, link_events: Sequence[tuple[int, str]] = ()) -> list[Finding]:
    """What is wrong with one device: ``info`` is summarize's entry for it, ``timing`` device_timing's;
    link_events (session ns, event) as recorded."""
    samples = int(info.get("samples") or 0)
    if samples == 0:
        raw = int(info.get("raw_chunks") or 0)
        why = f" (its {_plural(raw, 'raw chunk')} gave none)" if raw else ""
        return [Finding("error", device_id, f"{device_id}: no samples recorded{why}")]
    out = []
    if samples == 1:
        out.append(Finding("warning", device_id, f"{device_id}: a single sample: no rate or interval to measure"))
    drops = int(info.get("drops") or 0)
    if drops:
        reasons = info.get("drops_by_reason")
        why = (" (" + ", ".join(f"{k}: {v}" for k, v in reasons.items()) + ")") if isinstance(reasons, Mapping) and reasons else ""
        out.append(Finding("error", device_id, f"{device_id}: {drops} entries dropped before the writer{why}"))
    out += _timing_findings(device_id, info, timing)
    errors = sum(int(v) for v in (decode_errors or {}).values() if isinstance(v, (int, float)) and not isinstance(v, bool))
    if errors:
        kinds = ", ".join(f"{k}: {v}" for k, v in (decode_errors or {}).items())
        out.append(Finding("warning", device_id, f"{device_id}: {errors} decode errors ({kinds})"))
    for key, what in (("duplicates", "repeated"), ("stale", "stale (older than the last)")):
        n = int(info.get(key) or 0)
        if n:
            out.append(Finding("info", device_id, f"{device_id}: the decoder dropped {n} {what} packets"))
    if non_finite:
        verb = "holds" if non_finite == 1 else "hold"
        out.append(Finding("warning", device_id, f"{device_id}: {_plural(non_finite, 'sample')} {verb} NaN or infinite values"))
    last = info.get("last_s")
    for at_ns, event in link_events:
        if event not in LINK_TROUBLE:
            continue
        if isinstance(last, (int, float)) and at_ns / NS_PER_S >= last:
            out.append(Finding("info", device_id, f"{device_id}: link {event} at {at_ns / NS_PER_S:.1f} s, after its last sample"))
        else:
            out.append(Finding("warning", device_id, f"{device_id}: link {event} at {at_ns / NS_PER_S:.1f} s, "
                                                     "in the middle of the recording"))
    return out + _clock_findings(device_id, info.get("clock"))


def sorted_findings(findings: Iterable[Finding]) -> list[Finding]:
    """Errors first, then warnings, then information; in the order found within each."""
    return sorted(findings, key=lambda f: SEVERITIES.index(f.severity))


# ---- body: pure -----------------------------------------------------------------------------------
def foot_skating_by_foot(joints: np.ndarray, contacts: np.ndarray, time: np.ndarray) -> dict:
    """{"left", "right", "both": cm or None, "contact_frames": {point: frames}} from (T, 24, 3)
    joints, (T, 4) contacts in FOOT_CONTACTS order and (T,) s; None where a foot never touches."""
    from fusion.metrics import foot_skating_cm

    contacts = np.asarray(contacts, dtype=bool)
    out: dict[str, Any] = {}
    for foot, points in FEET.items():
        mask = np.zeros_like(contacts)
        for point in points:
            k = FOOT_CONTACTS.index(point)
            mask[:, k] = contacts[:, k]
        out[foot] = _number(foot_skating_cm(joints, mask, time), 2)
    out["both"] = _number(foot_skating_cm(joints, contacts, time), 2)
    out["contact_frames"] = {name: int(contacts[:, k].sum()) for k, name in enumerate(FOOT_CONTACTS)}
    return out


def jitter_by_group(joints: np.ndarray, time: np.ndarray) -> dict[str, float | None]:
    """Mean |jerk| (m/s^3) per JITTER_GROUPS group of (T, 24, 3) joints on (T,) s (T >= 4)."""
    from fusion.metrics import jerk

    magnitude = np.linalg.norm(jerk(joints, time), axis=-1)  # (T-3, 24)
    return {group: _number(magnitude[:, [SMPL_JOINTS.index(j) for j in names]].mean(), 2)
            for group, names in JITTER_GROUPS.items()}


def body_findings(body: Mapping) -> list[Finding]:
    """Foot skating and jitter in words (body_section's numbers)."""
    if not body.get("available"):
        return [Finding("warning" if body.get("error") else "info", "body", str(body.get("reason")))]
    out = []
    skating = body.get("foot_skating_cm") or {}
    both = skating.get("both")
    if both is None:
        out.append(Finding("info", "body", "no foot contact found: foot skating not measured"))
    else:
        severity = "warning" if both > SKATING_WARNING_CM else "info"
        feet = ", ".join(f"{foot} {skating[foot]:.1f} cm" for foot in FEET if skating.get(foot) is not None)
        out.append(Finding(severity, "body", f"foot skating {both:.1f} cm on contact frames ({feet})"
                           + (f": over {SKATING_WARNING_CM:.0f} cm" if severity == "warning" else "")))
    jitter = body.get("jitter_m_s3") or {}
    if jitter:
        worst = max((v, k) for k, v in jitter.items() if v is not None)
        out.append(Finding("info", "body", f"jitter (mean |jerk|) highest on the {worst[1]}: {worst[0]:.0f} m/s^3"))
    for problem in body.get("problems", ()):
        out.append(Finding("warning", "body", problem))
    return out


# ---- reading the session --------------------------------------------------------------------------
def _stream_name(sample) -> str:
    sensors = sample.sensors[0] if len(sample.sensors) == 1 else f"{len(sample.sensors)} sensors"
    return " ".join(part for part in (sample.device_id, sample.message, sensors) if part)


def _finite(sample) -> bool:
    for name in SENSOR_FIELDS:
        value = getattr(sample, name, None)
        if value is not None and not np.all(np.isfinite(value)):
            return False
    return True


def read_device(session, device_id: str) -> DeviceData:
    """One pass over the device's samples, then its clock and event channels."""
    columns: dict[str, tuple[list, list, list]] = defaultdict(lambda: ([], [], []))
    clockless: set[str] = set()
    first_clocked: tuple[int, int] | None = None
    non_finite = 0
    for sample, arrival in session.sample_records(device_id):
        name = _stream_name(sample)
        device, placed = sample.device_time_ns, sample.session_time_ns
        if placed is None:
            continue
        rows = columns[name]
        rows[0].append(0 if device is None else device)
        rows[1].append(placed)
        rows[2].append(arrival)
        if device is None:
            clockless.add(name)
        elif first_clocked is None or placed < first_clocked[0] + first_clocked[1]:
            first_clocked = (device, placed - device)
        non_finite += not _finite(sample)
    streams = {name: (None if name in clockless else np.asarray(d, dtype=np.int64),
                      np.asarray(s, dtype=np.int64), np.asarray(a, dtype=np.int64))
               for name, (d, s, a) in columns.items()}
    links = tuple((int(e.get("session_time_ns", 0)), str(e.get("event")))
                  for e in session.events(device_id) if e.get("type") == "link")
    return DeviceData(streams, first_clocked, tuple(session.clock_updates(device_id)), links, non_finite)


def _has_body(session) -> bool:
    return "calibration" in session.metadata or any(e.kind == "xsens-mvn" for e in session.devices.values())


def body_section(session) -> tuple[dict, Any, np.ndarray | None]:
    """(numbers, Motion or None, (T, 4) contacts or None) of the session's body data."""
    from body.contacts import motion_contacts
    from ingest.motion_files import motion_from_session

    if not _has_body(session):
        return {"available": False, "reason": "the session has no body data: no xsens-mvn stream and no "
                                              "tracker calibration (`cli.py calibrate`)"}, None, None
    mvn = sorted(d for d, e in session.devices.items() if e.kind == "xsens-mvn")
    device_id = None if "calibration" in session.metadata else mvn[0]
    try:
        motion, made = motion_from_session(Path(session.path), device_id=device_id)
    except (InputError, UsageError) as error:
        return {"available": False, "error": True, "reason": f"body data unusable: {error}"}, None, None
    if motion.contacts_known:
        all_contacts, contact_source = motion.foot_contacts, f"the stream's own ({motion.contact_source})"
    else:
        all_contacts, contact_source = motion_contacts(motion).contacts, "detected from foot heights and speeds (body.contacts)"
    keep = motion.valid
    joints, time, contacts = motion.joints[keep], motion.time[keep], all_contacts[keep]
    body: dict[str, Any] = {"available": True, "from": made.get("from"), "device_id": made.get("device_id"),
                            "frames": int(motion.frame_count), "valid_frames": int(keep.sum()),
                            "rate_hz": _number(motion.mocap_framerate), "contacts": contact_source,
                            "skating_measure": SKATING_MEASURE, "jitter_measure": JITTER_MEASURE, "problems": []}
    if made.get("from") == "trackers":
        body["note"] = TRACKER_NOTE
    try:
        body["foot_skating_cm"] = foot_skating_by_foot(joints, contacts, time)
    except InputError as error:
        body["foot_skating_cm"] = None
        body["problems"].append(f"foot skating not measured: {error}")
    try:
        body["jitter_m_s3"] = jitter_by_group(joints, time)
    except InputError as error:
        body["jitter_m_s3"] = None
        body["problems"].append(f"jitter not measured: {error}")
    return body, motion, all_contacts


# ---- plots ----------------------------------------------------------------------------------------
def _figure(rows: int, height: float = 3.0):
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on a capture server
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, 1, figsize=(10, height * rows), squeeze=False)
    return plt, fig, axes[:, 0]


def _png(plt, fig) -> bytes:
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    plt.close(fig)
    return buffer.getvalue()


def _thin(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    n = len(arrays[0])
    if n <= MAX_PLOT_POINTS:
        return arrays
    pick = np.linspace(0, n - 1, MAX_PLOT_POINTS).astype(int)
    return tuple(a[pick] for a in arrays)


def device_plot(device_id: str, data: DeviceData, timing: DeviceTiming, clock: Any) -> bytes:
    """The interval panel (each stream's inter-sample interval against session time, its period
    dashed, gaps marked) and the clock panel (estimates and per-sample arrival minus device time)."""
    plt, fig, (ax, ax_clock) = _figure(2)
    for i, (name, stream) in enumerate(zip(data.streams, timing.streams)):
        device, session, _ = data.streams[name]
        ticks = session if device is None else device
        if len(ticks) < 2:
            continue
        at, interval = _thin(session[1:] / NS_PER_S, np.diff(ticks) / 1e6)
        line = ax.plot(at, interval, ".", ms=2, label=name if i < MAX_LABELLED_STREAMS else None)
        if stream.period_s:
            factor = GAP_FACTOR if stream.clock == "device" else STALL_FACTOR
            ax.axhline(stream.period_s * 1e3, ls="--", lw=0.7, color=line[0].get_color())
            over = interval > factor * stream.period_s * 1e3
            ax.plot(at[over], interval[over], "x", color="red", ms=6)
    clocked = any(d is not None for d, _, _ in data.streams.values())
    ax.set_ylabel("interval (ms), " + ("device clock" if clocked else "arrival"))
    ax.set_xlabel("session time (s); red x: a gap" + ("" if clocked else " (arrival stall)"))
    ax.set_title(f"{device_id}: inter-sample interval")
    if data.streams:
        ax.legend(loc="upper right", fontsize="small")
    _clock_panel(ax_clock, device_id, data, clock)
    return _png(plt, fig)


def _clock_panel(ax, device_id: str, data: DeviceData, clock: Any) -> None:
    if data.first_clocked is None or (isinstance(clock, Mapping) and clock.get("device_clock") is False):
        ax.text(0.5, 0.5, "no device clock: samples are placed at their arrival time", ha="center", va="center",
                transform=ax.transAxes)
        ax.set_axis_off()
        return
    first_device, first_offset = data.first_clocked
    times, offsets = clock_series(data.clock_updates, first_device, first_offset)
    reference = describe_device_clock(dict(clock) if isinstance(clock, Mapping) else None, first_device, first_offset)
    base = reference["first_sample_offset_ns"] if reference["first_sample_offset_ns"] is not None else first_offset
    for device, _, arrival in data.streams.values():
        if device is not None and len(device):
            at, late = _thin(arrival / NS_PER_S, (arrival - device - base) / 1e6)
            ax.plot(at, late, ".", ms=1.5, color="0.7")
    ax.plot([], [], ".", color="0.7", label="each sample: arrival minus device time")
    ax.plot(times, offsets, "o-", ms=3, lw=1.2, label="recorded clock estimate (fitted offset at the latest sample)")
    ax.set_ylabel("offset vs the first sample's (ms)")
    ax.set_xlabel("session time (s)")
    ax.set_title(f"{device_id}: clock (drift is a slope, a jump a step)")
    ax.legend(loc="upper right", fontsize="small")


def body_plot(motion, contacts: np.ndarray) -> bytes:
    """Foot point heights over the body's time, and the four contact flags below them."""
    from body.contacts import contact_points
    from fusion.metrics import contact_runs

    plt, fig, (ax, ax_flags) = _figure(2, height=2.6)
    heights = contact_points(motion.joints)[..., 2]
    t = motion.time
    for k, name in enumerate(FOOT_CONTACTS):
        line = ax.plot(*_thin(t, heights[:, k]), lw=0.8, label=name)
        for a, b in contact_runs(contacts[:, k]):
            ax_flags.broken_barh([(t[a], max(t[b - 1] - t[a], 1e-3))], (k - 0.4, 0.8), color=line[0].get_color())
    ax.set_ylabel("height (m, world z)")
    ax.legend(ncol=4, fontsize="small")
    ax.set_title("foot points: heel = ankle joint, toe = foot joint")
    ax_flags.set_yticks(range(len(FOOT_CONTACTS)), FOOT_CONTACTS)
    ax_flags.set_ylim(-0.6, len(FOOT_CONTACTS) - 0.4)
    ax_flags.set_xlim(ax.get_xlim())
    ax_flags.set_xlabel("body time (s from the body data's first frame); bars: in contact")
    return _png(plt, fig)


# ---- the page -------------------------------------------------------------------------------------
_CSS = """body{font-family:sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse;margin:.5em 0}
td,th{border:1px solid #bbb;padding:.2em .5em;text-align:right}th{background:#eee}td.l,th.l{text-align:left}
li.error{color:#b00}li.warning{color:#a60}li.info{color:#246}img{max-width:100%}.sev{font-weight:bold}"""
DEVICE_COLUMNS = (("kind", "kind"), ("samples", "samples"), ("nominal_rate_hz", "nominal Hz"),
                  ("rate_hz", "measured Hz"), ("gaps", "counter gaps"), ("interval_gaps", "interval gaps"),
                  ("samples_lost", "lost"), ("longest_interval_ms", "longest interval ms"),
                  ("duplicates", "duplicates"), ("stale", "stale"), ("drops", "drops"),
                  ("drops_by_reason", "drops by reason"), ("decode_errors", "decode errors"),
                  ("link_events", "link events"), ("non_finite_samples", "NaN samples"),
                  ("clock_drift_ppm", "drift ppm"), ("clock_offset_now_vs_first_ms", "offset vs first ms"))


def _cell(value: Any) -> str:
    if value is None:
        return "&ndash;"
    if isinstance(value, dict):
        return html.escape(", ".join(f"{k}: {v}" for k, v in value.items()) or "0")
    if isinstance(value, (list, tuple)):
        return "<br>".join(html.escape(str(v)) for v in value) or "none"
    if isinstance(value, float):
        return html.escape(f"{value:.6g}")
    return html.escape(str(value))


def _image(title: str, png: bytes) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<figure><img alt="{html.escape(title, quote=True)}" src="data:image/png;base64,{data}"></figure>'


def _table(header: Sequence[str] | None, rows: Iterable[Sequence[Any]]) -> str:
    """A table (header row unless None) whose first column is a label; every cell escaped by _cell."""
    head = "" if header is None else "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"
    body = "".join("<tr>" + "".join(f'<td{" class=l" if i == 0 else ""}>{_cell(v)}</td>' for i, v in enumerate(row))
                   + "</tr>" for row in rows)
    return f"<table>{head}{body}</table>"


def _paragraph(text: str) -> str:
    return f"<p>{html.escape(text)}</p>"


HEADER_ROWS = (("path", "session file"), ("recorded_by", "recorded by"), ("report_tool_version", "report by couch-mocap"),
               ("started_utc", "started (UTC)"), ("subject", "subject"), ("duration_s", "duration (s)"),
               ("recovered", "recovered"), ("problems", "problems"))
TABLE_NOTE = ("nominal Hz: from the typical sample interval on the device's own clock; measured Hz: samples per "
              "second of session time (as `inspect` prints it). counter gaps: counted by the decoder; interval "
              f"gaps and lost: intervals over {GAP_FACTOR} periods on the device clock; arrival stalls (devices "
              f"without a clock): intervals over {STALL_FACTOR} mean periods.")


def render_html(report: Mapping, images: Mapping[str, bytes]) -> str:
    """The page: header, findings, device table, device plots, body section. ``images``: plot name
    -> PNG bytes (names starting with "body" go to the body section)."""
    head = report["session"]
    findings = "".join(f'<li class="{html.escape(f["severity"])}"><span class="sev">{html.escape(f["severity"])}'
                       f'</span>: {html.escape(f["text"])}</li>' for f in report["findings"])
    columns = [label for _, label in DEVICE_COLUMNS]
    devices = [[device_id, *(info.get(key) for key, _ in DEVICE_COLUMNS)] for device_id, info in report["devices"].items()]
    title = html.escape(f"session report: {head.get('path')}")
    page_head = f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>{title}</title><style>{_CSS}</style></head>'
    parts = [page_head, "<body><h1>Session report</h1>",
             _table(None, ((label, head.get(key)) for key, label in HEADER_ROWS)),
             f"<h2>Findings</h2><ul>{findings}</ul>",
             "<h2>Devices</h2>", _table(["device", *columns], devices), _paragraph(TABLE_NOTE),
             *(_image(name, png) for name, png in images.items() if not name.startswith("body")),
             "<h2>Body</h2>", _body_html(report["body"], images), "</body></html>"]
    return "".join(parts)


def _body_html(body: Mapping, images: Mapping[str, bytes]) -> str:
    if not body.get("available"):
        return _paragraph(str(body.get("reason")))
    skating = body.get("foot_skating_cm") or {}
    frames = skating.get("contact_frames") or {}
    jitter = body.get("jitter_m_s3") or {}
    return "".join([
        _paragraph(f"{body.get('frames')} frames ({body.get('valid_frames')} valid) at {body.get('rate_hz')} Hz from "
                   f"the {body.get('from')} data; contacts {body.get('contacts')}."),
        *([_paragraph(f"Note: {body['note']}.")] if body.get("note") else []),
        _paragraph(f"Foot skating: {SKATING_MEASURE}."),
        _table(["foot", "skating cm", *(f"{p} contact frames" for p in FOOT_CONTACTS)],
               [["left", skating.get("left"), frames.get("left_heel"), frames.get("left_toe"), None, None],
                ["right", skating.get("right"), None, None, frames.get("right_heel"), frames.get("right_toe")],
                ["both", skating.get("both"), *(frames.get(p) for p in FOOT_CONTACTS)]]),
        _paragraph(f"Jitter: {JITTER_MEASURE}."),
        _table(["joint group", "mean |jerk| m/s^3"], ([g, jitter.get(g)] for g in JITTER_GROUPS)),
        *(_paragraph(p) for p in body.get("problems", ())),
        *(_image(name, png) for name, png in images.items() if name.startswith("body")),
    ])


# ---- the job's entry point ------------------------------------------------------------------------
def _header(summary: Mapping) -> dict:
    meta = summary.get("metadata") or {}
    session_meta = meta.get("session") or {}
    subject = session_meta.get("subject")
    # the subject record repeats the name beside the body measurements: the name once, then the rest
    details = {k: v for k, v in (meta.get("subject") or {}).items()
               if v not in ("", None) and not (k == "name" and v == subject)}
    if details:
        subject = " ".join(str(p) for p in (subject, ", ".join(f"{k}={v}" for k, v in details.items())) if p)
    return {"path": summary.get("path"),
            "recorded_by": session_meta.get("tool") or session_meta.get("tool_version"),
            "report_tool_version": tool_version(), "started_utc": session_meta.get("started_utc"),
            "subject": subject or None, "duration_s": _number(summary.get("duration_s")),
            "recovered": bool(summary.get("recovered")), "problems": list(summary.get("problems") or [])}


def _decode_errors(summary: Mapping, device_id: str) -> dict | None:
    stats = ((summary.get("metadata") or {}).get("stats") or {}).get(device_id)
    errors = stats.get("decode_errors") if isinstance(stats, dict) else None
    return dict(errors) if isinstance(errors, dict) else None


def _device_entry(info: Mapping, timing: DeviceTiming, data: DeviceData, decode_errors: dict | None) -> dict:
    clock = info.get("clock") if isinstance(info.get("clock"), Mapping) else {}
    if clock.get("device_clock") is False:  # a clockless device's estimate holds placeholder zeros
        clock = {}
    links = Counter(event for _, event in data.link_events)
    residual_ns = _number(clock.get("residual_ns"))
    return _clean({
        "kind": info.get("kind"), "samples": info.get("samples"), "rate_hz": info.get("rate_hz"),
        "nominal_rate_hz": _number(timing.nominal_rate_hz), "first_s": info.get("first_s"), "last_s": info.get("last_s"),
        "gaps": info.get("gaps"), "interval_gaps": timing.gaps, "samples_lost": timing.lost,
        "arrival_stalls": timing.stalls, "longest_interval_ms": _number(timing.longest_interval_ms),
        "duplicates": info.get("duplicates"), "stale": info.get("stale"), "drops": info.get("drops"),
        "drops_by_reason": info.get("drops_by_reason"), "decode_errors": decode_errors,
        "link_events": info.get("link_events"), "link_events_by_type": dict(links),
        "non_finite_samples": data.non_finite,
        "clock_drift_ppm": _number(clock.get("drift_ppm"), 2), "clock_jumps": clock.get("jumps"),
        "clock_residual_ms": None if residual_ns is None else round(residual_ns / 1e6, 3),
        "clock_offset_vs_first_ms": info.get("clock_offset_vs_first_ms"),
        "clock_offset_now_vs_first_ms": info.get("clock_offset_now_vs_first_ms"),
        "clock_updates": len(data.clock_updates), "streams": timing.to_json()["streams"],
    })


def write_session_report(session_path: str | Path, out_html: str | Path, *, session=None,
                         summary: Mapping | None = None) -> dict:
    """Write the report on ``session_path`` to ``out_html``; return its numbers (JSON-able).
    ``session`` / ``summary``: the already opened session and its summarize(), to read it once."""
    from ingest.session import open_session, summarize

    out_html = Path(out_html)
    if out_html.suffix.lower() not in (".html", ".htm"):
        raise UsageError(f"the report is an HTML page: name it OUT.html, not {out_html}")
    session = session if session is not None else open_session(session_path)
    summary = summary if summary is not None else summarize(session)
    findings = session_findings(summary)
    devices, images = {}, {}
    for device_id, info in summary["devices"].items():
        data = read_device(session, device_id) if device_id in session.devices else DeviceData({}, None, (), (), 0)
        timing = device_timing({name: (d, s) for name, (d, s, _) in data.streams.items()})
        decode_errors = _decode_errors(summary, device_id)
        devices[device_id] = _device_entry(info, timing, data, decode_errors)
        findings += device_findings(device_id, info, timing, decode_errors=decode_errors,
                                    non_finite=data.non_finite, link_events=data.link_events)
        if data.streams:
            images[f"device {device_id}"] = device_plot(device_id, data, timing, info.get("clock"))
    body, motion, contacts = body_section(session)
    findings += body_findings(body)
    if motion is not None and motion.frame_count > 0:
        images["body feet"] = body_plot(motion, contacts)
    ordered = sorted_findings(findings)
    if not any(f.severity != "info" for f in ordered):
        ordered.insert(0, Finding("info", "session", "no error or warning found"))
    report = _clean({"session": _header(summary), "devices": devices, "body": body,
                     "findings": [asdict(f) for f in ordered], "plots": list(images), "html": str(out_html)})
    page = render_html(report, images)
    with atomic_output(out_html, "w") as handle:
        handle.write(page)
    return report

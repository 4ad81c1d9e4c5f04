"""A session's Xsens MVN stream exported as an MVNX (version 4) file: ``cli.py convert S.mcap OUT.mvnx``.

What is written (layout: shared/docs/protocols.md "MVNX", the element order of a real MVN 2019
export; ingest.mvnx reads it back):

- ``mvnx`` (namespace http://www.xsens.com/mvn/mvnx, version 4) > ``mvn`` (this tool, not MVN),
  ``comment`` (where the export came from), ``subject``, ``securityCode``. The security code is a
  signature that MVN computes by a method it does not publish: it is written empty, so the schema's
  required element is there and nobody mistakes the file for one MVN wrote.
- ``subject``: label (the session's subject metadata "name", else the stream's type-12 meta data
  "name" tag, else the device id), torsoColor (the meta data "color" tag, else MVN's default
  orange), frameRate (whole Hz: from the device time code over the counter span, which gaps do
  not bias, or ``frame_rate``), segmentCount, recDate (the session start in UTC, written the way
  MVN writes dates: "Tue Nov 13 05:17:11.827 2018"), originalFilename (the session file),
  configuration ("FullBody": the stream carries all 23 body segments; it cannot say whether MVN
  ran an upper-body configuration), userScenario ("singleLevel", MVN's default).
- ``segments``: one per pose row, ids 1-based in MVN order (body 1-23 named as
  core.conventions.MVN_SEGMENTS, then props, then fingers), each with its ``points`` (``pos_b``,
  metres, in the segment's own frame). Where they come from, in order of preference:
  1. the points of the recorded type-13 scale message(s) (merged: MVN sends the segment origins and
     the points in several datagrams), by segment id and point id, as MVN gives them;
  2. the scale message's segment origins alone: each segment gets its origin point (0, 0, 0) and,
     per child segment, the joint point at the child's origin minus its own (the scale pose has
     every segment orientation identity, so world offsets are body-frame offsets);
  3. no scale message recorded: each segment gets only its origin point at (0, 0, 0) (true for
     every segment; the body dimensions are unknown, so no other point is invented).
  ``joints`` (the MVN skeleton's 22 joints, "Segment/point" connectors) are written when every
  connector point exists, i.e. with 1 or 2.
- ``frames``: an ``identity`` frame (orientations identity, positions the scale's segment origins)
  when the scale covers every segment, then one ``normal`` frame per pose sample (type 02, else
  01) with time (ms from the first frame, from the device time code), index (the device sample
  counter from the first frame, so a lost sample leaves a gap in the indices as it does in time),
  tc ("HH:MM:SS:FF" of the device time code, FF the frame within the second at frameRate), ms
  (epoch ms: the session start plus the sample's session time), type="normal"; per frame
  orientation (w x y z per segment) and position (m), then velocity (m/s), acceleration (m/s^2,
  MVN's segment acceleration without gravity = type 21's free_acceleration), angularVelocity
  (rad/s) and angularAcceleration (rad/s^2) where type 21 / 22 samples of the same sample counter
  were recorded.

Numbers are written with 9 significant digits (FLT_DECIMAL_DIG: every float32 the stream carried
reads back exactly) in positional notation like MVN's, without its fixed 6 decimals that would
drop float32 digits. Frames are written as they are read from the session (two passes over its
samples: one to choose the character and measure the rate, one to write), so memory does not grow
with the take. The file is written to "OUT.partial" and renamed when complete: a failed export
leaves no file behind, and an older OUT stays as it was.
"""
from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO
from xml.sax.saxutils import escape, quoteattr

import numpy as np

from core.conventions import MVN_PARENTS, MVN_SEGMENTS, NS_PER_S
from core.errors import UsageError
from core.files import atomic_output
from core.samples import Sample
from devices.mvn import FINGER_NAMES, JOINT_OF_SEGMENT, PROP_NAMES
from devices.mvn import KIND as MVN_KIND
from ingest.mvnx import NAMESPACE

MVNX_VERSION = "4"
XSI_NAMESPACE = "http://www.w3.org/2001/XMLSchema-instance"
SCHEMA_LOCATION = f"{NAMESPACE} {NAMESPACE}/schema.xsd"  # where MVN's own exports point
POSE_TYPES = ("02", "01")  # world-frame poses, preferred first; 05 holds parent-relative rotations
# per-frame elements filled from the kinematics messages: type -> ((MVNX tag, Sample field), ...)
KINEMATICS: dict[str, tuple[tuple[str, str], ...]] = {
    "21": (("velocity", "velocity"), ("acceleration", "free_acceleration")),
    "22": (("angularVelocity", "angular_velocity"), ("angularAcceleration", "angular_acceleration")),
}
FRAME_ELEMENTS = ("orientation", "position", "velocity", "acceleration", "angularVelocity",
                  "angularAcceleration")  # the schema's order within <frame>
# A frame waits this many sample counters for its type 21/22 siblings: the recorder writes a
# device's messages in arrival order, and MVN sends one sample's types back to back.
JOIN_WINDOW = 64
SIGNIFICANT_DIGITS = 9  # FLT_DECIMAL_DIG: decimal digits that round-trip every float32
DEFAULT_TORSO_COLOR = "#e96417"  # MVN's default character colour (type 12 "color" tag E96417)
DEFAULT_CONFIGURATION = "FullBody"
DEFAULT_USER_SCENARIO = "singleLevel"  # MVN's default scenario (walking on one level)
PELVIS_ORIGIN_POINT = "pHipOrigin"  # the pelvis has no parent joint; MVN names its origin so
BODY_SEGMENT_COUNT = len(MVN_SEGMENTS)
FIRST_PROP_ID = BODY_SEGMENT_COUNT + 1  # MVN segment ids: body 1-23, props 24.., then fingers


@dataclass
class _CharacterSurvey:
    """What the first pass learns about one MVN character of the device."""

    counts: Counter = field(default_factory=Counter)  # samples per message type
    first: tuple[int, int] | None = None  # (counter, device time ns) of the first pose sample
    last: tuple[int, int] | None = None


# ---- small pure helpers -------------------------------------------------------------------------

_POSITIONAL_FORMAT = f"%.{SIGNIFICANT_DIGITS}g"
_FORMATS: dict[int, str] = {}


def format_numbers(values: Iterable[float]) -> str:
    """Space-separated numbers, 9 significant digits, positional notation (no exponents)."""
    flat = list(values)
    fmt = _FORMATS.get(len(flat))
    if fmt is None:
        fmt = _FORMATS[len(flat)] = " ".join([_POSITIONAL_FORMAT] * len(flat))
    text = fmt % tuple(flat)
    if "e" in text:  # |v| < 1e-4 or >= 1e9: spell just those tokens out positionally
        text = _EXPONENT_TOKEN.sub(_positional, text)
    return text


_EXPONENT_TOKEN = re.compile(r"[^ ]*e[^ ]*")


def _positional(match: re.Match) -> str:
    # the token's own (9-digit) value written without an exponent: its shortest digits, unchanged
    return np.format_float_positional(float(match.group()), unique=True, trim="-")


def format_time_code(device_ns: int, frame_rate: int) -> str:
    """MVN's frame time code "HH:MM:SS:FF" of a device time (FF: frame within the second)."""
    total_ms, _ = divmod(device_ns, 1_000_000)
    seconds, ms = divmod(total_ms, 1000)
    minutes, s = divmod(seconds, 60)
    hours, m = divmod(minutes, 60)
    frame = ms * frame_rate // 1000
    return f"{hours % 100:02d}:{m:02d}:{s:02d}:{frame:02d}"


def format_rec_date(started: datetime) -> str:
    """MVN's recDate form, e.g. "Tue Nov 13 05:17:11.827 2018" (day not zero-padded)."""
    return (f"{started:%a %b} {started.day} {started:%H:%M:%S}.{started.microsecond // 1000:03d} "
            f"{started.year}")


def _xml_text(text: str) -> str:
    """``text`` without the characters XML 1.0 cannot hold (control characters from metadata)."""
    return "".join(c for c in text if c in "\t\n\r" or 0x20 <= ord(c) < 0xD800 or 0xE000 <= ord(c) <= 0xFFFD
                   or 0x10000 <= ord(c) <= 0x10FFFF)


def _attr(value: Any) -> str:
    return quoteattr(_xml_text(str(value)))


def segment_ids(sensors: tuple[str, ...]) -> list[int]:
    """MVN segment ids of pose rows: body 1-23, props from 24, fingers after the props."""
    props = sum(1 for n in sensors if n in PROP_NAMES)
    ids = []
    for position, name in enumerate(sensors):
        if name in MVN_SEGMENTS:
            ids.append(MVN_SEGMENTS.index(name) + 1)
        elif name in PROP_NAMES:
            ids.append(FIRST_PROP_ID + PROP_NAMES.index(name))
        elif name in FINGER_NAMES:
            ids.append(FIRST_PROP_ID + props + FINGER_NAMES.index(name))
        else:  # an unnamed id ("Segment70"): after everything MVN names, in stream order
            ids.append(FIRST_PROP_ID + props + len(FINGER_NAMES) + position)
    return ids


def _origin_point_name(segment: str) -> str:
    return JOINT_OF_SEGMENT.get(segment, PELVIS_ORIGIN_POINT if segment == MVN_SEGMENTS[0] else f"p{segment}Origin")


# ---- what the session holds ---------------------------------------------------------------------

def _mvn_device(session, device_id: str | None) -> str:
    mvn = [d for d, entry in session.devices.items() if entry.kind == MVN_KIND]
    if device_id is not None:
        entry = session.devices.get(device_id)
        if entry is None or entry.kind != MVN_KIND:
            what = "no device" if entry is None else f"device {device_id!r} is {entry.kind!r}, not"
            raise UsageError(f"{session.path}: {what} {device_id!r} of kind {MVN_KIND}; "
                             f"{MVN_KIND} devices: {', '.join(mvn) or 'none'}")
        return device_id
    if not mvn:
        kinds = ", ".join(f"{d} ({e.kind})" for d, e in session.devices.items()) or "none"
        raise UsageError(f"{session.path} holds no {MVN_KIND} device to export as MVNX; devices: {kinds}")
    if len(mvn) > 1:
        raise UsageError(f"{session.path} holds several {MVN_KIND} devices ({', '.join(mvn)}): name one")
    return mvn[0]


def _character(item_extras: Any) -> int:
    value = item_extras.get("character", 0) if isinstance(item_extras, dict) else 0
    return value if isinstance(value, int) else 0


def _survey(session, device_id: str) -> dict[int, _CharacterSurvey]:
    chars: dict[int, _CharacterSurvey] = {}
    for sample in session.samples(device_id):
        survey = chars.setdefault(_character(sample.extras), _CharacterSurvey())
        survey.counts[sample.message] += 1
        if sample.message in POSE_TYPES and sample.device_time_ns is not None:
            point = (sample.counter, sample.device_time_ns)
            if survey.first is None:
                survey.first = point
            survey.last = point
    return chars


def _messages(session, device_id: str, character: int) -> tuple[dict[str, str], list[dict], list[dict]]:
    """(type-12 meta data tags, scale segments, scale points) recorded for the character."""
    meta: dict[str, str] = {}
    segments: dict[str, dict] = {}
    points: dict[tuple[int, int], dict] = {}
    for event in session.events(device_id):
        content = event.get("content")
        if event.get("type") != "message" or not isinstance(content, dict) or _character(content) != character:
            continue
        if event.get("message") == "12" and isinstance(content.get("meta_data"), dict):
            meta.update({str(k): str(v) for k, v in content["meta_data"].items()})
        elif event.get("message") == "13" and isinstance(content.get("scale"), dict):
            scale = content["scale"]
            for seg in scale.get("segments") or ():
                if _vector(seg.get("origin")) is not None and isinstance(seg.get("name"), str):
                    segments[seg["name"]] = seg
            for point in scale.get("points") or ():
                key = (point.get("segment_id"), point.get("point_id"))
                if all(isinstance(k, int) for k in key) and _vector(point.get("position")) is not None:
                    points[key] = point  # a repeated scale message replaces its points
    return meta, list(segments.values()), [points[k] for k in sorted(points)]


def _vector(value: Any) -> list[float] | None:
    if (isinstance(value, list) and len(value) == 3
            and all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)):
        return [float(v) for v in value]
    return None


def _segment_points(labels: list[str], ids: list[int], scale_segments: list[dict],
                    scale_points: list[dict]) -> tuple[dict[str, list[tuple[str, list[float]]]], str]:
    """Points per segment label and where they came from ("scale_points", "segment_origins", "none")."""
    out: dict[str, list[tuple[str, list[float]]]] = {label: [] for label in labels}
    by_id = dict(zip(ids, labels))
    for point in scale_points:
        label = by_id.get(point["segment_id"])
        if label is not None:
            out[label].append((str(point.get("name", "")), _vector(point["position"])))
    if any(out.values()):
        source = "scale_points"
    else:
        origins = {seg["name"]: np.array(_vector(seg["origin"])) for seg in scale_segments}
        source = "segment_origins" if origins else "none"
        for label in labels:
            out[label].append((_origin_point_name(label), [0.0, 0.0, 0.0]))
            if label in MVN_SEGMENTS and label in origins:
                s = MVN_SEGMENTS.index(label)
                for c, child in enumerate(MVN_SEGMENTS):
                    if MVN_PARENTS[c] == s and child in origins:
                        out[label].append((JOINT_OF_SEGMENT[child], (origins[child] - origins[label]).tolist()))
    for label in labels:  # a segment no point named still has its origin
        if not out[label]:
            out[label].append((_origin_point_name(label), [0.0, 0.0, 0.0]))
    return out, source


def _joints(points: dict[str, list[tuple[str, list[float]]]]) -> list[tuple[str, str, str]]:
    """(label, connector1, connector2) of the MVN skeleton's joints, if every connector point exists."""
    names = {label: {name for name, _ in pts} for label, pts in points.items()}
    joints = []
    for c in range(1, BODY_SEGMENT_COUNT):
        parent, child = MVN_SEGMENTS[MVN_PARENTS[c]], MVN_SEGMENTS[c]
        joint = JOINT_OF_SEGMENT[child]
        if joint not in names.get(parent, ()) or joint not in names.get(child, ()):
            return []
        joints.append((joint, f"{parent}/{joint}", f"{child}/{joint}"))
    return joints


def _session_start(session) -> datetime | None:
    text = session.metadata.get("session", {}).get("started_utc")
    try:
        started = datetime.fromisoformat(text) if isinstance(text, str) else None
    except ValueError:
        return None
    if started is not None and started.tzinfo is None:
        started = started.replace(tzinfo=UTC)
    return None if started is None else started.astimezone(UTC)


# ---- writing --------------------------------------------------------------------------------------

class _FrameWriter:
    """Joins pose and kinematics samples by counter and writes normal frames in counter order."""

    def __init__(self, out: TextIO, *, sensors: tuple[str, ...], order: np.ndarray, pose_type: str,
                 first: tuple[int, int], frame_rate: int, start_ms: int | None) -> None:
        self.out = out
        self.sensors = sensors
        self.order = order  # pose row -> segment order
        self.pose_type = pose_type
        self.first_counter, self.first_ns = first
        self.frame_rate = frame_rate
        self.start_ms = start_ms
        self.pending: dict[int, dict[str, Sample]] = {}
        self.newest = -(1 << 62)
        self.written = 0
        self.fields: Counter = Counter()
        self.skipped: Counter = Counter()
        self._rows: dict[tuple[str, ...], np.ndarray | None] = {sensors: order}

    def _rows_for(self, sensors: tuple[str, ...]) -> np.ndarray | None:
        """Row indices that put a kinematics sample's rows in segment order, None if it lacks one."""
        if sensors not in self._rows:
            index = {name: i for i, name in enumerate(sensors)}
            wanted = [self.sensors[i] for i in self.order]
            self._rows[sensors] = (np.array([index[n] for n in wanted]) if all(n in index for n in wanted)
                                   else None)
        return self._rows[sensors]

    def add(self, sample: Sample) -> None:
        if sample.message == self.pose_type:
            if sample.sensors != self.sensors:
                self.skipped["other_segment_set"] += 1  # a prop came or went: MVNX has one segment list
                return
            if sample.device_time_ns is None:
                self.skipped["no_device_time"] += 1
                return
        elif sample.message not in KINEMATICS:
            return
        if sample.counter < self.first_counter or sample.counter <= self.newest - JOIN_WINDOW:
            self.skipped[f"late_{sample.message}"] += 1
            return
        parts = self.pending.setdefault(sample.counter, {})
        if sample.message in parts:
            self.skipped[f"duplicate_{sample.message}"] += 1
            return
        parts[sample.message] = sample
        if sample.counter > self.newest:
            self.newest = sample.counter
            if len(self.pending) > JOIN_WINDOW:
                self.flush(self.newest - JOIN_WINDOW)

    def flush(self, up_to: int | None = None) -> None:
        for counter in sorted(self.pending):
            if up_to is not None and counter > up_to:
                break
            self._write(counter, self.pending.pop(counter))

    def _write(self, counter: int, parts: dict[str, Sample]) -> None:
        pose = parts.get(self.pose_type)
        if pose is None:
            self.skipped["kinematics_without_pose"] += 1
            return
        values = {"orientation": pose.quaternion[self.order], "position": pose.position[self.order]}
        for mtype, pairs in KINEMATICS.items():
            sample = parts.get(mtype)
            rows = None if sample is None else self._rows_for(sample.sensors)
            if sample is not None and rows is None:
                self.skipped[f"segments_missing_{mtype}"] += 1
            for tag, name in pairs if rows is not None else ():
                array = getattr(sample, name)
                if array is not None:
                    values[tag] = array[rows]
        texts = []
        for tag in FRAME_ELEMENTS:
            array = values.get(tag)
            if array is None:
                continue
            flat = array.ravel().tolist()
            if not math.isfinite(sum(flat)):  # a session file is input: never write NaN into MVNX
                if tag in ("orientation", "position"):
                    self.skipped["non_finite"] += 1
                    return
                self.skipped[f"non_finite_{tag}"] += 1
                continue
            texts.append(f"\t\t\t\t<{tag}>{format_numbers(flat)}</{tag}>\n")
        device_ns = pose.device_time_ns
        time_ms = round((device_ns - self.first_ns) / 1_000_000)
        attrs = (f'time="{time_ms}" index="{counter - self.first_counter}" '
                 f'tc="{format_time_code(device_ns, self.frame_rate)}"')
        if self.start_ms is not None and pose.session_time_ns is not None:
            attrs += f' ms="{self.start_ms + round(pose.session_time_ns / 1_000_000)}"'
        self.out.write(f'\t\t\t<frame {attrs} type="normal">\n{"".join(texts)}\t\t\t</frame>\n')
        self.written += 1
        for text in texts:
            self.fields[text[5:text.index(">")]] += 1


def _frame_rate(survey: _CharacterSurvey, frame_rate: float | None, where: str) -> int:
    if frame_rate is not None:
        if not (isinstance(frame_rate, (int, float)) and math.isfinite(frame_rate) and round(frame_rate) >= 1):
            raise UsageError(f"frame_rate must be a positive number of Hz, not {frame_rate!r}")
        return round(frame_rate)
    if survey.first is None or survey.last is None or survey.last[0] <= survey.first[0] \
            or survey.last[1] <= survey.first[1]:
        raise UsageError(f"{where}: too few pose samples with device times to measure the frame rate; give frame_rate")
    # the counter span, not the sample count: lost samples must not lower the rate
    period_ns = (survey.last[1] - survey.first[1]) / (survey.last[0] - survey.first[0])
    return max(1, round(NS_PER_S / period_ns))


def write_session_mvnx(session, out_path: str | Path, *, device_id: str | None = None,
                       frame_rate: float | None = None, character: int | None = None) -> dict:
    """Write the session's xsens-mvn device (the only one, or ``device_id``) as MVNX version 4.

    character: which MVN character of the device (the only one that has poses, else required).
    frame_rate: the subject's frameRate in Hz instead of the one measured from the device clock
    (frame times stay the device's). Returns what was written: frames, rate, segments, the point
    source, per-frame element counts and the samples skipped by reason. UsageError when there is
    nothing to export or the choice is ambiguous; no file is left behind on any error.
    """
    out_path = Path(out_path)
    device_id = _mvn_device(session, device_id)
    where = f"{session.path} device {device_id}"
    chars = _survey(session, device_id)
    posed = sorted(c for c, s in chars.items() if any(s.counts[t] for t in POSE_TYPES))
    if character is None:
        if not posed:
            raise UsageError(f"{where}: no pose samples (types {', '.join(POSE_TYPES)}) to export")
        if len(posed) > 1:
            raise UsageError(f"{where} streams several characters ({', '.join(map(str, posed))}): name one")
        character = posed[0]
    elif character not in posed:
        raise UsageError(f"{where}: character {character} has no pose samples; characters with poses: "
                         f"{', '.join(map(str, posed)) or 'none'}")
    survey = chars[character]
    pose_type = next(t for t in POSE_TYPES if survey.counts[t])
    rate = _frame_rate(survey, frame_rate, where)
    meta, scale_segments, scale_points = _messages(session, device_id, character)

    first_pose = next(s for s in session.samples(device_id)
                      if s.message == pose_type and _character(s.extras) == character and s.device_time_ns is not None)
    sensors = first_pose.sensors
    ids = segment_ids(sensors)
    order = np.argsort(ids, kind="stable")
    labels = [sensors[i] for i in order]
    sorted_ids = [ids[i] for i in order]
    points, point_source = _segment_points(labels, sorted_ids, scale_segments, scale_points)
    origins = {seg["name"]: _vector(seg["origin"]) for seg in scale_segments}
    started = _session_start(session)
    subject = (session.metadata.get("subject", {}).get("name") or meta.get("name") or device_id)
    color = meta.get("color", "")
    torso = f"#{color.lower()}" if len(color) == 6 and all(c in "0123456789abcdefABCDEF" for c in color) \
        else DEFAULT_TORSO_COLOR

    with atomic_output(out_path) as handle:
        _write_header(handle, session, device_id, character, subject, torso, rate, labels, started)
        _write_segments(handle, labels, sorted_ids, points)
        handle.write(f'\t\t<frames segmentCount="{len(labels)}">\n')
        if all(origins.get(label) is not None for label in labels):
            _write_identity_frame(handle, [origins[label] for label in labels])
        frames = _FrameWriter(handle, sensors=sensors, order=order, pose_type=pose_type,
                              first=(first_pose.counter, first_pose.device_time_ns), frame_rate=rate,
                              start_ms=None if started is None else round(started.timestamp() * 1000))
        for sample in session.samples(device_id):
            if _character(sample.extras) == character:
                frames.add(sample)
        frames.flush()
        handle.write("\t\t</frames>\n\t</subject>\n\t<securityCode code=\"\"/>\n</mvnx>\n")
    return {
        "written": str(out_path), "device_id": device_id, "character": character, "pose_type": pose_type,
        "frames": frames.written, "frame_rate": rate, "segments": len(labels), "points": point_source,
        "duration_s": (survey.last[1] - survey.first[1]) / NS_PER_S if survey.first and survey.last else 0.0,
        "elements": dict(frames.fields), "skipped": dict(frames.skipped),
    }


def _write_header(out: TextIO, session, device_id: str, character: int, subject: str, torso: str, rate: int,
                  labels: list[str], started: datetime | None) -> None:
    from core.version import tool_version

    comment = f"couch-mocap export of {session.path.name}, device {device_id}, MVN character {character}"
    out.write('<?xml version="1.0" encoding="UTF-8"?>\n'
              f'<mvnx xmlns:xsi="{XSI_NAMESPACE}" xmlns="{NAMESPACE}" xsi:schemaLocation="{SCHEMA_LOCATION}" '
              f'version="{MVNX_VERSION}">\n'
              f'\t<mvn version={_attr("couch-mocap " + tool_version())} build="ingest.mvnx_writer"/>\n'
              f'\t<comment>{escape(_xml_text(comment))}</comment>\n'
              f'\t<subject label={_attr(subject)} torsoColor={_attr(torso)} frameRate="{rate}" '
              f'segmentCount="{len(labels)}" recDate={_attr("" if started is None else format_rec_date(started))} '
              f'originalFilename={_attr(session.path)} configuration="{DEFAULT_CONFIGURATION}" '
              f'userScenario="{DEFAULT_USER_SCENARIO}">\n'
              '\t\t<comment></comment>\n')


def _write_segments(out: TextIO, labels: list[str], ids: list[int],
                    points: dict[str, list[tuple[str, list[float]]]]) -> None:
    out.write("\t\t<segments>\n")
    for label, segment_id in zip(labels, ids):
        out.write(f"\t\t\t<segment label={_attr(label)} id=\"{segment_id}\">\n\t\t\t\t<points>\n")
        out.writelines(f"\t\t\t\t\t<point label={_attr(name)}>\n"
                       f"\t\t\t\t\t\t<pos_b>{format_numbers(xyz)}</pos_b>\n\t\t\t\t\t</point>\n"
                       for name, xyz in points[label])
        out.write("\t\t\t\t</points>\n\t\t\t</segment>\n")
    out.write("\t\t</segments>\n")
    joints = _joints(points)
    if joints:
        out.write("\t\t<joints>\n")
        for label, one, two in joints:
            out.write(f"\t\t\t<joint label={_attr(label)}>\n\t\t\t\t<connector1>{escape(one)}</connector1>\n"
                      f"\t\t\t\t<connector2>{escape(two)}</connector2>\n\t\t\t</joint>\n")
        out.write("\t\t</joints>\n")


def _write_identity_frame(out: TextIO, origins: list[list[float]]) -> None:
    identity = [1.0, 0.0, 0.0, 0.0] * len(origins)
    out.write('\t\t\t<frame time="0" tc="00:00:00:00" ms="0" type="identity">\n'
              f"\t\t\t\t<orientation>{format_numbers(identity)}</orientation>\n"
              f"\t\t\t\t<position>{format_numbers([v for xyz in origins for v in xyz])}</position>\n"
              "\t\t\t</frame>\n")


__all__ = ["format_numbers", "format_rec_date", "format_time_code", "segment_ids", "write_session_mvnx"]

"""MVNX (Xsens MVN XML export) reader: streaming, with bounded memory on long takes.

Layout (shared/docs/protocols.md, "MVNX"; schema in shared/data/real/mvnx_schema.xsd): root
``mvnx`` (version 3 or 4) > ``mvn``, ``comment``, ``subject`` > ``segments`` (points with offsets
``pos_b`` in version 4, ``pos_s`` in version 3), ``sensors``, ``joints``, ``ergonomicJointAngles``,
``footContactDefinition``, ``frames`` > special frames (identity, tpose, tpose-isb, npose), then
normal frames.

The file is parsed with defusedxml's iterparse, which refuses entity declarations (billion laughs,
external entities). Each frame element is dropped from the tree once read, so reading a long take
holds one frame at a time. MvnxReader(path).frames() iterates normal frames; load_mvnx(path) stacks
them into arrays.

Point offsets (every version alike once read): a point's ``pos_b`` / ``pos_s`` is its offset from the
segment origin expressed in the segment's frame at the file's reference pose, the identity frame
where the file has one (version 4; there every segment frame is the world's, so the offset is in the
segment's own frame as it is) and the npose frame otherwise (version 3 files have only npose and
tpose): world point = segment position + R(q) R(q_ref)^-1 offset on every frame. The reader
re-expresses each offset at the identity pose, MvnxPoint.position = R(q_ref)^-1 offset (q_ref the
segment's orientation in the reference frame), so that world point = position + R(q) MvnxPoint.position
whatever the version; MvnxPoint.as_written keeps the file's values and MvnxFile.reference_pose says
which frame they were in. (Which way it goes: the reference frame's own orientation must give back
the written offset, R(q_ref) position = offset; the other way round, R(q_ref) offset, or the offset
as written, part the parent's and the child's copy of a joint point by tens of cm on the arms of a
version-3 take, where the npose turns the arm segments by 90 deg.) A file with neither frame keeps
its offsets as written.

Joint and point names differ between versions (version 3's jRightC7Shoulder is version 4's
jRightT4Shoulder, its hands have no pHandPalm): this reader keeps the names as written;
ingest.mvnx_motion reads them through body.skeleton.MVN_NAME_ALIASES.

Units are the file's and the project's: metres, m/s, m/s^2, rad/s, rad/s^2, Z-up world, quaternions
(w, x, y, z). Joint angles stay in degrees as MVN writes them (the ``_deg`` attributes; ZXY Euler
for jointAngle, XZY for jointAngleXZY). Times: ``time_ms`` from the recording start, ``ms`` epoch ms.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator, Mapping
from xml.etree.ElementTree import Element, ParseError

import defusedxml
import numpy as np
from defusedxml.ElementTree import iterparse

from core.errors import InputError
from core.rotations import quat_normalize, quat_to_matrix

NAMESPACE = "http://www.xsens.com/mvn/mvnx"
SPECIAL_FRAME_TYPES = ("identity", "tpose", "tpose-isb", "npose")
SUPPORTED_VERSIONS = ("3", "4")
# Special frames whose segment frames a file's point offsets are written in, in order of preference
# (module docstring): version 4 files have an identity frame, version 3 files only npose and tpose.
REFERENCE_POSES = ("identity", "npose")

# Per-frame fields: XML tag -> (attribute of MvnxFrame, values per row, what the rows are).
# Rows: "segment" (segmentCount), "sensor" (sensorCount), "joint" (jointCount), "ergo"
# (ergonomic joint angles), "contact" (4 foot contacts, one value each), "one" (a single row).
FRAME_FIELDS: dict[str, tuple[str, int, str]] = {
    "orientation": ("orientation", 4, "segment"),
    "position": ("position", 3, "segment"),
    "velocity": ("velocity", 3, "segment"),
    "acceleration": ("acceleration", 3, "segment"),
    "angularVelocity": ("angular_velocity", 3, "segment"),
    "angularAcceleration": ("angular_acceleration", 3, "segment"),
    "footContacts": ("foot_contacts", 1, "contact"),
    "sensorFreeAcceleration": ("sensor_free_acceleration", 3, "sensor"),
    "sensorMagneticField": ("sensor_magnetic_field", 3, "sensor"),
    "sensorOrientation": ("sensor_orientation", 4, "sensor"),
    "sensorAcceleration": ("sensor_acceleration", 3, "sensor"),  # version 3
    "sensorAngularVelocity": ("sensor_angular_velocity", 3, "sensor"),  # version 3
    "jointAngle": ("joint_angle_deg", 3, "joint"),
    "jointAngleXZY": ("joint_angle_xzy_deg", 3, "joint"),
    "jointAngleErgo": ("joint_angle_ergo_deg", 3, "ergo"),
    "jointAngleErgoXZY": ("joint_angle_ergo_xzy_deg", 3, "ergo"),
    "centerOfMass": ("center_of_mass", 3, "one"),
}
FOOT_CONTACT_COUNT = 4  # LeftFoot_Heel, LeftFoot_Toe, RightFoot_Heel, RightFoot_Toe


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


@dataclass(frozen=True)
class MvnxPoint:
    """A segment point. ``position``: its offset (3,) m from the segment origin in the segment's own
    frame, the frame the file's orientations turn (world point = segment position + R(q) position on
    every frame), the same meaning in every MVNX version. ``as_written``: the file's pos_b / pos_s, in
    the segment's frame at the file's reference pose (MvnxFile.reference_pose; equal to ``position``
    where that is the identity frame); None for a point made in code."""

    label: str
    position: np.ndarray
    as_written: np.ndarray | None = None


@dataclass(frozen=True)
class MvnxSegment:
    label: str
    id: int
    points: tuple[MvnxPoint, ...]

    def point(self, label: str) -> MvnxPoint:
        for p in self.points:
            if p.label == label:
                return p
        raise KeyError(f"segment {self.label} has no point {label!r}")


@dataclass(frozen=True)
class MvnxJoint:
    label: str
    connector1: str  # "Segment/point" of the parent side
    connector2: str  # "Segment/point" of the child side


@dataclass(frozen=True)
class MvnxErgonomicJointAngle:
    label: str
    index: int
    parent_segment: str
    child_segment: str


@dataclass(frozen=True)
class MvnxSubject:
    label: str
    frame_rate: float
    segment_count: int
    configuration: str
    rec_date: str
    original_filename: str
    user_scenario: str
    attributes: Mapping[str, str]  # every attribute of <subject>, as written
    segments: tuple[MvnxSegment, ...]
    sensors: tuple[str, ...]
    joints: tuple[MvnxJoint, ...]
    ergonomic_joint_angles: tuple[MvnxErgonomicJointAngle, ...]
    foot_contact_definition: tuple[tuple[str, int], ...]  # (label, index)

    @property
    def segment_labels(self) -> tuple[str, ...]:
        return tuple(s.label for s in self.segments)


@dataclass(frozen=True)
class MvnxFrame:
    """One frame; every field the file carries, as float arrays (None where absent)."""

    type: str  # "normal", "identity", "tpose", "tpose-isb", "npose"
    time_ms: int | None
    index: int | None
    tc: str | None
    ms: int | None  # epoch milliseconds
    orientation: np.ndarray | None = None  # (S, 4) w x y z
    position: np.ndarray | None = None  # (S, 3) m
    velocity: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    angular_velocity: np.ndarray | None = None
    angular_acceleration: np.ndarray | None = None
    foot_contacts: np.ndarray | None = None  # (4,) footContactDefinition order
    sensor_free_acceleration: np.ndarray | None = None  # (N, 3)
    sensor_magnetic_field: np.ndarray | None = None
    sensor_orientation: np.ndarray | None = None  # (N, 4)
    sensor_acceleration: np.ndarray | None = None
    sensor_angular_velocity: np.ndarray | None = None
    joint_angle_deg: np.ndarray | None = None  # (J, 3)
    joint_angle_xzy_deg: np.ndarray | None = None
    joint_angle_ergo_deg: np.ndarray | None = None  # (E, 3)
    joint_angle_ergo_xzy_deg: np.ndarray | None = None
    center_of_mass: np.ndarray | None = None  # (3,) m
    extra: Mapping[str, np.ndarray] = field(default_factory=dict)  # unknown per-frame elements, flat

    def fields(self) -> dict[str, np.ndarray]:
        """The per-frame arrays present, by attribute name."""
        names = [a for a, _, _ in FRAME_FIELDS.values()]
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}


@dataclass(frozen=True)
class MvnxFile:
    """Everything before the normal frames."""

    path: Path
    version: str
    mvn_version: str
    mvn_build: str
    comment: str
    subject: MvnxSubject
    special_frames: Mapping[str, MvnxFrame]  # by type
    reference_pose: str | None = None  # the special frame the point offsets were written in (REFERENCE_POSES)


@dataclass(frozen=True)
class MvnxTake:
    """A whole take: the header and the normal frames stacked, T frames."""

    file: MvnxFile
    time_ms: np.ndarray  # (T,)
    index: np.ndarray  # (T,)
    tc: tuple[str, ...]
    ms: np.ndarray  # (T,) epoch ms
    arrays: Mapping[str, np.ndarray]  # attribute name -> (T, ...) for fields present in every frame

    @property
    def frame_count(self) -> int:
        return int(self.time_ms.shape[0])

    @property
    def orientation(self) -> np.ndarray:
        return self.arrays["orientation"]

    @property
    def position(self) -> np.ndarray:
        return self.arrays["position"]


class MvnxReader:
    """Streaming reader: ``file`` (the header) is read on opening; ``frames()`` yields normal frames.

    Use as a context manager, or call close(). Errors in the data raise InputError naming the file
    and the line (XML syntax) or the frame (values).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._stream = open(self.path, "rb")
        except OSError as exc:
            raise InputError(f"{self.path}: cannot open MVNX file ({exc.strerror or exc})") from None
        self._events = iterparse(self._stream, events=("start", "end"))
        self._frames_parent: Element | None = None
        self._counts: dict[str, int] = {}
        self._first_normal: MvnxFrame | None = None
        self._done = False
        try:
            self.file = self._read_header()
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> "MvnxReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stream.close()

    # ---- low level ------------------------------------------------------------------------------
    def _next(self) -> tuple[str, Element] | None:
        try:
            return next(self._events)
        except StopIteration:
            return None
        except ParseError as exc:
            line, column = getattr(exc, "position", (None, None))
            reason = str(exc).split(":", 1)[0]  # the message repeats the position after the colon
            raise InputError(f"{self.path}: malformed XML at line {line}, column {column} ({reason})") from None
        except defusedxml.DefusedXmlException as exc:
            raise InputError(f"{self.path}: refused XML construct ({type(exc).__name__}: {exc}); "
                             f"MVNX files declare no entities or DTDs") from None

    def _read_header(self) -> MvnxFile:
        root_attrs: dict[str, str] = {}
        mvn_attrs: dict[str, str] = {}
        comment = ""
        subject_attrs: dict[str, str] = {}
        segments: list[MvnxSegment] = []
        sensors: list[str] = []
        joints: list[MvnxJoint] = []
        ergo: list[MvnxErgonomicJointAngle] = []
        contacts: list[tuple[str, int]] = []
        special: dict[str, MvnxFrame] = {}
        depth_path: list[str] = []
        while True:
            event = self._next()
            if event is None:
                self._done = True
                break
            kind, elem = event
            tag = _local(elem.tag)
            if kind == "start":
                depth_path.append(tag)
                if tag == "mvnx":
                    root_attrs = dict(elem.attrib)
                    if elem.tag.startswith("{") and not elem.tag.startswith("{" + NAMESPACE + "}"):
                        raise InputError(f"{self.path}: root element {elem.tag} is not in MVNX's namespace {NAMESPACE}")
                elif tag == "subject":
                    subject_attrs = dict(elem.attrib)  # a start tag already carries its attributes
                elif tag == "frames":
                    self._frames_parent = elem
                    self._counts = {k: _int(v, self.path, f"frames {k}") for k, v in elem.attrib.items()
                                    if k in ("segmentCount", "sensorCount", "jointCount")}
                elif tag == "frame" and elem.get("type") == "normal":
                    # the header ends where the first normal frame begins; finish reading it
                    self._first_normal = self._finish_frame(elem, depth_path)
                    break
                continue
            depth_path.pop()
            parent = depth_path[-1] if depth_path else ""
            if tag == "mvnx" and not depth_path:
                self._done = True
            elif tag == "mvn" and parent == "mvnx":
                mvn_attrs = dict(elem.attrib)
            elif tag == "comment" and parent == "mvnx":
                comment = (elem.text or "").strip()
            elif tag == "segment":
                segments.append(self._segment(elem, root_attrs.get("version", "")))
                elem.clear()
            elif tag == "sensor" and parent == "sensors":
                sensors.append(elem.get("label", ""))
            elif tag == "joint" and parent == "joints":
                joints.append(MvnxJoint(elem.get("label", ""), _child_text(elem, "connector1"),
                                        _child_text(elem, "connector2")))
                elem.clear()
            elif tag == "ergonomicJointAngle":
                ergo.append(MvnxErgonomicJointAngle(elem.get("label", ""), _int(elem.get("index", "0"), self.path, "index"),
                                                    elem.get("parentSegment", ""), elem.get("childSegment", "")))
            elif tag == "contactDefinition":
                contacts.append((elem.get("label", ""), _int(elem.get("index", "0"), self.path, "index")))
            elif tag == "frame":
                frame = self._frame(elem)
                special[frame.type] = frame
                self._drop(elem)
        if not root_attrs:
            raise InputError(f"{self.path}: not an MVNX file (no <mvnx> root element)")
        version = root_attrs.get("version", "")
        if version not in SUPPORTED_VERSIONS:
            raise InputError(f"{self.path}: MVNX version {version!r} is not supported (3 or 4)")
        subject = MvnxSubject(
            label=subject_attrs.get("label", ""),
            frame_rate=_float(subject_attrs.get("frameRate", "nan"), self.path, "frameRate"),
            segment_count=_int(subject_attrs.get("segmentCount", str(len(segments))), self.path, "segmentCount"),
            configuration=subject_attrs.get("configuration", ""),
            rec_date=subject_attrs.get("recDate", ""),
            original_filename=subject_attrs.get("originalFilename", ""),
            user_scenario=subject_attrs.get("userScenario", ""),
            attributes=subject_attrs,
            segments=tuple(segments),
            sensors=tuple(sensors),
            joints=tuple(joints),
            ergonomic_joint_angles=tuple(ergo),
            foot_contact_definition=tuple(contacts),
        )
        self._rows = {
            "segment": self._counts.get("segmentCount", subject.segment_count),
            "sensor": self._counts.get("sensorCount", len(sensors)),
            "joint": self._counts.get("jointCount", len(joints)),
            "ergo": len(ergo),
            "contact": FOOT_CONTACT_COUNT,
            "one": 1,
        }
        special = {kind: self._check(frame) for kind, frame in special.items()}
        if self._first_normal is not None:
            self._first_normal = self._check(self._first_normal)
        reference = next((kind for kind in REFERENCE_POSES if kind in special), None)
        if reference is not None:
            subject = replace(subject, segments=self._at_identity(subject.segments, special[reference]))
        return MvnxFile(self.path, version, mvn_attrs.get("version", ""), mvn_attrs.get("build", ""), comment,
                        subject, special, reference)

    def _at_identity(self, segments: tuple[MvnxSegment, ...], reference: MvnxFrame) -> tuple[MvnxSegment, ...]:
        """The segments with every point offset re-expressed at the identity pose: R(q_ref)^-1 offset,
        q_ref the segment's orientation in the reference frame (module docstring). Segments pair with
        the frame's orientation rows in file order, as they do in every frame."""
        if reference.orientation is None:
            if reference.type == "identity":  # every segment frame is the world's there by definition
                return segments
            raise InputError(f"{self.path}: the {reference.type} frame has no orientation, so the segment point "
                             f"offsets written in its segment frames cannot be placed on the segments")
        if reference.orientation.shape[0] != len(segments):
            raise InputError(f"{self.path}: the {reference.type} frame has {reference.orientation.shape[0]} segment "
                             f"orientations for {len(segments)} segments, so the point offsets written in its "
                             f"segment frames cannot be placed on the segments")
        rotations = quat_to_matrix(quat_normalize(reference.orientation))  # (S, 3, 3) segment -> world
        out = []
        for segment, rotation in zip(segments, rotations):
            points = []
            for point in segment.points:
                position = rotation.T @ point.as_written  # R^-1 = R^T
                position.setflags(write=False)
                points.append(replace(point, position=position))
            out.append(replace(segment, points=tuple(points)))
        return tuple(out)

    def _finish_frame(self, start: Element, depth_path: list[str]) -> MvnxFrame:
        depth = len(depth_path)
        while True:
            event = self._next()
            if event is None:
                raise InputError(f"{self.path}: file ends inside frame {start.get('index')}")
            kind, elem = event
            if kind == "start":
                depth_path.append(_local(elem.tag))
                continue
            depth_path.pop()
            if elem is start and len(depth_path) == depth - 1:
                frame = self._frame(elem)
                self._drop(elem)
                return frame

    def _drop(self, elem: Element) -> None:
        elem.clear()
        if self._frames_parent is not None:
            try:
                self._frames_parent.remove(elem)
            except ValueError:
                pass

    def _segment(self, elem: Element, version: str) -> MvnxSegment:
        points = []
        for point in (e for e in elem.iter() if _local(e.tag) == "point"):
            pos_el = next((c for c in point if _local(c.tag) in ("pos_b", "pos_s")), None)
            label = point.get("label", "")
            if pos_el is None:
                raise InputError(f"{self.path}: point {label!r} of segment {elem.get('label')!r} has no pos_b/pos_s")
            pos = _floats(pos_el.text, self.path, f"segment {elem.get('label')} point {label}")
            if pos.shape != (3,):
                raise InputError(f"{self.path}: point {label!r} of segment {elem.get('label')!r} has "
                                 f"{pos.size} values, not 3")
            pos.setflags(write=False)
            points.append(MvnxPoint(label, pos, pos))
        return MvnxSegment(elem.get("label", ""), _int(elem.get("id", "0"), self.path, "segment id"), tuple(points))

    def _frame(self, elem: Element) -> MvnxFrame:
        where = f"frame {elem.get('index', elem.get('type', '?'))}"
        values: dict[str, np.ndarray] = {}
        extra: dict[str, np.ndarray] = {}
        for child in elem:
            tag = _local(child.tag)
            data = _floats(child.text, self.path, f"{where} {tag}")
            if tag in FRAME_FIELDS:
                values[FRAME_FIELDS[tag][0]] = data
            else:
                extra[tag] = data
        index = elem.get("index")
        return MvnxFrame(
            type=elem.get("type", "normal"),
            time_ms=None if elem.get("time") is None else _int(elem.get("time"), self.path, f"{where} time"),
            index=None if index is None else _int(index, self.path, f"{where} index"),
            tc=elem.get("tc"),
            ms=None if elem.get("ms") is None else _int(elem.get("ms"), self.path, f"{where} ms"),
            extra=extra,
            **values,
        )

    def _check(self, frame: MvnxFrame) -> MvnxFrame:
        """Shape the flat arrays (rows x width) and check their lengths; the frame with shaped arrays."""
        shaped = {}
        for tag, (name, width, rows_kind) in FRAME_FIELDS.items():
            flat = getattr(frame, name)
            if flat is None:
                continue
            rows = self._rows[rows_kind]
            if flat.size != rows * width:
                raise InputError(f"{self.path}: frame {frame.index if frame.index is not None else frame.type} "
                                 f"{tag} has {flat.size} values, expected "
                                 f"{rows} x {width}")
            shaped[name] = flat.reshape(rows * width) if rows_kind in ("contact", "one") else flat.reshape(rows, width)
        for array in shaped.values():
            array.setflags(write=False)
        return _replace(frame, shaped)

    # ---- the frames -----------------------------------------------------------------------------
    def frames(self) -> Iterator[MvnxFrame]:
        """Normal frames in file order, one held in memory at a time."""
        if self._first_normal is not None:
            first, self._first_normal = self._first_normal, None
            yield first
        if self._done:
            return
        depth_path: list[str] = []
        while True:
            event = self._next()
            if event is None:
                return
            kind, elem = event
            if kind == "start":
                if _local(elem.tag) == "frame":
                    yield self._check(self._finish_frame(elem, [*depth_path, "frame"]))
                else:
                    depth_path.append(_local(elem.tag))
                continue
            if depth_path:
                depth_path.pop()


def _replace(frame: MvnxFrame, values: dict[str, np.ndarray]) -> MvnxFrame:
    return replace(frame, **values)


def _child_text(elem: Element, name: str) -> str:
    for child in elem:
        if _local(child.tag) == name:
            return (child.text or "").strip()
    return ""


def _floats(text: str | None, path: Path, where: str) -> np.ndarray:
    try:
        return np.array((text or "").split(), dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}: {where}: values are not numbers") from None


def _int(text: str | None, path: Path, where: str) -> int:
    try:
        return int(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"{path}: {where}: {text!r} is not an integer") from None


def _float(text: str, path: Path, where: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise InputError(f"{path}: {where}: {text!r} is not a number") from None


def read_mvnx_header(path: str | Path) -> MvnxFile:
    """The header (subject, segments, special frames) without reading the normal frames."""
    with MvnxReader(path) as reader:
        return reader.file


def iter_mvnx_frames(path: str | Path) -> Iterator[MvnxFrame]:
    """The normal frames of a file, streamed."""
    with MvnxReader(path) as reader:
        yield from reader.frames()


def load_mvnx(path: str | Path) -> MvnxTake:
    """The whole take with the normal frames stacked into (T, ...) arrays."""
    with MvnxReader(path) as reader:
        frames = list(reader.frames())
        header = reader.file
    names = [n for n, _, _ in FRAME_FIELDS.values()]
    present = [n for n in names if frames and all(getattr(f, n) is not None for f in frames)]
    arrays = {n: np.stack([getattr(f, n) for f in frames]) for n in present}
    for array in arrays.values():
        array.setflags(write=False)
    return MvnxTake(
        file=header,
        time_ms=np.array([-1 if f.time_ms is None else f.time_ms for f in frames], dtype=np.int64),
        index=np.array([-1 if f.index is None else f.index for f in frames], dtype=np.int64),
        tc=tuple(f.tc or "" for f in frames),
        ms=np.array([-1 if f.ms is None else f.ms for f in frames], dtype=np.int64),
        arrays=arrays,
    )

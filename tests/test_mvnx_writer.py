"""MVNX export of a session's MVN stream: read back through ingest.mvnx, against the decoded samples,
the simulated ground truth, the real MVN export's structure and the MVNX schema."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from defusedxml.ElementTree import parse as parse_xml
from hypothesis import given, settings
from hypothesis import strategies as st

from core.conventions import MVN_SEGMENTS
from core.errors import UsageError
from core.samples import Sample
from devices import mvn
from devices.decoding import decode_capture
from devices.registry import KINDS
from ingest.mvnx import NAMESPACE, load_mvnx
from ingest.mvnx_writer import format_numbers, format_time_code, write_session_mvnx
from ingest.session import SessionWriter, device_message_json, open_session
from sim.segment_motion import (
    MVN_OFFSETS_M,
    MVN_PARENTS,
    STANDING_PELVIS_HEIGHT_M,
    generate_motion,
)

STREAM = Path(__file__).resolve().parent.parent / "data" / "streams" / "xsens-mvn.pcap"
SESSION_START_UTC = "2024-03-05T10:20:30.456+00:00"
ARRIVAL_DELAY_NS = 5_000_000  # session time = device time + 5 ms in these sessions
FLOAT32_RTOL = 2.0 ** -24  # half a float32 ulp: what 9 significant digits keep


def _ns(name: str) -> str:
    return f"{{{NAMESPACE}}}{name}"


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


@pytest.fixture(scope="module")
def shipped_items() -> list:
    return list(decode_capture(KINDS["xsens-mvn"], STREAM))


def _write_session(path: Path, devices: dict[str, tuple[str, list]], metadata: dict | None = None) -> Path:
    """A session as the recorder writes one: samples with session times, DeviceMessages as events."""
    with SessionWriter(path) as writer:
        writer.add_metadata("session", {"started_utc": SESSION_START_UTC})
        for name, values in (metadata or {}).items():
            writer.add_metadata(name, values)
        for device_id, (kind, items) in devices.items():
            writer.add_device(device_id, kind, url="udp://:9763")
            for item in items:
                t = (item.device_time_ns or 0) + ARRIVAL_DELAY_NS
                if isinstance(item, Sample):
                    writer.write_sample(device_id, dataclasses.replace(item, session_time_ns=t), t + 1000)
                else:
                    writer.write_event(device_id, t, device_message_json(item))
    return path


def _decode_datagrams(datagrams: list[tuple[int, bytes]], **options) -> list:
    decoder = mvn.Decoder(**options)
    items = [item for _, data in datagrams for item in decoder.feed(data)]
    return items + decoder.finish()


def _poses(items: list, message: str = "02") -> list[Sample]:
    return [i for i in items if isinstance(i, Sample) and i.message == message]


@pytest.fixture(scope="module")
def shipped_export(tmp_path_factory, shipped_items):
    tmp = tmp_path_factory.mktemp("shipped")
    session = open_session(_write_session(tmp / "s.mcap", {"mvn": ("xsens-mvn", shipped_items)}))
    out = tmp / "take.mvnx"
    report = write_session_mvnx(session, out)
    return out, report, load_mvnx(out)


# ---- the shipped stream ---------------------------------------------------------------------------

def test_orientations_and_positions_read_back_equal_the_decoded_samples_to_float32_precision(shipped_items,
                                                                                             shipped_export):
    _, report, take = shipped_export
    poses = _poses(shipped_items)
    assert take.frame_count == report["frames"] == len(poses) == 240
    np.testing.assert_allclose(take.orientation, np.stack([p.quaternion for p in poses]), rtol=FLOAT32_RTOL, atol=0)
    np.testing.assert_allclose(take.position, np.stack([p.position for p in poses]), rtol=FLOAT32_RTOL, atol=0)
    # the stream's quaternions are float32 values: they come back bit for bit
    sent = np.stack([p.quaternion for p in poses]).astype(np.float32)
    assert np.array_equal(take.orientation.astype(np.float32), sent)


def test_frame_times_indices_and_epoch_ms_come_from_the_device_time_code(shipped_items, shipped_export):
    _, _, take = shipped_export
    device_ms = np.array([p.device_time_ns // 1_000_000 for p in _poses(shipped_items)])
    np.testing.assert_array_equal(take.time_ms, device_ms - device_ms[0])
    assert list(take.index) == list(range(240))
    start_ms = 1709634030456  # 2024-03-05T10:20:30.456Z
    np.testing.assert_array_equal(take.ms, start_ms + device_ms + ARRIVAL_DELAY_NS // 1_000_000)
    assert take.tc[0] == "00:00:00:00" and take.tc[60] == "00:00:01:00"  # 60 frames = one second at 60 Hz


def test_subject_has_the_measured_60_hz_rate_mvn_segment_labels_and_ids_and_the_actor_name(shipped_export):
    _, report, take = shipped_export
    subject = take.file.subject
    assert take.file.version == "4" and subject.segment_count == 23
    assert subject.frame_rate == 60.0 == report["frame_rate"]  # the shipped stream is 60 Hz (sim/streams.py)
    assert subject.segment_labels == MVN_SEGMENTS
    assert [s.id for s in subject.segments] == list(range(1, 24))
    assert subject.label == "Actor 1"  # the type-12 meta data "name" tag: the session names no subject
    assert subject.rec_date == "Tue Mar 5 10:20:30.456 2024"
    assert subject.original_filename.endswith("s.mcap")
    assert subject.attributes["torsoColor"] == "#e96417"  # meta data color E96417


def test_segment_points_are_the_scale_messages_joint_offsets_of_the_simulated_skeleton(shipped_export):
    _, report, take = shipped_export
    assert report["points"] == "scale_points"
    segments = take.file.subject.segments
    for c in range(1, 23):
        parent, child = segments[MVN_PARENTS[c]], segments[c]
        joint = mvn.JOINT_OF_SEGMENT[MVN_SEGMENTS[c]]
        np.testing.assert_allclose(parent.point(joint).position, MVN_OFFSETS_M[c], atol=1e-7)
        np.testing.assert_array_equal(child.point(joint).position, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(segments[0].point("pHipOrigin").position, [0.0, 0.0, 0.0])
    joints = take.file.subject.joints
    assert len(joints) == 22 and (joints[0].connector1, joints[0].connector2) == ("Pelvis/jL5S1", "L5/jL5S1")


def test_identity_frame_holds_the_scale_segment_origins_of_the_standing_pose(shipped_export):
    _, _, take = shipped_export
    identity = take.file.special_frames["identity"]
    expected = np.zeros((23, 3))
    expected[0] = [0.0, 0.0, STANDING_PELVIS_HEIGHT_M]
    for s in range(1, 23):
        expected[s] = expected[MVN_PARENTS[s]] + MVN_OFFSETS_M[s]
    np.testing.assert_allclose(identity.position, expected, atol=1e-6)
    np.testing.assert_array_equal(identity.orientation, np.tile([1.0, 0.0, 0.0, 0.0], (23, 1)))


def test_session_subject_metadata_names_the_subject_before_the_stream_actor(tmp_path, shipped_items):
    session = open_session(_write_session(tmp_path / "s.mcap", {"mvn": ("xsens-mvn", shipped_items)},
                                          {"subject": {"name": "P01 <Anna & \"Bo\">\x01"}}))
    write_session_mvnx(session, tmp_path / "o.mvnx")
    assert load_mvnx(tmp_path / "o.mvnx").file.subject.label == "P01 <Anna & \"Bo\">"  # escaped; control char dropped


# ---- kinematics (types 21 and 22) --------------------------------------------------------------------

@pytest.fixture(scope="module")
def kinematics_motion():
    return generate_motion(1.0, 60.0)


def test_linear_and_angular_kinematics_of_each_counter_become_the_frames_velocity_and_angular_rates(
        tmp_path, kinematics_motion):
    motion = kinematics_motion
    items = _decode_datagrams(mvn.encode_motion(motion, types=("02", "21", "22")))
    session = open_session(_write_session(tmp_path / "s.mcap", {"mvn": ("xsens-mvn", items)}))
    report = write_session_mvnx(session, tmp_path / "o.mvnx")
    take = load_mvnx(tmp_path / "o.mvnx")
    assert take.frame_count == motion.time_s.shape[0] == 60
    assert report["elements"] == {name: 60 for name in ("orientation", "position", "velocity", "acceleration",
                                                        "angularVelocity", "angularAcceleration")}
    # ground truth: the simulated motion, through float32 cm on the wire
    np.testing.assert_allclose(take.arrays["velocity"], motion.velocity, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(take.arrays["acceleration"], motion.free_acceleration, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(take.arrays["angular_velocity"], motion.angular_velocity, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(take.arrays["angular_acceleration"], motion.angular_acceleration, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(take.position, motion.position, rtol=1e-6, atol=1e-7)


def test_a_frame_without_its_type_21_sample_keeps_its_pose_and_lacks_only_velocity(tmp_path, kinematics_motion):
    items = _decode_datagrams(mvn.encode_motion(kinematics_motion, types=("02", "21")))
    items = [i for i in items if not (isinstance(i, Sample) and i.message == "21" and i.counter == 7)]
    session = open_session(_write_session(tmp_path / "s.mcap", {"mvn": ("xsens-mvn", items)}))
    report = write_session_mvnx(session, tmp_path / "o.mvnx")
    assert report["frames"] == 60 and report["elements"]["velocity"] == 59
    take = load_mvnx(tmp_path / "o.mvnx")
    assert "velocity" not in take.arrays  # not in every frame
    assert take.frame_count == 60


def test_lost_samples_leave_gaps_in_index_and_time_but_not_in_the_measured_rate(tmp_path, shipped_items):
    kept = [i for i in shipped_items if not (isinstance(i, Sample) and 100 <= i.counter < 130)]
    session = open_session(_write_session(tmp_path / "s.mcap", {"mvn": ("xsens-mvn", kept)}))
    report = write_session_mvnx(session, tmp_path / "o.mvnx")
    take = load_mvnx(tmp_path / "o.mvnx")
    assert report["frame_rate"] == 60 and take.frame_count == 210
    assert take.index[99] == 99 and take.index[100] == 130
    assert take.time_ms[100] - take.time_ms[99] == round(31 * 1000 / 60)


def test_frame_rate_option_sets_the_subject_rate_and_keeps_device_times(tmp_path, shipped_items):
    session = open_session(_write_session(tmp_path / "s.mcap", {"mvn": ("xsens-mvn", shipped_items)}))
    write_session_mvnx(session, tmp_path / "o.mvnx", frame_rate=120)
    take = load_mvnx(tmp_path / "o.mvnx")
    assert take.file.subject.frame_rate == 120.0 and take.time_ms[1] == 17
    with pytest.raises(UsageError):
        write_session_mvnx(session, tmp_path / "bad.mvnx", frame_rate=0)


# ---- choosing what to export ------------------------------------------------------------------------

def test_a_session_without_an_mvn_device_is_a_usage_error_and_writes_nothing(tmp_path):
    items = list(decode_capture(KINDS["witmotion"], STREAM.with_name("witmotion.bin")))[:20]
    session = open_session(_write_session(tmp_path / "s.mcap", {"imu": ("witmotion", items)}))
    with pytest.raises(UsageError, match="no xsens-mvn device"):
        write_session_mvnx(session, tmp_path / "o.mvnx")
    assert list(tmp_path.iterdir()) == [tmp_path / "s.mcap"]


def test_two_mvn_devices_need_a_device_id_and_the_named_one_is_exported(tmp_path, shipped_items):
    other = _decode_datagrams(mvn.encode_motion(generate_motion(0.5, 60.0)))
    session = open_session(_write_session(tmp_path / "s.mcap", {"a": ("xsens-mvn", shipped_items),
                                                                 "b": ("xsens-mvn", other)}))
    with pytest.raises(UsageError, match="several"):
        write_session_mvnx(session, tmp_path / "o.mvnx")
    assert write_session_mvnx(session, tmp_path / "o.mvnx", device_id="b")["frames"] == 30
    with pytest.raises(UsageError):
        write_session_mvnx(session, tmp_path / "o.mvnx", device_id="missing")


def test_two_characters_in_one_stream_need_a_character_and_each_exports_its_own_body(tmp_path):
    motion = generate_motion(0.5, 60.0)
    items = _decode_datagrams(mvn.encode_motion(motion, characters=2, character_spacing_m=1.5))
    session = open_session(_write_session(tmp_path / "s.mcap", {"mvn": ("xsens-mvn", items)}))
    with pytest.raises(UsageError, match="several characters"):
        write_session_mvnx(session, tmp_path / "o.mvnx")
    write_session_mvnx(session, tmp_path / "o.mvnx", character=1)
    take = load_mvnx(tmp_path / "o.mvnx")
    assert take.file.subject.label == "Actor 2"
    np.testing.assert_allclose(take.position, motion.position + [0.0, 1.5, 0.0], rtol=1e-6, atol=1e-6)


def test_without_a_scale_message_each_segment_has_only_its_origin_point_and_no_identity_frame(tmp_path):
    items = _decode_datagrams(mvn.encode_motion(generate_motion(0.5, 60.0), character_info=False))
    session = open_session(_write_session(tmp_path / "s.mcap", {"mvn": ("xsens-mvn", items)}))
    report = write_session_mvnx(session, tmp_path / "o.mvnx")
    take = load_mvnx(tmp_path / "o.mvnx")
    assert report["points"] == "none"
    assert all(len(s.points) == 1 and not s.points[0].position.any() for s in take.file.subject.segments)
    assert take.file.subject.segments[1].points[0].label == "jL5S1"
    assert take.file.subject.joints == () and "identity" not in take.file.special_frames
    assert take.file.subject.label == "mvn"  # no subject metadata, no meta data: the device id


def test_scale_segment_origins_alone_give_each_segment_its_child_joints(tmp_path, shipped_items):
    """MVN sends the origins and the points in separate type-13 datagrams: with only the origins
    kept, the joints come from origin differences (the scale pose has identity orientations)."""
    kept = [i for i in shipped_items if isinstance(i, Sample) or i.message != "13" or i.content["scale"]["segments"]]
    session = open_session(_write_session(tmp_path / "s.mcap", {"mvn": ("xsens-mvn", kept)}))
    assert write_session_mvnx(session, tmp_path / "o.mvnx")["points"] == "segment_origins"
    segments = load_mvnx(tmp_path / "o.mvnx").file.subject.segments
    for c in range(1, 23):
        joint = mvn.JOINT_OF_SEGMENT[MVN_SEGMENTS[c]]
        np.testing.assert_allclose(segments[MVN_PARENTS[c]].point(joint).position, MVN_OFFSETS_M[c], atol=1e-6)
    assert [p.label for p in segments[0].points] == ["pHipOrigin", "jL5S1", "jRightHip", "jLeftHip"]
    assert len(load_mvnx(tmp_path / "o.mvnx").file.subject.joints) == 22


class _FailingSession:
    """A session whose samples break off mid-export (a damaged file, a full disk under the reader)."""

    def __init__(self, session, fail_after: int) -> None:
        self._session, self._fail_after, self._passes = session, fail_after, 0

    def __getattr__(self, name):
        return getattr(self._session, name)

    def samples(self, device_id):
        self._passes += 1
        for k, sample in enumerate(self._session.samples(device_id)):
            if self._passes == 3 and k == self._fail_after:  # pass 3: writing the frames
                raise OSError(28, "No space left on device")
            yield sample


def test_a_failing_export_leaves_no_file_and_keeps_an_older_export_untouched(tmp_path, shipped_items):
    session = open_session(_write_session(tmp_path / "s.mcap", {"mvn": ("xsens-mvn", shipped_items)}))
    out = tmp_path / "o.mvnx"
    with pytest.raises(OSError):
        write_session_mvnx(_FailingSession(session, 100), out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.mcap"]
    out.write_text("older export")
    with pytest.raises(OSError):
        write_session_mvnx(_FailingSession(session, 100), out)
    assert out.read_text() == "older export" and sorted(p.name for p in tmp_path.iterdir()) == ["o.mvnx", "s.mcap"]


# ---- structure: the real MVN export and the schema ----------------------------------------------------

def _order(root, parent_tag: str) -> list[str]:
    parent = root if _local(root.tag) == parent_tag else root.find(f".//{_ns(parent_tag)}")
    seen: list[str] = []
    for child in parent:
        if not seen or seen[-1] != _local(child.tag):
            seen.append(_local(child.tag))
    return seen


def _is_subsequence(short: list[str], long: list[str]) -> bool:
    it = iter(long)
    return all(tag in it for tag in short)


def test_element_and_attribute_order_follow_the_real_mvn_export(real_data, shipped_export):
    real = parse_xml(real_data / "xsens_upperbody_take.mvnx").getroot()
    ours = parse_xml(shipped_export[0]).getroot()
    assert ours.tag == real.tag == _ns("mvnx") and ours.get("version") == real.get("version") == "4"
    for parent in ("mvnx", "subject", "segment", "point"):
        assert _is_subsequence(_order(ours, parent), _order(real, parent)), parent
    assert _order(ours, "mvnx") == _order(real, "mvnx")  # mvn, comment, subject, securityCode
    subject_attrs = list(ours.find(_ns("subject")).attrib)
    assert [a for a in list(real.find(_ns("subject")).attrib) if a in subject_attrs] == subject_attrs
    assert set(real.find(_ns("subject")).attrib) - set(subject_attrs) == set()
    real_normal = next(f for f in real.iter(_ns("frame")) if f.get("type") == "normal")
    our_normal = next(f for f in ours.iter(_ns("frame")) if f.get("type") == "normal")
    assert list(our_normal.attrib) == list(real_normal.attrib)  # time, index, tc, ms, type
    assert _is_subsequence([_local(c.tag) for c in our_normal], [_local(c.tag) for c in real_normal])
    real_identity = next(f for f in real.iter(_ns("frame")) if f.get("type") == "identity")
    our_identity = next(f for f in ours.iter(_ns("frame")) if f.get("type") == "identity")
    assert list(our_identity.attrib) == list(real_identity.attrib)


_XS = "{http://www.w3.org/2001/XMLSchema}"


def _schema_rules(xsd: Path) -> dict[str, dict]:
    """Per element of the MVNX schema: required attributes, integer attributes, allowed and required children."""
    rules = {}
    for element in parse_xml(xsd).getroot().findall(f"{_XS}element"):
        required, integers, children, needed = [], [], [], []
        for attr in element.iter(f"{_XS}attribute"):
            if attr.get("use") == "required":
                required.append(attr.get("name"))
            if attr.get("type") == "xsd:nonNegativeInteger":
                integers.append(attr.get("name"))

        def walk(node, optional, children=children, needed=needed):
            for child in node:
                if child.tag == f"{_XS}sequence":
                    walk(child, optional or child.get("minOccurs") == "0")
                elif child.tag == f"{_XS}element":
                    name = child.get("ref", "").split(":")[-1]
                    children.append(name)
                    if not optional and child.get("minOccurs") != "0":
                        needed.append(name)

        for sequence in element.findall(f"{_XS}complexType/{_XS}sequence"):  # the element's content model
            walk(sequence, sequence.get("minOccurs") == "0")
        sequences = element.findall(f"{_XS}complexType/{_XS}sequence")
        rules[element.get("name")] = {"required": required, "integers": integers, "children": children,
                                      "needed": needed, "has_sequence": bool(sequences)}
    return rules


def _violations(path: Path, rules: dict[str, dict]) -> set[tuple[str, str, str]]:
    found = set()
    for element in parse_xml(path).getroot().iter():
        name = _local(element.tag)
        rule = rules.get(name)
        if rule is None:
            continue
        for attr in rule["required"]:
            if attr not in element.attrib:
                found.add((name, "missing attribute", attr))
        for attr in rule["integers"]:
            if attr in element.attrib and not element.get(attr).isdigit():
                found.add((name, "not an integer", attr))
        kids = [_local(c.tag) for c in element]
        for kid in kids:
            if rule["has_sequence"] and kid not in rule["children"]:
                found.add((name, "undeclared child", kid))
        for kid in rule["needed"]:
            if kid not in kids:
                found.add((name, "missing child", kid))
        declared = [k for k in kids if k in rule["children"]]
        if declared != sorted(declared, key=rule["children"].index):
            found.add((name, "child order", ""))
    return found


def test_export_meets_every_schema_rule_that_the_real_version_4_export_meets(real_data, shipped_export):
    """The schema describes an older MVNX (pos_s points, an index on every frame, no footContacts):
    the real version-4 export breaks those rules, so only the rules it keeps are held to."""
    rules = _schema_rules(real_data / "mvnx_schema.xsd")
    real_breaks = _violations(real_data / "xsens_upperbody_take.mvnx", rules)
    assert ("point", "missing child", "pos_s") in real_breaks  # the schema predates version 4
    ours = _violations(shipped_export[0], rules)
    assert ours - real_breaks == set()


# ---- number and time formats --------------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.floats(width=32, allow_nan=False, allow_infinity=False))
def test_every_float32_reads_back_exactly_from_positional_text(value):
    text = format_numbers([value])
    assert "e" not in text and "E" not in text
    assert np.float32(float(text)) == np.float32(value)


def test_numbers_are_written_positionally_with_nine_significant_digits():
    assert format_numbers([0.0, 1.0, -0.5, 0.1234567891, 1.5e-5, 1234.5]) == "0 1 -0.5 0.123456789 0.000015 1234.5"


def test_time_code_counts_frames_within_the_second():
    assert format_time_code(3_723_500_000_000, 60) == "01:02:03:30"  # 3723.5 s at 60 Hz
    assert format_time_code(999_000_000, 240) == "00:00:00:239"

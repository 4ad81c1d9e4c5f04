"""MVNX of every version (issue 10): a version 3 file (MVN Studio 4.x) gives the Motion, skeleton,
MVN-rig BVH and joint angles of the same take written as version 4.

No real version 3 take is shipped, so one is made from the real version 4 take
(../shared/data/real/xsens_upperbody_take.mvnx) by ``version3_text``: the differences between the
versions written out by hand, independently of the reader (the names, the hands' points, the special
frames and the frame the point offsets are written in), over the same normal frames.
"""
from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from body.motion import load_motion
from body.skeleton import (
    JOINT_INDEX,
    MVN_TO_BODY,
    MVN_TO_SMPL,
    forward_kinematics,
    skeleton_from_height,
    skeleton_from_mvn_points,
)
from core.conventions import SMPL_JOINTS
from core.errors import InputError
from core.rotations import quat_multiply, quat_normalize, quat_to_matrix
from ingest.mvnx import load_mvnx
from ingest.mvnx_motion import joint_angles, motion_from_mvnx, mvn_identity_points, mvnx_to_bvh, skeleton_from_mvnx
from jobs.convert import convert_file

TAKE = "xsens_upperbody_take.mvnx"
NS = "http://www.xsens.com/mvn/mvnx"
XSI = "http://www.w3.org/2001/XMLSchema-instance"
# What version 3 calls differently (issue 10): the clavicle joints on T8, joint labels and points alike.
V3_NAMES = {"jRightT4Shoulder": "jRightC7Shoulder", "jLeftT4Shoulder": "jLeftC7Shoulder"}
# Version 3 hands have pTopOfHand, pPinky and pBallHand (the take has them too) but no palm point.
V4_ONLY_POINTS = ("pRightHandPalm", "pLeftHandPalm")
# The npose made for the version 3 file: the tpose with each arm (upper arm, forearm, hand) turned
# down about the world's forward axis (x), the right arm by +90 deg (-y to -z), the left by -90 deg.
NPOSE_ARM_TURN_DEG = {"Right": 90.0, "Left": -90.0}
HANDS = ("left_hand", "right_hand")
# Where version 3 has no palm, the SMPL hand joints come from Winter's proportions (body.skeleton):
# measured 20.2 mm from the version 4 palm points on this subject.
HAND_FALLBACK_TOLERANCE_M = 0.025


def _tag(name: str) -> str:
    return f"{{{NS}}}{name}"


def _numbers(values) -> str:
    return " ".join(f"{v:.6f}" for v in np.ravel(values))


def _about_x(degrees: float) -> np.ndarray:
    half = np.deg2rad(degrees) / 2
    return np.array([np.cos(half), np.sin(half), 0.0, 0.0])


@functools.lru_cache(maxsize=4)
def version3_text(v4_path: Path, rename: tuple[tuple[str, str], ...] = tuple(V3_NAMES.items())) -> str:
    """The version 4 take at ``v4_path`` rewritten as MVNX version 3 writes it (module docstring):
    version="3"; the names of ``rename`` (version 3's by default) on joint labels, connectors and
    points; the palm points dropped; the identity and tpose-isb frames dropped and an npose frame
    (tpose with the arms turned down, positions chained through the joints) put after the tpose;
    every point offset written as ``pos_s`` in its segment's frame at that npose: offset =
    R(q_npose) pos_b, so that world point = p + R(q) R(q_npose)^-1 offset. The normal frames are
    kept as they are: the motion they carry is what must come out the same."""
    ET.register_namespace("", NS)
    ET.register_namespace("xsi", XSI)
    names = dict(rename)
    root = ET.parse(v4_path).getroot()
    root.set("version", "3")
    subject = root.find(_tag("subject"))
    segments = subject.find(_tag("segments")).findall(_tag("segment"))
    labels = [s.get("label") for s in segments]
    frames = subject.find(_tag("frames"))
    special = {f.get("type"): f for f in frames.findall(_tag("frame")) if f.get("type") != "normal"}
    tpose = special["tpose"]
    q = np.array(tpose.find(_tag("orientation")).text.split(), float).reshape(-1, 4)
    for i, label in enumerate(labels):
        for side, degrees in NPOSE_ARM_TURN_DEG.items():
            if label in (f"{side}UpperArm", f"{side}ForeArm", f"{side}Hand"):
                q[i] = quat_multiply(_about_x(degrees), q[i])  # turned in the world, after the tpose
    rotation = quat_to_matrix(quat_normalize(q))
    body = {}  # (segment, point label as version 3 writes it) -> offset at the identity pose (pos_b)
    for i, segment in enumerate(segments):
        points = segment.find(_tag("points"))
        for point in list(points):
            if point.get("label") in V4_ONLY_POINTS:
                points.remove(point)
                continue
            label = names.get(point.get("label"), point.get("label"))
            point.set("label", label)
            pos = point.find(_tag("pos_b"))
            offset = np.array(pos.text.split(), float)
            body[(labels[i], label)] = offset
            pos.tag = _tag("pos_s")
            pos.text = _numbers(rotation[i] @ offset)
    chain = []
    for joint in subject.find(_tag("joints")).findall(_tag("joint")):
        joint.set("label", names.get(joint.get("label"), joint.get("label")))
        ends = []
        for connector in (joint.find(_tag("connector1")), joint.find(_tag("connector2"))):
            segment, point = connector.text.split("/")
            connector.text = f"{segment}/{names.get(point, point)}"
            ends.append((segment, names.get(point, point)))
        chain.append(ends)
    position = {labels[0]: np.array(tpose.find(_tag("position")).text.split(), float)[:3]}
    for (parent, point1), (child, point2) in chain:  # MVN lists parents before children
        i, k = labels.index(parent), labels.index(child)
        position[child] = position[parent] + rotation[i] @ body[(parent, point1)] - rotation[k] @ body[(child, point2)]
    npose = ET.Element(_tag("frame"), dict(tpose.attrib, type="npose"))
    npose.text, npose.tail = tpose.text, tpose.tail
    for name, values in (("orientation", q), ("position", [position[label] for label in labels])):
        child = ET.SubElement(npose, _tag(name))
        child.text, child.tail = _numbers(values), tpose.find(_tag(name)).tail
    frames.insert(list(frames).index(tpose) + 1, npose)
    for kind in ("identity", "tpose-isb"):
        frames.remove(special[kind])
    return ET.tostring(root, encoding="unicode", xml_declaration=True)


@pytest.fixture
def v4_path(real_data) -> Path:
    return real_data / TAKE


@pytest.fixture
def v3_path(v4_path, tmp_path) -> Path:
    path = tmp_path / "take_v3.mvnx"
    path.write_text(version3_text(v4_path), encoding="utf-8")
    return path


def _world_joint_points(take, offsets) -> dict[str, np.ndarray]:
    """Per joint of the subject, (T,) distance between the parent's and the child's copy of the joint
    point in the world, each = segment position + R(q) offsets[(segment, point)]."""
    labels = take.file.subject.segment_labels
    rotation = quat_to_matrix(quat_normalize(take.orientation))
    gaps = {}
    for joint in take.file.subject.joints:
        world = []
        for connector in (joint.connector1, joint.connector2):
            segment, point = connector.split("/")
            i = labels.index(segment)
            world.append(take.position[:, i] + np.einsum("tij,j->ti", rotation[:, i], offsets[(segment, point)]))
        gaps[joint.label] = np.linalg.norm(world[0] - world[1], axis=-1)
    return gaps


def _offsets(take, rule: str) -> dict[tuple[str, str], np.ndarray]:
    """Every point offset by a rule: "reader" (MvnxPoint.position), "identity" (R(q_ref)^-1 as_written,
    the rule, computed here), "as written" or "turned the other way" (R(q_ref) as_written)."""
    file = take.file
    q_ref = (file.special_frames[file.reference_pose].orientation if file.reference_pose
             else np.tile([1.0, 0, 0, 0], (len(file.subject.segments), 1)))
    r_ref = quat_to_matrix(quat_normalize(q_ref))
    out = {}
    for i, segment in enumerate(file.subject.segments):
        for p in segment.points:
            out[(segment.label, p.label)] = {"reader": p.position, "identity": r_ref[i].T @ p.as_written,
                                             "as written": p.as_written,
                                             "turned the other way": r_ref[i] @ p.as_written}[rule]
    return out


# ---- what each version's file says -------------------------------------------------------------------
def test_version4_points_are_read_as_written_in_the_identity_frame(v4_path):
    file = load_mvnx(v4_path).file
    assert file.version == "4" and file.reference_pose == "identity"
    for segment in file.subject.segments:
        for p in segment.points:
            np.testing.assert_array_equal(p.position, p.as_written)


def test_version3_points_are_re_expressed_from_the_npose_to_the_identity_pose(v3_path, v4_path):
    v3, v4 = load_mvnx(v3_path).file, load_mvnx(v4_path).file
    assert v3.version == "3" and v3.reference_pose == "npose" and set(v3.special_frames) == {"npose", "tpose"}
    v4_points = {(s.label, V3_NAMES.get(p.label, p.label)): p.position for s in v4.subject.segments for p in s.points}
    elbow = {s.label: s for s in v3.subject.segments}["RightUpperArm"].point("jRightElbow")
    assert abs(elbow.as_written[2]) > 0.2  # written along the hanging arm (-z) ...
    for segment in v3.subject.segments:
        for p in segment.points:  # ... and read back at the identity pose, as version 4 writes it
            np.testing.assert_allclose(p.position, v4_points[(segment.label, p.label)], atol=3e-6)


# ---- the parent/child joint-point invariant --------------------------------------------------------
@pytest.mark.parametrize("version", ["3", "4"])
def test_parent_and_child_copies_of_every_joint_point_coincide_on_every_frame(version, v3_path, v4_path):
    """MVN places a joint's point on both segments it joins, so with the right reference-pose rule
    the two copies meet on every frame (within 1.9 mm on this take, MVN's own, at the T4 shoulders)."""
    take = load_mvnx(v3_path if version == "3" else v4_path)
    for rule in ("reader", "identity"):
        for joint, gap in _world_joint_points(take, _offsets(take, rule)).items():
            assert gap.max() < 0.003, f"version {version}, {rule}: {joint} parts by {gap.max() * 1000:.1f} mm"


@pytest.mark.parametrize("rule", ["as written", "turned the other way"])
def test_a_wrong_reference_pose_rule_parts_version3_joint_points_by_more_than_5cm(rule, v3_path):
    """The invariant above can fail: the version 3 offsets taken as they are written, or turned by
    R(q_npose) instead of its inverse, part the arm joints by tens of centimetres."""
    take = load_mvnx(v3_path)
    gaps = _world_joint_points(take, _offsets(take, rule))
    worst = max(gaps, key=lambda j: gaps[j].max())
    assert gaps[worst].max() > 0.05, f"{rule}: the worst joint {worst} parts by only {gaps[worst].max() * 1000:.1f} mm"
    assert gaps["jRightElbow"].min() > 0.05 and gaps["jLeftElbow"].min() > 0.05  # on every frame


# ---- the same take from both versions ---------------------------------------------------------------
def test_version3_take_gives_the_version4_motion_within_1mm(v3_path, v4_path):
    take3, take4 = load_mvnx(v3_path), load_mvnx(v4_path)
    m3, m4 = motion_from_mvnx(take3), motion_from_mvnx(take4)
    np.testing.assert_allclose(m3.poses, m4.poses, atol=1e-9)  # the same segment orientations
    np.testing.assert_allclose(m3.trans, m4.trans, atol=1e-9)
    np.testing.assert_array_equal(m3.foot_contacts, m4.foot_contacts)
    gap = np.linalg.norm(m3.joints - m4.joints, axis=-1)  # (T, 24)
    body = [JOINT_INDEX[j] for j in SMPL_JOINTS if j not in HANDS]
    assert gap[:, body].max() < 0.001, f"{gap[:, body].max() * 1000:.2f} mm"
    # the hands: version 3 has no palm, so both hand joints come from the proportions
    assert m3.source.startswith("mvnx:") and skeleton_from_mvnx(take3).source.endswith("(hands from proportions)")
    assert gap[:, [JOINT_INDEX[h] for h in HANDS]].max() < HAND_FALLBACK_TOLERANCE_M
    # against version 4 without its palm points (the same rule for the hands) every joint agrees
    no_palm = {k: v for k, v in mvn_identity_points(take4.file.subject).items()
               if k.split("/")[1] not in V4_ONLY_POINTS}
    m4_no_palm = motion_from_mvnx(take4, skeleton_from_mvn_points(no_palm, "v4 without palms"))
    assert np.linalg.norm(m3.joints - m4_no_palm.joints, axis=-1).max() < 0.001


def test_version3_skeleton_sits_its_joints_on_the_version3_joint_points(v3_path):
    """FK of the version 3 skeleton lands on the world joint points the version 3 file itself gives
    (its pos_s through the npose rule, computed here, not by the reader)."""
    take = load_mvnx(v3_path)
    motion = motion_from_mvnx(take)
    offsets = _offsets(take, "identity")
    labels = take.file.subject.segment_labels
    rotation = quat_to_matrix(quat_normalize(take.orientation))
    fk = forward_kinematics(skeleton_from_mvnx(take), motion.poses, motion.trans).positions
    for name in SMPL_JOINTS:
        if name in HANDS:
            continue
        segment, point = MVN_TO_SMPL[name][1].split("/")
        point = V3_NAMES.get(point, point)
        i = labels.index(segment)
        expected = take.position[:, i] + np.einsum("tij,j->ti", rotation[:, i], offsets[(segment, point)])
        error = np.linalg.norm(fk[:, JOINT_INDEX[name]] - expected, axis=-1).max()
        assert error < 0.01, f"{name}: {error * 1000:.1f} mm"


def test_version3_take_gives_the_version4_mvn_rig_bvh(v3_path, v4_path):
    """The MVN rig reads its offsets through the joints (T8/jRightC7Shoulder for RightCollar) at the
    identity pose, so both versions give the same BVH."""
    b3, b4 = mvnx_to_bvh(load_mvnx(v3_path)), mvnx_to_bvh(load_mvnx(v4_path))
    assert [j.name for j in b3.joints] == [j.name for j in b4.joints]
    for j3, j4 in zip(b3.joints, b4.joints):
        np.testing.assert_allclose(j3.offset, j4.offset, atol=5e-4, err_msg=j3.name)  # cm
        assert (j3.end_site is None) == (j4.end_site is None)
        if j3.end_site is not None:
            np.testing.assert_allclose(j3.end_site, j4.end_site, atol=5e-4, err_msg=j3.name)
    np.testing.assert_allclose(b3.motion, b4.motion, atol=1e-9)


def test_version3_joint_angles_give_the_c7_shoulders_the_t4_shoulders_signs(v3_path):
    """Off the arms (where tpose and tpose-isb agree, and version 3 has no tpose-isb) MVN's jointAngle
    comes back from the orientations, jRightC7Shoulder and jLeftC7Shoulder with their version 4
    signs (the trunk's would flip two of the three angles)."""
    take = load_mvnx(v3_path)
    labels = [j.label for j in take.file.subject.joints]
    off_arms = [i for i, label in enumerate(labels) if not any(
        part in label for part in ("Shoulder", "Elbow", "Wrist")) or "C7Shoulder" in label]
    assert {"jRightC7Shoulder", "jLeftC7Shoulder"} <= {labels[i] for i in off_arms}
    got = joint_angles(take)[:, off_arms]
    expected = take.arrays["joint_angle_deg"][:, off_arms]
    shoulders = [off_arms.index(labels.index(n)) for n in ("jRightC7Shoulder", "jLeftC7Shoulder")]
    assert np.abs(expected[:, shoulders]).max() > 1.0  # the check has something to see
    np.testing.assert_allclose(got, expected, atol=0.001)


def test_convert_reads_a_version3_take_with_the_mvnx_skeleton(v3_path, tmp_path):
    """The command of issue 10: ``cli.py convert take.mvnx take.npz --skeleton mvnx`` on version 3."""
    out = tmp_path / "take.npz"
    convert_file(v3_path, out, skeleton="mvnx")
    assert load_motion(out).frame_count == 112


# ---- refusals ------------------------------------------------------------------------------------
def test_a_needed_joint_point_missing_under_every_name_is_an_input_error_naming_it(v4_path, tmp_path):
    """A left clavicle joint under a name no version writes (renamed consistently, so the segments
    still chain): the skeleton refuses, naming the file, the SMPL joint and every name looked for."""
    path = tmp_path / "unknown_name.mvnx"
    path.write_text(version3_text(v4_path, (("jRightT4Shoulder", "jRightC7Shoulder"),
                                            ("jLeftT4Shoulder", "jLeftT3Shoulder"))), encoding="utf-8")
    take = load_mvnx(path)
    with pytest.raises(InputError) as info:
        skeleton_from_mvnx(take)
    message = str(info.value)
    assert "unknown_name.mvnx" in message and "left_collar" in message and "\n" not in message
    assert "T8/jLeftT4Shoulder" in message and "T8/jLeftC7Shoulder" in message
    assert "right_collar" not in message and "hand" not in message  # only what has no point at all
    with pytest.raises(InputError, match="left_collar"):
        convert_file(path, tmp_path / "out.npz", skeleton="mvnx")


def test_a_reference_npose_without_orientations_is_an_input_error_naming_the_file(v4_path, tmp_path):
    text = version3_text(v4_path)
    start = text.index('type="npose"')
    begin, end = text.index("<orientation>", start), text.index("</orientation>", start) + len("</orientation>")
    path = tmp_path / "npose_without_orientation.mvnx"
    path.write_text(text[:begin] + text[end:], encoding="utf-8")
    with pytest.raises(InputError, match=r"npose_without_orientation\.mvnx: the npose frame has no orientation"):
        load_mvnx(path)


def test_skeleton_from_mvn_points_reads_older_names_and_prefers_this_projects_where_a_point_has_both():
    rest = skeleton_from_height(1.8).rest_joints()
    points = {point: MVN_TO_BODY.T @ rest[JOINT_INDEX[joint]] for joint, (_, point) in MVN_TO_SMPL.items()}
    points["T8/jLeftC7Shoulder"] = points.pop("T8/jLeftT4Shoulder")  # version 3's name alone: read
    sk = skeleton_from_mvn_points(points)
    np.testing.assert_allclose(sk.rest_joints(), rest, atol=1e-12)
    points["T8/jLeftT4Shoulder"] = points["T8/jLeftC7Shoulder"] + 0.01  # both: version 4's wins
    moved = skeleton_from_mvn_points(points).rest_joints()[JOINT_INDEX["left_collar"]]
    np.testing.assert_allclose(moved, rest[JOINT_INDEX["left_collar"]] + MVN_TO_BODY @ np.full(3, 0.01), atol=1e-12)

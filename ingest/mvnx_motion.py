"""MVNX takes as body-model objects: the subject's skeleton, the take as a Motion, MVN's foot
contacts and joint angles, and MVN's own BVH export of a take.

The maths is body/'s (body.skeleton.skeleton_from_mvn_points, body.retarget.motion_from_mvn_segments,
body.mvn's joint-angle conventions and MVN rig); this module reads what it needs out of an
ingest.mvnx.MvnxTake and names the file in its errors.

Every MVNX version: the point offsets come re-expressed at the identity pose from ingest.mvnx
(MvnxPoint.position, whatever the file's reference pose), and joint and point names are read
through body.skeleton.mvn_name (MVN_NAME_ALIASES, the one alias table), so a version 3 file's
T8/jRightC7Shoulder is found where the tables say T8/jRightT4Shoulder.
"""
from __future__ import annotations

import numpy as np

from body.motion import Motion
from body.mvn import (
    BVH_FROM_MVNX,
    METRES_TO_BVH_UNITS,
    MVN_BVH_EULER_ORDER,
    MVN_BVH_FRAME_TIME_FALLBACK_S,
    MVN_BVH_RIG,
    MvnBvhPose,
    joint_angles_from_orientations,
)
from body.retarget import motion_from_mvn_segments
from body.rig import Bvh, BvhJoint
from body.skeleton import Skeleton, mvn_name, skeleton_from_mvn_points
from core.conventions import FOOT_CONTACTS, MVN_SEGMENTS
from core.errors import InputError
from core.rotations import quat_change_basis, quat_conjugate, quat_multiply, quat_normalize
from ingest.mvnx import MvnxFile, MvnxTake

MVNX_CONTACT_LABELS = {
    "LeftFoot_Heel": "left_heel", "LeftFoot_Toe": "left_toe",
    "RightFoot_Heel": "right_heel", "RightFoot_Toe": "right_toe",
}
# MVN configurations without leg trackers: their footContacts are a placeholder constant.
MVN_NO_LEG_CONFIGURATIONS = frozenset({"UpperBody", "UpperBodyNoHands", "UpperBodyHandsOnly"})


# ---- the subject's skeleton ---------------------------------------------------------------------
def segment_point(segment, label: str):
    """The MvnxPoint of an MvnxSegment named ``label`` under any MVNX version's name (mvn_name), or
    None where the segment has none."""
    wanted = mvn_name(label)
    return next((p for p in segment.points if p.label == label), None) or next(
        (p for p in segment.points if mvn_name(p.label) == wanted), None)


def mvn_identity_points(subject) -> dict[str, np.ndarray]:
    """Every "Segment/point" of an MVNX subject at the identity pose (all segment frames = world),
    in MVN's frame (x forward, y left, z up), metres, the Pelvis origin at zero. Keys use this
    project's names (body.skeleton.mvn_name: version 3's T8/jRightC7Shoulder comes as
    T8/jRightT4Shoulder).

    Segment origins follow the joint list: child origin = parent origin + parent point - child point,
    with the points' offsets at the identity pose (MvnxPoint.position, which ingest.mvnx has
    re-expressed from the file's reference pose: the identity frame in version 4, the npose frame in
    version 3). A joint whose connector names a point its segment lacks places nothing; the points
    of segments that no joint reaches are left out, and skeleton_from_mvn_points names the SMPL
    joints that then have no point.
    """
    segments = {s.label: s for s in subject.segments}
    where = getattr(subject, "label", "") or "MVNX subject"
    if "Pelvis" not in segments:
        raise InputError(f"{where}: no Pelvis segment, so no MVN skeleton")
    origin = {"Pelvis": np.zeros(3)}
    pending = list(subject.joints)
    while pending:
        progress = False
        for joint in list(pending):
            (seg1, pt1), (seg2, pt2) = (c.split("/", 1) if "/" in c else (c, "") for c in
                                        (joint.connector1, joint.connector2))
            if seg1 in origin and seg2 in segments and seg1 in segments:
                parent, child = segment_point(segments[seg1], pt1), segment_point(segments[seg2], pt2)
                pending.remove(joint)
                if parent is not None and child is not None:
                    origin[seg2] = origin[seg1] + parent.position - child.position
                    progress = True
        if not progress:
            break
    return {mvn_name(f"{label}/{p.label}"): origin[label] + p.position
            for label, seg in segments.items() if label in origin for p in seg.points}


def skeleton_from_mvnx(take) -> Skeleton:
    """The exact Xsens skeleton of an MVNX subject (an MvnxTake or MvnxFile of any version), as SMPL
    offsets (body.skeleton.skeleton_from_mvn_points on the subject's identity-pose points)."""
    file = getattr(take, "file", take)
    return skeleton_from_mvn_points(mvn_identity_points(file.subject), str(file.path))


# ---- the take as a Motion -----------------------------------------------------------------------
def motion_from_mvnx(take, skeleton: Skeleton | None = None) -> Motion:
    """An MVNX take as a Motion (body.retarget, MVN -> SMPL); skeleton default: the MVNX subject's."""
    file = take.file
    labels = file.subject.segment_labels
    missing = [s for s in MVN_SEGMENTS if s not in labels]
    if missing:
        raise InputError(f"{file.path}: the subject lacks the MVN segments {', '.join(missing)}")
    sk = skeleton_from_mvnx(take) if skeleton is None else skeleton
    columns = [labels.index(s) for s in MVN_SEGMENTS]
    # MVN's own contacts where they mean something; an UpperBody take's constant 1 is "unknown"
    contacts = contacts_from_mvnx(take)
    return motion_from_mvn_segments(take.orientation[:, columns], take.position[:, labels.index("Pelvis")],
                                    take.time_ms / 1000.0, sk, frame_rate=file.subject.frame_rate,
                                    foot_contacts=contacts, contact_source="mvnx" if contacts is not None else "",
                                    source=f"mvnx:{file.path}")


def contacts_from_mvnx(take) -> np.ndarray | None:
    """(T, 4) bool contacts of an ingest.mvnx.MvnxTake in FOOT_CONTACTS order, or None where the take
    has none that mean anything: no footContacts, or a configuration without leg trackers (UpperBody
    writes a constant 1: unknown, not contact)."""
    values = take.arrays.get("foot_contacts")
    subject = take.file.subject
    if values is None or subject.configuration in MVN_NO_LEG_CONFIGURATIONS:
        return None
    columns = {}
    for label, index in subject.foot_contact_definition:
        name = MVNX_CONTACT_LABELS.get(label)
        if name is not None:
            columns[name] = index
    if set(columns) != set(FOOT_CONTACTS):
        raise InputError(f"{take.file.path}: footContactDefinition {subject.foot_contact_definition} does not name "
                         f"{', '.join(MVNX_CONTACT_LABELS)}")
    values = np.asarray(values)
    order = [columns[name] for name in FOOT_CONTACTS]
    if values.ndim != 2 or values.shape[1] <= max(order):
        raise InputError(f"{take.file.path}: footContacts has shape {values.shape}, fewer columns than defined")
    return values[:, order] > 0.5


# ---- joint angles -------------------------------------------------------------------------------
def joint_segments(file: MvnxFile) -> list[tuple[str, int, int]]:
    """(joint label as written, parent segment index, child segment index) for each joint of the subject."""
    labels = file.subject.segment_labels
    out = []
    for joint in file.subject.joints:
        try:
            parent = labels.index(joint.connector1.split("/")[0])
            child = labels.index(joint.connector2.split("/")[0])
        except ValueError:
            raise InputError(f"{file.path}: joint {joint.label!r} connects unknown segments "
                             f"{joint.connector1!r} and {joint.connector2!r}") from None
        out.append((joint.label, parent, child))
    return out


def joint_angles(take: MvnxTake, *, sequence: str = "ZXY") -> np.ndarray:
    """MVN's joint angles of a take, (T, J, 3) degrees about joint (x, y, z), joints in file order
    (body.mvn.joint_angles_from_orientations with the file's tpose and tpose-isb frames).

    sequence "ZXY" reproduces MVNX ``jointAngle``, "XZY" ``jointAngleXZY``. Joint labels of any
    version get their signs (body.mvn.JOINT_ANGLE_SIGNS through mvn_name: jRightC7Shoulder's are
    jRightT4Shoulder's). A file without tpose-isb (version 3 has only npose and tpose) uses the
    segment frames as they are, which on the arms are not MVN's ISB frames.
    """
    special = take.file.special_frames
    tpose = special["tpose"].orientation if "tpose" in special else None
    tpose_isb = special["tpose-isb"].orientation if "tpose-isb" in special else None
    return joint_angles_from_orientations(take.orientation, joint_segments(take.file), tpose=tpose,
                                          tpose_isb=tpose_isb, sequence=sequence)


# ---- MVN's BVH export of a take -----------------------------------------------------------------
def _segment_lookup(file: MvnxFile):
    segments = {s.label: s for s in file.subject.segments}

    def point(segment: str, label: str) -> np.ndarray:
        if segment not in segments:
            raise InputError(f"{file.path}: the MVN rig needs segment {segment!r}, which the subject lacks")
        found = segment_point(segments[segment], label)
        if found is None:
            raise InputError(f"{file.path}: segment {segment!r} has no point {label!r}")
        return found.position  # at the identity pose, the BVH rest pose

    return point


def rig_offsets(file: MvnxFile) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Joint offsets (J, 3) and End Site offsets in BVH axes and cm, from the subject's segment points.

    A joint's offset is the point of its parent segment named after the MVNX joint connecting the
    two segments (e.g. Pelvis/jL5S1 for Chest, T8/jRightT4Shoulder or version 3's T8/jRightC7Shoulder
    for RightCollar), at the identity pose; the root's offset is zero.
    """
    point = _segment_lookup(file)
    by_child = {j.connector2.split("/")[0]: j for j in file.subject.joints}
    by_name = {r.name: r for r in MVN_BVH_RIG}
    offsets = np.zeros((len(MVN_BVH_RIG), 3))
    ends: dict[str, np.ndarray] = {}
    for i, rig in enumerate(MVN_BVH_RIG):
        if rig.parent is not None:
            joint = by_child.get(rig.segment)
            if joint is None:
                raise InputError(f"{file.path}: no joint connects segment {rig.segment!r} to its parent")
            parent_segment, label = joint.connector1.split("/", 1)
            if parent_segment != by_name[rig.parent].segment:
                raise InputError(f"{file.path}: joint {joint.label!r} connects {parent_segment!r}, "
                                 f"the MVN rig expects {by_name[rig.parent].segment!r}")
            offsets[i] = BVH_FROM_MVNX @ point(parent_segment, label) * METRES_TO_BVH_UNITS
        if rig.end_site is not None:
            ends[rig.name] = BVH_FROM_MVNX @ point(rig.segment, rig.end_site) * METRES_TO_BVH_UNITS
    return offsets, ends


def mvn_bvh_pose(take: MvnxTake) -> MvnBvhPose:
    """The MVN-rig pose of a take (module docstring): rest frame from tpose, then normal frames 1 .. T-1."""
    file = take.file
    labels = file.subject.segment_labels
    missing = [r.segment for r in MVN_BVH_RIG if r.segment not in labels]
    if missing:
        raise InputError(f"{file.path}: the MVN rig needs segments {missing} that the subject lacks")
    columns = [labels.index(r.segment) for r in MVN_BVH_RIG]
    rest = file.special_frames.get("tpose") or file.special_frames.get("identity")
    if rest is None or rest.orientation is None or rest.position is None:
        raise InputError(f"{file.path}: no tpose (or identity) frame for the BVH rest pose")
    orientation = np.concatenate([rest.orientation[None, columns], take.orientation[1:, columns]])
    pelvis = labels.index(MVN_BVH_RIG[0].segment)
    root = np.concatenate([rest.position[None, pelvis], take.position[1:, pelvis]])
    global_q = quat_change_basis(quat_normalize(orientation), BVH_FROM_MVNX)  # A R A^T
    index = {r.name: i for i, r in enumerate(MVN_BVH_RIG)}
    parent_q = np.concatenate(
        [np.broadcast_to([1.0, 0.0, 0.0, 0.0], global_q[:, :1].shape),
         global_q[:, [index[r.parent] for r in MVN_BVH_RIG[1:]]]], axis=1)
    local_q = quat_multiply(quat_conjugate(parent_q), global_q)
    offsets, ends = rig_offsets(file)
    rate = file.subject.frame_rate
    frame_time = 1.0 / rate if np.isfinite(rate) and rate > 0 else MVN_BVH_FRAME_TIME_FALLBACK_S
    return MvnBvhPose(MVN_BVH_RIG, offsets, ends, root @ BVH_FROM_MVNX.T * METRES_TO_BVH_UNITS,
                      global_q, local_q, frame_time)


def mvnx_to_bvh(take: MvnxTake) -> Bvh:
    """MVN's own BVH export of a take: the MVN rig, channels root 6 / others 3 in Y X Z order, cm, Y up."""
    pose = mvn_bvh_pose(take)
    index = {r.name: i for i, r in enumerate(pose.joints)}
    joints = [BvhJoint(r.name, -1 if r.parent is None else index[r.parent], pose.offsets_cm[i], (),
                       pose.end_sites_cm.get(r.name)) for i, r in enumerate(pose.joints)]
    return Bvh.from_local_rotations(joints, pose.frame_time_s, pose.root_position_cm, pose.local_quaternion,
                                    MVN_BVH_EULER_ORDER, position_joints=(0,))

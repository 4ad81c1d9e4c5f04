"""Xsens MVN's conventions on arrays: its joint angles and its BVH rig (the MVNX side: ingest/mvnx_motion.py).

Joint angles (MVNX ``jointAngle``, ZXY, and ``jointAngleXZY``, degrees)
------------------------------------------------------------------------
For a joint from parent segment P to child segment C (the subject's ``joints`` section):

1. Each segment's ISB frame: ``q_isb = q * conj(q_tpose) * q_tpose_isb`` (the tpose and tpose-isb
   special frames). Where the two frames agree (pelvis, spine, neck, head, shoulders blades, legs)
   this is the segment orientation itself; on the arms it turns the Xsens segment axes (x forward,
   y left, z up in the T-pose) into ISB's (y along the bone, pointing proximally).
2. Relative rotation ``R = R_isb(P)^T R_isb(C)``, expressed in joint axes ``J = C R C^T`` with
   C = ISB_FROM_XSENS: joint x = segment x (forward), joint y = segment z (up), joint z = -segment y
   (right), the ISB joint coordinate system.
3. Euler decomposition of J: ``jointAngle`` is intrinsic Z-X-Y (J = Rz(c) Rx(a) Ry(b)),
   ``jointAngleXZY`` intrinsic X-Z-Y (J = Rx(a) Rz(c) Ry(b)); both written as (a, b, c) = angles
   about joint (x, y, z), each times the per-joint clinical sign in JOINT_ANGLE_SIGNS (MVN mirrors
   the left side so that the same movement reads the same on both sides).

Measured on shared/data/real/xsens_upperbody_take.mvnx (112 frames; tests/test_mvn_rig.py holds
these bounds):

| joint                         | reference frame     | signs (x, y, z) | max error ZXY / XZY   |
|-------------------------------|---------------------|-----------------|-----------------------|
| jL5S1 jL4L3 jL1T12 jT9T8      | identity (= tpose)  | (+, +, -)       | 0.0002 / 0.0002 deg   |
| jT1C7 jC1Head                 | identity (= tpose)  | (+, +, -)       | 0.0002 / 0.0002 deg   |
| jRightT4Shoulder              | identity (= tpose)  | (-, +, +)       | 0.0002 / 0.0002 deg   |
| jLeftT4Shoulder               | identity (= tpose)  | (+, -, +)       | 0.0002 / 0.0002 deg   |
| jRightShoulder jRightElbow    | tpose-isb           | (-, +, +)       | 0.0003 / 0.0003 deg   |
| jRightWrist                   | tpose-isb           | (-, +, +)       | 0.0003 / 0.0008 deg   |
| jLeftShoulder jLeftWrist      | tpose-isb           | (+, -, +)       | 0.0003 / 0.0003 deg   |
| jLeftElbow                    | tpose-isb           | (+, -, +)       | 0.003  / 0.0003 deg   |
| hips, knees, ankles, balls of the feet | identity (= tpose) | right (-, +, +), left (+, -, +) | 0 (see below) |

(The error is the file's 6-decimal rounding. The forearm's correction conj(q_tpose) q_tpose_isb
matters: its tpose carries a 2.3 deg carrying angle, and using q_tpose_isb alone leaves 2.5 deg on
the elbows.)

The legs of this UpperBody take copy the pelvis, so every leg angle in it is 0 and the file cannot
tell sign conventions apart there: the leg signs follow the arms' side conventions, which no real
data in the project checks yet.

MVN-rig BVH
-----------
``ingest.mvnx_motion.mvnx_to_bvh(take)`` writes MVN's BVH export of a take (the hierarchy in MVN_BVH_RIG: Hips, Chest
.. Chest4, Neck, Head, collars, shoulders, elbows, wrists, hips, knees, ankles, toes; End Sites at
the top of the head, the top of the hands and the toe tips):
- offsets: the MVNX point of the parent segment where the child joint sits, in cm, with BVH axes
  (x, y, z) = MVNX (y, z, x) (core.conventions.FRAME_TO_WORLD["YUP"] transposed);
- rotations: the BVH rest pose is the identity frame (every segment axis-aligned), so a joint's
  global BVH rotation is the MVNX segment orientation in BVH axes, A R A^T; local = parent^-1 child,
  to Euler in the file's channel order (Y X Z, intrinsic), degrees;
- frames: as MVN's export, F = T frames: first MVN's rest pose (the MVNX tpose frame: its
  orientations and its pelvis position), then MVNX normal frames 1 .. T-1 (BVH frame k is MVNX
  frame k; MVNX frame 0 gives its place to the rest pose). Measured on the real pair, this
  alignment reproduces every joint's global rotation to 0.001 deg and every position relative to
  the root to 0.001 cm (shared/data/real/README.md pairs BVH k + 1 with MVNX k instead: that shift
  by one frame is where its 0.5 to 4.7 deg differences come from);
- root position: the MVNX pelvis position in BVH axes and cm, as MVN writes it. An UpperBody take
  has its pelvis near the origin, so only the rest frame stands at the T-pose height (86.4 cm in
  the real take).

MVN rig from a Motion (``mvn_rig_from_skeleton``, used by body.retarget.motion_to_mvn_bvh)
--------------------------------------------------------------------------------------------
The same hierarchy, names, channels (root Xposition Yposition Zposition Yrotation Xrotation
Zrotation, others Yrotation Xrotation Zrotation) and cm, with offsets from an SMPL skeleton:
MVN's BVH axes (x left, y up, z forward at the identity pose) are SMPL's body axes, so every rig
joint sits on its SMPL joint's rest position (MVN_RIG_SMPL: Hips = pelvis, Chest = spine1 (jL5S1),
Chest3 = spine2, Chest4 = spine3, collars, shoulders, elbows, wrists, hips, knees, ankles, and
Toe = foot (the ball of the foot), as body.retarget.XSENS_BVH_MAP reads them back). Chest2 (the
L3 segment, jointed at jL4L3) has no SMPL joint: it sits halfway between spine1 and spine2, where
MVN's jL4L3 lies between jL5S1 and jL1T12, and keeps a zero local rotation (spine1 carries L5 and
L3 together, as MVN_TO_SMPL does the other way). End Sites: the skeleton's head_top, fingertips and
toe tips where it has them (from MVNX: pTopOfHead, pTopOfHand, pToe, as MVN writes them), else the
last bone continued by its own length. Unlike MVN's own export, no rest frame is prepended: BVH
frame k is Motion frame k.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from body.rig import Bvh, BvhJoint
from body.skeleton import mvn_name
from core.conventions import CM, FRAME_TO_WORLD, SMPL_JOINTS
from core.rotations import (
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
)

# ---- joint angles ------------------------------------------------------------------------------
# Rows: joint axes in Xsens segment axes. ISB joint coordinates: x forward, y up, z right.
ISB_FROM_XSENS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# Sign of each angle (about joint x, y, z) per MVNX joint label, measured on the real take (module
# docstring table); legs unverified (all zero in the take), mirrored like the arms. Labels as MVNX
# version 4 writes them; older labels are read through body.skeleton.MVN_NAME_ALIASES (version 3's
# jRightC7Shoulder is jRightT4Shoulder).
_TRUNK = (1.0, 1.0, -1.0)  # flexion (about joint z = right) positive forwards
_RIGHT = (-1.0, 1.0, 1.0)
_LEFT = (1.0, -1.0, 1.0)
JOINT_ANGLE_SIGNS: dict[str, tuple[float, float, float]] = {
    "jL5S1": _TRUNK, "jL4L3": _TRUNK, "jL1T12": _TRUNK, "jT9T8": _TRUNK, "jT1C7": _TRUNK, "jC1Head": _TRUNK,
    "jRightT4Shoulder": _RIGHT, "jRightShoulder": _RIGHT, "jRightElbow": _RIGHT, "jRightWrist": _RIGHT,
    "jLeftT4Shoulder": _LEFT, "jLeftShoulder": _LEFT, "jLeftElbow": _LEFT, "jLeftWrist": _LEFT,
    "jRightHip": _RIGHT, "jRightKnee": _RIGHT, "jRightAnkle": _RIGHT, "jRightBallFoot": _RIGHT,
    "jLeftHip": _LEFT, "jLeftKnee": _LEFT, "jLeftAnkle": _LEFT, "jLeftBallFoot": _LEFT,
}
# MVNX angle sequences: the field name's letters are the intrinsic order about the joint axes.
JOINT_ANGLE_SEQUENCES = ("ZXY", "XZY")
_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}


def isb_orientations(orientation: np.ndarray, tpose: np.ndarray | None, tpose_isb: np.ndarray | None) -> np.ndarray:
    """Segment orientations (..., S, 4) -> the segments' ISB frames (..., S, 4): q conj(q_tpose) q_tpose_isb.

    Without tpose frames (a file that has none) the segment frames are used as they are.
    """
    if tpose is None or tpose_isb is None:
        return quat_normalize(orientation)
    correction = quat_multiply(quat_conjugate(tpose), tpose_isb)  # (S, 4), identity off the arms
    return quat_normalize(quat_multiply(orientation, correction))


def euler_from_matrices(sequence: str, matrices: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> intrinsic Euler angles (..., 3) in radians, ordered by axis (x, y, z)."""
    flat = Rotation.from_matrix(matrices.reshape(-1, 3, 3)).as_euler(sequence.upper())
    by_axis = np.empty_like(flat)
    by_axis[:, [_AXIS_INDEX[a] for a in sequence.upper()]] = flat
    return by_axis.reshape(matrices.shape[:-2] + (3,))


def joint_angles_from_orientations(orientation: np.ndarray, joints: list[tuple[str, int, int]], *,
                                   tpose: np.ndarray | None = None, tpose_isb: np.ndarray | None = None,
                                   sequence: str = "ZXY") -> np.ndarray:
    """MVN's joint angles, (T, J, 3) degrees about joint (x, y, z), from segment orientations (T, S, 4).

    joints: (label, parent segment index, child segment index) per joint, in the output's order (a
    label of any MVNX version: its signs are looked up under body.skeleton.mvn_name); tpose,
    tpose_isb: (S, 4) the special frames' orientations (None: the segment frames are used as they
    are). sequence "ZXY" reproduces MVNX ``jointAngle``, "XZY" ``jointAngleXZY``.
    """
    if sequence not in JOINT_ANGLE_SEQUENCES:
        raise ValueError(f"sequence must be one of {JOINT_ANGLE_SEQUENCES}, not {sequence!r}")
    isb = quat_to_matrix(isb_orientations(orientation, tpose, tpose_isb))  # (T, S, 3, 3)
    parents = [p for _, p, _ in joints]
    children = [c for _, _, c in joints]
    # J = C Rp^T Rc C^T, the child's frame in the parent's, in joint axes
    relative = np.einsum("ij,tnkj,tnkl,ml->tnim", ISB_FROM_XSENS, isb[:, parents], isb[:, children], ISB_FROM_XSENS)
    signs = np.array([JOINT_ANGLE_SIGNS.get(mvn_name(label), _TRUNK) for label, _, _ in joints])
    return np.rad2deg(euler_from_matrices(sequence, relative)) * signs


# ---- the MVN BVH rig ---------------------------------------------------------------------------
@dataclass(frozen=True)
class RigJoint:
    name: str  # BVH joint name
    segment: str  # MVNX segment it moves
    parent: str | None  # BVH parent joint
    end_site: str | None  # point of the segment where the End Site sits, if any


# MVN's BVH export (shared/data/real/xsens_upperbody_take.bvh): names, order and End Sites.
MVN_BVH_RIG: tuple[RigJoint, ...] = (
    RigJoint("Hips", "Pelvis", None, None),
    RigJoint("Chest", "L5", "Hips", None),
    RigJoint("Chest2", "L3", "Chest", None),
    RigJoint("Chest3", "T12", "Chest2", None),
    RigJoint("Chest4", "T8", "Chest3", None),
    RigJoint("Neck", "Neck", "Chest4", None),
    RigJoint("Head", "Head", "Neck", "pTopOfHead"),
    RigJoint("RightCollar", "RightShoulder", "Chest4", None),
    RigJoint("RightShoulder", "RightUpperArm", "RightCollar", None),
    RigJoint("RightElbow", "RightForeArm", "RightShoulder", None),
    RigJoint("RightWrist", "RightHand", "RightElbow", "pRightTopOfHand"),
    RigJoint("LeftCollar", "LeftShoulder", "Chest4", None),
    RigJoint("LeftShoulder", "LeftUpperArm", "LeftCollar", None),
    RigJoint("LeftElbow", "LeftForeArm", "LeftShoulder", None),
    RigJoint("LeftWrist", "LeftHand", "LeftElbow", "pLeftTopOfHand"),
    RigJoint("RightHip", "RightUpperLeg", "Hips", None),
    RigJoint("RightKnee", "RightLowerLeg", "RightHip", None),
    RigJoint("RightAnkle", "RightFoot", "RightKnee", None),
    RigJoint("RightToe", "RightToe", "RightAnkle", "pRightToe"),
    RigJoint("LeftHip", "LeftUpperLeg", "Hips", None),
    RigJoint("LeftKnee", "LeftLowerLeg", "LeftHip", None),
    RigJoint("LeftAnkle", "LeftFoot", "LeftKnee", None),
    RigJoint("LeftToe", "LeftToe", "LeftAnkle", "pLeftToe"),
)
MVN_BVH_EULER_ORDER = "YXZ"  # the export's CHANNELS: Yrotation Xrotation Zrotation (intrinsic)
MVN_BVH_FRAME_TIME_FALLBACK_S = 1.0 / 60.0  # used only where the subject's frameRate is missing
# BVH axes from MVNX axes: BVH (x, y, z) = MVNX (y, z, x); v_bvh = A v_mvnx.
BVH_FROM_MVNX = FRAME_TO_WORLD["YUP"].T
METRES_TO_BVH_UNITS = 1.0 / CM  # the export writes centimetres


@dataclass(frozen=True)
class MvnBvhPose:
    """The MVN-rig BVH of a take before it becomes text: F = T frames (rest first), J joints."""

    joints: tuple[RigJoint, ...]
    offsets_cm: np.ndarray  # (J, 3) BVH axes
    end_sites_cm: dict[str, np.ndarray]  # joint name -> (3,) End Site offset
    root_position_cm: np.ndarray  # (F, 3) BVH axes
    global_quaternion: np.ndarray  # (F, J, 4) BVH axes
    local_quaternion: np.ndarray  # (F, J, 4) parent^-1 child
    frame_time_s: float


# ---- the MVN rig on an SMPL skeleton ------------------------------------------------------------
# MVN BVH joint -> the SMPL joint it sits on and is driven by (None: Chest2, between spine1 and spine2).
MVN_RIG_SMPL: dict[str, str | None] = {
    "Hips": "pelvis", "Chest": "spine1", "Chest2": None, "Chest3": "spine2", "Chest4": "spine3",
    "Neck": "neck", "Head": "head",
    **{f"{S}{b}": f"{s}_{m}" for S, s in (("Left", "left"), ("Right", "right")) for b, m in (
        ("Collar", "collar"), ("Shoulder", "shoulder"), ("Elbow", "elbow"), ("Wrist", "wrist"),
        ("Hip", "hip"), ("Knee", "knee"), ("Ankle", "ankle"), ("Toe", "foot"))},
}
# MVN End Site -> the skeleton's end site at the same body point (body.skeleton.MVN_END_SITES)
MVN_RIG_END_SITES = {"Head": "head_top", "RightWrist": "right_fingertip", "LeftWrist": "left_fingertip",
                     "RightToe": "right_toe", "LeftToe": "left_toe"}
MVN_BVH_ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Yrotation", "Xrotation", "Zrotation")
MVN_BVH_JOINT_CHANNELS = ("Yrotation", "Xrotation", "Zrotation")


def mvn_rig_from_skeleton(skeleton) -> Bvh:
    """The MVN BVH rig (no frames) on an SMPL skeleton (body.skeleton.Skeleton), in cm (module docstring)."""
    rest = skeleton.rest_joints()  # (24, 3) m, SMPL body frame = MVN BVH axes
    index = {name: i for i, name in enumerate(SMPL_JOINTS)}

    def where(name: str) -> np.ndarray:
        smpl = MVN_RIG_SMPL[name]
        if smpl is None:  # Chest2
            return 0.5 * (rest[index["spine1"]] + rest[index["spine2"]])
        return rest[index[smpl]]

    sites = {name: rest[j] + off for name, (j, off) in skeleton.end_sites.items()}
    rig_index = {r.name: i for i, r in enumerate(MVN_BVH_RIG)}
    joints = []
    for r in MVN_BVH_RIG:
        here = where(r.name)
        offset = np.zeros(3) if r.parent is None else (here - where(r.parent)) * METRES_TO_BVH_UNITS
        end = None
        if r.end_site is not None:
            site = MVN_RIG_END_SITES[r.name]
            end = ((sites[site] - here) if site in sites else (here - where(r.parent))) * METRES_TO_BVH_UNITS
        channels = MVN_BVH_ROOT_CHANNELS if r.parent is None else MVN_BVH_JOINT_CHANNELS
        joints.append(BvhJoint(r.name, -1 if r.parent is None else rig_index[r.parent], offset, channels, end))
    return Bvh(joints=joints, frame_time_s=MVN_BVH_FRAME_TIME_FALLBACK_S, motion=np.zeros((0, 6 + 3 * (len(joints) - 1))))

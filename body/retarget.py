"""Retargeting between skeletons: MVN's 23 segments, any BVH hierarchy and the SMPL 24-joint tree.

MVN -> SMPL (``motion_from_mvnx``)
    The mapping is body/skeleton.py's MVN_TO_SMPL (pelvis; L5+L3 -> spine1, T12 -> spine2, T8 ->
    spine3; shoulders -> collars; toes -> feet; the hand segment drives wrist and hand). The rest
    offsets come from the MVNX identity frame (every segment frame = world; ``skeleton_from_mvnx``),
    so the SMPL global rotation of a joint is its segment orientation times REST_TO_WORLD and no
    rest alignment is needed.

BVH -> SMPL (``motion_from_bvh``), rest-pose alignment
    A joint-name map {bvh_name: smpl_name} (presets XSENS_BVH_MAP, CMU_MB_BVH_MAP, CMU_DAZ_BVH_MAP,
    SMPL_BVH_MAP or a user JSON file) pairs BVH joints with SMPL joints; "pelvis" must be mapped.
    The rig's rest pose is taken as its own T-pose: by default all channels zero (every global
    rotation R_j the identity); where frame 0 is a rest pose (the T-pose that the CMU
    MotionBuilder-friendly conversion adds, or ``first_frame="rest"``), that frame's rotations R_j
    and joint positions, and the frame is left out of the Motion.
    1. Body axes of the rig: up = the mean direction from the pelvis up the mapped spine/neck/head,
       left = right-to-left across the mapped hips (else collars/shoulders), forward = left x up;
       each snapped to the nearest file axis (rigs are authored axis-aligned; snapping keeps a 1-deg
       authoring tilt from tilting every frame). C (3x3) maps SMPL body axes (x left, y up, z
       forward) into the file's axes; M_f = REST_TO_WORLD C^T maps file vectors into the Z-up world,
       so the rig's rest pose stands upright facing world +x as SMPL's does.
    2. Per mapped joint j: d_bvh = file-frame rest direction from j to its principal mapped child
       (PRINCIPAL_CHILD: pelvis -> spine1, spine3 -> neck, otherwise the chain child); d_smpl = C times
       the SMPL skeleton's rest bone direction. S_j = the shortest-arc rotation taking d_smpl onto
       d_bvh (identity for leaves and where the two already agree). A_j = S_j C.
    3. Per frame: G_j = M_f B_j R_j^T A_j, B_j the BVH global rotation. At rest (B_j = R_j)
       G_j d_smpl = M_f d_bvh: the SMPL bone points where the BVH bone points, with the twist about it
       carried over unchanged. Unmapped SMPL joints keep a zero local rotation (they follow their parent).
    The SMPL skeleton is by default the rig's own rest positions (``skeleton_from_bvh``): mapped
    joints sit on their BVH joints; an unmapped joint between two mapped ones on a chain is placed
    evenly between them; an unmapped leaf takes skeleton_from_height's offset scaled to the rig's
    height. With that skeleton every S_j is the identity, the mapping is a pure change of axes, and
    the rest pose is SMPL's zero pose.
    Units (metres per file unit, ``bvh_reading``): given (``bvh_unit``: cm, m, cmu or a number), the
    recognised release's (BVH_RELEASES: CMU units for the MotionBuilder-friendly release), a scale
    that makes the rest figure stand ``height_m`` tall, or guessed: cm for a figure taller than
    AUTO_CM_THRESHOLD units, else m. The Motion's source names the release, the map, the unit and
    how it was chosen (a guess says so), and a dropped rest frame.

SMPL -> BVH (``motion_to_smpl_bvh``, ``motion_to_rig_bvh``)
    The SMPL rig: joints named as core.conventions.SMPL_JOINTS with SMPL's parents and the
    skeleton's offsets, in Y-up or Z-up file axes, cm or m, one Euler order for every joint. The file
    rest pose is SMPL's T-pose standing upright facing +z (Y up) or +x (Z up); reading it back with
    SMPL_BVH_MAP is exact (the same C and M_f as above). Onto another rig: the rig's hierarchy and
    rest offsets from a BVH file, the same alignment A_j, B_j = M_f^T G_j A_j^T for mapped joints,
    unmapped rig joints keep a zero local rotation; each rig joint keeps its own rotation order.
    Onto Xsens MVN's rig (``motion_to_mvn_bvh``): the rig is generated on the Motion's skeleton
    (body/mvn.py, "MVN rig from a Motion") and driven through XSENS_BVH_MAP.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from body.motion import Motion
from body.rig import Bvh, BvhJoint
from body.skeleton import (
    JOINT_INDEX,
    REST_TO_WORLD,
    Skeleton,
    forward_kinematics,
    local_from_global,
    offsets_from_joints,
    pose_to_matrices,
    skeleton_from_height,
    smpl_rotations_from_mvn,
)
from core.conventions import CM, FRAME_TO_WORLD, SMPL_JOINTS, SMPL_PARENTS
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_to_axis_angle

# ---- joint-name maps ------------------------------------------------------------------------------
# Xsens MVN's BVH export (shared/data/real/xsens_upperbody_take.bvh, body.mvn.MVN_BVH_RIG):
# Chest..Chest4 are the L5, L3, T12, T8 segments; as in MVN_TO_SMPL, T12 is spine2 and T8 spine3,
# and Chest (L5, jointed at jL5S1) is spine1. Chest2 (L3) has no SMPL joint: its rotation is carried
# by its child. SMPL's hands (the palm) have no MVN BVH joint.
XSENS_BVH_MAP: dict[str, str] = {
    "Hips": "pelvis", "Chest": "spine1", "Chest3": "spine2", "Chest4": "spine3", "Neck": "neck", "Head": "head",
    **{f"{S}{b}": f"{s}_{m}" for S, s in (("Left", "left"), ("Right", "right")) for b, m in (
        ("Collar", "collar"), ("Shoulder", "shoulder"), ("Elbow", "elbow"), ("Wrist", "wrist"),
        ("Hip", "hip"), ("Knee", "knee"), ("Ankle", "ankle"), ("Toe", "foot"))},
}
# The CMU motion capture database (CMU Graphics Lab) comes as BVH in two common conversions by
# B. Hahne (cgspeed.com), told apart by their joint names (BVH_RELEASES below).
#
# The "Daz-friendly" release: hip, abdomen, chest, neck, head, {l,r}Collar, {l,r}Shldr, {l,r}ForeArm,
# {l,r}Hand, {l,r}Buttock, {l,r}Thigh, {l,r}Shin, {l,r}Foot. The thigh joint sits at the hip joint
# (the buttock joint is a pelvis offset), the shin at the knee, the foot at the ankle; abdomen is
# the lumbar joint (spine1) and chest the thoracic one that carries neck and collars (spine3); the
# rig has no SMPL spine2, toes or palm joints.
CMU_DAZ_BVH_MAP: dict[str, str] = {
    "hip": "pelvis", "abdomen": "spine1", "chest": "spine3", "neck": "neck", "head": "head",
    **{f"{p}{b}": f"{s}_{m}" for p, s in (("l", "left"), ("r", "right")) for b, m in (
        ("Collar", "collar"), ("Shldr", "shoulder"), ("ForeArm", "elbow"), ("Hand", "wrist"),
        ("Thigh", "hip"), ("Shin", "knee"), ("Foot", "ankle"))},
}
# The "MotionBuilder-friendly" release (2008, 2010; shared/data/real/cmu): CMU's ASF bones renamed
# (READMEFIRST-cgspeed.txt, "JOINT RENAMING TEMPLATE"). A BVH joint sits where its ASF bone starts and
# its global rotation orients that bone, so each SMPL joint takes the CMU joint at its anatomical
# centre whose bone runs towards the next SMPL joint:
# - Hips (CMU root, the pelvis centre, ~10 cm above the hip joints) is the pelvis. LHipJoint and
#   RHipJoint (zero offset, never keyed) are connectors; their rotations reach their children.
# - LeftUpLeg (femur) starts at the hip joint centre, LeftLeg (tibia) at the knee, LeftFoot at the
#   ankle, LeftToeBase (toes) at the ball of the foot: SMPL's hip, knee, ankle and foot.
# - The spine as Xsens's (XSENS_BVH_MAP: L5 jointed at L5S1, T12, T8): LowerBack starts at the
#   root, the lumbosacral level, and bends the lumbar spine: spine1 (so SMPL's spine1 sits on the
#   pelvis joint). Spine (upperback) starts ~12 cm higher, at the thoracolumbar junction: spine2.
#   Spine1 (thorax) carries the neck and both clavicles as SMPL's spine3 does: spine3. With Spine as
#   spine1 instead, SMPL's rigid pelvis-to-spine1 offset could not follow the lumbar bend, and the
#   whole upper body would sit up to 5 cm off the BVH's own joints (measured on 14_27).
# - Neck (lowerneck) has a zero offset from the thorax: it sits in the upper back, not at the neck
#   (README: "really in the middle of the spine"); Neck1 (upperneck), ~9 cm higher and just above the
#   shoulder line, is the base of the neck: SMPL's neck. Head starts at the top of the neck (the skull
#   base): SMPL's head. SMPL's spine3-to-neck offset is rigid with the thorax, while CMU bends its
#   lower neck against the thorax (by ~20 deg throughout both real clips), so SMPL's neck and head sit
#   2-4 cm off the BVH's (Neck as the neck instead moves the same error to the head alone).
# - LeftShoulder (clavicle) starts at the thorax and runs to the shoulder joint: SMPL's collar.
#   LeftArm (humerus) starts at the shoulder joint, LeftForeArm (radius) at the elbow.
# - LeftHand (CMU lwrist) and LeftFingerBase (CMU lhand) both sit at the wrist (zero offset between
#   them); LeftFingerBase's rotation orients the palm, which SMPL's wrist rotation carries: the wrist.
#   LeftHandIndex1 (CMU lfingers) starts at the far end of the palm, at the knuckles: SMPL's hand. CMU
#   does not capture the fingers ("any such data should be ignored"), so the SMPL hand's own rotation
#   is CMU's placeholder; LThumb is left out.
CMU_MB_BVH_MAP: dict[str, str] = {
    "Hips": "pelvis", "LowerBack": "spine1", "Spine": "spine2", "Spine1": "spine3", "Neck1": "neck", "Head": "head",
    **{f"{S}{b}": f"{s}_{m}" for S, s in (("Left", "left"), ("Right", "right")) for b, m in (
        ("UpLeg", "hip"), ("Leg", "knee"), ("Foot", "ankle"), ("ToeBase", "foot"), ("Shoulder", "collar"),
        ("Arm", "shoulder"), ("ForeArm", "elbow"), ("FingerBase", "wrist"), ("HandIndex1", "hand"))},
}
# The name this map had before the MotionBuilder-friendly release was known: the Daz-friendly one.
CMU_BVH_MAP = CMU_DAZ_BVH_MAP
SMPL_BVH_MAP: dict[str, str] = {name: name for name in SMPL_JOINTS}
PRESET_MAPS: dict[str, dict[str, str]] = {"smpl": SMPL_BVH_MAP, "xsens": XSENS_BVH_MAP,
                                          "cmu-motionbuilder": CMU_MB_BVH_MAP, "cmu-daz": CMU_DAZ_BVH_MAP}
# A preset family names several releases of one database: the member whose joint names the file has
# (most of) is used, so `--map cmu` reads either CMU release.
PRESET_FAMILIES: dict[str, tuple[str, ...]] = {"cmu": ("cmu-motionbuilder", "cmu-daz")}
PRESETS = (*PRESET_MAPS, *PRESET_FAMILIES)  # every name a joint map can be given by

# The child whose direction defines a joint's bone for the rest alignment (joints with several children).
PRINCIPAL_CHILD = {"pelvis": "spine1", "spine3": "neck"}
_CHILDREN = {i: [c for c, p in enumerate(SMPL_PARENTS) if p == i] for i in range(len(SMPL_JOINTS))}
_UP_CHAIN = ("spine1", "spine2", "spine3", "neck", "head")
_LEFT_RIGHT = (("left_hip", "right_hip"), ("left_shoulder", "right_shoulder"), ("left_collar", "right_collar"))

# ---- units ------------------------------------------------------------------------------------------
# A rest figure taller than this many file units is taken to be in centimetres (MVN, CMU's Daz release),
# else metres: no person is 3 m tall, and no BVH in cm describes one under 3 cm.
AUTO_CM_THRESHOLD = 3.0
# CMU's ASF/AMC length unit, kept by the MotionBuilder-friendly BVH release: the ASF "length 0.45"
# means 0.45 units per inch, so one unit is 1/0.45 inch (the hips stand at ~17.6 units, ~1 m).
CMU_UNIT_M = 0.0254 / 0.45
BVH_UNITS = {"cm": CM, "m": 1.0, "cmu": CMU_UNIT_M}  # BVH length unit name -> metres per file unit
BVH_UP = {"y": "YUP", "z": "ENU"}  # file up axis -> core.conventions frame of the file


def bvh_unit(spec: str | float) -> tuple[str, float]:
    """A BVH length unit: "cm", "m", "cmu" (BVH_UNITS) or a positive number of metres per file unit
    (e.g. 0.0254 for inches) -> (its name, metres per unit)."""
    text = str(spec).strip()
    if text in BVH_UNITS:
        return text, BVH_UNITS[text]
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (np.isfinite(value) and value > 0):
        raise UsageError(f"BVH unit {spec!r} is neither one of {', '.join(BVH_UNITS)} nor a positive number "
                         "of metres per file unit")
    return f"{value:g} m", value


# ---- releases: files that say more than their joint names ---------------------------------------------
@dataclass(frozen=True)
class BvhRelease:
    """A known BVH release of a motion database, recognised by its joint names.

    name: also its joint map's PRESET_MAPS key. signature: joint names every file of the release has
    (all of them must be present: a file that only shares some names is read with the best-fitting
    map, but not taken for the release). unit: the release's length unit (a BVH_UNITS name; None: not
    known, guessed from the figure's size). tpose_frame: frame 0 of every file is a T-pose that the
    converter added before the motion.
    """

    name: str
    signature: frozenset[str]
    unit: str | None
    tpose_frame: bool


CMU_MOTIONBUILDER = BvhRelease(
    "cmu-motionbuilder",
    frozenset({"Hips", "LHipJoint", "RHipJoint", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head"}
              | {f"{s}{b}" for s in ("Left", "Right") for b in ("UpLeg", "Leg", "Foot", "ToeBase", "Shoulder",
                                                                  "Arm", "ForeArm", "Hand")}),
    unit="cmu", tpose_frame=True)
# The Daz-friendly release's unit is not taken as known (its offsets read as cm, which the size guess
# finds anyway), nor is a T-pose frame: its files are read as any BVH, with its map.
CMU_DAZ = BvhRelease(
    "cmu-daz",
    frozenset({"hip", "abdomen", "chest", "neck", "head"}
              | {f"{s}{b}" for s in "lr" for b in ("Collar", "Shldr", "ForeArm", "Hand", "Buttock", "Thigh",
                                                   "Shin", "Foot")}),
    unit=None, tpose_frame=False)
BVH_RELEASES = (CMU_MOTIONBUILDER, CMU_DAZ)
# The converter's T-pose frame: the root not rotated at all (written as 0 0 0) and every other joint
# within this of zero. The 2010 MotionBuilder-friendly T-pose turns the thighs by 21 deg, neck, upper
# neck and head by -16, 21 and 11 deg and the upper arms by 8 deg (READMEFIRST-cgspeed.txt; the 2008
# one 17, 0 and 5 deg), so "near zero" means within 25 deg; a captured frame has a root rotation.
TPOSE_MAX_DEG = 25.0
TPOSE_ROOT_MAX_DEG = 1e-3
FIRST_FRAME = ("auto", "rest", "motion")  # what frame 0 is: found out, the rest pose, or motion


def bvh_release(bvh: Bvh) -> BvhRelease | None:
    """The known release (BVH_RELEASES) whose signature joints the file has, else None."""
    names = set(bvh.names)
    return next((r for r in BVH_RELEASES if r.signature <= names), None)


def first_frame_is_tpose(bvh: Bvh) -> bool:
    """Whether frame 0 looks like a converter's T-pose (TPOSE_MAX_DEG, TPOSE_ROOT_MAX_DEG) and motion follows."""
    if bvh.frame_count < 2 or not bvh.joints:
        return False
    row = bvh.motion[0]
    for j, sl in zip(bvh.joints, bvh.channel_slices()):
        angles = np.abs([row[sl.start + k] for k, c in enumerate(j.channels) if c.endswith("rotation")])
        limit = TPOSE_ROOT_MAX_DEG if j.parent < 0 else TPOSE_MAX_DEG
        if angles.size and angles.max() > limit:
            return False
    return True


# ---- joint maps -------------------------------------------------------------------------------------
def _overlap(names: set[str], preset: str) -> int:
    return len(names & PRESET_MAPS[preset].keys())


def preset_for(spec: str | None, bvh: Bvh | None = None) -> str | None:
    """The PRESET_MAPS name a preset spec stands for on ``bvh``: the spec itself, the family member
    with the most of the file's joint names (a recognised release first), or, for None, the preset
    with the most of them. None for a spec that is no preset name."""
    if spec is not None and str(spec) in PRESET_MAPS:
        return str(spec)
    if spec is not None and str(spec) not in PRESET_FAMILIES:
        return None
    if bvh is None:
        which = "a joint map" if spec is None else f"the {spec} preset (it has a map per release)"
        raise UsageError(f"{which} is chosen by a BVH's joint names: no BVH was given")
    names = set(bvh.names)
    release = bvh_release(bvh)
    members = PRESET_FAMILIES[str(spec)] if spec is not None else tuple(PRESET_MAPS)
    if release is not None and release.name in members:
        return release.name
    return max(members, key=lambda k: _overlap(names, k))


def resolve_joint_map(spec: str | Mapping[str, str] | None, bvh: Bvh | None = None, where: str = "joint map") -> dict[str, str]:
    """A {bvh_name: smpl_name} map from a preset name (PRESETS: "smpl", "xsens", "cmu" - whichever CMU
    release fits ``bvh`` -, "cmu-motionbuilder", "cmu-daz"), a mapping, or None (the preset that
    matches most of ``bvh``'s joint names). A map file is read by ingest.motion_files.load_joint_map,
    which hands its mapping here."""
    if spec is None or not isinstance(spec, Mapping):
        name = preset_for(spec, bvh)
        if name is None:
            raise UsageError(f"{spec!r} is no preset joint map ({', '.join(PRESETS)}); a map file is read "
                             "through ingest.motion_files.load_joint_map")
        if spec is None and bvh is not None:
            names = set(bvh.names)
            if "pelvis" not in {PRESET_MAPS[name][n] for n in names & PRESET_MAPS[name].keys()}:
                raise UsageError(f"no preset joint map ({', '.join(PRESETS)}) fits this BVH's joints "
                                 f"({', '.join(bvh.names[:6])}, ...): give a map file")
        return dict(PRESET_MAPS[name])
    mapping = dict(spec)
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise InputError(f"{where}: a joint map is a JSON object of {{bvh_name: smpl_name}} strings")
    unknown = sorted(set(mapping.values()) - set(SMPL_JOINTS))
    if unknown:
        raise InputError(f"{where}: {', '.join(unknown)} are not SMPL joints ({', '.join(SMPL_JOINTS[:4])}, ...)")
    targets = list(mapping.values())
    doubled = sorted({t for t in targets if targets.count(t) > 1})
    if doubled:
        raise InputError(f"{where}: several BVH joints map onto {', '.join(doubled)}")
    return mapping


# ---- MVN -> SMPL ----------------------------------------------------------------------------------
def motion_from_mvn_segments(orientation: np.ndarray, pelvis: np.ndarray, time_s: np.ndarray, skeleton: Skeleton, *,
                             frame_rate: float = 0.0, foot_contacts: np.ndarray | None = None,
                             contact_source: str | None = None, source: str = "") -> Motion:
    """MVN segment orientations (T, 23, 4) (MVN_SEGMENTS order, Z-up world) and the Pelvis segment
    position (T, 3) as a Motion on ``skeleton`` (see the module docstring)."""
    glob = smpl_rotations_from_mvn(orientation)
    local = local_from_global(glob)
    trans = pelvis - skeleton.offsets[0]  # SMPL: pelvis = trans + offsets[0]
    joints = forward_kinematics(skeleton, local, trans).positions
    return Motion(poses=quat_to_axis_angle(matrix_to_quat(local)).reshape(-1, 72), trans=trans,
                  joints=np.array(joints), time=time_s,
                  mocap_framerate=float(frame_rate) if np.isfinite(frame_rate) and frame_rate > 0 else 0.0,
                  foot_contacts=foot_contacts, contact_source=contact_source, source=source)


# ---- rig geometry -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigFrame:
    """How a BVH rig's file axes relate to SMPL: body_to_file C, file_to_world M_f, unit scale (m per unit)."""

    body_to_file: np.ndarray
    file_to_world: np.ndarray
    scale: float


def _snap(v: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    k = int(np.argmax(np.abs(v)))
    out[k] = np.sign(v[k])
    return out


# ---- rest pose --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BvhRest:
    """The pose a rig's alignment is measured in, in file units and axes (module docstring).

    positions (J, 3): joint origins, the root at its OFFSET (position channels left out);
    rotations (J, 3, 3): global joint rotations (identity for every joint when frame is None);
    end_sites: joint index -> (3,) End Site position; frame: the motion row it is (None: all channels zero).
    """

    positions: np.ndarray
    rotations: np.ndarray
    end_sites: dict[int, np.ndarray]
    frame: int | None = None

    def points(self) -> np.ndarray:
        """(N, 3) every joint and End Site: the figure's extent."""
        return np.vstack([self.positions, *[p[None] for p in self.end_sites.values()]])


def rest_pose(bvh: Bvh, frame: int | None = None) -> BvhRest:
    """The rig's rest pose: all channels zero (frame None), or frame ``frame``'s rotations (a T-pose
    frame); position channels are left out either way, so the root stays at its OFFSET."""
    row = np.zeros(bvh.motion.shape[1]) if frame is None else bvh.motion[frame].copy()
    for j, sl in zip(bvh.joints, bvh.channel_slices()):
        for k, c in enumerate(j.channels):
            if c.endswith("position"):
                row[sl.start + k] = 0.0
    pose = Bvh(bvh.joints, bvh.frame_time_s, row[None]).global_transforms()
    return BvhRest(pose.positions[0], pose.rotations[0], {j: p[0] for j, p in pose.end_sites.items()}, frame)


def _rest_positions(bvh: Bvh) -> np.ndarray:
    """(J, 3) rest joint positions in file units (all channels zero: offsets summed down the tree)."""
    pos = np.zeros((len(bvh.joints), 3))
    for i, j in enumerate(bvh.joints):
        pos[i] = (pos[j.parent] if j.parent >= 0 else 0.0) + j.offset
    return pos


def rig_frame(rest: Mapping[str, np.ndarray], where: str, scale: float | None = None, extent: float = 0.0) -> RigFrame:
    """Body axes of a rig from its mapped rest joint positions {smpl_name: (3,) file units}."""
    if "pelvis" not in rest:
        raise InputError(f"{where}: no joint is mapped onto the SMPL pelvis")
    ups = [rest[n] - rest["pelvis"] for n in _UP_CHAIN if n in rest]
    pair = next(((l, r) for l, r in _LEFT_RIGHT if l in rest and r in rest), None)
    if not ups or pair is None:
        raise InputError(f"{where}: the mapped joints give no up direction (spine, neck or head) or no "
                         "left-right pair (hips, shoulders or collars)")
    up = _snap(np.mean([u / (np.linalg.norm(u) or 1.0) for u in ups], axis=0))
    left = rest[pair[0]] - rest[pair[1]]
    left = _snap(left - up * (left @ up))
    if not np.any(left) or abs(left @ up) > 0.5:
        raise InputError(f"{where}: the rest pose's left-right and up directions coincide")
    c = np.column_stack([left, up, np.cross(left, up)])  # columns: body x (left), y (up), z (forward)
    if scale is None:
        scale = CM if extent > AUTO_CM_THRESHOLD else 1.0
    return RigFrame(c, REST_TO_WORLD @ c.T, float(scale))


def _shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking direction a onto direction b by the smallest angle."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, cos = np.cross(a, b), float(a @ b)
    if cos < -1.0 + 1e-12:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + cos)


def _principal_child(j: int, mapped: set[int]) -> int | None:
    name = SMPL_JOINTS[j]
    kids = [JOINT_INDEX[PRINCIPAL_CHILD[name]]] if name in PRINCIPAL_CHILD else _CHILDREN[j]
    # the nearest mapped joint down the principal chain
    while kids:
        k = kids[0]
        if k in mapped:
            return k
        kids = [JOINT_INDEX[PRINCIPAL_CHILD[SMPL_JOINTS[k]]]] if SMPL_JOINTS[k] in PRINCIPAL_CHILD else _CHILDREN[k]
    return None


def alignments(rest_file: Mapping[int, np.ndarray], skeleton: Skeleton, frame: RigFrame) -> dict[int, np.ndarray]:
    """A_j = S_j C per mapped SMPL joint j (module docstring, step 2); rest_file: {j: file position}."""
    smpl_rest = skeleton.rest_joints()
    out = {}
    for j in rest_file:
        k = _principal_child(j, set(rest_file))
        s = np.eye(3)
        if k is not None:
            d_bvh = rest_file[k] - rest_file[j]
            d_smpl = frame.body_to_file @ (smpl_rest[k] - smpl_rest[j])
            if np.linalg.norm(d_bvh) > 1e-9 and np.linalg.norm(d_smpl) > 1e-9:
                s = _shortest_arc(d_smpl, d_bvh)
        out[j] = s @ frame.body_to_file
    return out


def _mapped(bvh: Bvh, joint_map: Mapping[str, str], where: str) -> dict[int, int]:
    """{smpl joint index: bvh joint index} for the map's names present in the BVH."""
    index = {n: i for i, n in enumerate(bvh.names)}
    found = {JOINT_INDEX[s]: index[b] for b, s in joint_map.items() if b in index}
    if JOINT_INDEX["pelvis"] not in found:
        raise InputError(f"{where}: none of the BVH's joints maps onto the SMPL pelvis "
                         f"(the map names {', '.join(b for b, s in joint_map.items() if s == 'pelvis') or 'none'})")
    return found


def skeleton_from_bvh(bvh: Bvh, joint_map: Mapping[str, str], frame: RigFrame | None = None,
                      where: str = "BVH", rest: BvhRest | None = None) -> Skeleton:
    """The SMPL skeleton on a BVH rig's rest positions (module docstring; ``rest`` default: all
    channels zero); offsets[0] = 0."""
    rest_pos = (rest_pose(bvh) if rest is None else rest).positions
    found = _mapped(bvh, joint_map, where)
    if frame is None:
        frame = _frame_of(bvh, found, where, rest=rest)
    body = {j: frame.body_to_file.T @ (rest_pos[b] - rest_pos[found[0]]) * frame.scale for j, b in found.items()}
    height = float(np.ptp([p[1] for p in body.values()])) if len(body) > 1 else 0.0
    default = skeleton_from_height(1.75)
    factor = height / float(np.ptp(default.rest_joints()[:, 1])) if height > 0 else 1.0
    joints = np.zeros((len(SMPL_JOINTS), 3))
    for j in range(len(SMPL_JOINTS)):  # parents come first in SMPL order
        if j in body:
            joints[j] = body[j]
            continue
        below = _principal_child(j, set(body))
        above, steps = SMPL_PARENTS[j], 1
        while above not in body:
            above, steps = SMPL_PARENTS[above], steps + 1
        if below is not None:
            # evenly between the mapped ancestor and the mapped joint below, by joint count
            down, k = 1, below
            while SMPL_PARENTS[k] != j:
                k, down = SMPL_PARENTS[k], down + 1
            joints[j] = body[above] + (body[below] - body[above]) * steps / (steps + down)
        else:
            joints[j] = joints[SMPL_PARENTS[j]] + default.offsets[j] * factor
    return Skeleton(offsets_from_joints(joints), {}, source=f"bvh:{where}")


def _frame_of(bvh: Bvh, found: Mapping[int, int], where: str, scale: str | float | None = None,
              rest: BvhRest | None = None) -> RigFrame:
    """The rig's RigFrame; scale: a ``bvh_unit`` or None (the recognised release's unit, else cm or m by size)."""
    rest = rest_pose(bvh) if rest is None else rest
    if scale is None:
        release = bvh_release(bvh)
        scale = None if release is None or release.unit is None else BVH_UNITS[release.unit]
    elif not isinstance(scale, (int, float)):
        scale = bvh_unit(scale)[1]
    mapped = {SMPL_JOINTS[j]: rest.positions[b] for j, b in found.items()}
    if scale is None:
        axes = rig_frame(mapped, where, 1.0)
        figure = float(np.ptp(rest.points() @ axes.body_to_file[:, 1]))
        return replace(axes, scale=CM if figure > AUTO_CM_THRESHOLD else 1.0)
    return rig_frame(mapped, where, float(scale))


# ---- reading a BVH: map, unit, rest pose ----------------------------------------------------------------
@dataclass(frozen=True)
class BvhReading:
    """How a BVH becomes a Motion (``bvh_reading``): the map, the unit and where it came from, the rest pose.

    map_name: the preset used or the map file read (None: a mapping given); release: the recognised BVH_RELEASES name or None;
    found: {SMPL joint index: BVH joint index}; unit: "cm", "m", "cmu", "0.0254 m" ...; unit_from:
    "given", "release" (the release's own unit), "height" (scaled to a standing height) or "guessed"
    (cm or m by the figure's size, AUTO_CM_THRESHOLD); figure_height: the rest figure's height along
    its up axis, file units (joints and End Sites); first_frame: "rest" (frame 0 is the rest pose and
    not part of the Motion) or "motion"; first_frame_why: a sentence saying how that was decided
    ("" when nothing was decided: frame 0 of an ordinary BVH is motion).
    """

    joint_map: dict[str, str]
    map_name: str | None
    release: str | None
    found: dict[int, int]
    rest: BvhRest
    frame: RigFrame
    unit: str
    unit_from: str
    figure_height: float
    first_frame: str
    first_frame_why: str

    @property
    def metres_per_unit(self) -> float:
        return self.frame.scale

    def describe(self) -> str:
        """One line for a Motion's source: release, map, unit (and whether it was guessed), frame 0."""
        parts = [f"{self.release} release" if self.release else "",
                 f"map {self.map_name}" if self.map_name else "map given"]
        size = f"the rest figure is {self.figure_height:.4g} units tall"
        parts.append({
            "given": f"unit {self.unit} (given)",
            "release": f"unit {self.unit} = {self.metres_per_unit:.6g} m (the release's)",
            "height": f"unit {self.unit} ({size}, scaled to a {self.figure_height * self.metres_per_unit:.4g} m "
                      "standing height)",
            "guessed": f"unit {self.unit} guessed ({size}; over {AUTO_CM_THRESHOLD:g} units: cm, else m)",
        }[self.unit_from])
        parts.append(self.first_frame_why)
        return "; ".join(p for p in parts if p)

    def summary(self) -> dict:
        """The reading as JSON-ready values (the convert job prints them)."""
        return {"release": self.release, "joint_map": self.map_name or "given", "unit": self.unit,
                "metres_per_unit": self.metres_per_unit, "unit_from": self.unit_from,
                "standing_height_m": self.figure_height * self.metres_per_unit,
                "first_frame": self.first_frame, **({"first_frame_why": self.first_frame_why}
                                                    if self.first_frame_why else {})}


def bvh_reading(bvh: Bvh, joint_map: str | Mapping[str, str] | None = None, *, scale: str | float | None = None,
                height_m: float | None = None, first_frame: str = "auto", where: str = "BVH") -> BvhReading:
    """Decide how ``bvh`` is read (BvhReading): joint_map as ``resolve_joint_map``; scale: the file's
    unit (``bvh_unit``: "cm", "m", "cmu" or metres per unit; None: the release's unit, else cm or m
    by the figure's size); height_m: scale the rig instead so that its rest figure stands this tall;
    first_frame: "rest" (frame 0 is the rig's rest pose, e.g. a T-pose: the alignment is measured in
    it and it is dropped), "motion" (the rest pose is all channels zero) or "auto" (rest where a
    release with a T-pose frame is recognised and frame 0 looks like one: ``first_frame_is_tpose``)."""
    if first_frame not in FIRST_FRAME:
        raise UsageError(f"first frame {first_frame!r} is not one of {', '.join(FIRST_FRAME)}")
    if height_m is not None and scale is not None:
        raise UsageError(f"{where}: give the BVH's unit or a standing height to scale it to, not both")
    release = bvh_release(bvh)
    map_name = preset_for(joint_map, bvh) if joint_map is None or isinstance(joint_map, str) else None
    joint_map = resolve_joint_map(joint_map, bvh, where)
    found = _mapped(bvh, joint_map, where)

    tpose_release = release is not None and release.tpose_frame
    if first_frame == "auto":
        first = "rest" if tpose_release and first_frame_is_tpose(bvh) else "motion"
        why = "" if not tpose_release else (
            f"frame 0 is the {release.name} release's T-pose: the rest pose, left out of the motion" if first == "rest"
            else f"frame 0 kept as motion: it is not the {release.name} release's T-pose (its root turns, or a "
                 f"joint by over {TPOSE_MAX_DEG:g} deg)")
    elif first_frame == "rest":
        if bvh.frame_count < 2:
            raise InputError(f"{where}: frame 0 is taken as the rest pose and no frame of motion follows it")
        first, why = "rest", "frame 0 taken as the rest pose (as asked), left out of the motion"
    else:
        first, why = "motion", "frame 0 kept as motion (as asked)" if tpose_release else ""
    rest = rest_pose(bvh, 0 if first == "rest" else None)

    axes = rig_frame({SMPL_JOINTS[j]: rest.positions[b] for j, b in found.items()}, where, 1.0)
    figure = float(np.ptp(rest.points() @ axes.body_to_file[:, 1]))
    if height_m is not None:
        from body.skeleton import MAX_HEIGHT_M, MIN_HEIGHT_M

        if not (np.isfinite(height_m) and MIN_HEIGHT_M <= height_m <= MAX_HEIGHT_M):
            raise UsageError(f"standing height {height_m} m is outside {MIN_HEIGHT_M}-{MAX_HEIGHT_M} m")
        if figure <= 0:
            raise InputError(f"{where}: the rest figure has no height to scale to {height_m} m")
        metres, unit_from = float(height_m) / figure, "height"
        unit = f"{metres:.6g} m"
    elif scale is not None:
        unit, metres = bvh_unit(scale)
        unit_from = "given"
    elif release is not None and release.unit is not None:
        unit, metres, unit_from = release.unit, BVH_UNITS[release.unit], "release"
    else:
        unit = "cm" if figure > AUTO_CM_THRESHOLD else "m"
        metres, unit_from = BVH_UNITS[unit], "guessed"
    return BvhReading(joint_map, map_name, release.name if release else None, found, rest,
                      replace(axes, scale=float(metres)), unit, unit_from, figure, first, why)


# ---- BVH -> SMPL -------------------------------------------------------------------------------------
def motion_from_bvh(bvh: Bvh, joint_map: str | Mapping[str, str] | None = None, skeleton: Skeleton | None = None,
                    *, scale: str | float | None = None, height_m: float | None = None, first_frame: str = "auto",
                    where: str = "BVH") -> Motion:
    """Any BVH as a Motion on the SMPL skeleton (module docstring). joint_map, scale (the file's
    unit), height_m and first_frame as ``bvh_reading``; skeleton default: ``skeleton_from_bvh``."""
    reading = bvh_reading(bvh, joint_map, scale=scale, height_m=height_m, first_frame=first_frame, where=where)
    return motion_from_bvh_reading(bvh, reading, skeleton, where=where)


def motion_from_bvh_reading(bvh: Bvh, reading: BvhReading, skeleton: Skeleton | None = None, *,
                            where: str = "BVH") -> Motion:
    """``bvh`` as a Motion, read as ``reading`` (``bvh_reading``) says; its source names the reading.
    A rest frame 0 is left out: the Motion starts (time 0) at frame 1."""
    frame, rest, found = reading.frame, reading.rest, reading.found
    sk = skeleton_from_bvh(bvh, reading.joint_map, frame, where, rest) if skeleton is None else skeleton
    align = alignments({j: rest.positions[b] for j, b in found.items()}, sk, frame)
    motion_rows = bvh.motion[1:] if reading.first_frame == "rest" else bvh.motion
    pose = replace(bvh, motion=motion_rows).global_transforms()
    f = motion_rows.shape[0]
    glob = np.empty((f, len(SMPL_JOINTS), 3, 3))
    for j in range(len(SMPL_JOINTS)):
        if j in found:
            b = found[j]
            # G_j = M_f B_j R_j^T A_j: R_j (the rest global rotation) is the identity for an all-zero rest
            glob[:, j] = np.einsum("ik,fkl,lm->fim", frame.file_to_world, pose.rotations[:, b],
                                   rest.rotations[b].T @ align[j])
        else:
            glob[:, j] = glob[:, SMPL_PARENTS[j]]  # a zero local rotation: the joint follows its parent
    local = local_from_global(glob)
    pelvis = np.einsum("ij,fj->fi", frame.file_to_world, pose.positions[:, found[0]]) * frame.scale
    trans = pelvis - sk.offsets[0]
    joints = forward_kinematics(sk, local, trans).positions
    described = reading.describe()
    return Motion(poses=quat_to_axis_angle(matrix_to_quat(local)).reshape(f, 72), trans=trans,
                  joints=np.array(joints), time=np.arange(f) * bvh.frame_time_s,
                  mocap_framerate=1.0 / bvh.frame_time_s,
                  source=f"bvh:{where}" + (f" ({described})" if described else ""))


# ---- SMPL -> BVH -------------------------------------------------------------------------------------
def _file_frame(up: str, unit: str | float) -> tuple[np.ndarray, float]:
    if up not in BVH_UP:
        raise UsageError(f"BVH up axis {up!r} is not one of {', '.join(BVH_UP)}")
    return FRAME_TO_WORLD[BVH_UP[up]], bvh_unit(unit)[1]


def skeleton_from_motion(motion: Motion) -> Skeleton:
    """The skeleton a Motion was made with, recovered by inverting its FK: offset_j =
    G_parent^T (p_j - p_parent), offset_0 = p_0 - trans, averaged over the valid frames."""
    glob = forward_kinematics(Skeleton(np.zeros((24, 3))), motion.smpl_poses).rotations
    p = motion.joints
    rows = motion.valid if motion.valid.any() else np.ones(motion.frame_count, bool)
    par = np.asarray(SMPL_PARENTS[1:])
    offsets = np.zeros((24, 3))
    # offset_j = G_p^T (p_j - p_p)
    offsets[1:] = np.einsum("fjki,fjk->fji", glob[:, par], p[:, 1:] - p[:, par])[rows].mean(axis=0)
    offsets[0] = (p[:, 0] - motion.trans)[rows].mean(axis=0)
    return Skeleton(offsets, {}, source=f"motion:{motion.source}")


def _leaf_end_site(skeleton: Skeleton, j: int) -> np.ndarray:
    """An End Site for leaf joint j: the skeleton's end site on it, else the bone continued by its length."""
    for joint, off in skeleton.end_sites.values():
        if joint == j:
            return np.asarray(off)
    return np.asarray(skeleton.offsets[j])


def motion_to_smpl_bvh(motion: Motion, skeleton: Skeleton | None = None, *, euler_order: str = "ZXY",
                       unit: str | float = "cm", up: str = "y") -> Bvh:
    """A Motion on the SMPL rig as a Bvh (module docstring). unit: a ``bvh_unit`` (cm, m, cmu or
    metres per file unit); skeleton default: ``skeleton_from_motion``."""
    m, scale = _file_frame(up, unit)
    sk = skeleton_from_motion(motion) if skeleton is None else skeleton
    c = m.T @ REST_TO_WORLD  # SMPL body axes -> file axes
    local = pose_to_matrices(motion.smpl_poses)
    file_local = np.einsum("ij,fnjk,lk->fnil", c, local, c)  # C L C^T
    file_local[:, 0] = np.einsum("ij,fjk,lk->fil", m.T, local[:, 0], c)  # M^T G_0 C^T
    root = np.einsum("ij,fj->fi", m.T, motion.trans + sk.offsets[0]) / scale
    joints = [BvhJoint(name, SMPL_PARENTS[j], c @ sk.offsets[j] / scale if j else np.zeros(3), (),
                       c @ _leaf_end_site(sk, j) / scale if not _CHILDREN[j] else None)
              for j, name in enumerate(SMPL_JOINTS)]
    joints = _depth_first(joints)
    order = [SMPL_JOINTS.index(j.name) for j in joints]
    fixed = [replace(j, parent=-1 if j.parent < 0 else order.index(j.parent)) for j in joints]
    frame_time = 1.0 / motion.mocap_framerate if motion.mocap_framerate > 0 else 1.0 / 30.0
    return Bvh.from_local_rotations(fixed, frame_time, root, matrix_to_quat(file_local[:, order]), euler_order)


def _depth_first(joints: list[BvhJoint]) -> list[BvhJoint]:
    """The joints reordered depth first (parents keep their original indices; remapped by the caller)."""
    kids: dict[int, list[int]] = {}
    for i, j in enumerate(joints):
        kids.setdefault(j.parent, []).append(i)
    out: list[int] = []

    def visit(i: int) -> None:
        out.append(i)
        for k in kids.get(i, []):
            visit(k)

    for r in kids.get(-1, []):
        visit(r)
    return [joints[i] for i in out]


def motion_to_rig_bvh(motion: Motion, rig: Bvh, joint_map: Mapping[str, str] | None = None,
                      skeleton: Skeleton | None = None, *, scale: str | float | None = None, where: str = "rig") -> Bvh:
    """A Motion onto another rig given as a BVH (its hierarchy, rest offsets, rotation orders), its
    rest pose all channels zero. scale: the rig's unit (``bvh_unit``; None: a recognised release's
    own unit, e.g. CMU units for the CMU MotionBuilder-friendly rig, else cm or m by its size)."""
    joint_map = resolve_joint_map(joint_map, rig)
    found = _mapped(rig, joint_map, where)
    frame = _frame_of(rig, found, where, scale)
    sk = skeleton_from_motion(motion) if skeleton is None else skeleton
    rest = _rest_positions(rig)
    align = alignments({j: rest[b] for j, b in found.items()}, sk, frame)
    glob = forward_kinematics(sk, motion.smpl_poses, motion.trans)
    by_rig = {b: j for j, b in found.items()}
    f = motion.frame_count
    rig_global = np.empty((f, len(rig.joints), 3, 3))
    for i, joint in enumerate(rig.joints):
        if i in by_rig:
            j = by_rig[i]
            # B = M_f^T G_j A_j^T
            rig_global[:, i] = np.einsum("ki,fkl,ml->fim", frame.file_to_world, glob.rotations[:, j], align[j])
        else:
            rig_global[:, i] = rig_global[:, joint.parent] if joint.parent >= 0 else np.eye(3)
    local = rig_global.copy()
    for i, joint in enumerate(rig.joints):
        if joint.parent >= 0:
            local[:, i] = np.swapaxes(rig_global[:, joint.parent], -1, -2) @ rig_global[:, i]
    pelvis = glob.positions[:, 0]
    # the root joint sits at the pelvis minus the rest offset from the rig's root to its pelvis joint
    root_to_pelvis = rest[found[0]] - rest[0]
    root = np.einsum("ki,fk->fi", frame.file_to_world, pelvis) / frame.scale \
        - np.einsum("fij,j->fi", rig_global[:, 0], root_to_pelvis)
    orders = [j.rotation_order if len(j.rotation_order) == 3 else "ZXY" for j in rig.joints]
    frame_time = 1.0 / motion.mocap_framerate if motion.mocap_framerate > 0 else rig.frame_time_s
    return Bvh.from_local_rotations(rig.joints, frame_time, root, matrix_to_quat(local), orders)


def motion_to_mvn_bvh(motion: Motion, skeleton: Skeleton | None = None) -> Bvh:
    """A Motion on Xsens MVN's BVH rig (body.mvn.mvn_rig_from_skeleton: MVN's joint names,
    hierarchy, Y X Z channels and cm), the rig built on ``skeleton`` (default: the Motion's own,
    ``skeleton_from_motion``) and driven through XSENS_BVH_MAP. The rig's rest pose is the skeleton's
    T-pose, so every alignment A_j is the axis change alone; Chest2 keeps a zero local rotation.
    Reading the file back with ``motion_from_bvh(bvh, "xsens")`` returns the Motion's joints (the
    hands, which the MVN rig lacks, follow the wrists)."""
    from body.mvn import mvn_rig_from_skeleton

    sk = skeleton_from_motion(motion) if skeleton is None else skeleton
    return motion_to_rig_bvh(motion, mvn_rig_from_skeleton(sk), XSENS_BVH_MAP, sk, scale=CM, where="MVN rig")

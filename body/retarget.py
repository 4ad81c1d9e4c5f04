"""Retargeting between skeletons: MVN's 23 segments, any BVH hierarchy and the SMPL 24-joint tree.

MVN -> SMPL (``motion_from_mvnx``)
    The mapping is body/skeleton.py's MVN_TO_SMPL (pelvis; L5+L3 -> spine1, T12 -> spine2, T8 ->
    spine3; shoulders -> collars; toes -> feet; the hand segment drives wrist and hand). The rest
    offsets come from the MVNX identity frame (every segment frame = world; ``skeleton_from_mvnx``),
    so the SMPL global rotation of a joint is its segment orientation times REST_TO_WORLD and no
    rest alignment is needed.

BVH -> SMPL (``motion_from_bvh``), rest-pose alignment
    A joint-name map {bvh_name: smpl_name} (presets XSENS_BVH_MAP, CMU_BVH_MAP, SMPL_BVH_MAP or a
    user JSON file) pairs BVH joints with SMPL joints; "pelvis" must be mapped. The BVH's rest pose
    (all channels zero: every global rotation is the identity) is taken as the rig's own T-pose.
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
    3. Per frame: G_j = M_f B_j A_j, B_j the BVH global rotation. At rest G_j d_smpl = M_f d_bvh: the
       SMPL bone points where the BVH bone points, with the twist about it carried over unchanged.
       Unmapped SMPL joints keep a zero local rotation (they follow their parent).
    The SMPL skeleton is by default the rig's own rest positions (``skeleton_from_bvh``): mapped
    joints sit on their BVH joints; an unmapped joint between two mapped ones on a chain is placed
    evenly between them; an unmapped leaf takes skeleton_from_height's offset scaled to the rig's
    height. With that skeleton every S_j is the identity and the mapping is a pure change of axes.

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

from dataclasses import dataclass, replace
from typing import Mapping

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
# The CMU motion capture database's BVH conversion (cgspeed's "Daz-friendly" release of the CMU
# Graphics Lab data): hip, abdomen, chest, neck, head, {l,r}Collar, {l,r}Shldr, {l,r}ForeArm,
# {l,r}Hand, {l,r}Buttock, {l,r}Thigh, {l,r}Shin, {l,r}Foot. The thigh joint sits at the hip joint
# (the buttock joint is a pelvis offset), the shin at the knee, the foot at the ankle; abdomen is
# the lumbar joint (spine1) and chest the thoracic one that carries neck and collars (spine3); the
# rig has no SMPL spine2, toes or palm joints.
CMU_BVH_MAP: dict[str, str] = {
    "hip": "pelvis", "abdomen": "spine1", "chest": "spine3", "neck": "neck", "head": "head",
    **{f"{p}{b}": f"{s}_{m}" for p, s in (("l", "left"), ("r", "right")) for b, m in (
        ("Collar", "collar"), ("Shldr", "shoulder"), ("ForeArm", "elbow"), ("Hand", "wrist"),
        ("Thigh", "hip"), ("Shin", "knee"), ("Foot", "ankle"))},
}
SMPL_BVH_MAP: dict[str, str] = {name: name for name in SMPL_JOINTS}
PRESET_MAPS: dict[str, dict[str, str]] = {"smpl": SMPL_BVH_MAP, "xsens": XSENS_BVH_MAP, "cmu": CMU_BVH_MAP}

# The child whose direction defines a joint's bone for the rest alignment (joints with several children).
PRINCIPAL_CHILD = {"pelvis": "spine1", "spine3": "neck"}
_CHILDREN = {i: [c for c, p in enumerate(SMPL_PARENTS) if p == i] for i in range(len(SMPL_JOINTS))}
_UP_CHAIN = ("spine1", "spine2", "spine3", "neck", "head")
_LEFT_RIGHT = (("left_hip", "right_hip"), ("left_shoulder", "right_shoulder"), ("left_collar", "right_collar"))
# A rest figure taller than this many file units is taken to be in centimetres (MVN, CMU), else metres:
# no person is 3 m tall, and no BVH in cm describes one under 3 cm.
AUTO_CM_THRESHOLD = 3.0
BVH_UNITS = {"cm": CM, "m": 1.0}
BVH_UP = {"y": "YUP", "z": "ENU"}  # file up axis -> core.conventions frame of the file


def resolve_joint_map(spec: str | Mapping[str, str] | None, bvh: Bvh | None = None, where: str = "joint map") -> dict[str, str]:
    """A {bvh_name: smpl_name} map from a preset name ("smpl", "xsens", "cmu"), a mapping, or None
    (the preset that matches most of ``bvh``'s joint names). A map file is read by
    ingest.motion_files.load_joint_map, which hands its mapping here."""
    if spec is None:
        if bvh is None:
            raise UsageError("a joint map or a BVH to choose a preset for is needed")
        names = set(bvh.names)
        best = max(PRESET_MAPS, key=lambda k: len(names & PRESET_MAPS[k].keys()))
        if "pelvis" not in {PRESET_MAPS[best][n] for n in names & PRESET_MAPS[best].keys()}:
            raise UsageError(f"no preset joint map ({', '.join(PRESET_MAPS)}) fits this BVH's joints "
                             f"({', '.join(bvh.names[:6])}, ...): give a map file")
        return dict(PRESET_MAPS[best])
    if not isinstance(spec, Mapping):
        if str(spec) in PRESET_MAPS:
            return dict(PRESET_MAPS[str(spec)])
        raise UsageError(f"{spec!r} is no preset joint map ({', '.join(PRESET_MAPS)}); a map file is read "
                         "through ingest.motion_files.load_joint_map")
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
                      where: str = "BVH") -> Skeleton:
    """The SMPL skeleton on a BVH rig's rest positions (module docstring); offsets[0] = 0."""
    rest = _rest_positions(bvh)
    found = _mapped(bvh, joint_map, where)
    if frame is None:
        frame = _frame_of(bvh, found, where)
    body = {j: frame.body_to_file.T @ (rest[b] - rest[found[0]]) * frame.scale for j, b in found.items()}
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


def _frame_of(bvh: Bvh, found: Mapping[int, int], where: str, scale: float | None = None) -> RigFrame:
    rest = _rest_positions(bvh)
    extent = float(np.max(np.ptp(rest, axis=0))) if len(rest) > 1 else 0.0
    return rig_frame({SMPL_JOINTS[j]: rest[b] for j, b in found.items()}, where, scale, extent)


# ---- BVH -> SMPL -------------------------------------------------------------------------------------
def motion_from_bvh(bvh: Bvh, joint_map: Mapping[str, str] | None = None, skeleton: Skeleton | None = None,
                    *, scale: float | None = None, where: str = "BVH") -> Motion:
    """Any BVH as a Motion on the SMPL skeleton (module docstring). scale: metres per file unit
    (None: cm or m by the rig's size); skeleton default: ``skeleton_from_bvh``."""
    joint_map = resolve_joint_map(joint_map, bvh)
    found = _mapped(bvh, joint_map, where)
    frame = _frame_of(bvh, found, where, scale)
    sk = skeleton_from_bvh(bvh, joint_map, frame, where) if skeleton is None else skeleton
    rest = _rest_positions(bvh)
    align = alignments({j: rest[b] for j, b in found.items()}, sk, frame)
    pose = bvh.global_transforms()
    f = bvh.frame_count
    glob = np.empty((f, len(SMPL_JOINTS), 3, 3))
    for j in range(len(SMPL_JOINTS)):
        if j in found:
            # G_j = M_f B_j A_j
            glob[:, j] = np.einsum("ik,fkl,lm->fim", frame.file_to_world, pose.rotations[:, found[j]], align[j])
        else:
            glob[:, j] = glob[:, SMPL_PARENTS[j]]  # a zero local rotation: the joint follows its parent
    local = local_from_global(glob)
    pelvis = np.einsum("ij,fj->fi", frame.file_to_world, pose.positions[:, found[0]]) * frame.scale
    trans = pelvis - sk.offsets[0]
    joints = forward_kinematics(sk, local, trans).positions
    return Motion(poses=quat_to_axis_angle(matrix_to_quat(local)).reshape(f, 72), trans=trans,
                  joints=np.array(joints), time=np.arange(f) * bvh.frame_time_s,
                  mocap_framerate=1.0 / bvh.frame_time_s, source=f"bvh:{where}")


# ---- SMPL -> BVH -------------------------------------------------------------------------------------
def _file_frame(up: str, unit: str) -> tuple[np.ndarray, float]:
    if up not in BVH_UP:
        raise UsageError(f"BVH up axis {up!r} is not one of {', '.join(BVH_UP)}")
    if unit not in BVH_UNITS:
        raise UsageError(f"BVH unit {unit!r} is not one of {', '.join(BVH_UNITS)}")
    return FRAME_TO_WORLD[BVH_UP[up]], BVH_UNITS[unit]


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
                       unit: str = "cm", up: str = "y") -> Bvh:
    """A Motion on the SMPL rig as a Bvh (module docstring). skeleton default: ``skeleton_from_motion``."""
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
                      skeleton: Skeleton | None = None, *, scale: float | None = None, where: str = "rig") -> Bvh:
    """A Motion onto another rig given as a BVH (its hierarchy, rest offsets, rotation orders)."""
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

"""The SMPL 24-joint skeleton: rest offsets, forward kinematics (numpy and torch), skeleton sources.

Rest-pose convention (decided here, used by every consumer of a Skeleton):
- Rest offsets are in SMPL's own body frame, as in the SMPL model files and AMASS: x towards the
  body's left, y up, z forward (the figure faces +z), T-pose (arms straight out along +-x, legs
  straight down). ``offsets[j]`` is joint j minus its parent in the rest pose, metres.
- ``offsets[0]`` is the rest position of the root, added to ``trans`` *without* rotation, exactly as
  SMPL does (pelvis = trans + J0): a Skeleton from an SMPL file keeps its J0, so AMASS poses and
  trans reproduce AMASS joints; skeletons from body height or MVNX have offsets[0] = 0, so there
  ``trans`` is the pelvis position.
- Pose parameters are AMASS's: per-joint local rotations in that body frame, the root rotation
  mapping the Y-up body into the Z-up world. A person standing upright and facing world +x has the
  root rotation REST_TO_WORLD (= core.conventions.FRAME_TO_WORLD["YUP"]: body x (left) -> world y,
  body y (up) -> world z, body z (forward) -> world x); the same matrix maps MVN's segment frames
  (x forward, y left, z up at the identity pose) onto SMPL's, see ``smpl_rotations_from_mvn``.

Forward kinematics: global rotation G_j = G_parent L_j, position p_j = p_parent + G_parent offset_j,
p_0 = trans + offset_0, G_0 = L_0.
"""
from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from core.conventions import FRAME_TO_WORLD, MVN_SEGMENTS, SMPL_JOINTS, SMPL_PARENTS
from core.errors import InputError, UsageError

JOINT_COUNT = len(SMPL_JOINTS)
JOINT_INDEX = {name: i for i, name in enumerate(SMPL_JOINTS)}
REST_TO_WORLD = FRAME_TO_WORLD["YUP"]  # SMPL body frame (x left, y up, z forward) -> Z-up world facing +x

# Small-angle threshold of the torch Rodrigues: below it sin(t)/t and (1-cos t)/t^2 use their Taylor series,
# whose next terms (t^4/120, t^4/720) are below float64 rounding at t = 1e-4.
_SMALL_ANGLE = 1e-4


@dataclass(frozen=True)
class Skeleton:
    """The SMPL tree with one person's rest offsets.

    offsets: (24, 3) m, SMPL body frame (see the module docstring); offsets[0] = rest root position.
    end_sites: named points beyond the tree (head_top, left/right_heel, left/right_toe, hand tips):
      name -> (joint index, offset (3,) m from that joint in the rest pose, body frame).
    source: where the proportions came from ("height:1.75", "mvnx:FILE", "smpl:FILE").
    """

    offsets: np.ndarray
    end_sites: Mapping[str, tuple[int, np.ndarray]] = field(default_factory=dict)
    source: str = ""
    joint_names: tuple[str, ...] = SMPL_JOINTS
    parents: tuple[int, ...] = SMPL_PARENTS

    def __post_init__(self) -> None:
        offsets = np.array(self.offsets, dtype=np.float64)
        if offsets.shape != (JOINT_COUNT, 3):
            raise UsageError(f"Skeleton offsets must be ({JOINT_COUNT}, 3), not {offsets.shape}")
        if not np.all(np.isfinite(offsets)):
            raise UsageError("Skeleton offsets must be finite")
        offsets.setflags(write=False)
        object.__setattr__(self, "offsets", offsets)
        sites = {}
        for name, (joint, offset) in self.end_sites.items():
            offset = np.array(offset, dtype=np.float64)
            if not 0 <= joint < JOINT_COUNT or offset.shape != (3,):
                raise UsageError(f"end site {name!r}: joint {joint} or offset shape {offset.shape} is invalid")
            offset.setflags(write=False)
            sites[name] = (int(joint), offset)
        object.__setattr__(self, "end_sites", sites)

    def rest_joints(self) -> np.ndarray:
        """(24, 3) rest joint positions in the body frame (cumulative offsets down the tree)."""
        return forward_kinematics(self, np.broadcast_to(np.eye(3), (JOINT_COUNT, 3, 3))).positions

    def standing_trans(self) -> np.ndarray:
        """(3,) trans that stands the rest pose upright (root rotation REST_TO_WORLD) on the floor z = 0.

        The lowest point among the joints and end sites touches the floor; x = y = 0 at the pelvis.
        """
        rest = self.rest_joints()
        points = [rest] + [rest[j] + off for j, off in self.end_sites.values()]
        lowest = min(float((REST_TO_WORLD @ np.atleast_2d(p).T)[2].min()) for p in points)
        root_world = REST_TO_WORLD @ rest[0]
        return np.array([-root_world[0], -root_world[1], -lowest])

    def end_site_positions(self, fk: FKResult) -> dict[str, np.ndarray]:
        """World positions (..., 3) of every end site for a posed FKResult of this skeleton."""
        # p_site = p_joint + G_joint offset
        return {name: fk.positions[..., j, :] + np.einsum("...ij,j->...i", fk.rotations[..., j, :, :], off)
                for name, (j, off) in self.end_sites.items()}


@dataclass(frozen=True)
class FKResult:
    """positions: (..., 24, 3) m; rotations: (..., 24, 3, 3) global rotations (body frame -> world)."""

    positions: np.ndarray
    rotations: np.ndarray


# ---- rotations of a pose --------------------------------------------------------------------------
# The numpy FK works "component-major": a batch of N rotations is (3, 3, N), so every matrix entry is
# one contiguous length-N vector and a 3x3 product is nine vector multiply-adds. numpy's matmul on
# (N, 3, 3) stacks is several times slower for 3x3 matrices (per-matrix dispatch).
# Long sequences run in blocks of frames so that every temporary stays in the CPU cache: one block's
# local and global rotations are 24 x 9 x FK_BLOCK_FRAMES float64 (7 MB at 4096), and Rodrigues'
# temporaries (24 x RODRIGUES_BLOCK_FRAMES each) fit in L2. Measured on 100,000 frames
# (benchmarks/body.py): whole-array passes spent most of their time waiting for memory.
FK_BLOCK_FRAMES = 4096
RODRIGUES_BLOCK_FRAMES = 1024
# Up to this many frames FK runs level by level of the tree (a few small matmuls per depth) instead of
# the joint-by-joint frame-vectorised kernel, whose 46 einsum calls cost ~0.6 ms whatever the frame
# count: what a live view or an online smoother does for one frame at a time.
SMALL_FK_FRAMES = 16


def _rodrigues_cm(v: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Axis-angle (..., 3, N) -> rotation matrices (..., 3, 3, N), float64: R = I + a [v]x + b [v]x^2,
    a = sin(t)/t, b = (1 - cos t)/t^2, t = |v|, with [v]x^2 = v v^T - t^2 I. ``out``: where to write.

    One trigonometric call: with tau = tan(t/4) and d = 1 + tau^2, sin(t/2) = 2 tau/d and
    cos(t/2) = (1 - tau^2)/d, so with r = tau/(d t): b = 2 sin^2(t/2)/t^2 = 8 r^2 and
    a = 2 sin(t/2) cos(t/2)/t = 4 r (2/d - 1). Both are ratios of well-conditioned terms for every
    t > 0 (no 1 - cos t cancellation near zero, so no Taylor branch), and the identities hold for
    any t, beyond 2 pi included. numpy's tan is several times faster than its sin and cos. t = 0
    gives R = I whatever a and b are (they multiply v = 0), so t is only kept away from 0 / 0.
    """
    x, y, z = v[..., 0, :], v[..., 1, :], v[..., 2, :]
    m = np.empty(v.shape[:-2] + (3, 3, v.shape[-1])) if out is None else out
    t2 = np.einsum("...kn,...kn->...n", v, v)  # t^2, one pass
    t4 = np.sqrt(t2)
    t4[t2 == 0.0] = 1.0
    t4 *= 0.25  # t/4
    tau = np.tan(t4)
    d = np.multiply(tau, tau)
    d += 1.0
    q = np.multiply(d, t4, out=t4)
    np.divide(tau, q, out=q)  # q = tau / (d t/4) = 4 r
    b = np.multiply(q, q, out=t2)
    b *= 0.5  # b = 8 r^2
    a = np.divide(2.0, d, out=d)
    a -= 1.0
    a *= q  # a = 4 r (2/d - 1)
    bx = np.multiply(b, x, out=tau)  # the buffers of tau and q are free from here
    by = np.multiply(b, y, out=q)
    bz = np.multiply(b, z, out=b)
    u, w = np.empty_like(bx), np.empty_like(bx)
    np.multiply(bx, x, out=u)  # b x^2
    np.multiply(by, y, out=w)  # b y^2
    m00, m11, m22 = m[..., 0, 0, :], m[..., 1, 1, :], m[..., 2, 2, :]
    np.subtract(1.0, u, out=m11)
    np.subtract(m11, w, out=m22)  # 1 - b (x^2 + y^2)
    np.subtract(1.0, w, out=m00)
    np.multiply(bz, z, out=w)  # b z^2
    m00 -= w  # 1 - b (y^2 + z^2)
    m11 -= w  # 1 - b (x^2 + z^2)
    # off the diagonal: b v_i v_k -+ a v_s, [v]x having -z at (0, 1), +y at (0, 2), -x at (1, 2)
    for i, k, bv, vk, vs, sign in ((0, 1, bx, y, z, -1), (0, 2, bx, z, y, 1), (1, 2, by, z, x, -1)):
        np.multiply(bv, vk, out=u)
        np.multiply(a, vs, out=w)
        (np.add if sign > 0 else np.subtract)(u, w, out=m[..., i, k, :])
        (np.subtract if sign > 0 else np.add)(u, w, out=m[..., k, i, :])
    return m


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, (..., 3) -> (..., 3, 3); faster than scipy on millions of vectors."""
    v = np.asarray(rotvec, dtype=np.float64)
    flat = np.ascontiguousarray(v.reshape(-1, 3).T)  # (3, N)
    return np.moveaxis(_rodrigues_cm(flat), -1, 0).reshape(v.shape[:-1] + (3, 3))


def _pose_frames(pose: np.ndarray) -> tuple[tuple[int, ...], np.ndarray, str]:
    """A pose (see pose_to_matrices) -> (leading shape, per-frame array, form): (N, 24, 3) "axis_angle",
    (N, 24, 3, 3) "matrix" or (N, 24, 4) "quaternion"."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.ndim >= 3 and pose.shape[-3:] == (JOINT_COUNT, 3, 3):
        return pose.shape[:-3], pose.reshape(-1, JOINT_COUNT, 3, 3), "matrix"
    if pose.ndim >= 1 and pose.shape[-1] == 3 * JOINT_COUNT:
        return pose.shape[:-1], pose.reshape(-1, JOINT_COUNT, 3), "axis_angle"
    if pose.ndim >= 2 and pose.shape[-2:] == (JOINT_COUNT, 3):
        return pose.shape[:-2], pose.reshape(-1, JOINT_COUNT, 3), "axis_angle"
    if pose.ndim >= 2 and pose.shape[-2:] == (JOINT_COUNT, 4):
        return pose.shape[:-2], pose.reshape(-1, JOINT_COUNT, 4), "quaternion"
    raise UsageError(f"a pose is (..., 72), (..., 24, 3), (..., 24, 4) or (..., 24, 3, 3), not {pose.shape}")


def _local_blocks(frames: np.ndarray, form: str) -> Iterator[tuple[int, int, np.ndarray]]:
    """(start, stop, local rotations (24, 3, 3, stop - start)) per block of FK_BLOCK_FRAMES frames.
    The yielded array is reused by the next block."""
    count = frames.shape[0]
    block = np.empty((JOINT_COUNT, 3, 3, min(FK_BLOCK_FRAMES, max(count, 1))))
    comp = np.empty((3, JOINT_COUNT, block.shape[-1])) if form == "axis_angle" else None
    for c0 in range(0, count, FK_BLOCK_FRAMES):
        c1 = min(count, c0 + FK_BLOCK_FRAMES)
        local = block[..., : c1 - c0]
        if form == "matrix":
            np.copyto(local, frames[c0:c1].transpose(1, 2, 3, 0))
        elif form == "quaternion":
            from core.rotations import quat_to_matrix

            np.copyto(local, quat_to_matrix(frames[c0:c1]).transpose(1, 2, 3, 0))
        else:
            v = comp[:, :, : c1 - c0]
            np.copyto(v, frames[c0:c1].transpose(2, 1, 0))  # component-major (3, 24, n)
            for r0 in range(0, c1 - c0, RODRIGUES_BLOCK_FRAMES):
                r1 = min(c1 - c0, r0 + RODRIGUES_BLOCK_FRAMES)
                _rodrigues_cm(v[:, :, r0:r1].transpose(1, 0, 2), out=local[..., r0:r1])
        yield c0, c1, local


def pose_to_matrices(pose: np.ndarray) -> np.ndarray:
    """Local joint rotations as (..., 24, 3, 3) from (..., 72) axis-angle, (..., 24, 3) axis-angle,
    (..., 24, 4) quaternions (w, x, y, z) or (..., 24, 3, 3) matrices."""
    lead, frames, form = _pose_frames(pose)
    out = np.empty((frames.shape[0], JOINT_COUNT, 3, 3))
    for c0, c1, local in _local_blocks(frames, form):
        np.copyto(out[c0:c1], local.transpose(3, 0, 1, 2))
    return out.reshape(lead + (JOINT_COUNT, 3, 3))


# ---- forward kinematics, numpy ------------------------------------------------------------------
def fk_component_major(local: np.ndarray, offsets: np.ndarray, trans: np.ndarray | None = None,
                       parents: tuple[int, ...] = SMPL_PARENTS,
                       out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The FK kernel. local: (24, 3, 3, N) local rotations; offsets (24, 3); trans (N, 3) or None.

    Returns (global rotations (24, 3, 3, N), positions (24, 3, N)), written into ``out`` when given
    (views of larger arrays are fine). Joints run in tree order (parents before children in
    ``parents``).
    """
    n = local.shape[-1]
    rot, pos = (np.empty((JOINT_COUNT, 3, 3, n)), np.empty((JOINT_COUNT, 3, n))) if out is None else out
    offsets = np.asarray(offsets, dtype=np.float64)
    rot[0] = local[0]
    if trans is None:
        pos[0] = offsets[0][:, None]
    else:
        np.add(np.asarray(trans, np.float64).reshape(n, 3).T, offsets[0][:, None], out=pos[0])
    for j in range(1, JOINT_COUNT):
        p = parents[j]
        # G_j = G_p L_j and p_j = p_p + G_p offset_j; einsum's sum-of-products loops run along the
        # contiguous frame axis, faster here than separate multiplies and adds (measured)
        np.einsum("ikn,kln->iln", rot[p], local[j], out=rot[j])
        np.einsum("ikn,k->in", rot[p], offsets[j], out=pos[j])
        pos[j] += pos[p]
    return rot, pos


def tree_levels(parents: tuple[int, ...]) -> tuple[tuple[slice | np.ndarray, slice | np.ndarray], ...]:
    """(joints, their parents) per depth of the tree below the root, as slices where the numbers run on
    (SMPL numbers its joints level by level: eight levels, not 23 joints)."""
    depth = [0] * len(parents)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1

    def index(values: list[int]) -> slice | np.ndarray:
        contiguous = values == list(range(values[0], values[0] + len(values)))
        return slice(values[0], values[0] + len(values)) if contiguous else np.array(values)

    return tuple((index([j for j in range(len(parents)) if depth[j] == d]),
                  index([parents[j] for j in range(len(parents)) if depth[j] == d]))
                 for d in range(1, max(depth) + 1))


_LEVELS: dict[tuple[int, ...], tuple] = {}


def _small_fk(skeleton: Skeleton, local: np.ndarray, trans: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """FK of a few frames level by level: local (n, 24, 3, 3) -> (positions (n, 24, 3), global (n, 24, 3, 3))."""
    levels = _LEVELS.get(skeleton.parents) or _LEVELS.setdefault(skeleton.parents, tree_levels(skeleton.parents))
    by_joint = np.ascontiguousarray(local.transpose(1, 0, 2, 3))  # (24, n, 3, 3): a level is one slice
    glob = np.empty_like(by_joint)
    pos = np.empty(by_joint.shape[:2] + (3,))
    offsets = np.asarray(skeleton.offsets, np.float64)
    glob[0] = by_joint[0]
    pos[0] = offsets[0] if trans is None else trans + offsets[0]
    for joints, parents in levels:
        np.matmul(glob[parents], by_joint[joints], out=glob[joints])
        pos[joints] = pos[parents] + (glob[parents] @ offsets[joints][:, None, :, None])[..., 0]
    return pos.transpose(1, 0, 2), glob.transpose(1, 0, 2, 3)


def forward_kinematics(skeleton: Skeleton, pose: np.ndarray, trans: np.ndarray | None = None) -> FKResult:
    """Batched FK. pose: see pose_to_matrices, leading shape (...); trans: (..., 3) m or None (zero).

    Returns FKResult with positions (..., 24, 3) and global rotations (..., 24, 3, 3) (for a 1-D
    leading shape these are transposed views of the kernel's component-major arrays, not copies).
    Runs block by block (FK_BLOCK_FRAMES), Rodrigues fused in, so no full-length temporary is made.
    """
    lead, frames, form = _pose_frames(pose)
    count = frames.shape[0]
    if trans is not None:
        trans = np.asarray(trans, dtype=np.float64).reshape(count, 3)
    if 0 < count <= SMALL_FK_FRAMES and len(skeleton.parents) == JOINT_COUNT:
        local = frames if form == "matrix" else pose_to_matrices(frames)
        positions, rotations = _small_fk(skeleton, local, trans)
        return FKResult(positions.reshape(lead + (JOINT_COUNT, 3)), rotations.reshape(lead + (JOINT_COUNT, 3, 3)))
    rot = np.empty((JOINT_COUNT, 3, 3, count))
    pos = np.empty((JOINT_COUNT, 3, count))
    for c0, c1, local in _local_blocks(frames, form):
        fk_component_major(local, skeleton.offsets, None if trans is None else trans[c0:c1], skeleton.parents,
                           out=(rot[..., c0:c1], pos[..., c0:c1]))
    positions = pos.transpose(2, 0, 1).reshape(lead + (JOINT_COUNT, 3))
    rotations = rot.transpose(3, 0, 1, 2).reshape(lead + (JOINT_COUNT, 3, 3))
    return FKResult(positions, rotations)


def local_from_global(rotations: np.ndarray, parents: tuple[int, ...] = SMPL_PARENTS) -> np.ndarray:
    """Global rotations (..., 24, 3, 3) -> local ones: L_j = G_parent^T G_j, L_0 = G_0."""
    g = np.asarray(rotations, dtype=np.float64)
    local = np.empty_like(g)
    local[..., 0, :, :] = g[..., 0, :, :]
    idx = np.asarray(parents[1:])
    # L_j = G_p^T G_j, batched over joints 1..23 at once
    local[..., 1:, :, :] = np.einsum("...kji,...kjl->...kil", g[..., idx, :, :], g[..., 1:, :, :])
    return local


# ---- forward kinematics, torch ------------------------------------------------------------------
def axis_angle_to_matrix_torch(rotvec):
    """torch (..., 3) -> (..., 3, 3), differentiable everywhere (Taylor series near zero)."""
    import torch

    theta2 = (rotvec * rotvec).sum(-1)
    small = theta2 < _SMALL_ANGLE ** 2
    # clamp before sqrt so the branch torch.where discards never produces NaN gradients at zero
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2.where(~small, torch.ones_like(theta2)))
    x, y, z = rotvec.unbind(-1)
    one = torch.ones_like(x)
    rows = (
        one - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y,
        b * x * y + a * z, one - b * (x * x + z * z), b * y * z - a * x,
        b * x * z - a * y, b * y * z + a * x, one - b * (x * x + y * y),
    )
    return torch.stack(rows, -1).reshape(rotvec.shape[:-1] + (3, 3))


def forward_kinematics_torch(offsets, pose, trans=None):
    """Batched, differentiable FK in torch; dtype and device come from ``pose``.

    offsets: (24, 3) (a Skeleton's offsets, numpy or tensor); pose: (B..., 72) axis-angle or
    (B..., 24, 3, 3) rotation matrices; trans: (B..., 3) or None. Returns (positions (B..., 24, 3),
    global rotations (B..., 24, 3, 3)).
    """
    import torch

    if pose.shape[-1] == 3 * JOINT_COUNT:
        local = axis_angle_to_matrix_torch(pose.reshape(pose.shape[:-1] + (JOINT_COUNT, 3)))
    elif tuple(pose.shape[-3:]) == (JOINT_COUNT, 3, 3):
        local = pose
    else:
        raise UsageError(f"a torch pose is (..., 72) or (..., 24, 3, 3), not {tuple(pose.shape)}")
    off = torch.as_tensor(np.array(offsets) if not torch.is_tensor(offsets) else offsets,
                          dtype=local.dtype, device=local.device)
    rots = [local[..., 0, :, :]]
    root = off[0].expand(local.shape[:-3] + (3,))
    pos = [root if trans is None else trans + root]
    for j in range(1, JOINT_COUNT):
        p = SMPL_PARENTS[j]
        rots.append(rots[p] @ local[..., j, :, :])  # G_j = G_p L_j
        pos.append(pos[p] + torch.einsum("...ij,j->...i", rots[p], off[j]))  # p_j = p_p + G_p offset_j
    return torch.stack(pos, -2), torch.stack(rots, -3)


# ---- (a) default proportions from body height ------------------------------------------------------
# Segment lengths as fractions of standing height H: Winter, "Biomechanics and Motor Control of
# Human Movement" (4th ed. 2009), Figure 4.1, after Drillis & Contini (1966). Checked against an
# independent tabulation of that figure (dpfens/PyExPhys, pyexphys/anthropometry.py, which cites
# Winter 2009): every value below appears there with the meaning given here, and the figure's
# vertical values agree among themselves (shoulder 0.818 - elbow 0.630 = 0.188 ~ upper arm 0.186;
# elbow 0.630 - wrist 0.485 = 0.145 ~ forearm 0.146; wrist 0.485 - fingertip 0.377 = hand 0.108).
# One reading differs: that tabulation calls 0.174 H the distance between the nipples and gives
# the shoulder width as 0.259 H (0.129 H from the chest centre to the shoulder). 0.174 H stays the
# distance between the shoulder joints here: 0.259 H with the figure's arm lengths (0.440 H per arm)
# makes an arm span of 1.14 H, where adult arm spans are about one height (1.0-1.05 H, and the test
# of skeleton_from_height holds 0.9-1.1 H); 0.174 H gives 1.05 H, and the real MVN subject of
# shared/data/real has its shoulder joints 0.33 m apart, nearer 0.174 than 0.259 of a 1.7-1.8 m body.
WINTER = {
    "ankle_height": 0.039,  # floor to ankle joint
    "knee_height": 0.285,
    "hip_height": 0.530,  # greater trochanter height, taken as the hip joint height
    "shoulder_height": 0.818,
    "chin_height": 0.870,  # taken as the head joint (C1) height
    "hip_width": 0.191,  # across the trochanters
    "shoulder_joint_width": 0.174,  # between the shoulder joints (see above for the other reading)
    "upper_arm": 0.186,
    "forearm": 0.146,
    "hand": 0.108,  # wrist to fingertip
    "foot_length": 0.152,
}
# Placements the figure does not give, each with its reason:
HIP_JOINT_INSET = 0.5  # hip joint centres lie medial of the trochanters: half the half-width
HAND_JOINT_FRACTION = 0.5  # SMPL's hand joint sits at the knuckles, about mid-hand
HEEL_FRACTION = 0.2  # heel this far behind the ankle, in foot lengths
BALL_FRACTION = 0.55  # ball of the foot (SMPL foot joint) this far ahead of the ankle
TOE_FRACTION = 0.8  # toe tip ahead of the ankle; heel + toe = one foot length
# The trunk from hip height to the neck (C7/T1, at shoulder height) is split among the SMPL spine
# joints in the proportions of the MVN skeleton's vertebral joints L5S1, L1T12, T9T8, T1C7 (segment
# points of shared/data/real/xsens_upperbody_take.mvnx: 0.115, 0.178, 0.084, 0.120 m of 0.497 m);
# the collars sit at MVN's T4 level (0.067 of the 0.120 m above T9T8) and 0.17 of the shoulder
# half-width out from the midline (MVN 0.028 of 0.166 m).
SPINE_SPLIT = (0.231, 0.357, 0.169, 0.243)  # pelvis->spine1, ->spine2, ->spine3, ->neck
COLLAR_UP = 0.56  # of spine3->neck
COLLAR_OUT = 0.17  # of the shoulder half-width
MIN_HEIGHT_M, MAX_HEIGHT_M = 0.5, 2.8  # outside this the ratios describe no adult or child


def skeleton_from_height(height_m: float = 1.75) -> Skeleton:
    """A T-pose skeleton with Winter's proportions for a person ``height_m`` tall (offsets[0] = 0)."""
    h = float(height_m)
    if not MIN_HEIGHT_M <= h <= MAX_HEIGHT_M:
        raise UsageError(f"body height {height_m} m is outside {MIN_HEIGHT_M}-{MAX_HEIGHT_M} m")
    r = {k: v * h for k, v in WINTER.items()}
    # joint positions in the body frame (x left, y up, z forward), the pelvis at hip height
    y_hip = r["hip_height"]
    trunk = r["shoulder_height"] - y_hip
    spine = np.cumsum(SPINE_SPLIT) * trunk  # spine1, spine2, spine3, neck above the pelvis
    hip_x = r["hip_width"] / 2 * HIP_JOINT_INSET
    sh_x = r["shoulder_joint_width"] / 2
    y_collar = spine[2] + COLLAR_UP * (spine[3] - spine[2])
    elbow_x = sh_x + r["upper_arm"]
    wrist_x = elbow_x + r["forearm"]
    pos = {
        "pelvis": (0.0, 0.0, 0.0),
        "spine1": (0.0, spine[0], 0.0),
        "spine2": (0.0, spine[1], 0.0),
        "spine3": (0.0, spine[2], 0.0),
        "neck": (0.0, spine[3], 0.0),
        "head": (0.0, r["chin_height"] - y_hip, 0.0),
    }
    for side, s in (("left", 1.0), ("right", -1.0)):
        pos[f"{side}_hip"] = (s * hip_x, 0.0, 0.0)
        pos[f"{side}_knee"] = (s * hip_x, r["knee_height"] - y_hip, 0.0)
        pos[f"{side}_ankle"] = (s * hip_x, r["ankle_height"] - y_hip, 0.0)
        pos[f"{side}_foot"] = (s * hip_x, r["ankle_height"] / 2 - y_hip, BALL_FRACTION * r["foot_length"])
        pos[f"{side}_collar"] = (s * COLLAR_OUT * sh_x, y_collar, 0.0)
        pos[f"{side}_shoulder"] = (s * sh_x, y_collar, 0.0)
        pos[f"{side}_elbow"] = (s * elbow_x, y_collar, 0.0)
        pos[f"{side}_wrist"] = (s * wrist_x, y_collar, 0.0)
        pos[f"{side}_hand"] = (s * (wrist_x + HAND_JOINT_FRACTION * r["hand"]), y_collar, 0.0)
    joints = np.array([pos[name] for name in SMPL_JOINTS])
    sites = {"head_top": (JOINT_INDEX["head"], (0.0, h - r["chin_height"], 0.0))}
    for side, s in (("left", 1.0), ("right", -1.0)):
        ankle = JOINT_INDEX[f"{side}_ankle"]
        sites[f"{side}_heel"] = (ankle, (0.0, -r["ankle_height"], -HEEL_FRACTION * r["foot_length"]))
        sites[f"{side}_toe"] = (ankle, (0.0, -r["ankle_height"], TOE_FRACTION * r["foot_length"]))
        sites[f"{side}_fingertip"] = (JOINT_INDEX[f"{side}_wrist"], (s * r["hand"], 0.0, 0.0))
    return Skeleton(offsets_from_joints(joints), sites, source=f"height:{h:g}")


def offsets_from_joints(joints: np.ndarray, root_offset: bool = False) -> np.ndarray:
    """(24, 3) rest joint positions -> offsets (child minus parent); offsets[0] = joints[0] if root_offset."""
    joints = np.asarray(joints, dtype=np.float64)
    offsets = joints - joints[np.maximum(np.asarray(SMPL_PARENTS), 0)]
    offsets[0] = joints[0] if root_offset else 0.0
    return offsets


# ---- (b) the exact Xsens skeleton of an MVNX subject -------------------------------------------------
# MVN joint and point names that changed between MVNX versions: the name this module's tables use
# (MVNX version 4, MVN 2018 and later) -> the names older versions write for the same thing. This is
# the one alias table: skeleton_from_mvn_points, body.mvn's joint-angle signs and ingest.mvnx_motion
# (skeleton, joint angles, MVN-rig offsets) all read names through mvn_name. MVN names a joint's
# points after the joint, so one entry covers the joint label and its point on both segments.
# Version 3 (MVN Studio 4.x) calls the clavicle joints on T8 after C7 where version 4 says T4 (the
# same point: the T8 segment's sternoclavicular joint). Its hands have pTopOfHand, pPinky and
# pBallHand but no pHandPalm; that is no rename (the ball of the hand is another point), see
# skeleton_from_mvn_points for where the hand joint goes then.
MVN_NAME_ALIASES: dict[str, tuple[str, ...]] = {
    "jRightT4Shoulder": ("jRightC7Shoulder",),
    "jLeftT4Shoulder": ("jLeftC7Shoulder",),
}
_MVN_CURRENT_NAME = {old: new for new, olds in MVN_NAME_ALIASES.items() for old in olds}


def mvn_name(name: str) -> str:
    """The name this project uses for an MVN joint or point label, or for a "Segment/point" string,
    whichever MVNX version wrote it (MVN_NAME_ALIASES); names without an alias come back as they are."""
    segment, sep, label = name.rpartition("/")
    return segment + sep + _MVN_CURRENT_NAME.get(label, label)


def mvn_names_of(name: str) -> tuple[str, ...]:
    """Every name MVN has written for a joint or point label or "Segment/point" (this project's
    first, then the older ones), for error messages that say what was looked for."""
    segment, sep, label = mvn_name(name).rpartition("/")
    return tuple(segment + sep + n for n in (label, *MVN_NAME_ALIASES.get(label, ())))


# SMPL joint -> (MVN segments whose orientation drives the joint's rotation, "Segment/point" where
# the joint sits; names as MVNX version 4 writes them, older ones through MVN_NAME_ALIASES). The
# spine: SMPL has three joints where MVN has four lumbar/thoracic segments; L5 and L3 together make
# spine1 (their mean rotation), T12 is spine2, T8 spine3, so spine1-3 sit on the joints L5S1, L1T12
# and T9T8. Shoulders (MVN's clavicle segments) are SMPL's collars; the toes are SMPL's feet (the
# foot joint is the ball of the foot, jBallFoot). SMPL's hand joint has no MVN joint: it is the palm
# point of the MVN hand, driven by the hand segment (the wrist rotation); where a subject has no
# palm point (a live stream, MVNX version 3) skeleton_from_mvn_points places it by proportions.
MVN_TO_SMPL: dict[str, tuple[tuple[str, ...], str]] = {
    "pelvis": (("Pelvis",), "Pelvis/pHipOrigin"),
    "left_hip": (("LeftUpperLeg",), "Pelvis/jLeftHip"),
    "right_hip": (("RightUpperLeg",), "Pelvis/jRightHip"),
    "spine1": (("L5", "L3"), "Pelvis/jL5S1"),
    "left_knee": (("LeftLowerLeg",), "LeftUpperLeg/jLeftKnee"),
    "right_knee": (("RightLowerLeg",), "RightUpperLeg/jRightKnee"),
    "spine2": (("T12",), "L3/jL1T12"),
    "left_ankle": (("LeftFoot",), "LeftLowerLeg/jLeftAnkle"),
    "right_ankle": (("RightFoot",), "RightLowerLeg/jRightAnkle"),
    "spine3": (("T8",), "T12/jT9T8"),
    "left_foot": (("LeftToe",), "LeftFoot/jLeftBallFoot"),
    "right_foot": (("RightToe",), "RightFoot/jRightBallFoot"),
    "neck": (("Neck",), "T8/jT1C7"),
    "left_collar": (("LeftShoulder",), "T8/jLeftT4Shoulder"),
    "right_collar": (("RightShoulder",), "T8/jRightT4Shoulder"),
    "head": (("Head",), "Neck/jC1Head"),
    "left_shoulder": (("LeftUpperArm",), "LeftShoulder/jLeftShoulder"),
    "right_shoulder": (("RightUpperArm",), "RightShoulder/jRightShoulder"),
    "left_elbow": (("LeftForeArm",), "LeftUpperArm/jLeftElbow"),
    "right_elbow": (("RightForeArm",), "RightUpperArm/jRightElbow"),
    "left_wrist": (("LeftHand",), "LeftForeArm/jLeftWrist"),
    "right_wrist": (("RightHand",), "RightForeArm/jRightWrist"),
    "left_hand": (("LeftHand",), "LeftHand/pLeftHandPalm"),
    "right_hand": (("RightHand",), "RightHand/pRightHandPalm"),
}
# End sites: name -> (SMPL joint, "Segment/point")
MVN_END_SITES = {
    "head_top": ("head", "Head/pTopOfHead"),
    "left_heel": ("left_ankle", "LeftFoot/pLeftHeelFoot"),
    "right_heel": ("right_ankle", "RightFoot/pRightHeelFoot"),
    "left_toe": ("left_foot", "LeftToe/pLeftToe"),
    "right_toe": ("right_foot", "RightToe/pRightToe"),
    "left_fingertip": ("left_wrist", "LeftHand/pLeftTopOfHand"),
    "right_fingertip": ("right_wrist", "RightHand/pRightTopOfHand"),
}
MVN_TO_BODY = REST_TO_WORLD.T  # MVN segment frame (x fwd, y left, z up) -> SMPL body frame


def skeleton_from_mvn_points(points: Mapping[str, np.ndarray], where: str = "MVN subject") -> Skeleton:
    """The exact Xsens skeleton of an MVN subject, as SMPL offsets, from its segment points.

    points: {"Segment/point": (3,) m} at MVN's identity pose (every segment frame = world; MVN's
    frame, x forward, y left, z up), under any name an MVNX version writes (MVN_NAME_ALIASES; where
    a point comes under two names, this project's wins). The SMPL joints sit on the MVN joint points
    of MVN_TO_SMPL; offsets[0] = 0, so ``trans`` is the MVN Pelvis segment position. A joint point
    missing under every name is an InputError naming the joint and the names looked for.

    A subject without the palm points (one from a live stream, whose scale packets carry only the
    joint points, or an MVNX version 3 file, whose hands have pTopOfHand, pPinky and pBallHand but
    no palm) gets its SMPL hand joints from Winter's proportions instead: HAND_JOINT_FRACTION of a
    hand length (WINTER hand / forearm times the subject's own forearm) beyond the wrist, along the
    forearm. Version 3's ball of the hand is not taken for the hand joint, though it is the subject's
    own point: it is the heel of the hand, near the wrist, where SMPL's hand joint is mid-hand.
    Measured on the real take's subject (shared/data/real/xsens_upperbody_take.mvnx, which has both):
    pBallHand lies 37 mm from the wrist and 62 mm from pHandPalm; the proportions put the hand joint
    80.5 mm out along the forearm, 20 mm from pHandPalm (which sits 80.5 mm along the hand, 18 mm
    to its thumb side and 9 mm to its palm side).
    """
    named: dict[str, np.ndarray] = {}
    for name, value in points.items():  # this project's name first, an older one only where it is alone
        current = mvn_name(name)
        if current == name or current not in named:
            named[current] = value
    palms = {MVN_TO_SMPL[f"{side}_hand"][1] for side in ("left", "right")}
    needed = [(joint, point) for joint, (_, point) in MVN_TO_SMPL.items() if point not in palms]
    lacking = [f"{joint} ({' or '.join(mvn_names_of(point))})" for joint, point in needed if point not in named]
    if lacking:
        joint_s = "joint" if len(lacking) == 1 else "joints"
        raise InputError(f"{where}: the MVNX subject has no segment point for the SMPL {joint_s} {', '.join(lacking)}")
    joints = np.array([MVN_TO_BODY @ named[MVN_TO_SMPL[name][1]] if MVN_TO_SMPL[name][1] in named else np.zeros(3)
                       for name in SMPL_JOINTS])
    from_proportions = False
    for side in ("left", "right"):
        if MVN_TO_SMPL[f"{side}_hand"][1] in named:
            continue
        from_proportions = True
        wrist, elbow = joints[JOINT_INDEX[f"{side}_wrist"]], joints[JOINT_INDEX[f"{side}_elbow"]]
        hand = (wrist - elbow) * (WINTER["hand"] / WINTER["forearm"])  # one hand length along the forearm
        joints[JOINT_INDEX[f"{side}_hand"]] = wrist + HAND_JOINT_FRACTION * hand
    sites = {name: (JOINT_INDEX[joint], MVN_TO_BODY @ named[point] - joints[JOINT_INDEX[joint]])
             for name, (joint, point) in MVN_END_SITES.items() if point in named}
    note = " (hands from proportions)" if from_proportions else ""
    return Skeleton(offsets_from_joints(joints), sites, source=f"mvnx:{where}{note}")


def _mvn_segment_indices() -> tuple[np.ndarray, tuple[tuple[int, int], ...]]:
    """MVN_TO_SMPL as indices: each SMPL joint's first MVN segment, and (joint, segment) for the others."""
    seg_index = {name: i for i, name in enumerate(MVN_SEGMENTS)}
    primary = np.array([seg_index[MVN_TO_SMPL[name][0][0]] for name in SMPL_JOINTS])
    extra = tuple((j, seg_index[other]) for j, name in enumerate(SMPL_JOINTS) for other in MVN_TO_SMPL[name][0][1:])
    return primary, extra


def smpl_rotations_from_mvn(orientation: np.ndarray) -> np.ndarray:
    """MVN segment orientations (..., 23, 4) (w, x, y, z; MVN_SEGMENTS order, Z-up world) -> SMPL
    global rotations (..., 24, 3, 3) of the SMPL body frame, by MVN_TO_SMPL.

    G = R_segment REST_TO_WORLD: a body-frame vector is first mapped to MVN's segment axes, then
    rotated by the segment. Joints driven by two segments (spine1) take their normalised mean
    quaternion (the signs aligned first).
    """
    from core.rotations import quat_to_matrix

    q = np.asarray(orientation, dtype=np.float64)
    if q.shape[-2:] != (len(MVN_SEGMENTS), 4):
        raise UsageError(f"MVN orientations are (..., {len(MVN_SEGMENTS)}, 4), not {q.shape}")
    primary, extra = _mvn_segment_indices()
    total = q[..., primary, :].copy()
    first = total.copy()
    for joint, segment in extra:  # joints driven by more than one segment: a handful
        o = q[..., segment, :]
        sign = np.where(np.sum(o * first[..., joint, :], axis=-1, keepdims=True) < 0, -1.0, 1.0)
        total[..., joint, :] += sign * o
    total /= np.linalg.norm(total, axis=-1, keepdims=True)
    r = quat_to_matrix(total)
    return r @ REST_TO_WORLD  # G_j = R_segment M, M maps body-frame axes onto MVN segment axes

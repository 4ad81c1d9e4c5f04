"""A hierarchical rig with per-joint channels, as BVH (Biovision Hierarchy) holds one, and its FK.

The data model of a BVH take without its text (reading and writing it: ingest/bvh.py): joints
depth first with offsets, channels and End Sites, and F frames of raw channel values.

Rotation convention (Biovision's BVH notes, research.cs.wisc.edu/graphics/Courses/cs-838-1999/
Jeff/BVH.html: for channels "Zrotation Xrotation Yrotation" the matrix is built "vR = vYXZ" with
row vectors): written for column vectors, a joint's rotation is the product of its rotation
channels in file order, R = Rz(z) Rx(x) Ry(y), i.e. intrinsic rotations in file order (scipy's
upper-case sequence "ZXY"). MotionBuilder and Blender's importer read BVH the same way. A child's
point p maps into its parent as R p + t, with t = OFFSET + the joint's position channels.

Values stay as the file has them: degrees and the file's length unit (cm for MVN and CMU, often m
elsewhere) in the file's frame (usually Y up). Choosing metres or Z up is the caller's business:
``scale_bvh`` and ``convert_up_axis`` change a Bvh consistently.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from core.conventions import FRAME_TO_WORLD
from core.errors import UsageError
from core.rotations import (
    quat_from_euler,
    quat_to_euler,
    quat_to_matrix,
)

AXES = "XYZ"
POSITION_CHANNELS = {f"{a}position": i for i, a in enumerate(AXES)}  # channel name -> axis index
ROTATION_CHANNELS = {f"{a}rotation": i for i, a in enumerate(AXES)}
# A joint has at most the three position and three rotation channels (the BVH channel set).
MAX_CHANNELS_PER_JOINT = len(POSITION_CHANNELS) + len(ROTATION_CHANNELS)
# Up axes that convert_up_axis knows: the name of the frame in core.conventions.FRAME_TO_WORLD.
UP_AXIS_FRAMES = {"y": "YUP", "z": "ENU"}


@dataclass(frozen=True)
class BvhJoint:
    name: str
    parent: int  # index into Bvh.joints, -1 for a root
    offset: np.ndarray  # (3,) in file units, in the parent's frame
    channels: tuple[str, ...]  # exactly as in the file, e.g. ("Zrotation", "Xrotation", "Yrotation")
    end_site: np.ndarray | None = None  # (3,) End Site offset in this joint's frame, file units

    @property
    def rotation_order(self) -> str:
        """The rotation axes in file order, e.g. "ZXY" ("" for a joint without rotation channels)."""
        return "".join(c[0] for c in self.channels if c in ROTATION_CHANNELS)


@dataclass(frozen=True)
class BvhPose:
    """Forward kinematics of a Bvh, in the file's frame and units.

    rotations (F, J, 3, 3): joint frame -> file frame; positions (F, J, 3): joint origins;
    end_sites: joint index -> (F, 3) End Site positions.
    """

    rotations: np.ndarray
    positions: np.ndarray
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class Bvh:
    """A BVH take as the file holds it: joints depth first, motion (F, C) raw channel values."""

    joints: list[BvhJoint]
    frame_time_s: float
    motion: np.ndarray  # (F, C): degrees and file units, columns in channel declaration order

    def __post_init__(self) -> None:
        for i, j in enumerate(self.joints):
            if not -1 <= j.parent < i:
                raise UsageError(f"joint {j.name!r} (index {i}) has parent {j.parent}: parents come first")
            unknown = [c for c in j.channels if c not in POSITION_CHANNELS and c not in ROTATION_CHANNELS]
            if unknown or len(set(j.channels)) != len(j.channels):
                raise UsageError(f"joint {j.name!r} has invalid channels {j.channels}")
        motion = np.asarray(self.motion, dtype=np.float64)
        width = sum(len(j.channels) for j in self.joints)
        if motion.ndim != 2 or motion.shape[1] != width:
            raise UsageError(f"motion has shape {motion.shape}; the joints declare {width} channels")
        if not np.isfinite(self.frame_time_s) or self.frame_time_s <= 0:
            raise UsageError(f"frame time must be a positive number of seconds, not {self.frame_time_s}")
        object.__setattr__(self, "motion", motion)
        object.__setattr__(self, "frame_time_s", float(self.frame_time_s))  # a numpy scalar would print oddly

    @property
    def frame_count(self) -> int:
        return self.motion.shape[0]

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> np.ndarray:
        return np.array([j.parent for j in self.joints], dtype=np.int64)

    @property
    def offsets(self) -> np.ndarray:
        """(J, 3) joint offsets in file units."""
        return np.array([j.offset for j in self.joints], dtype=np.float64).reshape(-1, 3)

    def channel_slices(self) -> list[slice]:
        """Per joint, its columns of ``motion`` (joints' channels are contiguous, depth first)."""
        out, start = [], 0
        for j in self.joints:
            out.append(slice(start, start + len(j.channels)))
            start += len(j.channels)
        return out

    def local_quaternions(self) -> np.ndarray:
        """(F, J, 4) joint rotations relative to the parent, (w, x, y, z): channels composed in file order."""
        q = np.zeros((self.frame_count, len(self.joints), 4))
        q[..., 0] = 1.0
        # Joints that share a rotation order are converted in one batched call.
        groups: dict[str, tuple[list[int], list[list[int]]]] = {}
        for ji, (j, sl) in enumerate(zip(self.joints, self.channel_slices())):
            cols = [sl.start + k for k, c in enumerate(j.channels) if c in ROTATION_CHANNELS]
            if cols:
                idx, colsets = groups.setdefault(j.rotation_order, ([], []))
                idx.append(ji)
                colsets.append(cols)
        for order, (idx, colsets) in groups.items():
            angles = np.deg2rad(self.motion[:, np.array(colsets)])  # (F, n, k)
            # Fewer than three rotation channels: the missing axes follow as zero angles.
            missing = "".join(a for a in AXES if a not in order)
            angles = np.concatenate([angles, np.zeros(angles.shape[:2] + (len(missing),))], axis=-1)
            q[:, idx] = quat_from_euler(order + missing, angles)  # upper case: intrinsic, file order
        return q

    def positions(self) -> np.ndarray:
        """(F, J, 3) local translations in file units: OFFSET plus the position channels present."""
        t = np.broadcast_to(self.offsets, (self.frame_count, len(self.joints), 3)).copy()
        for ji, (j, sl) in enumerate(zip(self.joints, self.channel_slices())):
            for k, c in enumerate(j.channels):
                axis = POSITION_CHANNELS.get(c)
                if axis is not None:
                    t[:, ji, axis] += self.motion[:, sl.start + k]
        return t

    def global_transforms(self) -> BvhPose:
        """Forward kinematics: G_j = G_parent [R_j | t_j], in the file's frame and units."""
        local_r = quat_to_matrix(self.local_quaternions())  # (F, J, 3, 3)
        local_t = self.positions()
        rot = np.empty_like(local_r)
        pos = np.empty_like(local_t)
        for ji, j in enumerate(self.joints):
            if j.parent < 0:
                rot[:, ji], pos[:, ji] = local_r[:, ji], local_t[:, ji]
            else:
                p = j.parent
                rot[:, ji] = rot[:, p] @ local_r[:, ji]
                pos[:, ji] = pos[:, p] + np.einsum("fij,fj->fi", rot[:, p], local_t[:, ji])
        ends = {ji: pos[:, ji] + rot[:, ji] @ j.end_site
                for ji, j in enumerate(self.joints) if j.end_site is not None}
        return BvhPose(rotations=rot, positions=pos, end_sites=ends)

    @classmethod
    def from_local_rotations(
        cls,
        joints: Sequence[BvhJoint],
        frame_time_s: float,
        root_positions: np.ndarray,
        local_quaternions: np.ndarray,
        euler_orders: str | Sequence[str] = "ZXY",
        position_joints: Sequence[int] = (0,),
    ) -> Bvh:
        """A Bvh on ``joints`` (names, parents, offsets, end sites; their channels are replaced).

        root_positions: (F, 3) local translation (as ``positions()`` returns it: OFFSET + channel
        values) of the one position joint, or (F, P, 3) for P ``position_joints``. These joints get
        "Xposition Yposition Zposition" before their rotation channels. local_quaternions
        (F, J, 4), (w, x, y, z). euler_orders: one order for all joints ("ZXY" writes "Zrotation
        Xrotation Yrotation", R = Rz Rx Ry) or one per joint. Angles are unwrapped frame to frame,
        so a rotation passing 180 deg continues past it instead of jumping by 360.
        """
        joints = list(joints)
        q = np.asarray(local_quaternions, dtype=np.float64)
        n_frames = q.shape[0] if q.ndim == 3 else -1
        if q.ndim != 3 or q.shape[1:] != (len(joints), 4):
            raise UsageError(f"local_quaternions must be (F, {len(joints)}, 4), not {q.shape}")
        orders = [euler_orders] * len(joints) if isinstance(euler_orders, str) else list(euler_orders)
        if len(orders) != len(joints):
            raise UsageError(f"{len(orders)} Euler orders for {len(joints)} joints")
        for o in orders:
            if len(o) != 3 or set(o.upper()) != set(AXES):
                raise UsageError(f"Euler order {o!r} must name X, Y and Z once each (e.g. 'ZXY')")
        pos_joints = [int(p) for p in position_joints]
        if any(not 0 <= p < len(joints) for p in pos_joints) or len(set(pos_joints)) != len(pos_joints):
            raise UsageError(f"position_joints {position_joints} must be distinct joint indices")
        translations = np.asarray(root_positions, dtype=np.float64).reshape(n_frames, -1, 3)
        if translations.shape[1] != len(pos_joints):
            raise UsageError(f"root_positions holds {translations.shape[1]} joints' positions, "
                             f"position_joints names {len(pos_joints)}")

        norms = np.linalg.norm(q, axis=-1)
        if not (np.isfinite(q).all() and (norms > 0).all() and np.isfinite(translations).all()):
            raise UsageError("local_quaternions and root_positions must be finite, quaternions non-zero")
        q = q / norms[..., None]
        columns, new_joints = [], []
        for ji, (j, order) in enumerate(zip(joints, orders)):
            order = order.upper()
            channels: tuple[str, ...] = ()
            if ji in pos_joints:
                channels = tuple(POSITION_CHANNELS)
                columns.append(translations[:, pos_joints.index(ji)] - np.asarray(j.offset, dtype=np.float64))
            channels += tuple(f"{a}rotation" for a in order)
            euler = np.unwrap(quat_to_euler(order, q[:, ji]), axis=0)
            columns.append(np.rad2deg(euler))
            new_joints.append(replace(j, channels=channels))
        motion = np.concatenate(columns, axis=1) if columns else np.zeros((q.shape[0], 0))
        return cls(joints=new_joints, frame_time_s=float(frame_time_s), motion=motion)


# ---- units and frames --------------------------------------------------------------------------
def scale_bvh(bvh: Bvh, factor: float) -> Bvh:
    """Lengths times ``factor`` (offsets, End Sites, position channels); rotations unchanged.

    E.g. 0.01 turns an MVN / CMU file in cm into metres.
    """
    if not np.isfinite(factor) or factor <= 0:
        raise UsageError(f"scale factor must be a positive number, not {factor}")
    joints = [replace(j, offset=np.asarray(j.offset, dtype=np.float64) * factor,
                      end_site=None if j.end_site is None else np.asarray(j.end_site, dtype=np.float64) * factor)
              for j in bvh.joints]
    motion = bvh.motion.copy()
    for j, sl in zip(bvh.joints, bvh.channel_slices()):
        for k, c in enumerate(j.channels):
            if c in POSITION_CHANNELS:
                motion[:, sl.start + k] *= factor
    return Bvh(joints=joints, frame_time_s=bvh.frame_time_s, motion=motion)


def _up_frame(up: str) -> np.ndarray:
    key = UP_AXIS_FRAMES.get(str(up).lower())
    if key is None:
        raise UsageError(f"up axis {up!r} is not one of {sorted(UP_AXIS_FRAMES)}")
    return FRAME_TO_WORLD[key]


def convert_up_axis(bvh: Bvh, from_up: str, to_up: str) -> Bvh:
    """The same take in another up-axis convention ("y" or "z"), lossless.

    With M mapping from_up coordinates into to_up coordinates (from core.conventions), offsets and
    positions become M v and every joint rotation M R M^T. M is a proper signed permutation, and
    M Ra(t) M^T = Rb(+-t) for the axis b = M a, so each channel is renamed to its new axis (its
    value negated where M flips the axis) and keeps its place: the rotation order is preserved
    exactly. A Y-up "Yrotation Xrotation Zrotation" joint becomes "Zrotation Yrotation Xrotation"
    in Z up. Position channels are then listed in X, Y, Z order in their own slots.
    """
    m = _up_frame(to_up).T @ _up_frame(from_up)
    new_axis = np.argmax(np.abs(m), axis=0)  # new_axis[a]: where old axis a goes
    sign = m[new_axis, np.arange(3)]
    joints, motion = [], bvh.motion.copy()
    for j, sl in zip(bvh.joints, bvh.channel_slices()):
        names = []
        for k, c in enumerate(j.channels):
            kind = "position" if c in POSITION_CHANNELS else "rotation"
            a = POSITION_CHANNELS.get(c, ROTATION_CHANNELS.get(c))
            names.append(f"{AXES[new_axis[a]]}{kind}")
            motion[:, sl.start + k] = bvh.motion[:, sl.start + k] * sign[a]
        # Translations commute: list the position channels in X, Y, Z order within their own slots.
        slots = [k for k, c in enumerate(names) if c in POSITION_CHANNELS]
        ranked = sorted(slots, key=lambda k: POSITION_CHANNELS[names[k]])
        names_sorted = list(names)
        source = motion[:, sl].copy()
        for dst, src in zip(slots, ranked):
            names_sorted[dst] = names[src]
            motion[:, sl.start + dst] = source[:, src]
        joints.append(replace(j, channels=tuple(names_sorted),
                              offset=m @ np.asarray(j.offset, dtype=np.float64),
                              end_site=None if j.end_site is None else m @ np.asarray(j.end_site, dtype=np.float64)))
    return Bvh(joints=joints, frame_time_s=bvh.frame_time_s, motion=motion)

"""A Motion as CSV: one header row, then one row per frame.

Columns: ``time`` (s from the first frame), then per SMPL joint (core.conventions.SMPL_JOINTS
order) ``<joint>_x, <joint>_y, <joint>_z`` (world position, metres, Z up) and ``<joint>_qw,
<joint>_qx, <joint>_qy, <joint>_qz`` (the joint's global rotation, body frame -> world, as a unit
quaternion w, x, y, z with w >= 0). Comma separated, "." decimals, LF line ends; spreadsheet and
pandas defaults read it. Global rather than local rotations: a row then describes each joint on
its own, without the tree.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from body.motion import Motion
from body.skeleton import Skeleton, forward_kinematics
from core.conventions import SMPL_JOINTS
from core.files import atomic_output
from core.rotations import matrix_to_quat, quat_canonical

POSITION_AXES = ("x", "y", "z")
QUATERNION_FIELDS = ("qw", "qx", "qy", "qz")
CSV_PRECISION = 9  # decimals: below a nanometre and 1e-9 of a unit quaternion


def csv_header() -> list[str]:
    names = ["time"]
    for joint in SMPL_JOINTS:
        names += [f"{joint}_{a}" for a in POSITION_AXES] + [f"{joint}_{q}" for q in QUATERNION_FIELDS]
    return names


def motion_table(motion: Motion) -> np.ndarray:
    """(T, 1 + 24 * 7) the CSV's values: time, then per joint position (3) and global quaternion (4)."""
    # global rotations depend on the pose only, so any skeleton gives them
    rotations = forward_kinematics(Skeleton(np.zeros((24, 3))), motion.smpl_poses).rotations
    q = quat_canonical(matrix_to_quat(rotations))  # (T, 24, 4)
    per_joint = np.concatenate([motion.joints, q], axis=-1).reshape(motion.frame_count, -1)
    return np.column_stack([motion.time - motion.time[0], per_joint])


def write_motion_csv(motion: Motion, path: str | Path) -> int:
    """Write the CSV atomically (a temporary file beside ``path``, then a rename); returns the row count."""
    table = motion_table(motion)
    with atomic_output(path) as out:
        out.write(",".join(csv_header()) + "\n")
        np.savetxt(out, table, fmt=f"%.{CSV_PRECISION}f", delimiter=",")
    return int(table.shape[0])

"""Error measures between body sequences on the SMPL skeleton: position and angle errors, foot
skating, jitter. Used by the fuse report and by benchmarks/fusion.py.

Shapes: joints (T, 24, 3) m in one world frame; poses (T, 72) axis-angle local rotations (SMPL's
layout, body/skeleton.py) or the same as (T, 24, 3, 3) rotation matrices; contacts (T, 4) bool in core.conventions.FOOT_CONTACTS order, where a
heel is the ankle joint and a toe the foot joint (body.contacts.contact_points); time (T,) s,
strictly increasing. Results are plain floats in the unit the name says (cm, deg, m/s^3).

Bad input: mismatched shapes or lengths raise UsageError (a caller's mistake); non-finite values,
and a ``valid`` mask with no frame left, raise InputError. A skating measure over a sequence with no
contact frame has nothing to measure and returns nan (documented fallback, not an error).
"""
from __future__ import annotations

import numpy as np

from body import so3
from body.contacts import contact_points
from core.conventions import CM, DEG
from core.errors import InputError, UsageError

JOINTS = 24
POSE_DIM = 3 * JOINTS


# ---- input checks -------------------------------------------------------------------------------
def _joints(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (JOINTS, 3):
        raise UsageError(f"{name} must be (T, {JOINTS}, 3) joint positions, not {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} has a non-finite value at frame {int(np.argwhere(~np.isfinite(a))[0][0])}")
    return a


def _poses(a, name: str) -> np.ndarray:
    """-> (T, 24, 3, 3) local rotation matrices."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 4 and a.shape[1:] == (JOINTS, 3, 3):
        if not np.all(np.isfinite(a)):
            raise InputError(f"{name} has a non-finite value at frame {int(np.argwhere(~np.isfinite(a))[0][0])}")
        return a
    if a.ndim == 3 and a.shape[1:] == (JOINTS, 3):
        a = a.reshape(a.shape[0], POSE_DIM)
    if a.ndim != 2 or a.shape[1] != POSE_DIM:
        raise UsageError(f"{name} must be (T, {POSE_DIM}) axis-angle poses or (T, {JOINTS}, 3, 3) matrices, "
                         f"not {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} has a non-finite value at frame {int(np.argwhere(~np.isfinite(a))[0][0])}")
    return so3.from_component_major(so3.so3_exp(np.ascontiguousarray(a.reshape(-1, 3).T))).reshape(
        a.shape[0], JOINTS, 3, 3)


def _time(time, frames: int) -> np.ndarray:
    t = np.asarray(time, dtype=np.float64)
    if t.shape != (frames,):
        raise UsageError(f"time must be ({frames},), not {t.shape}")
    if not np.all(np.isfinite(t)):
        raise InputError("time has a non-finite value")
    if frames > 1 and not np.all(np.diff(t) > 0):
        raise InputError(f"time does not increase at frame {int(np.argmax(np.diff(t) <= 0)) + 1}")
    return t


def _valid(valid, frames: int) -> np.ndarray:
    if valid is None:
        mask = np.ones(frames, bool)
    else:
        mask = np.asarray(valid)
        if mask.shape != (frames,) or mask.dtype.kind not in "biu":
            raise UsageError(f"valid must be ({frames},) bool, not {mask.shape} {mask.dtype}")
        mask = mask.astype(bool)
    if not mask.any():
        raise InputError("no valid frame to measure (empty sequence or every frame marked invalid)")
    return mask


def _same_length(a: np.ndarray, b: np.ndarray, what: str) -> None:
    if a.shape != b.shape:
        raise UsageError(f"{what} differ in shape: {a.shape} and {b.shape}")


# ---- position and angle errors ------------------------------------------------------------------
def mpjpe_cm(joints_a, joints_b, valid=None) -> float:
    """Mean per-joint position error, cm: the mean over valid frames and all 24 joints of |a - b|."""
    a, b = _joints(joints_a, "joints_a"), _joints(joints_b, "joints_b")
    _same_length(a, b, "the two joint sequences")
    mask = _valid(valid, a.shape[0])
    return float(np.linalg.norm(a[mask] - b[mask], axis=-1).mean() / CM)


def joint_angle_errors_rad(poses_a, poses_b) -> np.ndarray:
    """(T, 24) geodesic angle (rad) between the local rotations of two (T, 72) pose sequences."""
    a, b = _poses(poses_a, "poses_a"), _poses(poses_b, "poses_b")
    _same_length(a, b, "the two pose sequences")
    out = np.empty((a.shape[0], JOINTS))
    for i in range(0, a.shape[0], so3.CHUNK_FRAMES):
        j = min(i + so3.CHUNK_FRAMES, a.shape[0])
        rel = so3.tmatmul(so3.to_component_major(a[i:j]), so3.to_component_major(b[i:j]))  # (24, 3, 3, n)
        out[i:j] = np.linalg.norm(so3.so3_log(rel), axis=-2).T
    return out


def joint_angle_error_deg(poses_a, poses_b, valid=None, joints=None) -> float:
    """Mean geodesic angle between local joint rotations, deg, over valid frames and ``joints``
    (default 1..23: the root's rotation is the body's placement in the world, not a joint angle)."""
    err = joint_angle_errors_rad(poses_a, poses_b)
    mask = _valid(valid, err.shape[0])
    cols = np.arange(1, JOINTS) if joints is None else np.asarray(joints, dtype=int).reshape(-1)
    if cols.size == 0 or cols.min() < 0 or cols.max() >= JOINTS:
        raise UsageError(f"joints must be indices within 0..{JOINTS - 1}, not {joints}")
    return float(err[mask][:, cols].mean() / DEG)


def deviation(joints_a, joints_b, poses_a, poses_b, valid=None) -> dict:
    """{"position_cm": MPJPE, "angle_deg": joint angle error (joints 1..23)} of one sequence from another."""
    return {"position_cm": mpjpe_cm(joints_a, joints_b, valid),
            "angle_deg": joint_angle_error_deg(poses_a, poses_b, valid)}


# ---- contacts and foot skating ------------------------------------------------------------------
def contact_runs(flags) -> list[tuple[int, int]]:
    """(T,) bool -> [(start, stop)] of every run of consecutive True frames, stop exclusive."""
    f = np.asarray(flags)
    if f.ndim != 1:
        raise UsageError(f"contact flags must be (T,), not {f.shape}")
    f = f.astype(bool)
    edges = np.diff(np.concatenate(([False], f, [False])).astype(np.int8))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(a), int(b)) for a, b in zip(starts, stops)]


def _contacts(contacts, frames: int) -> np.ndarray:
    c = np.asarray(contacts)
    if c.shape != (frames, 4) or c.dtype.kind not in "biu":
        raise UsageError(f"contacts must be ({frames}, 4) bool, not {c.shape} {c.dtype}")
    return c.astype(bool)


def _run_labels(flags: np.ndarray) -> np.ndarray:
    """(T,) bool -> (T,) int: the index of each True frame's contact run, -1 off contact."""
    start = flags & ~np.concatenate(([False], flags[:-1]))
    return np.where(flags, np.cumsum(start) - 1, -1)


def foot_skating_cm(joints, contacts, time=None) -> float:
    """Mean 3-D distance, cm, of each planted foot point from the mean position of its contact run,
    over every contact frame of the four points (heel = ankle joint, toe = foot joint).

    This is the residual that Eq. 2 of the COUCH paper drives to zero. ``time`` is only checked (the
    distance does not depend on it; it is accepted so that both skating measures take the same
    arguments). nan where no point is ever in contact.
    """
    j = _joints(joints, "joints")
    c = _contacts(contacts, j.shape[0])
    if time is not None:
        _time(time, j.shape[0])
    points = contact_points(j)
    total, count = 0.0, 0
    for k in range(4):
        labels = _run_labels(c[:, k])
        on = labels >= 0
        if not on.any():
            continue
        p, lab = points[on, k], labels[on]
        runs = int(lab.max()) + 1
        sizes = np.bincount(lab, minlength=runs)[:, None]
        means = np.stack([np.bincount(lab, weights=p[:, d], minlength=runs) for d in range(3)], axis=1) / sizes
        total += float(np.linalg.norm(p - means[lab], axis=1).sum())
        count += int(on.sum())
    return total / count / CM if count else float("nan")


def foot_slide_speed_cm_s(joints, contacts, time) -> float:
    """Mean horizontal speed, cm/s, of planted foot points: over every pair of consecutive frames
    that lie in the same contact run of a point, |horizontal displacement| / dt. nan where no run
    spans two frames."""
    j = _joints(joints, "joints")
    c = _contacts(contacts, j.shape[0])
    t = _time(time, j.shape[0])
    points = contact_points(j)
    both = c[1:] & c[:-1]  # (T-1, 4): the step from frame i to i+1 stays inside one run
    if not both.any():
        return float("nan")
    step = np.linalg.norm(np.diff(points[..., :2], axis=0), axis=-1) / np.diff(t)[:, None]
    return float(step[both].mean() / CM)


# ---- jitter ---------------------------------------------------------------------------------------
def jerk(joints, time) -> np.ndarray:
    """(T-3, 24, 3) third time derivative of joint positions, m/s^3, by third divided differences:
    6 f[t_i, .., t_i+3] is exact for a cubic on any (also non-uniform) grid."""
    j = _joints(joints, "joints")
    t = _time(time, j.shape[0])
    if j.shape[0] < 4:
        raise InputError(f"jerk needs at least 4 frames, not {j.shape[0]}")
    d = j
    for order in (1, 2, 3):
        span = (t[order:] - t[:-order])[:, None, None]
        d = (d[1:] - d[:-1]) / span
    return 6.0 * d


def mean_jerk(joints, time) -> float:
    """Mean |jerk| over frames and joints, m/s^3: the jitter measure (a smooth motion has little)."""
    return float(np.linalg.norm(jerk(joints, time), axis=-1).mean())


def jitter_ratio(joints, truth_joints, time) -> float:
    """mean_jerk(joints) / mean_jerk(truth_joints), both on ``time``: 1 is as smooth as the truth."""
    a, b = _joints(joints, "joints"), _joints(truth_joints, "truth_joints")
    _same_length(a, b, "the joint sequence and the truth")
    reference = mean_jerk(b, time)
    if reference <= 0.0:
        raise InputError("the truth has no jerk at all (a still or linear motion): the ratio is undefined")
    return mean_jerk(a, time) / reference

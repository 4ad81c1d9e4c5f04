"""The chair: one robust pose for the session from its per-frame fitted poses, and its contacts.

The chair is static during a capture session (COUCH supplementary 1.2: the fitted 6-D pose is
averaged over the session), so the per-frame fits are noisy observations of one pose, a few of
them badly wrong (occlusion, a mis-placed keypoint). A pose maps mesh coordinates into the scene:
x_scene = rotation @ x_mesh + translation, metres, the scene (Kinect) frame. The per-frame poses
are body.fits.ChairPoses (read by ingest.chairs, which also samples the mesh surface).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from body.fits import ChairPoses
from body.skeleton import JOINT_COUNT, JOINT_INDEX, axis_angle_to_matrix
from core.errors import InputError, UsageError
from core.rotations import (
    matrix_to_quat,
    quat_to_axis_angle,
    quat_to_euler,
)

# Inliers of the averaged pose: within INLIER_MEDIANS median residuals (a chi-3 residual's 99th
# percentile is 2.2 medians), but never stricter than the floors (noise-free fits have median 0).
INLIER_MEDIANS = 2.5
INLIER_FLOOR_DEG = 0.5
INLIER_FLOOR_M = 0.005
WEISZFELD_ITERATIONS = 100
WEISZFELD_TOLERANCE = 1e-12  # rad or m: a step below this ends the iteration

# Joints that touch a chair: the pelvis and hip joints (the seat), the spine (the backrest: spine1
# lumbar, spine2 and spine3 thoracic), the elbows and forearm ends (armrests), the wrists and hands
# (armrests, seat edge when sitting down or standing up). Knees and feet rest on the floor, not the chair.
CHAIR_CONTACT_JOINTS = tuple(JOINT_INDEX[name] for name in (
    "pelvis", "left_hip", "right_hip", "spine1", "spine2", "spine3",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
))
# SMPL joints lie inside the body, so a joint "touches" the chair when the chair surface is within
# about the flesh between the joint and the skin: seated, the pelvis and hip joints sit ~8-10 cm
# above the seat (the hip joint centres above the compressed buttock tissue), the spine joints
# ~6-10 cm in front of the skin of the back, the elbow ~3-5 cm and the wrist and hand joints ~2-4 cm
# inside the skin. 10 cm covers the seat and backrest; for the arms it also accepts a hand hovering
# a few cm above the armrest (pass a (24,) array for per-joint thresholds).
CHAIR_CONTACT_THRESHOLD_M = 0.10


# ---- the session's pose ---------------------------------------------------------------------------
def _log_relative(base: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """(3, 3), (F, 3, 3) -> (F, 3) rotation vectors of base^T R_i (the tangent space at base)."""
    return quat_to_axis_angle(matrix_to_quat(np.einsum("ji,fjk->fik", base, rotations)))


def rotation_median(rotations: np.ndarray) -> np.ndarray:
    """Geodesic L1 median of (F, 3, 3) rotations (body.so3.rotation_median)."""
    from body import so3

    return so3.rotation_median(np.ascontiguousarray(np.moveaxis(rotations, 0, -1)), WEISZFELD_ITERATIONS,
                               WEISZFELD_TOLERANCE)


def _rotation_mean(rotations: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Karcher (geodesic L2) mean by Gauss-Newton steps in the tangent space."""
    s = start
    for _ in range(WEISZFELD_ITERATIONS):
        step = _log_relative(s, rotations).mean(axis=0)
        s = s @ axis_angle_to_matrix(step)
        if np.linalg.norm(step) < WEISZFELD_TOLERANCE:
            break
    return s


def _point_median(points: np.ndarray) -> np.ndarray:
    """Geometric median (Weiszfeld) of (F, 3) points, started at the coordinate-wise median."""
    m = np.median(points, axis=0)
    for _ in range(WEISZFELD_ITERATIONS):
        w = 1.0 / np.maximum(np.linalg.norm(points - m, axis=1), 1e-12)
        new = (points * w[:, None]).sum(axis=0) / w.sum()
        if np.linalg.norm(new - m) < WEISZFELD_TOLERANCE:
            return new
        m = new
    return m


@dataclass(frozen=True)
class ChairPose:
    """One chair pose for the session (mesh -> scene) and how each frame's fit departs from it.

    rotation_residual_deg / translation_residual_m (F,): per frame, NaN for invalid frames; inlier
    (F,): the frames the final pose averages.
    """

    rotation: np.ndarray
    translation: np.ndarray
    rotation_residual_deg: np.ndarray
    translation_residual_m: np.ndarray
    inlier: np.ndarray

    def apply(self, mesh_points: np.ndarray) -> np.ndarray:
        """(..., 3) mesh points -> scene."""
        return np.asarray(mesh_points, dtype=np.float64) @ self.rotation.T + self.translation

    def to_json(self) -> dict:
        def stats(values: np.ndarray) -> dict:
            v = values[np.isfinite(values)]
            return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}

        yaw, pitch, roll = np.degrees(quat_to_euler("ZYX", matrix_to_quat(self.rotation)))
        return {
            "rotation": self.rotation.tolist(),
            "quaternion_wxyz": matrix_to_quat(self.rotation).tolist(),
            "yaw_deg": float(yaw), "pitch_deg": float(pitch), "roll_deg": float(roll),
            "translation_m": self.translation.tolist(),
            "rotation_residual_deg": stats(self.rotation_residual_deg),
            "translation_residual_m": stats(self.translation_residual_m),
            "frames": int(np.isfinite(self.rotation_residual_deg).sum()),
            "inliers": int(self.inlier.sum()),
        }


def average_chair_pose(poses: ChairPoses) -> ChairPose:
    """The session's chair pose from the valid per-frame fits, robust to a minority of bad fits.

    Rotation: the geodesic L1 median (Weiszfeld on SO(3) from the chordal mean); translation: the
    geometric median. Both are then refined to the mean (Karcher mean for the rotation) over the
    inlier frames, those within INLIER_MEDIANS median residuals in both rotation and translation:
    a median alone keeps part of an outlier share's pull (20% bad fits on one side move a median by
    ~0.3 noise sigma), the inlier mean does not and averages the noise more efficiently.
    InputError when no frame is valid.
    """
    valid = np.asarray(poses.valid, dtype=bool)
    if not valid.any():
        raise InputError("chair poses: no valid frame to average")
    rot, trans = poses.rotation[valid], poses.translation[valid]
    r0, t0 = rotation_median(rot), _point_median(trans)
    rot_res = np.degrees(np.linalg.norm(_log_relative(r0, rot), axis=1))
    trans_res = np.linalg.norm(trans - t0, axis=1)
    inside = (rot_res <= max(INLIER_MEDIANS * np.median(rot_res), INLIER_FLOOR_DEG)) \
        & (trans_res <= max(INLIER_MEDIANS * np.median(trans_res), INLIER_FLOOR_M))
    if inside.any():
        r0, t0 = _rotation_mean(rot[inside], r0), trans[inside].mean(axis=0)
    f = poses.frame_count
    rotation_residual = np.full(f, np.nan)
    translation_residual = np.full(f, np.nan)
    rotation_residual[valid] = np.degrees(np.linalg.norm(_log_relative(r0, rot), axis=1))
    translation_residual[valid] = np.linalg.norm(trans - t0, axis=1)
    inlier = np.zeros(f, bool)
    inlier[valid] = inside
    return ChairPose(r0, t0, rotation_residual, translation_residual, inlier)


# ---- the mesh and contacts ------------------------------------------------------------------------
class ChairSurface:
    """Chair surface points (P, 3) in the scene frame (m) with their search tree, built once: chair_contacts
    for a whole take, or contacts() frame after frame (the live preview) without a tree per call."""

    def __init__(self, chair_points_scene: np.ndarray):
        pts = np.asarray(chair_points_scene, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0 or not np.all(np.isfinite(pts)):
            raise InputError(f"chair contacts: the chair points must be a non-empty finite (P, 3) array, not {pts.shape}")
        self.points = pts
        self.tree = cKDTree(pts)

    def contacts(self, joints: np.ndarray, *, threshold_m: float | np.ndarray = CHAIR_CONTACT_THRESHOLD_M,
                 joints_considered=CHAIR_CONTACT_JOINTS) -> np.ndarray:
        """(T, 24, 3) joint positions (scene frame, m) -> (T, 24) bool, as chair_contacts."""
        j = np.asarray(joints, dtype=np.float64)
        if j.ndim != 3 or j.shape[1:] != (JOINT_COUNT, 3):
            raise InputError(f"chair contacts: joints must be (T, {JOINT_COUNT}, 3), not {j.shape}")
        limit = np.broadcast_to(np.asarray(threshold_m, dtype=np.float64), (JOINT_COUNT,))
        if not np.all(np.isfinite(limit)) or np.any(limit < 0):
            raise UsageError(f"chair contact thresholds must be non-negative metres, not {threshold_m}")
        chosen = np.array(sorted({int(i) for i in joints_considered}), dtype=int)
        if chosen.size and (chosen.min() < 0 or chosen.max() >= JOINT_COUNT):
            raise UsageError(f"chair contact joints must be SMPL joint indices 0..{JOINT_COUNT - 1}")
        out = np.zeros(j.shape[:2], bool)
        if chosen.size == 0 or j.shape[0] == 0:
            return out
        query = j[:, chosen].reshape(-1, 3)
        finite = np.all(np.isfinite(query), axis=1)
        dist = np.full(query.shape[0], np.inf)
        dist[finite], _ = self.tree.query(query[finite], distance_upper_bound=float(limit[chosen].max()) + 1e-12)
        out[:, chosen] = dist.reshape(j.shape[0], chosen.size) <= limit[chosen]
        return out


def chair_contacts(joints: np.ndarray, chair_points_scene: np.ndarray, *,
                   threshold_m: float | np.ndarray = CHAIR_CONTACT_THRESHOLD_M,
                   joints_considered=CHAIR_CONTACT_JOINTS) -> np.ndarray:
    """(T, 24, 3) joint positions and (P, 3) chair surface points, both in the scene frame (m)
    -> (T, 24) bool: the joint is one of ``joints_considered`` and a chair point lies within
    threshold_m of it (scalar, or (24,) per joint; see CHAIR_CONTACT_THRESHOLD_M for the number).
    Non-finite joints are never in contact."""
    return ChairSurface(chair_points_scene).contacts(joints, threshold_m=threshold_m, joints_considered=joints_considered)

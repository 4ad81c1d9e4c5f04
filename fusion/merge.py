"""Merging the inertial poses with the Kinect fits into the observation the smoother fits (fusion.solve).

Per joint and frame the merged observation takes
- the local rotations from the inertial poses (smooth, right up to calibration errors);
- the global placement (where the body is, which way it faces) from the Kinect fits, as position
  targets on the torso joints, after the inertial world has been mapped into the scene (fusion.align);
- for the body parts in contact with the chair, the Kinect fits' joint positions with a higher weight
  (the fits see the contact; the inertial system does not know the chair exists);
- across gaps in either input, the other one: a Kinect gap keeps the inertial placement (drift
  corrected), an inertial gap takes the Kinect rotations; a gap in both interpolates.

Every frame's provenance is one of PROVENANCE_NAMES.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.conventions import SMPL_JOINTS

PROVENANCE_NAMES = ("fused", "inertial_only", "kinect_only", "interpolated")
FUSED, INERTIAL_ONLY, KINECT_ONLY, INTERPOLATED = range(4)
JOINT = {name: i for i, name in enumerate(SMPL_JOINTS)}
# The Kinect fits place the body through these joints: the rigid torso, which fits track best.
PLACEMENT_JOINTS = tuple(JOINT[n] for n in ("pelvis", "left_hip", "right_hip", "spine1", "spine2", "spine3",
                                            "neck", "left_collar", "right_collar"))


@dataclass(frozen=True)
class MergeWeights:
    """Relative confidences (multiplied by fusion.solve.SmoothingWeights' scales).

    placement: Kinect torso joints, every valid frame. limbs: the other Kinect joints (weak: fits
    jitter most at the limbs, the inertial rotations carry them). inertial_placement: the inertial pelvis
    (mapped into the scene, drift corrected) on every frame: through a Kinect gap it is the only thing
    that says where the body went. chair_contact: joints the chair
    touches. inertial_gap_kinect_rotation: Kinect local rotations where the inertial frame is missing.
    inertial_gap_rotation: the interpolated inertial rotations there (weak)."""

    placement: float = 1.0
    inertial_placement: float = 0.5
    limbs: float = 0.05
    chair_contact: float = 10.0
    inertial_gap_kinect_rotation: float = 1.0
    inertial_gap_rotation: float = 0.05

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Merged:
    """The merged observation on the output grid (T frames): see fusion.solve.Problem for the arrays."""

    rotations: np.ndarray  # (T, 24, 3, 3)
    rotation_weight: np.ndarray  # (T, 24)
    positions: np.ndarray  # (T, 24, 3), NaN where no Kinect frame
    position_weight: np.ndarray  # (T, 24)
    provenance: np.ndarray  # (T,) int8 into PROVENANCE_NAMES

    def counts(self) -> dict:
        return {name: int((self.provenance == i).sum()) for i, name in enumerate(PROVENANCE_NAMES)}


# ---- the merge ---------------------------------------------------------------------------------------
def merge(imu_rotations: np.ndarray, imu_ok: np.ndarray, kinect_rotations: np.ndarray, kinect_joints: np.ndarray,
          kinect_ok: np.ndarray, chair_contact: np.ndarray | None = None,
          weights: MergeWeights = MergeWeights(), imu_pelvis: np.ndarray | None = None,
          in_place: bool = False) -> Merged:
    """All inputs on the output grid (T frames).

    imu_rotations: (T, 24, 3, 3) local rotations, the root already in the scene frame; imu_ok: (T,) the
    inertial frame was measured (not interpolated across a gap). kinect_rotations: (T, 24, 3, 3) local;
    kinect_joints: (T, 24, 3) scene frame; kinect_ok: (T,). chair_contact: (T, 24) bool or None.
    """
    t = imu_rotations.shape[0]
    imu_ok = np.asarray(imu_ok, bool)
    kinect_ok = np.asarray(kinect_ok, bool)
    rotations = imu_rotations if in_place else imu_rotations.copy()
    rotation_weight = np.ones((t, len(SMPL_JOINTS)))
    # inertial gap: the Kinect rotations carry the pose where there are any, the interpolation stays weakly
    gap = ~imu_ok & kinect_ok
    if gap.any():
        rotations[gap] = kinect_rotations[gap]
        rotation_weight[gap] = weights.inertial_gap_kinect_rotation
    rotation_weight[~imu_ok & ~kinect_ok] = weights.inertial_gap_rotation
    per_joint = np.full(len(SMPL_JOINTS), weights.limbs)
    per_joint[list(PLACEMENT_JOINTS)] = weights.placement
    position_weight = np.where(kinect_ok[:, None], per_joint[None, :], 0.0)
    if chair_contact is not None:
        touching = np.asarray(chair_contact, bool) & kinect_ok[:, None]
        position_weight = np.where(touching, np.maximum(position_weight, weights.chair_contact), position_weight)
    positions = np.where(kinect_ok[:, None, None], kinect_joints, np.nan)
    if imu_pelvis is not None and weights.inertial_placement > 0:
        # two squared distances on one point are one squared distance to their weighted mean
        w_imu = np.where(imu_ok, weights.inertial_placement, weights.inertial_placement * weights.inertial_gap_rotation)
        w_kin = position_weight[:, 0]
        total = w_kin + w_imu
        kin = np.nan_to_num(positions[:, 0])
        positions[:, 0] = (kin * w_kin[:, None] + imu_pelvis * w_imu[:, None]) / total[:, None]
        position_weight[:, 0] = total
    provenance = np.full(t, FUSED, np.int8)
    provenance[imu_ok & ~kinect_ok] = INERTIAL_ONLY
    provenance[~imu_ok & kinect_ok] = KINECT_ONLY
    provenance[~imu_ok & ~kinect_ok] = INTERPOLATED
    return Merged(rotations, rotation_weight, positions, position_weight, provenance)

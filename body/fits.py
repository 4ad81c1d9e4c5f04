"""What the depth camera's fitters give per frame: the person's SMPL fit and the chair's pose.

Both are sequences on the Kinect clock with a valid flag per frame; reading them from their files is
ingest's (ingest.smpl_fits, ingest.chairs), using them fusion's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from body.motion import SMPL_POSE_DIM, Motion, smplh_to_smpl
from body.skeleton import Skeleton, forward_kinematics, skeleton_from_height

PROVENANCE_NAMES = ("measured", "missing")


@dataclass(frozen=True)
class KinectFits:
    """T frames of SMPL fits.

    time: (T,) s, increasing. poses: (T, 72) or (T, 156) axis-angle rad. trans: (T, 3) m.
    betas: (T, B) per-frame shape (the folder layout fits each frame's own shape).
    valid: (T,) bool. source: (T,) file of each frame ("" for a missing one). gender: of the model.
    """

    time: np.ndarray
    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    valid: np.ndarray
    source: tuple[str, ...]
    gender: str = "neutral"
    origin: str = ""

    @property
    def frame_count(self) -> int:
        return int(self.time.shape[0])

    @property
    def shape_betas(self) -> np.ndarray:
        """(B,) one shape for the sequence: the median over the valid frames (robust to a bad fit)."""
        rows = self.betas[self.valid] if self.valid.any() else self.betas
        return np.median(rows, axis=0)

    def to_motion(self, skeleton: Skeleton | None = None) -> Motion:
        """A Motion with joints by forward kinematics on ``skeleton`` (default: a 1.75 m body from
        body.skeleton.skeleton_from_height; pass body.smpl_model.skeleton_from_smpl(model,
        self.shape_betas) for the fitted person's own skeleton). Invalid frames stay marked invalid,
        with provenance "missing"."""
        skeleton = skeleton or skeleton_from_height(1.75)
        body = self.poses if self.poses.shape[1] == SMPL_POSE_DIM else smplh_to_smpl(self.poses)
        joints = forward_kinematics(skeleton, body, self.trans).positions
        return Motion(poses=self.poses, trans=self.trans, joints=joints, time=self.time,
                      betas=self.shape_betas, gender=self.gender, valid=self.valid,
                      source=self.origin, provenance=(~self.valid).astype(np.int8),
                      provenance_names=PROVENANCE_NAMES)


@dataclass(frozen=True)
class ChairPoses:
    """Per-frame fitted poses of the chair mesh, on the Kinect clock.

    time (F,) s; rotation (F, 3, 3) mesh -> scene; translation (F, 3) m; valid (F,) bool (invalid
    frames hold the identity and zeros).
    """

    time: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    valid: np.ndarray

    @property
    def frame_count(self) -> int:
        return int(self.time.shape[0])

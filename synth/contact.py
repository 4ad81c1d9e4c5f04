"""Contacts on the chair and the body in it: contact projection (supplementary section 4) and
penetration of a body into the chair.

Contact projection: a proposed hand contact (ContactNet's, or a user's) within PROJECTION_RADIUS_M
(10 cm) of the chair surface is moved onto the nearest surface point; a farther one is dropped, and
the message says which and how far it was. The published demo instead drops a point below 10 cm
height and snaps to the nearest voxel centre within 25 cm; the paper's rule is the default here.

Penetration without a body mesh: the body as body.capsules' capsules around the SMPL bones (radii
scaled to the skeleton). A capsule's depth into the chair at an axis point p is r - s(p), s the
chair's signed distance (negative inside the closed mesh), wherever that is positive; a frame's depth
is the deepest over its capsules, and a frame is in penetration when its depth exceeds
PENETRATION_TOLERANCE_M. The radii are the tissue between a bone and what it rests on, so the
measure flags a body that sinks into the chair, not one that rests on it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from body.capsules import capsule_axes, capsule_radii
from body.skeleton import Skeleton
from core.errors import InputError, UsageError
from synth.chair import ChairMesh

PROJECTION_RADIUS_M = 0.10
PENETRATION_TOLERANCE_M = 0.005  # below half a centimetre is rounding of a mesh and of the flesh model
# ---- contact projection -----------------------------------------------------------------------
@dataclass(frozen=True)
class ProjectedContacts:
    """points (N, 3) chair frame on the surface (NaN where dropped); kept (N,); distance_m (N,) of each
    proposal from the surface; messages: one sentence per dropped proposal."""

    points: np.ndarray
    kept: np.ndarray
    distance_m: np.ndarray
    messages: tuple[str, ...]


def project_contacts(chair: ChairMesh, proposals: np.ndarray, *, radius_m: float = PROJECTION_RADIUS_M,
                     names: tuple[str, ...] | None = None) -> ProjectedContacts:
    """Proposed contact points (N, 3) in the chair frame snapped onto the chair's surface (module
    docstring). names: one per proposal for the messages (default "contact 0", ...)."""
    p = np.asarray(proposals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise UsageError(f"contact proposals must be (N, 3) points, not {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError(f"contact proposal {int(np.argmin(np.isfinite(p).all(axis=1)))} is not a finite point")
    if not (np.isfinite(radius_m) and radius_m >= 0):
        raise UsageError(f"the projection radius must be >= 0 m, not {radius_m}")
    names = names or tuple(f"contact {i}" for i in range(len(p)))
    if len(names) != len(p):
        raise UsageError(f"{len(names)} names for {len(p)} contact proposals")
    if len(p) == 0:
        return ProjectedContacts(p.copy(), np.zeros(0, bool), np.zeros(0), ())
    distance = chair.distance(p)
    kept = distance <= radius_m
    points = np.where(kept[:, None], chair.closest_points(p), np.nan)
    messages = tuple(f"{names[i]} dropped: {100 * distance[i]:.1f} cm from the chair's surface, more than "
                     f"{100 * radius_m:g} cm" for i in np.flatnonzero(~kept))
    return ProjectedContacts(points, kept, distance, messages)


# ---- penetration ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Penetration:
    """depth_m (T,) the deepest capsule's depth into the chair per frame (0 where none); in_penetration
    (T,) depth above the tolerance; deepest (T,) the capsule (index into CAPSULES) of that depth, -1
    where none; per_capsule_m (T, len(CAPSULES)) each capsule's own depth."""

    depth_m: np.ndarray
    in_penetration: np.ndarray
    deepest: np.ndarray
    per_capsule_m: np.ndarray

    @property
    def share(self) -> float:
        """The share of frames in penetration (table 3's measure is this share over the contact frames)."""
        return float(self.in_penetration.mean()) if self.in_penetration.size else 0.0


def capsule_penetration(chair: ChairMesh, joints_scene: np.ndarray, skeleton: Skeleton | None = None, *,
                        tolerance_m: float = PENETRATION_TOLERANCE_M) -> Penetration:
    """How deep the capsule body of ``joints_scene`` (T, 24, 3) (scene frame) sinks into ``chair``."""
    axes = capsule_axes(joints_scene)
    t, c, s, _ = axes.shape
    if not np.all(np.isfinite(axes)):
        raise InputError(f"joints of frame {int(np.argmin(np.isfinite(axes).reshape(t, -1).all(axis=1)))} are not finite")
    signed = chair.signed_distance(chair.to_chair(axes.reshape(-1, 3))).reshape(t, c, s)
    depth = np.clip(capsule_radii(skeleton)[None, :, None] - signed, 0.0, None).max(axis=2)  # (T, C)
    deepest = np.where(depth.max(axis=1) > 0, np.argmax(depth, axis=1), -1)
    frame_depth = depth.max(axis=1)
    return Penetration(frame_depth, frame_depth > tolerance_m, deepest, depth)


def mesh_penetration(chair: ChairMesh, vertices_scene: np.ndarray, *,
                     tolerance_m: float = PENETRATION_TOLERANCE_M) -> Penetration:
    """How deep a body mesh (T, V, 3) scene-frame vertices (body.smpl_model.posed_vertices with the
    user's SMPL model) sinks into ``chair``: per frame the deepest vertex's depth, -signed distance
    where negative (inside the closed chair mesh). ``deepest`` and ``per_capsule_m`` then hold the
    deepest vertex and its depth (one column): a mesh has no capsules."""
    v = np.asarray(vertices_scene, dtype=np.float64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise UsageError(f"body vertices must be (T, V, 3), not {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError("body vertices are not all finite")
    t, n, _ = v.shape
    depth = np.clip(-chair.signed_distance(chair.to_chair(v.reshape(-1, 3))).reshape(t, n), 0.0, None)
    frame_depth = depth.max(axis=1)
    deepest = np.where(frame_depth > 0, np.argmax(depth, axis=1), -1)
    return Penetration(frame_depth, frame_depth > tolerance_m, deepest, frame_depth[:, None])


def body_penetration(chair: ChairMesh, motion, *, skeleton: Skeleton | None = None, smpl_model=None,
                     tolerance_m: float = PENETRATION_TOLERANCE_M) -> Penetration:
    """A Motion's penetration into ``chair``: its SMPL mesh where the user gives the model file
    (``smpl_model``, a path; the Motion's betas shape it), else the capsule body on its joints."""
    if smpl_model is not None:
        from body.smpl_model import posed_vertices

        vertices = posed_vertices(smpl_model, motion.poses, motion.trans, motion.betas)
        return mesh_penetration(chair, vertices, tolerance_m=tolerance_m)
    return capsule_penetration(chair, motion.joints, skeleton, tolerance_m=tolerance_m)

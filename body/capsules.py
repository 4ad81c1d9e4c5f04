"""The body as capsules around the SMPL bones: the shape the chair meets, for a body without a mesh.

Why here: the penetration measure (synth.contact) and the procedural interactions that must keep
clear of the chair (sim.interactions) need the same body; sim may not import synth, so the body
lives below both.

CAPSULES: (from joint, to joint or None for a sphere at the first, radius m at REFERENCE_HEIGHT_M).
The radii, for an adult of 1.75 m and scaled by a skeleton's height over 1.75 m (capsule_radii), are
the tissue between a bone and what it rests on, not the limb's half-width: SMPL's hip joints sit
8-10 cm above the seat of a seated person (the pelvis and hip capsules 8-9 cm), the femur 5-7 cm
above it (the thigh 5.5 cm), the spine joints 8-10 cm in front of the skin of the back (the trunk
8-9 cm); shin 4.5 cm, upper arm 4 cm, forearm 3 cm, hand 2.5 cm, the head a 10 cm sphere. So a
person sitting normally touches the seat without entering it.
"""
from __future__ import annotations

import numpy as np

from body.skeleton import JOINT_INDEX, Skeleton, forward_kinematics
from core.errors import UsageError

REFERENCE_HEIGHT_M = 1.75
SAMPLES_PER_CAPSULE = 5  # axis points per bone: every 1/4 of its length

# (from joint, to joint or None for a sphere at the first, radius m at 1.75 m). The radius is the
# tissue between the bone and the surface it rests on (under the thigh, behind the back): what a chair
# meets. A person sitting normally then touches the seat without entering it.
CAPSULES: tuple[tuple[str, str | None, float], ...] = (
    ("pelvis", "spine1", 0.09), ("spine1", "spine2", 0.09), ("spine2", "spine3", 0.09), ("spine3", "neck", 0.08),
    ("neck", "head", 0.05), ("head", None, 0.10),
    ("pelvis", "left_hip", 0.08), ("pelvis", "right_hip", 0.08),
    ("left_hip", "left_knee", 0.055), ("right_hip", "right_knee", 0.055),
    ("left_knee", "left_ankle", 0.045), ("right_knee", "right_ankle", 0.045),
    ("left_ankle", "left_foot", 0.03), ("right_ankle", "right_foot", 0.03),
    ("left_collar", "left_shoulder", 0.045), ("right_collar", "right_shoulder", 0.045),
    ("left_shoulder", "left_elbow", 0.04), ("right_shoulder", "right_elbow", 0.04),
    ("left_elbow", "left_wrist", 0.03), ("right_elbow", "right_wrist", 0.03),
    ("left_wrist", "left_hand", 0.025), ("right_wrist", "right_hand", 0.025),
)


def capsule_radius(start: str, end: str | None) -> float:
    """The radius (m, at REFERENCE_HEIGHT_M) of the capsule from joint ``start`` to ``end``."""
    for a, b, r in CAPSULES:
        if (a, b) == (start, end):
            return r
    raise UsageError(f"no body capsule from {start} to {end}")


def capsule_axes(joints: np.ndarray, *, samples: int = SAMPLES_PER_CAPSULE) -> np.ndarray:
    """(T, 24, 3) joint positions -> (T, len(CAPSULES), samples, 3) points along each capsule's axis."""
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (24, 3):
        raise UsageError(f"joints must be (T, 24, 3), not {j.shape}")
    a = j[:, [JOINT_INDEX[c[0]] for c in CAPSULES]]
    b = j[:, [JOINT_INDEX[c[1] if c[1] is not None else c[0]] for c in CAPSULES]]
    s = np.linspace(0.0, 1.0, samples)
    return a[:, :, None] + (b - a)[:, :, None] * s[None, None, :, None]


def capsule_radii(skeleton: Skeleton | None = None) -> np.ndarray:
    """(len(CAPSULES),) m: CAPSULES' radii scaled by the skeleton's standing height over 1.75 m."""
    radii = np.array([c[2] for c in CAPSULES])
    if skeleton is None:
        return radii
    rest = forward_kinematics(skeleton, np.zeros((1, 72))).positions[0]
    height = float(np.ptp(rest[:, 1]))  # SMPL's rest is Y up: head joint to feet
    reference = float(np.ptp(forward_kinematics(_reference_skeleton(), np.zeros((1, 72))).positions[0][:, 1]))
    return radii * (height / reference if reference > 0 else 1.0)


def _reference_skeleton() -> Skeleton:
    from body.skeleton import skeleton_from_height

    return skeleton_from_height(REFERENCE_HEIGHT_M)

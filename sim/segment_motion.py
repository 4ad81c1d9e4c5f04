"""A procedural body motion on the Xsens 23-segment skeleton, and what body-worn sensors would see.

The project's recorded streams ("fake devices") are made from this motion by each codec's own
encoder, so they are ours to ship. The motion is a sit-to-stand cycle with arm swing, trunk
twist and a head turn: enough variety to exercise every field of every codec.

Run ``python -m sim.segment_motion OUT_DIR`` to regenerate the shipped streams (sim/streams.py
does the writing).
"""
from __future__ import annotations

import numpy as np

from core.body_motion import BodyMotion
from core.conventions import FOOT_CONTACTS, MVN_PARENTS, MVN_SEGMENTS, STANDARD_GRAVITY
from core.rotations import quat_conjugate, quat_from_axis_angle, quat_multiply, quat_rotate, quat_to_axis_angle

# Each MVN segment's origin in its parent's frame (core.conventions.MVN_PARENTS), metres,
# body axes x forward, y left, z up (Xsens), for a person of about 1.75 m.
MVN_OFFSETS_M = np.array(
    [
        [0.0, 0.0, 0.0],  # Pelvis (root, placed by the trajectory)
        [0.0, 0.0, 0.10], [0.0, 0.0, 0.10], [0.0, 0.0, 0.10], [0.0, 0.0, 0.12],  # L5 L3 T12 T8
        [0.0, 0.0, 0.22], [0.0, 0.0, 0.10],  # Neck Head
        [0.0, -0.03, 0.16], [0.0, -0.16, 0.0], [0.0, -0.28, 0.0], [0.0, -0.25, 0.0],  # right arm
        [0.0, 0.03, 0.16], [0.0, 0.16, 0.0], [0.0, 0.28, 0.0], [0.0, 0.25, 0.0],  # left arm
        [0.0, -0.09, 0.0], [0.0, 0.0, -0.43], [0.0, 0.0, -0.42], [0.15, 0.0, -0.08],  # right leg
        [0.0, 0.09, 0.0], [0.0, 0.0, -0.43], [0.0, 0.0, -0.42], [0.15, 0.0, -0.08],  # left leg
    ]
)
STANDING_PELVIS_HEIGHT_M = 0.93
SEAT_DROP_M = 0.395  # keeps the ankles at standing height with the hips at 85 and knees at 90 deg
# Earth's field at mid latitude, normalised to 1 as Xsens reports it: north and downwards.
EARTH_FIELD_WORLD = np.array([0.0, 0.45, -0.89]) / np.linalg.norm([0.0, 0.45, -0.89])
CONTACT_HEIGHT_M = 0.03  # heel / toe below this height count as in contact


def _smooth_step(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _local_rotations(t: np.ndarray) -> np.ndarray:
    """(T, S, 3) axis-angle of each segment relative to its parent."""
    T = t.shape[0]
    rv = np.zeros((T, len(MVN_SEGMENTS), 3))
    # sit-to-stand cycle of 6 s: 0 standing, 1 seated
    cycle = (t % 6.0) / 6.0
    seat = _smooth_step(np.where(cycle < 0.5, cycle * 4.0 - 0.5, 3.5 - cycle * 4.0))
    hip, knee = np.deg2rad(85.0) * seat, np.deg2rad(90.0) * seat
    for thigh, shin, foot in ((15, 16, 17), (19, 20, 21)):
        rv[:, thigh, 1] = -hip  # flexion: thigh forward (rotation about -y... x forward, z up)
        rv[:, shin, 1] = knee
        rv[:, foot, 1] = -0.1 * seat
    rv[:, 17, 1] += 0.6 * np.clip(np.sin(2 * np.pi * 0.4 * t), 0.0, None)  # right heel raises
    rv[:, 1, 1] = np.deg2rad(15.0) * seat  # trunk leans forward when sitting down
    rv[:, 4, 2] = np.deg2rad(12.0) * np.sin(2 * np.pi * 0.25 * t)  # T8 twist
    rv[:, 6, 2] = np.deg2rad(35.0) * np.sin(2 * np.pi * 0.2 * t + 0.5)  # head turn
    rv[:, 6, 1] = np.deg2rad(10.0) * np.sin(2 * np.pi * 0.33 * t)
    swing = np.deg2rad(30.0) * np.sin(2 * np.pi * 0.5 * t)
    rv[:, 8, 0] = np.deg2rad(75.0)  # right upper arm down from T-pose
    rv[:, 12, 0] = -np.deg2rad(75.0)
    rv[:, 8, 2] = swing
    rv[:, 12, 2] = -swing
    rv[:, 9, 2] = np.deg2rad(40.0) + 0.5 * swing  # elbows
    rv[:, 13, 2] = -np.deg2rad(40.0) + 0.5 * swing
    rv[:, 10, 0] = 0.3 * np.sin(2 * np.pi * 0.9 * t)
    rv[:, 14, 0] = -0.3 * np.sin(2 * np.pi * 0.9 * t)
    rv[:, 0, 2] = np.deg2rad(20.0) * np.sin(2 * np.pi * 0.05 * t)  # slow heading change
    return rv


def rest_origins() -> np.ndarray:
    """(23, 3) m: the procedural body's segment origins at the identity pose (the T-pose), standing."""
    origins = np.zeros((len(MVN_SEGMENTS), 3))
    origins[0] = [0.0, 0.0, STANDING_PELVIS_HEIGHT_M]
    for s in range(1, len(MVN_SEGMENTS)):
        origins[s] = origins[MVN_PARENTS[s]] + MVN_OFFSETS_M[s]
    return origins


def generate_motion(duration_s: float = 4.0, rate_hz: float = 240.0, start_s: float = 0.0) -> BodyMotion:
    """The procedural motion sampled at ``rate_hz`` (derivatives are central differences)."""
    n = int(round(duration_s * rate_hz))
    dt = 1.0 / rate_hz
    # two extra frames on each side so the central differences are defined at the ends
    t_ext = start_s + (np.arange(-2, n + 2)) * dt
    local = quat_from_axis_angle(_local_rotations(t_ext))
    T, S = local.shape[:2]
    quat = np.zeros((T, S, 4))
    pos = np.zeros((T, S, 3))
    cycle = (t_ext % 6.0) / 6.0
    seat = _smooth_step(np.where(cycle < 0.5, cycle * 4.0 - 0.5, 3.5 - cycle * 4.0))
    pos[:, 0] = np.stack(
        [0.25 * np.sin(2 * np.pi * 0.05 * t_ext) - 0.25 * seat, 0.03 * np.sin(2 * np.pi * 0.25 * t_ext),
         STANDING_PELVIS_HEIGHT_M - SEAT_DROP_M * seat], axis=-1)
    quat[:, 0] = local[:, 0]
    for s in range(1, S):
        p = MVN_PARENTS[s]
        quat[:, s] = quat_multiply(quat[:, p], local[:, s])
        pos[:, s] = pos[:, p] + quat_rotate(quat[:, p], np.broadcast_to(MVN_OFFSETS_M[s], (T, 3)))
    # keep quaternion signs continuous so derivatives are smooth
    flip = np.cumprod(np.where(np.sum(quat[1:] * quat[:-1], axis=-1) < 0, -1.0, 1.0), axis=0)
    quat[1:] *= flip[..., None]

    vel = (pos[2:] - pos[:-2]) / (2 * dt)
    acc = (pos[2:] - 2 * pos[1:-1] + pos[:-2]) / (dt * dt)
    # world angular velocity from the relative rotation between neighbouring frames
    rel = quat_multiply(quat[2:], quat_conjugate(quat[:-2]))
    omega = quat_to_axis_angle(rel) / (2 * dt)
    alpha = np.zeros_like(omega)
    alpha[1:-1] = (omega[2:] - omega[:-2]) / (2 * dt)
    core = slice(1, -1)  # frames 2..n+1 of t_ext, i.e. the requested ones
    q = quat[2:-2]
    q_inv = quat_conjugate(q)
    gravity_up = np.array([0.0, 0.0, STANDARD_GRAVITY])
    specific_force = acc[core] + gravity_up
    feet = pos[2:-2]
    toe_tip = feet[:, [22, 18]] + quat_rotate(q[:, [22, 18]], np.array([0.05, 0.0, -0.02]))
    heel = feet[:, [21, 17]] + quat_rotate(q[:, [21, 17]], np.array([-0.05, 0.0, -0.08]))
    contacts = np.stack(
        [heel[:, 0, 2] < CONTACT_HEIGHT_M, toe_tip[:, 0, 2] < CONTACT_HEIGHT_M,
         heel[:, 1, 2] < CONTACT_HEIGHT_M, toe_tip[:, 1, 2] < CONTACT_HEIGHT_M], axis=-1)
    assert len(FOOT_CONTACTS) == contacts.shape[1]
    return BodyMotion(
        time_s=t_ext[2:-2],
        segments=MVN_SEGMENTS,
        quaternion=q,
        position=pos[2:-2],
        velocity=vel[core],
        free_acceleration=acc[core],
        angular_velocity=omega[core],
        angular_acceleration=alpha[core],
        acceleration=quat_rotate(q_inv, specific_force),
        rate_of_turn=quat_rotate(q_inv, omega[core]),
        magnetic_field=quat_rotate(q_inv, np.broadcast_to(EARTH_FIELD_WORLD, q.shape[:-1] + (3,))),
        contacts=contacts,
        rest_origins=rest_origins(),
        evaluate=generate_motion,  # another rate: regenerated, not interpolated
    )

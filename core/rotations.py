"""Rotation conversions, batched over leading dimensions. Quaternions are (w, x, y, z).

Every function takes arrays of shape (..., 4), (..., 3) or (..., 3, 3) and keeps the leading
shape. scipy's Rotation is used with scalar_first=True for the conversions it does well.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from core.conventions import QUATERNION_NORM_TOLERANCE


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> (..., 4) unit quaternions."""
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """(..., 4): the same rotations with w >= 0, for comparisons."""
    q = np.asarray(q, dtype=np.float64)
    return np.where(q[..., :1] < 0, -q, q)


def quat_valid(q: np.ndarray, tolerance: float = QUATERNION_NORM_TOLERANCE) -> np.ndarray:
    """(..., 4) -> (...) bool: finite and of unit norm within tolerance."""
    q = np.asarray(q, dtype=np.float64)
    finite = np.all(np.isfinite(q), axis=-1)
    with np.errstate(invalid="ignore", over="ignore"):
        norm = np.sqrt(np.sum(q * q, axis=-1))
    return finite & (np.abs(norm - 1.0) <= tolerance)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b, (..., 4) x (..., 4) -> (..., 4)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4): q * v * q^-1."""
    return np.einsum("...ij,...j->...i", quat_to_matrix(q), np.asarray(v, dtype=np.float64))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    flat = q.reshape(-1, 4)
    m = Rotation.from_quat(flat, scalar_first=True).as_matrix()
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4)."""
    m = np.array(m, dtype=np.float64)  # a copy: scipy refuses read-only buffers
    flat = m.reshape(-1, 3, 3)
    q = Rotation.from_matrix(flat).as_quat(scalar_first=True)
    return q.reshape(m.shape[:-2] + (4,))


def matrix_to_axis_angle(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> axis-angle vectors (..., 3), angle = norm in radians (one scipy conversion, not
    two through the quaternion)."""
    m = np.array(m, dtype=np.float64)  # a copy: scipy refuses read-only buffers
    rv = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_rotvec()
    return rv.reshape(m.shape[:-2] + (3,))


def quat_from_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (..., 3), angle = norm in radians -> (..., 4)."""
    rotvec = np.array(rotvec, dtype=np.float64)  # a copy: scipy's from_rotvec refuses read-only buffers
    q = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_quat(scalar_first=True)
    return q.reshape(rotvec.shape[:-1] + (4,))


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    rv = Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_rotvec()
    return rv.reshape(q.shape[:-1] + (3,))


def quat_from_euler(seq: str, angles_rad: np.ndarray) -> np.ndarray:
    """Euler angles (..., 3) in radians, scipy sequence notation ('xyz' extrinsic, 'XYZ' intrinsic)."""
    angles = np.array(angles_rad, dtype=np.float64)  # a copy: scipy refuses read-only buffers
    q = Rotation.from_euler(seq, angles.reshape(-1, 3)).as_quat(scalar_first=True)
    return q.reshape(angles.shape[:-1] + (4,))


def quat_to_euler(seq: str, q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    e = Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_euler(seq)
    return e.reshape(q.shape[:-1] + (3,))


def quat_angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) of a^-1 b, (..., 4) x (..., 4) -> (...)."""
    d = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def quat_to_world(q_device: np.ndarray, frame_to_world: np.ndarray) -> np.ndarray:
    """Orientation in a device's reference frame -> in the world; the sensor axes stay the sensor's.

    R_world = M R_device, where M (3x3) maps device-frame vectors into the world.
    """
    return quat_multiply(matrix_to_quat(frame_to_world), q_device)


def quat_change_basis(q_device: np.ndarray, frame_to_world: np.ndarray) -> np.ndarray:
    """Orientation where both the reference and the body axes follow the device's convention.

    R_world = M R_device M^T: used for Y-up skeleton formats whose segment axes are Y-up too.
    """
    m = matrix_to_quat(frame_to_world)
    return quat_multiply(quat_multiply(m, q_device), quat_conjugate(m))


def quat_from_zyx_euler(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """One Z-Y-X (yaw, pitch, roll) Euler triple in radians -> q = qz(yaw) qy(pitch) qx(roll), (w, x, y, z).

    Scalar and cheap (no scipy call): the per-sample path of WitMotion and BNO08x boards.
    """
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return np.array((cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy))

"""Rotation kernels on component-major arrays: a batch of N 3x3 matrices is (..., 3, 3, N) and a batch of
vectors (..., 3, N), so that every entry is one contiguous length-N vector (the layout of
body.skeleton's FK kernel). Several times faster than scipy or numpy's matmul on millions of small
matrices; used by the smoother (fusion.solve) and by resampling (fusion.merge)."""
from __future__ import annotations

import numpy as np

from body.skeleton import _rodrigues_cm

# Long sequences go through these kernels in pieces of this many frames: every temporary then stays
# in cache, where a whole hour's (24, 3, 3, 216000) array would be ~400 MB of page faults.
CHUNK_FRAMES = 8192


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3, N) x (..., 3, N), both the same shape."""
    out = np.empty_like(a)
    out[..., 0, :] = a[..., 1, :] * b[..., 2, :] - a[..., 2, :] * b[..., 1, :]
    out[..., 1, :] = a[..., 2, :] * b[..., 0, :] - a[..., 0, :] * b[..., 2, :]
    out[..., 2, :] = a[..., 0, :] * b[..., 1, :] - a[..., 1, :] * b[..., 0, :]
    return out


def matvec(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3, 3, N) @ (..., 3, N)."""
    return m[..., :, 0, :] * v[..., None, 0, :] + m[..., :, 1, :] * v[..., None, 1, :] + m[..., :, 2, :] * v[..., None, 2, :]


def tmatvec(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3, 3, N)^T @ (..., 3, N)."""
    return m[..., 0, :, :] * v[..., 0, None, :] + m[..., 1, :, :] * v[..., 1, None, :] + m[..., 2, :, :] * v[..., 2, None, :]


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3, 3, N) @ (..., 3, 3, N)."""
    return (a[..., :, 0, None, :] * b[..., None, 0, :, :] + a[..., :, 1, None, :] * b[..., None, 1, :, :]
            + a[..., :, 2, None, :] * b[..., None, 2, :, :])


def tmatmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3, 3, N)^T @ (..., 3, 3, N)."""
    return (a[..., 0, :, None, :] * b[..., None, 0, :, :] + a[..., 1, :, None, :] * b[..., None, 1, :, :]
            + a[..., 2, :, None, :] * b[..., None, 2, :, :])


def so3_log(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3, N) -> axis-angle (..., 3, N), exact up to 180 degrees."""
    tr = r[..., 0, 0, :] + r[..., 1, 1, :] + r[..., 2, 2, :]
    c = np.clip(0.5 * (tr - 1.0), -1.0, 1.0)
    theta = np.arccos(c)
    s = np.sqrt(np.maximum(1.0 - c * c, 0.0))
    small = theta < 1e-4
    factor = np.where(small, 0.5 + theta * theta / 12.0, theta / (2.0 * np.where(small, 1.0, s)))
    v = np.empty(r.shape[:-3] + (3, r.shape[-1]))
    v[..., 0, :] = (r[..., 2, 1, :] - r[..., 1, 2, :]) * factor
    v[..., 1, :] = (r[..., 0, 2, :] - r[..., 2, 0, :]) * factor
    v[..., 2, :] = (r[..., 1, 0, :] - r[..., 0, 1, :]) * factor
    near_pi = theta > np.pi - 1e-3
    if near_pi.any():  # sin(theta) ~ 0: the antisymmetric part vanishes, take the axis from the symmetric part
        from scipy.spatial.transform import Rotation

        lead = r.shape[:-3]
        flat_r = np.moveaxis(r, -1, -3).reshape(-1, 3, 3)  # (..., N, 3, 3)
        flat_v = np.moveaxis(v, -1, -2).reshape(-1, 3)
        idx = np.flatnonzero(np.moveaxis(near_pi, -1, -1).reshape(-1))
        flat_v[idx] = Rotation.from_matrix(flat_r[idx]).as_rotvec()
        v = np.moveaxis(flat_v.reshape(lead + (r.shape[-1], 3)), -2, -1)
    return v


def so3_exp(v: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3, N) -> rotation matrices (..., 3, 3, N)."""
    return _rodrigues_cm(v)


def inv3_sym(a: np.ndarray) -> np.ndarray:
    """Inverse of symmetric positive-definite (..., 3, 3, N) blocks by cofactors."""
    a00, a01, a02 = a[..., 0, 0, :], a[..., 0, 1, :], a[..., 0, 2, :]
    a11, a12, a22 = a[..., 1, 1, :], a[..., 1, 2, :], a[..., 2, 2, :]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    inv_det = 1.0 / det
    out = np.empty_like(a)
    out[..., 0, 0, :] = c00 * inv_det
    out[..., 1, 1, :] = c11 * inv_det
    out[..., 2, 2, :] = c22 * inv_det
    out[..., 0, 1, :] = out[..., 1, 0, :] = c01 * inv_det
    out[..., 0, 2, :] = out[..., 2, 0, :] = c02 * inv_det
    out[..., 1, 2, :] = out[..., 2, 1, :] = c12 * inv_det
    return out


def slerp(r0: np.ndarray, r1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Geodesic interpolation r0 exp(alpha log(r0^T r1)) of (..., 3, 3, N) rotations, alpha (N,) in [0, 1]."""
    return matmul(r0, so3_exp(alpha * so3_log(tmatmul(r0, r1))))


def to_component_major(matrices: np.ndarray) -> np.ndarray:
    """(N, ..., 3, 3) -> (..., 3, 3, N), contiguous."""
    m = np.asarray(matrices, np.float64)
    return np.ascontiguousarray(np.moveaxis(m, 0, -1))


def from_component_major(cm: np.ndarray) -> np.ndarray:
    """(..., 3, 3, N) or (..., 3, N) -> (N, ..., 3, 3) or (N, ..., 3)."""
    return np.moveaxis(cm, -1, 0)


def matrices_to_axis_angle(matrices: np.ndarray) -> np.ndarray:
    """(N, J, 3, 3) -> (N, J * 3) axis-angle (an SMPL pose from local rotations)."""
    n = matrices.shape[0]
    out = np.empty((n, matrices.shape[1] * 3))
    for a in range(0, n, CHUNK_FRAMES):
        b = min(a + CHUNK_FRAMES, n)
        out[a:b] = from_component_major(so3_log(to_component_major(matrices[a:b]))).reshape(b - a, -1)
    return out



def rotation_median(rotations: np.ndarray, iterations: int = 100, tolerance: float = 1e-12) -> np.ndarray:
    """Geodesic L1 median of each batch, (..., 3, 3, F) -> (..., 3, 3), by Weiszfeld iterations
    (Hartley et al., "L1 rotation averaging using the Weiszfeld algorithm", CVPR 2011) started at the
    chordal mean projected onto SO(3). Robust to a minority of gross outliers."""
    r = np.asarray(rotations, np.float64)
    mean = r.mean(axis=-1)  # chordal mean, projected back onto SO(3)
    u, _, vt = np.linalg.svd(mean)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, -1] *= d[..., None]
    estimate = u @ vt  # (..., 3, 3)
    for _ in range(iterations):
        e = np.broadcast_to(estimate[..., None], r.shape)
        v = so3_log(tmatmul(np.ascontiguousarray(e), r))  # (..., 3, F) residuals in the estimate's frame
        weight = 1.0 / np.maximum(np.linalg.norm(v, axis=-2), 1e-9)  # (..., F)
        step = (v * weight[..., None, :]).sum(-1) / weight.sum(-1)[..., None]  # (..., 3)
        estimate = np.einsum("...ij,...jk->...ik", estimate, so3_exp(step[..., None])[..., 0])
        if np.max(np.linalg.norm(step, axis=-1)) < tolerance:
            break
    return estimate

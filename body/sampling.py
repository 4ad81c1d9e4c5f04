"""One sampler for sequences at other times: where the query times fall, then slerp, linear, cubic or
nearest values there.

``sampling(time, query, valid, max_gap_s)`` finds, for every query time, the two neighbouring valid
frames i0 <= i1 and the fraction alpha between them (clipped to [0, 1]: a query outside the valid
span takes the end frame's value), and ``ok``: inside the valid span, with no gap longer than
max_gap_s between the neighbours. The value functions then apply it to rotations (quaternions by
slerp, matrices by their geodesic), positions (linear, or a C2 cubic spline through the frames) and
flags (the nearer neighbour). Motion.resample (a uniform grid), Motion.at_times (any times), the
fusion's resampling of its inputs (gaps in the valid frames) and the loose-tracker grid all sample
this way.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from body import so3

# A query this close beyond the ends of the valid span (s) still counts as inside: float rounding.
SPAN_TOLERANCE_S = 1e-9
# Fewer frames than this take linear positions where cubic ones were asked for (a spline needs 4).
CUBIC_MIN_FRAMES = 4


@dataclass(frozen=True)
class Sampling:
    """Where query times fall in a sequence: neighbours i0, i1 (frame indices), alpha in [0, 1]
    between them, and ok (inside the valid frames, no gap longer than max_gap_s between them)."""

    i0: np.ndarray
    i1: np.ndarray
    alpha: np.ndarray
    ok: np.ndarray

    @property
    def nearest(self) -> np.ndarray:
        """The nearer neighbour of each query (i0 on a tie below one half)."""
        return np.where(self.alpha < 0.5, self.i0, self.i1)


def sampling(time: np.ndarray, query: np.ndarray, valid: np.ndarray | None = None,
             max_gap_s: float = np.inf) -> Sampling:
    """Interpolation positions of ``query`` among the frames of ``time`` (increasing), or among its
    ``valid`` frames only when given."""
    time = np.asarray(time, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64)
    idx = np.arange(time.size) if valid is None else np.flatnonzero(valid)
    if idx.size == 0:
        z = np.zeros(query.shape, int)
        return Sampling(z, z, np.zeros(query.shape), np.zeros(query.shape, bool))
    tv = time[idx]
    k = np.clip(np.searchsorted(tv, query, side="right") - 1, 0, max(idx.size - 2, 0))
    k1 = np.minimum(k + 1, idx.size - 1)
    span = tv[k1] - tv[k]
    alpha = np.where(span > 0, (query - tv[k]) / np.where(span > 0, span, 1.0), 0.0)
    inside = (query >= tv[0] - SPAN_TOLERANCE_S) & (query <= tv[-1] + SPAN_TOLERANCE_S)
    ok = inside & (span <= max_gap_s + SPAN_TOLERANCE_S)
    return Sampling(idx[k], idx[k1], np.clip(alpha, 0.0, 1.0), ok)


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions (..., 4) at fractions alpha (broadcast to (...))."""
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # the short way round
    dot = np.abs(dot)
    alpha = np.asarray(alpha, dtype=np.float64)[..., None]
    angle = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(angle)
    near = sin < 1e-9  # (nearly) equal rotations: the linear blend is exact to rounding
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - alpha, np.sin((1.0 - alpha) * angle) / safe)
    w1 = np.where(near, alpha, np.sin(alpha * angle) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _per_sample(alpha: np.ndarray, ndim: int) -> np.ndarray:
    return alpha.reshape((-1,) + (1,) * (ndim - 1))


def sample_quaternions(quaternions: np.ndarray, s: Sampling) -> np.ndarray:
    """(N, ..., 4) unit quaternions at the sampling positions -> (T, ..., 4), slerp."""
    alpha = _per_sample(s.alpha, quaternions.ndim - 1)
    return slerp(quaternions[s.i0], quaternions[s.i1], alpha)


def sample_rotations(rotations: np.ndarray, s: Sampling) -> np.ndarray:
    """(N, J, 3, 3) rotation matrices at the sampling positions -> (T, J, 3, 3), slerp per joint."""
    out = np.empty((s.i0.size,) + rotations.shape[1:])
    for a in range(0, s.i0.size, so3.CHUNK_FRAMES):  # cache-sized pieces: an hour's arrays are ~400 MB each
        b = min(a + so3.CHUNK_FRAMES, s.i0.size)
        r0 = so3.to_component_major(rotations[s.i0[a:b]])
        r1 = so3.to_component_major(rotations[s.i1[a:b]])
        out[a:b] = so3.from_component_major(so3.slerp(r0, r1, s.alpha[a:b]))
    return out


def sample_linear(values: np.ndarray, s: Sampling) -> np.ndarray:
    """(N, ...) values at the sampling positions -> (T, ...), linear between the neighbours."""
    a = _per_sample(s.alpha, values.ndim)
    return values[s.i0] * (1.0 - a) + values[s.i1] * a


def sample_nearest(values: np.ndarray, s: Sampling) -> np.ndarray:
    """(N, ...) values -> (T, ...), the nearer neighbour's (flags, labels, provenance)."""
    return values[s.nearest]


def sample_cubic(time: np.ndarray, values: np.ndarray, query: np.ndarray, s: Sampling) -> np.ndarray:
    """(N, ...) values -> (T, ...) by a C2 cubic spline through every frame (so that derivatives of
    the result, jerk included, are the sequence's own rather than the kinks of a linear blend);
    linear (``s``) where the sequence has fewer than CUBIC_MIN_FRAMES frames."""
    if time.size < CUBIC_MIN_FRAMES:
        return sample_linear(values, s)
    flat = values.reshape(time.size, -1)
    return CubicSpline(time, flat)(query).reshape((query.size,) + values.shape[1:])

"""Spatial alignment of the inertial world with the scene (Kinect) frame: a robust rigid fit, and
the slow heading and position drift of the inertial system over time.

Both frames are Z up (the IMUs and the Kinect both know gravity), so the default fit is a yaw about
the world vertical z plus a free translation; ``yaw_only=False`` fits a full 3-D rotation for a
camera frame whose vertical is not trusted. Points are corresponding joints of the two sequences
(same frame after time sync, same joint); a bad Kinect fit gives a whole frame of points 0.3-1 m
off, so the fit is robust: a RANSAC-style start from minimal subsets, then iteratively reweighted
least squares (weighted Kabsch / 2-D Procrustes) with Huber weights, the last iterations with the
gross outliers (beyond ``INLIER_SCALES`` * scale_m) given zero weight.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_to_euler

INLIER_SCALES = 3.0  # a point within 3 Huber scales (15 cm at the default 5 cm) is an inlier
RANSAC_SUBSETS = 400  # at most this many minimal subsets (enough for 75% outliers in a 2-point yaw fit)
RANSAC_BATCH = 25  # drawn and scored at once
RANSAC_CERTAINTY = 0.9999  # stop once a clean subset was drawn with this probability (at least one batch)
RANSAC_SCORE_POINTS = 500  # candidates are scored on a subsample this large: inlier shares to +-2%
RANSAC_SEED = 0  # fixed, so the same input always gives the same fit
HARD_ITERATIONS = 5  # of ``iterations``: the last ones drop the outliers (zero weight)
LOSSES = ("huber", "l2")
CONVERGED = 1e-9  # IRLS stops when no matrix entry or translation (m) moves more than this
MIN_WINDOW_POINTS = 12  # a drift window needs this many observations (half a body in one frame)
# The drift track's slopes are shrunk by var / (var + this), var (s^2) the spread of the window centres
# under the smoothing kernel: at a take's ends the kernel is one-sided, the fitted slope carried the last
# windows' noise out to the last frames (the first or last 10 frames at 1.6-1.8x the take's median error).
# Chosen on benchmarks/fusion.py's choosing half (procedural 30 s and CMU 14_27 default, seeds 0-2; 0, 4,
# 16, 32, 64 and 128 s^2 tried): the lowest mean joint error offline, 16.
DRIFT_SLOPE_RIDGE_S2 = 16.0


# ---- the transform --------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigidTransform:
    """x_target = rotation @ x_source + translation (metres)."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    def __post_init__(self) -> None:
        r = np.array(self.rotation, dtype=np.float64)
        t = np.array(self.translation, dtype=np.float64)
        if r.shape != (3, 3) or t.shape != (3,):
            raise UsageError(f"a rigid transform is a (3, 3) rotation and a (3,) translation, not {r.shape}, {t.shape}")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @staticmethod
    def identity() -> RigidTransform:
        return RigidTransform(np.eye(3), np.zeros(3))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) points -> (..., 3)."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def apply_rotation(self, matrices: np.ndarray) -> np.ndarray:
        """(..., 3, 3) world-frame orientations (body -> source world) -> body -> target world: R @ M."""
        return np.einsum("ij,...jk->...ik", self.rotation, np.asarray(matrices, dtype=np.float64))

    def inverse(self) -> RigidTransform:
        return RigidTransform(self.rotation.T, -self.rotation.T @ self.translation)

    def compose(self, other: RigidTransform) -> RigidTransform:
        """self after other: x -> self(other(x))."""
        return RigidTransform(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def to_json(self) -> dict:
        yaw, pitch, roll = np.degrees(quat_to_euler("ZYX", matrix_to_quat(self.rotation)))
        return {
            "rotation": self.rotation.tolist(),
            "yaw_deg": float(yaw), "pitch_deg": float(pitch), "roll_deg": float(roll),  # R = Rz(yaw) Ry(pitch) Rx(roll)
            "translation_m": self.translation.tolist(),
        }


def yaw_matrix(yaw: np.ndarray) -> np.ndarray:
    """(...) rad -> (..., 3, 3) rotations about the world z axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.zeros(np.shape(yaw) + (3, 3))
    m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1], m[..., 2, 2] = c, -s, s, c, 1.0
    return m


# ---- the weighted least-squares step --------------------------------------------------------------
def _weighted_fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray, yaw_only: bool) -> RigidTransform:
    """Weighted least squares rigid fit of dst ~ R src + t (weights w >= 0, not all zero)."""
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    a, b = src - cs, dst - cd
    if yaw_only:
        # 2-D Procrustes on xy: the angle maximising sum w (a_xy . Rz b_xy); z is translation only
        sin = np.sum(w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
        cos = np.sum(w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
        r = yaw_matrix(np.arctan2(sin, cos))
    else:
        # Kabsch: H = sum w a b^T = U S V^T, R = V diag(1, 1, det(V U^T)) U^T
        u, _, vt = np.linalg.svd((a * w[:, None]).T @ b)
        d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
        r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return RigidTransform(r, cd - r @ cs)


def _residuals(transform: RigidTransform, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    return np.linalg.norm(transform.apply(src) - dst, axis=1)


def _minimal_fits(src: np.ndarray, dst: np.ndarray, yaw_only: bool) -> tuple[np.ndarray, np.ndarray]:
    """Batched unweighted fits of S minimal subsets: src, dst (S, k, 3) -> rotations (S, 3, 3),
    translations (S, 3)."""
    cs, cd = src.mean(axis=1), dst.mean(axis=1)
    a, b = src - cs[:, None], dst - cd[:, None]
    if yaw_only:
        sin = np.sum(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], axis=1)
        cos = np.sum(a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1], axis=1)
        r = yaw_matrix(np.arctan2(sin, cos))
    else:
        u, _, vt = np.linalg.svd(np.einsum("ski,skj->sij", a, b))
        d = np.where(np.linalg.det(np.einsum("sji,skj->sik", vt, u.transpose(0, 2, 1))) < 0, -1.0, 1.0)
        fix = np.ones((src.shape[0], 3))
        fix[:, 2] = d
        r = np.einsum("sji,sj,skj->sik", vt, fix, u)  # V diag(1, 1, d) U^T
    return r, cd - np.einsum("sij,sj->si", r, cs)


def _ransac_start(src: np.ndarray, dst: np.ndarray, w: np.ndarray, yaw_only: bool, scale: float) -> RigidTransform:
    """RANSAC: the minimal-subset fit (2 points for yaw, 3 for a full rotation) with the most weighted
    inliers (residual <= INLIER_SCALES * scale); ties go to the smaller truncated squared error.
    Subsets are drawn with probability proportional to the weights, in batches, until the usual
    bound says a clean subset was drawn with probability RANSAC_CERTAINTY (at most RANSAC_SUBSETS).
    Candidates are scored on at most RANSAC_SCORE_POINTS points (a seeded subsample)."""
    n = src.shape[0]
    k = 2 if yaw_only else 3
    rng = np.random.default_rng(RANSAC_SEED)
    p = w / w.sum()
    score = rng.choice(n, size=RANSAC_SCORE_POINTS, replace=False) if n > RANSAC_SCORE_POINTS else np.arange(n)
    s_src, s_dst, s_w = src[score], dst[score], w[score]
    threshold = INLIER_SCALES * scale
    best, best_key, drawn, needed = None, None, 0, RANSAC_SUBSETS
    while drawn < min(needed, RANSAC_SUBSETS):
        picks = rng.choice(n, size=(RANSAC_BATCH, k), p=p)
        drawn += RANSAC_BATCH
        distinct = np.all((picks[:, :, None] != picks[:, None, :]) | np.eye(k, dtype=bool)[None], axis=(1, 2))
        if yaw_only:  # two points on one vertical line fix no yaw
            distinct &= np.linalg.norm(src[picks[:, 0], :2] - src[picks[:, 1], :2], axis=1) > 1e-3
        picks = picks[distinct]
        if picks.shape[0] == 0:
            continue
        rot, trans = _minimal_fits(src[picks], dst[picks], yaw_only)
        r = np.linalg.norm(np.einsum("sij,nj->sni", rot, s_src) + trans[:, None] - s_dst[None], axis=2)
        inliers = np.sum(np.where(r <= threshold, s_w[None], 0.0), axis=1)
        cost = np.sum(s_w[None] * np.minimum(r, threshold) ** 2, axis=1)
        i = np.lexsort((cost, -inliers))[0]
        key = (float(inliers[i]), -float(cost[i]))
        if best_key is None or key > best_key:
            best, best_key = RigidTransform(rot[i], trans[i]), key
            share = min(best_key[0] / s_w.sum(), 1.0 - 1e-12)
            miss = 1.0 - share ** k  # P(a subset holds an outlier)
            needed = int(np.ceil(np.log(1.0 - RANSAC_CERTAINTY) / np.log(miss))) if miss > 0 else 0
    return best if best is not None else _weighted_fit(src, dst, w, yaw_only)


@dataclass(frozen=True)
class AlignmentFit:
    """transform: source -> target; residual_m (N,) per input point after alignment (NaN for
    ignored rows); inlier (N,) bool; rms_m and median_m over the inliers."""

    transform: RigidTransform
    residual_m: np.ndarray
    inlier: np.ndarray
    rms_m: float
    median_m: float

    def to_json(self) -> dict:
        return {"transform": self.transform.to_json(), "rms_m": self.rms_m, "median_m": self.median_m,
                "inliers": int(self.inlier.sum()), "points": int(np.isfinite(self.residual_m).sum())}


def estimate_rigid(source, target, weights=None, *, yaw_only: bool = True, loss: str = "huber",
                   scale_m: float = 0.05, iterations: int = 20) -> AlignmentFit:
    """Robust rigid fit target ~ R source + t of corresponding points (N, 3), metres.

    yaw_only (default): R is a rotation about the world z axis (2-D Procrustes on xy, free
    translation in z), since both frames are gravity-aligned; else a full 3-D rotation (Kabsch).
    loss "huber": a RANSAC start from minimal subsets, then IRLS with Huber weights
    min(1, scale_m / r) until it settles (at most ``iterations`` - HARD_ITERATIONS steps), then up to
    HARD_ITERATIONS more with zero weight beyond INLIER_SCALES * scale_m (the inlier flag), so 30% of
    gross outliers (0.3-1 m off) have no influence on the result;
    "l2": plain weighted least squares. weights (N,) >= 0 (confidence of each correspondence).
    Rows with a NaN or zero weight are ignored; fewer than 3 usable rows -> InputError.
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or dst.shape != src.shape:
        raise InputError(f"alignment needs two (N, 3) point sets of the same shape, not {src.shape} and {dst.shape}")
    w = np.ones(src.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (src.shape[0],):
        raise InputError(f"alignment weights must be ({src.shape[0]},), not {w.shape}")
    if loss not in LOSSES:
        raise UsageError(f"loss {loss!r} is not one of {', '.join(LOSSES)}")
    if not np.isfinite(scale_m) or scale_m <= 0:
        raise UsageError(f"scale_m must be positive, not {scale_m}")
    if iterations < 1:
        raise UsageError(f"iterations must be at least 1, not {iterations}")
    use = np.all(np.isfinite(src), axis=1) & np.all(np.isfinite(dst), axis=1) & np.isfinite(w) & (w > 0)
    if np.count_nonzero(use) < 3:
        raise InputError(f"alignment needs at least 3 corresponding points, {np.count_nonzero(use)} are usable")
    s, d, w0 = src[use], dst[use], w[use]

    if loss == "l2":
        transform = _weighted_fit(s, d, w0, yaw_only)
        r = _residuals(transform, s, d)
        inside = np.ones(r.size, bool)
    else:
        transform = _ransac_start(s, d, w0, yaw_only, scale_m)
        hard = min(HARD_ITERATIONS, iterations)
        # Huber IRLS until it settles, then the same with the gross outliers at zero weight
        for limit, cut in ((iterations - hard, np.inf), (hard, INLIER_SCALES * scale_m)):
            for _ in range(limit):
                r = _residuals(transform, s, d)
                robust = np.minimum(1.0, scale_m / np.maximum(r, 1e-12))  # Huber: w = min(1, k / r)
                ww = w0 * np.where(r <= cut, robust, 0.0)
                if np.count_nonzero(ww) < 3:
                    break
                new = _weighted_fit(s, d, ww, yaw_only)
                change = np.abs(new.rotation - transform.rotation).max() + np.abs(new.translation - transform.translation).max()
                transform = new
                if change < CONVERGED:
                    break
        r = _residuals(transform, s, d)
        inside = r <= INLIER_SCALES * scale_m
    residual = np.full(src.shape[0], np.nan)
    residual[use] = r
    inlier = np.zeros(src.shape[0], bool)
    inlier[use] = inside
    ri = r[inside] if inside.any() else r
    return AlignmentFit(transform, residual, inlier, float(np.sqrt(np.mean(ri ** 2))), float(np.median(ri)))


# ---- drift over time ------------------------------------------------------------------------------
@dataclass(frozen=True)
class DriftTrack:
    """A slowly varying correction of the inertial system, applied after the global alignment.

    time (K,) knot times s (Kinect clock); yaw (K,) rad about the world z axis; translation (K, 3) m.
    At time t a point x maps to Rz(yaw(t)) @ x + translation(t): the yaw turns about the world
    origin of the scene frame, then the translation moves; between knots linear, held at the ends.
    """

    time: np.ndarray
    yaw: np.ndarray
    translation: np.ndarray

    def at(self, time) -> tuple[np.ndarray, np.ndarray]:
        """(T,) s -> yaw (T,) rad and translation (T, 3) m."""
        t = np.asarray(time, dtype=np.float64)
        yaw = np.interp(t, self.time, self.yaw)
        trans = np.stack([np.interp(t, self.time, self.translation[:, i]) for i in range(3)], axis=-1)
        return yaw, trans

    def apply(self, time, points, rotations=None):
        """points (T, N, 3) at times (T,) -> corrected points; with world rotations (T, N, 3, 3) also
        Rz(yaw(t)) @ rotations: returns points, or (points, rotations) when rotations are given."""
        yaw, trans = self.at(time)
        rz = yaw_matrix(yaw)  # (T, 3, 3)
        p = np.einsum("tij,tnj->tni", rz, np.asarray(points, dtype=np.float64)) + trans[:, None, :]
        if rotations is None:
            return p
        return p, np.einsum("tij,tnjk->tnik", rz, np.asarray(rotations, dtype=np.float64))

    def to_json(self) -> dict:
        return {"knots": int(self.time.size),
                "yaw_deg_range": [float(np.degrees(self.yaw.min())), float(np.degrees(self.yaw.max()))],
                "translation_m_max": float(np.linalg.norm(self.translation, axis=1).max())}


def _local_linear(t: np.ndarray, x: np.ndarray, w: np.ndarray, at: np.ndarray, sigma: float, min_spread: float,
                  slope_ridge: float = 0.0) -> np.ndarray:
    """Gaussian-weighted local linear regression of x (K, D) over t (K,) with weights w, at times
    ``at``; local constant where the weighted times spread less than ``min_spread`` (no slope to fit).
    Unbiased for a linear trend, also at the ends (a plain Gaussian average is not), with slope_ridge
    0; slope_ridge (units of t squared) shrinks each slope by var / (var + slope_ridge), var the weighted
    spread of the times: little inside a long take, most where the kernel is one-sided and short."""
    k = w[None, :] * np.exp(-0.5 * ((at[:, None] - t[None, :]) / sigma) ** 2)  # (A, K)
    total = k.sum(axis=1, keepdims=True)
    k = k / np.where(total > 0, total, 1.0)
    tm = k @ t  # (A,)
    dt = t[None, :] - tm[:, None]
    var = np.sum(k * dt * dt, axis=1)
    xm = k @ x  # (A, D)
    cov = np.einsum("ak,akd->ad", k * dt, x[None, :, :] - xm[:, None, :])
    slope = np.where((var > min_spread ** 2)[:, None], cov / np.maximum(var + slope_ridge, 1e-300)[:, None], 0.0)
    return xm + slope * (at - tm)[:, None]


def estimate_drift(time, source_points, target_points, weights, *, base: RigidTransform, window_s: float = 4.0,
                   time_constant_s: float = 20.0, scale_m: float = 0.05,
                   slope_ridge_s2: float = DRIFT_SLOPE_RIDGE_S2) -> DriftTrack:
    """The slow heading and position drift of the inertial system after the global alignment ``base``.

    time (T,) s; source_points (T, N, 3) inertial joints (mapped by ``base`` here), target_points
    (T, N, 3) the Kinect joints, weights (T, N) (0 = no observation). Windows window_s long, every
    window_s / 2 (half overlapping): a robust yaw + translation fit (estimate_rigid, scale_m) per
    window with at least MIN_WINDOW_POINTS observations. The window values are then smoothed by a
    Gaussian-weighted local linear regression over the window centres, each window weighted by its
    inlier count: time_constant_s is the Gaussian's standard deviation, so heading and position
    changes slower than about time_constant_s are followed and faster ones (a bad fit, jitter) are
    averaged away. Windows without enough points count zero and take their neighbours' values.
    The local slopes (drift rates) are shrunk by slope_ridge_s2 (_local_linear): a prior that the
    drift rate is small, which matters at a take's ends. Knots are the window centres. InputError when no
    window has enough observations.
    """
    t = np.asarray(time, dtype=np.float64)
    src = np.asarray(source_points, dtype=np.float64)
    dst = np.asarray(target_points, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if t.ndim != 1 or src.ndim != 3 or src.shape[0] != t.size or src.shape[2] != 3 or dst.shape != src.shape \
            or w.shape != src.shape[:2]:
        raise InputError(f"drift estimation needs time (T,), points (T, N, 3) twice and weights (T, N) of one "
                         f"length, not {t.shape}, {src.shape}, {dst.shape}, {w.shape}")
    if t.size == 0 or not np.all(np.isfinite(t)):
        raise InputError("drift estimation: the times must be finite and not empty")
    if not (np.isfinite(window_s) and window_s > 0 and np.isfinite(time_constant_s) and time_constant_s > 0):
        raise UsageError(f"window_s and time_constant_s must be positive, not {window_s}, {time_constant_s}")
    mapped = base.apply(src)
    hop = 0.5 * window_s
    centres = np.arange(t.min(), t.max() + hop, hop) if t.max() > t.min() else np.array([t.min()])
    yaw = np.zeros(centres.size)
    trans = np.zeros((centres.size, 3))
    votes = np.zeros(centres.size)
    order = np.argsort(t)
    ts = t[order]
    for i, c in enumerate(centres):
        a, b = np.searchsorted(ts, [c - 0.5 * window_s, c + 0.5 * window_s], side="left")
        rows = order[a:b]
        s, d, ww = mapped[rows].reshape(-1, 3), dst[rows].reshape(-1, 3), w[rows].reshape(-1)
        usable = np.isfinite(s).all(axis=1) & np.isfinite(d).all(axis=1) & np.isfinite(ww) & (ww > 0)
        if np.count_nonzero(usable) < MIN_WINDOW_POINTS:
            continue
        fit = estimate_rigid(s, d, ww, yaw_only=True, scale_m=scale_m)
        r = fit.transform.rotation
        yaw[i] = np.arctan2(r[1, 0], r[0, 0])
        trans[i] = fit.transform.translation
        votes[i] = fit.inlier.sum()
    if not votes.any():
        raise InputError(f"drift estimation: no {window_s:g} s window has {MIN_WINDOW_POINTS} valid "
                         "corresponding points")
    good = votes > 0
    yaw[good] = np.unwrap(yaw[good])
    values = np.column_stack([yaw, trans])
    smooth = _local_linear(centres[good], values[good], votes[good], centres, time_constant_s, window_s,
                           slope_ridge=slope_ridge_s2)
    return DriftTrack(centres, smooth[:, 0], smooth[:, 1:])

"""Time synchronisation of the inertial stream with the Kinect fits, from joint angular speeds.

The clock model: ``kinect_time = imu_time + offset_s + drift * (imu_time - reference_s)``: a constant
offset and a linear drift (two free-running clocks whose rates differ by a few tens of ppm), with
``offset_s`` taken at ``reference_s``, the middle of the overlap, where it is best determined.

The signals both systems share, each computed on the system's own frames:
- how fast each joint turns: the angle between a joint's local rotations in neighbouring frames, per
  second (for the root, its world rotation). It is blind to what differs between the two systems:
  the world frame and heading (a rigid frame change cancels in R_t^T R_t+1 for the root) and a
  segment's constant mounting or calibration error (for a local rotation C_p^T L C_j the angle
  between frames is that of L);
- with joint positions given, how the limbs move relative to the body: the velocities of the head,
  elbows, wrists, knees and ankles in the pelvis frame, R_pelvis^T (p_j - p_pelvis), blind to the
  world frame too; and the pelvis's vertical velocity (sitting down, standing up), the world's up
  axis being the same in both.
Differentiating noisy fits swamps small motions (3 deg of jitter per 30 Hz frame is 130 deg/s of
apparent turning), so every signal is low-passed before it is differentiated: a Gaussian of
LOWPASS_SIGMA_S over time (masked frames left out and the kernel renormalised, the same zero-phase
filter on both systems, so it shifts neither), then a central difference. Channels are weighted by
how much they move: within a group (angular speeds; velocities) the channels keep their raw
magnitudes, so a joint that hardly moves, whose Kinect channel is mostly noise, weighs little; each
group is scaled to unit total variance on each side, so the two groups weigh the same. The channels
are correlated together: one masked normalised cross-correlation over all of them (the covariance
summed over the channels over the sum of the variances, each term taken over the frames both
systems have at that lag), computed with FFTs on a uniform grid finer than the Kinect rate
(200 Hz: 5 ms steps; 50 Hz for takes of LONG_TAKE_S or more) and refined below one step by a
parabola through the peak and its neighbours.
Invalid or missing Kinect frames are masked out of every sum, never counted as zeros. A lag is only
considered where the two overlap by at least MIN_OVERLAP_S and by OVERLAP_FRACTION of the shorter
sequence: the search range follows the take.

Drift: the same search (within +-1 s of the global offset) in 4 to 8 consecutive windows of the
overlap, each at least ``DRIFT_WINDOW_MIN_S`` long; windows with a weak peak do not vote. A
Theil-Sen line through (window centre, offset) picks the windows that agree with it (within
``DRIFT_AGREEMENT_S``) and a least-squares line through those gives the drift. It is kept only when
at least 4 windows and 3/4 of the voters agree and it is below ``MAX_DRIFT``; otherwise (a short
take, windows that disagree) the drift stays 0 and ``windows`` is 1. With the drift kept, the Kinect
times are mapped back by it and the offset is refined over the whole overlap.

Confidence (0..1): with rho1 the normalised correlation at the peak and rho2 the highest other
local maximum outside +-PEAK_EXCLUSION_S of it (within the search range; 0 if none or negative),

    confidence = min(1, (rho1 - rho2) / 0.2) * min(1, rho1 / 0.5)     (0 when rho1 <= 0)

The margin rho1 - rho2 is what guards against picking the wrong peak: a correlation estimated over
a minute of motion with ~1 Hz content has a standard error of about 0.05, so a margin of 0.2 (four
of those) and a peak correlation of 0.5 or more get full confidence; a periodic motion (walking:
many near-equal peaks) or a weak correlation lowers it. A peak on the border of the search range
gets 0 (the true offset may lie outside it: widen ``max_offset_s``). The threshold that makes the
confidence a promise, CONFIDENCE_THRESHOLD, is calibrated on benchmarks/sync.py (README "Time sync"):
above it the offset was within 10 ms in at least 99% of the benchmark's cases. TimeSync keeps the
runner-up peaks (``candidates``) for the report.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from scipy import fft as sfft

from body.skeleton import JOINT_INDEX
from core.errors import InputError, UsageError

# Joints that both systems see well and that move in most takes: the trunk, the hips and knees
# (sitting down, standing up), the shoulders and elbows (reaching for the armrests). Wrists, hands,
# feet and the head are left out: the Kinect fits are least reliable there (small, often occluded).
DEFAULT_SYNC_JOINTS = tuple(JOINT_INDEX[name] for name in (
    "pelvis", "spine1", "left_hip", "right_hip", "left_knee", "right_knee",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
))
DEFAULT_GRID_HZ = 200.0  # 5 ms steps: below the Kinect's 33 ms frame, refined further by the parabola
MAX_GRID_SAMPLES = 2 ** 21  # the grid rate drops for sequences so long that 200 Hz would exceed this
MIN_OVERLAP_S = 1.0  # a correlation over less than this is not trusted (a movement or two at most)
OVERLAP_FRACTION = 0.5  # ... nor over less than this share of the shorter sequence
LOWPASS_SIGMA_S = 0.06  # the low-pass before differentiating: a Gaussian of this sigma (-3 dB near 3 Hz)
LOWPASS_COVERAGE = 0.5  # a smoothed frame needs this share of its kernel's weight on observed frames
# Joints whose motion relative to the pelvis carries the take: head, elbows, wrists, knees, ankles.
DEFAULT_LIMB_JOINTS = tuple(JOINT_INDEX[name] for name in (
    "head", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_knee", "right_knee",
    "left_ankle", "right_ankle",
))
CANDIDATES = 3  # runner-up peaks kept for the report
# Below this confidence the offset is not trusted (fuse stops): calibrated on benchmarks/sync.py, where
# at or above it at least 99% of the offsets were within 10 ms (README "Time sync").
CONFIDENCE_THRESHOLD = 0.94
TOLERANCE_S = 0.010  # the confidence is about the offset being within this of the truth
PEAK_FIT_S = 0.1  # the parabola that measures the peak's width is fitted over +-this around it
UNCERTAINTY_SCALE = 0.13  # raw standard errors are ~7x the measured errors: calibrated on benchmarks/sync.py
CLIP_MADS = 5.0  # a channel value beyond this many robust standard deviations from its median is clipped
GAP_STEPS = 1.5  # a time step longer than this many median steps is a gap (as ingest.smpl_fits)
PEAK_EXCLUSION_S = 0.5  # the runner-up peak is sought outside +-this around the best one
CONFIDENCE_MARGIN = 0.2  # peak minus runner-up for full confidence (module docstring)
CONFIDENCE_RHO = 0.5  # peak correlation for full confidence
MOTIONLESS_RAD_S = 0.01  # speed std below this (0.6 deg/s) is no motion: nothing to correlate
# Drift: windows of the overlap, each long enough to hold several distinct movements.
DRIFT_WINDOW_MIN_S = 30.0
DRIFT_MIN_WINDOWS = 4
DRIFT_MAX_WINDOWS = 8
DRIFT_SEARCH_S = 1.0  # each window searches +-this around the global offset
DRIFT_AGREEMENT_S = 0.010  # a window further than this from the fitted line disagrees
MIN_WINDOW_CONFIDENCE = 0.2  # a window whose own peak is weaker than this does not vote
MAX_DRIFT = 2e-3  # 2000 ppm: far beyond any quartz clock; a larger fitted slope is an artefact
REFINE_SEARCH_S = 0.1  # the final, drift-corrected pass searches +-this around the line's offset
# A take this long is correlated on a LONG_GRID_HZ grid: the low-passed signals hold nothing above a
# few Hz, the parabola refines each peak well below a step, and its offset rests on many movements.
# On a 10-minute capture (benchmarks/fusion.py) the offset error went from -0.19 to -0.16 ms, the time
# from 3.0 to 1.0 s.
LONG_TAKE_S = 120.0
LONG_GRID_HZ = 50.0


@dataclass(frozen=True)
class TimeSync:
    """kinect_time = imu_time + offset_s + drift * (imu_time - reference_s); times in seconds.

    offset_s: s at ``reference_s`` (IMU clock); drift: s per s (1e-6 = 1 ppm), 0 when not fitted;
    confidence: 0..1 (module docstring); peak_correlation: normalised correlation at the peak;
    method: "cross-correlation" or "user"; windows: the windows that fed the drift fit (1: none).
    """

    offset_s: float
    drift: float
    reference_s: float
    confidence: float
    peak_correlation: float
    method: str
    windows: int = 1
    candidates: tuple[tuple[float, float], ...] = ()  # runner-up peaks: (offset s, correlation), best first
    uncertainty_s: float = float("nan")  # the offset's standard error, s (nan: not estimated)
    on_border: bool = False  # the peak lies on the border of the search range (confidence 0)

    def to_kinect(self, imu_time: np.ndarray) -> np.ndarray:
        t = np.asarray(imu_time, dtype=np.float64)
        return t + self.offset_s + self.drift * (t - self.reference_s)

    def to_imu(self, kinect_time: np.ndarray) -> np.ndarray:
        # k = i (1 + d) + offset - d ref  =>  i = (k - offset + d ref) / (1 + d)
        k = np.asarray(kinect_time, dtype=np.float64)
        return (k - self.offset_s + self.drift * self.reference_s) / (1.0 + self.drift)

    def to_json(self) -> dict:
        return {
            "method": self.method, "offset_s": float(self.offset_s), "drift_ppm": float(self.drift * 1e6),
            "reference_s": float(self.reference_s), "confidence": float(self.confidence),
            "peak_correlation": float(self.peak_correlation), "windows": int(self.windows),
            "runner_up_peaks": [{"offset_s": o, "correlation": c} for o, c in self.candidates],
            "offset_uncertainty_s": float(self.uncertainty_s) if np.isfinite(self.uncertainty_s) else None,
            "peak_on_border": bool(self.on_border),
        }


def user_time_sync(offset_s: float, reference_s: float = 0.0) -> TimeSync:
    """A user-given offset (seconds, kinect = imu + offset), no drift: confidence 1."""
    if not np.isfinite(offset_s) or not np.isfinite(reference_s):
        raise UsageError(f"the time offset must be a finite number of seconds, not {offset_s}")
    return TimeSync(float(offset_s), 0.0, float(reference_s), 1.0, float("nan"), "user", 1)


# ---- the signal -----------------------------------------------------------------------------------
def _check_times(time_s: np.ndarray, what: str) -> np.ndarray:
    t = np.asarray(time_s, dtype=np.float64)
    if t.ndim != 1 or t.size < 2:
        raise InputError(f"{what}: times must be a 1-D array of at least 2 frames, not shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise InputError(f"{what}: time of frame {int(np.argmin(np.isfinite(t)))} is not finite")
    steps = np.diff(t)
    if np.any(steps <= 0):
        raise InputError(f"{what}: times must increase, frame {int(np.argmax(steps <= 0)) + 1} does not")
    return t


def _gap_limit(t: np.ndarray) -> float:
    return GAP_STEPS * float(np.median(np.diff(t)))


def angular_speed(time_s: np.ndarray, local_rotations: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(T,) s, (T, J, 3, 3) local rotation matrices -> (T, J) rad/s.

    The geodesic angle between a joint's rotations in the frames before and after, over their time
    difference (central); the first and last frames use the one neighbour they have. A frame that is
    invalid, non-finite, or next to an invalid frame or a time gap (a step longer than 1.5 median
    steps) is NaN: its difference would straddle missing data.
    """
    t = _check_times(time_s, "angular speed")
    r = np.asarray(local_rotations, dtype=np.float64)
    if r.ndim != 4 or r.shape[0] != t.size or r.shape[2:] != (3, 3):
        raise InputError(f"angular speed: rotations must be (T={t.size}, J, 3, 3), not {r.shape}")
    ok = np.all(np.isfinite(r), axis=(2, 3))  # (T, J)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != t.shape:
            raise InputError(f"angular speed: valid must be ({t.size},), not {valid.shape}")
        ok &= valid[:, None]
    link = np.diff(t) <= _gap_limit(t)  # link[i]: frames i and i+1 are neighbours without a gap
    n = t.size
    prev_i = np.concatenate([[0], np.arange(n - 1)])  # the frame before (itself for frame 0)
    next_i = np.concatenate([np.arange(1, n), [n - 1]])
    prev_ok = np.concatenate([[True], link])[:, None] & ok[prev_i]
    next_ok = np.concatenate([link, [True]])[:, None] & ok[next_i]
    usable = ok & prev_ok & next_ok
    # ||Ra - Rb||_F^2 = 8 sin^2(theta / 2): stable for small angles, unlike arccos of the trace
    diff = np.where(usable[..., None, None], r[next_i] - r[prev_i], 0.0)
    chord = np.sqrt(np.sum(diff * diff, axis=(2, 3)))
    angle = 2.0 * np.arcsin(np.clip(chord / np.sqrt(8.0), 0.0, 1.0))
    dt = (t[next_i] - t[prev_i])[:, None]
    return np.where(usable, angle / dt, np.nan)


def _lowpass(t: np.ndarray, x: np.ndarray, ok: np.ndarray, sigma_s: float) -> np.ndarray:
    """(T, C) values on frames ``t`` (about uniform) smoothed by a Gaussian of sigma_s seconds over
    the frames where ``ok`` (T,) (a kernel renormalised over the observed frames). NaN where less than
    LOWPASS_COVERAGE of the kernel's weight lies on observed frames, or where x is not finite."""
    from scipy.ndimage import gaussian_filter1d

    ok = ok & np.all(np.isfinite(x), axis=1)
    sigma = sigma_s / float(np.median(np.diff(t)))
    if sigma < 0.3:  # below a third of a frame the kernel is one frame: nothing to smooth
        return np.where(ok[:, None], x, np.nan)
    w = gaussian_filter1d(ok.astype(np.float64), sigma, mode="constant", truncate=3.0)
    num = gaussian_filter1d(np.where(ok[:, None], x, 0.0), sigma, axis=0, mode="constant", truncate=3.0)
    peak = gaussian_filter1d(np.ones(1), sigma, mode="constant", truncate=3.0)[0]  # a lone frame's own weight
    covered = (w >= LOWPASS_COVERAGE) & (w > peak * 1.000001)  # more than one observed frame under the kernel
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(covered[:, None], num / w[:, None], np.nan)


def _central_difference(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(T, C) -> d/dt by central differences (one-sided at the ends); NaN where a neighbour is NaN or
    a time gap (GAP_STEPS median steps) lies between."""
    n = t.size
    prev_i = np.concatenate([[0], np.arange(n - 1)])
    next_i = np.concatenate([np.arange(1, n), [n - 1]])
    link = np.diff(t) <= _gap_limit(t)
    linked = np.concatenate([[True], link]) & np.concatenate([link, [True]])
    dt = (t[next_i] - t[prev_i])[:, None]
    d = (x[next_i] - x[prev_i]) / dt
    return np.where(linked[:, None], d, np.nan)


def sync_channels(time_s: np.ndarray, local_rotations: np.ndarray, valid: np.ndarray | None = None,
                  joints: np.ndarray | None = None, *, rotation_joints=DEFAULT_SYNC_JOINTS,
                  limb_joints=DEFAULT_LIMB_JOINTS, sigma_s: float = LOWPASS_SIGMA_S) -> np.ndarray:
    """The signals the sync correlates (module docstring), (T, C) on the sequence's own frames, NaN
    where not observed: the low-passed angular speed of each of ``rotation_joints`` (rad/s), then,
    with ``joints`` (T, 24, 3) world positions, the low-passed velocities of ``limb_joints`` in the
    pelvis frame (3 each) and the pelvis's vertical velocity (m/s). Groups are scaled to unit total
    variance (``_normalise_groups``), channels within a group keep their relative magnitudes."""
    t = _check_times(time_s, "sync signals")
    r = np.asarray(local_rotations, dtype=np.float64)
    ok = np.ones(t.size, bool) if valid is None else np.asarray(valid, bool)
    ok = ok & np.all(np.isfinite(r), axis=(1, 2, 3))
    # The rotation matrices' nine entries are low-passed as they are: a mean of nearby rotations stays
    # within rounding of a rotation for the few degrees a 0.06 s kernel spans, and the angle between
    # two rotations is 2 asin(|Ra - Rb|_F / sqrt 8) (stable for small angles). Unlike quaternions, no
    # sign to keep continuous and no conversion (a third of the sync's time on an hour's take).
    rot = np.where(ok[:, None, None, None], r[:, list(rotation_joints)], 0.0).reshape(t.size, -1)
    m = _lowpass(t, rot, ok, sigma_s).reshape(t.size, -1, 9)
    n = t.size
    prev_i = np.concatenate([[0], np.arange(n - 1)])
    next_i = np.concatenate([np.arange(1, n), [n - 1]])
    chord = np.linalg.norm(m[next_i] - m[prev_i], axis=-1)  # NaN propagates from unobserved frames
    with np.errstate(invalid="ignore"):
        angle = 2.0 * np.arcsin(np.clip(chord / np.sqrt(8.0), 0.0, 1.0))
    speed = angle / (t[next_i] - t[prev_i])[:, None]
    link = np.diff(t) <= _gap_limit(t)
    speed[~(np.concatenate([[True], link]) & np.concatenate([link, [True]]))] = np.nan
    groups = [speed]
    if joints is not None:
        p = np.asarray(joints, dtype=np.float64)
        if p.shape != (t.size, 24, 3):
            raise InputError(f"sync signals: joints must be ({t.size}, 24, 3), not {p.shape}")
        ok_p = ok & np.all(np.isfinite(p), axis=(1, 2))
        root = np.where(ok[:, None, None], r[:, 0], np.eye(3))
        rel = np.einsum("tki,tjk->tji", root, np.nan_to_num(p[:, list(limb_joints)] - p[:, :1]))  # R0^T (p_j - p_0)
        values = np.concatenate([rel.reshape(t.size, -1), np.nan_to_num(p[:, 0, 2:3])], axis=1)
        groups.append(_central_difference(t, _lowpass(t, values, ok_p, sigma_s)))
    return np.concatenate([_normalise_group(g) for g in groups], axis=1)


def _normalise_group(x: np.ndarray) -> np.ndarray:
    """(T, C) one group of channels: each channel clipped to its median +- CLIP_MADS robust standard
    deviations (a gross bad fit, a limb flipped for a frame, is a spike of any height in a derivative:
    clipped, it weighs no more than a fast movement), its mean removed, and the group scaled to unit
    total variance over its finite frames (the channels keep their relative magnitudes)."""
    if np.isfinite(x).any():
        med = np.nanmedian(x, axis=0)
        scale = 1.4826 * np.nanmedian(np.abs(x - med), axis=0)
        limit = CLIP_MADS * np.where(scale > 0, scale, np.inf)
        with np.errstate(invalid="ignore"):
            x = np.clip(x, med - limit, med + limit)
    mean = np.nanmean(x, axis=0) if np.isfinite(x).any() else np.zeros(x.shape[1])
    centred = x - np.nan_to_num(mean)
    total = float(np.nansum(np.nanvar(x, axis=0))) if np.isfinite(x).any() else 0.0
    return centred / np.sqrt(total) if total > 0 else centred


@dataclass(frozen=True)
class _Signal:
    """A sequence's channels ready for gridding: times (T,), values (C, T) with 0 where not finite,
    finite (T,) every channel finite, link (T-1,) no time gap between neighbours. Prepared once and
    gridded by every search (an hour's take is searched a dozen times)."""

    t: np.ndarray
    values: np.ndarray
    finite: np.ndarray
    link: np.ndarray

    @classmethod
    def of(cls, t: np.ndarray, x: np.ndarray) -> "_Signal":
        finite = np.all(np.isfinite(x), axis=1)
        return cls(t, np.ascontiguousarray(np.where(finite[:, None], x, 0.0).T), finite,
                   np.diff(t) <= _gap_limit(t))

    def at_times(self, t: np.ndarray) -> "_Signal":
        return _Signal(t, self.values, self.finite, np.diff(t) <= _gap_limit(t))


def _to_grid(sig: _Signal, start: float, step: float, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The signal linearly interpolated onto start + step * arange(count).

    Returns (values (C, count) with 0 where masked, mask (count,) float): a grid point is masked
    unless both samples around it are finite in every channel and no time gap lies between them.
    """
    t = sig.t
    g = start + step * np.arange(count)
    left = np.searchsorted(t, g, side="right") - 1
    inside = (left >= 0) & (left < t.size - 1)
    exact_end = (left == t.size - 1) & (g == t[-1])
    left = np.clip(np.where(exact_end, t.size - 2, left), 0, t.size - 2)
    inside |= exact_end
    mask = inside & sig.finite[left] & sig.finite[left + 1] & sig.link[left]
    w = np.where(mask, np.clip((g - t[left]) / (t[left + 1] - t[left]), 0.0, 1.0), 0.0)
    values = sig.values[:, left] * np.where(mask, 1.0 - w, 0.0) + sig.values[:, left + 1] * w
    return values, mask.astype(np.float64)


def _masked_ncc(a: np.ndarray, ma: np.ndarray, b: np.ndarray, mb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Masked normalised cross-correlation of multi-channel signals, for every lag.

    a (J, Na), b (J, Nb) with masks ma (Na,), mb (Nb,) (1 = observed; masked values are 0). For lag l
    (index l mod n of the result, l in -(Na-1) .. Nb-1), over the pairs (i, i+l) both observed:
    ncc = sum_j cov(a_j, b_j) / sqrt(sum_j var(a_j) * sum_j var(b_j)). Returns (ncc (n,), count (n,)).
    """
    n = sfft.next_fast_len(a.shape[1] + b.shape[1] - 1, real=True)
    fma = np.conj(sfft.rfft(ma, n))
    fmb = sfft.rfft(mb, n)
    # corr(x, y)[l] = sum_i x[i] y[i + l] = irfft(conj(X) Y)[l mod n]; one joint at a time, so that
    # memory stays a few arrays of length n however many joints there are
    count = np.rint(sfft.irfft(fma * fmb, n))
    f_ab = np.zeros(n // 2 + 1, complex)
    f_aa = np.zeros(n // 2 + 1, complex)
    f_bb = np.zeros(n // 2 + 1, complex)
    sa_sb, sa_sa, sb_sb = np.zeros(n), np.zeros(n), np.zeros(n)
    for aj, bj in zip(a, b):
        fa = np.conj(sfft.rfft(aj, n))
        fb = sfft.rfft(bj, n)
        f_ab += fa * fb
        f_aa += np.conj(sfft.rfft(aj * aj, n))
        f_bb += sfft.rfft(bj * bj, n)
        s_a = sfft.irfft(fa * fmb, n)  # sum of a_j over the overlap at each lag
        s_b = sfft.irfft(fma * fb, n)
        sa_sb += s_a * s_b
        sa_sa += s_a * s_a
        sb_sb += s_b * s_b
    s_ab = sfft.irfft(f_ab, n)
    s_aa = sfft.irfft(f_aa * fmb, n)
    s_bb = sfft.irfft(fma * f_bb, n)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(count > 0, 1.0 / count, 0.0)
        cov = s_ab - sa_sb * inv
        var_a = s_aa - sa_sa * inv
        var_b = s_bb - sb_sb * inv
        ncc = cov / np.sqrt(var_a * var_b)
    ncc[~((var_a > 1e-9 * np.maximum(count, 1)) & (var_b > 1e-9 * np.maximum(count, 1)))] = np.nan
    return ncc, count


@dataclass(frozen=True)
class _Peak:
    offset_s: float  # refined lag, s
    rho1: float  # correlation at the peak
    rho2: float  # best correlation outside +-PEAK_EXCLUSION_S of it (nan: none)
    on_border: bool
    candidates: tuple[tuple[float, float], ...] = ()  # the runner-up local maxima: (offset s, correlation)
    uncertainty_s: float = float("inf")  # the offset's standard error (``_uncertainty``)

    @property
    def confidence(self) -> float:
        return _confidence(self.rho1, self.rho2, self.on_border, self.uncertainty_s)


def _confidence(rho1: float, rho2: float, on_border: bool, uncertainty_s: float = 0.0) -> float:
    """The margin over the runner-up peak (the right peak) times the chance that the offset is
    within TOLERANCE_S of the truth given its standard error (the right place on that peak)."""
    if on_border or not np.isfinite(rho1) or rho1 <= 0:
        return 0.0
    from math import erf, sqrt

    runner_up = max(float(rho2), 0.0) if np.isfinite(rho2) else 0.0
    margin = float(np.clip((rho1 - runner_up) / CONFIDENCE_MARGIN, 0.0, 1.0) * min(1.0, rho1 / CONFIDENCE_RHO))
    if not np.isfinite(uncertainty_s):
        return 0.0
    within = erf(TOLERANCE_S / (sqrt(2.0) * uncertainty_s)) if uncertainty_s > 0 else 1.0
    return margin * within


def _uncertainty(values: np.ndarray, k: int, step: float, rho1: float, overlap_s: float) -> tuple[float, float]:
    """(standard error of the peak's offset, s; the peak's width w, s). A parabola through the
    correlation within +-PEAK_FIT_S of the peak gives its curvature, the width of a Gaussian peak
    rho1 exp(-tau^2 / 2 w^2); the overlap holds N = overlap / (sqrt(2 pi) w) independent stretches of
    signal, and the peak of a correlation rho1 over N of them moves by about
    UNCERTAINTY_SCALE * w sqrt((1 - rho1^2) / (rho1^2 N)) (time-delay estimation)."""
    half = max(1, int(round(PEAK_FIT_S / step)))
    lo, hi = max(0, k - half), min(values.size, k + half + 1)
    y = values[lo:hi]
    x = (np.arange(lo, hi) - k) * step
    keep = np.isfinite(y)
    if keep.sum() < 3 or rho1 <= 0:
        return float("inf"), float("nan")
    a = np.polyfit(x[keep], y[keep], 2)[0]
    if not a < 0:
        return float("inf"), float("nan")
    width = float(np.sqrt(rho1 / (-2.0 * a)))
    n = max(overlap_s / (np.sqrt(2.0 * np.pi) * width), 1.0)
    rho = min(rho1, 0.999)
    return float(UNCERTAINTY_SCALE * width * np.sqrt((1.0 - rho * rho) / (rho * rho * n))), width


def _search(imu: _Signal, kin: _Signal, lo: float, hi: float, step: float, min_count: int,
            span: tuple[float, float] | None = None) -> _Peak | None:
    """The best offset tau in [lo, hi] (kinect = imu + tau) between the two signals, over IMU times in
    ``span`` (default: all). None when no lag has min_count grid points in common."""
    imu_t, kin_t = imu.t, kin.t
    i0, i1 = (imu_t[0], imu_t[-1]) if span is None else span
    i0, i1 = max(i0, imu_t[0]), min(i1, imu_t[-1])
    if i1 <= i0:
        return None
    na = int(np.floor((i1 - i0) / step)) + 1
    a, ma = _to_grid(imu, i0, step, na)
    # the Kinect grid: only the part that some lag in [lo, hi] can reach, on the IMU grid's phase + lo
    base = i0 + lo
    first = max(0, int(np.floor((kin_t[0] - base) / step)))
    last = int(np.ceil((min(kin_t[-1], i1 + hi) - base) / step))
    if last <= first:
        return None
    q0 = base + first * step
    b, mb = _to_grid(kin, q0, step, last - first + 1)
    ncc, count = _masked_ncc(a, ma, b, mb)
    n = ncc.size
    lags = np.arange(int(np.ceil((lo - (q0 - i0)) / step - 1e-9)), int(np.floor((hi - (q0 - i0)) / step + 1e-9)) + 1)
    lags = lags[(lags > -a.shape[1]) & (lags < b.shape[1])]
    if lags.size == 0:
        return None
    values = ncc[lags % n]
    values[count[lags % n] < min_count] = np.nan
    if not np.any(np.isfinite(values)):
        return None
    k = int(np.nanargmax(values))
    rho1 = float(values[k])
    shift = 0.0
    if 0 < k < values.size - 1 and np.isfinite(values[k - 1]) and np.isfinite(values[k + 1]):
        # the vertex of the parabola through the peak and its two neighbours
        y0, y1, y2 = values[k - 1], values[k], values[k + 1]
        curvature = y0 - 2.0 * y1 + y2
        if curvature < 0:
            shift = float(np.clip(0.5 * (y0 - y2) / curvature, -0.5, 0.5))
            rho1 = float(y1 - 0.25 * (y0 - y2) * shift)
    taus = (q0 - i0) + lags * step
    candidates = _runner_ups(values, taus, np.abs(taus - taus[k]) > PEAK_EXCLUSION_S)
    rho2 = candidates[0][1] if candidates else float("nan")
    on_border = k == 0 or k == values.size - 1 or not np.isfinite(values[k - 1]) or not np.isfinite(values[k + 1])
    uncertainty, _ = _uncertainty(values, k, step, rho1, float(count[lags[k] % n]) * step)
    return _Peak(float(taus[k] + shift * step), rho1, rho2, bool(on_border), candidates, uncertainty)


def _runner_ups(values: np.ndarray, taus: np.ndarray, far: np.ndarray) -> tuple[tuple[float, float], ...]:
    """The CANDIDATES highest local maxima of ``values`` where ``far``, best first, as (offset s,
    correlation), each at least PEAK_EXCLUSION_S from those before it. Local maxima, not any value:
    the main peak's own flank beyond the exclusion zone is no competing offset."""
    v = np.where(np.isfinite(values), values, -np.inf)
    left = np.concatenate([[-np.inf], v[:-1]])
    right = np.concatenate([v[1:], [-np.inf]])
    local = np.flatnonzero(far & np.isfinite(values) & (v >= left) & (v >= right))
    out: list[tuple[float, float]] = []
    for i in local[np.argsort(-values[local], kind="stable")]:
        if all(abs(taus[i] - o) > PEAK_EXCLUSION_S for o, _ in out):
            out.append((float(taus[i]), float(values[i])))
        if len(out) == CANDIDATES:
            break
    return tuple(out)


def _theil_sen(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Slope and intercept (at x = 0) of the Theil-Sen line: robust to a minority of bad points."""
    i, j = np.triu_indices(x.size, 1)
    slope = float(np.median((y[j] - y[i]) / (x[j] - x[i])))
    return slope, float(np.median(y - slope * x))


def estimate_time_sync(imu_time, imu_local_rotations, fit_time, fit_local_rotations, fit_valid, *,
                       imu_joints=None, fit_joints=None,
                       joints=DEFAULT_SYNC_JOINTS, max_offset_s: float | None = 10.0, fit_drift: bool = True,
                       grid_hz: float | None = None, initial_offset_s: float = 0.0) -> TimeSync:
    """Offset and drift of the Kinect clock against the IMU clock (module docstring for the method).

    imu_time (Ti,) s and imu_local_rotations (Ti, J>=24, 3, 3) (NaN frames are masked); fit_time (Tk,)
    s on the Kinect clock, fit_local_rotations (Tk, 24, 3, 3), fit_valid (Tk,) bool; imu_joints,
    fit_joints: (T, 24, 3) world joint positions of each (both or neither: the limb signals). The
    offset is sought in initial_offset_s +- max_offset_s (None: every lag with enough overlap);
    grid_hz: the correlation grid (default 200 Hz, lower for very long takes). Raises InputError
    when no Kinect frame is valid, when the overlap can be nowhere long enough, or when either
    signal is motionless.
    """
    imu_t = _check_times(imu_time, "IMU sequence")
    kin_t = _check_times(fit_time, "Kinect fits")
    joints = tuple(int(j) for j in joints)
    if not joints:
        raise UsageError("time sync needs at least one joint")
    imu_r = np.asarray(imu_local_rotations, dtype=np.float64)
    kin_r = np.asarray(fit_local_rotations, dtype=np.float64)
    for what, r, t in (("IMU sequence", imu_r, imu_t), ("Kinect fits", kin_r, kin_t)):
        if r.ndim != 4 or r.shape[0] != t.size or r.shape[2:] != (3, 3) or r.shape[1] <= max(joints):
            raise InputError(f"{what}: local rotations must be ({t.size}, 24, 3, 3) to match its "
                             f"{t.size} times, not {r.shape}")
    valid = np.asarray(fit_valid, dtype=bool)
    if valid.shape != kin_t.shape:
        raise InputError(f"Kinect fits: valid has shape {valid.shape}, the times ({kin_t.size},)")
    if not valid.any():
        raise InputError("Kinect fits: no valid frame, nothing to synchronise with")
    if max_offset_s is not None and (not np.isfinite(max_offset_s) or max_offset_s <= 0):
        raise UsageError(f"max_offset_s must be positive, not {max_offset_s}")

    if (imu_joints is None) != (fit_joints is None):
        raise UsageError("time sync takes the joint positions of both inputs or of neither")
    imu_speed = angular_speed(imu_t, imu_r[:, joints], None)
    kin_speed = angular_speed(kin_t, kin_r[:, joints], valid)
    for what, speed in (("IMU sequence", imu_speed), ("Kinect fits", kin_speed)):
        rows = speed[np.all(np.isfinite(speed), axis=1)]
        if rows.shape[0] < 3 or float(np.max(np.std(rows, axis=0))) < MOTIONLESS_RAD_S:
            raise InputError(f"{what}: the joints do not move (angular speed constant), so the clocks "
                             "cannot be synchronised from motion: give the offset (--offset SECONDS)")
    imu_sig = _Signal.of(imu_t, sync_channels(imu_t, imu_r, None, imu_joints, rotation_joints=joints))
    kin_sig = _Signal.of(kin_t, sync_channels(kin_t, kin_r, valid, fit_joints, rotation_joints=joints))

    # the widest lag range possible, then the requested one within it
    min_overlap = max(MIN_OVERLAP_S, OVERLAP_FRACTION * min(imu_t[-1] - imu_t[0], kin_t[-1] - kin_t[0]))
    reach_lo = kin_t[0] - imu_t[-1] + min_overlap
    reach_hi = kin_t[-1] - imu_t[0] - min_overlap
    if max_offset_s is None:
        lo, hi = reach_lo, reach_hi
    else:
        lo = max(reach_lo, initial_offset_s - max_offset_s)
        hi = min(reach_hi, initial_offset_s + max_offset_s)
    no_overlap = InputError(
        f"the IMU sequence ({imu_t[0]:.3f}..{imu_t[-1]:.3f} s) and the Kinect fits ({kin_t[0]:.3f}.."
        f"{kin_t[-1]:.3f} s) cannot overlap by {min_overlap:.2f} s of valid frames at any offset "
        f"within {initial_offset_s:g} +- {max_offset_s} s: give the offset (--offset SECONDS)")
    if hi < lo:
        raise no_overlap
    span = max(imu_t[-1] - imu_t[0], kin_t[-1] - kin_t[0])
    default = DEFAULT_GRID_HZ if span < LONG_TAKE_S else LONG_GRID_HZ
    rate = float(grid_hz) if grid_hz is not None else min(default, MAX_GRID_SAMPLES / span)
    if not np.isfinite(rate) or rate <= 0:
        raise UsageError(f"grid_hz must be positive, not {grid_hz}")
    step = 1.0 / rate
    min_count = int(np.ceil(min_overlap / step))

    peak = _search(imu_sig, kin_sig, lo, hi, step, min_count)
    if peak is None:
        raise no_overlap
    offset = peak.offset_s
    o0, o1 = max(imu_t[0], kin_t[0] - offset), min(imu_t[-1], kin_t[-1] - offset)
    reference = 0.5 * (o0 + o1)
    drift, windows, rho1 = 0.0, 1, peak.rho1
    count = min(DRIFT_MAX_WINDOWS, int((o1 - o0) // DRIFT_WINDOW_MIN_S))
    if fit_drift and count >= DRIFT_MIN_WINDOWS:
        edges = np.linspace(o0, o1, count + 1)
        centres, offsets = [], []
        for w0, w1 in pairwise(edges):
            p = _search(imu_sig, kin_sig, offset - DRIFT_SEARCH_S, offset + DRIFT_SEARCH_S, step,
                        int(np.ceil(OVERLAP_FRACTION * (w1 - w0) / step)), span=(w0, w1))
            if p is not None and p.confidence >= MIN_WINDOW_CONFIDENCE:
                centres.append(0.5 * (w0 + w1))
                offsets.append(p.offset_s)
        if len(centres) >= DRIFT_MIN_WINDOWS:
            c, o = np.array(centres) - reference, np.array(offsets)
            slope, _ = _theil_sen(c, o)
            agree = np.abs(o - np.median(o - slope * c) - slope * c) <= DRIFT_AGREEMENT_S
            if agree.sum() >= DRIFT_MIN_WINDOWS and agree.sum() >= 0.75 * len(centres):
                d, off = np.polyfit(c[agree], o[agree], 1)
                if abs(d) <= MAX_DRIFT:
                    drift, windows = float(d), int(agree.sum())
                    # refine over the whole overlap with the Kinect times mapped back by the drift
                    provisional = TimeSync(float(off), drift, reference, 0.0, 0.0, "cross-correlation")
                    mapped = provisional.to_imu(kin_t) + off
                    p = _search(imu_sig, kin_sig.at_times(mapped), off - REFINE_SEARCH_S, off + REFINE_SEARCH_S,
                                step, min_count)
                    offset = off if p is None or p.on_border else off + (p.offset_s - off) * (1.0 + drift)
                    rho1 = rho1 if p is None else max(rho1, p.rho1)
    confidence = _confidence(rho1, peak.rho2, peak.on_border, peak.uncertainty_s)
    return TimeSync(float(offset), drift, float(reference), confidence, float(rho1), "cross-correlation", windows,
                    peak.candidates, peak.uncertainty_s, peak.on_border)

"""Local motion phases: one phase per contact body part, computed from its binary contact signal.

Two methods, both over a (T, K) contact signal (T frames, K body parts, True = in contact):

- ``"starke"`` (the default): the local motion phases of Starke, Zhao, Komura and Zaman, "Local
  motion phases for learning multi-contact character movements" (SIGGRAPH 2020), which the COUCH
  paper cites for its hand phases. Each frame gets a 2-D vector ``a * (sin(phi), cos(phi))``: a
  sinusoid ``a sin(2 pi f tau + phi) + b`` is fitted to the standardised contact signal over a
  window centred on the frame (tau: seconds from the frame), and phi is the fitted sinusoid's phase
  at the frame itself. phi advances continuously from frame to frame at about 2 pi f per second; a
  contact that changes nowhere in the window is fitted by the offset alone, so the amplitude is 0
  there (no phase). Output (T, K, 2).
- ``"ramp"``: what the published COUCH code computes instead (shared/docs/couch.md): one scalar per
  body part that ramps linearly from 0 to 1 between consecutive key frames (the first sitting
  frame, every contact onset, every release), 0 before the first key frame and from the last one
  on. Output (T, K).

Why the SIGGRAPH 2020 phases are the default: the project follows the paper where the paper and the
published code differ, and the paper states its phases are the SIGGRAPH 2020 local motion phases.
They also carry what the ramp cannot: the amplitude says whether a contact change is near (the ramp
runs on at the same slope through a hand resting for ten seconds), the (sin, cos) pair has no jump
where the ramp drops from 1 to 0, and a frame's phase depends on half a window of future contacts,
where the ramp's slope is 1 / the distance to the next onset or release, however far ahead. The
ramp is kept so that features match checkpoints trained with the published code.

Phase convention: phi = 0 where the fitted sinusoid rises through its offset. A sinusoid fitted to a
contact cycle peaks in the middle of the contact (phi = pi / 2 there) and is lowest in the middle of
the free spell (phi = -pi / 2), so for a contact held half of each cycle phi = 0 sits at the contact
onset and phi = pi at the release (within a few degrees, tests/test_phases.py); a contact held a
share d of each cycle begins at about phi = pi / 2 - pi d. The onset of a contact that starts at
frame n (contact[n - 1] False, contact[n] True) is placed at n - 1/2, halfway between the samples.
phi's rate and anchoring mean something only where the amplitude is well above 0; where it is 0 the
angle is arbitrary and the vector is 0.

The fit, frame by frame and vectorised over all frames and parts:
1. Standardise (``PhaseSettings.standardise``): "balanced" maps the contact c in {0, 1} to 2c - 1,
   the standardised form of a contact held half of the time; "window" subtracts each window's mean
   and divides by its standard deviation (0 where the window is constant).
2. For every frequency of a geometric grid (``min_frequency_hz`` .. ``max_frequency_hz``) the best
   sin / cos / offset combination is a 3-parameter linear least-squares fit; its residual, for all
   frames at once, is |y|^2 - p^T G^-1 p with p the window's projections on the three basis signals
   and G their Gram matrix (computed as |y|^2 - |Q^T y|^2 with Q an orthonormal basis of the three;
   the same for every frame: the ends of the take are padded with the first and last contact
   state, i.e. that state is taken to hold on).
3. The grid frequency with the least residual is refined by a parabola through the residuals of it
   and its two neighbours (in log frequency), and the sinusoid is fitted once more at the refined
   frequency; its sin and cos weights (A, B) give a = |(A, B)| and phi = atan2(B, A).

The paper fits the same four parameters (amplitude, frequency, shift, offset) per frame over a
window of about a second by minimising the fit error numerically; the grid plus least squares here
finds the least-squares fit over the whole frequency range (to the refined grid's resolution)
deterministically, with no starting guess to get stuck at, in O(T x window x grid). Frequencies
below half a cycle per window are left out: over the window such a sinusoid is a nearly straight
line, and the fit would trade amplitude for slope without bound.

At run time the centred window needs half a window of future contacts: the synthesis predicts
phases (ControlNet's phase updates) instead of computing them; this module builds training
features and ground truth from recorded contacts.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from core.errors import InputError, UsageError

PHASE_METHODS = ("starke", "ramp")
DEFAULT_PHASE_METHOD = "starke"
# Values per frame and body part of each method: the 2-D phase vector or the scalar ramp.
PHASE_WIDTHS = {"starke": 2, "ramp": 1}
STANDARDISATIONS = ("balanced", "window")
MIN_WINDOW_SAMPLES = 5  # fewer samples than this cannot tell a sinusoid's four parameters from noise
CHUNK_FRAMES = 8192  # frames fitted at once: about 10 MB of work arrays per body part at a 31-sample window


@dataclass(frozen=True)
class PhaseSettings:
    """Settings of the sinusoid fit (the "starke" method).

    Defaults, and why:
    - window_s 1.0: the paper fits over a window of about a second, centred on the frame: long enough
      to hold a whole step or hand-contact cycle, short enough to follow changes of pace within
      about one cycle.
    - min_frequency_hz 0.5: half a cycle per 1 s window, the slowest sinusoid that is still a curve
      over the window (slower ones are near-straight lines whose amplitude is unbounded); contact
      cycles slower than about 1.5 s are seen one change at a time.
    - max_frequency_hz 4.0: faster than any repeated hand or foot contact (a sprint's steps come at
      under 2.5 Hz per foot); it must stay below half the frame rate.
    - frequency_steps 48: a geometric grid, 4.5 % between neighbours at the defaults, refined
      between grid points by a parabola.
    - standardise "balanced": c -> 2c - 1, so that the amplitude is local and grows smoothly as a
      contact change enters the window. "window" (each window to zero mean and unit variance) is
      the same for a window that holds as much contact as not, but divides by a deviation that
      jumps from 0 to 0.18 when a single changed sample enters a 31-sample window (at a contact
      onset the amplitude then leaps from 0 to 1.13 in one frame, against 0.40 balanced, and peaks
      at 1.91 against 1.60); standardising over the whole take
      would make a frame's phase depend on how much contact the rest of the take holds.
    """

    window_s: float = 1.0
    min_frequency_hz: float = 0.5
    max_frequency_hz: float = 4.0
    frequency_steps: int = 48
    standardise: str = "balanced"

    def __post_init__(self) -> None:
        values = (self.window_s, self.min_frequency_hz, self.max_frequency_hz)
        if not all(isinstance(v, (int, float)) and np.isfinite(v) for v in values):
            raise UsageError(f"phase settings must be finite numbers: {self}")
        if self.window_s <= 0:
            raise UsageError(f"window_s must be positive, not {self.window_s}")
        if not 0 < self.min_frequency_hz < self.max_frequency_hz:
            raise UsageError(f"frequencies must satisfy 0 < min_frequency_hz < max_frequency_hz, not "
                             f"{self.min_frequency_hz} and {self.max_frequency_hz}")
        if self.min_frequency_hz * self.window_s < 0.5 - 1e-9:
            raise UsageError(f"min_frequency_hz {self.min_frequency_hz} gives less than half a cycle per "
                             f"{self.window_s} s window, where a sinusoid is a near-straight line of unbounded "
                             "amplitude")
        if not isinstance(self.frequency_steps, int) or self.frequency_steps < 3:
            raise UsageError(f"frequency_steps must be an integer of at least 3, not {self.frequency_steps!r}")
        if self.standardise not in STANDARDISATIONS:
            raise UsageError(f"standardise must be one of {', '.join(STANDARDISATIONS)}, not {self.standardise!r}")


@dataclass(frozen=True)
class LocalPhaseFit:
    """The fitted sinusoid of every frame and body part (T frames, K parts).

    amplitude: (T, K) a >= 0, in units of the standardised contact signal (a contact held half of
      each cycle gives about 4 / pi, the fundamental of a square wave of height 2).
    angle_rad: (T, K) phi in (-pi, pi], the phase at the frame (convention in the module docstring).
    frequency_hz: (T, K) f of the fit (the grid's lowest where the window is constant).
    offset: (T, K) b, the fitted sinusoid's offset.
    rms_error: (T, K) root-mean-square residual of the fit over the window.
    """

    amplitude: np.ndarray
    angle_rad: np.ndarray
    frequency_hz: np.ndarray
    offset: np.ndarray
    rms_error: np.ndarray
    settings: PhaseSettings

    @property
    def vectors(self) -> np.ndarray:
        """(T, K, 2) the local phases a * (sin(phi), cos(phi))."""
        return self.amplitude[..., None] * np.stack([np.sin(self.angle_rad), np.cos(self.angle_rad)], axis=-1)


def _contact_array(contact) -> np.ndarray:
    """(T, K) bool from a bool or 0/1 array; anything else is refused."""
    c = np.asarray(contact)
    if c.ndim != 2:
        raise UsageError(f"contact must be a (T, K) array of frames by body parts, not shape {c.shape}")
    if c.dtype == bool:
        return c
    if c.dtype.kind not in "iuf":
        raise UsageError(f"contact must be bool or 0/1 numbers, not {c.dtype}")
    bad = ~np.isfinite(c) if c.dtype.kind == "f" else np.zeros(c.shape, bool)
    if bad.any():
        t, k = np.argwhere(bad)[0]
        raise InputError(f"contact is not finite at frame {t}, body part {k}")
    bad = (c != 0) & (c != 1)
    if bad.any():
        t, k = np.argwhere(bad)[0]
        raise InputError(f"contact must be 0 or 1, not {c[t, k]} at frame {t}, body part {k}")
    return c.astype(bool)


def _check_fps(fps) -> float:
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.integer, np.floating)) or not np.isfinite(fps) \
            or fps <= 0:
        raise UsageError(f"fps must be a positive number, not {fps!r}")
    return float(fps)


def _windows(c: np.ndarray, half: int) -> np.ndarray:
    """(T, K) bool -> (T, K, 2 half + 1) a view of each frame's window t - half .. t + half, the ends
    padded with the first and last state."""
    padded = np.pad(c.astype(np.float64), ((half, half), (0, 0)), mode="edge")
    return sliding_window_view(padded, 2 * half + 1, axis=0)


def _standardise(y: np.ndarray, how: str) -> np.ndarray:
    """(n, K, W) windows of 0/1 -> the standardised windows (module docstring, step 1)."""
    if how == "balanced":
        return 2.0 * y - 1.0
    mean = y.mean(axis=-1, keepdims=True)
    std = y.std(axis=-1, keepdims=True)
    varies = std > 1e-9
    return np.where(varies, (y - mean) / np.where(varies, std, 1.0), 0.0)


def _basis(angle: np.ndarray) -> np.ndarray:
    """(..., W) angles -> (..., W, 3) the basis signals sin, cos and 1."""
    return np.stack([np.sin(angle), np.cos(angle), np.ones_like(angle)], axis=-1)


def _fit_chunk(y: np.ndarray, tau: np.ndarray, freqs: np.ndarray) -> tuple[np.ndarray, ...]:
    """(n, K, W) windows -> per frame and part: amplitude, angle, frequency, offset, rms error (each (n, K))."""
    # An orthonormal basis Q_f (W, 3) of each grid frequency's sin, cos and 1 (QR): the least-squares
    # residual |y|^2 - p^T G^-1 p (p the projections on the basis, G its Gram matrix) is |y|^2 - |Q_f^T y|^2,
    # so one matrix product gives the residual of every frame, part and frequency.
    ortho = np.linalg.qr(_basis(2.0 * np.pi * freqs[:, None] * tau))[0]  # (F, W, 3)
    n, k, w = y.shape
    z = (y.reshape(n * k, w) @ ortho.transpose(1, 0, 2).reshape(w, -1)).reshape(n, k, freqs.size, 3)
    energy = np.einsum("nkw,nkw->nk", y, y)
    residual = energy[..., None] - np.einsum("nkfa,nkfa->nkf", z, z)
    # a constant window is the offset alone: no frequency to choose (its residuals are all rounding)
    constant = np.ptp(y, axis=-1) == 0
    best = np.where(constant, 0, np.argmin(residual, axis=-1))
    # parabola through the residuals of the best grid point and its neighbours, in log frequency
    mid = np.clip(best, 1, freqs.size - 2)
    r0, r1, r2 = (np.take_along_axis(residual, (mid + d)[..., None], axis=-1)[..., 0] for d in (-1, 0, 1))
    curvature = r0 - 2.0 * r1 + r2
    convex = curvature > 1e-12 * np.maximum(energy, 1.0)
    shift = np.clip(np.where(convex, 0.5 * (r0 - r2) / np.where(convex, curvature, 1.0), 0.0), -1.0, 1.0)
    log_f = np.log(freqs)
    interior = (best >= 1) & (best <= freqs.size - 2) & ~constant
    frequency = np.exp(np.where(interior, log_f[mid] + shift * (log_f[1] - log_f[0]), log_f[best]))
    # the final fit at the refined frequency, one 3 x 3 system per frame and part
    basis = _basis(2.0 * np.pi * frequency[..., None] * tau)  # (n, K, W, 3)
    basis_t = np.swapaxes(basis, -1, -2)  # (n, K, 3, W)
    coef = np.linalg.solve(basis_t @ basis, basis_t @ y[..., None])[..., 0]  # normal equations G c = B^T y
    fitted = (basis @ coef[..., None])[..., 0]
    coef[constant] = 0.0
    coef[..., 2][constant] = y[..., 0][constant]
    fitted = np.where(constant[..., None], y, fitted)
    rms = np.sqrt(np.mean((y - fitted) ** 2, axis=-1))
    sin_w, cos_w, offset = coef[..., 0], coef[..., 1], coef[..., 2]
    # a sin(wt + phi) = a cos(phi) sin(wt) + a sin(phi) cos(wt): A = a cos(phi), B = a sin(phi)
    return np.hypot(sin_w, cos_w), np.arctan2(cos_w, sin_w), frequency, offset, rms


def fit_local_phases(contact, fps: float, settings: PhaseSettings | None = None) -> LocalPhaseFit:
    """The SIGGRAPH 2020 local phases of a (T, K) contact signal sampled at ``fps``, with the fit's state.

    contact: (T, K) bool (or 0/1 numbers), True where body part k is in contact at frame t.
    Returns a LocalPhaseFit of (T, K) arrays; ``.vectors`` is the (T, K, 2) local phase.
    """
    settings = settings or PhaseSettings()
    if not isinstance(settings, PhaseSettings):
        raise UsageError(f"settings must be a PhaseSettings, not {type(settings).__name__}")
    c = _contact_array(contact)
    fps = _check_fps(fps)
    half = round(settings.window_s * fps / 2.0)
    if 2 * half + 1 < MIN_WINDOW_SAMPLES:
        raise UsageError(f"a {settings.window_s} s window at {fps} fps holds {2 * half + 1} samples; the fit needs "
                         f"at least {MIN_WINDOW_SAMPLES}")
    if settings.max_frequency_hz >= fps / 2.0:
        raise UsageError(f"max_frequency_hz {settings.max_frequency_hz} must be below half the frame rate "
                         f"({fps / 2.0} Hz)")
    freqs = np.geomspace(settings.min_frequency_hz, settings.max_frequency_hz, settings.frequency_steps)
    tau = np.arange(-half, half + 1) / fps
    t, k = c.shape
    out = [np.zeros((t, k)) for _ in range(5)]
    if t == 0:
        return LocalPhaseFit(*out, settings)
    windows = _windows(c, half)
    for start in range(0, t, CHUNK_FRAMES):
        part = _fit_chunk(_standardise(windows[start:start + CHUNK_FRAMES], settings.standardise), tau, freqs)
        for whole, piece in zip(out, part):
            whole[start:start + CHUNK_FRAMES] = piece
    amplitude, angle, frequency, offset, rms = out
    return LocalPhaseFit(amplitude, angle, frequency, offset, rms, settings)


def ramp_phases(contact, *, first_sitting_frame: int | None = None) -> np.ndarray:
    """The published COUCH code's local phase: (T, K) contact -> (T, K) ramps in [0, 1).

    Key frames of body part k: ``first_sitting_frame`` (when given), every onset (the first frame of
    a contact) and every release (the first frame after it). Between consecutive key frames
    k0 < k1 the phase is (t - k0) / (k1 - k0): 0 at k0, approaching 1 just before k1, where it
    starts again at 0. Before the first key frame and from the last one on it is 0. A contact
    already held at frame 0 has no onset in the take (its start was not seen).
    """
    c = _contact_array(contact)
    t, k = c.shape
    if first_sitting_frame is not None:
        if isinstance(first_sitting_frame, bool) or not isinstance(first_sitting_frame, (int, np.integer)):
            raise UsageError(f"first_sitting_frame must be a frame index, not {first_sitting_frame!r}")
        if not 0 <= first_sitting_frame < t:
            raise UsageError(f"first_sitting_frame {first_sitting_frame} is outside the take's {t} frames")
    frames = np.arange(t)
    out = np.zeros((t, k))
    changes = np.diff(c.astype(np.int8), axis=0) != 0  # (T - 1, K): True where frame i + 1 differs from frame i
    for part in range(k):
        keys = set((np.flatnonzero(changes[:, part]) + 1).tolist())
        if first_sitting_frame is not None:
            keys.add(int(first_sitting_frame))
        keys = np.array(sorted(keys), dtype=np.int64)
        if keys.size < 2:
            continue
        seg = np.searchsorted(keys, frames, side="right") - 1  # the last key frame at or before each frame
        inside = (seg >= 0) & (seg < keys.size - 1)
        k0 = keys[np.clip(seg, 0, keys.size - 2)]
        k1 = keys[np.clip(seg + 1, 1, keys.size - 1)]
        out[inside, part] = (frames[inside] - k0[inside]) / (k1[inside] - k0[inside])
    return out


def local_phases(contact, fps: float, *, method: str = DEFAULT_PHASE_METHOD, settings: PhaseSettings | None = None,
                 first_sitting_frame: int | None = None) -> np.ndarray:
    """Local phases of a (T, K) contact signal: (T, K, 2) for "starke" (default), (T, K) for "ramp".

    ``settings`` belongs to "starke", ``first_sitting_frame`` to "ramp"; passing one to the other
    method is refused, so that a caller never believes an option took effect when it did not.
    """
    if method == "starke":
        if first_sitting_frame is not None:
            raise UsageError("first_sitting_frame is a key frame of the ramp phases; the starke phases do not use it")
        return fit_local_phases(contact, fps, settings).vectors
    if method == "ramp":
        if settings is not None:
            raise UsageError("PhaseSettings configure the starke sinusoid fit; the ramp phases have none")
        _check_fps(fps)
        return ramp_phases(contact, first_sitting_frame=first_sitting_frame)
    raise UsageError(f"phase method must be one of {', '.join(PHASE_METHODS)}, not {method!r}")

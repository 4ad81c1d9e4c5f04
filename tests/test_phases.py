"""Local motion phases (synth.phases) on synthetic contact signals whose phase is known.

Ground truth: square waves of known period, duty and first onset; a contact held half of each
cycle has its onsets at phi = 0 and releases at phi = pi, a contact begins at frame n - 1/2 when
frame n is its first contact frame (the convention in synth.phases' docstring).
"""
from __future__ import annotations

import numpy as np
import pytest

from core.errors import InputError, UsageError
from synth import phases
from synth.phases import (
    DEFAULT_PHASE_METHOD,
    PHASE_WIDTHS,
    PhaseSettings,
    fit_local_phases,
    local_phases,
    ramp_phases,
)

TWO_PI = 2.0 * np.pi


def square_wave(frames: int, period_frames: float, first_onset: int, duty: float = 0.5) -> np.ndarray:
    """(T,) bool: contact on from each onset first_onset + i * period for duty * period frames."""
    t = np.arange(frames)
    return ((t - first_onset) % period_frames) < duty * period_frames


def onsets(c: np.ndarray) -> np.ndarray:
    """First contact frames of a (T,) signal (a contact held at frame 0 has no onset)."""
    return np.flatnonzero(np.diff(c.astype(int)) == 1) + 1


def wrapped_deg(angle_rad: np.ndarray) -> np.ndarray:
    return np.degrees(np.angle(np.exp(1j * np.asarray(angle_rad))))


@pytest.mark.parametrize("fps", [30.0, 60.0])
@pytest.mark.parametrize("period_s", [0.4, 0.6, 1.0, 1.5])
def test_square_wave_phase_advances_at_its_rate_and_crosses_zero_at_onsets(fps, period_s):
    frames = int(12 * fps)
    first = int(0.23 * fps)
    c = square_wave(frames, period_s * fps, first)
    fit = fit_local_phases(c[:, None], fps)
    u = np.unwrap(fit.angle_rad[:, 0])
    inner = np.arange(int(fps), frames - int(fps))  # a second away from either end (edge padding)
    on = onsets(c)
    on = on[(on > inner[0]) & (on < inner[-1])]
    # zero crossings at the onsets, placed half a frame before the first contact frame
    at_onsets = np.interp(on - 0.5, np.arange(frames), u)
    assert np.max(np.abs(wrapped_deg(at_onsets))) < 3.0
    # the phase tracks the ideal 2 pi / period per second within a few degrees on every frame (a
    # cycle longer than the 1 s window is seen one change at a time: less even between changes)
    ideal = at_onsets[0] + TWO_PI * (inner - (on[0] - 0.5)) / (period_s * fps)
    assert np.max(np.abs(np.degrees(u[inner] - ideal))) < (5.0 if period_s <= 1.0 else 10.0)
    rate = (u[inner[-1]] - u[inner[0]]) / ((inner[-1] - inner[0]) / fps)
    assert rate == pytest.approx(TWO_PI / period_s, rel=0.01)
    # a steady cycle has a steady, non-zero amplitude (the square wave's fundamental is 4 / pi)
    assert fit.amplitude[inner, 0].min() > 1.0
    if period_s <= 1.0:  # the window holds a whole cycle: the fitted frequency is the cycle's
        assert np.median(fit.frequency_hz[inner, 0]) == pytest.approx(1.0 / period_s, rel=0.05)
        assert np.median(fit.amplitude[inner, 0]) == pytest.approx(4.0 / np.pi, rel=0.05)


def test_releases_sit_at_pi_and_a_short_contact_starts_earlier_in_the_cycle():
    fps, period = 30.0, 30
    half = square_wave(400, period, 10)
    fit = fit_local_phases(half[:, None], fps)
    u = np.unwrap(fit.angle_rad[:, 0])
    releases = np.flatnonzero(np.diff(half.astype(int)) == -1) + 1
    releases = releases[(releases > 40) & (releases < 360)]
    assert np.max(np.abs(wrapped_deg(np.interp(releases - 0.5, np.arange(400), u) - np.pi))) < 3.0
    # a contact held 30 % of each cycle: the sinusoid peaks mid-contact (exactly, by symmetry), so
    # the onset comes at about pi/2 - 0.3 pi
    short = square_wave(400, period, 10, duty=0.3)
    fit = fit_local_phases(short[:, None], fps)
    u = np.unwrap(fit.angle_rad[:, 0])
    on = onsets(short)
    on = on[(on > 40) & (on < 360)]
    mid = on + 0.3 * period / 2 - 0.5
    assert np.max(np.abs(wrapped_deg(np.interp(mid, np.arange(400), u) - np.pi / 2))) < 0.5
    expected = np.pi / 2 - 0.3 * np.pi
    assert np.max(np.abs(wrapped_deg(np.interp(on - 0.5, np.arange(400), u) - expected))) < 8.0


def test_constant_contacts_have_no_phase():
    c = np.zeros((200, 3), bool)
    c[:, 1] = True
    c[:, 2] = [True] * 120 + [False] * 80  # constant except near frame 120
    for how in ("balanced", "window"):
        fit = fit_local_phases(c, 30.0, PhaseSettings(standardise=how))
        assert np.all(fit.amplitude[:, :2] == 0.0)
        assert np.all(fit.vectors[:, :2] == 0.0)
        far = np.r_[0:100, 141:200]  # farther than half a window (15 frames) from the change
        assert np.all(fit.amplitude[far, 2] < 1e-12)
        assert fit.amplitude[105:135, 2].min() > 0.3
        assert np.all(fit.rms_error[:, :2] == 0.0)


def test_single_contact_change_is_anchored_at_the_change():
    c = np.zeros((300, 1), bool)
    c[100:200] = True  # onset at 99.5, release at 199.5
    fit = fit_local_phases(c, 30.0)
    u = fit.angle_rad[:, 0]
    # frames 85..114 hold the onset in their window, 185..214 the release
    assert abs(wrapped_deg(np.interp(99.5, np.arange(85, 115), np.unwrap(u[85:115])))) < 3.0
    assert abs(wrapped_deg(np.interp(199.5, np.arange(185, 215), np.unwrap(u[185:215])) - np.pi)) < 3.0
    # the phase advances (never runs backwards) while the change is in the window
    assert np.all(np.diff(np.unwrap(u[86:115])) > 0)
    assert np.all(fit.amplitude[116:184, 0] < 1e-12)


def test_a_change_of_period_is_followed_within_one_period():
    fps = 30.0
    fast, slow, change = 18, 36, 300  # 0.6 s cycles, then 1.2 s cycles from frame 300
    t = np.arange(660)
    c = np.where(t < change, (t % fast) < fast / 2, ((t - change) % slow) < slow / 2)
    fit = fit_local_phases(c[:, None], fps)
    u = np.unwrap(fit.angle_rad[:, 0])
    on = onsets(c)
    settled = on[(on >= change + slow + 15) & (on < 640)]  # one slow period and half a window on
    assert settled.size >= 6
    at = np.interp(settled - 0.5, t, u)
    assert np.max(np.abs(wrapped_deg(at))) < 5.0
    # one full turn per slow cycle, and the fitted frequency is the slow cycle's
    assert np.diff(at) == pytest.approx(np.full(settled.size - 1, TWO_PI), abs=np.radians(5.0))
    frames = np.arange(settled[0], settled[-1])
    assert np.median(fit.frequency_hz[frames, 0]) == pytest.approx(fps / slow, rel=0.15)
    before = on[(on > 30) & (on < change - 15)]
    assert np.max(np.abs(wrapped_deg(np.interp(before - 0.5, t, u)))) < 5.0
    assert np.median(fit.frequency_hz[40:change - 20, 0]) == pytest.approx(fps / fast, rel=0.05)


def test_several_body_parts_at_once_match_one_at_a_time():
    fps = 30.0
    c = np.stack([square_wave(300, 15, 3), square_wave(300, 27, 11), np.ones(300, bool)], axis=1)
    together = fit_local_phases(c, fps).vectors
    for k in range(3):
        alone = fit_local_phases(c[:, k:k + 1], fps).vectors
        np.testing.assert_allclose(together[:, k:k + 1], alone, atol=1e-9)


def test_the_same_motion_at_another_frame_rate_gives_the_same_phase():
    period_s, first_s = 0.8, 0.3
    results = {}
    for fps in (30.0, 60.0):
        c = square_wave(int(10 * fps), period_s * fps, int(first_s * fps))
        results[fps] = fit_local_phases(c[:, None], fps).angle_rad[:, 0]
    # frame 2i at 60 fps and frame i at 30 fps are the same instant, but the onsets' half-frame
    # placement differs by a quarter of a 30 fps frame: 360 deg * (1/120 s) / 0.8 s = 3.75 deg
    shift = TWO_PI * (0.5 / 30.0 - 0.5 / 60.0) / period_s
    inner = np.arange(30, 270)
    diff = wrapped_deg(results[60.0][2 * inner] - results[30.0][inner] + shift)  # the 60 fps onsets are later
    assert np.max(np.abs(diff)) < 6.0


def test_vectors_are_amplitude_times_sin_cos():
    c = square_wave(200, 20, 4)[:, None]
    fit = fit_local_phases(c, 30.0)
    v = fit.vectors
    assert v.shape == (200, 1, 2)
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), fit.amplitude, atol=1e-12)
    np.testing.assert_allclose(np.arctan2(v[..., 0], v[..., 1]), fit.angle_rad, atol=1e-9)
    np.testing.assert_array_equal(local_phases(c, 30.0), v)


def test_window_standardisation_matches_balanced_on_balanced_windows_and_jumps_at_a_change():
    fps = 30.0
    c = square_wave(300, 31, 5)[:, None]  # one 31-frame cycle fills each 31-sample window: half contact
    balanced = fit_local_phases(c, fps)
    window = fit_local_phases(c, fps, PhaseSettings(standardise="window"))
    inner = slice(30, 270)
    np.testing.assert_allclose(window.angle_rad[inner], balanced.angle_rad[inner], atol=1e-9)
    # 15 or 16 contact frames of 31: the window's deviation is sqrt(15 x 16) / 31, against 1/2 balanced
    np.testing.assert_allclose(window.amplitude[inner], balanced.amplitude[inner] / (2 * np.sqrt(15 * 16) / 31),
                               rtol=1e-9)
    step = np.zeros((200, 1), bool)
    step[100:] = True
    first = 85  # the first frame whose window holds the change
    b = fit_local_phases(step, fps).amplitude[first, 0]
    w = fit_local_phases(step, fps, PhaseSettings(standardise="window")).amplitude[first, 0]
    assert fit_local_phases(step, fps).amplitude[first - 1, 0] == 0.0
    assert 0.2 < b < 0.6 and w > 2 * b


def test_chunked_fit_equals_one_pass(monkeypatch):
    c = np.stack([square_wave(700, 19, 2), square_wave(700, 33, 7, duty=0.4)], axis=1)
    whole = fit_local_phases(c, 30.0)
    monkeypatch.setattr(phases, "CHUNK_FRAMES", 64)
    chunked = fit_local_phases(c, 30.0)
    for name in ("amplitude", "angle_rad", "frequency_hz", "offset", "rms_error"):
        np.testing.assert_allclose(getattr(chunked, name), getattr(whole, name), atol=1e-9)


def test_numbers_zero_one_are_accepted_as_contacts():
    c = square_wave(150, 20, 3)[:, None]
    np.testing.assert_array_equal(local_phases(c.astype(np.int8), 30.0), local_phases(c, 30.0))
    np.testing.assert_array_equal(local_phases(c.astype(float), 30.0), local_phases(c, 30.0))
    assert local_phases(np.zeros((0, 2), bool), 30.0).shape == (0, 2, 2)


# ---- the published code's ramp ------------------------------------------------------------------
def test_ramp_between_key_frames():
    c = np.zeros((40, 2), bool)
    c[10:20, 0] = True  # right hand: onset 10, release 20
    c[25:, 1] = True  # left hand: onset 25, held to the end
    r = ramp_phases(c, first_sitting_frame=4)
    right = np.zeros(40)
    right[4:10] = (np.arange(4, 10) - 4) / 6
    right[10:20] = (np.arange(10, 20) - 10) / 10
    np.testing.assert_allclose(r[:, 0], right)  # 0 from the last key frame (the release at 20) on
    left = np.zeros(40)
    left[4:25] = (np.arange(4, 25) - 4) / 21
    np.testing.assert_allclose(r[:, 1], left)
    assert r.min() >= 0.0 and r.max() < 1.0
    # without the sitting frame only the contact changes are key frames
    r = ramp_phases(c)
    np.testing.assert_allclose(r[:, 0], np.r_[np.zeros(10), np.arange(10) / 10, np.zeros(20)])
    assert np.all(r[:, 1] == 0.0)  # one key frame alone: no ramp


def test_ramp_ignores_a_contact_held_from_the_first_frame():
    c = np.zeros((20, 1), bool)
    c[:8] = True  # held at frame 0: its start was not seen; release at 8, onset at 14
    c[14:] = True
    np.testing.assert_allclose(ramp_phases(c)[:, 0], np.r_[np.zeros(8), np.arange(6) / 6, np.zeros(6)])


def test_local_phases_dispatch_and_widths():
    c = np.stack([square_wave(90, 20, 2), square_wave(90, 30, 5)], axis=1)
    assert DEFAULT_PHASE_METHOD == "starke"
    assert local_phases(c, 30.0).shape == (90, 2, PHASE_WIDTHS["starke"])
    ramp = local_phases(c, 30.0, method="ramp", first_sitting_frame=0)
    assert ramp.shape == (90, 2) and PHASE_WIDTHS["ramp"] == 1
    np.testing.assert_array_equal(ramp, ramp_phases(c, first_sitting_frame=0))
    with pytest.raises(UsageError, match="phase method"):
        local_phases(c, 30.0, method="sawtooth")
    with pytest.raises(UsageError, match="ramp"):
        local_phases(c, 30.0, first_sitting_frame=3)
    with pytest.raises(UsageError, match="PhaseSettings"):
        local_phases(c, 30.0, method="ramp", settings=PhaseSettings())


# ---- refused input --------------------------------------------------------------------------------
def test_nan_and_non_binary_contacts_are_refused():
    c = np.zeros((50, 2))
    c[7, 1] = np.nan
    with pytest.raises(InputError, match="frame 7, body part 1"):
        local_phases(c, 30.0)
    with pytest.raises(InputError, match="frame 7"):
        ramp_phases(c)
    c[7, 1] = 0.5
    with pytest.raises(InputError, match="0 or 1"):
        local_phases(c, 30.0)


@pytest.mark.parametrize("shape", [(50,), (50, 2, 1), ()])
def test_bad_shapes_are_refused(shape):
    with pytest.raises(UsageError, match=r"\(T, K\)"):
        local_phases(np.zeros(shape, bool), 30.0)
    with pytest.raises(UsageError, match=r"\(T, K\)"):
        ramp_phases(np.zeros(shape, bool))


def test_bad_rates_settings_and_frames_are_refused():
    c = np.zeros((50, 1), bool)
    for fps in (0, -30.0, np.nan, np.inf, "30", True):
        with pytest.raises(UsageError, match="fps"):
            local_phases(c, fps)
    with pytest.raises(UsageError, match="half the frame rate"):
        local_phases(c, 7.0)
    with pytest.raises(UsageError, match="3 samples"):
        fit_local_phases(c, 20.0, PhaseSettings(window_s=0.1, min_frequency_hz=5.0, max_frequency_hz=9.0))
    with pytest.raises(UsageError, match="half a cycle"):
        PhaseSettings(window_s=0.5)
    with pytest.raises(UsageError, match="min_frequency_hz"):
        PhaseSettings(min_frequency_hz=5.0)
    with pytest.raises(UsageError, match="standardise"):
        PhaseSettings(standardise="take")
    with pytest.raises(UsageError, match="frequency_steps"):
        PhaseSettings(frequency_steps=2)
    with pytest.raises(UsageError, match="finite"):
        PhaseSettings(window_s=np.nan)
    with pytest.raises(UsageError, match="PhaseSettings"):
        fit_local_phases(c, 30.0, {"window_s": 1.0})
    with pytest.raises(UsageError, match="outside"):
        ramp_phases(c, first_sitting_frame=50)
    with pytest.raises(UsageError, match="frame index"):
        ramp_phases(c, first_sitting_frame=2.5)
    with pytest.raises(UsageError, match="bool or 0/1"):
        local_phases(np.array([["a"], ["b"]]), 30.0)

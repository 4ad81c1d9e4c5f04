"""The session clock estimator against synthetic arrivals whose true offset and drift are known:
heavy-tailed network delay, 50 ms spikes, a device clock that jumps, duplicates and reordering."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.errors import UsageError
from ingest.clock import (
    MAX_CANDIDATES,
    ClockEstimator,
    ClockSettings,
    describe_device_clock,
    readable_device_time,
    readable_span,
    theil_sen,
)

DEVICE_START_NS = 7_000_000_000  # the device clock reads 7 s when the session starts streaming
OFFSET_NS = 123_456_789  # session minus device time at the first sample
DRIFT = 50e-6  # the device crystal runs 50 ppm slow against the host


def arrivals(duration_s: float, rate_hz: float, *, seed: int = 0, mean_delay_s: float = 2e-3,
             spike_fraction: float = 0.02, spike_s: float = 0.05):
    """(device ns, arrival ns, true session ns of each device time) with exponential delay plus spikes."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz)
    device = DEVICE_START_NS + np.round(np.arange(n) / rate_hz * 1e9).astype(np.int64)
    truth = device + OFFSET_NS + DRIFT * (device - DEVICE_START_NS)
    delay = rng.exponential(mean_delay_s * 1e9, n)
    delay[rng.random(n) < spike_fraction] += spike_s * 1e9
    return device, np.round(truth + delay).astype(np.int64), np.round(truth).astype(np.int64)


def feed(estimator: ClockEstimator, device, arrival) -> list[int]:
    return [estimator.place(int(d), int(a)) for d, a in zip(device, arrival)]


def test_offset_within_half_a_millisecond_and_drift_within_a_few_ppm_under_heavy_tailed_jitter():
    device, arrival, _ = arrivals(10.0, 100.0)
    estimator = ClockEstimator()
    feed(estimator, device, arrival)
    estimate = estimator.estimate()
    assert estimate.reference_device_ns == DEVICE_START_NS
    assert abs(estimate.offset_ns - OFFSET_NS) < 0.5e6
    assert abs(estimate.drift_ppm - DRIFT / 1e-6) < 3.0
    assert estimate.jumps == 0 and estimate.confidence == 1.0


def test_session_times_of_samples_follow_the_true_line_not_their_delayed_arrivals():
    device, arrival, truth = arrivals(6.0, 240.0, seed=3)
    estimator = ClockEstimator()
    placed = np.array(feed(estimator, device, arrival))
    settled = slice(len(placed) // 2, None)  # after three seconds
    assert np.max(np.abs(placed[settled] - truth[settled])) < 0.5e6
    # the arrivals themselves are up to 50 ms late: the fit removed that
    assert np.max(arrival[settled] - truth[settled]) > 40e6


def test_the_first_estimate_exists_from_the_first_sample_and_improves():
    device, arrival, _ = arrivals(3.0, 200.0, seed=5)
    estimator = ClockEstimator()
    assert estimator.estimate() is None
    estimator.add(int(device[0]), int(arrival[0]))
    first = estimator.estimate()
    assert first.offset_ns == arrival[0] - device[0] and first.drift_ppm == 0.0 and first.confidence == 0.0
    feed(estimator, device[1:], arrival[1:])
    assert abs(estimator.estimate().offset_ns - OFFSET_NS) < abs(first.offset_ns - OFFSET_NS)


def test_a_device_clock_reset_mid_stream_is_counted_and_the_fit_restarts_from_it():
    device, arrival, truth = arrivals(8.0, 100.0, seed=7)
    half = len(device) // 2
    device = device.copy()
    device[half:] -= device[half] - 1_000_000  # the device reboots: its clock reads 1 ms
    estimator = ClockEstimator()
    placed = np.array(feed(estimator, device, arrival))
    estimate = estimator.estimate()
    assert estimate.jumps == 1
    assert estimate.reference_device_ns <= 1_000_000 + 20_000_000  # restarted on the first points after the reset
    # the new offset is the old line's session time at the reset, minus the new device time
    new_offset = truth[half] - device[half]
    assert abs(estimate.offset_ns - new_offset) < 0.5e6
    # no session time went wild around the jump: candidates are placed at their arrival
    assert np.max(np.abs(placed - truth)) < 60e6


def test_a_forward_clock_jump_is_detected_too():
    device, arrival, truth = arrivals(8.0, 100.0, seed=8)
    half = len(device) // 2
    device = device.copy()
    device[half:] += 3_600_000_000_000  # an hour ahead
    estimator = ClockEstimator()
    placed = np.array(feed(estimator, device, arrival))
    assert estimator.estimate().jumps == 1
    assert np.max(np.abs(placed - truth)) < 60e6


def test_a_stalled_network_delivering_a_backlog_is_not_a_clock_jump():
    device, arrival, truth = arrivals(6.0, 100.0, seed=9)
    arrival = arrival.copy()
    stall = slice(300, 380)  # 0.8 s of samples held up, then delivered at once
    arrival[stall] = arrival[stall.stop - 1] + 900_000_000
    estimator = ClockEstimator()
    placed = np.array(feed(estimator, device, arrival))
    estimate = estimator.estimate()
    assert estimate.jumps == 0 and estimate.outliers > 0
    assert abs(estimate.offset_ns - OFFSET_NS) < 0.5e6
    after = slice(stall.stop + 50, None)
    assert np.max(np.abs(placed[after] - truth[after])) < 0.5e6


def test_duplicated_and_reordered_samples_do_not_move_the_estimate():
    device, arrival, _ = arrivals(10.0, 100.0, seed=11)
    rng = np.random.default_rng(12)
    points = list(zip(device.tolist(), arrival.tolist()))
    for i in rng.choice(len(device), 60, replace=False):  # a duplicate follows its original within 30 ms
        points.append((int(device[i]), int(arrival[i] + rng.uniform(0, 30e6))))
    for i in rng.choice(len(device), 80, replace=False):  # reordered: a datagram overtaken by the next ones
        points[i] = (points[i][0], points[i][1] + 25_000_000)
    points.sort(key=lambda p: p[1])  # the host sees them in arrival order
    estimator = ClockEstimator()
    for d, a in points:
        estimator.add(d, a)
    estimate = estimator.estimate()
    assert abs(estimate.offset_ns - OFFSET_NS) < 0.5e6
    assert abs(estimate.drift_ppm - DRIFT / 1e-6) < 3.0
    assert estimate.jumps == 0 and estimate.outliers == 0


def test_memory_stays_bounded_after_a_million_points():
    n = 1_000_000
    rate_hz = 10_000.0
    rng = np.random.default_rng(13)
    device = (np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
    arrival = device + 5_000_000 + rng.exponential(1e6, n).astype(np.int64)
    estimator = ClockEstimator()
    add = estimator.add
    for d, a in zip(device.tolist(), arrival.tolist()):
        add(d, a)
    sizes = estimator.buffer_sizes()
    assert sizes["windows"] == estimator.settings.max_windows
    assert sizes["candidates"] <= MAX_CANDIDATES
    assert estimator.estimate().points == n


def test_a_device_without_a_clock_is_placed_at_arrival_time():
    estimator = ClockEstimator()
    assert [estimator.place(None, a) for a in (10, 20, 35)] == [10, 20, 35]
    estimate = estimator.estimate()
    assert estimate.device_clock is False and estimate.points == 3
    assert estimate.to_json()["device_clock"] is False
    with pytest.raises(UsageError):
        estimator.to_session(5)


def test_to_session_maps_device_times_on_the_fitted_line():
    device, arrival, _ = arrivals(5.0, 100.0, seed=14, mean_delay_s=1e-4, spike_fraction=0.0)
    estimator = ClockEstimator()
    feed(estimator, device, arrival)
    later = int(device[-1]) + 1_000_000_000  # one second past the last sample
    expected = later + OFFSET_NS + DRIFT * (later - DEVICE_START_NS)
    assert abs(estimator.to_session(later) - expected) < 0.1e6


def test_estimate_to_json_names_offset_drift_and_quality():
    estimator = ClockEstimator()
    estimator.add(1_000, 5_000)
    data = estimator.estimate().to_json()
    assert {"offset_ns", "drift_ppm", "reference_device_ns", "residual_ns", "jumps", "points", "confidence"} <= set(data)
    assert data["offset_ns"] == 4_000


@pytest.mark.parametrize("bad", [dict(window_s=0), dict(max_windows=1), dict(jump_threshold_s=-1),
                                 dict(jump_confirm_points=0), dict(settle_windows=0), dict(jump_confirm_s=-0.1)])
def test_settings_out_of_range_are_refused(bad):
    with pytest.raises(UsageError):
        ClockSettings(**bad)


def test_theil_sen_recovers_a_line_through_a_minority_of_outliers():
    x = np.arange(20, dtype=float)
    y = 3.0 + 0.5 * x
    y[[2, 7, 11, 15]] += 100.0
    intercept, slope, spread = theil_sen(x, y)
    assert slope == pytest.approx(0.5) and intercept == pytest.approx(3.0) and spread == pytest.approx(0.0)


@settings(max_examples=200, deadline=None)
@given(st.integers(-10**15, 10**15), st.floats(-200.0, 200.0), st.integers(0, 2**31))
def test_any_offset_and_drift_is_recovered_from_jitter_free_arrivals(offset_ns, drift_ppm, seed):
    rng = np.random.default_rng(seed)
    start = int(rng.integers(0, 10**12))
    device = start + np.arange(0, 4_000_000_000, 10_000_000, dtype=np.int64)  # 4 s at 100 Hz
    arrival = device + offset_ns + np.round(drift_ppm * 1e-6 * (device - start)).astype(np.int64)
    estimator = ClockEstimator()
    feed(estimator, device, arrival)
    estimate = estimator.estimate()
    assert abs(estimate.offset_ns - offset_ns) <= 2
    assert abs(estimate.drift_ppm - drift_ppm) < 0.01


# --- the first point and offsets for people -----------------------------------------------------

RTC_START_NS = 1_717_243_200 * 10**9  # a board clock that keeps the date: 2024-06-01 12:00:00 UTC


def test_the_first_point_is_kept_across_a_jump_and_read_against():
    device, arrival, truth = arrivals(8.0, 100.0, seed=7)
    half = len(device) // 2
    device = device.copy()
    device[half:] -= device[half] - 1_000_000  # the device reboots
    estimator = ClockEstimator()
    feed(estimator, device, arrival)
    estimate = estimator.estimate()
    assert estimate.jumps == 1
    assert (estimate.first_device_ns, estimate.first_offset_ns) == (int(device[0]), int(arrival[0] - device[0]))
    described = describe_device_clock(estimate.to_json())
    assert described["device_clock_start"] == "7.000 s since the device clock's zero"
    # the jump shows as itself: the device clock went back by about 11 s (7 s + 4 s), in ms
    jump_ms = (truth[half] - device[half] - (truth[0] - device[0])) / 1e6
    assert described["clock_offset_vs_first_ms"] == pytest.approx(jump_ms, abs=2.0)


@settings(max_examples=100, deadline=None)
@given(st.integers(-10**6, 10**6), st.floats(-200.0, 200.0), st.integers(0, 2**31))
def test_a_calendar_device_clock_is_fitted_to_the_nanosecond(offset_ns, drift_ppm, seed):
    """Device times near 1.7e18 ns (a date): the fit works relative to its first point, so the float
    resolution at 1.7e18 (256 ns) costs nothing."""
    rng = np.random.default_rng(seed)
    start = RTC_START_NS + int(rng.integers(0, 10**12))
    device = start + np.arange(0, 4_000_000_000, 10_000_000, dtype=np.int64)
    session = 2_000_000_000 + np.arange(0, 4_000_000_000, 10_000_000, dtype=np.int64)
    arrival = session + offset_ns + np.round(drift_ppm * 1e-6 * (device - start)).astype(np.int64)
    estimator = ClockEstimator()
    feed(estimator, device, arrival)
    estimate = estimator.estimate()
    true_offset = 2_000_000_000 + offset_ns - start
    assert abs(estimate.offset_ns - true_offset) <= 2
    assert abs(estimate.drift_ppm - drift_ppm) < 0.01
    assert abs(estimator.to_session(int(device[-1])) - int(arrival[-1])) <= 2
    assert describe_device_clock(estimate.to_json())["clock_offset_vs_first_ms"] == pytest.approx(0.0, abs=1e-5)


def test_readable_device_times_are_dates_for_calendar_clocks_and_spans_for_counters():
    assert readable_device_time(RTC_START_NS + 250_000_000) == "2024-06-01 12:00:00.250 UTC (a calendar clock)"
    assert readable_device_time(946_684_800 * 10**9) == "2000-01-01 00:00:00.000 UTC (a calendar clock)"
    assert readable_device_time(0) == "0.000 s since the device clock's zero"
    assert readable_device_time(429_494_729_600_000) == "4 d 23 h 18 min 14.730 s since the device clock's zero"
    assert readable_span(61_500_000_000) == "1 min 1.500 s"
    assert readable_span(3_600_000_000_000) == "1 h 0 min 0.000 s"
    assert readable_span(-2_000_400) == "-0.002 s"


def test_describe_device_clock_is_empty_without_a_clock_or_a_first_point():
    empty = {"device_clock_start": None, "first_sample_offset_ns": None, "clock_offset_vs_first_ms": None,
             "clock_offset_now_vs_first_ms": None}
    assert describe_device_clock(None) == empty
    assert describe_device_clock({"offset_ns": 0, "device_clock": False}, 5, 7) == empty
    assert describe_device_clock({"offset_ns": 10}) == empty
    given = describe_device_clock({"offset_ns": 1_500_000, "offset_now_ns": 2_000_000}, RTC_START_NS, 500_000)
    assert given == {"device_clock_start": "2024-06-01 12:00:00.000 UTC (a calendar clock)",
                     "first_sample_offset_ns": 500_000, "clock_offset_vs_first_ms": 1.0,
                     "clock_offset_now_vs_first_ms": 1.5}

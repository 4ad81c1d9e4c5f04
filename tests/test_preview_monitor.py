"""The preview's device monitor: link states, rate, latency, gaps and edge-triggered flags from
synthetic sample streams with known timing."""
from __future__ import annotations

import numpy as np
import pytest

from core.errors import UsageError
from core.samples import LinkEvent, Sample
from devices import joycon
from preview.monitor import DeviceMonitor, kind_nominal_hz
from sim.segment_motion import generate_motion

MS = 1_000_000
S = 1_000_000_000
PERIOD_NS = S // 240  # 4.1667 ms, truncated: the stream below runs at 1e9 / 4166666 Hz


def sample(counter: int, *, kind: str = "xsens-mvn", device: str = "mvn", message: str = "02",
           session_ns: int | None = None, contacts=None, extras=None, acc=(0.0, 0.0, 9.81)) -> Sample:
    return Sample(kind, device, counter, None, ("Pelvis",), message,
                  acceleration=np.array([acc]), rate_of_turn=np.array([[0.1, 0.2, 0.3]]),
                  contacts=contacts, extras=extras or {},
                  session_time_ns=counter * PERIOD_NS if session_ns is None else session_ns)


def stream(monitor: DeviceMonitor, counters, *, latency_ns=4 * MS, device="mvn", **kw) -> int:
    """Feed samples of ``counters`` arriving ``latency_ns`` after their session time; returns the
    last arrival."""
    now = 0
    for c in counters:
        s = sample(c, device=device, **kw)
        now = s.session_time_ns + latency_ns
        monitor.observe(device, s, now)
    return now


def link(event: str, device="mvn", kind="xsens-mvn") -> LinkEvent:
    return LinkEvent(kind, device, event, host_time_ns=0)


def test_rate_over_the_window_is_within_one_percent_of_240_hz():
    monitor = DeviceMonitor()
    monitor.expect("mvn", "xsens-mvn", nominal_hz=240.0)
    now = stream(monitor, range(3 * 240))
    health = monitor.health(now)["mvn"]
    assert health.link == "streaming" and not health.alarm
    assert health.rate_hz == pytest.approx(240.0, rel=0.01)
    assert health.nominal_hz == 240.0 and health.samples == 720
    assert health.acceleration == (0.0, 0.0, 9.81) and health.rate_of_turn == (0.1, 0.2, 0.3)


def test_bursty_arrivals_do_not_change_the_rate_taken_from_session_times():
    monitor = DeviceMonitor()
    for c in range(2 * 240):  # the transport hands over three samples at once, every third period
        s = sample(c)
        monitor.observe("mvn", s, (c // 3 * 3 + 2) * PERIOD_NS + 3 * MS)
    assert monitor.health(2 * S)["mvn"].rate_hz == pytest.approx(240.0, rel=0.01)


def test_latency_is_the_median_of_the_window_so_a_few_late_samples_do_not_move_it():
    monitor = DeviceMonitor()
    now = 0
    for c in range(240):
        s = sample(c)
        now = s.session_time_ns + (60 * MS if c % 10 == 0 else 4 * MS)  # one in ten arrives 60 ms late
        monitor.observe("mvn", s, now)
    assert monitor.health(now)["mvn"].latency_ms == pytest.approx(4.0, abs=1e-6)


def test_latency_follows_the_recent_window_not_the_whole_history():
    monitor = DeviceMonitor(window_s=1.0)
    stream(monitor, range(240), latency_ns=30 * MS)
    now = stream(monitor, range(240, 3 * 240), latency_ns=5 * MS)
    assert monitor.health(now)["mvn"].latency_ms == pytest.approx(5.0, abs=1e-6)


def test_a_jump_in_the_counter_counts_the_missing_samples_as_gaps():
    monitor = DeviceMonitor()
    now = stream(monitor, [*range(100), *range(107, 200)])  # 100..106 lost
    assert monitor.health(now)["mvn"].drops["gaps"] == 7


def test_gaps_are_counted_per_message_stream_and_a_counter_restart_is_no_gap():
    monitor = DeviceMonitor()
    now = 0
    for c in range(50):  # MVN sends type 02 and type 25 with the same sample counter
        for message in ("02", "25"):
            s = sample(c, message=message)
            now = s.session_time_ns + 4 * MS
            monitor.observe("mvn", s, now)
    for c in range(10):  # the device restarted: its counter begins again
        s = sample(c, session_ns=now + c * PERIOD_NS)
        monitor.observe("mvn", s, s.session_time_ns + 4 * MS)
    assert monitor.health(now + S // 10)["mvn"].drops["gaps"] == 0


def test_slimevr_counters_number_datagrams_so_no_gaps_are_counted_from_them():
    monitor = DeviceMonitor()
    now = stream(monitor, range(0, 200, 3), kind="slimevr", device="tracker")  # heartbeats took numbers
    assert "gaps" not in monitor.health(now)["tracker"].drops


def test_recorder_counts_merge_into_drops_beside_the_gaps():
    monitor = DeviceMonitor()
    now = stream(monitor, [0, 1, 5])
    monitor.observe_stats("mvn", {"queue_full": 2, "preview": 1})
    monitor.observe_stats("mvn", {"queue_full": 12, "preview": 3})  # totals: the latest replace the earlier
    assert monitor.health(now)["mvn"].drops == {"queue_full": 12, "preview": 3, "gaps": 3}
    with pytest.raises(UsageError):
        monitor.observe_stats("nobody", {"queue_full": 1})


def test_a_stream_that_stops_turns_silent_after_the_limit_raises_one_red_alarm_and_comes_back():
    monitor = DeviceMonitor()
    monitor.expect("mvn", "xsens-mvn", nominal_hz=240.0)  # 5 periods are 21 ms: the 0.5 s floor applies
    last = stream(monitor, range(240))
    assert monitor.health(last + 400 * MS)["mvn"].link == "streaming"
    assert monitor.flags(last + 400 * MS) == []
    health = monitor.health(last + 600 * MS)["mvn"]
    assert health.link == "silent" and health.alarm and health.silent_s == pytest.approx(0.6)
    flags = monitor.flags(last + 600 * MS)
    assert [(f.name, f.level, f.device_id) for f in flags] == [("device_silent", "error", "mvn")]
    assert monitor.flags(last + 700 * MS) == []  # edge-triggered: not again every frame
    now = stream(monitor, range(400, 410))
    assert monitor.health(now)["mvn"].link == "streaming"
    assert [f.name for f in monitor.flags(now)] == ["device_back"]


def test_the_silence_limit_is_five_nominal_periods_for_a_slow_device():
    monitor = DeviceMonitor()
    monitor.expect("wit", "witmotion", nominal_hz=4.0)  # 5 periods: 1.25 s
    monitor.observe("wit", sample(0, kind="witmotion", device="wit", session_ns=0), 0)
    assert monitor.health(1_200 * MS)["wit"].link == "streaming"
    assert monitor.health(1_300 * MS)["wit"].link == "silent"


def test_a_fixed_silence_limit_applies_to_every_device():
    monitor = DeviceMonitor(silence_s=0.1)
    last = stream(monitor, range(24))
    assert monitor.health(last + 90 * MS)["mvn"].link == "streaming"
    assert monitor.health(last + 110 * MS)["mvn"].link == "silent"


def test_the_rate_falls_to_zero_once_the_window_holds_no_samples():
    monitor = DeviceMonitor()
    last = stream(monitor, range(240))
    assert monitor.health(last + 2 * S)["mvn"].rate_hz == 0.0


def test_a_link_down_event_shows_unplugged_at_once_and_a_reconnect_waits_for_samples():
    monitor = DeviceMonitor()
    last = stream(monitor, range(100))
    monitor.observe_link("mvn", link("disconnected"), last + MS)
    health = monitor.health(last + 2 * MS)["mvn"]
    assert health.link == "unplugged" and health.alarm
    flags = monitor.flags(last + 2 * MS)
    assert [f.name for f in flags] == ["device_silent"] and "unplugged" in flags[0].text
    monitor.observe_link("mvn", link("reconnect_failed"), last + 500 * MS)
    assert monitor.health(last + 600 * MS)["mvn"].link == "unplugged"
    monitor.observe_link("mvn", link("connected"), last + S)
    assert monitor.health(last + S + MS)["mvn"].link == "waiting"
    assert monitor.flags(last + S + MS) == []
    now = stream(monitor, range(300, 310))
    assert monitor.health(now)["mvn"].link == "streaming"
    assert [f.name for f in monitor.flags(now)] == ["device_back"]


def test_the_drivers_own_silent_event_shows_silent_until_the_next_sample():
    monitor = DeviceMonitor()
    last = stream(monitor, range(10))
    monitor.observe_link("mvn", link("silent"), last + MS)
    assert monitor.health(last + 2 * MS)["mvn"].link == "silent"
    now = stream(monitor, range(10, 12))
    assert monitor.health(now)["mvn"].link == "streaming"


def test_an_expected_device_that_never_delivers_is_waiting_then_unplugged_after_startup():
    monitor = DeviceMonitor(startup_s=5.0)
    monitor.expect("left", "joycon")
    health = monitor.health(1 * S)["left"]
    assert health.link == "waiting" and not health.alarm
    assert health.samples == 0 and health.rate_hz is None and health.latency_ms is None and health.silent_s is None
    assert monitor.flags(1 * S) == []
    assert monitor.health(6 * S)["left"].link == "unplugged"
    flags = monitor.flags(6 * S)
    assert [f.name for f in flags] == ["device_silent"] and "nothing" in flags[0].text


def test_expect_refuses_bad_rates_and_takes_a_kind_it_does_not_know_without_a_rate():
    monitor = DeviceMonitor()
    monitor.expect("k", "kinect")  # a session from a newer version may name other kinds
    assert monitor.health(0)["k"].nominal_hz is None and monitor.health(0)["k"].link == "waiting"
    with pytest.raises(UsageError):
        monitor.expect("x", "xbus", nominal_hz=0.0)
    with pytest.raises(UsageError):
        DeviceMonitor(window_s=0.0)


def test_ahrs_initialising_is_flagged_when_it_starts_and_when_it_ends_not_per_sample():
    monitor = DeviceMonitor()
    now = stream(monitor, range(50), extras={"ahrs_initialising": True})
    now = stream(monitor, range(50, 100))
    flags = monitor.flags(now)
    assert [(f.name, f.level, f.value) for f in flags] == [("ahrs_initialising", "warning", 1.0),
                                                            ("ahrs_initialising", "info", 0.0)]
    assert monitor.flags(now) == []


def test_contact_flags_turn_on_and_off_per_contact_and_health_shows_the_latest():
    monitor = DeviceMonitor()
    off, heel = [False] * 4, [True, False, False, False]
    stream(monitor, range(10), contacts=off)
    stream(monitor, range(10, 20), contacts=heel)
    now = stream(monitor, range(20, 30), contacts=off)
    flags = monitor.flags(now)
    assert [(f.name, f.value) for f in flags] == [("contact_latched", 1.0), ("contact_latched", 0.0)]
    assert "left_heel" in flags[0].text
    assert monitor.health(now)["mvn"].contacts == (False, False, False, False)


def test_nominal_rates_come_from_the_codecs_and_are_unknown_where_the_device_is_configured():
    assert kind_nominal_hz("joycon") == 200.0  # 5 ms per IMU frame
    assert kind_nominal_hz("bno08x-rvc") == 100.0  # fixed in RVC mode
    assert kind_nominal_hz("witmotion") == 10.0  # the factory output rate
    assert kind_nominal_hz("witmotion", {"rate_hz": 200.0}) == 200.0
    assert kind_nominal_hz("xsens-mvn") is None and kind_nominal_hz("xbus") is None
    assert kind_nominal_hz("slimevr") is None


def test_a_decoded_joycon_stream_shows_200_hz_no_gaps_and_the_ahrs_start_up_once():
    motion = generate_motion(5.0, 200.0)
    decoder = joycon.Decoder()
    decoder.on_connect()
    monitor = DeviceMonitor()
    monitor.expect("left", "joycon")
    now, flags = 0, []
    for t_ns, report in joycon.encode_motion(motion):
        for item in decoder.feed(report):
            if isinstance(item, Sample):
                placed = Sample(**{**item.__dict__, "session_time_ns": item.device_time_ns})
                now = t_ns + 2 * MS
                monitor.observe("left", placed, now)
        decoder.outgoing()
        flags += monitor.flags(now)
    health = monitor.health(now)["left"]
    assert health.link == "streaming" and health.drops["gaps"] == 0
    assert health.rate_hz == pytest.approx(200.0, rel=0.01) and health.nominal_hz == 200.0
    assert [(f.name, f.value) for f in flags] == [("ahrs_initialising", 1.0), ("ahrs_initialising", 0.0)]

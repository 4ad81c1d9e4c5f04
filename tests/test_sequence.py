"""Repeated and stale packets of the serial codecs, made with each codec's own encoder: counted beside
the gaps in the decode summary and the driver's stats, never emitted twice, never dropped uncounted;
a device whose counter (or board clock) starts again is followed after a short run."""
from __future__ import annotations

import pytest

from core.samples import Sample
from devices import witmotion, xbus
from devices.base import COUNTER_RESTART_RUN
from devices.driver import DeviceDriver
from devices.registry import get_kind
from devices.replay import open_pty_replay
from sim.segment_motion import generate_motion
from tests.test_e2e_serial import samples_of, step_until

MOTION = generate_motion(1.0, 100.0)


def units_of(kind: str, motion=MOTION) -> list[bytes]:
    return [unit for _, unit in get_kind(kind).codec().encode_motion(motion)]


def decode(kind: str, units: list[bytes]):
    decoder = get_kind(kind).decoder()
    items = decoder.feed(b"".join(units)) + decoder.finish()
    return samples_of(items), decoder


def repeat_and_stale(units: list[bytes]) -> list[bytes]:
    """Unit 10 twice in a row, unit 20 once more after unit 30, unit 40 lost (one gap)."""
    units = units[:40] + units[41:]
    return units[:11] + [units[10]] + units[11:31] + [units[20]] + units[31:]


@pytest.mark.parametrize("kind", ["xbus", "witmotion", "bno08x-rvc"])
def test_a_repeated_and_a_stale_unit_are_counted_and_each_sample_is_emitted_once(kind):
    units = units_of(kind)
    clean, clean_decoder = decode(kind, units[:40] + units[41:])
    got, decoder = decode(kind, repeat_and_stale(units))
    assert [s.counter for s in got] == [s.counter for s in clean]  # the same samples, once each, in order
    assert len({s.counter for s in got}) == len(got) == len(units) - 1
    assert (decoder.duplicates, decoder.stale) == (1, 1)
    assert decoder.gaps == clean_decoder.gaps == 1 and decoder.tracker.missing == 1  # gap counting unchanged
    assert not decoder.errors


def test_witmotion_repeated_cycle_is_told_by_its_board_time():
    units = units_of("witmotion")
    got, decoder = decode("witmotion", units[:5] + [units[4], units[4]] + units[5:])
    assert [s.counter for s in got] == list(range(len(units)))
    assert (decoder.duplicates, decoder.stale, decoder.gaps) == (2, 0, 0) and not decoder.errors


def test_witmotion_board_clock_set_back_is_followed_after_a_run_and_counted_once():
    units = units_of("witmotion")
    # after cycle 49 the board's clock reads one hour earlier (its 0x50 packet leads each cycle)
    shifted = []
    for unit in units[50:]:
        yy, month, day, hh, mm, ss, ms = witmotion.TIME.unpack(unit[2:10])
        shifted.append(witmotion.encode_time(2000 + yy, month, day, hh - 1, mm, ss, ms) + unit[11:])
    got, decoder = decode("witmotion", units[:50] + shifted)
    # the first cycles of the new clock are stale until COUNTER_RESTART_RUN of them confirm it
    assert len(got) == len(units) - (COUNTER_RESTART_RUN - 1)
    assert [s.counter for s in got] == list(range(len(got)))
    assert decoder.stale == COUNTER_RESTART_RUN - 1 and decoder.errors == {"clock_backwards": 1}
    times = [s.device_time_ns for s in got]
    assert times[50] - times[49] < -3_500 * 10**9  # the new, earlier clock is what the samples carry


def test_bno08x_board_reset_restarts_its_index_and_the_counter_goes_on():
    units = units_of("bno08x-rvc")
    got, decoder = decode("bno08x-rvc", units[:60] + units[:40])  # reset: the index starts at 0 again
    assert [s.counter for s in got] == list(range(60 + 40 - (COUNTER_RESTART_RUN - 1)))
    assert decoder.errors == {"counter_restart": 1} and decoder.stale == COUNTER_RESTART_RUN - 1


def test_the_driver_reports_duplicates_and_stale_packets_in_its_stats():
    units = [unit for _, unit in xbus.encode_motion(generate_motion(0.5, 400.0))]
    data = b"".join(repeat_and_stale(units))
    items: list = []
    with open_pty_replay(data, kind="xbus", speed=4.0, start=False) as replay:
        driver = DeviceDriver("xbus", f"serial://{replay.path}", on_item=items.append, on_event=lambda e: None)
        step_until(driver, lambda: driver.connected)
        replay.start()
        step_until(driver, lambda: replay.done.is_set() and len(samples_of(items)) >= len(units) - 1)
        driver.close()
    counters = [s.counter for s in items if isinstance(s, Sample)]
    assert len(counters) == len(set(counters)) == len(units) - 1
    stats = driver.stats()
    assert (stats["duplicates"], stats["stale"], stats["gaps"]) == (1, 1, 1) and stats["errors"] == {}

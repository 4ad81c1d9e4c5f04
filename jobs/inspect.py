"""``inspect SESSION [--check]``: what a session holds (streams, counts, rates, gaps, duplicates and
stale packets, drops, clocks).

The summary is ingest.session_reader.summarize's. Per device, "clock" is the clock estimate as
recorded; since a device clock may count from far away (offset_ns -1.7e18 for a board that keeps
the date), "device_clock_start" says in words where the device clock stood at its first sample
(a date, or a span since the device's zero), and "clock_offset_vs_first_ms" /
"clock_offset_now_vs_first_ms" give the fitted offset relative to that first sample's own offset
("first_sample_offset_ns"), where a drift or a jump reads as a small number of milliseconds.
"""
from __future__ import annotations

import json

from ingest.session import check_session, open_session, summarize


def run(args) -> int:
    summary = summarize(open_session(args.session))
    if args.check:
        summary["check"] = check_session(args.session)
    print(json.dumps(summary, indent=2))
    return 1 if args.check and summary["check"] else 0

"""``inspect SESSION [--check] [--report OUT.html]``: what a session holds (streams, counts, rates,
gaps, duplicates and stale packets, drops, clocks), and on request its quality report.

The summary is ingest.session_reader.summarize's. Per device, "clock" is the clock estimate as
recorded; since a device clock may count from far away (offset_ns -1.7e18 for a board that keeps
the date), "device_clock_start" says in words where the device clock stood at its first sample
(a date, or a span since the device's zero), and "clock_offset_vs_first_ms" /
"clock_offset_now_vs_first_ms" give the fitted offset relative to that first sample's own offset
("first_sample_offset_ns"), where a drift or a jump reads as a small number of milliseconds.

``--report OUT.html`` writes jobs.session_report's self-contained page (the session is read once
for both) and puts the report's numbers, findings included, into the JSON under "report".
"""
from __future__ import annotations

import json

from ingest.session import check_session, open_session, summarize


def run(args) -> int:
    session = open_session(args.session)
    summary = summarize(session)
    if args.check:
        summary["check"] = check_session(args.session)
    if getattr(args, "report", None) is not None:
        from jobs.session_report import write_session_report

        summary["report"] = write_session_report(args.session, args.report, session=session,
                                                 summary=dict(summary))
    print(json.dumps(summary, indent=2))
    return 1 if args.check and summary["check"] else 0

"""``inspect SESSION [--check]``: what a session holds (streams, counts, rates, gaps, drops, clocks)."""
from __future__ import annotations

import json

from ingest.session import check_session, open_session, summarize


def run(args) -> int:
    summary = summarize(open_session(args.session))
    if args.check:
        summary["check"] = check_session(args.session)
    print(json.dumps(summary, indent=2))
    return 1 if args.check and summary["check"] else 0

"""`cli.py record`: devices given as KIND@URL recorded into one MCAP session until a duration or Ctrl-C.

SIGINT (Ctrl-C) and SIGTERM end the recording cleanly: the devices stop, the queue is drained,
the final clock estimates and counts are written and the file is finished with its summary. A
SIGKILL or a power cut loses at most the last 0.5 s; `inspect` recovers the rest. The recorder
flushes twice as often as it promises (FLUSH_INTERVAL_S), so that a chunk's write and fsync, and the
writer thread's wake-up, fit inside the promise even on a busy disk.
"""
from __future__ import annotations

import json
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

from core.errors import SessionWriteError, UsageError
from core.version import tool_version
from ingest.recorder import Recorder, parse_device_specs
from ingest.session import SessionWriter, open_session, summarize
from jobs.common import key_floats, key_values

CHAIR_MESHES = (".ply", ".obj", ".stl", ".off")  # a --chair ending so names a mesh file, else a chair name


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT and SIGTERM set ``stop`` instead of raising in the middle of a write."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, lambda *_: stop.set())
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def session_metadata(specs, *, subject: str | None, meta: Mapping[str, str],
                     body: Mapping[str, float], chair: str | None = None) -> dict[str, dict[str, str]]:
    import json

    records = {
        "session": {"tool": f"couch-mocap {tool_version()}", "started_utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
                    "host": platform.node(), "subject": subject or "",
                    "devices": json.dumps([spec.device_id for spec in specs])},
        "subject": {"name": subject or "", **{f"{k}_m": json.dumps(v) for k, v in body.items()}},
        "user": dict(meta),
    }
    if chair:
        mesh = Path(chair)
        records["chair"] = ({"name": mesh.stem, "mesh": str(mesh.resolve())} if mesh.suffix.lower() in CHAIR_MESHES
                            else {"name": chair})
    return records


FLUSH_INTERVAL_S = 0.25  # half the 0.5 s loss bound the module docstring promises


def record_session(spec_texts: Sequence[str], out: Path, *, duration_s: float | None = None,
                   subject: str | None = None, meta: Mapping[str, str] | None = None,
                   body: Mapping[str, float] | None = None, chair: str | None = None, on_status: Callable[[str], None] | None = None,
                   stop: threading.Event | None = None, on_start: Callable[[Recorder], None] | None = None,
                   on_end: Callable[[], None] | None = None) -> dict:
    """Record until ``duration_s`` passes or ``stop`` is set; returns inspect's summary of the file.

    on_start(recorder) is called before the recording starts (the preview attaches to its preview
    queue there), on_end() once the devices have stopped, before the file is summarised."""
    specs = parse_device_specs(spec_texts)
    stop = stop or threading.Event()
    writer = SessionWriter(out, flush_interval_s=FLUSH_INTERVAL_S)
    for name, values in session_metadata(specs, subject=subject, meta=meta or {}, body=body or {}, chair=chair).items():
        writer.add_metadata(name, values)
    recorder = Recorder(specs, writer)
    failure = None
    started = time.monotonic()
    if on_start is not None:
        on_start(recorder)
    with stop_on_signals(stop):
        try:
            stats = recorder.run(duration_s, stop, on_status=on_status)
            failure = getattr(stats, "failure", None)
        except SessionWriteError as error:
            failure = str(error)
        finally:
            if on_end is not None:
                on_end()
    report = summarize(open_session(out))
    report["wall_s"] = round(time.monotonic() - started, 3)
    if failure:
        report["failure"] = failure
    return report


def run(args) -> int:
    if args.duration is not None and args.duration <= 0:
        raise UsageError("--duration must be positive")
    body = key_floats(args.body, "--body", "a number in metres")
    meta = key_values(args.meta, "--meta")

    def record(on_start=None, on_end=None) -> dict:
        return record_session(args.spec, args.out, duration_s=args.duration, subject=args.subject, meta=meta, body=body,
                              chair=args.chair, on_status=lambda line: print(line, file=sys.stderr, flush=True),
                              on_start=on_start, on_end=on_end)

    if getattr(args, "preview", False):
        from jobs.preview import PreviewOptions, recorded_with_preview

        if "height" in body and getattr(args, "height", None) is None:
            args.height = body["height"]
        report = recorded_with_preview(PreviewOptions.from_args(args), record)
    else:
        report = record()
    print(json.dumps(report, indent=2))
    return 1 if report.get("failure") else 0

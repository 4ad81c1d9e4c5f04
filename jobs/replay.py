"""``replay SESSION|CAPTURE``: a recording fed back through a real transport (UDP on loopback, a
pseudo-terminal serial port, the HID replay device) at 1x or another speed."""
from __future__ import annotations

import json
import sys

from core.errors import UsageError
from devices.captures import read_capture
from devices.registry import get_kind
from devices.replay import replay_pty, replay_udp
from devices.transports import parse_udp_url
from ingest.session import open_session
from ingest.session_replay import replay_session
from jobs.common import is_session, key_values


def run(args) -> int:
    if args.speed < 0:
        raise UsageError("--speed must be >= 0")
    if is_session(args.file):
        return replay_session_file(args)
    if args.device is None:
        raise UsageError(f"{args.file} is a capture: say its device kind with --device")
    if not args.to and not args.pty:
        raise UsageError("say where the capture goes: --to udp://HOST:PORT or --pty")
    kind = get_kind(args.device)
    capture = read_capture(args.file)
    if args.to:
        if len(args.to) > 1:
            raise UsageError("a capture goes to one --to address")
        if kind.transport != "udp":
            raise UsageError(f"{kind.name} is a {kind.transport} device; use --pty for serial kinds")
        host, port = parse_udp_url(args.to[0])
        sent = replay_udp(capture.records, host, port, speed=args.speed)
        print(json.dumps({"sent_datagrams": sent, "to": f"{host}:{port}"}), file=sys.stderr)
        return 0
    if kind.transport != "serial":
        raise UsageError(f"{kind.name} is a {kind.transport} device; --pty is for serial kinds"
                         + (" (HID captures replay through the driver URL hidreplay://FILE)" if kind.transport == "hid" else ""))
    stats = replay_pty(capture.records, kind=kind.name, speed=args.speed, link=args.link,
                       on_open=lambda path: print(f"serial port: {path}", file=sys.stderr, flush=True))
    print(json.dumps(stats), file=sys.stderr)
    return 0


def replay_session_file(args) -> int:
    if args.pty or args.device:
        raise UsageError("a session replays every device it holds: --device and --pty are for captures")
    targets = key_values(args.to or [], "--to")
    playbacks = replay_session(open_session(args.file), speed=args.speed, udp_targets=targets, link_dir=args.link,
                               on_ready=lambda p: print(f"{p.device_id} ({p.kind}): {p.target}", file=sys.stderr, flush=True))
    print(json.dumps([vars(p) for p in playbacks]), file=sys.stderr)
    return 0

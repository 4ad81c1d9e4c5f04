"""``decode --device KIND FILE``: a capture decoded to JSON lines on stdout, a summary line on stderr."""
from __future__ import annotations

import json
import sys

from core.errors import UsageError
from devices.decoding import decode_capture
from devices.registry import get_kind

# decoder options the command line offers: (argument, the kind it applies to, the codec's option)
DECODER_OPTIONS = (("position_unit", "xsens-mvn", "position_unit"), ("angle_order", "bno08x-rvc", "angle_order"))


def decoder_options(args) -> dict:
    options = {}
    for flag, kind, option in DECODER_OPTIONS:
        value = getattr(args, flag, None)
        if value is None:
            continue
        if args.device != kind:
            raise UsageError(f"--{flag.replace('_', '-')} applies to {kind} only, not to {args.device}")
        options[option] = value
    return options


def run(args) -> int:
    kind = get_kind(args.device)
    result = decode_capture(kind, args.file, decoder_options(args))
    to_json = kind.codec().to_json
    out = sys.stdout
    for item in result.items:
        out.write(json.dumps(to_json(item)))
        out.write("\n")
    out.flush()
    print(json.dumps(result.summary()), file=sys.stderr)
    return 0

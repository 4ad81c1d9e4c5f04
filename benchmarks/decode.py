"""Decode throughput of every codec on one core; prints one JSON object.

Targets (docs/design): >= 50,000 MVN type-02 datagrams/s (23 segments) and >= 50,000 Xbus
MTData2 frames/s. Figures are medians over repeated runs of decoding the kind's own stream.
Usage: python benchmarks/decode.py [--repeats 5] [--units 20000]
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, as the targets say

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.samples import Sample  # noqa: E402
from devices.registry import KINDS  # noqa: E402
from sim.segment_motion import generate_motion  # noqa: E402

# (label, kind, encode_motion options). The targets name the MVN pose datagram at the suit's top
# rate and the typical MTi frame (counter, time, orientation, acceleration, rate of turn, field).
XBUS_TYPICAL = ("packet_counter", "sample_time_fine", "quaternion", "acceleration", "rate_of_turn", "magnetic_field")
CASES = [
    ("xsens-mvn type 02, 23 segments", "xsens-mvn", {"rate_hz": 240.0}),
    ("xbus typical MTData2", "xbus", {"fields": XBUS_TYPICAL}),
    ("xbus all data ids", "xbus", {}),
    ("witmotion 6-packet cycle", "witmotion", {}),
    ("bno08x-rvc", "bno08x-rvc", {}),
    ("joycon 0x30 report", "joycon", {}),
    ("slimevr", "slimevr", {}),
]
TARGETS = {"xsens-mvn type 02, 23 segments": 50_000, "xbus typical MTData2": 50_000}


def _encode(kind_name: str, options: dict, duration_s: float) -> list[bytes]:
    motion = generate_motion(duration_s, 240.0)
    units = [d for _, d in KINDS[kind_name].codec().encode_motion(motion, **options)]
    if kind_name == "xsens-mvn":
        units = [u for u in units if u[4:6] == b"02"]  # pose datagrams only, not the 12/13 preamble
    return units


def units_for(kind_name: str, options: dict, count: int) -> list[bytes]:
    """``count`` distinct units (a stream long enough that no counter repeats)."""
    probe_s = 2.0
    per_s = len(_encode(kind_name, options, probe_s)) / probe_s
    return _encode(kind_name, options, count / per_s + 1.0)[:count]


def measure(label: str, kind_name: str, units: list[bytes], repeats: int) -> dict:
    kind = KINDS[kind_name]
    rates = []
    samples = 0
    for _ in range(repeats):
        decoder = kind.decoder()
        if decoder.FRAMING == "stream":
            blob = b"".join(units)
            start = time.perf_counter()
            items = decoder.feed(blob)
            elapsed = time.perf_counter() - start
        else:
            feed = decoder.feed
            start = time.perf_counter()
            items = []
            for unit in units:
                items += feed(unit)
            elapsed = time.perf_counter() - start
        samples = sum(isinstance(i, Sample) for i in items)
        rates.append(len(units) / elapsed)
    median = statistics.median(rates)
    out = {"units": len(units), "samples": samples, "units_per_s_median": round(median),
           "units_per_s_min": round(min(rates)), "unit": "datagram" if kind.transport == "udp" else
           ("report" if kind.transport == "hid" else "frame")}
    if label in TARGETS:
        out["target_units_per_s"] = TARGETS[label]
        out["meets_target"] = median >= TARGETS[label]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--units", type=int, default=20_000)
    args = parser.parse_args()
    results = {label: measure(label, kind, units_for(kind, options, args.units), args.repeats)
               for label, kind, options in CASES}
    print(json.dumps({"benchmark": "decode", "machine": f"{platform.processor() or platform.machine()}, "
                      f"{os.cpu_count()} cores, Python {platform.python_version()}", "results": results}, indent=2))


if __name__ == "__main__":
    main()

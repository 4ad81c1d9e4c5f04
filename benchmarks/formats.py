"""File-format speed side by side with the PyPI packages that do the same job; prints one JSON object.

BVH half: ingest.bvh read_bvh / write_bvh against bvhio (readAsBvh / writeBvh) on the real MVN
export (shared/data/real/xsens_upperbody_take.bvh, when present) and on a synthetic take of
10,000 frames x 60 joints. Ratios are bvhio's time / ours (above 1: ours is faster; the target).
bvhio is not a project dependency: `pip install bvhio` into the venv to get the comparison; without
it only our own times are printed, with a note saying so. Both write 6 decimals.

MVNX half: ingest.mvnx.load_mvnx against the `mvnx` package (mvnx.load) on the real take
(shared/data/real/xsens_upperbody_take.mvnx) and on a long take made from it in a temporary folder
(its normal frames repeated to --mvnx-frames): parse time (best of --repeats) and peak Python memory
(tracemalloc) of each, as ratios theirs / ours. Skipped, saying why, without the real take or the package.

Hour-long MVNX ("mvnx_hour"): an MVNX of --hour-seconds at 60 Hz (default 3600 s: 216,000 frames x
23 segments) is made in a temporary folder from a synthetic take: the shipped MVN stream
(data/streams/xsens-mvn.pcap, sim.segment_motion's motion) recorded into a session and written by
ingest.mvnx_writer, its 240 normal frames repeated (index and time renumbered) and streamed to disk.
Then, each in a fresh Python process so that its peak resident memory (VmHWM, reset after the
imports through /proc/self/clear_refs) is its own:
ingest.mvnx's streaming reader iterates every frame (MvnxReader.frames(): one frame held at a time),
and load_mvnx loads the same take (or its first --load-all-seconds) into arrays. Figures: file size,
peak RSS above the process's start, seconds; the target is a streaming peak bounded by one frame's
worth, far below loading all.
--quick: small sizes everywhere (a 60 s MVNX, 1,000 BVH frames, 600 long-take frames, 1 repeat).
Usage: python benchmarks/formats.py [--quick] [--repeats 3] [--frames 10000] [--joints 60] [--mvnx-frames 6000]
       [--hour-seconds 3600] [--load-all-seconds S]
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, as the targets say

import argparse
import json
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from body.rig import Bvh, BvhJoint
from ingest.bvh import read_bvh, write_bvh

REAL_BVH = ROOT.parent / "shared" / "data" / "real" / "xsens_upperbody_take.bvh"
PRECISION = 6  # decimals both libraries write: MVN's own export uses 6


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """Fastest of ``repeats`` runs, seconds: the least disturbed measurement."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def synthetic_bvh(frames: int, joints: int, seed: int = 0) -> Bvh:
    """A chain-of-limbs skeleton (5 chains off the root), MVN-like channels and cm offsets."""
    rng = np.random.default_rng(seed)
    js = [BvhJoint("Hips", -1, np.zeros(3), ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation",
                                              "Yrotation"))]
    for i in range(1, joints):
        parent = 0 if (i - 1) % ((joints - 1) // 5 or 1) == 0 else i - 1
        js.append(BvhJoint(f"Joint{i}", parent, rng.uniform(-15, 15, 3), ("Zrotation", "Xrotation", "Yrotation"),
                           end_site=rng.uniform(-5, 5, 3) if i == joints - 1 else None))
    # Depth-first order holds because each chain's joints are consecutive and start at the root.
    width = sum(len(j.channels) for j in js)
    return Bvh(joints=js, frame_time_s=1 / 60, motion=rng.uniform(-180, 180, (frames, width)))


def bvh_case(label: str, path: Path, repeats: int, tmp: Path) -> dict:
    ours_read = best_of(lambda: read_bvh(path), repeats)
    take = read_bvh(path)
    out = tmp / "ours.bvh"
    ours_write = best_of(lambda: write_bvh(out, take, precision=PRECISION), repeats)
    row = {"case": label, "frames": take.frame_count, "joints": len(take.joints), "channels": take.motion.shape[1],
           "ours_read_s": round(ours_read, 4), "ours_write_s": round(ours_write, 4)}
    try:
        import bvhio
    except ImportError:
        row["bvhio"] = "not installed: pip install bvhio to compare"
        return row
    theirs_read = best_of(lambda: bvhio.readAsBvh(str(path)), repeats)
    container = bvhio.readAsBvh(str(path))
    theirs_out = str(tmp / "bvhio.bvh")
    theirs_write = best_of(lambda: bvhio.writeBvh(theirs_out, container, percision=PRECISION), repeats)
    row.update({
        "bvhio_read_s": round(theirs_read, 4), "bvhio_write_s": round(theirs_write, 4),
        "read_ratio_bvhio_over_ours": round(theirs_read / ours_read, 2),
        "write_ratio_bvhio_over_ours": round(theirs_write / ours_write, 2),
    })
    return row


def bvh_figures(repeats: int, frames: int, joints: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        if REAL_BVH.is_file():
            rows.append(bvh_case("real MVN export", REAL_BVH, repeats, tmp))
        else:
            rows.append({"case": "real MVN export", "skipped": f"{REAL_BVH} not found"})
        synthetic = tmp / "synthetic.bvh"
        write_bvh(synthetic, synthetic_bvh(frames, joints), precision=PRECISION)
        rows.append(bvh_case(f"synthetic {frames} frames x {joints} joints", synthetic, repeats, tmp))
    return rows


REAL_MVNX = ROOT.parent / "shared" / "data" / "real" / "xsens_upperbody_take.mvnx"


def peak_memory_mb(fn: Callable[[], object]) -> float:
    import gc
    import tracemalloc

    gc.collect()
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def long_mvnx(source: Path, frames: int, out: Path) -> Path:
    """The take with its normal frames repeated (indices and times renumbered) up to ``frames``."""
    import re

    text = source.read_text(encoding="utf-8")
    normal = re.findall(r"<frame [^>]*type=\"normal\"[^>]*>.*?</frame>", text, flags=re.S)
    head = text[: text.index(normal[0])]
    tail = text[text.index(normal[-1]) + len(normal[-1]):]
    period_ms = 1000.0 / float(re.search(r'frameRate="([0-9.]+)"', text).group(1))
    body = []
    for k in range(frames):
        frame = normal[k % len(normal)]
        frame = re.sub(r' index="\d+"', f' index="{k}"', frame, count=1)
        frame = re.sub(r' time="\d+"', f' time="{round(k * period_ms)}"', frame, count=1)
        body.append(frame)
    out.write_text(head + "\n".join(body) + tail, encoding="utf-8")
    return out


def mvnx_figures(repeats: int, frames: int) -> dict:
    from ingest.mvnx import load_mvnx

    if not REAL_MVNX.is_file():
        return {"skipped": f"no real take at {REAL_MVNX}"}
    try:
        import mvnx as mvnx_package
    except ImportError:
        return {"skipped": "the mvnx package is not installed (pip install mvnx: the `bench` extra)"}
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, path in (("real take (112 frames)", REAL_MVNX),
                            (f"long take ({frames} frames)", long_mvnx(REAL_MVNX, frames, Path(tmp) / "long.mvnx"))):
            ours_s = best_of(lambda: load_mvnx(path), repeats)
            theirs_s = best_of(lambda: mvnx_package.load(str(path)), repeats)
            ours_mb = peak_memory_mb(lambda: load_mvnx(path))
            theirs_mb = peak_memory_mb(lambda: mvnx_package.load(str(path)))
            cases.append({"case": label, "file_mb": round(path.stat().st_size / 1e6, 2),
                          "ours_s": round(ours_s, 4), "mvnx_package_s": round(theirs_s, 4),
                          "time_ratio_theirs_over_ours": round(theirs_s / ours_s, 2),
                          "ours_peak_mb": round(ours_mb, 1), "mvnx_package_peak_mb": round(theirs_mb, 1),
                          "memory_ratio_theirs_over_ours": round(theirs_mb / ours_mb, 2)})
    return {"cases": cases}


MVN_RATE_HZ = 60
_MEASURE = """
import json, sys, time
sys.path.insert(0, {root!r})
from ingest.mvnx import MvnxReader, load_mvnx

def status_mb(key):  # VmRSS (now) or VmHWM (peak since the last reset), Linux /proc
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")

try:
    open("/proc/self/clear_refs", "w").write("5")  # reset the peak to what is resident now
except OSError:
    pass
start = status_mb("VmRSS")
t0 = time.perf_counter()
if {mode!r} == "stream":
    frames = 0
    with MvnxReader({path!r}) as reader:
        for frame in reader.frames():
            frames += 1
else:
    take = load_mvnx({path!r})
    frames = take.frame_count
seconds = time.perf_counter() - t0
print(json.dumps({{"frames": frames, "seconds": seconds, "start_rss_mb": start, "peak_rss_mb": status_mb("VmHWM")}}))
"""


def synthetic_mvnx(tmp: Path) -> Path:
    """A 240-frame MVNX of the shipped MVN stream, written by ingest.mvnx_writer through a session."""
    import dataclasses

    from core.samples import Sample
    from devices.decoding import decode_capture
    from devices.registry import KINDS
    from sim.streams import stream_path
    from ingest.mvnx_writer import write_session_mvnx
    from ingest.session import SessionWriter, open_session
    from ingest.session_format import device_message_json

    session = tmp / "mvn.mcap"
    with SessionWriter(session) as writer:
        writer.add_device("suit", "xsens-mvn", url="udp://:9763")
        t = 0
        for item in decode_capture(KINDS["xsens-mvn"], stream_path(ROOT / "data" / "streams", KINDS["xsens-mvn"])):
            if isinstance(item, Sample):
                t = item.counter * (1_000_000_000 // MVN_RATE_HZ)
                writer.write_sample("suit", dataclasses.replace(item, session_time_ns=t), t)
            else:
                writer.write_event("suit", t, device_message_json(item))
    out = tmp / "take.mvnx"
    write_session_mvnx(open_session(session), out)
    return out


def repeat_mvnx(source: Path, frames: int, out: Path, rate_hz: float = MVN_RATE_HZ) -> Path:
    """``source``'s normal frames repeated to ``frames`` (index and time renumbered), streamed to ``out``."""
    import re

    text = source.read_text(encoding="utf-8")
    normal = re.findall(r"[ \t]*<frame [^>]*type=\"normal\"[^>]*>.*?</frame>\n", text, flags=re.S)
    head = text[: text.index(normal[0])]
    tail = text[text.index(normal[-1]) + len(normal[-1]):]
    # each template frame split around its index and time attributes, so renumbering is a join
    parts = [re.split(r'(?<= time=")\d+(?=")|(?<= index=")\d+(?=")', f, maxsplit=2) for f in normal]
    order = [re.findall(r' (time|index)="', f)[:2] for f in normal]
    with open(out, "w", encoding="utf-8") as handle:
        handle.write(head)
        batch = []
        for k in range(frames):
            p, names = parts[k % len(parts)], order[k % len(parts)]
            values = {"time": str(round(k * 1000.0 / rate_hz)), "index": str(k)}
            batch.append(p[0] + values[names[0]] + p[1] + values[names[1]] + p[2])
            if len(batch) == 4096:
                handle.write("".join(batch))
                batch.clear()
        handle.write("".join(batch))
        handle.write(tail)
    return out


def _measure(mode: str, path: Path) -> dict:
    import subprocess

    code = _MEASURE.format(root=str(ROOT), mode=mode, path=str(path))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    row = json.loads(done.stdout)
    row["growth_mb"] = round(row["peak_rss_mb"] - row["start_rss_mb"], 1)
    return {k: round(v, 2) if isinstance(v, float) else v for k, v in row.items()}


def mvnx_hour_figures(seconds: float, load_all_seconds: float | None = None) -> dict:
    """Streaming a long MVNX vs loading (a prefix of) it whole: peak RSS and time (module docstring)."""
    frames = int(round(seconds * MVN_RATE_HZ))
    load_frames = frames if load_all_seconds is None else int(round(min(seconds, load_all_seconds) * MVN_RATE_HZ))
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        source = synthetic_mvnx(tmp)
        start = time.perf_counter()
        long_path = repeat_mvnx(source, frames, tmp / "hour.mvnx")
        made_s = time.perf_counter() - start
        size_mb = long_path.stat().st_size / 1e6
        stream = _measure("stream", long_path)
        part = long_path if load_frames == frames else repeat_mvnx(source, load_frames, tmp / "part.mvnx")
        load_all = _measure("load", part)
        load_all["file_mb"] = round(part.stat().st_size / 1e6, 1)
    per_frame_mb = load_all["growth_mb"] / max(load_all["frames"], 1)
    return {
        "frames": frames, "segments": 23, "rate_hz": MVN_RATE_HZ, "file_mb": round(size_mb, 1),
        "made_in_s": round(made_s, 1),
        "stream": stream, "load_all": load_all,
        "load_all_growth_extrapolated_to_file_mb": round(per_frame_mb * frames, 1),
        "stream_growth_over_file_size": round(stream["growth_mb"] / size_mb, 4),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes everywhere, for a quick look")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--frames", type=int, default=10_000)
    parser.add_argument("--joints", type=int, default=60)
    parser.add_argument("--mvnx-frames", type=int, default=6000)
    parser.add_argument("--hour-seconds", type=float, default=3600.0, help="length of the long MVNX (s at 60 Hz)")
    parser.add_argument("--load-all-seconds", type=float, default=None,
                        help="the prefix of it that load_mvnx loads whole, for comparison (default: all of it)")
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.frames, args.mvnx_frames = 1, 1000, 600
        args.hour_seconds, args.load_all_seconds = 60.0, 60.0
    result = {"python": platform.python_version(), "machine": platform.machine(),
              "bvh": bvh_figures(args.repeats, args.frames, args.joints),
              "mvnx": mvnx_figures(args.repeats, args.mvnx_frames),
              "mvnx_hour": mvnx_hour_figures(args.hour_seconds, args.load_all_seconds)}
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

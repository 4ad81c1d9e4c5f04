"""Recording under load: 4 devices over real loopback transports into one session; prints JSON.

Three 23-segment Xsens MVN suits at 240 Hz (UDP, one port each) and one Xsens MTi at 400 Hz (a
pseudo-terminal serial port) stream for --duration seconds into `cli.py record`, run as a child
process as a user would. Reported: samples sent and recorded per device (target: none lost), the
recorder's peak RSS (target <= 300 MB), file size and write bandwidth, and the recorder's CPU time
per device and per second of recording.
Usage: python benchmarks/record.py [--duration 30]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from devices import mvn, xbus  # noqa: E402
from devices.transports import free_udp_port  # noqa: E402
from devices.replay import PtyReplay  # noqa: E402
from sim.segment_motion import generate_motion  # noqa: E402
from ingest.session import open_session, summarize  # noqa: E402

MVN_RATE_HZ = 240.0
XBUS_RATE_HZ = 400.0
SUITS = 3
CYCLE_S = 10.0  # the MVN motion is encoded once for this long and looped with fresh counters
START_GRACE_S = 3.0  # time for the recorder to open its ports before the devices start


def mvn_sender(port: int, duration_s: float, sent: list[int], t0: float) -> None:
    import socket

    motion = generate_motion(CYCLE_S, MVN_RATE_HZ)
    cycle = [bytearray(d) for _, d in mvn.encode_motion(motion, rate_hz=MVN_RATE_HZ) if d[4:6] == b"02"]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n = int(duration_s * MVN_RATE_HZ)
    for k in range(n):
        datagram = cycle[k % len(cycle)]
        struct.pack_into(">I", datagram, 6, k)  # sample counter
        struct.pack_into(">I", datagram, 12, int(k * 1000 / MVN_RATE_HZ))  # time code, ms
        delay = t0 + k / MVN_RATE_HZ - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        sock.sendto(datagram, ("127.0.0.1", port))
        sent[0] += 1
    sock.close()


def watch_peak_rss(pid: int, peak_kb: list[int]) -> None:
    """The child's VmHWM (peak RSS of its own image, reset at exec): read until it exits.

    getrusage(RUSAGE_CHILDREN) would also count the benchmark's own pages that the child held
    between fork and exec, and so report this process's size, not the recorder's.
    """
    status = Path(f"/proc/{pid}/status")
    while True:
        try:
            for line in status.read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak_kb[0] = max(peak_kb[0], int(line.split()[1]))
        except (OSError, ValueError):
            return
        time.sleep(0.2)


def xbus_schedule(duration_s: float) -> tuple[list[tuple[float, bytes]], int]:
    frames: list[tuple[float, bytes]] = []
    chunk_s = 20.0
    produced = 0
    while produced < duration_s * XBUS_RATE_HZ:
        motion = generate_motion(chunk_s, 240.0)
        units = xbus.encode_motion(motion, rate_hz=XBUS_RATE_HZ, counter_start=produced % 65536,
                                   sample_time_fine_start=produced * 25)
        for t_ns, data in units:
            if produced >= duration_s * XBUS_RATE_HZ:
                break
            frames.append((produced / XBUS_RATE_HZ, data))
            produced += 1
    return frames, produced


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of streaming (README: 600)")
    args = parser.parse_args()
    with TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        ports = [free_udp_port() for _ in range(SUITS)]
        schedule, xbus_frames = xbus_schedule(args.duration)
        # the playback clock waits for the recorder to open the port: pyserial's open() discards
        # whatever is already waiting in it
        pty = PtyReplay([(START_GRACE_S + t, d) for t, d in schedule], wait_for_reader=True)
        specs = [f"xsens-mvn@udp://127.0.0.1:{port}#suit{i}" for i, port in enumerate(ports)]
        specs.append(f"xbus@serial://{pty.path}?baud=921600#mti")
        record_s = START_GRACE_S + args.duration + 2.0
        child = subprocess.Popen([sys.executable, str(ROOT / "cli.py"), "record", *specs, "--out", str(out),
                                  "--duration", str(record_s)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        peak_kb = [0]
        watcher = threading.Thread(target=watch_peak_rss, args=(child.pid, peak_kb), daemon=True)
        watcher.start()
        t0 = time.monotonic() + START_GRACE_S
        sent = [[0] for _ in range(SUITS)]
        threads = [threading.Thread(target=mvn_sender, args=(port, args.duration, sent[i], t0), daemon=True)
                   for i, port in enumerate(ports)]
        pty.start()
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        child.communicate(timeout=record_s + 60)
        watcher.join(timeout=2.0)
        pty.close()
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        summary = summarize(open_session(out))
        size = out.stat().st_size
    recorded = {name: info.get("samples", 0) for name, info in summary["devices"].items()}
    expected = {f"suit{i}": sent[i][0] for i in range(SUITS)}
    expected["mti"] = xbus_frames
    cpu_s = usage.ru_utime + usage.ru_stime
    print(json.dumps({
        "benchmark": "record",
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "duration_s": args.duration,
        "devices": {name: {"sent": expected[name], "recorded": recorded.get(name, 0),
                           "lost": expected[name] - recorded.get(name, 0)} for name in expected},
        "samples_lost_total": sum(expected[n] - recorded.get(n, 0) for n in expected),
        "recorder_peak_rss_mb": round(peak_kb[0] / 1024, 1),
        "file_mb": round(size / 1e6, 2),
        "write_mb_per_s": round(size / 1e6 / args.duration, 3),
        "recorder_cpu_s": round(cpu_s, 2),
        "recorder_cpu_per_device_pct": round(100 * cpu_s / record_s / len(expected), 2),
    }, indent=2))


if __name__ == "__main__":
    main()

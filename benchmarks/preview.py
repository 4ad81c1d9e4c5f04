"""Speed of the live preview (issue 14); prints one JSON object.

Four devices at 240 Hz (an Xsens MVN suit of 23 segments and three loose IMUs) plus Kinect fits at
30 Hz are fed to the preview (preview.live.LivePreview with the real rerun view saving an .rrd, the
real device monitor and the online fusion) on their own time base:
- real time (--seconds of session time at 1x): refreshes logged per second (target >= 30 Hz) and the
  preview's CPU share (the process's CPU time over wall time, and the preview's own busy time);
- as fast as it goes: refreshes per second of wall time the preview could log (its headroom).
Usage: python benchmarks/preview.py [--seconds 20]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from benchmarks.machine import cpu_name

RATE_HZ = 240.0
FIT_HZ = 30.0
TARGET_REFRESH_HZ = 30.0


class ListedFits:
    """Fits handed to the preview as they become due on the played clock (a fitter streaming them)."""

    def __init__(self, fits, clock):
        self.fits, self.clock, self.next = fits, clock, 0

    def poll(self):
        now = self.clock()
        out = []
        while self.next < len(self.fits) and self.fits[self.next].time_s <= now:
            out.append(self.fits[self.next])
            self.next += 1
        return out


def make_inputs(seconds: float):
    from body.skeleton import skeleton_from_height
    from body.so3 import matrices_to_axis_angle
    from core.conventions import MVN_SEGMENTS, NS_PER_S
    from core.samples import Sample
    from preview.fits_source import FitFrame
    from preview.live import mvn_body_frame
    from sim.segment_motion import generate_motion

    motion = generate_motion(seconds, RATE_HZ)
    skeleton = skeleton_from_height(1.75)
    rng = np.random.default_rng(0)
    items, fits = [], []
    for k, t in enumerate(motion.time_s):
        ns = int(round(t * NS_PER_S))
        suit = Sample("xsens-mvn", "suit", k, ns, tuple(MVN_SEGMENTS), message="02",
                      quaternion=motion.quaternion[k], position=motion.position[k], session_time_ns=ns)
        items.append(("suit", suit))
        for i in range(3):
            imu = Sample("xbus", f"imu{i}", k, ns, ("imu",), quaternion=motion.quaternion[k, i:i + 1],
                         acceleration=rng.normal(0, 0.1, (1, 3)) + [0, 0, 9.81], rate_of_turn=rng.normal(0, 0.1, (1, 3)),
                         session_time_ns=ns)
            items.append((f"imu{i}", imu))
        if k % int(RATE_HZ / FIT_HZ) == 0:
            frame = mvn_body_frame(suit, skeleton)
            fits.append(FitFrame(time_s=t, poses=matrices_to_axis_angle(frame.local[None])[0],
                                 trans=frame.trans + rng.normal(0, 0.01, 3), betas=np.zeros(10), source="benchmark"))
    return items, fits, skeleton


def run_preview(items, fits, skeleton, speed: float, rrd: Path) -> dict:
    from preview.live import LivePreview, PreviewSettings, play
    from preview.monitor import DeviceMonitor
    from preview.view import PreviewView, choose_target

    view = PreviewView(choose_target(rrd, False), application_id="couch-mocap preview benchmark")
    clock = {"now": 0.0}
    source = ListedFits(fits, lambda: clock["now"])
    monitor = DeviceMonitor()
    live = LivePreview(view, monitor, skeleton, PreviewSettings(), fits=source, fuse=True)

    def stamped():
        for device_id, sample in items:
            clock["now"] = sample.session_time_ns / 1e9
            yield device_id, sample

    wall0, cpu0 = time.perf_counter(), time.process_time()
    play(stamped(), live, speed=speed)
    view.close()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    counts = live.counts
    return {"wall_s": round(wall, 2), "refreshes": counts.ticks, "refreshes_per_s": round(counts.ticks / wall, 1),
            "samples_per_s": round(len(items) / wall, 0), "fused_frames": counts.fused_frames,
            "process_cpu_share": round(cpu / wall, 3), "preview_busy_share": round(counts.busy_s / wall, 3),
            "rrd_bytes": rrd.stat().st_size if rrd.exists() else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    items, fits, skeleton = make_inputs(args.seconds)
    with tempfile.TemporaryDirectory() as tmp:
        live = run_preview(items, fits, skeleton, 1.0, Path(tmp) / "live.rrd")
        fast = run_preview(items, fits, skeleton, 0.0, Path(tmp) / "fast.rrd")
    out = {"benchmark": "preview", "machine": f"{cpu_name()}, {os.cpu_count()} cores",
           "devices": "xsens-mvn 23 segments + 3 loose IMUs, each 240 Hz; Kinect fits 30 Hz",
           "session_s": args.seconds, "real_time": live, "as_fast_as_possible": fast,
           "target_refresh_hz": TARGET_REFRESH_HZ,
           "meets_target": live["refreshes_per_s"] >= TARGET_REFRESH_HZ * 0.95}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()

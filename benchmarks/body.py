"""Forward-kinematics throughput of the SMPL skeleton on one core; prints one JSON object.

Target (issue 4): numpy FK for 100,000 frames x 24 joints in <= 0.2 s on one core. Figures are
medians over repeated runs: "fk_matrices_s" from local rotation matrices (N, 24, 3, 3) + trans to
joint positions and global rotations; "fk_axis_angle_s" the same from AMASS axis-angle poses
(N, 72), Rodrigues included (the whole conversion, held to the same target); "rodrigues_s" the
axis-angle -> matrix conversion alone (pose_to_matrices, written out as (N, 24, 3, 3)).
Usage: python benchmarks/body.py [--frames 100000] [--repeats 5]
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, as the target says

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from body.skeleton import forward_kinematics, pose_to_matrices, skeleton_from_height  # noqa: E402

TARGET_S = 0.2


def _median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    skeleton = skeleton_from_height(1.75)
    poses = rng.normal(0.0, 0.4, (args.frames, 72))
    trans = rng.normal(size=(args.frames, 3))
    local = pose_to_matrices(poses)
    forward_kinematics(skeleton, local[:10], trans[:10])  # warm up
    fk_matrices = _median_s(lambda: forward_kinematics(skeleton, local, trans), args.repeats)
    fk_axis_angle = _median_s(lambda: forward_kinematics(skeleton, poses, trans), args.repeats)
    rodrigues = _median_s(lambda: pose_to_matrices(poses), args.repeats)
    print(json.dumps({
        "benchmark": "body",
        "frames": args.frames,
        "joints": 24,
        "repeats": args.repeats,
        "fk_matrices_s": round(fk_matrices, 4),
        "fk_axis_angle_s": round(fk_axis_angle, 4),
        "rodrigues_s": round(rodrigues, 4),
        "fk_matrices_frames_per_s": round(args.frames / fk_matrices),
        "fk_axis_angle_frames_per_s": round(args.frames / fk_axis_angle),
        "target_s": TARGET_S,
        "meets_target": fk_matrices <= TARGET_S,
        "axis_angle_meets_target": fk_axis_angle <= TARGET_S,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
    }))


if __name__ == "__main__":
    main()

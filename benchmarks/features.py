"""Throughput of the COUCH feature builder (synth.features); prints one JSON object.

Target (issue 11): the COUCH dataset's size, 3 hours at 30 fps (324,000 frames), in under 5 minutes
on 2 cores. Measured on procedural takes (sim.capture.sitting_motion: standing, stepping to the chair,
sitting down, sitting with hand contacts, standing up) of ``--seconds`` each (the dataset's takes
average about 22 s: 3 h over 500 sequences), captured at ``--fps`` (the dataset's mocap runs at 60
fps, so by default every take is resampled to 30 fps first, as it would be) with the box chair they
sit on, one FeatureExtractor for all of them (the chair's sensors are built once per chair; the
dataset has 20 chairs, and that cost is reported apart). The figure is frames of features (at 30 fps)
per second of wall time over every take, the best of ``--repeats`` runs; the projection is linear
(each take costs in proportion to its frames). The stage times come from separate calls of the same
pieces on the same takes. Usage: python benchmarks/features.py [--takes 20] [--seconds 30] [--fps 60]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from fusion.align import RigidTransform
from sim.capture import Chair, sitting_motion
from synth.chair import ChairMesh, box_mesh, merge_meshes
from synth.features import FeatureExtractor, FeatureSettings, character_roots
from synth.labels import interaction_labels
from synth.phases import local_phases

DATASET_FRAMES = 3 * 3600 * 30  # COUCH: 3 hours at the models' 30 fps
TARGET_S = 300.0


def box_chair(chair: Chair) -> ChairMesh:
    """sim.capture.Chair's seat and backrest as a ChairMesh, placed where the capture places it."""
    d, w, top = chair.seat_depth_m, chair.seat_width_m, chair.seat_height_m
    seat = box_mesh([-d / 2, -w / 2, top - chair.seat_thickness_m], [d / 2, w / 2, top])
    back = box_mesh([-d / 2 - chair.backrest_thickness_m, -w / 2, top - chair.seat_thickness_m],
                    [-d / 2, w / 2, top + chair.backrest_height_m])
    v, f = merge_meshes([seat, back])
    return ChairMesh(v, f, RigidTransform(chair.rotation, chair.translation), name="box chair")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--takes", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--fps", type=float, default=60.0, help="the takes' capture rate (resampled to 30 fps)")
    parser.add_argument("--phases", default="starke", choices=("starke", "ramp"))
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()

    chair = box_chair(Chair())
    takes = [sitting_motion(args.seconds, fps=args.fps, seed=seed) for seed in range(args.takes)]
    start = time.perf_counter()
    extractor = FeatureExtractor(chair, FeatureSettings(phases=args.phases))
    build_s = time.perf_counter() - start
    extractor.features(takes[0])  # warm up (open3d's scene, imports)

    runs, frames = [], 0
    for _ in range(args.repeats):
        start = time.perf_counter()
        frames = 0
        for take in takes:
            f = extractor.features(take)
            frames += f.frame_count
            f.posenet_input()  # the assembled vector is part of the job
        runs.append(time.perf_counter() - start)
    total_s = min(runs)
    fps = frames / total_s

    # stage times, the same pieces called apart on the same takes (30 fps)
    stages = {"resample_s": 0.0, "labels_s": 0.0, "phases_s": 0.0, "interaction_s": 0.0, "environment_s": 0.0}
    for take in takes:
        t0 = time.perf_counter()
        m = take.resample(30.0) if args.fps != 30.0 else take
        t1 = time.perf_counter()
        labels = interaction_labels(m, chair)
        t2 = time.perf_counter()
        if args.phases == "starke":
            local_phases(labels.hand_contacts, 30.0, method="starke")
        t3 = time.perf_counter()
        root, forward = character_roots(m.joints)
        yaw = np.arctan2(forward[:, 1], forward[:, 0])
        extractor.interaction.sense(root, root_yaw=yaw)
        t4 = time.perf_counter()
        extractor.environment.sense(root, root_yaw=yaw)
        t5 = time.perf_counter()
        for key, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            stages[key] += dt

    print(json.dumps({
        "benchmark": "features",
        "takes": args.takes,
        "take_s": args.seconds,
        "capture_fps": args.fps,
        "phases": args.phases,
        "frames_30fps": frames,
        "posenet_input_values": extractor.layouts.posenet_input.total,
        "controlnet_input_values": extractor.layouts.controlnet_input.total,
        "seconds": round(total_s, 3),
        "runs_s": [round(r, 3) for r in runs],
        "frames_per_s": round(fps),
        "extractor_build_s": round(build_s, 3),
        "stages_s": {k: round(v, 3) for k, v in stages.items()},
        "dataset_frames": DATASET_FRAMES,
        "projected_dataset_s": round(DATASET_FRAMES / fps + 20 * build_s, 1),  # + one extractor per chair
        "target_s": TARGET_S,
        "meets_target": DATASET_FRAMES / fps + 20 * build_s <= TARGET_S,
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
    }))


if __name__ == "__main__":
    main()

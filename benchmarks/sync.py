"""Time sync against ground truth on real and procedural motion; calibrates the sync's confidence.

Prints one JSON object. Every case: a truth motion (a window of a real recording, or of the
project's procedural sitting motion), its inertial and Kinect inputs made by sim.capture.
simulate_capture with one noise setting and one true offset, then fusion.sync.estimate_time_sync on
them exactly as fuse calls it. Recorded per case: the offset error, the confidence, the peak and
runner-up correlations.

Truths (real data from ../shared/data/real, each skipped with the reason where absent):
- the Xsens MVN take (1.85 s, upper body, 60 Hz);
- the CMU clips (ingest.motion_files.read_motion): 14_27 (sitting down on a stool, sitting, standing
  up, 17.9 s) cut into windows of 2, 5 and 15 s, and 07_01 (a walk, 2.6 s);
- sim.capture.sitting_motion (seeds 0..), windows of 2, 5, 15 and 60 s.
Noise settings: "default" (KinectDefects as the fusion benchmark: 3 deg, 2 cm, occlusions, 3% bad
fits) and "issue-10" (3 deg and 1.5 cm per frame, no occlusion, no bad fits); offsets drawn in
0.1..0.5 s and 0.5..3 s.

Calibration (the rule the README states): cases are split in two halves by case number; on the
calibration half, C is the smallest confidence such that at least 99% of the cases at or above C
have |offset error| <= 10 ms; the report half states what fraction of its cases above C are within
10 ms, and how many fall below C (where fuse stops and asks for --offset).
Usage: python benchmarks/sync.py [--quick] [--seeds N]
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "2")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from body.retarget import skeleton_from_motion  # noqa: E402
from core.errors import InputError  # noqa: E402
from fusion.fuse import sync_inputs  # noqa: E402
from fusion import sync as sync_module  # noqa: E402
from fusion.sync import estimate_time_sync  # noqa: E402
from sim.capture import InertialDefects, KinectDefects, real_take, simulate_capture, sitting_motion  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "real"
TOLERANCE_S = 0.010
COVERAGE = 0.99
NOISE = {
    "default": KinectDefects(),
    "issue-10": KinectDefects(position_jitter_cm=1.5, rotation_jitter_deg=3.0, occluded_runs=0, bad_fit_fraction=0.0),
}
OFFSET_RANGES = ((0.1, 0.5), (0.5, 3.0))


def _windows(motion, lengths_s, rng, per_length: int):
    """Windows of ``motion`` (start at a random frame), re-timed to start at 0."""
    out = []
    span = motion.time[-1] - motion.time[0]
    for length in lengths_s:
        if length > span + 1e-9:
            continue
        for _ in range(per_length if length < span - 1e-9 else 1):
            start = motion.time[0] + rng.uniform(0.0, span - length)
            keep = (motion.time >= start - 1e-9) & (motion.time <= start + length + 1e-9)
            m = _take(motion, keep)
            out.append((length, m))
    return out


def _take(motion, keep):
    fields = {k: getattr(motion, k)[keep] for k in ("poses", "trans", "joints", "time", "foot_contacts", "valid",
                                                    "provenance")}
    fields["time"] = fields["time"] - fields["time"][0]
    return replace(motion, **fields)


def truths(quick: bool, seeds: int, log):
    """[(name, Motion, skeleton)] on every truth available."""
    rng = np.random.default_rng(7)
    per = 1 if quick else 3
    out = []
    if (REAL / "xsens_upperbody_take.mvnx").exists():
        motion, sk = real_take(REAL / "xsens_upperbody_take.mvnx")
        out.append(("xsens take 1.85 s", motion, sk))
    else:
        log(f"real Xsens take absent ({REAL}): skipped")
    for clip, lengths in (("14_27", (2.0, 5.0, 15.0)), ("07_01", (2.6,))):
        path = REAL / "cmu" / f"{clip}.bvh"
        if not path.exists():
            log(f"CMU clip {clip} absent ({path}): skipped")
            continue
        try:
            from ingest.motion_files import read_motion

            motion = read_motion(path)
        except InputError as error:  # a reader that does not know this release yet
            log(f"CMU clip {clip} not readable: {error}")
            continue
        motion = motion.resample(60.0)
        sk = skeleton_from_motion(motion)
        for length, window in _windows(motion, lengths, rng, per):
            out.append((f"cmu {clip} {length:g} s", window, sk))
    for seed in range(seeds):
        motion = sitting_motion(60.0, 60.0, seed=seed)
        sk = skeleton_from_motion(motion)
        for length, window in _windows(motion, (2.0, 5.0, 15.0, 60.0), rng, per):
            out.append((f"procedural {length:g} s", window, sk))
    return out


def run_case(truth, skeleton, noise: KinectDefects, offset_s: float, seed: int) -> dict:
    kinect = replace(noise, time_offset_s=offset_s)
    duration = float(truth.time[-1] - truth.time[0])
    # occlusions scaled to the take: the default's 3 runs are for minutes, not seconds
    kinect = replace(kinect, occluded_runs=min(kinect.occluded_runs, int(duration // 20)))
    capture = simulate_capture(truth, InertialDefects(), kinect, seed=seed, skeleton=skeleton)
    args, kwargs = sync_inputs(capture.imu, capture.fits, skeleton)
    started = time.perf_counter()
    try:
        sync = estimate_time_sync(*args, **kwargs)
    except InputError as error:
        return {"error": str(error), "true_offset_s": capture.true_time_offset_s}
    return {"offset_error_ms": 1000.0 * (sync.offset_s - capture.true_time_offset_s),
            "confidence_shipped": sync.confidence, "peak": sync.peak_correlation, "on_border": sync.on_border,
            "runner_up": sync.candidates[0][1] if sync.candidates else float("nan"),
            # the shipped scale taken out again: calibrate() chooses it anew on the calibration half
            "raw_uncertainty_ms": 1000.0 * sync.uncertainty_s / sync_module.UNCERTAINTY_SCALE,
            "seconds": time.perf_counter() - started}


def uncertainty_scale(cases: list[dict]) -> float:
    """The scale that makes the raw standard errors true ones: on the cases on the right peak (within
    0.1 s), median(|error| / raw sigma) over the median of |N(0, 1)| (0.6745)."""
    ratios = [abs(c["offset_error_ms"]) / c["raw_uncertainty_ms"] for c in cases
              if "peak" in c and abs(c["offset_error_ms"]) < 100 and np.isfinite(c["raw_uncertainty_ms"])]
    return float(np.median(ratios) / 0.6745) if ratios else 1.0


def apply_scale(cases: list[dict], scale: float) -> None:
    for c in cases:
        if "peak" in c:
            c["confidence"] = sync_module._confidence(c["peak"], c["runner_up"], c["on_border"],
                                                      scale * c["raw_uncertainty_ms"] / 1000.0)


def calibrate(cases: list[dict]) -> float | None:
    """The smallest confidence C with >= COVERAGE of the cases at or above it within TOLERANCE_S."""
    scored = sorted((c["confidence"], abs(c["offset_error_ms"]) <= 1000 * TOLERANCE_S) for c in cases
                    if "confidence" in c)
    if not scored:
        return None
    conf = np.array([s[0] for s in scored])
    good = np.array([s[1] for s in scored], float)
    # fraction good among the cases at or above each candidate threshold
    tail_good = np.cumsum(good[::-1])[::-1]
    tail_n = np.arange(len(good), 0, -1)
    ok = tail_good / tail_n >= COVERAGE
    # the lowest threshold from which on every higher one also holds
    holds = np.flip(np.logical_and.accumulate(np.flip(ok)))
    idx = np.flatnonzero(holds)
    return float(conf[idx[0]]) if idx.size else None


def summarise(cases: list[dict], threshold: float | None) -> dict:
    scored = [c for c in cases if "confidence" in c]
    errors = np.array([abs(c["offset_error_ms"]) for c in scored])
    out = {"cases": len(cases), "refused_by_the_sync": len(cases) - len(scored),
           "within_10_ms": float(np.mean(errors <= 1000 * TOLERANCE_S)) if scored else None,
           "median_abs_error_ms": float(np.median(errors)) if scored else None}
    if threshold is not None and scored:
        above = [c for c in scored if c["confidence"] >= threshold]
        out["above_threshold"] = len(above)
        out["above_threshold_within_10_ms"] = (float(np.mean([abs(c["offset_error_ms"]) <= 1000 * TOLERANCE_S
                                                               for c in above])) if above else None)
        out["below_threshold_share"] = 1.0 - len(above) / len(scored)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one window per length, one offset range")
    parser.add_argument("--seeds", type=int, default=None, help="procedural seeds (default 4, --quick 1)")
    args = parser.parse_args()
    seeds = args.seeds if args.seeds is not None else (1 if args.quick else 4)

    def log(msg: str) -> None:
        print(f"[sync bench] {msg}", file=sys.stderr, flush=True)

    rng = np.random.default_rng(11)
    cases = []
    for name, truth, sk in truths(args.quick, seeds, log):
        for noise_name, noise in NOISE.items():
            for lo, hi in OFFSET_RANGES[:1] if args.quick else OFFSET_RANGES:
                offset = float(rng.uniform(lo, hi))
                case = run_case(truth, sk, noise, offset, seed=len(cases))
                cases.append({"truth": name, "noise": noise_name, "offset_s": offset, **case})
                log(f"{name:22s} {noise_name:8s} offset {offset:5.2f} s: "
                    + (f"error {case['offset_error_ms']:8.2f} ms, confidence {case['confidence_shipped']:.2f}"
                       if "peak" in case else case["error"][:80]))
    calibration, report = cases[0::2], cases[1::2]
    scale = uncertainty_scale(calibration)
    apply_scale(cases, scale)
    threshold = calibrate(calibration)
    by_truth = {}
    for c in cases:
        by_truth.setdefault(c["truth"].rsplit(" ", 2)[0] if c["truth"].startswith("procedural") else c["truth"], []).append(c)
    print(json.dumps({
        "benchmark": "sync", "tolerance_ms": 1000 * TOLERANCE_S, "coverage": COVERAGE,
        "uncertainty_scale": scale, "confidence_threshold": threshold,
        "shipped": {"uncertainty_scale": sync_module.UNCERTAINTY_SCALE,
                    "confidence_threshold": sync_module.CONFIDENCE_THRESHOLD},
        "calibration_half": summarise(calibration, threshold), "report_half": summarise(report, threshold),
        "by_truth": {k: summarise(v, threshold) for k, v in by_truth.items()},
        "cases": cases,
    }, indent=2, default=float))


if __name__ == "__main__":
    main()

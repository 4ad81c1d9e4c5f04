"""Fusion against ground truth (issue 5); prints one JSON object.

Ground truths: sim.capture.sitting_motion (procedural human-chair interaction, --duration s)
and the real MVNX take in ../shared/data/real (skipped, with the reason, where absent). From each,
sim.capture.simulate_capture makes both inputs with their defects; fusion.fuse.fuse fuses
them offline and online; everything is scored against the truth with fusion.metrics.

Each method is scored on its own frames against the truth interpolated there (the truth is on the
Kinect clock at the IMU rate; joints by cubic spline, rotations by slerp): MPJPE cm, joint angle
error deg (joints 1..23), foot skating cm on the *truth's* contact frames, jitter = mean jerk over
the truth's mean jerk on the same frames, and for the fused outputs the time-offset error ms.
- imu: the inertial input carried into the scene with the TRUE world transform and clock offset
  (capture_sim.imu_in_scene), so only its own defects count (noise, calibration, drift, contacts).
- kinect: the fits at their own 30 Hz frames; invalid (occluded) frames are excluded and counted,
  jitter is measured over runs of consecutive valid frames.
- fused_offline / fused_online: fuse(imu, fits, FuseOptions(online=...)) with the chair.
- one_euro: the Kinect joint positions and local rotations through the One Euro filter (fusion.
  one_euro), occluded frames bridged first by linear interpolation (slerp for rotations). Its
  parameters are chosen on the truth from a small grid (its best case, so the comparison is fair
  to it); the chosen ones are printed.
Targets (issue 5) printed beside each figure of the fused outputs: error below each input's (MPJPE
and angle), foot skating <= 0.5 cm, time offset within 5 ms, jitter within 10 % of the truth's.
Speed: offline fuse of 10 and 60 min at 60 Hz (sitting_motion, cycles repeated with variation;
--quick: 1 and 5 min), target <= 60 s for 60 min on 2 cores and cost linear in length; online per
frame p50/p99 ms from the online run (target p99 <= 2 ms).
--pelvis-from-feet simulates a suit whose pelvis is carried from foot to foot through its noisy legs
(sim.capture.InertialDefects.pelvis_from_feet) instead of the truth's own; --feet-placed-by-fits fuses
with FuseOptions.feet_placed_by_fits.
Usage: python benchmarks/fusion.py [--quick] [--duration 120] [--seed 0] [--no-speed] [--pelvis-from-feet]
       [--feet-placed-by-fits]
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "2")  # two cores, as the targets say

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.machine import cpu_name  # noqa: E402

import numpy as np  # noqa: E402

from core.rotations import quat_from_axis_angle, quat_to_axis_angle  # noqa: E402
from fusion import metrics  # noqa: E402
from sim.capture import (  # noqa: E402
    InertialDefects, KinectDefects, SimulatedCapture, imu_in_scene, interpolate_motion, real_take, simulate_capture,
    sitting_motion,
)
from body.motion import Motion  # noqa: E402
from body.sampling import slerp  # noqa: E402
from fusion.one_euro import one_euro, one_euro_rotations  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "real"
REAL_TAKE = REAL / "xsens_upperbody_take.mvnx"
CMU_CLIPS = (REAL / "cmu" / "14_27.bvh", REAL / "cmu" / "07_01.bvh")
PLANTED_TARGET_CM = 1.0
ENDS_TARGET = 1.5  # mean error over the first and last ENDS_FRAMES at most this times the take's median
ENDS_FRAMES = 10
SKATING_TARGET_CM = 0.5
OFFSET_TARGET_MS = 5.0
JITTER_TOLERANCE = 0.10
OFFLINE_TARGET_S = 60.0
ONLINE_P99_TARGET_MS = 2.0
# One Euro grid: cutoffs around a human motion's bandwidth (a few Hz), beta from none to strong.
ONE_EURO_MIN_CUTOFF_HZ = (0.5, 1.0, 2.0, 4.0)
ONE_EURO_BETA = (0.0, 0.5, 2.0, 8.0)
ONE_EURO_D_CUTOFF_HZ = 1.0
# The real take lasts 1.9 s: shorter occlusions than the default 0.5-2 s, else nothing would be left.
REAL_TAKE_KINECT = KinectDefects(occluded_runs=1, occluded_s=(0.2, 0.3))
# The two noise settings of the real motions (issue 10): the benchmark's own Kinect defects (occlusions
# scaled to the take), and plain per-frame noise of 3 deg and 1.5 cm with a 0.1-0.5 s offset.
REAL_NOISE = {
    "default": lambda duration, rng: KinectDefects(occluded_runs=int(duration // 20), occluded_s=(0.2, 0.6)),
    "3deg-1.5cm": lambda duration, rng: KinectDefects(position_jitter_cm=1.5, rotation_jitter_deg=3.0, occluded_runs=0,
                                                      bad_fit_fraction=0.0, time_offset_s=float(rng.uniform(0.1, 0.5))),
}


def _r(x, digits: int = 3):
    return None if x is None or not math.isfinite(x) else round(float(x), digits)


def _check(value, target: str, ok: bool) -> dict:
    return {"value": _r(value), "target": target, "pass": bool(ok)}


# ---- scoring --------------------------------------------------------------------------------------
def _valid_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    return [(a, b) for a, b in metrics.contact_runs(mask) if b - a >= 4]


def _jerk_over_runs(joints: np.ndarray, time: np.ndarray, mask: np.ndarray) -> float:
    """Mean jerk over runs of consecutive frames in ``mask`` (a gap is not a jerk), frame-weighted."""
    total, count = 0.0, 0
    for a, b in _valid_runs(mask):
        total += metrics.mean_jerk(joints[a:b], time[a:b]) * (b - a - 3)
        count += b - a - 3
    return total / count if count else float("nan")


def score(joints: np.ndarray, poses: np.ndarray, time: np.ndarray, truth: Motion, valid: np.ndarray | None = None) -> dict:
    """One method's figures against ``truth`` on its own frames (``valid`` ones only)."""
    valid = np.ones(time.shape[0], bool) if valid is None else np.asarray(valid, bool)
    inside = (time >= truth.time[0] - 1e-9) & (time <= truth.time[-1] + 1e-9)
    use = valid & inside
    at = interpolate_motion(truth, np.clip(time[inside], truth.time[0], truth.time[-1]))
    j, p, t, u = joints[inside], poses[inside], time[inside], use[inside]
    contacts = at.foot_contacts & u[:, None]
    jitter = _jerk_over_runs(j, t, u) / _jerk_over_runs(at.joints, t, u)
    per_frame = np.linalg.norm(j - at.joints, axis=-1).mean(axis=1) * 100.0
    scored = per_frame[u]
    ends = (max(float(scored[:ENDS_FRAMES].mean()), float(scored[-ENDS_FRAMES:].mean())) / float(np.median(scored))
            if scored.size > 4 * ENDS_FRAMES else float("nan"))
    return {
        "frames": int(time.shape[0]), "frames_scored": int(u.sum()),
        "frames_excluded": int(time.shape[0] - u.sum()),
        "mpjpe_cm": _r(metrics.mpjpe_cm(j, at.joints, u)),
        "joint_angle_error_deg": _r(metrics.joint_angle_error_deg(p, at.poses, u)),
        "foot_skating_cm": _r(metrics.foot_skating_cm(j, contacts)),
        "foot_slide_speed_cm_s": _r(metrics.foot_slide_speed_cm_s(j, contacts, t)),
        "jitter_ratio": _r(jitter),
        "ends_ratio": _r(ends),
        **_planted(j, at.joints, contacts),
    }


def _run_deviations_cm(joints: np.ndarray, contacts: np.ndarray) -> list[tuple[int, int, int, float]]:
    """(foot point, start, end, the largest distance of the point from its mean over the run, cm) per
    contact run of two frames or more."""
    from body.contacts import contact_points

    feet = contact_points(joints)
    out = []
    for k in range(contacts.shape[1]):
        for a, b in metrics.contact_runs(contacts[:, k]):
            if b - a >= 2:
                pts = feet[a:b, k]
                out.append((k, a, b, 100.0 * float(np.linalg.norm(pts - pts.mean(0), axis=1).max())))
    return out


def _planted(joints: np.ndarray, truth_joints: np.ndarray, contacts: np.ndarray) -> dict:
    """The largest distance of a foot joint from its mean over a true contact run (cm), over all runs;
    and the same on the contact runs where the truth's own foot point is planted (within
    PLANTED_TARGET_CM of its run mean). The real clips' contacts come from a detector on the optical
    truth, whose runs include heel roll and toe pivots of several cm: there a method that followed the
    truth exactly would "fail" the plain measure, so the target is checked on the runs that are planted."""
    method_runs = {(k, a, b): d for k, a, b, d in _run_deviations_cm(joints, contacts)}
    truth_runs = _run_deviations_cm(truth_joints, contacts)
    planted = [(k, a, b) for k, a, b, d in truth_runs if d <= PLANTED_TARGET_CM]
    return {"planted_max_deviation_cm": _r(max(method_runs.values(), default=0.0)),
            "planted_max_on_truly_planted_runs_cm": _r(max((method_runs[r] for r in planted), default=None)),
            "truly_planted_runs": f"{len(planted)} of {len(truth_runs)}"}


def rigidly_aligned(joints: np.ndarray, truth_joints: np.ndarray) -> np.ndarray:
    """``joints`` moved by the rotation and translation that bring them closest to the truth's (Kabsch
    over every joint and frame): the best the inertial input could be placed, its own errors left."""
    a = joints.reshape(-1, 3)
    b = truth_joints.reshape(-1, 3)
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return ((a - ca) @ r.T + cb).reshape(joints.shape)


def _bridge(values: np.ndarray, time: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(F, C) with invalid frames linearly interpolated between the nearest valid ones (held at the ends)."""
    good = np.flatnonzero(valid)
    out = values.copy()
    for c in range(values.shape[1]):
        out[:, c] = np.interp(time, time[good], values[good, c])
    return out


def _bridge_rotations(quats: np.ndarray, time: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(F, J, 4) with invalid frames slerped between the nearest valid ones (held at the ends)."""
    good = np.flatnonzero(valid)
    idx = np.arange(time.size)
    after = good[np.clip(np.searchsorted(good, idx), 0, good.size - 1)]
    before = good[np.clip(np.searchsorted(good, idx, side="right") - 1, 0, good.size - 1)]
    span = time[after] - time[before]
    alpha = np.where(span > 0, (time - time[before]) / np.where(span > 0, span, 1.0), 0.0)
    alpha = np.clip(alpha, 0.0, 1.0)
    return slerp(quats[before], quats[after], np.broadcast_to(alpha[:, None], quats.shape[:2]))


def one_euro_baseline(capture: SimulatedCapture, quick: bool) -> dict:
    """The One Euro filter on the Kinect fits, parameters picked on the truth (module docstring)."""
    fits = capture.fits
    km = fits.to_motion(capture.skeleton)
    t = fits.time
    joints = _bridge(km.joints.reshape(t.size, -1), t, fits.valid)
    quats = _bridge_rotations(quat_from_axis_angle(km.smpl_poses.reshape(t.size, 24, 3)), t, fits.valid)
    at = interpolate_motion(capture.truth, np.clip(t, capture.truth.time[0], capture.truth.time[-1]))
    cutoffs = ONE_EURO_MIN_CUTOFF_HZ[1:3] if quick else ONE_EURO_MIN_CUTOFF_HZ
    betas = ONE_EURO_BETA[1:3] if quick else ONE_EURO_BETA
    best_j, best_r = None, None
    for fc in cutoffs:
        for beta in betas:
            fj = one_euro(joints, t, min_cutoff_hz=fc, beta=beta, d_cutoff_hz=ONE_EURO_D_CUTOFF_HZ).reshape(-1, 24, 3)
            e = metrics.mpjpe_cm(fj, at.joints)
            if best_j is None or e < best_j[0]:
                best_j = (e, fc, beta, fj)
            fq = one_euro_rotations(quats, t, min_cutoff_hz=fc, beta=beta, d_cutoff_hz=ONE_EURO_D_CUTOFF_HZ)
            fp = quat_to_axis_angle(fq).reshape(t.size, 72)
            a = metrics.joint_angle_error_deg(fp, at.poses)
            if best_r is None or a < best_r[0]:
                best_r = (a, fc, beta, fp)
    out = score(best_j[3], best_r[3], t, capture.truth)
    out["frames_bridged"] = int((~fits.valid).sum())
    out["parameters"] = {"positions": {"min_cutoff_hz": best_j[1], "beta": best_j[2]},
                         "rotations": {"min_cutoff_hz": best_r[1], "beta": best_r[2]},
                         "d_cutoff_hz": ONE_EURO_D_CUTOFF_HZ, "chosen_on": "the truth (the baseline's best case)"}
    return out


# the command line's variant of the simulated suit and of the fusion (main)
VARIANT = {"pelvis_from_feet": False, "feet_placed_by_fits": False}


def _inertial() -> InertialDefects:
    return InertialDefects(pelvis_from_feet=VARIANT["pelvis_from_feet"])


def _fuse(capture: SimulatedCapture, online: bool):
    """(FuseResult, seconds, how the offset was found). Where the sync refuses (a take shorter than
    the overlap it needs), the fuse is run again with the true offset given, and that is said."""
    from core.errors import InputError
    from fusion.fuse import FuseOptions, fuse

    def run(offset_s):
        start = time.perf_counter()
        result = fuse(capture.imu, capture.fits, FuseOptions(online=online, offset_s=offset_s,
                                                             feet_placed_by_fits=VARIANT["feet_placed_by_fits"]),
                      skeleton=capture.skeleton, chair_poses=capture.chair_poses,
                      chair_points=capture.chair_mesh_points)
        return result, time.perf_counter() - start

    try:
        return (*run(None), "estimated")
    except InputError as exc:
        return (*run(capture.true_time_offset_s), f"given (the true offset), the sync refused: {exc}")


def _targets(fused: dict, imu: dict, kinect: dict, offset_error_ms: float | None) -> dict:
    mp, an = fused["mpjpe_cm"], fused["joint_angle_error_deg"]
    best_mp = min(v for v in (imu["mpjpe_cm"], kinect["mpjpe_cm"], imu.get("optimal_mpjpe_cm")) if v is not None)
    best_an = min(v for v in (imu["joint_angle_error_deg"], kinect["joint_angle_error_deg"]) if v is not None)
    jit, sk = fused["jitter_ratio"], fused["foot_skating_cm"]
    return {
        "mpjpe_below_inputs": _check(mp, f"< {best_mp} cm (the better input)", mp is not None and mp < best_mp),
        "angle_below_inputs": _check(an, f"< {best_an} deg (the better input)", an is not None and an < best_an),
        "foot_skating": _check(sk, f"<= {SKATING_TARGET_CM} cm", sk is not None and sk <= SKATING_TARGET_CM),
        "time_offset": (_check(offset_error_ms, f"|error| <= {OFFSET_TARGET_MS} ms", abs(offset_error_ms) <= OFFSET_TARGET_MS)
                        if offset_error_ms is not None else {"value": None, "target": "not measured: the offset was given"}),
        "jitter": _check(jit, f"within {JITTER_TOLERANCE:.0%} of the truth's (ratio 1)",
                         jit is not None and abs(jit - 1.0) <= JITTER_TOLERANCE),
        "ends": _check(fused["ends_ratio"], f"first/last {ENDS_FRAMES} frames <= {ENDS_TARGET}x the median error",
                       fused["ends_ratio"] is not None and fused["ends_ratio"] <= ENDS_TARGET),
        "planted_feet": _check(fused["planted_max_on_truly_planted_runs_cm"],
                               f"<= {PLANTED_TARGET_CM} cm on the true contact runs where the truth is planted "
                               f"({fused['truly_planted_runs']})",
                               fused["planted_max_on_truly_planted_runs_cm"] is not None
                               and fused["planted_max_on_truly_planted_runs_cm"] <= PLANTED_TARGET_CM),
    }


def evaluate(capture: SimulatedCapture, quick: bool, log) -> dict:
    truth = capture.truth
    imu = imu_in_scene(capture)
    out = {"truth": {"frames": truth.frame_count, "duration_s": _r(truth.time[-1] - truth.time[0]),
                     "rate_hz": _r(truth.mocap_framerate), "mean_jerk_m_s3": _r(metrics.mean_jerk(truth.joints, truth.time)),
                     "contact_share": _r(float(truth.foot_contacts.mean()))},
           "true_time_offset_s": capture.true_time_offset_s}
    methods = {"imu": score(imu.joints, imu.smpl_poses, imu.time, truth)}
    at_imu = interpolate_motion(truth, np.clip(imu.time, truth.time[0], truth.time[-1]))
    methods["imu_optimal_alignment"] = score(rigidly_aligned(imu.joints, at_imu.joints), imu.smpl_poses, imu.time, truth)
    km = capture.fits.to_motion(capture.skeleton)
    methods["kinect"] = score(km.joints, km.smpl_poses, km.time, truth, capture.fits.valid)
    methods["kinect"]["bad_fit_frames"] = int(capture.kinect_bad_fit.sum())
    online_ms = None
    for name, online in (("fused_offline", False), ("fused_online", True)):
        log(f"fusing {'online' if online else 'offline'} ...")
        try:
            result, seconds, offset_how = _fuse(capture, online)
        except Exception as exc:  # a failure is a result: report it, go on with the rest
            methods[name] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        fm = result.motion
        entry = score(fm.joints, fm.smpl_poses, fm.time, truth)
        estimated = offset_how == "estimated"
        err_ms = (result.sync.offset_s - capture.true_time_offset_s) * 1000.0 if estimated else None
        entry["time_offset_error_ms"] = _r(err_ms)
        entry["time_offset"] = offset_how
        entry["seconds"] = _r(seconds, 2)
        entry["time_sync_confidence"] = _r(result.sync.confidence)
        entry["targets"] = _targets(entry, {**methods["imu"],
                                            "optimal_mpjpe_cm": methods["imu_optimal_alignment"]["mpjpe_cm"]},
                                    methods["kinect"], err_ms)
        methods[name] = entry
        if online:
            online_ms = result.report.get("solver", {}).get("per_frame_ms")
    log("One Euro baseline ...")
    methods["one_euro"] = one_euro_baseline(capture, quick)
    off = methods.get("fused_offline", {})
    if "mpjpe_cm" in off:
        oe = methods["one_euro"]
        methods["fused_offline"]["vs_one_euro"] = {
            k: {"fused": off[k], "one_euro": oe[k], "fused_better": off[k] is not None and oe[k] is not None and
                (abs(off[k] - 1.0) < abs(oe[k] - 1.0) if k == "jitter_ratio" else off[k] < oe[k])}
            for k in ("mpjpe_cm", "joint_angle_error_deg", "foot_skating_cm", "jitter_ratio")}
    out["methods"] = methods
    if online_ms is not None:
        p99 = online_ms.get("p99")
        out["online_per_frame_ms"] = {
            "p50": _r(online_ms.get("median")), "p95": _r(online_ms.get("p95")), "p99": _r(p99),
            "max": _r(online_ms.get("max")),
            "p99_target": _check(p99 if p99 is not None else online_ms.get("max"),
                                 f"p99 <= {ONLINE_P99_TARGET_MS} ms" + ("" if p99 is not None else
                                                                        " (the report has no p99: its max is checked)"),
                                 (p99 if p99 is not None else online_ms.get("max", math.inf)) <= ONLINE_P99_TARGET_MS)}
    return out


def speed(minutes: tuple[float, float], seed: int, log) -> dict:
    """Offline fuse wall time on sitting_motion captures of the given lengths at 60 Hz."""
    from fusion.fuse import FuseOptions, fuse

    rows = {}
    for m in minutes:
        log(f"speed: simulating {m:g} min ...")
        truth = sitting_motion(60.0 * m, 60.0, seed=seed)
        cap = simulate_capture(truth, seed=seed)
        del truth
        log(f"speed: fusing {m:g} min offline ...")
        start = time.perf_counter()
        fuse(cap.imu, cap.fits, FuseOptions(online=False), skeleton=cap.skeleton,
             chair_poses=cap.chair_poses, chair_points=cap.chair_mesh_points)
        seconds = time.perf_counter() - start
        rows[f"{m:g}_min"] = {"frames": cap.imu.frame_count, "seconds": _r(seconds, 2),
                              "us_per_frame": _r(seconds / cap.imu.frame_count * 1e6, 1)}
        del cap
    a, b = (rows[f"{m:g}_min"] for m in minutes)
    out = {"offline": rows, "ratio_long_to_short": _r(b["seconds"] / a["seconds"], 2),
           "length_ratio": _r(minutes[1] / minutes[0], 2)}
    if minutes[1] == 60:
        out["target_60_min"] = _check(b["seconds"], f"<= {OFFLINE_TARGET_S} s", b["seconds"] <= OFFLINE_TARGET_S)
    else:
        projected = b["seconds"] * 60.0 / minutes[1]
        out["projected_60_min_s"] = _check(projected, f"<= {OFFLINE_TARGET_S} s (linear projection, --quick)",
                                           projected <= OFFLINE_TARGET_S)
    return out



def real_motions(quick: bool, seed: int, log) -> dict:
    """The CMU clips and the Xsens take at both REAL_NOISE settings (skipped, saying why, where absent)."""
    from dataclasses import replace

    from body.contacts import motion_contacts
    from body.retarget import skeleton_from_motion
    from ingest.motion_files import read_motion

    out = {}
    rng = np.random.default_rng(seed + 31)
    sources = []
    for clip in CMU_CLIPS:
        if not clip.is_file():
            out[f"cmu {clip.stem}"] = {"skipped": f"{clip} not found (the ../shared folder beside the project is absent)"}
            continue
        motion = read_motion(clip).resample(60.0)
        # optical capture carries no contacts: the truth's come from its own feet (body.contacts)
        motion = replace(motion, foot_contacts=motion_contacts(motion).contacts, contact_source="detected on the truth")
        sources.append((f"cmu {clip.stem}", motion, skeleton_from_motion(motion)))
    if REAL_TAKE.is_file():
        motion, skeleton = real_take(REAL_TAKE)
        sources.append(("xsens take", motion, skeleton))
    for name, motion, skeleton in sources:
        duration = float(motion.time[-1] - motion.time[0])
        for noise, make in REAL_NOISE.items():
            label = f"{name} ({noise})"
            log(f"{label} ...")
            try:
                capture = simulate_capture(motion, _inertial(), kinect=make(duration, rng), seed=seed, skeleton=skeleton)
                out[label] = evaluate(capture, True, log)
            except Exception as exc:  # a failure is a result
                out[label] = {"error": f"{type(exc).__name__}: {exc}"}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 30 s truth, a smaller One Euro grid, speed at 1 and 5 min")
    parser.add_argument("--duration", type=float, default=None, help="seconds of sitting_motion (default 120, --quick 30)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-speed", action="store_true", help="skip the 10/60 min speed runs")
    parser.add_argument("--pelvis-from-feet", action="store_true",
                        help="a simulated suit whose pelvis is carried from foot to foot (module docstring)")
    parser.add_argument("--feet-placed-by-fits", action="store_true", help="fuse with FuseOptions.feet_placed_by_fits")
    args = parser.parse_args()
    VARIANT.update(pelvis_from_feet=args.pelvis_from_feet, feet_placed_by_fits=args.feet_placed_by_fits)
    duration = args.duration if args.duration is not None else (30.0 if args.quick else 120.0)

    def log(msg: str) -> None:
        print(f"[fusion bench] {msg}", file=sys.stderr, flush=True)

    truths = {}
    name = f"sitting_motion {duration:g} s seed {args.seed}"
    log(f"{name}: simulating ...")
    truth = sitting_motion(duration, 60.0, seed=args.seed)
    truths[name] = evaluate(simulate_capture(truth, _inertial(), seed=args.seed), args.quick, log)
    if REAL_TAKE.is_file():
        log("real take ...")
        motion, skeleton = real_take(REAL_TAKE)
        try:
            capture = simulate_capture(motion, _inertial(), kinect=REAL_TAKE_KINECT, seed=args.seed, skeleton=skeleton)
            truths["real take (xsens_upperbody_take.mvnx)"] = dict(evaluate(capture, args.quick, log),
                                                                  note="upper-body take: the legs follow the pelvis; "
                                                                  "Kinect occlusions shortened to 0.2-0.3 s")
        except Exception as exc:
            truths["real take (xsens_upperbody_take.mvnx)"] = {"error": f"{type(exc).__name__}: {exc}"}
    else:
        truths["real take"] = {"skipped": f"{REAL_TAKE} not found (the ../shared folder beside the project is absent)"}
    truths.update(real_motions(args.quick, args.seed, log))
    result = {"benchmark": "fusion", "variant": dict(VARIANT),
              "machine": f"{cpu_name()}, {os.cpu_count()} cores, "
                         f"Python {platform.python_version()}, {os.environ['OMP_NUM_THREADS']} BLAS threads",
              "truths": truths}
    if not args.no_speed:
        result["speed"] = speed((1.0, 5.0) if args.quick else (10.0, 60.0), args.seed, log)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

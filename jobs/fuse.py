"""``fuse --imu X --fits Y --out Z.npz --report R.json``: files in, the fused Motion, its report and plots out.

--imu: a session (.mcap), an MVNX take, a BVH or a Motion npz (ingest.motion_files.read_motion).
--fits: a BEHAVE/COUCH sequence folder or a flat npz (ingest.smpl_fits.load_fits).
--chair: the chair mesh (.ply/.obj, metres, in its own frame), --chair-poses: its per-frame fitted poses
(ingest.chairs.load_chair_poses); a mesh without poses is taken to be in the scene frame already.
The report is JSON (no NaN: a value that could not be measured is null); the plots are PNGs beside it.
"""
from __future__ import annotations

import json
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from body.motion import save_motion, smplh_to_smpl
from body.skeleton import pose_to_matrices
from core.errors import UsageError
from core.files import atomic_output
from fusion.fuse import FuseOptions, fuse
from fusion.solve import SolverSettings
from fusion.sync import angular_speed
from ingest.chairs import load_chair_mesh, load_chair_poses
from ingest.motion_files import motion_from_session, read_motion
from ingest.motion_files import skeleton_spec as parse_spec
from ingest.session_format import jsonable
from ingest.smpl_fits import load_fits
from jobs.common import key_floats
from jobs.fuse_plots import write_plots


def read_inertial(path: Path, skeleton_spec: str | None):
    """The inertial input as a Motion: a session's calibrated trackers or MVN stream, or any file that
    ``convert`` reads into a Motion (.mvnx, .bvh, Motion or AMASS .npz)."""
    if not path.exists():
        raise UsageError(f"--imu {path}: no such file")
    spec = parse_spec(skeleton_spec)
    if path.suffix.lower() == ".mcap":
        return motion_from_session(path, skeleton=spec)[0]
    return read_motion(path, spec)


def run_fuse(imu_path: Path, fits_path: Path, out: Path, report_path: Path, *, chair: Path | None = None,
             chair_poses: Path | None = None, online: bool = False, offset_s: float | None = None,
             skeleton: str | None = None, fps: float | None = None, lag_s: float = 0.1, plots: bool = True,
             progress: bool = True, yaw_only: bool = True, weights: dict | None = None,
             min_confidence: float | None = None, solver_workers: int | None = None,
             feet_placed_by_fits: bool = False) -> dict:
    """The `fuse` job on files. solver_workers: processes the offline smoother may use (default one per
    core; `batch fuse` passes 1, its own workers already fill the cores)."""
    if out.suffix.lower() != ".npz":
        raise UsageError(f"--out {out}: the fused Motion is written as .npz")
    if report_path.suffix.lower() != ".json":
        raise UsageError(f"--report {report_path}: the report is written as .json")
    if lag_s <= 0:
        raise UsageError(f"--lag must be positive, not {lag_s}")
    if min_confidence is not None and not 0.0 <= min_confidence <= 1.0:
        raise UsageError(f"--min-confidence must be between 0 and 1, not {min_confidence}")
    imu = read_inertial(Path(imu_path), skeleton)
    fits = load_fits(fits_path)
    poses = points = None
    if chair_poses is not None:
        poses = load_chair_poses(chair_poses)
    if chair is not None:
        points = load_chair_mesh(chair)
    options = fuse_options(online=online, offset_s=offset_s, fps=fps, lag_s=lag_s, yaw_only=yaw_only,
                           min_sync_confidence=min_confidence, weights=weights or {},
                           solver=SolverSettings(workers=solver_workers), feet_placed_by_fits=feet_placed_by_fits)
    bar = None
    callback = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=0, unit="frame", desc="fusing online" if online else "smoothing", leave=False,
                   disable=None)  # disable=None: no bar when stderr is not a terminal

        def callback(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()
    try:
        result = fuse(imu, fits, options, chair_poses=poses, chair_points=points, progress=callback)
    finally:
        if bar is not None:
            bar.close()
    save_motion(result.motion, out)
    report = jsonable(result.report)
    report["inputs"]["inertial"]["file"] = str(imu_path)
    report["inputs"]["kinect"]["file"] = str(fits_path)
    report["output"]["file"] = str(out)
    if plots:
        report["plots"] = write_report_plots(result, imu, fits, report_path)
    with atomic_output(report_path) as handle:
        json.dump(report, handle, indent=2, allow_nan=False)
        handle.write("\n")
    return {"written": str(out), "report": str(report_path), "frames": result.motion.frame_count,
            "time_offset_s": report["time_sync"]["offset_s"], "confidence": report["time_sync"]["confidence"],
            "foot_skating_cm": report["foot_skating_cm"], "plots": report.get("plots", [])}


def fuse_options(*, weights: dict, **options):
    """FuseOptions with named weights put where they belong (smoothing or merge); unknown names refused."""
    base = FuseOptions(**options)
    smoothing = {f.name for f in fields(base.weights)}
    merge = {f.name for f in fields(base.merge_weights)}
    unknown = set(weights) - smoothing - merge
    if unknown:
        raise UsageError(f"--weight {', '.join(sorted(unknown))}: not a weight; the weights are "
                         f"{', '.join(sorted(smoothing | merge))}")
    return replace(base, weights=replace(base.weights, **{k: v for k, v in weights.items() if k in smoothing}),
                   merge_weights=replace(base.merge_weights, **{k: v for k, v in weights.items() if k in merge}))


def write_report_plots(result, imu, fits, report_path: Path) -> list[str]:
    def summed(speed: np.ndarray) -> np.ndarray:
        return np.where(np.isnan(speed).all(axis=1), np.nan, np.nansum(speed, axis=1))

    imu_speed = summed(angular_speed(imu.time, pose_to_matrices(imu.smpl_poses), imu.valid)[:, 1:])
    body = fits.poses if fits.poses.shape[1] == 72 else None
    if body is None:
        body = smplh_to_smpl(fits.poses)
    kin_speed = summed(angular_speed(fits.time, pose_to_matrices(np.nan_to_num(body)), fits.valid)[:, 1:])
    return write_plots(result, report_path, imu.time, imu_speed, fits.time, kin_speed)


def run(args) -> int:
    weights = key_floats(args.weight, "--weight")
    summary = run_fuse(args.imu, args.fits, args.out, args.report, chair=args.chair, chair_poses=args.chair_poses,
                       online=args.online, offset_s=args.offset, skeleton=args.skeleton, fps=args.fps,
                       lag_s=args.lag, plots=not args.no_plots, yaw_only=not args.full_rotation, weights=weights,
                       min_confidence=args.min_confidence, feet_placed_by_fits=args.feet_placed_by_fits)
    print(json.dumps(summary, indent=2))
    return 0

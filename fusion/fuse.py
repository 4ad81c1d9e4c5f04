"""The cleaning pipeline of the COUCH capture (supplementary 1.2): inertial poses + Kinect SMPL fits ->
one fused Motion in the scene (Kinect) frame, on the Kinect clock.

Steps, each in its own module:
1. time: the offset (and drift) between the two clocks (fusion.sync), or the user's --offset;
2. the output grid: the inertial frame rate over the time both inputs cover, on the Kinect clock;
   both inputs sampled onto it (slerp), gaps kept as gaps (body.sampling.sampling);
3. space: the rigid transform from the inertial world into the scene, robust to bad fits, then the
   slow heading and position drift of the inertial system (fusion.align);
4. the chair: its pose averaged over the session and the joints it touches (fusion.chair);
5. merge: inertial local rotations, Kinect placement and chair contacts, gaps bridged (fusion.merge);
6. Eq. 2 targets from the toe/heel flags, then the smoothing objective (fusion.solve): offline over the
   whole sequence, or --online with the fixed-lag smoother;
7. the report: what was found, and how the result compares with each input (fusion.metrics).
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from body.contacts import contact_points, detect_contacts
from body.motion import Motion, smplh_to_smpl
from body.sampling import sample_linear, sample_rotations, sampling
from body.skeleton import JOINT_COUNT, Skeleton, forward_kinematics, local_from_global, pose_to_matrices
from body.so3 import CHUNK_FRAMES, matrices_to_axis_angle
from core.conventions import FOOT_CONTACTS, SMPL_JOINTS
from core.errors import InputError, UsageError
from fusion import merge as merging
from fusion.align import RigidTransform, estimate_drift, estimate_rigid, yaw_matrix
from fusion.solve import FixedLagSmoother, Problem, SmoothingWeights, SolverSettings, contact_targets, solve_offline
from fusion.sync import CONFIDENCE_THRESHOLD, TimeSync, estimate_time_sync, user_time_sync

ALIGNMENT_MAX_FRAMES = 3000  # frames fed to the global rigid fit: plenty for 4 degrees of freedom
MIN_OVERLAP_S = 1.0
OFFSET_FRAMES = 600  # frames the segment offsets are estimated from
REPORT_FRAMES = 50_000  # the deviation averages use at most about this many evenly spread frames
DRIFT_RATE_HZ = 15.0  # frame rate the drift track is estimated at
DRIFT_WINDOW_S = 4.0  # one robust fit per 4 s window (every 2 s), smoothed over drift_time_constant_s
# A drift track needs a few windows to follow anything: a shorter take is placed by the global fit alone.
DRIFT_MIN_TAKE_S = 2 * DRIFT_WINDOW_S


@dataclass(frozen=True)
class FuseOptions:
    """online: the causal fixed-lag smoother (lag_s) instead of the offline optimisation.
    offset_s: kinect_time = imu_time + offset_s, given by the user (no estimation).
    fps: the output rate (default: the inertial rate). yaw_only: the inertial world and the scene share
    the vertical (both know gravity); False allows a full rotation. drift: correct the slow heading and
    position drift (time constant drift_time_constant_s). kinect_max_gap_s: Kinect frames further apart
    than this are not interpolated across (default 2.5 Kinect frame steps: one missing frame is bridged).
    segment_offsets: estimate each segment's constant rotation between the inertial and the Kinect body
    (the sensor-to-segment mounting error that a still-pose calibration leaves) and take it out.
    min_sync_confidence: an estimated offset below this confidence stops the fusion (InputError, so
    nothing is written on a guess); default fusion.sync.CONFIDENCE_THRESHOLD, calibrated on
    benchmarks/sync.py. feet_placed_by_fits: Eq. 2's targets moved, run by run, to where the Kinect torso
    puts the body (placement_offsets); off, they stand where the inertial feet do. Offline only: online,
    the causal running mean of a few noisy fits at a run's onset made it worse (README "Fusion")."""

    online: bool = False
    offset_s: float | None = None
    fps: float | None = None
    lag_s: float = 0.1
    yaw_only: bool = True
    drift: bool = True
    # chosen on the procedural capture and CMU 14_27 (benchmarks/fusion.py; 20, 12, 8, 6.5 and 5 s tried):
    # the lowest joint error with the first and last frames within 1.5x the median; 20 s left the ends
    # of the 120 s capture at 2.6x, one-sided windows following the drift too slowly there
    drift_time_constant_s: float = 8.0
    kinect_max_gap_s: float | None = None
    weights: SmoothingWeights = SmoothingWeights()
    merge_weights: merging.MergeWeights = merging.MergeWeights()
    solver: SolverSettings = SolverSettings()
    chair_contact_threshold_m: float | None = None
    segment_offsets: bool = True
    min_sync_confidence: float | None = None
    # off by default: on the benchmark's simulated suit, whose pelvis is the truth's, it costs 0.02-0.05 cm;
    # with a pelvis carried from foot to foot it halves the error (README "Fusion")
    feet_placed_by_fits: bool = False


@dataclass(frozen=True)
class FuseTrace:
    """Intermediate sequences on the output grid, for plots and tests."""

    time: np.ndarray  # (T,) Kinect clock
    inertial_joints: np.ndarray  # (T, 24, 3) the inertial input mapped into the scene (before smoothing)
    kinect_joints: np.ndarray  # (T, 24, 3) the Kinect fits interpolated (NaN where none)
    kinect_ok: np.ndarray  # (T,)
    inertial_ok: np.ndarray  # (T,)
    contacts: np.ndarray  # (T, 4) the flags Eq. 2 used
    foot_targets: np.ndarray  # (T, 4, 3)
    sync_signal: dict = field(default_factory=dict)


@dataclass(frozen=True)
class FuseResult:
    motion: Motion
    report: dict
    sync: TimeSync
    trace: FuseTrace


def _smpl_local(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, np.float64)
    return pose_to_matrices(poses if poses.shape[1] == 72 else smplh_to_smpl(poses))


def _rate(time: np.ndarray, what: str) -> float:
    steps = np.diff(time)
    steps = steps[steps > 0]
    if steps.size == 0:
        raise InputError(f"{what}: needs at least two frames at increasing times")
    return float(1.0 / np.median(steps))


def transform_body(local: np.ndarray, trans: np.ndarray, offsets: np.ndarray, rotation: np.ndarray,
                    translation: np.ndarray, in_place: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Move whole bodies rigidly: world rotation (T, 3, 3) or (3, 3), translation (T, 3) or (3,).
    The root's local rotation turns with the world; the pelvis p0 = trans + offsets[0] moves with it.
    in_place: overwrite ``local`` (an hour of local rotations is 370 MB: not copied for nothing)."""
    rot = np.broadcast_to(rotation, (local.shape[0], 3, 3))
    out = local if in_place else local.copy()
    out[:, 0] = rot @ local[:, 0]
    pelvis = trans + offsets[0]
    moved = np.einsum("tij,tj->ti", rot, pelvis) + translation
    return out, moved - offsets[0]


def joint_positions(skeleton: Skeleton, local: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """FK positions (T, 24, 3) in cache-sized pieces (so3.CHUNK_FRAMES): an hour at 60 Hz in one piece
    allocates ~400 MB per temporary and runs several times slower."""
    out = np.empty((local.shape[0], JOINT_COUNT, 3))
    for a in range(0, local.shape[0], CHUNK_FRAMES):
        b = min(a + CHUNK_FRAMES, local.shape[0])
        out[a:b] = forward_kinematics(skeleton, local[a:b], trans[a:b]).positions
    return out


def placement_offsets(inertial_joints: np.ndarray, kinect_joints: np.ndarray, valid: np.ndarray,
                      joints: list[int]) -> np.ndarray:
    """(T, 3) per frame the median over ``joints`` (the torso) of the Kinect joint minus the placed inertial
    one, NaN where the frame is not valid: how far the inertial body stands from where the fits put it.
    The inertial feet are only as well placed as the inertial pelvis, which a body model carries from foot
    to foot with each step's error; the fits are unbiased, so over a contact run their median places its
    target (fusion.solve.contact_targets)."""
    out = np.full((inertial_joints.shape[0], 3), np.nan)
    rows = np.flatnonzero(valid)
    if rows.size:
        out[rows] = np.median(kinect_joints[rows][:, joints] - inertial_joints[rows][:, joints], axis=1)
    return out


def segment_offsets(inertial_local: np.ndarray, kinect_local: np.ndarray) -> tuple[np.ndarray, dict]:
    """Each segment's constant rotation C_j between the bodies, G_inertial = G_kinect C_j (a sensor
    mounted off its segment's axes), as the geodesic L1 median of G_kinect^T G_inertial over the frames
    given (robust to bad fits). Local rotations (F, 24, 3, 3) of frames where both are valid, the
    inertial root already in the scene frame. Returns (C (24, 3, 3), report: angle per joint, deg)."""
    from body import so3

    g_imu = forward_kinematics(Skeleton(np.zeros((JOINT_COUNT, 3))), inertial_local).rotations
    g_kin = forward_kinematics(Skeleton(np.zeros((JOINT_COUNT, 3))), kinect_local).rotations
    relative = np.einsum("fjki,fjkl->fjil", g_kin, g_imu)
    correction = so3.rotation_median(np.ascontiguousarray(np.moveaxis(relative, 0, -1)))  # (24, 3, 3)
    angles = np.degrees(np.linalg.norm(matrices_to_axis_angle(correction[None]).reshape(JOINT_COUNT, 3), axis=1))
    return correction, {"angle_deg": {name: float(a) for name, a in zip(SMPL_JOINTS, angles)},
                        "median_deg": float(np.median(angles)), "max_deg": float(angles.max())}


def apply_segment_offsets(local: np.ndarray, correction: np.ndarray, world: np.ndarray | None = None) -> np.ndarray:
    """Local rotations with each segment's global rotation G_j replaced by G_j C_j^T. ``world``: the
    rotation that takes these rotations' frame into the scene where C was measured (identity: none),
    so the root's offset is applied in the right frame."""
    out = np.empty_like(local)
    for a in range(0, local.shape[0], CHUNK_FRAMES):
        b = min(a + CHUNK_FRAMES, local.shape[0])
        glob = forward_kinematics(Skeleton(np.zeros((JOINT_COUNT, 3))), local[a:b]).rotations
        if world is not None:
            glob = np.einsum("ij,fkjl->fkil", world, glob)
        glob = np.einsum("fjik,jlk->fjil", glob, correction)
        out[a:b] = local_from_global(glob)
        if world is not None:
            out[a:b, 0] = np.einsum("ji,fjk->fik", world, out[a:b, 0])
    return out


def _summary(values: np.ndarray) -> dict:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"count": 0}
    return {"count": int(v.size), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def valid_fit_frames(fits) -> np.ndarray:
    """(F,) the Kinect fit frames that are marked valid and hold finite poses and translations."""
    return np.asarray(fits.valid, bool) & np.all(np.isfinite(fits.poses), axis=1) & np.all(np.isfinite(fits.trans), axis=1)


def sync_inputs(imu: Motion, fits, skeleton: Skeleton, *, imu_local: np.ndarray | None = None,
                fit_local: np.ndarray | None = None) -> tuple[tuple, dict]:
    """The arguments fuse hands fusion.sync.estimate_time_sync for these inputs: (args, kwargs).
    A function of its own so that benchmarks/sync.py measures the sync exactly as fuse runs it;
    imu_local / fit_local: the inputs' local rotation matrices where the caller has them already."""
    fit_valid = valid_fit_frames(fits)
    imu_local = _smpl_local(imu.poses) if imu_local is None else imu_local
    fit_local = _smpl_local(np.nan_to_num(fits.poses)) if fit_local is None else fit_local
    fit_joints = joint_positions(skeleton, fit_local, np.nan_to_num(np.asarray(fits.trans, np.float64)))
    return (imu.time, imu_local, fits.time, fit_local, fit_valid), {"imu_joints": imu.joints, "fit_joints": fit_joints}


def fuse(imu: Motion, fits, options: FuseOptions = FuseOptions(), *, skeleton: Skeleton | None = None,
         chair_poses=None, chair_points: np.ndarray | None = None,
         progress: Callable[[int, int], None] | None = None) -> FuseResult:
    """Fuse ``imu`` (a Motion on the inertial clock, in the inertial world) with ``fits``
    (body.fits.KinectFits on the Kinect clock, in the scene frame).

    skeleton: the body both are read with (default: the inertial Motion's own, body.retarget.
    skeleton_from_motion). chair_poses: body.fits.ChairPoses; chair_points: (P, 3) chair surface
    points in the chair's mesh frame (in the scene frame when no poses are given).
    progress(done, total) is called as frames are smoothed."""
    from body.retarget import skeleton_from_motion
    from fusion import metrics

    started = _time.perf_counter()
    timings: dict = {}
    fallbacks: list[str] = []
    if imu.frame_count < 2 or int(np.count_nonzero(imu.valid)) < 2:
        raise InputError("the inertial sequence has fewer than two valid frames")
    fit_valid = valid_fit_frames(fits)
    if not fit_valid.any():
        raise InputError("every Kinect frame is invalid: nothing places the body in the scene")
    skeleton = skeleton or skeleton_from_motion(imu)
    offsets = skeleton.offsets
    imu_local = _smpl_local(imu.poses)
    fit_local = _smpl_local(np.nan_to_num(fits.poses))
    fit_trans = np.nan_to_num(np.asarray(fits.trans, np.float64))
    imu_rate = _rate(imu.time, "the inertial sequence")
    fit_rate = _rate(fits.time[fit_valid] if fit_valid.sum() > 1 else fits.time, "the Kinect fits")

    # 1. time
    t0 = _time.perf_counter()
    if options.offset_s is not None:
        if not np.isfinite(options.offset_s):
            raise UsageError(f"--offset must be a number of seconds, not {options.offset_s}")
        sync = user_time_sync(float(options.offset_s), float(np.median(imu.time)))
    else:
        args, kwargs = sync_inputs(imu, fits, skeleton, imu_local=imu_local, fit_local=fit_local)
        sync = estimate_time_sync(*args, **kwargs)
        threshold = CONFIDENCE_THRESHOLD if options.min_sync_confidence is None else options.min_sync_confidence
        if sync.confidence < threshold:
            others = ", ".join(f"{o:+.3f} s ({c:.2f})" for o, c in sync.candidates) or "none"
            raise InputError(
                f"the time sync is not sure: the best offset {sync.offset_s:+.3f} s (kinect = imu + offset) has "
                f"confidence {sync.confidence:.2f}, below {threshold:.2f} (at or above it the benchmark's offsets "
                f"were within 10 ms); runner-up peaks (correlation): {others}; nothing was fused: check the "
                f"offset and give it with --offset SECONDS")
    timings["sync_s"] = _time.perf_counter() - t0

    # 2. the output grid on the Kinect clock, where both inputs have frames
    imu_on_kinect = sync.to_kinect(imu.time[imu.valid])
    fit_times = fits.time[fit_valid]
    start = max(float(imu_on_kinect[0]), float(fit_times[0]))
    stop = min(float(imu_on_kinect[-1]), float(fit_times[-1]))
    if stop - start < MIN_OVERLAP_S:
        raise InputError(f"the inputs overlap for {max(stop - start, 0.0):.2f} s on the Kinect clock after the time "
                         f"offset {sync.offset_s:+.3f} s (inertial {imu_on_kinect[0]:.2f}..{imu_on_kinect[-1]:.2f} s, "
                         f"Kinect {fit_times[0]:.2f}..{fit_times[-1]:.2f} s): nothing to fuse")
    fps = float(options.fps) if options.fps else imu_rate
    if not np.isfinite(fps) or fps <= 0:
        raise UsageError(f"--fps must be positive, not {options.fps}")
    count = int(np.floor((stop - start) * fps + 1e-9)) + 1
    grid = start + np.arange(count) / fps
    s_imu = sampling(imu.time, sync.to_imu(grid), imu.valid, 1.5 / imu_rate)
    inertial_local = sample_rotations(imu_local, s_imu)
    inertial_trans = sample_linear(imu.trans, s_imu)
    nearest = np.where(s_imu.alpha < 0.5, s_imu.i0, s_imu.i1)
    flags = imu.foot_contacts[nearest]
    gap = options.kinect_max_gap_s if options.kinect_max_gap_s is not None else 2.5 / fit_rate
    s_fit = sampling(fits.time, grid, fit_valid, gap)
    kinect_local = sample_rotations(fit_local, s_fit)
    kinect_trans = sample_linear(fit_trans, s_fit)
    kinect_ok = s_fit.ok
    kinect_joints = joint_positions(skeleton, kinect_local, kinect_trans)

    # 3. space: inertial world -> scene, the segments' mounting offsets, the slow drift
    t0 = _time.perf_counter()
    both = np.flatnonzero(kinect_ok & s_imu.ok)
    if both.size < 3:
        raise InputError("fewer than 3 frames hold both a valid inertial pose and a valid Kinect fit: cannot align")
    pick = both[np.linspace(0, both.size - 1, min(both.size, ALIGNMENT_MAX_FRAMES)).astype(int)]
    joints_used = list(merging.PLACEMENT_JOINTS)

    def global_fit(local_rot, trans_now):
        joints_now = forward_kinematics(skeleton, local_rot[pick], trans_now[pick]).positions
        return estimate_rigid(joints_now[:, joints_used].reshape(-1, 3),
                              kinect_joints[pick][:, joints_used].reshape(-1, 3), yaw_only=options.yaw_only)

    fit = global_fit(inertial_local, inertial_trans)
    offsets_report = None
    if options.segment_offsets:
        # a constant per segment: a few hundred frames spread over the take pin it down
        few = pick[np.linspace(0, pick.size - 1, min(pick.size, OFFSET_FRAMES)).astype(int)]
        few_local, _ = transform_body(inertial_local[few], inertial_trans[few], offsets, fit.transform.rotation,
                                       fit.transform.translation, in_place=True)
        correction, offsets_report = segment_offsets(few_local, kinect_local[few])
        inertial_local = apply_segment_offsets(inertial_local, correction, world=fit.transform.rotation)
        fit = global_fit(inertial_local, inertial_trans)  # the corrected body lines up better
    local, trans = transform_body(inertial_local, inertial_trans, offsets, fit.transform.rotation,
                                   fit.transform.translation, in_place=True)  # the sampled copy is ours
    drift_report = None
    if options.drift and (grid[-1] - grid[0]) > DRIFT_MIN_TAKE_S:
        # the drift is slow: DRIFT_RATE_HZ frames a second describe it as well as all of them
        every = max(1, int(round(fps / DRIFT_RATE_HZ)))
        moved = forward_kinematics(skeleton, local[::every], trans[::every]).positions[:, joints_used]
        weights = np.repeat((kinect_ok & s_imu.ok)[::every, None], len(joints_used), axis=1).astype(float)
        drift = estimate_drift(grid[::every], moved, kinect_joints[::every, joints_used], weights,
                               base=RigidTransform.identity(), time_constant_s=options.drift_time_constant_s,
                               window_s=DRIFT_WINDOW_S)
        yaw, shift = drift.at(grid)
        local, trans = transform_body(local, trans, offsets, yaw_matrix(yaw), shift, in_place=True)
        drift_report = drift.to_json()
    elif options.drift:
        fallbacks.append("sequence too short for a drift estimate: the global alignment alone is used")
    timings["align_s"] = _time.perf_counter() - t0
    aligned = joint_positions(skeleton, local, trans)
    residual = np.linalg.norm(aligned - kinect_joints, axis=-1)[kinect_ok & s_imu.ok]

    # 4. the chair
    chair_report = None
    chair_contact = None
    if chair_poses is not None or chair_points is not None:
        from fusion.chair import average_chair_pose, chair_contacts

        points = None if chair_points is None else np.asarray(chair_points, np.float64)
        if chair_poses is not None:
            pose = average_chair_pose(chair_poses)
            chair_report = pose.to_json()
            if points is not None:
                points = points @ pose.rotation.T + pose.translation
        if points is not None:
            kw = {} if options.chair_contact_threshold_m is None else {"threshold_m": options.chair_contact_threshold_m}
            filled = np.where(kinect_ok[:, None, None], kinect_joints, aligned)
            chair_contact = chair_contacts(filled, points, **kw) & kinect_ok[:, None]
            chair_report = dict(chair_report or {}, contact_frames=int(chair_contact.any(1).sum()))

    # 5. merge
    merged = merging.merge(local, s_imu.ok, kinect_local, kinect_joints, kinect_ok, chair_contact,
                           options.merge_weights, imu_pelvis=aligned[:, 0], in_place=True)
    init_local = merged.rotations
    initial_joints = joint_positions(skeleton, init_local, trans)

    # 6. contacts and Eq. 2 targets
    # the inertial flags are used as they are, a flag on for the whole take included (someone standing
    # still); only an input that carries no contacts at all gets them detected
    contact_source = f"inertial flags ({imu.contact_source})"
    if not imu.contacts_known:
        detected = detect_contacts(contact_points(initial_joints), grid)
        flags = detected.contacts
        contact_source = "detected from the inertial foot heights and speeds (the inertial input carries no contacts)"
        fallbacks.append(f"contact flags {contact_source}")
    feet = contact_points(initial_joints)
    placement = (placement_offsets(aligned, kinect_joints, kinect_ok & s_imu.ok, joints_used)
                 if options.feet_placed_by_fits else None)
    targets, target_mask, target_stats = contact_targets(feet, flags, grid, placement=placement)
    problem = Problem(time=grid, offsets=offsets, rotations=merged.rotations, rotation_weight=merged.rotation_weight,
                      positions=merged.positions, position_weight=merged.position_weight,
                      foot_targets=targets, foot_weight=target_mask.astype(float),
                      init_rotations=init_local, init_trans=trans)
    t0 = _time.perf_counter()
    if options.online:
        smoother = FixedLagSmoother(offsets, 1.0 / fps, weights=options.weights,
                                    lag_frames=max(1, int(round(options.lag_s * fps))))
        out_local, out_trans, frame_s = smoother.run(problem, flags, feet, progress=progress)
        solve_stats = smoother.stats.to_json()
        solve_stats["per_frame_ms"] = _summary(np.asarray(frame_s) * 1000.0)
        solve_stats["flag_dropouts_bridged"] = smoother.dropouts_bridged
        targets_used = smoother.targets_used
    else:
        done = [0]

        def window_done(frames: int) -> None:
            done[0] += frames
            if progress is not None:
                progress(done[0], count)

        out_local, out_trans, stats = solve_offline(problem, options.weights, options.solver, window_done)
        solve_stats = stats.to_json()
        targets_used = target_mask
    timings["smooth_s"] = _time.perf_counter() - t0
    fused_joints = joint_positions(skeleton, out_local, out_trans)
    poses = matrices_to_axis_angle(out_local)
    motion = Motion(poses=poses, trans=out_trans, joints=fused_joints, time=grid,
                    betas=np.asarray(fits.shape_betas, np.float64), gender=fits.gender,
                    foot_contacts=flags, valid=np.ones(count, bool),
                    source=f"fused: {imu.source or 'inertial'} + {fits.origin or 'kinect fits'}",
                    provenance=merged.provenance, provenance_names=merging.PROVENANCE_NAMES)

    # 7. the report
    ok_both = kinect_ok & s_imu.ok
    kin_valid_frames = np.flatnonzero(fit_valid)
    kin_fk = joint_positions(skeleton, fit_local[kin_valid_frames], fit_trans[kin_valid_frames])
    sub = slice(None, None, max(1, count // REPORT_FRAMES))  # averages over evenly spread frames
    report = {
        "inputs": {
            "inertial": {"frames": imu.frame_count, "valid": int(imu.valid.sum()), "rate_hz": imu_rate,
                         "source": imu.source},
            "kinect": {"frames": fits.frame_count, "valid": int(fit_valid.sum()), "rate_hz": fit_rate,
                       "source": fits.origin},
        },
        "output": {"frames": count, "rate_hz": fps, "start_s": float(grid[0]), "stop_s": float(grid[-1]),
                   "clock": "kinect", "frame": "scene", "mode": "online" if options.online else "offline",
                   "lag_s": options.lag_s if options.online else None,
                   "inertial_frames_outside_overlap": int(imu.valid.sum() - np.count_nonzero(
                       (imu_on_kinect >= start - 1e-9) & (imu_on_kinect <= stop + 1e-9)))},
        "time_sync": sync.to_json(),
        "alignment": {"global": fit.to_json(), "drift": drift_report, "segment_offsets": offsets_report,
                      "residual_after_alignment_m": _summary(residual)},
        "chair": chair_report,
        "contacts": {"source": contact_source, "flags": {name: contact_source for name in FOOT_CONTACTS},
                     "targets": target_stats.to_json(),
                     "targets_placed_by": "the Kinect torso, run by run" if options.feet_placed_by_fits
                     else "the inertial feet",
                     "frames_with_contact": int(flags.any(1).sum())},
        "foot_skating_cm": {
            "inertial_aligned": metrics.foot_skating_cm(initial_joints, flags),
            "kinect": metrics.foot_skating_cm(np.where(kinect_ok[:, None, None], kinect_joints, initial_joints),
                                              flags & kinect_ok[:, None]),
            "fused": metrics.foot_skating_cm(fused_joints, flags),
            "on_frames": "contact frames of the flags used (contacts.source)",
        },
        "jitter_mean_jerk_m_s3": {
            "inertial_aligned": metrics.mean_jerk(initial_joints, grid),
            "kinect": _kinect_jerk(kin_fk, fits.time[kin_valid_frames], metrics),
            "fused": metrics.mean_jerk(fused_joints, grid),
        },
        "deviation": {
            "from_inertial": metrics.deviation(fused_joints[sub], initial_joints[sub], out_local[sub], init_local[sub]),
            "from_kinect": metrics.deviation(fused_joints[sub], kinect_joints[sub], out_local[sub], kinect_local[sub],
                                             valid=kinect_ok[sub])
            if kinect_ok[sub].any() else None,
            "frames_compared": int(np.arange(count)[sub].size),
        },
        "frames": dict(merged.counts(), bridged=int(count - ok_both.sum())),
        "weights": {"smoothing": options.weights.to_json(), "merge": options.merge_weights.to_json()},
        "solver": solve_stats,
        "fallbacks": fallbacks,
        "timings_s": dict(timings, total_s=_time.perf_counter() - started),
    }
    trace = FuseTrace(time=grid, inertial_joints=initial_joints,
                      kinect_joints=np.where(kinect_ok[:, None, None], kinect_joints, np.nan),
                      kinect_ok=kinect_ok, inertial_ok=s_imu.ok, contacts=flags,
                      foot_targets=np.where(targets_used[..., None], targets, np.nan))
    return FuseResult(motion=motion, report=report, sync=sync, trace=trace)


def _kinect_jerk(joints: np.ndarray, time: np.ndarray, metrics) -> float | None:
    """Mean jerk of the Kinect fits over their own valid frames, run by run (a gap is not a jerk)."""
    if time.size < 4:
        return None
    steps = np.diff(time)
    breaks = np.flatnonzero(steps > 1.5 * np.median(steps)) + 1
    total, frames = 0.0, 0
    for seg in np.split(np.arange(time.size), breaks):
        if seg.size >= 4:
            value = metrics.mean_jerk(joints[seg], time[seg])
            total += value * (seg.size - 3)
            frames += seg.size - 3
    return total / frames if frames else None


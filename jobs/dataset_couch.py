"""`dataset build --from couch:DIR`: the published COUCH dataset (ingest.couch_dataset) as the
project's dataset sequences (ingest.dataset_files: a 30 fps Motion in the chair frame, the hands'
contacts and targets, the chair mesh in the same frame, meta).

Why: the COUCH networks train on the captured sequences in the chair frame; the published fits are
in a Kinect camera's frame (y roughly down, the camera tilted), with the chair as a template posed
per frame, so each sequence needs its floor, its chair frame and its contacts found.

Per sequence:
1. The person's fits (KinectFits.to_motion, on ``skeleton``, default a 1.75 m body: no SMPL-H model
   file is read) resampled to 30 fps (synth.layout.SERIES_FPS). Fits sparser than ``min_fps`` are an
   InputError: interpolating a 1 fps release (BEHAVE's per-frame folders) would invent the motion.
2. The chair is static (COUCH supplementary 1.2): its per-frame fits are averaged by
   fusion.chair.average_chair_pose (geodesic L1 median, then the Karcher mean and mean translation of
   the inlier frames). A chair whose fits spread beyond MAX_CHAIR_MOVE_M / MAX_CHAIR_TURN_DEG (90th
   percentile) moved: InputError, the layout holds one chair pose.
3. Up, in the camera frame, from the fitted body (``up``): "feet" (default) fits a plane to each
   frame's lower foot joint (the floor the feet stand on; a robust, trimmed least-squares plane)
   and takes its normal where the feet span the floor (second spread at least MIN_FLOOR_SPREAD_M,
   normal uncertainty at most MAX_UP_UNCERTAINTY_DEG, within MAX_BODY_DISAGREEMENT_DEG of the body's
   up); otherwise, and for "body", the body's up: the robust mean of the pelvis-to-neck directions
   (a person leans, so this is degrees off: the fallback is logged and said in meta). A 3-vector
   gives up in the camera frame outright.
4. The posed mesh turned so that up is z, then synth.chair.estimate_chair_frame (seat, facing from
   the backrest). Where its facing is ambiguous (no backrest) and the person sits on it for at least
   MIN_SEATED_S, x is turned to the seated person's mean facing (synth.features.character_roots).
   The Motion and the mesh are moved into that frame.
5. Hand contacts and targets: synth.labels.interaction_labels (a contact before the first seated
   frame, a hand on the armrest while sitting down, has its own point as target there too). The
   interaction type: info.json's
   "interaction" (or "interaction_type") where it is one of INTERACTION_TYPES, else from the hands
   that touch the chair (right_hand, left_hand, both_hands, no_contact).

meta: the source folder, the object and its mesh file, the person and object runs, the frame rate
found, the up found and how, the chair frame, the chair pose's spread, the floor under the feet in
the chair frame (a check: the foot joints stand a few cm above z = 0), how the interaction was found.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from body.motion import Motion
from body.skeleton import JOINT_INDEX, Skeleton
from core.errors import InputError, UsageError
from fusion.align import RigidTransform, yaw_matrix
from fusion.chair import ChairPose, average_chair_pose
from ingest.couch_dataset import CouchSequence, list_couch_sequences, read_couch_sequence, read_couch_split
from ingest.dataset_files import INTERACTION_TYPES, DatasetSequence, interaction_from_hands
from synth.chair import ChairMesh, estimate_chair_frame
from synth.features import character_roots
from synth.labels import interaction_labels
from synth.layout import SERIES_FPS

UP_METHODS = ("feet", "body")
MIN_FIT_FPS = 10.0  # fits sparser than this are not a motion (BEHAVE's per-frame folders are 1 fps)
MAX_CHAIR_MOVE_M = 0.10  # 90th percentile of the per-frame chair fits' distance from the averaged pose
MAX_CHAIR_TURN_DEG = 10.0
FOOT_JOINTS = (JOINT_INDEX["left_foot"], JOINT_INDEX["right_foot"])
MIN_FLOOR_POINTS = 30  # frames the floor plane needs
MIN_FLOOR_SPREAD_M = 0.05  # the feet's second spread (std) on the floor: less is a line, not a plane
MAX_UP_UNCERTAINTY_DEG = 1.0  # the plane normal's standard error (residual / (spread sqrt(n)))
MAX_BODY_DISAGREEMENT_DEG = 35.0  # a reclined sitter's pelvis-to-neck leans this far at most
FLOOR_TRIM_MIN_M = 0.01  # the trimmed refits keep points within 3 robust sigmas, never under this
FLOOR_REFITS = 3
BODY_UP_CONE_DEG = 30.0  # pelvis-to-neck directions this far from their median are left out of the mean
MIN_SEATED_S = 1.0  # seated this long to give an ambiguous chair its facing
INFO_INTERACTION_KEYS = ("interaction", "interaction_type")
Z = np.array([0.0, 0.0, 1.0])


# ---- up ------------------------------------------------------------------------------------------
def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip(np.dot(_unit(a), _unit(b)), -1.0, 1.0))))


def body_up(joints: np.ndarray) -> np.ndarray:
    """(T, 24, 3) -> (3,) unit: the mean pelvis-to-neck direction of the frames within
    BODY_UP_CONE_DEG of the component-wise median direction (a bad fit does not pull it)."""
    d = joints[:, JOINT_INDEX["neck"]] - joints[:, JOINT_INDEX["pelvis"]]
    d = _unit(d[np.linalg.norm(d, axis=1) > 1e-6])
    if len(d) == 0:
        raise InputError("the fitted body has no pelvis-to-neck direction (the neck on the pelvis in every frame)")
    m = _unit(np.median(d, axis=0))
    keep = d @ m >= math.cos(math.radians(BODY_UP_CONE_DEG))
    return _unit(d[keep].mean(axis=0)) if keep.any() else m


def _plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, unit normal, spreads (3,) std ascending) of a least-squares plane through ``points``."""
    c = points.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((points - c).T))
    return c, evecs[:, 0], np.sqrt(np.maximum(evals, 0.0))


def floor_up(joints: np.ndarray, coarse_up: np.ndarray) -> tuple[np.ndarray | None, dict]:
    """The floor's normal from the feet: (unit (3,) or None where the feet do not span a plane, info).

    Each frame's foot joint lowest along ``coarse_up`` stands on the floor (the other may swing);
    a plane is fitted to them, then refitted FLOOR_REFITS times to the points within 3 robust sigmas
    (1.4826 MAD) of it, at least FLOOR_TRIM_MIN_M. Refused (None, with the reason in info) for fewer
    than MIN_FLOOR_POINTS frames, a second spread under MIN_FLOOR_SPREAD_M, a standard error of the
    normal over MAX_UP_UNCERTAINTY_DEG, or a normal over MAX_BODY_DISAGREEMENT_DEG from coarse_up."""
    feet = joints[:, FOOT_JOINTS]  # (T, 2, 3)
    lowest = feet[np.arange(len(feet)), np.argmin(feet @ coarse_up, axis=1)]
    points = lowest[np.all(np.isfinite(lowest), axis=1)]
    if len(points) < MIN_FLOOR_POINTS:
        return None, {"reason": f"{len(points)} frames, the floor plane needs {MIN_FLOOR_POINTS}"}
    keep = np.ones(len(points), bool)
    for _ in range(FLOOR_REFITS + 1):
        c, n, spread = _plane(points[keep])
        r = (points - c) @ n
        limit = max(3.0 * 1.4826 * float(np.median(np.abs(r[keep] - np.median(r[keep])))), FLOOR_TRIM_MIN_M)
        new = np.abs(r) <= limit
        if new.sum() < MIN_FLOOR_POINTS or np.array_equal(new, keep):
            break
        keep = new
    c, n, spread = _plane(points[keep])
    if n @ coarse_up < 0:
        n = -n
    rms = float(np.sqrt(np.mean(((points[keep] - c) @ n) ** 2)))
    uncertainty = math.degrees(rms / max(float(spread[1]) * math.sqrt(int(keep.sum())), 1e-12))
    info = {"floor_points": int(keep.sum()), "floor_spread_m": [round(float(s), 4) for s in spread[1:]],
            "floor_rms_m": round(rms, 4), "up_uncertainty_deg": round(uncertainty, 4),
            "body_tilt_deg": round(_angle_deg(n, coarse_up), 3)}
    if spread[1] < MIN_FLOOR_SPREAD_M:
        info["reason"] = (f"the feet span {spread[1]:.3f} m across their path, the floor plane needs "
                          f"{MIN_FLOOR_SPREAD_M} m (a line, not a plane)")
    elif uncertainty > MAX_UP_UNCERTAINTY_DEG:
        info["reason"] = f"the floor plane's normal is uncertain by {uncertainty:.2f} deg (> {MAX_UP_UNCERTAINTY_DEG})"
    elif info["body_tilt_deg"] > MAX_BODY_DISAGREEMENT_DEG:
        info["reason"] = (f"the floor plane is {info['body_tilt_deg']:.1f} deg from the body's up "
                          f"(> {MAX_BODY_DISAGREEMENT_DEG}): not the floor")
    return (None if "reason" in info else n), info


def find_up(motion: Motion, up="feet") -> tuple[np.ndarray, dict]:
    """Up in the motion's frame, from its valid frames (module docstring, step 3): (unit (3,), info)."""
    if not isinstance(up, str):
        u = np.asarray(up, dtype=np.float64)
        if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
            raise UsageError(f"up must be one of {', '.join(UP_METHODS)} or a non-zero 3-vector, not {up!r}")
        return _unit(u), {"method": "given"}
    if up not in UP_METHODS:
        raise UsageError(f"up must be one of {', '.join(UP_METHODS)} or a 3-vector, not {up!r}")
    joints = motion.joints[motion.valid]
    coarse = body_up(joints)
    if up == "body":
        return coarse, {"method": "body (pelvis to neck)"}
    n, info = floor_up(joints, coarse)
    if n is None:
        return coarse, {"method": "body (pelvis to neck)", "fallback": f"feet: {info.pop('reason')}", **info}
    return n, {"method": "feet (floor plane)", **info}


def rotation_to_z(u: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit ``u`` to +z (Rodrigues about u x z)."""
    u = _unit(np.asarray(u, dtype=np.float64))
    v, c = np.cross(u, Z), float(u @ Z)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + k @ k * ((1.0 - c) / s**2)


# ---- the chair -----------------------------------------------------------------------------------
def static_chair_pose(record: CouchSequence) -> ChairPose:
    """The averaged chair pose (centred template -> camera); InputError when the fits say it moved."""
    pose = average_chair_pose(record.chair_poses)
    moved = float(np.nanpercentile(pose.translation_residual_m, 90))
    turned = float(np.nanpercentile(pose.rotation_residual_deg, 90))
    if moved > MAX_CHAIR_MOVE_M or turned > MAX_CHAIR_TURN_DEG:
        raise InputError(f"{record.folder}: the {record.object_name} fits are {moved:.3f} m and {turned:.1f} deg "
                         f"from their average (90th percentile; at most {MAX_CHAIR_MOVE_M} m and "
                         f"{MAX_CHAIR_TURN_DEG} deg): the chair moves, and a dataset sequence holds one pose")
    return pose


def chair_frame(posed: np.ndarray, triangles: np.ndarray, up: np.ndarray) -> tuple[RigidTransform, dict]:
    """Camera -> chair frame for a chair mesh posed in the camera frame and the camera frame's up."""
    level = RigidTransform(rotation_to_z(up), np.zeros(3))
    to_chair, info = estimate_chair_frame(level.apply(posed), triangles)
    return to_chair.compose(level), info


def interaction_of(info: dict, hand_contacts: np.ndarray) -> tuple[str, str]:
    """(interaction type, how it was found): info.json's where it names one of INTERACTION_TYPES,
    else which hands touch the chair."""
    named = next(((k, info[k]) for k in INFO_INTERACTION_KEYS if k in info), None)
    if named is not None and named[1] in INTERACTION_TYPES:
        return str(named[1]), f"info.json {named[0]!r}"
    kind = interaction_from_hands(hand_contacts)
    how = "hand contacts"
    if named is not None:
        how += f" (info.json {named[0]!r} {named[1]!r} is not one of {', '.join(INTERACTION_TYPES)})"
    return kind, how


def _stats(values: np.ndarray, digits: int) -> dict:
    v = values[np.isfinite(values)]
    return {"median": round(float(np.median(v)), digits), "p90": round(float(np.percentile(v, 90)), digits),
            "max": round(float(v.max()), digits)}


# ---- one sequence ----------------------------------------------------------------------------------
def couch_sequence(record: CouchSequence, *, up="feet", skeleton: Skeleton | None = None,
                   min_fps: float = MIN_FIT_FPS, log=None) -> DatasetSequence:
    """One read sequence as a DatasetSequence (module docstring)."""
    from jobs.dataset import transform_motion

    fits = record.fits
    # the mean step: frame names keep milliseconds, so 30 fps steps read 33 or 34 ms
    fps = (fits.frame_count - 1) / float(fits.time[-1] - fits.time[0]) if fits.frame_count > 1 else 0.0
    if fits.frame_count < 2 or fps < min_fps:
        raise InputError(f"{record.folder}: {fits.frame_count} fit frames at {fps:.3g} fps; a motion needs fits at "
                         f"{min_fps:g} fps or more (BEHAVE's per-frame folders are 1 fps: use the 30 fps fits)")
    if not fits.valid.any():
        raise InputError(f"{record.folder}: no frame has a valid person fit")
    motion = fits.to_motion(skeleton).resample(SERIES_FPS)
    pose = static_chair_pose(record)
    posed = pose.apply(record.vertices)
    up_vector, up_info = find_up(motion, up)
    if "fallback" in up_info and log is not None:
        print(f"{record.name}: up from the body, not the feet ({up_info['fallback']})", file=log)
    to_chair, frame_info = chair_frame(posed, record.triangles, up_vector)
    moved = transform_motion(motion, to_chair)
    vertices = to_chair.apply(posed)
    labels = interaction_labels(moved, ChairMesh(vertices, record.triangles, name=f"{record.name} chair"))
    facing = frame_info["facing"]
    if facing.startswith("ambiguous"):
        seated = labels.labels[:, 0] & moved.valid
        if seated.sum() >= MIN_SEATED_S * SERIES_FPS:
            forward = character_roots(moved.joints[seated])[1][:, :2].mean(axis=0)
            turn = RigidTransform(yaw_matrix(-math.atan2(forward[1], forward[0])), np.zeros(3))
            to_chair = turn.compose(to_chair)
            moved, vertices = transform_motion(motion, to_chair), to_chair.apply(posed)
            labels = interaction_labels(moved, ChairMesh(vertices, record.triangles, name=f"{record.name} chair"))
            facing = f"from the seated person ({int(seated.sum())} frames); the mesh's was {facing}"
        else:
            facing += f"; seated under {MIN_SEATED_S:g} s, so the person could not give it"
    kind, how = interaction_of(record.info, labels.hand_contacts)
    feet = moved.joints[moved.valid][:, FOOT_JOINTS, 2].min(axis=1)
    meta = {
        "interaction": kind, "interaction_from": how, "source": f"couch {record.folder}",
        "object": record.object_name, "mesh": str(record.mesh_path),
        "template_centre_m": [round(float(x), 6) for x in record.template_centre],
        "fit_run": record.fit_run, "object_fit_run": record.object_run, "object_folder": record.object_folder,
        "fit_fps": round(fps, 3), "fps": SERIES_FPS, "kinect_frames": fits.frame_count,
        "valid_fit_frames": int(fits.valid.sum()), "chair_fit_frames": int(record.chair_poses.valid.sum()),
        "frames": moved.frame_count, "gender": fits.gender,
        "skeleton": "given" if skeleton is not None else "body.skeleton.skeleton_from_height(1.75): no model file",
        "up": {"camera_up": [round(float(x), 6) for x in up_vector], **up_info},
        "chair_frame": {"facing": facing, "seat_height_m": round(float(frame_info["seat_height_m"]), 4),
                        "seat_area_m2": round(float(frame_info["seat_area_m2"]), 4)},
        "chair_pose": {"rotation_residual_deg": _stats(pose.rotation_residual_deg, 3),
                       "translation_residual_m": _stats(pose.translation_residual_m, 4),
                       "inliers": int(pose.inlier.sum())},
        "feet_floor_m": round(float(np.median(feet)), 4),
        "hand_contact_frames": [int(x) for x in labels.hand_contacts.sum(axis=0)],
    }
    return DatasetSequence(record.name, moved, labels.hand_contacts, labels.hand_targets, vertices, record.triangles,
                           meta)


def couch_sequences(root: str | Path, *, fit: str | None = None, object_fit: str | None = None, up="feet",
                    centre: str = "mean", skeleton: Skeleton | None = None, min_fps: float = MIN_FIT_FPS,
                    log=None) -> tuple[list[DatasetSequence], dict | None]:
    """Every sequence of the COUCH dataset at ``root`` (ingest.couch_dataset's layout) as a
    DatasetSequence, and DIR/split.json restricted to the sequences present (None without one).
    ``fit`` / ``object_fit`` name the person's and the object's run, ``centre`` the template's
    centring ("mean", BEHAVE's, or "none"), ``up`` "feet", "body" or a camera-frame 3-vector; ``log``
    (a text stream) gets a line per sequence and per recovery."""
    root = Path(root)
    names = list_couch_sequences(root)
    out = []
    for name in names:
        record = read_couch_sequence(root, name, fit=fit, object_fit=object_fit, centre=centre)
        seq = couch_sequence(record, up=up, skeleton=skeleton, min_fps=min_fps, log=log)
        if log is not None:
            print(f"{name}: {seq.motion.frame_count} frames, {seq.interaction} ({seq.meta['interaction_from']}), "
                  f"up {seq.meta['up']['method']}", file=log)
        out.append(seq)
    split, absent = read_couch_split(root, names)
    if absent and log is not None:
        print(f"split.json names {len(absent)} sequences that are not here, left out: {', '.join(absent)}", file=log)
    return out, split

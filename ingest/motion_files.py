"""Motion files by kind: what an input is, a Motion from any body file or session, a Motion written
as .npz, .bvh (any rig) or .csv, joint-map files and --skeleton specs.

A Motion is made from an MVNX take (skeleton: its segment points by default), a BVH (joint-name
map: a preset by the file's joint names, or ``joint_map``; unit, standing height and what frame 0
is as ``read_bvh_motion`` and body.retarget.bvh_reading say), a Motion npz, an AMASS npz or SMPL fits
(default skeleton: a 1.75 m body; ``smpl:PATH`` uses the model with the file's betas, the subject's
own), a Unity MotionData clip (.asset, ingest.motiondata: the COUCH and SAMP captures; default
skeleton: the clip's own bone offsets; its first sequence; the style, contact and goal modules beside
the Motion, ``read_motiondata_motion``; needs the ``unity`` extra, UnityPy), or a session:
- with a stored calibration (``cli.py calibrate``): its loose trackers
  (ingest.session_motion.motion_from_session_trackers: orientations on a common grid of ``fps`` or the
  slowest tracker's rate, untracked joints filled, the root at a fixed standing height, no contacts);
  default skeleton: the session subject's height (``--body height=H`` when recorded), else 1.75 m;
- else (or with ``device_id`` naming one) its xsens-mvn stream (ingest.session_motion.
  motion_from_session_mvn: MVN's segments retargeted as from MVNX; skeleton: the stream's
  segment points when its scale packets give them all, else as for trackers).

An .npz input is told apart by its keys: ``motion_format`` (or every Motion key) is a Motion npz;
``poses`` or ``root_orient`` + ``pose_body`` with ``mocap_framerate``/``mocap_frame_rate`` is AMASS
(ingest.amass); ``poses`` with ``time`` or ``frame_times`` is a flat SMPL fit sequence
(ingest.smpl_fits). A folder is a BEHAVE/COUCH fit sequence.

--skeleton picks the SMPL skeleton: ``height:1.75`` (Winter's proportions), ``mvnx`` (the MVNX
subject's or the MVN stream's; MVNX and session input only), ``smpl:PATH`` (a model file).
Impossible pairs and options raise UsageError; bad files InputError naming the file. Every writer
writes a temporary file and renames it. The convert job (jobs/convert.py) chooses among these by
the input's kind and the output's extension.
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from body.motion import REQUIRED_KEYS as MOTION_KEYS
from body.motion import Motion, load_motion, save_motion
from body.retarget import PRESETS, resolve_joint_map
from core.errors import InputError, UsageError

MOTION_OUTPUTS = (".npz", ".bvh", ".csv")
MTMANAGER_SUFFIXES = (".txt", ".csv")
MOTIONDATA_SUFFIX = ".asset"  # a Unity serialised file: ingest.motiondata
SESSION_AS = ("samples", "motion")  # what a session becomes in an .npz
DEFAULT_HEIGHT_M = 1.75
# input kinds (input_kind) that become a Motion
MOTION_KINDS = ("mvnx", "bvh", "motion", "amass", "fits", "motiondata")


@dataclass(frozen=True)
class SkeletonSpec:
    """A parsed --skeleton: kind "height" (value: metres), "mvnx" (the source's own) or "smpl" (model path)."""

    kind: str
    value: str = ""

    def build(self, betas=None):
        """The Skeleton (None for "mvnx": the source makes its own); betas shape an SMPL model."""
        from body.skeleton import skeleton_from_height

        if self.kind == "height":
            return skeleton_from_height(float(self.value))
        if self.kind == "smpl":
            import numpy as np

            from body.smpl_model import skeleton_from_smpl

            # trailing zero betas shape nothing: an AMASS file's 16 fit a 10-component model when 11-16 are 0
            shape = None if betas is None else np.trim_zeros(np.asarray(betas, dtype=np.float64).reshape(-1), "b")
            return skeleton_from_smpl(Path(self.value), shape)
        return None


def skeleton_spec(spec: str | None) -> SkeletonSpec | None:
    """--skeleton text -> SkeletonSpec (None when not given); UsageError for anything else."""
    if spec is None:
        return None
    kind, _, value = spec.partition(":")
    if kind == "height":
        try:
            float(value)
        except ValueError:
            raise UsageError(f"--skeleton height:H takes a height in metres, not {value!r}") from None
        return SkeletonSpec("height", value)
    if kind == "mvnx" and not value:
        return SkeletonSpec("mvnx")
    if kind == "smpl" and value:
        return SkeletonSpec("smpl", value)
    raise UsageError(f"--skeleton {spec!r}: use height:1.75, mvnx or smpl:PATH")


def parse_skeleton(spec: str | None, source_suffix: str):
    """--skeleton: None (the source's own), "height:H", "mvnx" or "smpl:PATH" -> Skeleton or None."""
    parsed = skeleton_spec(spec)
    if parsed is not None and parsed.kind == "mvnx" and source_suffix != ".mvnx":
        raise UsageError("--skeleton mvnx needs an .mvnx input (the MVNX subject's segment points)")
    return None if parsed is None else parsed.build()


# ---- what the input is --------------------------------------------------------------------------
def input_kind(source: Path) -> str:
    """"session", "mvnx", "bvh", "mtmanager", "motion", "amass", "fits" or "motiondata" (module docstring)."""
    from ingest.amass import is_amass, npz_keys

    suffix = source.suffix.lower()
    if source.is_dir():
        return "fits"
    if suffix in (".mcap", ".mvnx", ".bvh"):
        return {".mcap": "session", ".mvnx": "mvnx", ".bvh": "bvh"}[suffix]
    if suffix in MTMANAGER_SUFFIXES:
        return "mtmanager"
    if suffix == MOTIONDATA_SUFFIX:
        return "motiondata"
    if suffix != ".npz":
        raise UsageError(f"cannot convert {source.suffix or source.name}: inputs are SESSION.mcap, .mvnx, .bvh, "
                         ".npz (Motion, AMASS or SMPL fits), a fit sequence folder, a Unity MotionData .asset, "
                         "or an MT Manager .txt/.csv")
    keys = set(npz_keys(source))
    if "motion_format" in keys or set(MOTION_KEYS) <= keys:
        return "motion"
    if is_amass(keys):
        return "amass"
    if "poses" in keys and keys & {"time", "frame_times"}:
        return "fits"
    raise InputError(f"{source}: an npz with keys {', '.join(sorted(keys)) or 'none'} is neither a Motion "
                     "(motion_format), an AMASS file (poses or root_orient/pose_body, and mocap_framerate or "
                     "mocap_frame_rate) nor SMPL fits (poses, trans, betas, time)")


def _default_body_skeleton(session=None):
    """The session subject's height (metadata "subject" height_m) when recorded, else DEFAULT_HEIGHT_M."""
    from body.skeleton import skeleton_from_height

    height = DEFAULT_HEIGHT_M
    if session is not None:
        text = session.metadata.get("subject", {}).get("height_m")
        try:
            height = float(json.loads(text)) if text is not None else DEFAULT_HEIGHT_M
        except (TypeError, ValueError):
            raise InputError(f"{session.path}: subject height_m {text!r} is not a number") from None
    return skeleton_from_height(height)


def load_joint_map(spec, bvh=None) -> dict[str, str]:
    """A {bvh_name: smpl_name} map from a preset name (body.retarget.PRESETS: "smpl", "xsens", "cmu"
    - whichever CMU release fits ``bvh`` -, "cmu-motionbuilder", "cmu-daz"), a JSON file of that
    object, a mapping, or None (the preset that fits ``bvh``'s joint names): body.retarget.
    resolve_joint_map after reading the file."""
    if spec is None or isinstance(spec, Mapping) or str(spec) in PRESETS:
        return resolve_joint_map(spec, bvh)
    path = Path(spec)
    try:
        mapping = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"{path}: no such joint map file (presets: {', '.join(PRESETS)})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a JSON joint map ({exc})") from None
    if not isinstance(mapping, dict):
        raise InputError(f"{path}: a joint map is a JSON object of {{bvh_name: smpl_name}} strings")
    return resolve_joint_map(mapping, bvh, where=str(path))


def read_motion(source: Path, skeleton=None, joint_map=None, **bvh_options) -> Motion:
    """A Motion from an .mvnx, .bvh, Motion .npz, AMASS .npz, SMPL fits (folder or .npz) or a Unity
    MotionData .asset.

    ``skeleton``: a Skeleton, a SkeletonSpec (built with the file's betas for AMASS and fits) or None
    (the source's own: MVNX segment points, the BVH rig, the Motion's, the clip's bone offsets; 1.75 m
    for AMASS and fits).
    A BVH takes ``joint_map`` and ``bvh_options`` as ``read_bvh_motion``; other inputs refuse them."""
    source = Path(source)
    kind = input_kind(source)
    spec = skeleton if isinstance(skeleton, SkeletonSpec) else None
    if spec is not None and spec.kind == "mvnx" and kind != "mvnx":
        raise UsageError("--skeleton mvnx needs an .mvnx input (the MVNX subject's segment points)")
    given = sorted(k for k, v in bvh_options.items() if v is not None)
    if kind != "bvh" and given:
        raise UsageError(f"{', '.join(given)} {'applies' if len(given) == 1 else 'apply'} to a BVH input only")
    if kind == "mvnx":
        from ingest.mvnx import load_mvnx
        from ingest.mvnx_motion import motion_from_mvnx

        return motion_from_mvnx(load_mvnx(source), spec.build() if spec else skeleton)
    if kind == "bvh":
        return read_bvh_motion(source, skeleton, joint_map, **bvh_options)[0]
    if kind == "amass":
        from ingest.amass import load_amass

        sequence = load_amass(source)
        return sequence.to_motion(spec.build(sequence.betas) if spec else skeleton)
    if kind == "fits":
        from ingest.smpl_fits import load_fits

        fits = load_fits(source)
        return fits.to_motion(spec.build(fits.shape_betas) if spec else skeleton)
    if kind == "motiondata":
        return read_motiondata_motion(source, skeleton)[0]
    if kind == "motion":
        if skeleton is not None:
            raise UsageError("--skeleton applies where a Motion is made (from .mvnx, .bvh, AMASS, fits, a MotionData "
                             ".asset or a session) or written to .bvh")
        return load_motion(source)
    raise UsageError(f"{source}: a {kind} input does not make a Motion")


def read_bvh_motion(source: Path, skeleton=None, joint_map=None, *, unit: str | float | None = None,
                    height_m: float | None = None, first_frame: str | None = None) -> tuple[Motion, dict]:
    """A BVH as a Motion on the SMPL skeleton, and what the reading decided (body.retarget.BvhReading.
    summary: release, map, unit and where it came from, standing height, what frame 0 is).

    joint_map: a preset, a JSON map file or a mapping (None: the preset that fits the joint names);
    unit: the file's length unit, "cm", "m", "cmu" or metres per unit (None: a recognised release's
    own, else guessed cm or m from the figure's size, which the Motion's source then says); height_m:
    scale the rig so that its rest figure stands this tall instead; first_frame: "rest", "motion" or
    None / "auto" (the CMU MotionBuilder-friendly release's T-pose frame 0 is the rest pose, dropped).
    skeleton: a Skeleton, a SkeletonSpec or None (the rig's own rest positions)."""
    from dataclasses import replace

    from body.retarget import bvh_reading, motion_from_bvh_reading
    from ingest.bvh import read_bvh

    source = Path(source)
    spec = skeleton if isinstance(skeleton, SkeletonSpec) else None
    if spec is not None and spec.kind == "mvnx":
        raise UsageError("--skeleton mvnx needs an .mvnx input (the MVNX subject's segment points)")
    bvh = read_bvh(source)
    where = str(source)
    preset = joint_map is None or (isinstance(joint_map, str) and joint_map in PRESETS)
    reading = bvh_reading(bvh, joint_map if preset else load_joint_map(joint_map, bvh), scale=unit,
                          height_m=height_m, first_frame=first_frame or "auto", where=where)
    if not preset and not isinstance(joint_map, Mapping):
        reading = replace(reading, map_name=str(joint_map))  # the map file's name, not "given"
    motion = motion_from_bvh_reading(bvh, reading, spec.build() if spec else skeleton, where=where)
    return motion, {"frames": motion.frame_count, **reading.summary()}


def read_motiondata_motion(source: Path, skeleton=None, *, sequence: int = 0) -> tuple[Motion, dict]:
    """A Unity MotionData clip as a Motion (ingest.motiondata.read_motiondata), and what the clip
    says beside it (its summary: clip name, frame rate, the sequence used, the modules, on how many
    frames each style dominates, contact frames per sensor, the joints' largest distance from the
    clip's bone positions in mm). skeleton: a Skeleton, a SkeletonSpec ("height" or "smpl": the
    clip's rotations put on that body) or None (the clip's own bone offsets)."""
    from ingest.motiondata import read_motiondata

    spec = skeleton if isinstance(skeleton, SkeletonSpec) else None
    if spec is not None and spec.kind == "mvnx":
        raise UsageError("--skeleton mvnx needs an .mvnx input (the MVNX subject's segment points)")
    clip = read_motiondata(source, sequence=sequence, skeleton=spec.build() if spec else skeleton)
    return clip.motion, {"frames": clip.motion.frame_count, **clip.summary()}


def motion_from_session(source: Path, *, skeleton: SkeletonSpec | None = None, fps: float | None = None,
                        device_id: str | None = None, character: int | None = None) -> tuple[Motion, dict]:
    """A session as a Motion (module docstring); returns (Motion, summary)."""
    from ingest.session import open_session
    from ingest.session_motion import motion_from_session_mvn, motion_from_session_trackers

    session = open_session(source)
    mvn = [d for d, e in session.devices.items() if e.kind == "xsens-mvn"]
    use_mvn = device_id is not None or "calibration" not in session.metadata
    if device_id is not None and device_id not in mvn:
        raise UsageError(f"{source}: --device-id {device_id!r} is not an xsens-mvn device of the session "
                         f"(xsens-mvn devices: {', '.join(mvn) or 'none'}); without it the calibrated trackers are used")
    if use_mvn and not mvn:
        raise InputError(f"{source}: no calibration stored and no xsens-mvn stream: nothing gives a body. "
                         f"Run `cli.py calibrate {source} --pose npose --at SECONDS` for its trackers")
    if not use_mvn:
        if character is not None:
            raise UsageError("--character picks an MVN character: it applies to an xsens-mvn stream, "
                             "not to calibrated trackers")
        if skeleton is not None and skeleton.kind == "mvnx":
            raise UsageError("--skeleton mvnx applies to an xsens-mvn stream, not to calibrated trackers")
        body = skeleton.build() if skeleton is not None else _default_body_skeleton(session)
        motion, summary = motion_from_session_trackers(session, body, rate_hz=fps)
        return motion, {"from": "trackers", **summary}
    given = skeleton.build() if skeleton is not None and skeleton.kind != "mvnx" else None
    motion, summary = motion_from_session_mvn(session, given, device_id=device_id, character=character,
                                              require_own=skeleton is not None and skeleton.kind == "mvnx",
                                              fallback=_default_body_skeleton(session))
    if fps is not None:
        motion = motion.resample(float(fps))
        summary["frames"] = motion.frame_count
    return motion, {"from": "xsens-mvn", **summary}


def write_motion(motion: Motion, target: Path, *, rig: str | None, skeleton, euler_order: str, unit: str,
                 up: str, joint_map) -> dict:
    """Write ``motion`` as .npz, .bvh (SMPL rig, MVN rig or onto --rig FILE.bvh) or .csv; returns a summary."""
    suffix = target.suffix.lower()
    if suffix != ".bvh" and rig is not None:
        raise UsageError("--rig applies to .bvh output only")
    if suffix == ".npz":
        save_motion(motion, target)
        return {"frames": motion.frame_count}
    if suffix == ".csv":
        from ingest.csv_export import write_motion_csv

        return {"frames": write_motion_csv(motion, target)}
    from body import retarget
    from ingest.bvh import read_bvh, write_bvh

    if rig in (None, "smpl"):
        bvh = retarget.motion_to_smpl_bvh(motion, skeleton, euler_order=euler_order, unit=unit, up=up)
        name = "smpl"
    elif rig == "mvn":
        bvh = retarget.motion_to_mvn_bvh(motion, skeleton)
        name = "mvn"
    elif rig.lower().endswith(".bvh"):
        rig_bvh = read_bvh(Path(rig))
        bvh = retarget.motion_to_rig_bvh(motion, rig_bvh, load_joint_map(joint_map, rig_bvh), skeleton, where=rig)
        name = rig
    else:
        raise UsageError(f"--rig {rig!r}: use smpl, mvn or a FILE.bvh")
    write_bvh(target, bvh)
    return {"rig": name, "joints": len(bvh.joints), "frames": bvh.frame_count}


__all__ = ["SkeletonSpec", "input_kind", "load_joint_map", "motion_from_session", "read_bvh_motion", "read_motion",
           "read_motiondata_motion", "skeleton_spec", "write_motion"]

"""``convert IN OUT``: every file conversion the tool does, chosen by the input's kind and OUT's extension.

| IN                         | OUT                   | how                                                      |
|----------------------------|-----------------------|----------------------------------------------------------|
| SESSION.mcap               | .npz                  | the session's samples (ingest.export); ``as_="motion"``: a Motion npz |
| SESSION.mcap               | .mvnx                 | the session's Xsens MVN stream (ingest.mvnx_writer)      |
| SESSION.mcap               | .bvh, .csv            | a Motion of the session (ingest.motion_files)            |
| .mvnx                      | .bvh (--rig mvn, default) | MVN's own BVH export (ingest.mvnx_motion.mvnx_to_bvh)                |
| MT Manager .txt / .csv     | .csv                  | the sensor's samples: time, quaternion, acc, gyr, mag (ingest.mtmanager) |
| .mvnx, .bvh, Motion .npz, AMASS .npz, SMPL fits (folder or .npz), Unity MotionData .asset | .npz, .bvh (--rig smpl, mvn or FILE.bvh), .csv | through a Motion on the SMPL skeleton |

The inputs, Motions and writers are ingest.motion_files' (what each kind becomes, --skeleton,
joint maps); this job picks the path by the input's kind and OUT's extension, refuses options that do
not apply, and returns the summary the command prints.

A BVH input is read as body.retarget.bvh_reading decides: the joint map (a preset by the joint
names, ``--map``), its unit (``--unit``; the CMU MotionBuilder-friendly release in CMU units; else
cm or m guessed by size, named in the Motion's source) or a standing height to scale to
(``--height``), and whether frame 0 is a rest pose left out of the Motion (``--first-frame``; the
CMU release's added T-pose is). ``--unit`` is one option for both ends because at most one end is
usually a BVH: it names the input's unit when the input is a .bvh, else the written .bvh's (as it
always did); IN:OUT names both for .bvh -> .bvh. Every writer writes a temporary file and
renames it, so a failed conversion leaves no half-written OUT.

A Unity MotionData clip (.asset, ingest.motiondata) becomes a Motion on its own skeleton (or
--skeleton's) from its first sequence; its style labels and the contact module's other sensors have
no place in a Motion file, so the summary says what the clip holds (the clip's name, the sequence,
the modules, frames per dominant style, contact frames per sensor, the joints' distance from the
clip's bones).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from body.retarget import FIRST_FRAME, bvh_unit
from core.errors import UsageError
from ingest.motion_files import (
    MOTION_OUTPUTS,
    SESSION_AS,
    input_kind,
    motion_from_session,
    read_bvh_motion,
    read_motion,
    read_motiondata_motion,
    skeleton_spec,
    write_motion,
)

DEFAULT_BVH_UNIT = "cm"  # what an SMPL-rig .bvh is written in unless --unit says otherwise


def _refuse(options: dict, why: str) -> None:
    given = [name for name, value in options.items() if value not in (None, False)]
    if given:
        raise UsageError(f"{', '.join(given)} {'does' if len(given) == 1 else 'do'} not apply {why}")


def bvh_units(unit: str | None, kind: str, out: str) -> tuple[str | None, str]:
    """--unit -> (the BVH input's unit or None, the SMPL-rig BVH output's unit).

    One value names the unit of the BVH side: a .bvh input's when the input is one (its output, if
    also .bvh, is written in DEFAULT_BVH_UNIT), else the .bvh written. IN:OUT names both ends of a
    .bvh -> .bvh conversion. Each is "cm", "m", "cmu" or metres per unit (body.retarget.bvh_unit)."""
    if unit is None:
        return None, DEFAULT_BVH_UNIT
    text = str(unit)
    if ":" in text:
        if kind != "bvh" or out != ".bvh":
            raise UsageError(f"--unit {text}: IN:OUT names both units of a .bvh -> .bvh conversion; give one unit here")
        given, written = text.split(":", 1)
        bvh_unit(given), bvh_unit(written)
        return given, written
    bvh_unit(text)
    return (text, DEFAULT_BVH_UNIT) if kind == "bvh" else (None, text)


def convert_file(source: Path, target: Path, *, rig: str | None = None, skeleton: str | None = None,
                 fps: float | None = None, device_id=None, character=None, frame_rate=None,
                 euler_order: str = "ZXY", unit: str | None = None, up: str = "y", joint_map=None,
                 as_: str | None = None, height: float | None = None, first_frame: str | None = None) -> dict:
    """Convert ``source`` into ``target`` (module docstring); returns a summary (for a session's
    samples and MVNX as cli.py has always printed it; for a BVH input with what its reading decided:
    release, joint map, unit and where it came from, standing height, what frame 0 is).

    euler_order, up ("y", "z") and the output side of ``unit`` shape an SMPL-rig BVH; unit is
    "cm", "m", "cmu", metres per unit or IN:OUT (``bvh_units``: a .bvh input's unit when the input is
    one). joint_map (a preset name, a JSON file or a dict) reads a BVH input, or maps the SMPL joints
    onto a --rig FILE.bvh. height (m): scale a BVH input's rig to this standing height instead of a
    unit. first_frame: "rest", "motion" or "auto" (None), what a BVH input's frame 0 is
    (body.retarget.bvh_reading). as_: "samples" (default) or "motion", what a session becomes in an .npz."""
    source, target = Path(source), Path(target)
    out = target.suffix.lower()
    if first_frame is not None and first_frame not in FIRST_FRAME:
        raise UsageError(f"--first-frame must be one of {', '.join(FIRST_FRAME)}, not {first_frame!r}")
    if fps is not None and not fps > 0:
        raise UsageError(f"--fps must be positive, not {fps}")
    if as_ is not None and as_ not in SESSION_AS:
        raise UsageError(f"--as must be one of {', '.join(SESSION_AS)}, not {as_!r}")
    if out != ".mvnx" and frame_rate:
        raise UsageError("--frame-rate applies to .mvnx output only")
    kind = input_kind(source)
    in_unit, unit = bvh_units(unit, kind, out)
    if kind != "bvh":
        _refuse({"--height": height, "--first-frame": first_frame}, "to an input that is not a .bvh")
    elif height is not None and in_unit is not None:
        raise UsageError("--height scales a BVH to a standing height and --unit gives its unit: give one of them")
    if kind != "session":
        _refuse({"--device-id": device_id, "--character": character}, "to a file that is not a session "
                "(they pick the session's xsens-mvn stream)")
        _refuse({"--as": as_}, "to a file that is not a session")
    if kind == "session":
        return _convert_session(source, target, rig=rig, skeleton=skeleton, fps=fps, device_id=device_id,
                                character=character, frame_rate=frame_rate, euler_order=euler_order, unit=unit,
                                up=up, joint_map=joint_map, as_=as_)
    if kind == "mtmanager":
        if out != ".csv":
            raise UsageError(f"an MT Manager export holds one sensor's samples, not a body: convert it to .csv, "
                             f"not {target.suffix or target.name}")
        _refuse({"--rig": rig, "--skeleton": skeleton, "--fps": fps, "--map": joint_map}, "to an MT Manager export")
        from ingest.mtmanager import load_mtmanager, write_sensor_csv

        return {"rows": write_sensor_csv(load_mtmanager(source), target)}
    if kind == "mvnx" and out == ".bvh" and rig in (None, "mvn"):
        if skeleton or fps:
            raise UsageError("--rig mvn writes MVN's own export: --skeleton and --fps do not apply")
        from ingest.bvh import write_bvh
        from ingest.mvnx import load_mvnx
        from ingest.mvnx_motion import mvnx_to_bvh

        bvh = mvnx_to_bvh(load_mvnx(source))
        write_bvh(target, bvh)
        return {"rig": "mvn", "joints": len(bvh.joints), "frames": int(bvh.motion.shape[0])}
    if out not in MOTION_OUTPUTS:
        raise UsageError(f"cannot convert {source.suffix or source.name} to {target.suffix or target.name}: "
                         "supported are SESSION.mcap -> .npz, .mvnx, .bvh or .csv; .mvnx, .bvh, Motion, AMASS "
                         "or fits .npz, a fit folder or a MotionData .asset -> Motion .npz, .bvh or .csv; "
                         "MT Manager .txt -> .csv")
    spec = skeleton_spec(skeleton)
    bvh_out = out == ".bvh"
    if spec is not None and kind == "motion" and not bvh_out:
        raise UsageError("--skeleton applies where a Motion is made (from .mvnx, .bvh, AMASS, fits or a session) "
                         "or written to .bvh")
    if spec is not None and spec.kind == "mvnx" and kind != "mvnx":
        raise UsageError("--skeleton mvnx needs an .mvnx input (the MVNX subject's segment points)")
    summary: dict = {}
    if kind == "bvh":
        motion, summary = read_bvh_motion(source, spec, joint_map, unit=in_unit, height_m=height,
                                          first_frame=first_frame)
    elif kind == "motiondata":
        motion, summary = read_motiondata_motion(source, spec)
    else:
        motion = read_motion(source, spec if kind != "motion" else None)
    if fps is not None:
        motion = motion.resample(float(fps))
    out_skeleton = spec.build() if (bvh_out and kind == "motion" and spec is not None) else None
    written = write_motion(motion, target, rig=rig, skeleton=out_skeleton, euler_order=euler_order, unit=unit,
                           up=up, joint_map=joint_map if kind != "bvh" else None)
    return {**summary, **written}


def _convert_session(source: Path, target: Path, *, rig, skeleton, fps, device_id, character, frame_rate,
                     euler_order, unit, up, joint_map, as_) -> dict:
    out = target.suffix.lower()
    from ingest.session import open_session

    if out == ".mvnx" or (out == ".npz" and as_ != "motion"):
        _refuse({"--rig": rig, "--skeleton": skeleton, "--fps": fps, "--map": joint_map},
                "to a session's samples or its MVNX (they shape a Motion: `--as motion` for a Motion npz)")
        if out == ".mvnx":
            if as_ is not None:
                raise UsageError("--as applies to a session converted to .npz")
            from ingest.mvnx_writer import write_session_mvnx

            return write_session_mvnx(open_session(source), target, device_id=device_id,
                                      character=character, frame_rate=frame_rate)
        if device_id is not None or character is not None:
            raise UsageError("--device-id and --character pick an MVN stream for .mvnx or a Motion; a session's "
                             "samples npz holds every device")
        from ingest.export import write_session_npz

        return {"samples": write_session_npz(open_session(source), target)}
    if out not in MOTION_OUTPUTS:
        raise UsageError(f"cannot convert a session to {target.suffix or target.name}: use .npz, .mvnx, .bvh or .csv")
    if as_ == "samples":
        raise UsageError(f"--as samples is an .npz of the session's samples; {out} holds a Motion")
    motion, summary = motion_from_session(source, skeleton=skeleton_spec(skeleton), fps=fps,
                                          device_id=device_id, character=character)
    written = write_motion(motion, target, rig=rig, skeleton=None, euler_order=euler_order, unit=unit, up=up,
                           joint_map=joint_map)
    return {**summary, **written}


def run(args) -> int:
    result = convert_file(args.source, args.target, rig=args.rig, skeleton=args.skeleton, fps=args.fps,
                          device_id=args.device_id, character=args.character, frame_rate=args.frame_rate,
                          euler_order=args.euler_order, unit=args.unit, up=args.up, joint_map=args.map, as_=args.as_,
                          height=args.height, first_frame=args.first_frame)
    print(json.dumps({"written": str(args.target), **result}), file=sys.stderr)
    return 0

"""`synth --chair CHAIR --out OUT.npz`: a person going to a chair, sitting and reaching chosen
contacts, synthesized by the COUCH networks (synth.synthesis) from a standing pose or a recording.

Why a job: synth.synthesis works on a ChairMesh, contact goals in the chair frame and loaded
networks; this module reads the files (the chair mesh, its pose, a start Motion, a checkpoint),
turns the command line's scene-frame contacts into those goals, and writes the Motion (and a BVH
on request) with a JSON report on stdout.

The chair. CHAIR is a triangle mesh in metres, z up, the floor at its lowest point
(ingest.chairs.load_chair_triangles). Its chair frame (origin on the floor under the seat centre, x
the way a seated person faces) is estimated from the geometry (synth.chair.estimate_chair_frame,
``--chair-frame estimate``, the default: scans and downloads come in their own coordinates), or the
mesh's own coordinates are taken as the chair frame (``--chair-frame mesh``: a mesh written by
`dataset make`, or one already so placed). ``--chair-pose POSE`` (ingest.chairs.load_chair_poses,
.json or .npz: mesh -> scene) places the mesh in the scene; a static chair is wanted, so poses that
spread by more than MAX_POSE_SPREAD_M or MAX_POSE_SPREAD_DEG are refused. Without it the mesh's
coordinates are the scene's.

Contacts (``--contacts``, repeatable: a series reached in order) are in the SCENE frame (the issue's
rule: contacts and output in the scene; without --chair-pose the mesh's frame): "right_hand=x,y,z
left_hand=x,y,z" (metres); a hand named ``=sample`` is proposed by ContactNet; a hand left out has no
contact in that goal. Without --contacts both hands are sampled. Each point goes through the 10 cm
projection (synth.contact); a dropped one is named in the report and on stderr; all dropped: exit 2.

The rollout is post-processed by synth.ik.post_process_ik (couch.md: the pelvis onto the seat when its
contact exceeds 0.98, the feet locked by contact and kept 7 cm above the floor, the hands pulled onto an
active contact within 0.5 m while seated); ``--no-ik`` writes the networks' frames as they are.

Output: OUT.npz, a Motion (body.motion) of the synthesized frames at 30 fps in the scene, provenance
"synthesized", its foot contacts from the predicted ankle contacts, with the extra arrays
``contact_labels`` (N, 5) (names in ``contact_label_names``, synth.labels.LABELS order: the
predicted contacts in [0, 1]) and ``hand_targets`` (N, 2, 3) scene, right then left (NaN: none
active), which Motion readers ignore. ``--bvh OUT.bvh``: the same frames on the SMPL rig
(body.retarget.motion_to_smpl_bvh: ZXY, cm, y up, as `convert` writes by default). stdout: the report
(synth.synthesis.SynthesisReport) with the chair frame, the checkpoint and the paths.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from core.errors import InputError, UsageError
from core.files import atomic_output
from core.rotations import matrix_to_quat, quat_angle_between
from fusion.align import RigidTransform
from ingest.chairs import load_chair_poses, load_chair_triangles
from synth.chair import ChairMesh, estimate_chair_frame
from synth.checkpoint import load_checkpoint
from synth.ik import post_process_ik
from synth.labels import LABELS
from synth.synthesis import FREE, ContactGoal, SynthesisRequest, synthesize

HANDS = ("right_hand", "left_hand")  # the SMPL hand joints a contact is reached with, ContactGoal's order
SAMPLE = "sample"
MAX_POSE_SPREAD_M = 0.01
MAX_POSE_SPREAD_DEG = 1.0


def parse_contacts(text: str) -> dict[str, np.ndarray | str]:
    """"right_hand=x,y,z left_hand=sample" -> {hand: point (3,) or "sample"}; UsageError otherwise."""
    goal: dict[str, np.ndarray | str] = {}
    for token in text.replace(";", " ").split():
        name, sep, value = token.partition("=")
        if not sep or name not in HANDS:
            raise UsageError(f"--contacts {text!r}: each item is right_hand=x,y,z or left_hand=x,y,z "
                             f"(or HAND=sample), not {token!r}")
        if name in goal:
            raise UsageError(f"--contacts {text!r}: {name} is given twice")
        if value == SAMPLE:
            goal[name] = SAMPLE
            continue
        try:
            point = np.array([float(v) for v in value.split(",")])
        except ValueError:
            point = np.empty(0)
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            raise UsageError(f"--contacts {text!r}: {name} needs three finite numbers x,y,z in metres, not {value!r}")
        goal[name] = point
    if not goal:
        raise UsageError(f"--contacts {text!r}: names no hand")
    return goal


def contact_goals(specs: list[str] | None, chair: ChairMesh) -> tuple[ContactGoal, ...]:
    """The --contacts series as ContactGoals in the chair frame (scene points moved into it)."""
    if not specs:
        return (ContactGoal(None, None),)
    goals = []
    for text in specs:
        parsed = parse_contacts(text)
        hands = []
        for name in HANDS:
            value = parsed.get(name, FREE)
            if isinstance(value, np.ndarray):
                value = tuple(float(v) for v in chair.to_chair(value[None])[0])
            elif value == SAMPLE:
                value = None
            hands.append(value)
        goals.append(ContactGoal(*hands))
    return tuple(goals)


def static_pose(path: Path) -> RigidTransform:
    """A chair pose file's one pose (mesh -> scene): the first valid frame, the others within
    MAX_POSE_SPREAD_M / MAX_POSE_SPREAD_DEG of it (a chair that moves is refused)."""
    poses = load_chair_poses(path)
    valid = np.flatnonzero(poses.valid)
    if valid.size == 0:
        raise InputError(f"{path}: no valid chair pose")
    first = valid[0]
    r0, t0 = poses.rotation[first], poses.translation[first]
    shift = np.linalg.norm(poses.translation[valid] - t0, axis=1).max()
    turn = np.degrees(quat_angle_between(matrix_to_quat(r0)[None], matrix_to_quat(poses.rotation[valid]))).max()
    if shift > MAX_POSE_SPREAD_M or turn > MAX_POSE_SPREAD_DEG:
        raise InputError(f"{path}: the chair moves ({shift * 100:.1f} cm, {turn:.1f} deg across its poses); "
                         "synthesis needs a static chair: give one pose")
    return RigidTransform(r0, t0)


def load_chair(path: Path, frame: str, pose: Path | None) -> tuple[ChairMesh, dict]:
    """The chair mesh in its chair frame, placed in the scene, and what was done to get it there."""
    vertices, triangles = load_chair_triangles(path)
    info: dict = {"mesh": str(path), "chair_frame": frame}
    if frame == "estimate":
        mesh_to_chair, found = estimate_chair_frame(vertices, triangles)
        info["estimated"] = {k: (v if not isinstance(v, np.ndarray) else v.tolist()) for k, v in found.items()
                             if isinstance(v, (str, int, float, bool, np.ndarray))}
    elif frame == "mesh":
        mesh_to_chair = RigidTransform.identity()
    else:
        raise UsageError(f"--chair-frame must be estimate or mesh, not {frame!r}")
    chair_vertices = mesh_to_chair.apply(vertices)
    mesh_to_scene = static_pose(pose) if pose is not None else RigidTransform.identity()
    placement = mesh_to_scene.compose(mesh_to_chair.inverse())  # chair -> mesh -> scene
    info["placement"] = placement.to_json()
    return ChairMesh(chair_vertices, triangles, placement, name=path.name), info


def load_networks(ckpt: Path | None):
    from jobs.model import SHIPPED_MODEL

    path = SHIPPED_MODEL if ckpt is None else Path(ckpt)
    if ckpt is None and not path.exists():
        raise InputError(f"there is no shipped model at {path}; pass --ckpt with a checkpoint of the three networks")
    loaded = load_checkpoint(path)
    return loaded.networks, path


def save_result(result, out: Path) -> None:
    arrays = result.motion.to_arrays()
    with atomic_output(out, "wb") as handle:
        np.savez(handle, **arrays, contact_labels=result.contact_labels.astype(np.float32),
                 contact_label_names=np.array(LABELS), hand_targets=result.hand_targets)


def checked_output(args) -> Path:
    """--out as a path, after the checks every synthesis job makes before any work: a .npz (a
    Motion) and a positive --seconds."""
    if args.seconds is not None and not args.seconds > 0:
        raise UsageError(f"--seconds must be positive, not {args.seconds}")
    out = Path(args.out)
    if out.suffix.lower() != ".npz":
        raise UsageError(f"--out must be a .npz (a Motion), not {out.name}")
    return out


def run(args) -> int:
    out = checked_output(args)
    chair, chair_info = load_chair(Path(args.chair), args.chair_frame, args.chair_pose)
    goals = contact_goals(args.contacts, chair)
    start = None
    if args.start is not None:
        from ingest.motion_files import read_motion

        start = read_motion(Path(args.start))
    networks, ckpt = load_networks(args.ckpt)
    request = SynthesisRequest(chair, goals, start=start, seconds=args.seconds or 10.0, seed=args.seed)
    result = synthesize(networks, request, post_process=None if args.no_ik else post_process_ik)
    for message in result.report.messages:
        print(message, file=sys.stderr)
    save_result(result, out)
    written = {"out": str(out)}
    if args.bvh is not None:
        from body.retarget import motion_to_smpl_bvh
        from ingest.bvh import write_bvh

        write_bvh(Path(args.bvh), motion_to_smpl_bvh(result.motion, request.skeleton))
        written["bvh"] = str(args.bvh)
    print(json.dumps({**written, "checkpoint": str(ckpt), "chair": chair_info, **result.report.to_dict()}))
    return 0


__all__ = ["HANDS", "checked_output", "contact_goals", "load_chair", "parse_contacts", "run", "static_pose"]

"""`extend MOTION --chair CHAIR --out OUT.npz`: a recording continued from its last frame toward new
chair contacts by the COUCH networks; the recorded frames are written back bit for bit.

Why a job of its own: `synth` writes only the synthesized frames; a person extending a take wants
the take itself with the new frames after it, on the take's own clock and at its own rate, and
wants to trust that nothing recorded changed. The chair, contacts, checkpoint, seed, IK and BVH
options are `synth`'s (jobs.synth), and so is their meaning.

The join (``extend_motion``). synth.synthesis starts from the recording's last frame; its first
frame is 1/30 s after it. At 30 fps the synthesized frames follow as they are. At another rate they
are sampled at the recording's rate (body.motion.Motion.at_times: rotations by slerp, positions
linear) from a bridge that starts at the recording's last frame, so the first new frame is one
recording frame after the last recorded one, and as many follow as fit in the synthesized span.
The new frames' provenance is "synthesized" (added to the recording's names), their foot contacts
the predicted ones, valid. A recording in the SMPL+H layout gets its new frames in that layout with
the fingers at rest (the networks move the 24 SMPL joints only). The result keeps the recording's
betas, gender, source and contact source. OUT.npz holds beside the Motion ``synthesized_frames``
(the new frames' indices) and ``contact_labels`` (one row per new frame: the nearest synthesized
frame's predicted contacts, names in ``contact_label_names``).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from body.motion import Motion, smpl_to_smplh, with_provenance_name
from core.errors import UsageError
from core.files import atomic_output
from synth.labels import LABELS
from synth.synthesis import PROVENANCE_NAMES, SynthesisRequest, synthesize

SYNTHESIZED = PROVENANCE_NAMES[0]
RATE_TOLERANCE = 1e-6  # relative: a recording within this of 30 fps takes the frames as they are


def _on_recording_clock(recorded: Motion, synthesized: Motion) -> np.ndarray:
    """The new frames' times: one recording frame apart from its last frame to the synthesized end."""
    rate = recorded.mocap_framerate
    last = recorded.time[-1]
    count = int(np.floor((synthesized.time[-1] - last) * rate + 1e-9))
    return last + np.arange(1, count + 1) / rate


def extend_motion(recorded: Motion, synthesized: Motion) -> tuple[Motion, np.ndarray]:
    """(the recording followed by the synthesized frames on its clock, the synthesized frames'
    index in the result's frames) as the module docstring says."""
    if synthesized.frame_count == 0:
        raise UsageError("nothing was synthesized to append")
    rate = recorded.mocap_framerate
    if not rate > 0:
        raise UsageError("the recording has no frame rate to continue at")
    if abs(rate - synthesized.mocap_framerate) <= RATE_TOLERANCE * rate:
        tail = synthesized
    else:
        last = recorded.frames(slice(-1, None))
        bridge = Motion(np.concatenate([last.smpl_poses, synthesized.poses]), np.concatenate([last.trans, synthesized.trans]),
                        np.concatenate([last.joints, synthesized.joints]), np.concatenate([last.time, synthesized.time]),
                        betas=synthesized.betas, gender=synthesized.gender,
                        foot_contacts=np.concatenate([last.foot_contacts, synthesized.foot_contacts]),
                        provenance_names=(SYNTHESIZED,), contact_source=synthesized.contact_source)
        times = _on_recording_clock(recorded, synthesized)
        if times.size == 0:
            raise UsageError(f"the synthesized span is shorter than one frame of the recording ({rate:g} fps)")
        tail = bridge.at_times(times, fps=rate)
    poses = tail.smpl_poses if recorded.layout == "smpl" else smpl_to_smplh(tail.smpl_poses)
    names, code = with_provenance_name(recorded.provenance_names, SYNTHESIZED)
    n = tail.frame_count
    extended = Motion(
        np.concatenate([recorded.poses, poses]), np.concatenate([recorded.trans, tail.trans]),
        np.concatenate([recorded.joints, tail.joints]), np.concatenate([recorded.time, tail.time]),
        betas=recorded.betas, gender=recorded.gender, mocap_framerate=rate,
        foot_contacts=np.concatenate([recorded.foot_contacts, tail.foot_contacts]),
        valid=np.concatenate([recorded.valid, np.ones(n, bool)]), source=recorded.source,
        provenance=np.concatenate([recorded.provenance, np.full(n, code, np.int8)]), provenance_names=names,
        contact_source=recorded.contact_source)
    return extended, np.arange(recorded.frame_count, recorded.frame_count + n)


def run(args) -> int:
    from ingest.motion_files import read_motion
    from jobs.synth import checked_output, contact_goals, load_chair, load_networks
    from synth.ik import post_process_ik

    out = checked_output(args)
    recorded = read_motion(Path(args.motion))
    chair, chair_info = load_chair(Path(args.chair), args.chair_frame, args.chair_pose)
    networks, ckpt = load_networks(args.ckpt)
    request = SynthesisRequest(chair, contact_goals(args.contacts, chair), start=recorded,
                               seconds=args.seconds or 10.0, seed=args.seed)
    result = synthesize(networks, request, post_process=None if args.no_ik else post_process_ik)
    for message in result.report.messages:
        print(message, file=sys.stderr)
    extended, new_frames = extend_motion(recorded, result.motion)
    synth_time = result.motion.time
    nearest = np.clip(np.searchsorted(synth_time, extended.time[new_frames] - 0.5 / 30.0), 0, len(synth_time) - 1)
    with atomic_output(out, "wb") as handle:
        np.savez(handle, **extended.to_arrays(), synthesized_frames=new_frames,
                 contact_labels=result.contact_labels[nearest].astype(np.float32),
                 contact_label_names=np.array(LABELS))
    written = {"out": str(out), "recorded_frames": recorded.frame_count, "synthesized_frames": int(new_frames.size),
               "fps": extended.mocap_framerate}
    if args.bvh is not None:
        from body.retarget import motion_to_smpl_bvh
        from ingest.bvh import write_bvh

        write_bvh(Path(args.bvh), motion_to_smpl_bvh(extended))
        written["bvh"] = str(args.bvh)
    print(json.dumps({**written, "checkpoint": str(ckpt), "chair": chair_info, **result.report.to_dict()}))
    return 0

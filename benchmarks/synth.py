"""Speed of COUCH synthesis (issue 13); prints one JSON object.

The rollout: synth.synthesis.synthesize with the shipped model (jobs.model.SHIPPED_MODEL; the speed
does not depend on the weights, but a trained model walks, sits and reaches as the loop is meant to
be exercised) from the standing start 2 m in front of a procedural chair (sim.chairs, seed 0) toward
two hand contacts on its seat, ``--seconds`` of motion at 30 fps, on one CPU thread
(torch.set_num_threads(1)), with and without the post-processing IK (synth.ik): frames per second
of the whole loop (sensors, the three networks' steps, the run-time step, IK), median of ``--runs``.
Target: >= 200 frames/s (over 6x real time at 30 fps). The fill: seconds to bridge a 2 s gap in a
60 fps procedural take (target < 1 s). Without a shipped model the figures are absent and the
reason is given.
Also the evaluation of table 3 (synth.evaluation, as `eval --chairs`) on chairs that are not
procedural, with the shipped model, one attempt each from the standing start toward both hands on the
seat, ``--chair-seconds`` long (default eval's 20 s: the shipped model sits 8-11 s after a standing start): the CMU clips' stool (jobs.dataset.stool_mesh at its 0.80 m), the box chair the
tests build by hand (tests.test_features.box_chair) and a hand-built bench (a 1.2 m board on two slabs).
Usage: python benchmarks/synth.py [--seconds 10] [--runs 3] [--no-chairs] [--chair-seconds 20]
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch

TARGET_FPS = 200.0


def rollout_speed(seconds: float, runs: int) -> dict:
    from jobs.model import SHIPPED_MODEL
    from sim.chairs import ChairParameters, chair_mesh
    from synth.chair import ChairMesh
    from synth.checkpoint import load_checkpoint
    from synth.ik import post_process_ik
    from synth.synthesis import ContactGoal, SynthesisRequest, synthesize

    if not SHIPPED_MODEL.exists():
        return {"skipped": f"no shipped model at {SHIPPED_MODEL}"}
    networks = load_checkpoint(SHIPPED_MODEL).networks
    parameters = ChairParameters()
    chair = ChairMesh(*chair_mesh(parameters), name="benchmark chair")
    seat = parameters.seat_height_m
    goal = ContactGoal((0.1, -0.2, seat), (0.1, 0.2, seat))
    request = SynthesisRequest(chair, (goal,), seconds=seconds, seed=0)
    synthesize(networks, SynthesisRequest(chair, (goal,), seconds=0.5, seed=0))  # warm-up
    out = {}
    for name, post in (("with_ik", post_process_ik), ("without_ik", None)):
        rates = []
        for _ in range(runs):
            start = time.perf_counter()
            result = synthesize(networks, request, post_process=post)
            rates.append(result.motion.frame_count / (time.perf_counter() - start))
        rates.sort()
        out[name] = {"frames": result.motion.frame_count, "frames_per_s_median": round(rates[len(rates) // 2], 1),
                     "frames_per_s_runs": [round(r, 1) for r in rates]}
    out["target_fps"] = TARGET_FPS
    out["meets_target"] = out["with_ik"]["frames_per_s_median"] >= TARGET_FPS
    return out


def fill_speed(runs: int) -> dict:
    """Seconds for jobs.fill.fill_motion to bridge a 2 s gap (issue 13: under 1 s) in the approach of
    the procedural sitting capture (sim.capture.sitting_motion, 20 s at 60 fps, seed 3, its chair),
    with the shipped model and the post-processing IK, median of ``runs``."""
    from jobs.fill import fill_motion, gap_between
    from jobs.model import SHIPPED_MODEL
    from sim.capture import sitting_motion
    from synth.checkpoint import load_checkpoint
    from synth.ik import post_process_ik
    from tests.test_features import box_chair

    if not SHIPPED_MODEL.exists():
        return {"skipped": f"no shipped model at {SHIPPED_MODEL}"}
    networks = load_checkpoint(SHIPPED_MODEL).networks
    motion = sitting_motion(20.0, fps=60, seed=3)
    gap = gap_between(motion, 4.0, 6.0)
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fill_motion(networks, motion, [gap], box_chair(), post_process=post_process_ik)
        times.append(time.perf_counter() - start)
    times.sort()
    median = times[len(times) // 2]
    return {"gap_s": 2.0, "recording_fps": 60, "seconds_median": round(median, 3),
            "seconds_runs": [round(t, 3) for t in times], "target_s": 1.0, "meets_target": median < 1.0}


def hand_built_chairs() -> dict:
    """The non-procedural chairs of the module docstring, each a ChairMesh in its own chair frame."""
    from jobs.dataset import stool_mesh
    from synth.chair import ChairMesh, box_mesh, merge_meshes
    from tests.test_features import box_chair

    stool_v, stool_f, _ = stool_mesh(0.80)
    box = box_chair()
    bench = merge_meshes([box_mesh([-0.2, -0.6, 0.41], [0.2, 0.6, 0.45]),
                          box_mesh([-0.18, -0.58, 0.0], [0.18, -0.52, 0.41]),
                          box_mesh([-0.18, 0.52, 0.0], [0.18, 0.58, 0.41])])
    return {"cmu stool (0.80 m)": ChairMesh(stool_v, stool_f, name="cmu stool"),
            "box chair (tests)": ChairMesh(box.vertices, box.triangles, name="box chair"),
            "bench (1.2 m board)": ChairMesh(*bench, name="bench")}


def chairs_evaluation(seconds: float | None) -> dict:
    from jobs.model import SHIPPED_MODEL
    from synth.checkpoint import load_checkpoint
    from synth.evaluation import DEFAULT_SECONDS, METHODS, chair_attempt, evaluate

    seconds = DEFAULT_SECONDS if seconds is None else seconds

    if not SHIPPED_MODEL.exists():
        return {"skipped": f"no shipped model at {SHIPPED_MODEL}"}
    networks = load_checkpoint(SHIPPED_MODEL).networks
    attempts = [chair_attempt(name, chair) for name, chair in hand_built_chairs().items()]
    evaluation = evaluate(networks, attempts, METHODS, seconds=seconds, seed=0, keep_rollouts=0)
    return {"seconds": seconds, "start": "standing, 2 m in front; goal: both hands on the seat",
            "summary": {s.method: s.to_dict() for s in evaluation.summaries},
            "per_chair": [s.to_dict() for s in evaluation.scores]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds synthesized per run")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--no-chairs", action="store_true", help="skip the evaluation on non-procedural chairs")
    parser.add_argument("--chair-seconds", type=float, default=None,
                        help="seconds per attempt on the non-procedural chairs (default: eval's, "
                             "synth.evaluation.DEFAULT_SECONDS)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    result = {"benchmark": "synth", "torch_threads": 1, "rollout": rollout_speed(args.seconds, args.runs),
              "fill_2s_gap": fill_speed(args.runs),
              "non_procedural_chairs": None if args.no_chairs else chairs_evaluation(args.chair_seconds),
              "machine": platform.machine(), "processor": platform.processor() or None,
              "python": platform.python_version(), "torch": torch.__version__}
    print(json.dumps(result))


if __name__ == "__main__":
    main()

"""`eval --data DIR [--ckpt CKPT] --out RESULTS.json`: the supplementary's table 3 on a dataset
folder's held-out split: COUCH against PoseNet (no contact control) and PoseNet+ (a straight line
to the contact), with the recording itself as a reference row.

Why a job: synth.evaluation scores attempts held in memory; this module reads the test split of a
dataset folder (ingest.dataset_files: per sequence motion.npz, chair.ply, meta.json; split.json)
and a checkpoint, runs the evaluation, and writes what a reader checks: the table in markdown on
stdout beside the paper's numbers, every number in RESULTS.json, and a PNG of example rollouts.

DIR is a dataset folder, not a built features folder (`dataset build`'s OUT holds no poses to start
a rollout from): for one, the message names the folder it was built from. Its split.json's "test"
list is the held-out split; a sequence whose hands never touch the chair has nothing to reach and
is listed as skipped (synth.evaluation.skip_reason); ``--sequences N`` keeps the first N of the
others, in the split's order. The checkpoint is --ckpt, or the shipped model (jobs.model.SHIPPED_MODEL)
when there is one. Each attempt lasts ``--seconds`` (default synth.evaluation.DEFAULT_SECONDS) from
the sequence's recorded first second (synth.evaluation's docstring says why); ``--seed`` goes into
every request (no contact is sampled: the goals are the recordings').

RESULTS.json: the data, checkpoint, seconds, seed, the metrics' definitions (thresholds), per method
the pooled means with their counts and the paper's numbers, per sequence and method every score,
and the skipped sequences with why. The PNG (``--png``, default RESULTS.png beside RESULTS.json):
for the first EXAMPLE_ROWS sequences, from above (x, y) and from the side (x, z) in the chair frame:
the chair's edges, per method the hand paths of the hands with a target and the body at the last
frame, the contacts (black crosses) and the start (a grey body).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from core.conventions import SMPL_PARENTS
from core.errors import InputError, UsageError
from core.files import atomic_output
from ingest.dataset_files import SPLIT_FILE, read_sequence, read_split
from synth.evaluation import (
    DEFAULT_SECONDS,
    FOOT_ON_FLOOR_M,
    LABEL_ON,
    METHODS,
    METRIC_TITLES,
    METRICS,
    PAPER_TABLE_3,
    RECORDED,
    START_FRAMES,
    Evaluation,
    EvaluationSequence,
    Rollout,
    evaluate,
    evaluation_sequence,
    skip_reason,
)
from synth.features import HAND_JOINTS

EXAMPLE_ROWS = 3  # sequences drawn in the PNG
METHOD_COLOURS = {"PoseNet": "tab:blue", "PoseNet+": "tab:orange", "COUCH": "tab:green"}
DEFINITIONS = {
    "foot_skating_cm": f"mean horizontal displacement per frame of the heel (ankle joint) and toe (foot joint) points "
                       f"on the floor (within {FOOT_ON_FLOOR_M * 100:g} cm of their height in the recorded start) at "
                       f"both ends of a frame step, before the first frame with the pelvis label above {LABEL_ON}",
    "penetration_percent": f"share of the frames in contact (pelvis or a wrist label above {LABEL_ON}) in which a "
                           f"capsule of the body other than the hands is more than 5 mm inside the chair "
                           f"(synth.contact); penetration_with_hands_percent counts the hand capsules too",
    "distance_to_contact_cm": f"per hand with a target, SMPL hand joint to the projected target at the first frame "
                              f"its target is active and its wrist label above {LABEL_ON}, else at the last frame",
    "reached_20cm_share": "share of attempts in which every hand came within 20 cm of its target (the series' rule)",
    "start": f"the sequence's first {START_FRAMES} frames (1 s and the start frame) as recorded",
}


# ---- reading -------------------------------------------------------------------------------------------
def held_out_sequences(data: Path, cap: int | None) -> tuple[list[EvaluationSequence], list[dict], int]:
    """(the attempts of DIR's test split, at most ``cap``; the skipped ones {name, reason}; the
    number of test sequences). InputError for a folder that is no dataset folder or has no test
    sequence, naming what it is instead."""
    data = Path(data)
    if not data.is_dir():
        raise InputError(f"{data}: no such dataset folder")
    manifest = data / "manifest.json"
    if manifest.is_file() and not (data / SPLIT_FILE).is_file():
        try:
            source = json.loads(manifest.read_text(encoding="utf-8")).get("source")
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
            source = None
        built_from = f" (built from {source})" if source else ""
        raise InputError(f"{data} is a built features folder{built_from}: eval needs the dataset folder of "
                         f"sequences (motion.npz, chair.ply, meta.json, split.json) it was built from")
    names = read_split(data)["test"]
    if not names:
        raise InputError(f"{data / SPLIT_FILE}: the test split is empty, so there is nothing held out to evaluate")
    sequences, skipped = [], []
    for name in names:
        if cap is not None and len(sequences) >= cap:
            break
        seq = read_sequence(data, name)
        reason = skip_reason(seq)
        if reason is not None:
            skipped.append({"sequence": name, "reason": reason})
        else:
            sequences.append(evaluation_sequence(seq))
    if not sequences:
        raise InputError(f"{data}: none of the {len(names)} test sequences can be evaluated ("
                         f"{'; '.join(s['reason'] for s in skipped)})")
    return sequences, skipped, len(names)


def chair_sequences(paths: list[Path], frame: str = "estimate") -> list[EvaluationSequence]:
    """One attempt per chair mesh (synth.evaluation.chair_attempt: a standing start, both hands to the
    seat), each read as `synth --chair` reads it (jobs.synth.load_chair, ``frame`` as its --chair-frame);
    named by the file's stem, numbered where two stems are alike."""
    from jobs.synth import load_chair
    from synth.evaluation import chair_attempt

    stems = [Path(p).stem for p in paths]
    sequences = []
    for i, path in enumerate(paths):
        chair, _ = load_chair(Path(path), frame, None)
        name = stems[i] if stems.count(stems[i]) == 1 else f"{stems[i]}-{i + 1}"
        sequences.append(chair_attempt(name, chair))
    return sequences


# ---- writing -------------------------------------------------------------------------------------------
def _cell(value: float, decimals: int = 2) -> str:
    return "n/a" if not np.isfinite(value) else f"{value:.{decimals}f}"


def table_3(evaluation: Evaluation) -> str:
    """The markdown table: one column per method (and the recorded reference), one row per metric,
    each cell ours with the paper's number beside it."""
    summaries = evaluation.summaries
    lines = ["| Table 3 | " + " | ".join(s.method for s in summaries) + " |",
             "|---|" + "---:|" * len(summaries)]
    for metric in METRICS:
        cells = []
        for s in summaries:
            paper = PAPER_TABLE_3.get(s.method, {}).get(metric)
            cells.append(_cell(s.value(metric)) + ("" if paper is None else f" (paper {paper:.2f})"))
        lines.append(f"| {METRIC_TITLES[metric]} ↓ | " + " | ".join(cells) + " |")
    lines.append("| Reached within 20 cm (% of attempts) | " +
                 " | ".join(_cell(100 * s.reached_share, 0) for s in summaries) + " |")
    lines.append("| Penetration with the hands (% of contact frames) | " +
                 " | ".join(_cell(s.penetration_with_hands.value) for s in summaries) + " |")
    return "\n".join(lines)


def results(evaluation: Evaluation, *, data: Path | list[Path], ckpt: Path, skipped: list[dict],
            test_count: int) -> dict:
    """RESULTS.json's content (module docstring); ``data`` a dataset folder, or the --chairs meshes."""
    chairs = isinstance(data, list)
    return {"data": [str(p) for p in data] if chairs else str(data),
            "split": "standing starts on the given chairs" if chairs else "test", "test_sequences": test_count,
            "evaluated": sorted({s.sequence for s in evaluation.scores}), "skipped": skipped,
            "checkpoint": str(ckpt), "seconds": evaluation.seconds, "seed": evaluation.seed,
            "methods": {m.name: m.control for m in METHODS}, "definitions": DEFINITIONS,
            "summary": {s.method: s.to_dict() for s in evaluation.summaries},
            "paper": PAPER_TABLE_3, "scores": [s.to_dict() for s in evaluation.scores]}


def _chair_edges(rollout: Rollout, axes: tuple[int, int]) -> np.ndarray:
    """(E, 2, 2) the placed chair's unique edges projected on two scene axes."""
    chair = rollout.chair
    t = chair.triangles
    edges = np.unique(np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1), axis=0)
    return chair.to_scene(chair.vertices)[edges][:, :, list(axes)]


def _bones(joints: np.ndarray, axes: tuple[int, int]) -> np.ndarray:
    """(23, 2, 2) the body's bones (child, parent) projected on two axes."""
    children = np.arange(1, len(SMPL_PARENTS))
    return np.stack([joints[children], joints[list(SMPL_PARENTS[1:])]], axis=1)[:, :, list(axes)]


def plot_rollouts(rollouts: tuple[Rollout, ...], path: Path) -> Path:
    """The PNG of example rollouts (module docstring), one row per sequence."""
    import matplotlib

    matplotlib.use("Agg")  # files only
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    names = list(dict.fromkeys(r.sequence for r in rollouts))[:EXAMPLE_ROWS]
    fig, axes = plt.subplots(len(names), 2, figsize=(11, 4.2 * len(names)), squeeze=False)
    for row, name in zip(axes, names):
        mine = [r for r in rollouts if r.sequence == name]
        for ax, view, title in ((row[0], (0, 1), "from above (x, y)"), (row[1], (0, 2), "from the side (x, z)")):
            ax.add_collection(LineCollection(_chair_edges(mine[0], view), colors="0.55", linewidths=0.5))
            ax.add_collection(LineCollection(_bones(mine[0].start_joints, view), colors="0.7", linewidths=1.0))
            for r in mine:
                colour = METHOD_COLOURS.get(r.method, "tab:red")
                ax.add_collection(LineCollection(_bones(r.joints[-1], view), colors=colour, linewidths=1.2))
                label = r.method
                for h, joint in enumerate(HAND_JOINTS):
                    if np.all(np.isfinite(r.targets[h])):
                        ax.plot(r.joints[:, joint, view[0]], r.joints[:, joint, view[1]], color=colour, lw=0.8,
                                label=label)
                        label = None
            targets = mine[0].targets[np.all(np.isfinite(mine[0].targets), axis=1)]
            ax.plot(targets[:, view[0]], targets[:, view[1]], "kx", ms=8, mew=2, label="contacts")
            ax.set_aspect("equal", adjustable="datalim")
            ax.autoscale_view()
            ax.set_title(f"{name}: {title}", fontsize=9)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)" if view[1] == 1 else "z (m)")
        row[0].legend(fontsize=7, loc="best")
    fig.suptitle("hand paths and last frames per method; grey: the recorded start", fontsize=10)
    fig.tight_layout()
    with atomic_output(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=80)
    plt.close(fig)
    return path


# ---- the job -------------------------------------------------------------------------------------------
def run(args) -> int:
    seconds = DEFAULT_SECONDS if args.seconds is None else args.seconds
    if not np.isfinite(seconds) or seconds <= 0:
        raise UsageError(f"--seconds must be a positive number of seconds, not {seconds}")
    if args.sequences is not None and args.sequences < 1:
        raise UsageError(f"--sequences must be at least 1, not {args.sequences}")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, not {args.seed}")
    out = Path(args.out)
    if out.suffix.lower() != ".json":
        raise UsageError(f"--out must be a .json file, not {out.name}")
    png = Path(args.png) if args.png is not None else out.with_suffix(".png")
    if png.suffix.lower() != ".png":
        raise UsageError(f"--png must be a .png file, not {png.name}")
    chairs = args.chairs
    if chairs:
        sequences = chair_sequences(list(chairs)[:args.sequences], args.chair_frame)
        skipped, test_count, data = [], len(chairs), list(chairs)
    else:
        sequences, skipped, test_count = held_out_sequences(Path(args.data), args.sequences)
        data = Path(args.data)
    from jobs.synth import load_networks

    networks, ckpt = load_networks(args.ckpt)
    for folder in {out.parent, png.parent}:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise UsageError(f"cannot create {folder}: {error.strerror or error}") from None
    for s in skipped:
        print(f"skipped {s['reason']}", file=sys.stderr)
    evaluation = evaluate(networks, sequences, METHODS, seconds=seconds, seed=args.seed,
                          keep_rollouts=EXAMPLE_ROWS, progress=lambda line: print(line, file=sys.stderr))
    with atomic_output(out) as handle:
        json.dump(results(evaluation, data=data, ckpt=ckpt, skipped=skipped, test_count=test_count),
                  handle, indent=2)
        handle.write("\n")
    plot_rollouts(evaluation.rollouts, png)
    if chairs:
        print(f"Table 3 on {len(sequences)} chairs ({', '.join(s.name for s in sequences)}; a standing start, both "
              f"hands to the seat, {seconds:g} s each, checkpoint {ckpt}; no recorded row)\n")
    else:
        print(f"Table 3 on {len(sequences)} of the {test_count} test sequences of {args.data} ({seconds:g} s each, "
              f"checkpoint {ckpt}; {RECORDED}: the held-out recordings themselves)\n")
    print(table_3(evaluation))
    print(f"\nwritten: {out}, {png}")
    return 0


__all__ = ["chair_sequences", "held_out_sequences", "plot_rollouts", "results", "run", "table_3"]

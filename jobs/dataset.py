"""`dataset build` and `dataset inspect`: sequences laid out as ingest.dataset_files says, as the
COUCH networks' training features, and a look at either.

Why: PoseNet and ControlNet train on per-frame feature vectors (synth.features) normalised by the
training split's statistics; computing them once per dataset, with the layout's version and
fingerprint beside them, lets a trainer read ready float32 arrays and refuse features laid out by
another version of the code.

build --from SOURCE --out OUT:
- SOURCE ``motions:DIR``: a dataset folder (ingest.dataset_files: per sequence a 30 fps Motion in the
  chair frame with its hand contacts and targets, the chair mesh, meta.json; DIR/split.json).
- SOURCE ``couch:DIR``: the COUCH dataset in its published layout (BEHAVE's: sequence folders of
  per-frame SMPL-H fits and chair fits, objects/, split.json), read by ingest.couch_dataset and put into
  the chair frame by jobs.dataset_couch (its docstring: the chair pose averaged, the floor found, the
  hands' contacts labelled from the geometry).
- SOURCE ``motiondata:DIR``: Unity MotionData clips (*.asset, the COUCH and SAMP Unity captures) with
  their chair meshes beside them or a stool under the seated pelvis (jobs.dataset_motiondata).
- SOURCE ``cmu``: the two CMU clips in ../shared/data/real/cmu (beside the project): 14_27 (a person
  sitting down on a high stool and getting up, twice) with a stool made by sim.chairs placed under
  the seated pelvis, and 07_01 (a walk) with the same stool 1 m off its path, as locomotion. The CMU
  clips have no hand contacts: hand_contacts are all False and hand_targets all NaN, so the C block
  is zero and the hands' local phases flat (``cmu_sequences``).
- OUT/<name>.npz per sequence: the PoseNet input blocks J, T, G, E, I, C and the ControlNet input
  ``controlnet`` (float32, synth.layout's sizes), ``labels`` (T, 5) (synth.labels.LABELS), ``valid``,
  ``time``, the hands' contacts and targets the C block was built from, and for looking at it the
  joints (T, 24, 3) and the chair mesh, all in the chair frame. Beside them the training targets
  (synth.targets, from the same 30 fps Motion, chair and labels): ``posenet_output``,
  ``gating_input`` and ``controlnet_output`` (T - 1 rows: row t pairs frame t with t + 1/30 s) with
  ``pair_valid`` (T - 1,) (both frames valid), and the ContactNet pairs (one per seated segment, or
  one for a take without one whose hands touch the chair):
  ``contactnet_input`` (P, 2048), ``contactnet_output`` (P, 6), ``contactnet_mask`` (P, 2) (right,
  left: the hand has a contact point).
- OUT/stats.npz: mean and std per dimension of the PoseNet input (J..C end to end) and of the
  ControlNet input over the valid frames, of the PoseNet output, gating input and ControlNet output
  over the valid pairs, and of the ContactNet input and output over its pairs, all of the TRAIN split
  only (the test split must not leak into the normalisation); a std below STD_FLOOR (a constant
  dimension) is set to 1, as the published code does, so that normalising never divides by zero.
  ``train_frames``, ``train_pairs`` and ``contactnet_train_pairs`` count what they came from; a train
  split without a ContactNet pair gets mean 0, std 1 there (with its count 0, and a line on the log).
- OUT/manifest.json: the sequences (frames, minutes, interaction, split, file, pairs, ContactNet
  pairs), the feature and target sizes, the layout's version and fingerprint (synth.layout), the
  source.
``--from`` may be given several times: one OUT from every source together (names must not repeat;
each source keeps its own split, the statistics are those of the joint train split).
``--split-seed S`` draws a new split (a seeded shuffle, TEST_SHARE of the sequences, at least one,
to test) instead of DIR's split.json; the cmu source always draws one (seed 0 by default).

inspect DIR (a built OUT or a dataset folder): counts and minutes per interaction type, feature
sizes, and a PNG of a few sequences with their chairs from above and from the side.
"""
from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from body.motion import Motion
from body.skeleton import JOINT_INDEX
from core.errors import InputError, UsageError
from core.files import atomic_output, load_npz
from core.rotations import matrix_to_quat, quat_from_axis_angle, quat_to_axis_angle, quat_to_matrix
from fusion.align import RigidTransform
from ingest.dataset_files import (
    INTERACTION_TYPES,
    DatasetSequence,
    check_name,
    list_sequences,
    read_sequence,
    read_split,
    write_sequence,
    write_split,
)
from sim.chairs import SEAT_HEIGHT_RANGE_M, ChairParameters, chair_mesh
from synth.chair import ChairMesh
from synth.features import FeatureExtractor, FeatureSettings, character_roots
from synth.layout import DATASET_MANIFEST_FORMAT, SERIES_FPS, couch_layouts
from synth.targets import couch_targets

STD_FLOOR = 1e-6  # a std below this is a constant dimension: set to 1
TEST_SHARE = 0.2  # of a drawn split
CMU_DIR = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "real" / "cmu"
CMU_SITTING, CMU_WALK = "14_27", "07_01"
# The SMPL pelvis joint sits about 9 cm above the seat it sits on (the hip joint centres lie that far
# above the ischial tuberosities and the compressed tissue under them).
PELVIS_ABOVE_SEAT_M = 0.09
SEATED_DROP_M = 0.06  # seated: the pelvis this far below its standing height (the 90th percentile) ...
SEATED_SPEED_M_S = 0.15  # ... and its ground speed under this
STOOL_OFF_PATH_M = 1.0  # the walk's stool stands this far to the side of the path's midpoint
# A walk whose pelvis ends less than this from where it started has no walking direction: the stool
# is then placed by the person's mean facing instead.
MIN_PATH_M = 0.10
# The stool: no back, no armrests, four legs (sim.chairs, whose seats reach bar-stool heights).
STOOL = {"seat_width_m": 0.40, "seat_depth_m": 0.40, "seat_thickness_m": 0.04, "legs": "four",
         "leg_thickness_m": 0.035, "back": False, "armrests": False}
PLOT_SEQUENCES = 4


# ---- motions in another frame ---------------------------------------------------------------------
def transform_motion(motion: Motion, transform: RigidTransform) -> Motion:
    """The same motion moved rigidly into another frame (x' = R x + t): the root rotation turned by
    R, the joints and the root translation moved (the pelvis offset from ``trans`` kept), the rest
    unchanged (local joint rotations, contacts, flags)."""
    r = transform.rotation
    poses = motion.poses.copy()
    root = quat_to_matrix(quat_from_axis_angle(poses[:, :3]))
    poses[:, :3] = quat_to_axis_angle(matrix_to_quat(np.einsum("ij,tjk->tik", r, root)))
    pelvis_offset = motion.joints[:, 0] - motion.trans  # the skeleton's pelvis offset, constant
    joints = transform.apply(motion.joints)
    return replace(motion, poses=poses, joints=joints, trans=joints[:, 0] - pelvis_offset)


def _yaw_transform(origin_xy, facing_xy) -> RigidTransform:
    """Scene -> chair frame for a chair whose origin is at ``origin_xy`` on the floor and faces ``facing_xy``."""
    yaw = math.atan2(facing_xy[1], facing_xy[0])
    c, s = math.cos(yaw), math.sin(yaw)
    to_scene = RigidTransform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
                              np.array([origin_xy[0], origin_xy[1], 0.0]))
    return to_scene.inverse()


# ---- the CMU source ---------------------------------------------------------------------------------
def stool_mesh(seat_height_m: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """A four-legged stool (sim.chairs, STOOL) whose seat top is at ``seat_height_m``, and its meta."""
    lo, hi = SEAT_HEIGHT_RANGE_M
    if not (lo <= seat_height_m <= hi):
        raise InputError(f"the seated pelvis implies a seat {seat_height_m:.2f} m high, outside {lo}-{hi} m: "
                         "is this a sitting clip?")
    params = ChairParameters(seat_height_m=seat_height_m, **STOOL)
    vertices, triangles = chair_mesh(params)
    meta = {"generator": "sim.chairs", "parameters": asdict(params), "seat_height_m": round(seat_height_m, 4)}
    return vertices, triangles, meta


def seated_frames(motion: Motion) -> np.ndarray:
    """(T,) bool: the pelvis low (SEATED_DROP_M below its standing height, the 90th percentile of its
    height) and still (ground speed under SEATED_SPEED_M_S over +-5 frames)."""
    pelvis = motion.joints[:, 0]
    standing = np.percentile(pelvis[:, 2], 90)
    fps = 1.0 / float(np.median(np.diff(motion.time)))
    k = max(1, round(fps / 6))
    padded = np.concatenate([np.repeat(pelvis[:1, :2], k, 0), pelvis[:, :2], np.repeat(pelvis[-1:, :2], k, 0)])
    speed = np.linalg.norm(padded[2 * k:] - padded[:-2 * k], axis=1) * fps / (2 * k)
    return (pelvis[:, 2] < standing - SEATED_DROP_M) & (speed < SEATED_SPEED_M_S)


def seated_placement(motion: Motion, seated: np.ndarray) -> tuple[RigidTransform, float]:
    """The frame of a stool under a sitter: its origin the median seated pelvis on the floor, its x
    the seated person's mean facing (synth.features.character_roots); and the seat height it needs,
    PELVIS_ABOVE_SEAT_M below the median seated pelvis."""
    pelvis = motion.joints[seated, 0]
    _, forward = character_roots(motion.joints[seated])
    seat_height = float(np.median(pelvis[:, 2])) - PELVIS_ABOVE_SEAT_M
    return _yaw_transform(np.median(pelvis[:, :2], axis=0), forward[:, :2].mean(axis=0)), seat_height


def path_placement(motion: Motion) -> tuple[RigidTransform, str]:
    """The frame of a stool STOOL_OFF_PATH_M to the walker's left of the path's midpoint, facing the
    path; for a pelvis that moves under MIN_PATH_M, to the person's left of the mean facing. Also how."""
    ground = motion.joints[:, 0, :2]
    along = ground[-1] - ground[0]
    length = float(np.linalg.norm(along))
    if length >= MIN_PATH_M:
        along, how = along / length, "the walker's left of the path's midpoint"
    else:
        _, forward = character_roots(motion.joints)
        along = forward[:, :2].mean(axis=0)
        along, how = along / max(float(np.linalg.norm(along)), 1e-9), (
            f"the person's left (the pelvis moves {length:.2f} m: no path, the mean facing instead)")
    side = np.array([-along[1], along[0]])  # the walker's left
    return _yaw_transform(ground.mean(axis=0) + STOOL_OFF_PATH_M * side, -side), how  # facing the path


def _no_hands(frames: int) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((frames, 2), bool), np.full((frames, 2, 3), np.nan)


def cmu_sequences(cmu_dir: Path = CMU_DIR) -> list[DatasetSequence]:
    """14_27 on a stool under its seated pelvis and 07_01 (a walk) beside the same stool, at 30 fps in
    the stool's frame. The chair origin is the median seated pelvis on the floor, its facing the
    seated person's (synth.features.character_roots), the seat top PELVIS_ABOVE_SEAT_M below the
    median seated pelvis. No hand contacts in the data: all False, targets NaN."""
    from ingest.motion_files import read_motion

    paths = {name: Path(cmu_dir) / f"{name}.bvh" for name in (CMU_SITTING, CMU_WALK)}
    absent = [str(p) for p in paths.values() if not p.is_file()]
    if absent:
        raise UsageError(f"the CMU clips are not found ({', '.join(absent)}): --from cmu needs ../shared/data/real/cmu "
                         "beside the project")
    sitting = read_motion(paths[CMU_SITTING]).resample(SERIES_FPS)
    seated = seated_frames(sitting)
    if seated.sum() < SERIES_FPS:
        raise InputError(f"{paths[CMU_SITTING]}: under a second of seated frames (pelvis low and still) found")
    to_chair, seat_height = seated_placement(sitting, seated)
    vertices, triangles, chair_meta = stool_mesh(seat_height)
    out = []
    sit = transform_motion(sitting, to_chair)
    out.append(DatasetSequence(f"cmu_{CMU_SITTING}", sit, *_no_hands(sit.frame_count), vertices, triangles, {
        "interaction": "no_contact", "source": f"cmu {paths[CMU_SITTING].name}", "chair": chair_meta,
        "seated_frames": int(seated.sum()),
        "hand_contacts": "none in the data: all False, targets NaN"}))

    walk = read_motion(paths[CMU_WALK]).resample(SERIES_FPS)
    w = transform_motion(walk, path_placement(walk)[0])
    out.append(DatasetSequence(f"cmu_{CMU_WALK}", w, *_no_hands(w.frame_count), vertices, triangles, {
        "interaction": "locomotion", "source": f"cmu {paths[CMU_WALK].name}", "chair": chair_meta,
        "stool_off_path_m": STOOL_OFF_PATH_M, "hand_contacts": "none in the data: all False, targets NaN"}))
    return out


# ---- procedural sequences ---------------------------------------------------------------------------
def make_dataset(out: Path, sequences: int, seed: int = 0, prefix: str = "", chair_kinds=None) -> dict:
    """``sequences`` procedural human-chair interactions (sim.interactions, table 1's shares, each type
    at least once from 6 on) written into the dataset layout under ``out``, with a split drawn by
    draw_split(seed). Sequences are named ``<prefix><type>_<index>``: a prefix keeps the makes of
    several seeds apart when one build reads them all. ``chair_kinds`` keeps some of sim.chairs'
    kinds (stool, chair, armchair; None: all, the usual draw). Returns a summary (names, counts per
    type, frames, split)."""
    from sim.chairs import CHAIR_KINDS
    from sim.interactions import generate_interactions

    chair_kinds = CHAIR_KINDS if chair_kinds is None else tuple(chair_kinds)

    if sequences < 1:
        raise UsageError(f"--sequences must be at least 1, not {sequences}")
    check_name(f"{prefix}x")  # a prefix that would make a bad folder name is refused before any work
    names, counts, chairs, frames = [], {}, {}, 0
    for k, item in enumerate(generate_interactions(sequences, seed, chair_kinds=chair_kinds)):
        name = f"{prefix}{item.kind}_{k:04d}"
        vertices, triangles = chair_mesh(item.chair)
        meta = {"interaction": item.kind, "source": "sim.interactions", "seed": int(item.seed),
                "chair": {key: (value if not isinstance(value, np.generic) else value.item())
                          for key, value in asdict(item.chair).items()},
                "contact_regions": list(item.regions)}
        write_sequence(out, DatasetSequence(name, item.motion, item.hand_contacts, item.hand_targets, vertices,
                                            triangles, meta))
        names.append(name)
        counts[item.kind] = counts.get(item.kind, 0) + 1
        chairs[item.chair.kind] = chairs.get(item.chair.kind, 0) + 1
        frames += item.motion.frame_count
    split = draw_split(names, seed)
    write_split(out, split["train"], split["test"])
    return {"out": str(out), "sequences": len(names), "by_interaction": counts, "by_chair": chairs, "frames": frames,
            "minutes": round(frames / SERIES_FPS / 60.0, 2), "train": len(split["train"]), "test": len(split["test"])}


# ---- splits and statistics ------------------------------------------------------------------------
def draw_split(names: list[str], seed: int) -> dict[str, list[str]]:
    """A seeded shuffle: round(TEST_SHARE * n) sequences (at least one when n > 1) to test, the rest to train."""
    order = [str(n) for n in np.random.default_rng(seed).permutation(sorted(names))]
    n_test = 0 if len(order) < 2 else max(1, round(TEST_SHARE * len(order)))
    return {"train": sorted(order[n_test:]), "test": sorted(order[:n_test])}


class RunningStats:
    """Mean and variance per dimension merged sequence by sequence (Chan et al.'s parallel update):
    no need to hold the whole training set in memory (COUCH: 324,000 frames x 4,700 values)."""

    def __init__(self, size: int) -> None:
        self.count, self.mean, self.m2 = 0, np.zeros(size), np.zeros(size)

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        if len(x) == 0:
            return
        n, mean = len(x), x.mean(axis=0)
        m2 = ((x - mean) ** 2).sum(axis=0)
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * n / total
        self.m2 = self.m2 + m2 + delta ** 2 * self.count * n / total
        self.count = total

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        if self.count == 0:
            raise InputError("the train split has no valid frame to compute the normalisation from")
        std = np.sqrt(self.m2 / self.count)
        return self.mean.astype(np.float32), np.where(std < STD_FLOOR, 1.0, std).astype(np.float32)


# ---- build ------------------------------------------------------------------------------------------
def sequence_feature_arrays(sequence: DatasetSequence, phases: str = "starke") -> dict[str, np.ndarray]:
    """One sequence's OUT/<name>.npz arrays, in the order they are written: the PoseNet input blocks,
    the ControlNet input, labels, valid, time, the hands' contacts and targets, the joints, the chair,
    the interaction, and the training targets (synth.targets). `batch dataset-build` runs this per
    sequence in its workers."""
    layouts = couch_layouts(phases)
    chair = ChairMesh(sequence.chair_vertices, sequence.chair_triangles, name=f"{sequence.name} chair")
    extractor = FeatureExtractor(chair, FeatureSettings(phases=phases))
    f = extractor.features(sequence.motion, hand_contacts=sequence.hand_contacts, hand_targets=sequence.hand_targets)
    targets = couch_targets(extractor, sequence.motion, f)
    joints = sequence.motion.joints if not f.resampled else sequence.motion.resample(SERIES_FPS).joints
    return {**{b: f.block(b) for b in layouts.posenet_input.names}, "controlnet": f.controlnet, "labels": f.labels,
            "valid": f.valid, "time": f.time, "hand_contacts": f.hand_contacts, "hand_targets": f.hand_targets,
            "joints": joints.astype(np.float32), "chair_vertices": sequence.chair_vertices,
            "chair_triangles": sequence.chair_triangles, "interaction": np.array(sequence.interaction),
            **targets.arrays()}


class FeatureSummary:
    """What OUT/stats.npz and OUT/manifest.json hold, gathered sequence by sequence: the train split's
    normalisation statistics (RunningStats of each network's inputs and targets) and one manifest row
    per sequence. `dataset build` adds each sequence as it makes it; `batch dataset-build` reads the
    workers' files back one at a time."""

    def __init__(self, phases: str):
        self.phases = phases
        self.layouts = layouts = couch_layouts(phases)
        self.pose = RunningStats(layouts.posenet_input.total)
        self.control = RunningStats(layouts.controlnet_input.total)
        self.target_layouts = {"posenet_output": layouts.posenet_output, "gating_input": layouts.gating_input,
                               "controlnet_output": layouts.controlnet_output}
        self.targets = {name: RunningStats(layout.total) for name, layout in self.target_layouts.items()}
        self.contacts = {"contactnet_input": RunningStats(layouts.contactnet_input.total),
                         "contactnet_output": RunningStats(layouts.contactnet_output.total)}
        self.rows: list[dict] = []

    def add(self, name: str, file: str, a: Mapping[str, np.ndarray], *, train: bool, interaction: str,
            meta: Mapping | None) -> None:
        """One sequence's arrays (sequence_feature_arrays); its statistics count when it is in the train split."""
        valid, pair_valid = a["valid"], a["pair_valid"]
        if train:
            posenet = np.concatenate([a[b] for b in self.layouts.posenet_input.names], axis=1).astype(np.float32)
            self.pose.add(posenet[valid])
            self.control.add(a["controlnet"][valid])
            for key, stats in self.targets.items():
                stats.add(a[key][pair_valid])
            for key, stats in self.contacts.items():
                stats.add(a[key])
        frames = len(a["time"])
        self.rows.append({"name": name, "file": file, "frames": frames, "valid_frames": int(valid.sum()),
                          "pairs": len(pair_valid), "valid_pairs": int(pair_valid.sum()),
                          "contactnet_pairs": len(a["contactnet_mask"]), "minutes": round(frames / SERIES_FPS / 60, 4),
                          "interaction": interaction, "split": "train" if train else "test", "meta": meta})

    def write(self, out: Path, *, source: str, split: dict, not_in_split: list[str], log=sys.stderr) -> dict:
        """OUT/stats.npz and OUT/manifest.json, atomically; returns the manifest."""
        extra = {}
        for key, stats in self.targets.items():
            extra[f"{key}_mean"], extra[f"{key}_std"] = stats.result()
        contact_count = self.contacts["contactnet_input"].count
        if contact_count == 0:
            print("no ContactNet pair (seated segment) in the train split: its statistics are mean 0, std 1", file=log)
        for key, stats in self.contacts.items():
            size = len(stats.mean)
            extra[f"{key}_mean"], extra[f"{key}_std"] = stats.result() if contact_count else (
                np.zeros(size, np.float32), np.ones(size, np.float32))
        pose_mean, pose_std = self.pose.result()
        control_mean, control_std = self.control.result()
        with atomic_output(out / "stats.npz", "wb") as handle:
            np.savez(handle, posenet_input_mean=pose_mean, posenet_input_std=pose_std,
                     controlnet_input_mean=control_mean, controlnet_input_std=control_std,
                     train_frames=np.array(self.pose.count), train_pairs=np.array(self.targets["posenet_output"].count),
                     contactnet_train_pairs=np.array(contact_count), **extra)
        layouts = self.layouts
        sizes = {b: layouts.posenet_input.size(b) for b in layouts.posenet_input.names}
        sizes.update(posenet_input=layouts.posenet_input.total, controlnet=layouts.controlnet_input.total, labels=5)
        sizes.update({key: layout.total for key, layout in self.target_layouts.items()})
        sizes.update(contactnet_input=layouts.contactnet_input.total, contactnet_output=layouts.contactnet_output.total)
        manifest = {"format": DATASET_MANIFEST_FORMAT, "source": source, "fps": SERIES_FPS, "phases": self.phases,
                    "layout_version": layouts.version, "layout_fingerprint": layouts.fingerprint(),
                    "sizes": sizes, "split": split, "not_in_split": not_in_split, "stats": "stats.npz",
                    "stats_train_frames": self.pose.count, "sequences": self.rows}
        with atomic_output(out / "manifest.json") as handle:
            json.dump(manifest, handle, indent=2)
            handle.write("\n")
        return manifest


def _source(spec: str) -> tuple[list[DatasetSequence], dict | None, str]:
    """(sequences, the folder's split or None, a description) of --from."""
    if spec == "cmu":
        return cmu_sequences(), None, f"cmu {CMU_DIR}"
    if spec.startswith("motions:") and len(spec) > len("motions:"):
        root = Path(spec[len("motions:"):])
        names = list_sequences(root)
        if not names:
            raise InputError(f"{root}: no sequence folders")
        return [read_sequence(root, n) for n in names], read_split(root), f"motions {root}"
    if spec.startswith("couch:") and len(spec) > len("couch:"):
        from jobs.dataset_couch import couch_sequences  # it imports this module: a late import

        root = Path(spec[len("couch:"):])
        return (*couch_sequences(root, log=sys.stderr), f"couch {root}")
    if spec.startswith("motiondata:") and len(spec) > len("motiondata:"):
        from jobs.dataset_motiondata import motiondata_sequences  # it imports this module: a late import

        root = Path(spec[len("motiondata:"):])
        return (*motiondata_sequences(root), f"motiondata {root}")
    raise UsageError(f"--from must be motions:DIR, couch:DIR, motiondata:DIR or cmu, not {spec!r}")


def _sources(specs: list[str], split_seed: int | None) -> tuple[list[DatasetSequence], dict, str]:
    """Every --from source's sequences, their joint split (each source keeps its own split or draws
    one from the seed, so adding a source never moves another's sequences between train and test)
    and the sources' description. A sequence name given by two sources is refused: the features are
    written by name and one would overwrite the other."""
    if not specs:
        raise UsageError("--from needs at least one source")
    sequences, split, described, origin = [], {"train": [], "test": []}, [], {}
    for spec in specs:
        found, own_split, source = _source(spec)
        for seq in found:
            if seq.name in origin:
                raise InputError(f"sequence {seq.name!r} comes from both {origin[seq.name]} and {source}: "
                                 "rename one, the features are written by sequence name")
            origin[seq.name] = source
        if own_split is None or split_seed is not None:
            own_split = draw_split([s.name for s in found], 0 if split_seed is None else split_seed)
        for name in ("train", "test"):
            split[name] += own_split[name]
        sequences += found
        described.append(source)
    return sequences, split, " + ".join(described)


def build_dataset(spec: str | list[str], out: Path, split_seed: int | None = None, phases: str = "starke",
                  log=sys.stderr) -> dict:
    """Build OUT from one --from ``spec`` or several (module docstring); returns the manifest."""
    sequences, split, source = _sources([spec] if isinstance(spec, str) else list(spec), split_seed)
    names = [s.name for s in sequences]
    unsplit = sorted(set(names) - set(split["train"]) - set(split["test"]))
    in_split = set(split["train"]) | set(split["test"])
    sequences = [s for s in sequences if s.name in in_split]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UsageError(f"cannot create {out}: {error.strerror or error}") from None
    summary = FeatureSummary(phases)
    for seq in sequences:
        a = sequence_feature_arrays(seq, phases)
        with atomic_output(out / f"{seq.name}.npz", "wb") as handle:
            np.savez(handle, **a)
        summary.add(seq.name, f"{seq.name}.npz", a, train=seq.name in split["train"], interaction=seq.interaction,
                    meta=seq.meta)
        print(f"{seq.name}: {len(a['time'])} frames, {seq.interaction}", file=log)
    return summary.write(out, source=source, split=split, not_in_split=unsplit, log=log)


# ---- inspect ----------------------------------------------------------------------------------------
def _chair_edges(vertices: np.ndarray, triangles: np.ndarray, axes: tuple[int, int]) -> np.ndarray:
    """(E, 2, 2) the mesh's unique edges projected on two axes."""
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    edges = np.unique(edges, axis=0)
    return vertices[edges][:, :, list(axes)]


def _plot(items: list[tuple[str, str, np.ndarray, np.ndarray, np.ndarray]], path: Path) -> None:
    """One row per sequence: from above (x, y) and from the side (x, z), the chair's edges, the pelvis
    path and the hands' paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    fig, axes = plt.subplots(len(items), 2, figsize=(10, 3.6 * len(items)), squeeze=False)
    for row, (name, kind, joints, vertices, triangles) in zip(axes, items):
        for ax, (a, b), view in ((row[0], (0, 1), "from above (x, y)"), (row[1], (0, 2), "from the side (x, z)")):
            ax.add_collection(LineCollection(_chair_edges(vertices, triangles, (a, b)), colors="0.4", linewidths=0.6))
            ax.plot(joints[:, 0, a], joints[:, 0, b], lw=1.2, label="pelvis")
            for hand in ("right_hand", "left_hand"):
                j = JOINT_INDEX[hand]
                ax.plot(joints[:, j, a], joints[:, j, b], lw=0.6, label=hand.replace("_", " "))
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{name} ({kind}): {view}", fontsize=9)
            ax.set_xlabel("x (m, chair frame)")
        row[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    with atomic_output(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=80)
    plt.close(fig)


def inspect_dataset(root: Path, png: Path | None = None) -> dict:
    """A summary of a built OUT (manifest.json) or a dataset folder, and a PNG of a few sequences."""
    root = Path(root)
    manifest_path = root / "manifest.json"
    items, rows = [], []
    if manifest_path.is_file():
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise InputError(f"{manifest_path}: not readable JSON ({error})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != DATASET_MANIFEST_FORMAT:
            raise InputError(f"{manifest_path}: not a {DATASET_MANIFEST_FORMAT} manifest")
        kind, sizes = "features", manifest["sizes"]
        extra = {"layout_version": manifest["layout_version"], "source": manifest["source"]}
        for r in manifest["sequences"]:
            rows.append((r["name"], r["interaction"], r["frames"], r["split"]))
            if len(items) < PLOT_SEQUENCES:
                a = load_npz(root / r["file"], "sequence features npz")
                items.append((r["name"], r["interaction"], a["joints"], a["chair_vertices"], a["chair_triangles"]))
    else:
        names = list_sequences(root)
        if not names:
            raise InputError(f"{root}: neither a built dataset (manifest.json) nor a dataset folder with sequences")
        split = read_split(root)
        where = {n: s for s in ("train", "test") for n in split[s]}
        layouts = couch_layouts()
        kind = "sequences"
        sizes = {b: layouts.posenet_input.size(b) for b in layouts.posenet_input.names}
        sizes.update(posenet_input=layouts.posenet_input.total, controlnet=layouts.controlnet_input.total, labels=5)
        extra = {"layout_version": layouts.version}
        for n in names:
            seq = read_sequence(root, n)
            rows.append((n, seq.interaction, seq.motion.frame_count, where.get(n, "none")))
            if len(items) < PLOT_SEQUENCES:
                items.append((n, seq.interaction, seq.motion.joints, seq.chair_vertices, seq.chair_triangles))
    per_type = {t: {"sequences": 0, "minutes": 0.0} for t in INTERACTION_TYPES}
    for _, interaction, frames, _ in rows:
        per_type[interaction]["sequences"] += 1
        per_type[interaction]["minutes"] += frames / SERIES_FPS / 60
    for v in per_type.values():
        v["minutes"] = round(v["minutes"], 3)
    png = root / "inspect.png" if png is None else Path(png)
    _plot(items, png)
    return {"kind": kind, "sequences": len(rows), "minutes": round(sum(r[2] for r in rows) / SERIES_FPS / 60, 3),
            "split": {s: sum(r[3] == s for r in rows) for s in ("train", "test", "none")},
            "interactions": per_type, "sizes": sizes, **extra, "png": str(png)}


def run(args) -> int:
    if args.dataset_command == "make":
        print(json.dumps(make_dataset(args.out, args.sequences, args.seed, args.prefix,
                                      args.chairs.split(",") if args.chairs else None)))
        return 0
    if args.dataset_command == "build":
        manifest = build_dataset(args.from_, args.out, args.split_seed, args.phases)
        print(json.dumps({"out": str(args.out), "sequences": len(manifest["sequences"]),
                          "frames": sum(r["frames"] for r in manifest["sequences"]),
                          "train": len(manifest["split"]["train"]), "test": len(manifest["split"]["test"]),
                          "layout_version": manifest["layout_version"]}))
        return 0
    summary = inspect_dataset(args.dir, args.png)
    print(json.dumps(summary, indent=2))
    print(f"plot: {summary['png']}", file=sys.stderr)
    return 0

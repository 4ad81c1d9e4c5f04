"""`dataset build --from motiondata:DIR`: Unity MotionData clips (.asset, the COUCH and SAMP Unity
captures, ingest.motiondata) as training sequences of the dataset layout (ingest.dataset_files).

Why a source of its own: the COUCH repository ships its captures as MotionData clips with the chair
scans beside them, not in the dataset layout; reading them here lets `dataset build` train on them
without a conversion step, with the same chair-frame rules as the CMU source (jobs.dataset).

The rules, per clip (every *.asset under DIR, recursive, sorted; hidden folders left out):
- Every Sequences entry of the clip (read_motiondata) is one sequence, resampled to 30 fps. Its name
  is the clip's stem (``<stem>_seq<k>`` when the clip has several Sequences), with any character a
  folder name may not hold replaced by "_"; two clips of one stem are an InputError (DIR/split.json
  names clips by stem).
- Sitting: the frames where the pelvis is low and still (jobs.dataset.seated_frames); where there
  are none, the frames whose style is Sit (its value above STYLE_LEVEL and the highest). A clip with
  neither never sits: locomotion.
- The chair: <stem>.obj or <stem>.ply beside the clip, in the clip's Unity world (left-handed, Y up,
  metres). Its vertices go through ingest.motiondata.UNITY_TO_WORLD and its triangles' winding is
  reversed (a reflection, det -1, turns outward normals inward otherwise); the chair frame is then
  synth.chair.estimate_chair_frame's, and the Motion and the mesh are moved into it. The seated
  pelvis must lie over the mesh's footprint (within SEAT_FOOTPRINT_MARGIN_M): a mesh in its own
  coordinates instead of the clip's world is an InputError naming it. Without a mesh: a stool
  (jobs.dataset.stool_mesh) under the seated pelvis, facing the seated person's way, as the CMU
  source does; for a clip that never sits, the same stool (sim.chairs' default seat height) stands
  STOOL_OFF_PATH_M to the walker's left of the path's midpoint, facing the path, as for CMU's 07_01.
- Hand contacts, right then left: a hand whose wrist has a contact sensor in the clip's contact
  module takes the sensor's flags (nearest frame at 30 fps); its target over each contact run is the
  wrist's mean position over the run, projected onto the chair surface (synth.contact
  .project_contacts) where the chair is a real mesh; a mean farther than the projection radius is
  kept where it is and counted in the meta. Frames before a run carry that run's target (the contact
  the hand is in or goes to next, ingest.dataset_files), frames after the last run NaN. A hand
  without a sensor takes synth.labels.interaction_labels' contacts and targets from the geometry.
- The interaction type: locomotion for a clip that never sits, else from the hands that touch
  (right_hand, left_hand, both_hands, no_contact).
- The meta: the clip (relative to DIR), its reading summary (sequence, modules, style counts,
  contact frames per sensor), how sitting was found, the chair and where it came from, where each
  hand's contacts came from.
DIR/split.json ({"train": [...], "test": [...]} of clip stems) gives the split of every sequence of
those clips; without it the split is None (build_dataset draws one).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from body.motion import Motion
from body.sampling import sampling
from body.skeleton import JOINT_INDEX
from core.errors import InputError
from fusion.align import RigidTransform
from fusion.metrics import contact_runs
from ingest.chairs import load_chair_triangles
from ingest.dataset_files import (
    NAME_PATTERN,
    SPLIT_FILE,
    SPLITS,
    DatasetSequence,
    interaction_from_hands,
    read_split_file,
)
from ingest.motiondata import UNITY_TO_WORLD, MotionDataClip, read_motiondata
from sim.chairs import ChairParameters
from synth.chair import ChairMesh, estimate_chair_frame
from synth.contact import project_contacts
from synth.labels import interaction_labels
from synth.layout import SERIES_FPS

CLIP_PATTERN = "*.asset"
MESH_SUFFIXES = (".obj", ".ply")
SIT_STYLE = "Sit"
STYLE_LEVEL = 0.5  # style values are weights from 0 to 1: above one half a style is the frame's
WRIST_SENSORS = ("right_wrist", "left_wrist")  # right then left, as the layout's hands
# A seated pelvis farther than this outside the mesh's footprint means the mesh is not in the clip's
# world (a scan in its own coordinates): nobody sits 10 cm beside a seat.
SEAT_FOOTPRINT_MARGIN_M = 0.10
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")


# ---- the clips of DIR ------------------------------------------------------------------------------
def find_clips(root: Path) -> list[Path]:
    """Every *.asset under ``root`` (recursive, sorted, hidden folders left out); InputError for a
    missing folder, none found, or two clips of one stem (split.json names clips by stem)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such folder of MotionData clips")
    clips = sorted(p for p in root.rglob(CLIP_PATTERN)
                   if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts))
    if not clips:
        raise InputError(f"{root}: no MotionData clips ({CLIP_PATTERN}) in it or its sub-folders")
    by_stem: dict[str, Path] = {}
    for clip in clips:
        if clip.stem in by_stem:
            raise InputError(f"{root}: two clips named {clip.stem!r} ({by_stem[clip.stem]} and {clip}): "
                             f"{SPLIT_FILE} names clips by stem, so stems must differ")
        by_stem[clip.stem] = clip
    return clips


def sequence_name(stem: str, index: int = 0, count: int = 1) -> str:
    """The sequence name of a clip's Sequences[index]: its stem made a safe folder name (ingest
    .dataset_files), with ``_seq<index>`` where the clip has several Sequences."""
    name = _UNSAFE.sub("_", stem)
    if not NAME_PATTERN.match(name):
        name = "_" + name  # an empty or dot-first stem
    return f"{name}_seq{index}" if count > 1 else name


def mesh_beside(clip: Path) -> Path | None:
    """<stem>.obj or <stem>.ply beside the clip, or None; InputError when both are there."""
    found = [clip.with_suffix(s) for s in MESH_SUFFIXES if clip.with_suffix(s).is_file()]
    if len(found) > 1:
        raise InputError(f"{clip}: two chair meshes beside it ({', '.join(str(p) for p in found)}): keep one")
    return found[0] if found else None


def unity_mesh_to_world(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A mesh in Unity's world (left-handed, Y up) in ours: vertices by UNITY_TO_WORLD, the winding
    reversed, since a reflection (det -1) turns a counter-clockwise triangle clockwise and outward
    normals would point inward."""
    v = np.asarray(vertices, dtype=np.float64) @ UNITY_TO_WORLD.T
    return v, np.asarray(triangles, dtype=np.int64)[:, ::-1].copy()


# ---- sitting -----------------------------------------------------------------------------------------
def sit_style_frames(styles: dict[str, np.ndarray]) -> np.ndarray | None:
    """(T,) bool, the frames whose style is Sit (above STYLE_LEVEL and the highest), or None without a
    Sit style."""
    if SIT_STYLE not in styles:
        return None
    values = np.stack(list(styles.values()))
    sit = styles[SIT_STYLE]
    return (sit > STYLE_LEVEL) & (sit >= values.max(axis=0))


def sitting(motion: Motion, styles: dict[str, np.ndarray]) -> tuple[np.ndarray, str]:
    """(T,) bool sitting frames and how they were found (module docstring): the pelvis low and still,
    else the Sit style; all False when neither."""
    from jobs.dataset import seated_frames

    seated = seated_frames(motion)
    if seated.any():
        return seated, "pelvis low and still"
    sit = sit_style_frames(styles)
    if sit is not None and sit.any():
        return sit, f"{SIT_STYLE} style (the pelvis never low and still)"
    return seated, "never: no low and still pelvis and no Sit style"


# ---- the chair ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlacedChair:
    """A sequence's chair: to_chair maps the clip's scene (our axes) into the chair frame, where the
    mesh's vertices (V, 3) and triangles (F, 3) are; meta says what it is and how it was placed."""

    to_chair: RigidTransform
    vertices: np.ndarray
    triangles: np.ndarray
    meta: dict


def stool_under_pelvis(motion: Motion, seated: np.ndarray) -> PlacedChair:
    """A stool under the median seated pelvis, facing the seated person's mean facing
    (jobs.dataset.seated_placement, cmu_sequences' rule)."""
    from jobs.dataset import PELVIS_ABOVE_SEAT_M, seated_placement, stool_mesh

    to_chair, seat_height = seated_placement(motion, seated)
    vertices, triangles, meta = stool_mesh(seat_height)
    meta["placement"] = (f"no mesh beside the clip: a stool under the median seated pelvis ({int(seated.sum())} "
                         f"frames), its seat {PELVIS_ABOVE_SEAT_M} m below it, facing the seated person's way")
    return PlacedChair(to_chair, vertices, triangles, meta)


def stool_beside_path(motion: Motion) -> PlacedChair:
    """For a clip that never sits: a stool of sim.chairs' default seat height beside the path, facing
    it (jobs.dataset.path_placement, cmu 07_01's rule)."""
    from jobs.dataset import STOOL_OFF_PATH_M, path_placement, stool_mesh

    to_chair, how = path_placement(motion)
    vertices, triangles, meta = stool_mesh(ChairParameters().seat_height_m)
    meta["placement"] = f"no mesh beside the clip and it never sits: a stool {STOOL_OFF_PATH_M} m to {how}, facing it"
    meta["stool_off_path_m"] = STOOL_OFF_PATH_M
    return PlacedChair(to_chair, vertices, triangles, meta)


def chair_from_mesh(path: Path) -> PlacedChair:
    """A chair mesh file in the clip's Unity world: converted (unity_mesh_to_world), then in
    estimate_chair_frame's frame."""
    vertices, triangles = unity_mesh_to_world(*load_chair_triangles(path))
    try:
        to_chair, info = estimate_chair_frame(vertices, triangles)
    except InputError as error:
        raise InputError(f"{path}: {error}") from None
    meta = {"mesh": str(path), "frame": "synth.chair.estimate_chair_frame", **info,
            "placement": "the mesh beside the clip, in the clip's Unity world (UNITY_TO_WORLD, winding reversed)"}
    return PlacedChair(to_chair, to_chair.apply(vertices), triangles, meta)


def check_seated_over_chair(joints: np.ndarray, seated: np.ndarray, vertices: np.ndarray, mesh: Path) -> float:
    """The median seated pelvis' horizontal distance outside the chair's footprint (chair frame, m);
    InputError naming the mesh beyond SEAT_FOOTPRINT_MARGIN_M (module docstring)."""
    if not seated.any():
        return 0.0
    pelvis = np.median(joints[seated, 0, :2], axis=0)
    lo, hi = vertices[:, :2].min(axis=0), vertices[:, :2].max(axis=0)
    outside = float(np.linalg.norm(np.maximum(lo - pelvis, 0.0) + np.maximum(pelvis - hi, 0.0)))
    if outside > SEAT_FOOTPRINT_MARGIN_M:
        raise InputError(f"{mesh}: the seated pelvis is {outside:.2f} m outside the chair's footprint: the mesh must "
                         "be in the clip's Unity world coordinates (placed where the chair stood), not its own")
    return outside


# ---- hands -------------------------------------------------------------------------------------------
def run_targets(flags: np.ndarray, points: list[np.ndarray]) -> np.ndarray:
    """(T,) contact flags and one point per contact run -> (T, 3): each frame the point of the run it
    is in or goes to next, NaN after the last run."""
    out = np.full((len(flags), 3), np.nan)
    start = 0
    for (_, stop), point in zip(contact_runs(flags), points):
        out[start:stop] = point
        start = stop
    return out


def sensor_hand(flags: np.ndarray, wrist: np.ndarray, chair: ChairMesh | None, name: str) -> tuple[np.ndarray, dict]:
    """(T, 3) targets of one hand from its sensor's flags and its wrist track (chair frame): each run's
    mean wrist position, projected onto ``chair`` when given (a real mesh); and what was done."""
    runs = contact_runs(flags)
    means = np.array([wrist[a:b].mean(axis=0) for a, b in runs]).reshape(-1, 3)
    info = {"source": f"contact sensor on {name}", "runs": len(runs), "frames": int(flags.sum())}
    if chair is not None and len(runs):
        projected = project_contacts(chair, means, names=tuple(f"{name} run {k} (frame {a})"
                                                               for k, (a, _) in enumerate(runs)))
        means = np.where(projected.kept[:, None], projected.points, means)
        info["projected"] = int(projected.kept.sum())
        if projected.messages:  # kept at the wrist: the sensor says contact, the flag stays
            info["kept_off_surface"] = list(projected.messages)
    return run_targets(flags, list(means)), info


def hands(motion: Motion, sensors: dict[str, np.ndarray], chair: ChairMesh, real_mesh: bool
          ) -> tuple[np.ndarray, np.ndarray, dict]:
    """(T, 2) contacts, (T, 2, 3) targets (chair frame) and per hand where they came from: the wrist
    sensors where the clip has them (flags at the Motion's frames), else interaction_labels."""
    contacts = np.zeros((motion.frame_count, 2), bool)
    targets = np.full((motion.frame_count, 2, 3), np.nan)
    info, labels = {}, None
    for k, name in enumerate(WRIST_SENSORS):
        hand = name.split("_")[0]
        if name in sensors:
            contacts[:, k] = sensors[name]
            targets[:, k], info[hand] = sensor_hand(sensors[name], motion.joints[:, JOINT_INDEX[name]],
                                                    chair if real_mesh else None, name)
            continue
        if labels is None:
            labels = interaction_labels(motion, chair)
        # the geometry's contact runs and points, but this module's target rule (run_targets): every
        # frame before a run carries its point, seated or not; interaction_labels carries a coming
        # contact only from the first seated frame on
        contacts[:, k] = labels.hand_contacts[:, k]
        runs = contact_runs(contacts[:, k])
        targets[:, k] = run_targets(contacts[:, k], [labels.hand_points[a, k] for a, _ in runs])
        info[hand] = {"source": "synth.labels.interaction_labels (no wrist sensor in the clip)", "runs": len(runs),
                      "frames": int(contacts[:, k].sum())}
    return contacts, targets, info


def interaction_type(contacts: np.ndarray, sits: bool) -> str:
    """locomotion for a clip that never sits, else by the hands that touch (right, left)."""
    return interaction_from_hands(contacts) if sits else "locomotion"


# ---- one clip ----------------------------------------------------------------------------------------
def clip_sequence(clip: MotionDataClip, name: str, mesh: PlacedChair | None, where: str) -> DatasetSequence:
    """One sequence of a read clip (module docstring). mesh: the chair of a mesh beside the clip, or
    None (a stool); where: the clip's path relative to DIR, for the meta."""
    from jobs.dataset import transform_motion

    motion = clip.motion.resample(SERIES_FPS)
    if motion.frame_count < 2:
        raise InputError(f"{clip.path}: frames {clip.sequence[0]}-{clip.sequence[1]} span {motion.frame_count} frame "
                         f"at {SERIES_FPS:g} fps; a sequence needs at least two")
    nearest = sampling(clip.motion.time, motion.time).nearest
    styles = {k: v[nearest] for k, v in clip.styles.items()}
    sensors = {k: v[nearest] for k, v in clip.contact_flags.items() if k in WRIST_SENSORS}
    seated, seated_from = sitting(motion, styles)
    sits = bool(seated.any())
    if mesh is not None:
        chair = mesh
    else:
        chair = stool_under_pelvis(motion, seated) if sits else stool_beside_path(motion)
    moved = transform_motion(motion, chair.to_chair)
    chair_meta = chair.meta
    if mesh is not None:
        outside = check_seated_over_chair(moved.joints, seated, chair.vertices, Path(chair.meta["mesh"]))
        chair_meta = {**chair_meta, "seated_pelvis_outside_footprint_m": round(outside, 4)}
    surface = ChairMesh(chair.vertices, chair.triangles, name=f"{name} chair")
    contacts, targets, hand_meta = hands(moved, sensors, surface, mesh is not None)
    meta = {"interaction": interaction_type(contacts, sits), "source": f"motiondata {clip.path}", "clip": where,
            "motiondata": clip.summary(), "frames": moved.frame_count, "seated_frames": int(seated.sum()),
            "seated_from": seated_from, "chair": chair_meta, "hand_contacts": hand_meta}
    return DatasetSequence(name, moved, contacts, targets, chair.vertices, chair.triangles, meta)


def clip_sequences(path: Path, root: Path) -> list[DatasetSequence]:
    """Every Sequences entry of the clip at ``path`` as a sequence; an InputError that names neither
    the clip nor its mesh is made to name the clip."""
    mesh = None
    try:
        first = read_motiondata(path)
        mesh = mesh_beside(path)
        chair = chair_from_mesh(mesh) if mesh is not None else None
        count = max(1, first.sequence_count)
        out = []
        for k in range(count):
            clip = first if k == 0 else read_motiondata(path, sequence=k)
            out.append(clip_sequence(clip, sequence_name(path.stem, k, count), chair,
                                     str(path.relative_to(root))))
        return out
    except InputError as error:
        if any(str(p) in str(error) for p in (path, mesh) if p is not None):
            raise
        raise InputError(f"{path}: {error}") from None


# ---- the split and DIR -------------------------------------------------------------------------------
def read_clip_split(root: Path, names_of: dict[str, list[str]]) -> dict[str, list[str]] | None:
    """DIR/split.json of clip stems as the split of their sequences' names, or None without one;
    InputError naming the file for bad JSON, a wrong shape, a clip in both lists or one not in DIR."""
    path = Path(root) / SPLIT_FILE
    split = read_split_file(path)
    if split is None:
        return None
    unknown = sorted({n for s in SPLITS for n in split[s]} - set(names_of))
    if unknown:
        raise InputError(f"{path}: names {', '.join(unknown)}, which {root} has no clip of (stems: "
                         f"{', '.join(sorted(names_of))})")
    return {s: sorted({name for stem in split[s] for name in names_of[stem]}) for s in SPLITS}


def motiondata_sequences(root: str | Path) -> tuple[list[DatasetSequence], dict | None]:
    """(every sequence of every clip under ``root``, DIR/split.json's split or None) (module docstring)."""
    root = Path(root)
    sequences, names_of = [], {}
    for path in find_clips(root):
        found = clip_sequences(path, root)
        names_of[path.stem] = [s.name for s in found]
        sequences.extend(found)
    names = [s.name for s in sequences]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"{root}: clips of different stems make the same sequence name ({', '.join(twice)}) "
                         "once their characters are made safe for folder names: rename one")
    return sequences, read_clip_split(root, names_of)


__all__ = ["PlacedChair", "find_clips", "mesh_beside", "motiondata_sequences", "run_targets", "sequence_name",
           "sitting", "unity_mesh_to_world"]

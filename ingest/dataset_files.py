"""The COUCH dataset directory: one folder per sequence (a Motion, its chair, what it is) and a split.

Why this module: `dataset build` trains on sequences that come from different places (the project's
simulation, the CMU clips, a user's own fused sessions); one on-disk layout, written and read here,
lets every source be laid out the same way and read back with the same checks, so a user who fuses
their own captures only has to write this layout to train on them.

The layout of DIR:

- DIR/<name>/motion.npz: a body.motion Motion npz at 30 fps (DATASET_FPS, the networks' rate) in the
  chair frame (the scene frame IS the chair frame: origin on the floor under the seat centre, x the
  way a seated person faces, y left, z up, metres), plus two arrays beside the Motion's keys:
  ``hand_contacts`` (T, 2) bool, right then left hand, and ``hand_targets`` (T, 2, 3) float64
  chair-frame points, the contact each hand is in or goes to next (synth.labels' targets), NaN where
  a hand has none. A hand in contact always has a target: NaN is allowed only where that hand's
  contact is False.
- DIR/<name>/chair.ply: the chair's triangle mesh in the same chair frame, metres (ingest.chairs).
- DIR/<name>/meta.json: a JSON object with at least ``interaction`` (one of INTERACTION_TYPES, the
  COUCH supplementary's table 1) and whatever says where it came from (chair parameters, a seed, a
  source file).
- DIR/split.json: {"train": [names], "test": [names]}, disjoint, every name a sequence of DIR.

Sequence names are folder names: letters, digits, "_", "-" and "." (not first). Every file is
written atomically (a temporary name beside it, then a rename), so an interrupted write leaves the
old file or none; a missing or corrupt part is an InputError naming the file.
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from body.motion import Motion, load_motion
from core.errors import InputError, UsageError
from core.files import atomic_output, load_npz
from ingest.chairs import load_chair_triangles, save_chair_triangles

DATASET_FPS = 30.0  # the networks' rate (synth.layout.SERIES_FPS; ingest may not import synth)
FPS_TOLERANCE = 1e-6  # relative, per frame step
MOTION_FILE = "motion.npz"
CHAIR_FILE = "chair.ply"
META_FILE = "meta.json"
SPLIT_FILE = "split.json"
SPLITS = ("train", "test")
# The COUCH supplementary's table 1, as identifiers.
INTERACTION_TYPES = ("right_hand", "left_hand", "both_hands", "no_contact", "free_interaction", "locomotion")
HAND_COUNT = 2  # right, then left
EXTRA_KEYS = ("hand_contacts", "hand_targets")
NAME_PATTERN = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class DatasetSequence:
    """One sequence of the layout: its Motion (30 fps, chair frame), the hands' contacts and targets,
    the chair mesh (chair frame, metres) and its meta (a JSON object with ``interaction``)."""

    name: str
    motion: Motion
    hand_contacts: np.ndarray  # (T, 2) bool
    hand_targets: np.ndarray  # (T, 2, 3) chair frame, NaN: no target
    chair_vertices: np.ndarray  # (V, 3)
    chair_triangles: np.ndarray  # (F, 3)
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_name(self.name)
        if not isinstance(self.motion, Motion):
            raise UsageError(f"sequence {self.name}: the motion must be a body.motion.Motion")
        check_rate(self.motion, f"sequence {self.name}", UsageError)
        contacts, targets = check_hands(self.hand_contacts, self.hand_targets, self.motion.frame_count,
                                        f"sequence {self.name}", UsageError)
        check_meta(self.meta, f"sequence {self.name}", UsageError)
        object.__setattr__(self, "hand_contacts", contacts)
        object.__setattr__(self, "hand_targets", targets)
        object.__setattr__(self, "chair_vertices", np.asarray(self.chair_vertices, dtype=np.float64))
        object.__setattr__(self, "chair_triangles", np.asarray(self.chair_triangles, dtype=np.int64))

    @property
    def interaction(self) -> str:
        return str(self.meta["interaction"])


# ---- checks -----------------------------------------------------------------------------------------
def interaction_from_hands(hand_contacts: np.ndarray) -> str:
    """The table-1 type a seated sequence's (T, 2) hand contacts (right, left) make: both_hands,
    right_hand, left_hand or no_contact (free_interaction and locomotion are what a source says)."""
    right, left = (bool(np.asarray(hand_contacts)[:, k].any()) for k in range(HAND_COUNT))
    return {(True, True): "both_hands", (True, False): "right_hand", (False, True): "left_hand",
            (False, False): "no_contact"}[(right, left)]


def check_name(name: str) -> str:
    """A sequence name that is a safe folder name (UsageError otherwise)."""
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise UsageError(f"sequence name {name!r} must be letters, digits, '_', '-' or '.' (not first)")
    return name


def check_rate(motion: Motion, where: str, error: type[Exception]) -> None:
    """The layout's motions are at DATASET_FPS: every frame step 1/30 s (to FPS_TOLERANCE)."""
    steps = np.diff(motion.time)
    if motion.frame_count < 2 or not np.all(np.abs(steps * DATASET_FPS - 1.0) <= FPS_TOLERANCE):
        raise error(f"{where}: the motion must be at {DATASET_FPS:g} fps with at least two frames "
                    f"(resample it first), not {motion.frame_count} frames at {motion.mocap_framerate:g} fps")


def check_hands(contacts, targets, frames: int, where: str, error: type[Exception]) -> tuple[np.ndarray, np.ndarray]:
    """hand_contacts (T, 2) bool and hand_targets (T, 2, 3) finite or NaN, NaN only where that hand
    has no contact (a contact's point is its target); returns clean copies or raises ``error``."""
    c = np.asarray(contacts)
    t = np.asarray(targets)
    if c.shape != (frames, HAND_COUNT) or c.dtype != bool:
        raise error(f"{where}: hand_contacts must be ({frames}, {HAND_COUNT}) bool, not {c.shape} {c.dtype}")
    if t.shape != (frames, HAND_COUNT, 3) or t.dtype.kind != "f":
        raise error(f"{where}: hand_targets must be ({frames}, {HAND_COUNT}, 3) floats, not {t.shape} {t.dtype}")
    t = t.astype(np.float64)
    if np.isinf(t).any():
        raise error(f"{where}: hand_targets of frame {int(np.argwhere(np.isinf(t))[0][0])} is infinite")
    partial = np.isnan(t).any(axis=-1) & ~np.isnan(t).all(axis=-1)
    if partial.any():
        f, h = np.argwhere(partial)[0]
        raise error(f"{where}: hand_targets of frame {int(f)}, hand {int(h)} is partly NaN (a point or NaN)")
    missing = np.isnan(t[..., 0]) & c
    if missing.any():
        f, h = np.argwhere(missing)[0]
        raise error(f"{where}: {('right', 'left')[int(h)]} hand is in contact at frame {int(f)} but has no "
                    "target (NaN); a contact's point is its target")
    return c.copy(), t


def check_meta(meta, where: str, error: type[Exception]) -> dict:
    """A JSON object with an ``interaction`` of INTERACTION_TYPES."""
    if not isinstance(meta, dict):
        raise error(f"{where}: the meta must be a JSON object, not {type(meta).__name__}")
    if meta.get("interaction") not in INTERACTION_TYPES:
        raise error(f"{where}: meta interaction {meta.get('interaction')!r} is not one of {', '.join(INTERACTION_TYPES)}")
    return meta


# ---- one sequence -----------------------------------------------------------------------------------
def _save_mesh_atomically(vertices: np.ndarray, triangles: np.ndarray, path: Path) -> None:
    """open3d writes to a path, not a handle: write a hidden temporary .ply beside it, then rename."""
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.partial{path.suffix}")
    try:
        save_chair_triangles(vertices, triangles, tmp)
        os.replace(tmp, path)
    except OSError as error:
        raise UsageError(f"cannot write {path}: {error}") from None
    finally:
        tmp.unlink(missing_ok=True)


def write_sequence(root: str | Path, sequence: DatasetSequence) -> Path:
    """Write ``sequence`` as ROOT/<name>/{motion.npz, chair.ply, meta.json}; returns the folder."""
    folder = Path(root) / sequence.name
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UsageError(f"cannot create {folder}: {error.strerror or error}") from None
    with atomic_output(folder / MOTION_FILE, "wb") as handle:
        np.savez(handle, **sequence.motion.to_arrays(), hand_contacts=sequence.hand_contacts,
                 hand_targets=sequence.hand_targets)
    _save_mesh_atomically(sequence.chair_vertices, sequence.chair_triangles, folder / CHAIR_FILE)
    with atomic_output(folder / META_FILE) as handle:
        json.dump(sequence.meta, handle, indent=2, sort_keys=True)
        handle.write("\n")
    return folder


def _read_json(path: Path, what: str):
    if not path.is_file():
        raise InputError(f"{path}: no such file (every {what} needs one)")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"{path}: not readable JSON ({error})") from None


def read_sequence(root: str | Path, name: str) -> DatasetSequence:
    """ROOT/<name> as a DatasetSequence; InputError naming the file for a missing or corrupt part."""
    folder = Path(root) / check_name(name)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such sequence folder")
    motion_path = folder / MOTION_FILE
    if not motion_path.is_file():
        raise InputError(f"{motion_path}: no such file (every sequence needs its Motion)")
    motion = load_motion(motion_path)
    check_rate(motion, str(motion_path), InputError)
    arrays = load_npz(motion_path, "sequence npz")
    missing = [k for k in EXTRA_KEYS if k not in arrays]
    if missing:
        raise InputError(f"{motion_path}: missing keys {', '.join(missing)}")
    contacts, targets = check_hands(arrays["hand_contacts"], arrays["hand_targets"], motion.frame_count,
                                    str(motion_path), InputError)
    vertices, triangles = load_chair_triangles(folder / CHAIR_FILE)
    meta_path = folder / META_FILE
    meta = check_meta(_read_json(meta_path, "sequence"), str(meta_path), InputError)
    return DatasetSequence(name, motion, contacts, targets, vertices, triangles, meta)


def list_sequences(root: str | Path) -> list[str]:
    """The sequence names of ROOT: its sub-folders (hidden ones left out), sorted."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such dataset folder")
    return sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")
                  and NAME_PATTERN.match(p.name))


# ---- the split ------------------------------------------------------------------------------------
def check_split(split, where: str, error: type[Exception] = InputError, *, exact_keys: bool = True,
                layout_names: bool = False) -> dict[str, list[str]]:
    """A split's {"train": [...], "test": [...]} checked: lists of strings, no name in both; with
    ``exact_keys`` no other key; with ``layout_names`` every name a valid sequence folder name
    (NAME_PATTERN) and none listed twice. ``error`` (naming ``where``) otherwise."""
    if not isinstance(split, dict) or not (set(split) == set(SPLITS) if exact_keys else set(SPLITS) <= set(split)):
        raise error(f"{where}: a split is an object with {'exactly ' if exact_keys else ''}the lists "
                    f"{' and '.join(SPLITS)}")
    out = {}
    for key in SPLITS:
        names = split[key]
        if not isinstance(names, list) or not all(
                isinstance(n, str) and (not layout_names or NAME_PATTERN.match(n)) for n in names):
            raise error(f"{where}: {key} must be a list of sequence names")
        if layout_names and len(set(names)) != len(names):
            raise error(f"{where}: {key} names a sequence twice")
        out[key] = list(names)
    both = sorted(set(out["train"]) & set(out["test"]))
    if both:
        raise error(f"{where}: {', '.join(both)} in both train and test")
    return out


def read_split_file(path: str | Path, *, exact_keys: bool = True) -> dict[str, list[str]] | None:
    """A split.json of another layout (check_split's lists of names, whatever they name), or None
    where there is no such file; InputError naming it when it is not readable JSON or no split."""
    path = Path(path)
    if not path.is_file():
        return None
    return check_split(_read_json(path, "split"), str(path), exact_keys=exact_keys)


def write_split(root: str | Path, train: list[str], test: list[str]) -> Path:
    """Write ROOT/split.json; every name must be a sequence folder of ROOT already."""
    root = Path(root)
    split = check_split({"train": list(train), "test": list(test)}, "split", UsageError, layout_names=True)
    absent = [n for n in split["train"] + split["test"] if not (root / n).is_dir()]
    if absent:
        raise UsageError(f"the split names {', '.join(absent)}, which {root} has no folder for")
    path = root / SPLIT_FILE
    with atomic_output(path) as handle:
        json.dump(split, handle, indent=2)
        handle.write("\n")
    return path


def read_split(root: str | Path) -> dict[str, list[str]]:
    """ROOT/split.json, checked: disjoint lists of sequences ROOT has."""
    root = Path(root)
    path = root / SPLIT_FILE
    split = check_split(_read_json(path, "dataset folder"), str(path), layout_names=True)
    absent = [n for n in split["train"] + split["test"] if not (root / n).is_dir()]
    if absent:
        raise InputError(f"{path}: names {', '.join(absent)}, which {root} has no sequence folder for")
    return split

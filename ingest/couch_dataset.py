"""The COUCH dataset in its published layout (BEHAVE's), read into one record per sequence.

Why: COUCH's captures (ECCV 2022) are published in the layout of the same lab's BEHAVE dataset;
reading it here, with every file checked, lets `dataset build --from couch:DIR` train on the real
captures (jobs.dataset_couch turns these records into the project's dataset sequences).

The layout of DIR (../shared/docs/couch.md "Published layout", and BEHAVE's README "Dataset
Structure", repository xiexh20/behave-dataset, README.md)::

    DIR/split.json                  optional: {"train": [sequence names], "test": [sequence names]}
    DIR/objects/...                 the chair templates (below)
    DIR/calibs/...                  Kinect calibrations (not read: the fits are in one camera's frame)
    DIR/<sequence>/ or DIR/sequences/<sequence>/
        info.json                   a JSON object; "cat" names the object, "gender" the body model
        t<sec>.<ms>/                one Kinect frame ("t0003.000" is 3.000 s)
            person/fit<NN>/person_fit.pkl       the SMPL(-H) fit (ingest.smpl_fits)
            <object>/fit<NN>/<object>_fit.pkl   the object's fit: "angle" (3,) axis-angle rad, "trans" (3,) m

What was found in BEHAVE's public code, and where (xiexh20/behave-dataset):
- The object fit of a frame: data/frame_data.py (objfit_param_file, get_objfit_params) reads
  ``<frame>/<name>/<run>/<name>_fit.pkl`` and takes its ``angle`` and ``trans``; <name> is the object
  name "converted" for the detector (data/seq_utils.py, SeqInfo.get_obj_name(convert=True)): every
  object whose info.json "cat" contains "chair" is filed under "chair", other objects under their
  "cat". Both folder names are tried here ("cat" first), per sequence. The final object run is
  fit01 (behave_demo.py's default), the person's fit02; the highest-numbered run found is read unless
  one is named (as ingest.smpl_fits does).
- How the pose places the template: tools/parse_obj_pose.py and the README ("Parse object pose
  parameters": "These parameters transform the *centered* canonical templates to the Kinect camera
  coordinate"): the simplified template mesh is centred on its vertex mean, then
  x = R(angle) (v - mean) + trans, with R from the rotation vector (scipy's from_rotvec). The full
  scan is centred by the simplified mesh's mean, so the simplified mesh is the one read here when
  both are there. ``centre="none"`` skips the centring for a release whose templates are not centred.
- The templates: BEHAVE ships ``objects/<name>/<name>_f<faces>.ply`` (simplified, what the fits
  register) beside ``objects/<name>/<name>.obj`` (the full scan); couch.md says ``objects/<name>.ply``.
  Tried in this order: objects/<name>.ply, objects/<name>.obj, objects/<name>/<name>_f*.ply (one),
  objects/<name>/<name>.ply, objects/<name>/<name>.obj. Metres (ingest.chairs checks the size).
- info.json: data/seq_utils.py (save_seq_info) writes "config", "intrinsic", "cat", "gender",
  "empty", "kinects", "beta"; only "cat" is needed here ("gender" is ingest.smpl_fits').
- split.json: BEHAVE's model code (bharat-b7/BEHAVE, utils/make_data_split.py) reads
  ``data['train']`` and ``data['test']``, lists of sequence names.
- The frame of the fits: data/kinect_transform.py (world2color_mesh) assumes the fits' world
  coordinates are the k1 colour camera's; a camera frame is x right, y down, z forward (Azure
  Kinect), but the camera is not level, so nothing here assumes a vertical: jobs.dataset_couch
  finds the floor from the fitted body.
- Nothing was found of a COUCH repository itself (the search corpus holds none), so the COUCH
  specifics above are BEHAVE's, as couch.md says they are the same.

A frame folder without the chosen object fit is an invalid chair pose (body.fits.ChairPoses valid
False); missing person fits are invalid frames of the KinectFits (ingest.smpl_fits). Every pickle is
read with body.smpl_model.restricted_load (a pickle naming any global beyond numpy arrays is refused
before anything in it runs). InputError naming the file or folder for: no sequence, an info.json
that is not a JSON object naming its "cat", a missing template mesh, a sequence without any person
or object fit, a corrupt pickle, a NaN or a wrong shape in a fit, a malformed split.json.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from body.fits import ChairPoses, KinectFits
from body.skeleton import axis_angle_to_matrix
from body.smpl_model import restricted_load
from core.errors import InputError, UsageError
from ingest.chairs import load_chair_triangles
from ingest.dataset_files import NAME_PATTERN, SPLIT_FILE, read_split_file
from ingest.smpl_fits import FIT_FOLDER, frame_time, load_fit_folder

SEQUENCES_DIR = "sequences"
OBJECTS_DIR = "objects"
INFO_FILE = "info.json"
OBJECT_KEY = "cat"  # info.json's object name
# BEHAVE files every chair's fits under its detector's class name "chair" (SeqInfo.get_obj_name(convert=True)).
CHAIR_FOLDER = "chair"
OBJECT_FIT_SUFFIX = "_fit.pkl"
NOT_SEQUENCES = (OBJECTS_DIR, "calibs")  # DIR's folders that are never sequences
CENTRES = ("mean", "none")


@dataclass(frozen=True)
class CouchSequence:
    """One sequence as published: the person's fits and the chair's per-frame poses, both in the fits'
    camera frame (metres), on the frame folders' clock.

    chair_poses map the centred template (``vertices``) into the camera frame: x = R v + t.
    vertices (V, 3) m: the template as the poses expect it (the file's vertices minus
    ``template_centre``); triangles (F, 3). fit_run / object_run: the fit<NN> runs read; object_folder:
    the frame sub-folder the object fits were under (info's "cat" or "chair").
    """

    name: str
    folder: Path
    info: dict
    object_name: str
    fits: KinectFits
    fit_run: str
    chair_poses: ChairPoses
    object_folder: str
    object_run: str
    mesh_path: Path
    vertices: np.ndarray
    triangles: np.ndarray
    template_centre: np.ndarray


# ---- the dataset folder --------------------------------------------------------------------------
def sequences_dir(root: str | Path) -> Path:
    """Where the sequence folders are: DIR/sequences when it exists (BEHAVE's layout), else DIR."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such COUCH dataset folder")
    nested = root / SEQUENCES_DIR
    return nested if nested.is_dir() else root


def _is_sequence(folder: Path) -> bool:
    if (folder / INFO_FILE).is_file():
        return True
    return any(p.is_dir() and frame_time(p.name) is not None for p in folder.iterdir())


def list_couch_sequences(root: str | Path) -> list[str]:
    """The sequence names of DIR (folders holding info.json or t<sec>.<ms> frame folders), sorted;
    InputError when there is none or a name is not a safe sequence name."""
    where = sequences_dir(root)
    names = sorted(p.name for p in where.iterdir() if p.is_dir() and not p.name.startswith(".")
                   and p.name not in NOT_SEQUENCES and _is_sequence(p))
    if not names:
        raise InputError(f"{where}: no COUCH sequence folders (each holds {INFO_FILE} and t<sec>.<ms> frame folders)")
    bad = [n for n in names if not NAME_PATTERN.match(n)]
    if bad:
        raise InputError(f"{where / bad[0]}: the sequence name {bad[0]!r} is not letters, digits, '_', '-' or '.'")
    return names


def read_couch_split(root: str | Path, names: list[str]) -> tuple[dict[str, list[str]] | None, list[str]]:
    """DIR/split.json restricted to ``names`` (the sequences present), and the names it lists that are
    absent (sorted); (None, []) when DIR has no split.json. InputError for a file that is not an
    object with the lists "train" and "test" of names, or a name in both."""
    lists = read_split_file(Path(root) / SPLIT_FILE, exact_keys=False)
    if lists is None:
        return None, []
    present = set(names)
    split = {k: sorted(set(v) & present) for k, v in lists.items()}
    absent = sorted((set(lists["train"]) | set(lists["test"])) - present)
    return split, absent


# ---- one sequence --------------------------------------------------------------------------------
def read_info(folder: Path) -> tuple[dict, str]:
    """(info.json as a dict, its object name)."""
    path = folder / INFO_FILE
    if not path.is_file():
        raise InputError(f"{path}: no such file (every COUCH sequence has one, naming its object as {OBJECT_KEY!r})")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"{path}: not readable JSON ({error})") from None
    if not isinstance(info, dict):
        raise InputError(f"{path}: not a JSON object")
    name = info.get(OBJECT_KEY)
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise InputError(f"{path}: {OBJECT_KEY!r} must name the object (letters, digits, '_', '-'), not {name!r}")
    return info, name


def find_object_mesh(objects: Path, name: str) -> Path:
    """The template mesh of object ``name`` under ``objects`` (module docstring's order)."""
    for path in (objects / f"{name}.ply", objects / f"{name}.obj"):
        if path.is_file():
            return path
    folder = objects / name
    simplified = sorted(folder.glob(f"{name}_f*.ply")) if folder.is_dir() else []
    if len(simplified) > 1:
        raise InputError(f"{folder}: several simplified meshes ({', '.join(p.name for p in simplified)}): "
                         "which one the fits register is not known")
    for path in simplified + [folder / f"{name}.ply", folder / f"{name}.obj"]:
        if path.is_file():
            return path
    raise InputError(f"{objects / f'{name}.ply'}: no such chair mesh (nor {name}.obj, {name}/{name}_f*.ply, "
                     f"{name}/{name}.ply or {name}/{name}.obj under {objects})")


def load_template(path: Path, centre: str = "mean") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices as the poses expect them, triangles, the centre subtracted) of a template mesh file."""
    if centre not in CENTRES:
        raise UsageError(f"centre must be one of {', '.join(CENTRES)}, not {centre!r}")
    vertices, triangles = load_chair_triangles(path)
    c = vertices.mean(axis=0) if centre == "mean" else np.zeros(3)
    return vertices - c, triangles, c


def _frames(folder: Path) -> list[tuple[float, Path]]:
    return sorted((t, d) for d in folder.iterdir() if d.is_dir() and (t := frame_time(d.name)) is not None)


def _run_number(name: str) -> int:
    return int(FIT_FOLDER.match(name).group(1))


def _object_vector(fit: dict, key: str, file: Path) -> np.ndarray:
    try:
        v = np.asarray(fit[key], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{file}: {key} is not numeric") from None
    if v.shape != (3,):
        raise InputError(f"{file}: {key} has {v.size} values, expected 3")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{file}: {key} has a non-finite value at index {int(np.argmax(~np.isfinite(v)))}")
    return v


def read_object_fit(file: Path) -> tuple[np.ndarray, np.ndarray]:
    """(rotation vector (3,) rad, translation (3,) m) of one ``<object>_fit.pkl`` (restricted unpickler)."""
    fit = restricted_load(file)
    if not isinstance(fit, dict):
        raise InputError(f"{file}: the pickle holds a {type(fit).__name__}, not a dict of angle and trans")
    missing = [k for k in ("angle", "trans") if k not in fit]
    if missing:
        raise InputError(f"{file}: the object fit has no {', '.join(missing)}")
    return _object_vector(fit, "angle", file), _object_vector(fit, "trans", file)


def read_object_fits(folder: Path, object_name: str, run: str | None = None) -> tuple[ChairPoses, str, str]:
    """The object's per-frame poses of a sequence folder: (ChairPoses on the frame folders' times,
    the frame sub-folder they were under, the run read). Frames without the fit are invalid."""
    frames = _frames(folder)
    if not frames:
        raise InputError(f"{folder}: no frame folders named t<sec>.<ms> (e.g. t0003.000)")
    if run is not None and not FIT_FOLDER.match(run):
        raise UsageError(f"object fit {run!r} is not a fit<NN> folder name")
    candidates = [object_name] + ([CHAIR_FOLDER] if object_name != CHAIR_FOLDER else [])
    for sub in candidates:
        runs = {d.name for _, f in frames if (f / sub).is_dir() for d in (f / sub).iterdir()
                if d.is_dir() and FIT_FOLDER.match(d.name) and (d / f"{sub}{OBJECT_FIT_SUFFIX}").is_file()}
        if not runs or (run is not None and run not in runs):
            continue
        chosen = run if run is not None else max(runs, key=_run_number)
        f = len(frames)
        rotvec, translation, valid = np.zeros((f, 3)), np.zeros((f, 3)), np.zeros(f, bool)
        for i, (_, frame) in enumerate(frames):
            file = frame / sub / chosen / f"{sub}{OBJECT_FIT_SUFFIX}"
            if file.is_file():
                rotvec[i], translation[i] = read_object_fit(file)
                valid[i] = True
        rotation = axis_angle_to_matrix(rotvec)  # invalid frames: the zero vector, the identity
        return ChairPoses(np.array([t for t, _ in frames]), rotation, translation, valid), sub, chosen
    wanted = " or ".join(f"{s}/{run or 'fit<NN>'}/{s}{OBJECT_FIT_SUFFIX}" for s in candidates)
    raise InputError(f"{folder}: no frame has the object's fit ({wanted})")


def _fit_run(fits: KinectFits) -> str:
    """The person run ingest.smpl_fits read: the folder of any valid frame's file."""
    return Path(next(s for s in fits.source if s)).parent.name


def read_couch_sequence(root: str | Path, name: str, *, fit: str | None = None, object_fit: str | None = None,
                        centre: str = "mean") -> CouchSequence:
    """DIR's sequence ``name`` (module docstring); ``fit`` / ``object_fit`` name the person's and the
    object's run (default: the highest-numbered found), ``centre`` the template's centring."""
    root = Path(root)
    folder = sequences_dir(root) / name
    if not folder.is_dir():
        raise InputError(f"{folder}: no such sequence folder")
    info, object_name = read_info(folder)
    mesh_path = find_object_mesh(root / OBJECTS_DIR, object_name)
    vertices, triangles, c = load_template(mesh_path, centre)
    fits = load_fit_folder(folder, fit=fit)
    poses, sub, run = read_object_fits(folder, object_name, object_fit)
    return CouchSequence(name=name, folder=folder, info=info, object_name=object_name, fits=fits,
                         fit_run=_fit_run(fits), chair_poses=poses, object_folder=sub, object_run=run,
                         mesh_path=mesh_path, vertices=vertices, triangles=triangles, template_centre=c)

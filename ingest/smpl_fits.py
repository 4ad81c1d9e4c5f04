"""SMPL fit sequences of the Kinect capture (COUCH / BEHAVE), in their folder layout or a flat npz.

Folder layout (BEHAVE's, which COUCH follows)::

    <seq>/info.json                          optional; its "gender" names the body model
    <seq>/t<sec>.<ms>/person/fit<NN>/person_fit.pkl

One frame folder per Kinect frame, named by its time: ``t0003.033`` is 3.033 s. ``fit<NN>`` are the
fitting runs of that frame (BEHAVE ships fit01 and the refined fit02); one run is read for the whole
sequence, by default the highest-numbered one found. ``person_fit.pkl`` is a pickled dict with
``pose`` (72 SMPL or 156 SMPL+H axis-angle), ``betas`` (B,) and ``trans`` (3,) m (other keys, such as
BEHAVE's ``score``, are ignored). It is read with body.smpl_model's restricted unpickler: a pickle
that names any global beyond numpy arrays is refused before anything in it runs.

A frame folder without the chosen fit, and a time missing from the sequence's regular frame grid,
become invalid frames (valid False, source ""); their values hold the nearest valid frame's so that
every array stays finite.

Flat npz (no pickles, ``allow_pickle=False``): poses (T, 72 | 156), trans (T, 3), betas (B,) or
(T, B), time (T,) s, optional valid (T,) bool, optional gender (0-d string). BEHAVE's
``smpl_fit_all.npz`` spelling is accepted too: frame_times (T,) strings like "t0003.033" for time.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from body.fits import KinectFits
from body.motion import GENDERS, SMPL_POSE_DIM, SMPLH_POSE_DIM
from body.smpl_model import restricted_load
from core.errors import InputError, UsageError
from core.files import atomic_output, finite_floats, load_npz

FRAME_FOLDER = re.compile(r"^t(\d+)\.(\d{3})$")  # t<seconds>.<milliseconds>, BEHAVE's frame names
FIT_FOLDER = re.compile(r"^fit(\d+)$")
PERSON_DIR = "person"
FIT_FILES = ("person_fit.pkl",)  # BEHAVE's name of the per-frame SMPL fit
MAX_BETAS = 300  # SMPL-X ships 300 shape components, the most of any SMPL-family model
# A gap in the frame times longer than this many nominal steps holds missing frames.
GAP_STEPS = 1.5


# ---- reading ------------------------------------------------------------------------------------
def load_fits(path: str | Path, *, fit: str | None = None) -> KinectFits:
    """A sequence folder or a flat .npz; ``fit`` picks the run ("fit02") in a folder."""
    path = Path(path)
    if path.is_dir():
        return load_fit_folder(path, fit=fit)
    if fit is not None:
        raise UsageError(f"{path}: fit={fit!r} applies to a sequence folder, not a file")
    if path.suffix == ".npz":
        return load_fit_npz(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    raise UsageError(f"{path}: SMPL fits are a sequence folder or an .npz")


def frame_time(name: str) -> float | None:
    """Seconds of a frame folder name ("t0003.033" -> 3.033), None for other names."""
    m = FRAME_FOLDER.match(name)
    return None if m is None else int(m.group(1)) + int(m.group(2)) / 1000.0


def load_fit_folder(path: str | Path, *, fit: str | None = None) -> KinectFits:
    path = Path(path)
    frames = sorted((t, d) for d in path.iterdir() if d.is_dir() and (t := frame_time(d.name)) is not None)
    if not frames:
        raise InputError(f"{path}: no frame folders named t<sec>.<ms> (e.g. t0003.033)")
    if fit is None:
        runs = {d.name for _, f in frames if (f / PERSON_DIR).is_dir()
                for d in (f / PERSON_DIR).iterdir() if FIT_FOLDER.match(d.name)}
        if not runs:
            raise InputError(f"{path}: no frame has a {PERSON_DIR}/fit<NN> folder")
        fit = max(runs, key=lambda n: int(FIT_FOLDER.match(n).group(1)))
    elif not FIT_FOLDER.match(fit):
        raise UsageError(f"fit {fit!r} is not a fit<NN> folder name")
    times, records = [], []
    for t, folder in frames:
        times.append(t)
        file = next((folder / PERSON_DIR / fit / n for n in FIT_FILES if (folder / PERSON_DIR / fit / n).is_file()), None)
        records.append(None if file is None else read_fit_file(file))
    present = [r for r in records if r is not None]
    if not present:
        raise InputError(f"{path}: no frame has {PERSON_DIR}/{fit}/{' or '.join(FIT_FILES)}")
    _same_layout(present)
    return _assemble(np.array(times), records, _gender(path), str(path))


def read_fit_file(file: Path) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    fit = restricted_load(file)
    if not isinstance(fit, dict):
        raise InputError(f"{file}: the pickle holds a {type(fit).__name__}, not a dict of pose, betas, trans")
    missing = [k for k in ("pose", "betas", "trans") if k not in fit]
    if missing:
        raise InputError(f"{file}: the fit has no {', '.join(missing)}")
    pose = _vector(fit["pose"], file, "pose")
    if pose.shape[0] not in (SMPL_POSE_DIM, SMPLH_POSE_DIM):
        raise InputError(f"{file}: pose has {pose.shape[0]} values, expected {SMPL_POSE_DIM} or {SMPLH_POSE_DIM}")
    trans = _vector(fit["trans"], file, "trans")
    if trans.shape != (3,):
        raise InputError(f"{file}: trans has {trans.shape[0]} values, expected 3")
    betas = _vector(fit["betas"], file, "betas")
    if not 1 <= betas.shape[0] <= MAX_BETAS:
        raise InputError(f"{file}: betas has {betas.shape[0]} values, expected 1..{MAX_BETAS}")
    return str(file), pose, trans, betas


def _vector(value, file: Path, key: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{file}: {key} is not numeric") from None
    if a.ndim == 2 and a.shape[0] == 1:  # some fitters keep a batch axis of one
        a = a[0]
    if a.ndim != 1:
        raise InputError(f"{file}: {key} has shape {a.shape}, expected a vector")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{file}: {key} has a non-finite value at index {int(np.argmax(~np.isfinite(a)))}")
    return a


def _same_layout(records: list) -> None:
    first = records[0]
    for r in records[1:]:
        if r[1].shape != first[1].shape or r[3].shape != first[3].shape:
            raise InputError(f"{r[0]}: pose/betas sizes {r[1].shape[0]}/{r[3].shape[0]} differ from "
                             f"{first[0]}'s {first[1].shape[0]}/{first[3].shape[0]}")


def _gender(path: Path) -> str:
    info = path / "info.json"
    if not info.is_file():
        return "neutral"
    try:
        gender = json.loads(info.read_text(encoding="utf-8")).get("gender", "neutral")
    except (OSError, ValueError, AttributeError) as exc:
        raise InputError(f"{info}: not a readable JSON object ({exc})") from None
    if gender not in GENDERS:
        raise InputError(f"{info}: gender {gender!r} is not one of {', '.join(GENDERS)}")
    return gender


def _assemble(times: np.ndarray, records: list, gender: str, origin: str) -> KinectFits:
    """Stack per-frame records (None = missing) on the regular grid, filling gaps with invalid frames."""
    times, records = _fill_gaps(times, records)
    valid = np.array([r is not None for r in records])
    present = np.flatnonzero(valid)
    # each frame takes its own record, a missing one the nearest valid frame's (values only)
    nearest = present[np.clip(np.searchsorted(present, np.arange(len(records))), 0, len(present) - 1)]
    before = present[np.clip(np.searchsorted(present, np.arange(len(records))) - 1, 0, len(present) - 1)]
    pick = np.where(np.abs(times[before] - times) < np.abs(times[nearest] - times), before, nearest)
    src = [records[i] for i in pick]
    return KinectFits(time=times, poses=np.stack([r[1] for r in src]), trans=np.stack([r[2] for r in src]),
                      betas=np.stack([r[3] for r in src]), valid=valid,
                      source=tuple(r[0] if r is not None else "" for r in records), gender=gender, origin=origin)


def _fill_gaps(times: np.ndarray, records: list) -> tuple[np.ndarray, list]:
    if times.shape[0] < 3:
        return times, records
    step = float(np.median(np.diff(times)))
    out_t, out_r = [times[0]], [records[0]]
    for t, r in zip(times[1:], records[1:]):
        prev = out_t[-1]
        missing = int(round((t - prev) / step)) - 1 if t - prev > GAP_STEPS * step else 0
        for k in range(1, missing + 1):  # evenly between the two frames that are there
            out_t.append(prev + k * (t - prev) / (missing + 1))
            out_r.append(None)
        out_t.append(t)
        out_r.append(r)
    return np.array(out_t), out_r


def load_fit_npz(path: str | Path) -> KinectFits:
    path = Path(path)
    arrays = load_npz(path, "fit npz")

    def fail(msg: str):
        raise InputError(f"{path}: {msg}")

    def floats(key: str) -> np.ndarray:
        return finite_floats(arrays, key, str(path))

    missing = [k for k in ("poses", "trans", "betas") if k not in arrays]
    if "time" not in arrays and "frame_times" not in arrays:
        missing.append("time")
    if missing:
        fail(f"missing keys {', '.join(missing)}")
    poses = floats("poses")
    if poses.ndim != 2 or poses.shape[1] not in (SMPL_POSE_DIM, SMPLH_POSE_DIM) or poses.shape[0] == 0:
        fail(f"key 'poses' has shape {poses.shape}, expected (T, {SMPL_POSE_DIM}) or (T, {SMPLH_POSE_DIM})")
    t = poses.shape[0]
    trans = floats("trans")
    if trans.shape != (t, 3):
        fail(f"key 'trans' has shape {trans.shape}, expected {(t, 3)}")
    betas = floats("betas")
    if betas.ndim == 1:
        betas = np.broadcast_to(betas, (t, betas.shape[0])).copy()
    if betas.ndim != 2 or betas.shape[0] != t or not 1 <= betas.shape[1] <= MAX_BETAS:
        fail(f"key 'betas' has shape {betas.shape}, expected (B,) or ({t}, B)")
    if "time" in arrays:
        time = floats("time")
    else:
        names = np.asarray(arrays["frame_times"]).astype(str).reshape(-1)
        parsed = [frame_time(n) for n in names]
        if None in parsed:
            fail(f"key 'frame_times' entry {names[parsed.index(None)]!r} is not t<sec>.<ms>")
        time = np.array(parsed, dtype=np.float64)
    if time.shape != (t,):
        fail(f"the frame times have shape {time.shape}, expected {(t,)}")
    if t > 1 and not np.all(np.diff(time) > 0):
        fail(f"the frame times do not increase at frame {int(np.argmax(np.diff(time) <= 0)) + 1}")
    valid = np.ones(t, bool)
    if "valid" in arrays:
        v = np.asarray(arrays["valid"])
        if v.shape != (t,) or v.dtype.kind not in "biu":
            fail(f"key 'valid' has shape {v.shape} and dtype {v.dtype}, expected ({t},) bool")
        valid = v.astype(bool)
    gender = "neutral"
    if "gender" in arrays:
        g = np.asarray(arrays["gender"])
        if g.shape != () or g.dtype.kind not in "US" or str(g) not in GENDERS:
            fail(f"key 'gender' must be one of {', '.join(GENDERS)}")
        gender = str(g)
    source = tuple(f"{path}#{i}" if ok else "" for i, ok in enumerate(valid))
    return KinectFits(time=time, poses=poses, trans=trans, betas=betas, valid=valid, source=source,
                      gender=gender, origin=str(path))


def save_fit_npz(fits: KinectFits, path: str | Path) -> None:
    """Write ``fits`` as the flat npz that ``load_fit_npz`` reads (atomically: a temporary file, then a
    rename). Invalid frames keep their values, marked by ``valid``."""
    with atomic_output(path, "wb") as handle:
        np.savez(handle, poses=fits.poses, trans=fits.trans, betas=fits.betas, time=fits.time, valid=fits.valid,
                 gender=np.array(fits.gender))

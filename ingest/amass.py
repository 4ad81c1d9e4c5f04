"""AMASS npz files (SMPL, SMPL+H and the body part of SMPL-X) as a Motion on the SMPL skeleton.

AMASS ships one npz per sequence (no pickles needed for the arrays it holds):
- SMPL+H releases: ``poses`` (T, 156) axis-angle = root 3 + body 63 (joints 1..21) + hands 90,
  ``trans`` (T, 3) m, ``betas`` (16,), ``gender``, ``mocap_framerate`` (Hz), ``dmpls`` (ignored).
- SMPL-X releases: ``poses`` (T, 165) = root 3 + body 63 + jaw 3 + eyes 6 + hands 90, and the same
  split into ``root_orient`` (T, 3), ``pose_body`` (T, 63), ``pose_jaw``, ``pose_eye``,
  ``pose_hand`` (T, 90); ``mocap_frame_rate`` (note the spelling), ``surface_model_type`` "smplx".
- SMPL-style files: ``poses`` (T, 72).
``poses`` is read when present; otherwise root_orient + pose_body (+ pose_hand) are joined.

Layouts (the joint orders of SMPL-X, vchoutas/smplx joint_names.py, and of SMPL+H): SMPL-X joints
0..21 are SMPL's body joints with SMPL's parents; then jaw (22), left and right eye (23, 24), then 15
joints per hand, left first, each hand index1-3, middle1-3, pinky1-3, ring1-3, thumb1-3: the finger
order of SMPL+H (body/motion.py). So SMPL-X -> our SMPL+H layout is poses[:, :66] followed by
poses[:, 75:165] (the jaw and eyes dropped); SMPL+H is taken as it is; SMPL (72) too. The finger
rotations are carried over as stored, relative to each model's own zero hand pose (AMASS's SMPL+H
and SMPL-X hands are flat at zero; a model whose zero is MANO's mean hand would differ there).

Frames: poses are AMASS's (the root rotation maps SMPL's Y-up body into the Z-up world), exactly
the Motion's convention, so nothing is rotated. Time = frame index / frame rate. Joints come from
forward kinematics on the skeleton the caller chooses (ingest.motion_files: default a 1.75 m body, or
``smpl:PATH`` for the subject's own model with the file's betas; with a model file, pelvis =
trans + J0 as in SMPL, so AMASS's own joints are reproduced).

Foot contacts: an AMASS-style npz may carry ``foot_contacts`` (T, 4) (0/1 or bool, in
core.conventions.FOOT_CONTACTS order: left heel, left toe, right heel, right toe), as the Motion npz
and some cleaned datasets do; they are kept (contact_source "amass npz"). Without them the Motion's
contacts are unknown (contact_source ""), and consumers detect them.

Errors name the file and the key: a missing key, a wrong shape, a NaN (with its frame), a key that
holds Python objects (``numpy.load`` would need ``allow_pickle=True``: refused, nothing is unpickled).
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from body.motion import GENDERS, SMPL_POSE_DIM, SMPLH_POSE_DIM, Motion, smplh_to_smpl
from body.skeleton import Skeleton, forward_kinematics, skeleton_from_height
from core.conventions import FOOT_CONTACTS
from core.errors import InputError
from core.files import finite_floats

SMPLX_POSE_DIM = 165
BODY_DIM = 66  # root + 21 body joints, the part all three models share
SMPLX_HANDS = slice(75, 165)  # after root, body, jaw (3) and eyes (6)
HAND_DIM = 90
FRAME_RATE_KEYS = ("mocap_framerate", "mocap_frame_rate")  # SMPL+H releases, SMPL-X releases
SEPARATE_KEYS = ("root_orient", "pose_body")
MODEL_OF_WIDTH = {SMPL_POSE_DIM: "smpl", SMPLH_POSE_DIM: "smplh", SMPLX_POSE_DIM: "smplx"}
# surface_model_type values AMASS writes, and the pose widths each allows
MODEL_TYPES = {"smpl": (SMPL_POSE_DIM,), "smplh": (SMPLH_POSE_DIM,), "smplx": (SMPLX_POSE_DIM,)}
MAX_BETAS = 300  # SMPL-X ships 300 shape components, the most of any SMPL-family model


@dataclass(frozen=True)
class AmassSequence:
    """An AMASS sequence in our layouts: poses (T, 72) SMPL or (T, 156) SMPL+H axis-angle rad,
    trans (T, 3) m, betas (B,), gender, frame_rate Hz, model ("smpl", "smplh", "smplx")."""

    path: Path
    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    gender: str
    frame_rate: float
    model: str
    foot_contacts: np.ndarray | None = None  # (T, 4) bool, when the file carries them

    @property
    def frame_count(self) -> int:
        return int(self.poses.shape[0])

    def to_motion(self, skeleton: Skeleton | None = None) -> Motion:
        """The sequence as a Motion, joints by FK on ``skeleton`` (default: a 1.75 m body)."""
        skeleton = skeleton or skeleton_from_height(1.75)
        body = self.poses if self.poses.shape[1] == SMPL_POSE_DIM else smplh_to_smpl(self.poses)
        joints = forward_kinematics(skeleton, body, self.trans).positions
        return Motion(poses=self.poses, trans=self.trans, joints=np.array(joints),
                      time=np.arange(self.frame_count) / self.frame_rate, betas=self.betas, gender=self.gender,
                      mocap_framerate=self.frame_rate, source=f"amass:{self.path} ({self.model})",
                      foot_contacts=self.foot_contacts,
                      contact_source="amass npz" if self.foot_contacts is not None else "")


def npz_keys(path: str | Path) -> tuple[str, ...]:
    """The keys of an npz without loading its arrays; InputError naming the file if it is no npz."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            return tuple(npz.files)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(f"{path}: not a readable npz ({exc})") from None


def is_amass(keys) -> bool:
    """Whether npz keys look like AMASS's: poses or root_orient + pose_body, and a frame rate."""
    keys = set(keys)
    return ("poses" in keys or set(SEPARATE_KEYS) <= keys) and bool(keys & set(FRAME_RATE_KEYS))


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every array, pickles refused key by key so that the error names the key."""
    out = {}
    try:
        with np.load(path, allow_pickle=False) as npz:
            for key in npz.files:
                try:
                    out[key] = npz[key]
                except ValueError as exc:
                    if "allow_pickle" in str(exc) or "Object arrays" in str(exc):
                        raise InputError(f"{path}: key {key!r} holds Python objects (it would need "
                                         "allow_pickle=True); refused, nothing was unpickled") from None
                    raise InputError(f"{path}: key {key!r} is unreadable ({exc})") from None
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(f"{path}: not a readable npz ({exc})") from None
    return out


def _text(arrays: dict, key: str, path: Path, default: str) -> str:
    if key not in arrays:
        return default
    a = np.asarray(arrays[key])
    if a.size != 1 or a.dtype.kind not in "US":
        raise InputError(f"{path}: key {key!r} must be one string, not {a.dtype} of shape {a.shape}")
    value = a.reshape(()).item()
    return (value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)).strip().lower()


def _frames(arrays: dict, key: str, path: Path, width: int, t: int | None) -> np.ndarray:
    a = finite_floats(arrays, key, str(path))
    if a.ndim != 2 or a.shape[1] != width or (t is not None and a.shape[0] != t):
        expected = f"({t if t is not None else 'T'}, {width})"
        raise InputError(f"{path}: key {key!r} has shape {a.shape}, expected {expected}")
    return a


def _poses(arrays: dict, path: Path) -> tuple[np.ndarray, str]:
    """(poses in our layout, model) from ``poses`` or the separate SMPL-X keys."""
    if "poses" in arrays:
        poses = finite_floats(arrays, "poses", str(path))
        if poses.ndim != 2 or poses.shape[1] not in MODEL_OF_WIDTH:
            raise InputError(f"{path}: key 'poses' has shape {poses.shape}, expected (T, 72) SMPL, "
                             "(T, 156) SMPL+H or (T, 165) SMPL-X")
        model = MODEL_OF_WIDTH[poses.shape[1]]
        if model == "smplx":
            poses = np.concatenate([poses[:, :BODY_DIM], poses[:, SMPLX_HANDS]], axis=1)
        return poses, model
    missing = [k for k in SEPARATE_KEYS if k not in arrays]
    if missing:
        raise InputError(f"{path}: no key 'poses' and no {', '.join(missing)}: no body pose in this npz")
    root = _frames(arrays, "root_orient", path, 3, None)
    t = root.shape[0]
    body = _frames(arrays, "pose_body", path, BODY_DIM - 3, t)
    if "pose_hand" in arrays:
        hands = _frames(arrays, "pose_hand", path, HAND_DIM, t)
        return np.concatenate([root, body, hands], axis=1), "smplx"
    # no hands: SMPL's layout with its two hand joints at rest
    return np.concatenate([root, body, np.zeros((t, SMPL_POSE_DIM - BODY_DIM))], axis=1), "smplx"


def load_amass(path: str | Path) -> AmassSequence:
    """Read an AMASS npz (module docstring); InputError naming the file and key for bad content."""
    path = Path(path)
    arrays = _read_arrays(path)
    poses, model = _poses(arrays, path)
    t = poses.shape[0]
    if t == 0:
        raise InputError(f"{path}: the sequence has no frames")
    stated = _text(arrays, "surface_model_type", path, "")
    if stated in MODEL_TYPES and "poses" in arrays and np.shape(arrays["poses"])[1] not in MODEL_TYPES[stated]:
        raise InputError(f"{path}: key 'surface_model_type' says {stated!r} but 'poses' has "
                         f"{np.shape(arrays['poses'])[1]} values per frame")
    if "trans" not in arrays:
        raise InputError(f"{path}: missing key 'trans'")
    trans = finite_floats(arrays, "trans", str(path))
    if trans.shape != (t, 3):
        raise InputError(f"{path}: key 'trans' has shape {trans.shape}, expected ({t}, 3)")
    betas = np.zeros(16)
    if "betas" in arrays:
        betas = finite_floats(arrays, "betas", str(path))
        if betas.ndim == 2 and betas.shape[0] == 1:
            betas = betas[0]
        if betas.ndim != 1 or not 1 <= betas.shape[0] <= MAX_BETAS:
            raise InputError(f"{path}: key 'betas' has shape {betas.shape}, expected (B,) with B <= {MAX_BETAS}")
    rate_key = next((k for k in FRAME_RATE_KEYS if k in arrays), None)
    if rate_key is None:
        raise InputError(f"{path}: no frame rate (key {' or '.join(FRAME_RATE_KEYS)})")
    rate = finite_floats(arrays, rate_key, str(path))
    if rate.size != 1 or float(rate.reshape(())) <= 0:
        raise InputError(f"{path}: key {rate_key!r} must be one positive number of Hz, not {rate.tolist()}")
    gender = _text(arrays, "gender", path, "neutral")
    if gender not in GENDERS:
        raise InputError(f"{path}: key 'gender' is {gender!r}, not one of {', '.join(GENDERS)}")
    contacts = None
    if "foot_contacts" in arrays:
        c = np.asarray(arrays["foot_contacts"])
        if c.shape != (t, len(FOOT_CONTACTS)) or c.dtype.kind not in "biuf" or not np.all(np.isin(c, (0, 1))):
            raise InputError(f"{path}: key 'foot_contacts' must be ({t}, {len(FOOT_CONTACTS)}) flags of 0 or 1 "
                             f"({', '.join(FOOT_CONTACTS)}), not {c.dtype} of shape {c.shape}")
        contacts = c.astype(bool)
    return AmassSequence(path, poses, trans, betas, gender, float(rate.reshape(())), model, contacts)

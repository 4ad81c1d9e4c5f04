"""The Motion type: one body sequence on the SMPL skeleton, and its npz file (design.md, "The
interchange file: a Motion npz").

On disk the npz carries AMASS's keys, so AMASS loaders read it: poses (T, 72) SMPL or (T, 156)
SMPL+H axis-angle in SMPL's body frame (root rotation into the Z-up world, see body/skeleton.py),
trans (T, 3) m, betas (B,), gender (a 0-d string), mocap_framerate (0-d float, Hz). Our keys:
joints (T, 24, 3) world positions m, foot_contacts (T, 4) bool in core.conventions.FOOT_CONTACTS
order, time (T,) s, valid (T,) bool, source (0-d string), provenance (T,) int8 codes into
provenance_names (strings: how each frame came to be, e.g. measured / interpolated / synthesized),
contact_source (0-d string: where foot_contacts come from, "" when nothing is known about contact),
motion_format (a version string). Every array is plain numeric or unicode, so
``numpy.load(path, allow_pickle=False)`` opens the file.

Pose layouts: SMPL 72 = 24 joints x 3. SMPL+H 156 = 52 joints x 3: the 22 body joints SMPL also
has, then 15 left-hand and 15 right-hand finger joints (per hand: index1-3, middle1-3, pinky1-3,
ring1-3, thumb1-3). SMPL's hand joints 22/23 (left_hand, right_hand) rotate the whole hand about
the knuckles; SMPL+H has no such joint. SMPL -> SMPL+H puts the hand rotation onto the five finger
roots (composed with any given finger pose); SMPL+H -> SMPL takes the middle finger root (middle1)
as the hand rotation. SMPL -> SMPL+H -> SMPL is exact; SMPL+H -> SMPL drops the other finger
articulation.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from body.sampling import sample_cubic, sample_linear, sample_nearest, sample_quaternions, sampling
from core.conventions import FOOT_CONTACTS
from core.errors import InputError, UsageError
from core.files import atomic_output, finite_floats, load_npz
from core.rotations import quat_from_axis_angle, quat_multiply, quat_to_axis_angle

MOTION_FORMAT = "couch-mocap motion 1"
SMPL_POSE_DIM = 72
SMPLH_POSE_DIM = 156
BODY_JOINTS = 22
HAND_JOINTS = 15  # SMPL+H finger joints per hand
FINGER_ROOTS = (0, 3, 6, 9, 12)  # index1, middle1, pinky1, ring1, thumb1 within a hand's 15
MIDDLE_ROOT = 3
SMPL_HAND_JOINTS = (22, 23)  # left_hand, right_hand in SMPL
DEFAULT_PROVENANCE = ("measured",)
REQUIRED_KEYS = ("poses", "trans", "betas", "gender", "mocap_framerate", "joints", "foot_contacts", "time", "valid")
GENDERS = ("neutral", "male", "female")


# ---- pose layouts -------------------------------------------------------------------------------
def smpl_to_smplh(poses: np.ndarray, hand_pose: np.ndarray | None = None) -> np.ndarray:
    """(T, 72) SMPL -> (T, 156) SMPL+H. hand_pose: (T, 90) finger rotations (left 45, right 45) or None."""
    poses = np.asarray(poses, dtype=np.float64)
    t = poses.shape[0]
    body = poses[:, : 3 * BODY_JOINTS]
    fingers = np.zeros((t, 2, HAND_JOINTS, 3)) if hand_pose is None else \
        np.asarray(hand_pose, dtype=np.float64).reshape(t, 2, HAND_JOINTS, 3).copy()
    hand = poses[:, 3 * BODY_JOINTS:].reshape(t, 2, 1, 3)
    roots = list(FINGER_ROOTS)
    # root_new = R_hand R_root: the hand's rotation carried by each finger that hangs off the wrist
    composed = quat_multiply(quat_from_axis_angle(hand), quat_from_axis_angle(fingers[:, :, roots]))
    fingers[:, :, roots] = quat_to_axis_angle(composed)
    return np.concatenate([body, fingers.reshape(t, 2 * 3 * HAND_JOINTS)], axis=1)


def smplh_to_smpl(poses: np.ndarray) -> np.ndarray:
    """(T, 156) SMPL+H -> (T, 72) SMPL: the hand joints take the middle finger roots' rotations."""
    poses = np.asarray(poses, dtype=np.float64)
    t = poses.shape[0]
    fingers = poses[:, 3 * BODY_JOINTS:].reshape(t, 2, HAND_JOINTS, 3)
    return np.concatenate([poses[:, : 3 * BODY_JOINTS], fingers[:, :, MIDDLE_ROOT].reshape(t, 6)], axis=1)


# ---- the Motion -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Motion:
    """T frames on the SMPL skeleton; arrays as in the module docstring (float64, bool, int8)."""

    poses: np.ndarray  # (T, 72) or (T, 156) axis-angle, rad
    trans: np.ndarray  # (T, 3) m
    joints: np.ndarray  # (T, 24, 3) m, world
    time: np.ndarray  # (T,) s, strictly increasing
    betas: np.ndarray = field(default_factory=lambda: np.zeros(16))
    gender: str = "neutral"
    mocap_framerate: float = 0.0  # Hz; 0: taken from ``time``
    foot_contacts: np.ndarray | None = None  # (T, 4) bool; None: no contact
    valid: np.ndarray | None = None  # (T,) bool; None: all valid
    source: str = ""
    provenance: np.ndarray | None = None  # (T,) int8 into provenance_names; None: all 0
    provenance_names: tuple[str, ...] = DEFAULT_PROVENANCE
    # Where foot_contacts come from ("mvnx", "amass npz", "detected", ...). "" means nothing is known:
    # the flags are placeholders (all False) that a consumer should detect instead of trusting. None:
    # "" when foot_contacts is None, else "given".
    contact_source: str | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.poses).shape[0] if np.ndim(self.poses) else 0
        values = {
            "poses": self.poses, "trans": self.trans, "joints": self.joints, "time": self.time,
            "betas": self.betas, "gender": self.gender, "mocap_framerate": self.mocap_framerate,
            "foot_contacts": np.zeros((t, len(FOOT_CONTACTS)), bool) if self.foot_contacts is None else self.foot_contacts,
            "valid": np.ones(t, bool) if self.valid is None else self.valid,
            "source": self.source,
            "provenance": np.zeros(t, np.int8) if self.provenance is None else self.provenance,
            "provenance_names": tuple(self.provenance_names),
            "contact_source": (("" if self.foot_contacts is None else "given") if self.contact_source is None
                               else self.contact_source),
        }
        clean = _validate(values, "Motion", UsageError)
        if clean["mocap_framerate"] == 0.0 and clean["time"].size > 1:
            clean["mocap_framerate"] = float(1.0 / np.median(np.diff(clean["time"])))
        # the arrays stay writable: scipy's Rotation refuses read-only buffers
        for name, value in clean.items():
            object.__setattr__(self, name, value)

    @property
    def frame_count(self) -> int:
        return int(self.poses.shape[0])

    @property
    def contacts_known(self) -> bool:
        """Whether foot_contacts say something (measured or given), rather than being placeholders."""
        return self.contact_source != ""

    @property
    def layout(self) -> str:
        return "smpl" if self.poses.shape[1] == SMPL_POSE_DIM else "smplh"

    @property
    def smpl_poses(self) -> np.ndarray:
        """(T, 72) SMPL layout, converted from SMPL+H where needed."""
        return self.poses if self.layout == "smpl" else smplh_to_smpl(self.poses)

    def with_layout(self, layout: str) -> "Motion":
        """The same motion with poses in the "smpl" (72) or "smplh" (156) layout."""
        if layout not in ("smpl", "smplh"):
            raise UsageError(f"pose layout {layout!r} is not smpl or smplh")
        if layout == self.layout:
            return self
        poses = smpl_to_smplh(self.poses) if layout == "smplh" else smplh_to_smpl(self.poses)
        return replace(self, poses=poses)

    def resample(self, fps: float) -> "Motion":
        """The motion on a uniform grid at ``fps`` from time[0] to time[-1] (``at_times``, linear
        positions)."""
        if not np.isfinite(fps) or fps <= 0:
            raise UsageError(f"fps must be positive, not {fps}")
        t = self.time
        count = int(np.floor((t[-1] - t[0]) * fps + 1e-9)) + 1
        new_t = t[0] + np.arange(count) / fps
        if len(t) == 1:
            return replace(self, time=new_t, mocap_framerate=float(fps))
        return self.at_times(new_t, fps=float(fps))

    def frames(self, index) -> "Motion":
        """Some of its frames as they are: ``index`` a slice or increasing frame indices; every
        per-frame array taken at them, everything else kept."""
        return replace(self, poses=self.poses[index], trans=self.trans[index], joints=self.joints[index],
                       time=self.time[index], foot_contacts=self.foot_contacts[index], valid=self.valid[index],
                       provenance=self.provenance[index])

    def at_times(self, times: np.ndarray, *, positions: str = "linear", fps: float | None = None) -> "Motion":
        """The motion at ``times`` (s, on its own clock; outside its span the end frames hold) by
        body.sampling: rotations by slerp, trans and joints "linear" or "cubic" (a C2 spline, for
        derivatives that are the motion's own), foot contacts, valid and provenance from the nearest
        frame. fps: the result's frame rate (default: from the median step of ``times``)."""
        if positions not in ("linear", "cubic"):
            raise UsageError(f"positions are sampled 'linear' or 'cubic', not {positions!r}")
        times = np.asarray(times, dtype=np.float64)
        s = sampling(self.time, times)
        joints_n = self.poses.shape[1] // 3
        q = quat_from_axis_angle(self.poses.reshape(-1, joints_n, 3))
        poses = quat_to_axis_angle(sample_quaternions(q, s)).reshape(times.size, -1)
        if positions == "cubic":
            trans = sample_cubic(self.time, self.trans, times, s)
            joints = sample_cubic(self.time, self.joints, times, s)
        else:
            trans, joints = sample_linear(self.trans, s), sample_linear(self.joints, s)
        if fps is None:
            fps = float(1.0 / np.median(np.diff(times))) if times.size > 1 else self.mocap_framerate
        return replace(self, poses=poses, trans=trans, joints=joints, time=times, mocap_framerate=float(fps),
                       foot_contacts=sample_nearest(self.foot_contacts, s), valid=sample_nearest(self.valid, s),
                       provenance=sample_nearest(self.provenance, s))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The npz's arrays, by key."""
        return {
            "poses": self.poses, "trans": self.trans, "betas": self.betas,
            "gender": np.array(self.gender), "mocap_framerate": np.array(self.mocap_framerate),
            "joints": self.joints, "foot_contacts": self.foot_contacts, "time": self.time,
            "valid": self.valid, "source": np.array(self.source), "provenance": self.provenance,
            "provenance_names": np.array(self.provenance_names, dtype=str),
            "contact_source": np.array(self.contact_source), "motion_format": np.array(MOTION_FORMAT),
        }


# ---- validation -----------------------------------------------------------------------------------
def _validate(values: dict, where: str, error: type[Exception]) -> dict:
    """Shapes, dtypes and finiteness of every field; returns normalised copies. Raises ``error``
    naming ``where``, the key and (for NaN/inf) the first bad frame."""

    def fail(msg: str):
        raise error(f"{where}: {msg}")

    def floats(key: str) -> np.ndarray:
        return finite_floats(values, key, where, error)

    poses = floats("poses")
    if poses.ndim != 2 or poses.shape[1] not in (SMPL_POSE_DIM, SMPLH_POSE_DIM):
        fail(f"key 'poses' has shape {poses.shape}, expected (T, {SMPL_POSE_DIM}) or (T, {SMPLH_POSE_DIM})")
    t = poses.shape[0]
    if t == 0:
        fail("the motion has no frames")
    out = {"poses": poses}
    for key, shape in (("trans", (t, 3)), ("joints", (t, 24, 3)), ("time", (t,))):
        a = floats(key)
        if a.shape != shape:
            fail(f"key {key!r} has shape {a.shape}, expected {shape}")
        out[key] = a
    if t > 1 and not np.all(np.diff(out["time"]) > 0):
        frame = int(np.argmax(np.diff(out["time"]) <= 0)) + 1
        fail(f"key 'time' does not increase at frame {frame}")
    betas = floats("betas")
    if betas.ndim != 1:
        fail(f"key 'betas' has shape {betas.shape}, expected (B,)")
    out["betas"] = betas
    rate = floats("mocap_framerate")
    if rate.shape != () or rate < 0:
        fail(f"key 'mocap_framerate' must be one non-negative number, not {rate}")
    out["mocap_framerate"] = float(rate)
    for key, shape in (("foot_contacts", (t, len(FOOT_CONTACTS))), ("valid", (t,))):
        a = np.asarray(values[key])
        if a.shape != shape or a.dtype.kind not in "biu":
            fail(f"key {key!r} has shape {a.shape} and dtype {a.dtype}, expected {shape} bool")
        out[key] = a.astype(bool)
    names = tuple(str(n) for n in np.asarray(values["provenance_names"], dtype=str).reshape(-1))
    if not names:
        fail("key 'provenance_names' is empty")
    prov = np.asarray(values["provenance"])
    if prov.shape != (t,) or prov.dtype.kind not in "iu" or (t and (prov.min() < 0 or prov.max() >= len(names))):
        fail(f"key 'provenance' must be (T,) integer codes below {len(names)}")
    out["provenance"] = prov.astype(np.int8)
    out["provenance_names"] = names
    for key in ("gender", "source", "contact_source"):
        a = np.asarray(values[key])
        if a.shape != () or a.dtype.kind not in "US":
            fail(f"key {key!r} must be one string")
        out[key] = str(a)
    if out["gender"] not in GENDERS:
        fail(f"gender {out['gender']!r} is not one of {', '.join(GENDERS)}")
    return out


# ---- the file -------------------------------------------------------------------------------------
def _legacy_contact_source(foot_contacts) -> str:
    """A file written before contact_source existed: flags that never change in any column were
    placeholders then (readers wrote zeros, or MVN UpperBody's constant 1), varying ones were given."""
    flags = np.asarray(foot_contacts)
    if flags.ndim == 2 and flags.shape[0] > 0 and np.all(flags == flags[:1]):
        return ""
    return "given"



def with_provenance_name(names, name: str) -> tuple[tuple[str, ...], int]:
    """(provenance names with ``name`` added at the end unless already there, its code): for frames of
    a new kind (synthesized, interpolated) joining a Motion."""
    names = tuple(names)
    if name not in names:
        names = (*names, name)
    return names, names.index(name)


def save_motion(motion: Motion, path: str | Path) -> None:
    """Write ``motion`` to ``path`` atomically (a temporary file beside it, then a rename)."""
    with atomic_output(path, "wb") as handle:
        np.savez(handle, **motion.to_arrays())


def load_motion(path: str | Path) -> Motion:
    """Read a Motion npz; InputError naming the file, the key and the frame for bad content."""
    path = Path(path)
    arrays = load_npz(path, "Motion npz")
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise InputError(f"{path}: missing keys {', '.join(missing)}")
    fmt = str(arrays.get("motion_format", MOTION_FORMAT))
    if fmt != MOTION_FORMAT:
        raise InputError(f"{path}: motion_format {fmt!r} is not {MOTION_FORMAT!r}")
    t = np.shape(arrays["poses"])[0] if np.ndim(arrays["poses"]) else 0
    values = {
        **{k: arrays[k] for k in REQUIRED_KEYS},
        "source": arrays.get("source", np.array("")),
        "provenance": arrays.get("provenance", np.zeros(t, np.int8)),
        "provenance_names": arrays.get("provenance_names", np.array(DEFAULT_PROVENANCE)),
        "contact_source": arrays.get("contact_source", np.array(_legacy_contact_source(arrays["foot_contacts"]))),
    }
    clean = _validate(values, str(path), InputError)
    return Motion(**clean)

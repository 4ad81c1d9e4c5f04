"""Unity MotionData clips (.asset), the format in which the COUCH and SAMP Unity projects store their
motion captures, read with UnityPy into a Motion on the clip's own skeleton.

The file (shared/data/formats/README.md) is a Unity serialised file holding one MotionData
MonoBehaviour and its modules. Everything is read through the type tree that editor-saved assets
embed (UnityPy's ``read_typetree``); the scripts themselves live in other files and are not needed.
MotionData holds ``Source.Bones`` (Index, Name: SMPL-X bone names, Parent by name), ``Frames``
(Index from 1, Timestamp s, ``World``: per bone a 4x4 matrix e00..e33, row-major, translation in
e03/e13/e23, metres), ``Framerate`` (Hz), ``Sequences`` (Start/End frame Indices, 1-based and
inclusive: the part of the clip to use) and ``Modules`` (references to the module objects).

Frames: Unity's world is left-handed, x right, y up, z forward. UNITY_TO_WORLD = M maps a Unity
vector into our world (Z up, right-handed, core.conventions):

    M = FRAME_TO_WORLD["YUP"] @ diag(-1, 1, 1) = [[0, 0, 1], [-1, 0, 0], [0, 1, 0]]
    x_w = z_u (Unity's forward), y_w = -x_u (Unity's left), z_w = y_u (up); det(M) = -1.

Negating Unity's x (right -> left) turns its frame into the right-handed Y-up frame with x left,
y up, z forward (the axes of SMPL's body frame); core.conventions' Y-up matrix then stands it on Z.
A left-handed and a right-handed description of one space differ by a reflection, hence det = -1:
lengths, angles and which side of a body is its left are kept. A body that faces +z in Unity with
its left on -x (as the fixture's, and as Unity draws a character) faces +x with its left on +y
here, which is the standing rest of body.skeleton (REST_TO_WORLD).

Positions p = M t. Rotations: each bone's world matrix carries the rig's scale (100 in SAMP's
clips), so each column of its 3x3 block is divided by its length (Unity's TRS: columns scaled), the
nearest rotation taken (polar decomposition: float32 rounding), and a block that is no rotation
after that (columns not orthogonal within ORTHOGONALITY_TOLERANCE: shear) or a mirror (det < 0) is
refused. A Unity rotation R_u acts as M R_u M^T in our frame: proper, since det(M)^2 = 1 (the
tests check det = +1 and orthonormality of every result).

Rest pose (what the local rotations are relative to): the rig at identity. In the fixture every
bone's world rotation is the identity in the first frame's T-pose (standing, arms out along x,
facing +z): at rest the bones' axes are Unity's world axes. A vector b of SMPL's body frame (x left,
y up, z forward) is then the Unity bone-local vector D b, D = diag(-1, 1, 1), and the SMPL global
rotation of joint j is

    G_j = M R_j D = (M R_j M^T) REST_TO_WORLD        (M^T REST_TO_WORLD = D),

so at identity G_j = REST_TO_WORLD: the zero pose is the clip's T-pose standing upright facing +x,
and the local rotations L_j = G_parent^T G_j (body.skeleton.local_from_global) are AMASS's. A rig
whose identity were another pose would still give its joints exactly (the offsets below absorb
it); only its zero pose would be that pose.

Joints and skeleton: the bones' world positions are the truth. Each SMPL offset is the joint's
position in its SMPL parent's frame, offset_j = G_parent^T (p_j - p_parent), averaged over the
sequence (constant for a rigid rig); offsets[0] = 0, so ``trans`` is the pelvis. Forward kinematics
on that skeleton gives the Motion's joints; their largest distance from the clip's own bone
positions is ``MotionDataClip.joint_error_m`` (the fixture: float32 rounding, far under 1 mm).

Bones: SMPL's 22 body joints are the SMPL-X bones of the same names (SMPL-X's body is SMPL's, see
ingest.amass). SMPL's hand joints (left_hand, right_hand, at the knuckles) are the SMPL-X middle
finger roots, left_middle1 and right_middle1, position and rotation: the rule body.motion uses for
SMPL+H -> SMPL. The other finger bones, the jaw and the eyes are not read. A bone missing by name is
an InputError listing every missing one.

Sequence and time: Sequences[sequence] (default the first); a clip without Sequences is used whole.
Time is (Index - Start) / Framerate where the stored timestamps (float32) agree with that grid
within a quarter frame, else the timestamps themselves (from the first frame used).

Modules, told apart by their fields (their class names are in the scripts, which other files hold):
- style (``Functions``: Name Idle / Walk / Sit and Values per frame) -> ``MotionDataClip.styles``;
- contact (``Sensors``: each on a Bone index, ``RegularContacts`` per frame, 1 in contact, 0 not;
  in contact where above CONTACT_LEVEL) -> ``MotionDataClip.contacts`` by bone name (COUCH's five:
  pelvis, wrists, ankles) and the Motion's foot contacts: each heel from its ankle's sensor (the
  foot's where the ankle has none), each toe from its foot's sensor (the ankle's where none), as
  fusion's Eq. 2 reads heel = ankle joint and toe = foot joint; contact_source "motiondata". Without
  a sensor on each foot the Motion's contacts are unknown (contact_source "", to be detected);
- goal (``GoalFrame``, ``Target``, actions under ``Functions``) -> ``MotionDataClip.goal``;
- root (which bones define the root) and time series (key counts): runtime settings, not read.

Style labels stay beside the Motion (``MotionDataClip.styles``), not in it: a Motion npz has no
per-frame labels, and its provenance says how a frame was made (measured, interpolated), not what
the person does. The Motion's source names the clip, the sequence and the modules; the convert job
prints on how many frames each style dominates.

Not applied: MotionData's Offset and Scale (an editor's display shift and scale of a clip; the World
matrices are the capture: a clip where they are not neutral says so in its source), the bones'
Alignment (a display rotation of a bone's axes, no position), Symmetry and MirrorAxis (mirroring
for data augmentation).

Errors are InputError naming the file: one UnityPy cannot read (truncated, garbage, a Unity YAML
text asset), no MotionData object, missing bones, NaN or infinity (naming bone and frame), fields
of the wrong shape. Without UnityPy: a UsageError saying how to install the ``unity`` extra.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np

from body.motion import Motion
from body.skeleton import REST_TO_WORLD, Skeleton, forward_kinematics, local_from_global
from core.conventions import FOOT_CONTACTS, FRAME_TO_WORLD, SMPL_JOINTS, SMPL_PARENTS
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_to_axis_angle

# Unity (left-handed: x right, y up, z forward) -> our world (Z up, right-handed); module docstring.
UNITY_TO_WORLD = FRAME_TO_WORLD["YUP"] @ np.diag([-1.0, 1.0, 1.0])
# The SMPL-X bone each SMPL joint is read from: the body bones by their shared names, the hands at
# the middle finger roots (the knuckles, where SMPL's hand joint sits).
SMPLX_BONE_OF = {**{name: name for name in SMPL_JOINTS[:22]},
                 "left_hand": "left_middle1", "right_hand": "right_middle1"}
CONTACT_LEVEL = 0.5  # RegularContacts are 1 (contact) or 0; a stored value above this is contact
ORTHOGONALITY_TOLERANCE = 1e-3  # |R^T R - I| of a normalised block; float32 rounding is ~1e-7
GRID_TOLERANCE_FRAMES = 0.25  # timestamps within this many frames of Index / Framerate are the grid
MATRIX_KEYS = tuple(f"e{i}{j}" for i in range(4) for j in range(4))  # row-major, as Unity names them
INSTALL_HINT = "pip install 'couch-mocap[unity]' (or pip install UnityPy)"


@dataclass(frozen=True)
class MotionDataGoal:
    """The goal module of a clip. actions: name -> (T,) values (Idle, Walk, Sit ...) over the frames
    used; frame_index / frame_time: the goal frame (the clip's Index, 1-based, and its Timestamp s);
    joints: (24, 3) the goal frame's SMPL joint positions in our world (m), None when its World
    does not hold every bone; props: (T,) the target object's name at each frame ("" none)."""

    actions: dict[str, np.ndarray]
    frame_index: int
    frame_time: float
    joints: np.ndarray | None
    props: tuple[str, ...]


@dataclass(frozen=True)
class MotionDataClip:
    """A MotionData clip read (module docstring): the Motion and what the clip says beside it.

    frames: (T,) the clip's frame Indices (1-based) of the Motion's frames; sequence: (Start, End)
    used, sequence_index / sequence_count: which of the clip's Sequences (0-based; count 0 when the
    clip has none and is used whole); styles: name -> (T,) style values; contacts: bone name -> (T,)
    RegularContacts as stored (``contact_flags`` for the booleans); goal: the goal module or None;
    modules: the module kinds found ("root", "timeseries", "style", "contact", "goal", "other");
    joint_error_m: the largest distance between the Motion's joints and the clip's bone positions
    (None when the Motion was put on another skeleton)."""

    path: Path
    name: str
    motion: Motion
    framerate: float
    frames: np.ndarray
    sequence: tuple[int, int]
    sequence_index: int
    sequence_count: int
    styles: dict[str, np.ndarray] = field(default_factory=dict)
    contacts: dict[str, np.ndarray] = field(default_factory=dict)
    goal: MotionDataGoal | None = None
    modules: tuple[str, ...] = ()
    joint_error_m: float | None = None

    @property
    def contact_flags(self) -> dict[str, np.ndarray]:
        """Bone name -> (T,) bool: in contact where the stored value is above CONTACT_LEVEL."""
        return {name: values > CONTACT_LEVEL for name, values in self.contacts.items()}

    def dominant_styles(self) -> dict[str, int]:
        """Style name -> the number of frames on which it has the highest value (ties: the first)."""
        if not self.styles:
            return {}
        names = list(self.styles)
        winner = np.argmax(np.stack([self.styles[n] for n in names]), axis=0)
        return {name: int((winner == i).sum()) for i, name in enumerate(names)}

    def summary(self) -> dict:
        """What the reading found, as JSON-ready values (the convert job prints them)."""
        return {
            "clip": self.name, "framerate": self.framerate, "sequence": list(self.sequence),
            "sequence_index": self.sequence_index, "sequences": self.sequence_count,
            "modules": list(self.modules), "styles": self.dominant_styles(),
            "contacts": {name: int(flags.sum()) for name, flags in self.contact_flags.items()},
            "contact_source": self.motion.contact_source, "goal": self.goal is not None,
            **({"joint_error_mm": round(self.joint_error_m * 1000.0, 6)} if self.joint_error_m is not None else {}),
        }


# ---- reading the file ----------------------------------------------------------------------------
def _unitypy():
    """The UnityPy module; a UsageError saying how to install it when it is absent."""
    try:
        import UnityPy
    except ImportError:
        raise UsageError(f"reading Unity MotionData (.asset) needs UnityPy: {INSTALL_HINT}") from None
    return UnityPy


def _why_unreadable(path: Path) -> str:
    """Why UnityPy found nothing in ``path``, from its first bytes: a YAML text asset, a serialised
    file shorter than its header says (truncated), or neither."""
    with open(path, "rb") as handle:
        head = handle.read(64)
    size = path.stat().st_size
    if head.lstrip().startswith(b"%YAML"):
        return ("it is a Unity YAML (text) asset; UnityPy reads binary ones: re-save it from Unity with "
                "Asset Serialization 'Force Binary'")
    if len(head) >= 20:
        metadata, file_size, version, data_offset = struct.unpack(">IIII", head[:16])
        if version >= 22 and len(head) >= 48:
            metadata, file_size, data_offset = struct.unpack(">IQQ", head[20:40])
        if 9 <= version <= 100 and 0 < metadata < file_size and 0 < data_offset <= file_size and file_size > size:
            return f"it is truncated: its header says {file_size} bytes, the file has {size}"
    return "it is no Unity serialised file or asset bundle"


def _load_objects(path: Path) -> dict[int, Any]:
    """Every object of the file by path id; InputError naming the file when UnityPy finds none."""
    unitypy = _unitypy()
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        env = unitypy.load(str(path))
        objects = {obj.path_id: obj for obj in env.objects}
    except Exception as exc:  # noqa: BLE001 - UnityPy's parser raises whatever a damaged file makes it meet
        raise InputError(f"{path}: UnityPy cannot read it ({type(exc).__name__}: {exc})") from None
    if not objects:
        raise InputError(f"{path}: UnityPy cannot read it: {_why_unreadable(path)}")
    return objects


def _trees(path: Path, objects: dict[int, Any]) -> dict[int, dict]:
    """The type trees of the file's MonoBehaviours by path id (MotionData and its modules are all
    MonoBehaviours); InputError when one cannot be decoded (a damaged object, no type tree)."""
    trees = {}
    for path_id, obj in objects.items():
        if getattr(obj.type, "name", "") != "MonoBehaviour":
            continue
        try:
            tree = obj.read_typetree()
        except Exception as exc:  # noqa: BLE001 - as in _load_objects: any parser error is the file's
            raise InputError(f"{path}: MonoBehaviour {path_id} cannot be decoded from its type tree "
                             f"({type(exc).__name__}: {exc}); a damaged file, or one built without type trees") from None
        if isinstance(tree, dict):
            trees[path_id] = tree
    return trees


def _is_motiondata(tree: dict) -> bool:
    source = tree.get("Source")
    return isinstance(source, dict) and "Bones" in source and "Frames" in tree and "Framerate" in tree


def _module_kind(tree: dict) -> str:
    """A module's kind by its fields (module docstring)."""
    if "Sensors" in tree:
        return "contact"
    if "GoalFrame" in tree or "Target" in tree:
        return "goal"
    if "Functions" in tree:
        return "style"
    if "PastKeys" in tree and "FutureKeys" in tree:
        return "timeseries"
    if "Hips" in tree and "Neck" in tree:
        return "root"
    return "other"


class _Reader:
    """One clip's fields, with errors that name the file."""

    def __init__(self, path: Path, tree: dict):
        self.path, self.tree = path, tree

    def fail(self, message: str):
        raise InputError(f"{self.path}: {message}")

    def get(self, tree: dict, key: str, where: str):
        if not isinstance(tree, dict) or key not in tree:
            self.fail(f"the MotionData {where} has no field {key!r}")
        return tree[key]

    def number(self, value, what: str) -> float:
        try:
            number = float(value)
        except (TypeError, ValueError):
            self.fail(f"{what} is not a number ({value!r})")
        if not np.isfinite(number):
            self.fail(f"{what} is {number}")
        return number

    def values(self, items, count: int, what: str, frames: np.ndarray, numbers: np.ndarray) -> np.ndarray:
        """A per-frame float list of the clip (``count`` long) at the frame positions used."""
        if not isinstance(items, list) or len(items) != count:
            self.fail(f"{what} has {len(items) if isinstance(items, list) else 'no'} values for the clip's {count} frames")
        try:
            out = np.asarray(items, dtype=np.float64)[frames]
        except (TypeError, ValueError):
            self.fail(f"{what} holds values that are not numbers")
        bad = ~np.isfinite(out)
        if bad.any():
            self.fail(f"{what} is {out[bad][0]} at frame {int(numbers[np.argmax(bad)])}")
        return out


def read_motiondata(path: str | Path, *, sequence: int = 0, skeleton: Skeleton | None = None) -> MotionDataClip:
    """A Unity MotionData clip as a Motion and its modules (module docstring).

    sequence: index into the clip's Sequences (0-based; their Start/End frame numbers are 1-based);
    skeleton: None (the clip's own, from its bone positions) or a Skeleton that the clip's local
    rotations are put on (joints by FK, the pelvis where the clip has it)."""
    path = Path(path)
    objects = _load_objects(path)
    trees = _trees(path, objects)
    clips = [pid for pid, tree in trees.items() if _is_motiondata(tree)]
    if not clips:
        raise InputError(f"{path}: the file holds no MotionData object ({len(objects)} objects, none with "
                         "Source.Bones, Frames and Framerate)")
    tree = trees[clips[0]]
    r = _Reader(path, tree)

    # bones: name -> index, and the 24 SMPL joints' bones
    bones = r.get(r.get(tree, "Source", "object"), "Bones", "Source")
    if not isinstance(bones, list) or not bones:
        r.fail("the MotionData has no bones")
    names = [str(b.get("Name", "")) if isinstance(b, dict) else "" for b in bones]
    index = {name: i for i, name in reversed(list(enumerate(names)))}
    missing = [bone for bone in SMPLX_BONE_OF.values() if bone not in index]
    if missing:
        r.fail(f"the MotionData has no bones named {', '.join(missing)} (SMPL-X names; it has "
               f"{len(names)} bones: {', '.join(names[:6])}{' ...' if len(names) > 6 else ''})")
    used = [index[SMPLX_BONE_OF[name]] for name in SMPL_JOINTS]

    # frames and the sequence
    frames = r.get(tree, "Frames", "object")
    if not isinstance(frames, list) or not frames:
        r.fail("the MotionData has no frames")
    framerate = r.number(r.get(tree, "Framerate", "object"), "Framerate")
    if framerate <= 0:
        r.fail(f"Framerate is {framerate:g}, not a positive rate")
    numbers = np.array([int(r.number(r.get(f, "Index", "frame"), "a frame Index")) for f in frames])
    if np.any(np.diff(numbers) <= 0):
        at = int(np.argmax(np.diff(numbers) <= 0)) + 1
        r.fail(f"frame Indices do not increase at frame {at + 1} of the list (Index {numbers[at]})")
    sequences = tree.get("Sequences") or []
    if not isinstance(sequences, list):
        r.fail("Sequences is not a list")
    if sequences:
        if not 0 <= sequence < len(sequences):
            raise UsageError(f"{path}: sequence {sequence} does not exist: the clip has {len(sequences)} Sequences "
                             f"(0 to {len(sequences) - 1})")
        entry = sequences[sequence]
        start = int(r.number(r.get(entry, "Start", "sequence"), "a sequence's Start"))
        end = int(r.number(r.get(entry, "End", "sequence"), "a sequence's End"))
        if not numbers[0] <= start <= end <= numbers[-1]:
            r.fail(f"Sequences[{sequence}] (frames {start}-{end}) is not within the clip's frames "
                   f"{numbers[0]}-{numbers[-1]}")
    elif sequence != 0:
        raise UsageError(f"{path}: sequence {sequence} does not exist: the clip has no Sequences (it is used whole)")
    else:
        start, end = int(numbers[0]), int(numbers[-1])
    rows = np.flatnonzero((numbers >= start) & (numbers <= end))
    chosen = numbers[rows]

    world_t, world_r = _world_matrices(r, frames, rows, used, names, len(bones))
    time = _times(r, frames, rows, chosen, framerate)

    # SMPL global rotations G_j = (M R_j M^T) REST_TO_WORLD and positions p = M t (module docstring)
    m = UNITY_TO_WORLD
    glob = np.einsum("ik,fjkl,ml,mn->fjin", m, world_r, m, REST_TO_WORLD)
    positions = np.einsum("ik,fjk->fji", m, world_t)
    local = local_from_global(glob)
    own = skeleton is None
    if own:
        skeleton = _skeleton_from_positions(glob, positions, path)
    trans = positions[:, 0] - skeleton.offsets[0]
    joints = np.array(forward_kinematics(skeleton, local, trans).positions)
    error = float(np.linalg.norm(joints - positions, axis=-1).max()) if own else None

    # modules
    count = len(frames)
    kinds, styles, contacts, goal = [], {}, {}, None
    for ref in tree.get("Modules") or []:
        module = trees.get(ref.get("m_PathID")) if isinstance(ref, dict) and ref.get("m_FileID", 0) == 0 else None
        if module is None:
            continue
        kind = _module_kind(module)
        kinds.append(kind)
        if kind == "style":
            styles = _functions(r, module, count, rows, chosen, "the style module")
        elif kind == "contact":
            contacts = _contacts(r, module, names, count, rows, chosen)
        elif kind == "goal":
            goal = _goal(r, module, names, used, count, rows, chosen)
    foot, contact_source = _foot_contacts(contacts)

    name = str(tree.get("m_Name", "")) or path.stem
    notes = [f"clip {name!r}",
             (f"Sequences[{sequence}] of {len(sequences)}: " if sequences else "whole clip: ")
             + f"frames {start}-{end} at {framerate:g} Hz"]
    if kinds:
        notes.append("modules " + ", ".join(kinds))
    scale, offset = tree.get("Scale", 1.0), tree.get("Offset") or {}
    shift = [float(offset.get(k, 0.0)) for k in "xyz"] if isinstance(offset, dict) else [0.0, 0.0, 0.0]
    if (isinstance(scale, (int, float)) and scale != 1.0) or any(shift):
        notes.append(f"the clip's display Scale {scale} and Offset {shift} not applied")
    if not own:
        notes.append(f"skeleton {skeleton.source or 'given'}")
    motion = Motion(poses=quat_to_axis_angle(matrix_to_quat(local)).reshape(len(rows), 72), trans=trans,
                    joints=joints, time=time, mocap_framerate=framerate, foot_contacts=foot,
                    contact_source=contact_source, source=f"motiondata:{path} ({'; '.join(notes)})")
    return MotionDataClip(path, name, motion, framerate, chosen, (start, end), sequence if sequences else 0,
                          len(sequences), styles, contacts, goal, tuple(kinds), error)


def _world_matrices(r: _Reader, frames: list, rows: np.ndarray, used: list[int], names: list[str],
                    bone_count: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, 24, 3) Unity positions m and (T, 24, 3, 3) Unity rotations (scale removed, nearest
    rotation) of the used bones at the chosen frames; InputError for NaN, shear or a mirror."""
    get = itemgetter(*MATRIX_KEYS)
    values = np.empty((len(rows), len(used), 16))
    for k, row in enumerate(rows):
        world = frames[row].get("World") if isinstance(frames[row], dict) else None
        if not isinstance(world, list) or len(world) != bone_count:
            r.fail(f"frame {frames[row].get('Index', row + 1) if isinstance(frames[row], dict) else row + 1} has "
                   f"{len(world) if isinstance(world, list) else 'no'} World matrices for {bone_count} bones")
        try:
            values[k] = [get(world[b]) for b in used]
        except (KeyError, TypeError, ValueError):
            r.fail(f"frame {frames[row].get('Index', row + 1)} has a World matrix without the fields e00..e33")
    number = lambda k: int(frames[rows[k]].get("Index", rows[k] + 1))
    bad = ~np.isfinite(values)
    if bad.any():
        f, j, _ = np.argwhere(bad)[0]
        r.fail(f"bone {names[used[j]]} has a World matrix holding {values[f, j][bad[f, j]][0]} at frame {number(f)}")
    mats = values.reshape(len(rows), len(used), 4, 4)
    block = mats[..., :3, :3]
    scale = np.linalg.norm(block, axis=-2)  # each column's length: the rig's scale
    if np.any(scale <= 0):
        f, j = np.argwhere(np.any(scale <= 0, axis=-1))[0]
        r.fail(f"bone {names[used[j]]} has a World matrix with a zero scale at frame {number(f)}")
    rot = block / scale[..., None, :]
    off = np.abs(np.einsum("...ki,...kj->...ij", rot, rot) - np.eye(3)).max(axis=(-2, -1))
    if np.any(off > ORTHOGONALITY_TOLERANCE):
        f, j = np.argwhere(off > ORTHOGONALITY_TOLERANCE)[0]
        r.fail(f"bone {names[used[j]]} has a World matrix that is no rotation times a scale at frame {number(f)} "
               f"(its normalised columns are {off[f, j]:.2g} off orthonormal)")
    det = np.linalg.det(rot)
    if np.any(det < 0):
        f, j = np.argwhere(det < 0)[0]
        r.fail(f"bone {names[used[j]]} has a mirroring World matrix (negative determinant) at frame {number(f)}")
    u, _, vt = np.linalg.svd(rot)
    return mats[..., :3, 3].copy(), u @ vt


def _times(r: _Reader, frames: list, rows: np.ndarray, chosen: np.ndarray, framerate: float) -> np.ndarray:
    """(T,) s from the first frame used: the Index / Framerate grid, or the timestamps where they
    leave it by more than GRID_TOLERANCE_FRAMES (module docstring)."""
    grid = (chosen - chosen[0]) / framerate
    if not all(isinstance(frames[row], dict) and "Timestamp" in frames[row] for row in rows):
        return grid
    stamps = np.array([r.number(frames[row]["Timestamp"], f"the Timestamp of frame {n}")
                       for row, n in zip(rows, chosen)])
    stamps -= stamps[0]
    if np.abs(stamps - grid).max() <= GRID_TOLERANCE_FRAMES / framerate:
        return grid
    if np.any(np.diff(stamps) <= 0):
        at = int(np.argmax(np.diff(stamps) <= 0)) + 1
        r.fail(f"Timestamps leave the Framerate grid and do not increase at frame {int(chosen[at])}")
    return stamps


def _skeleton_from_positions(glob: np.ndarray, positions: np.ndarray, path: Path) -> Skeleton:
    """The clip's own skeleton: offset_j = G_parent^T (p_j - p_parent) averaged over the frames,
    offsets[0] = 0 (module docstring)."""
    parents = np.asarray(SMPL_PARENTS[1:])
    offsets = np.zeros((len(SMPL_JOINTS), 3))
    offsets[1:] = np.einsum("fjki,fjk->fji", glob[:, parents], positions[:, 1:] - positions[:, parents]).mean(axis=0)
    return Skeleton(offsets, {}, source=f"motiondata:{path}")


def _functions(r: _Reader, module: dict, count: int, rows: np.ndarray, chosen: np.ndarray,
               where: str) -> dict[str, np.ndarray]:
    """A module's Functions: Name -> (T,) Values at the frames used."""
    out = {}
    functions = module.get("Functions") or []
    if not isinstance(functions, list):
        r.fail(f"{where}'s Functions is not a list")
    for i, function in enumerate(functions):
        name = str(function.get("Name", "")) if isinstance(function, dict) else ""
        name = name or f"function{i}"
        out[name] = r.values(function.get("Values") if isinstance(function, dict) else None, count,
                             f"{where}'s {name}", rows, chosen)
    return out


def _contacts(r: _Reader, module: dict, names: list[str], count: int, rows: np.ndarray,
              chosen: np.ndarray) -> dict[str, np.ndarray]:
    """The contact module's sensors: bone name -> (T,) RegularContacts at the frames used."""
    out = {}
    sensors = module.get("Sensors") or []
    if not isinstance(sensors, list):
        r.fail("the contact module's Sensors is not a list")
    for sensor in sensors:
        bone = sensor.get("Bone") if isinstance(sensor, dict) else None
        if not isinstance(bone, int) or not 0 <= bone < len(names):
            r.fail(f"a contact sensor is on bone {bone!r}, not one of the clip's {len(names)}")
        out[names[bone]] = r.values(sensor.get("RegularContacts"), count,
                                    f"the contact sensor on {names[bone]}", rows, chosen)
    return out


def _foot_contacts(contacts: dict[str, np.ndarray]) -> tuple[np.ndarray | None, str]:
    """(T, 4) FOOT_CONTACTS flags and "motiondata" from the feet's sensors, or (None, "") without a
    sensor on each foot (module docstring)."""
    flags = {name: values > CONTACT_LEVEL for name, values in contacts.items()}
    columns = []
    for contact in FOOT_CONTACTS:  # left_heel, left_toe, right_heel, right_toe
        side, part = contact.split("_")
        order = (f"{side}_ankle", f"{side}_foot") if part == "heel" else (f"{side}_foot", f"{side}_ankle")
        found = next((flags[bone] for bone in order if bone in flags), None)
        if found is None:
            return None, ""
        columns.append(found)
    return np.stack(columns, axis=1), "motiondata"


def _goal(r: _Reader, module: dict, names: list[str], used: list[int], count: int, rows: np.ndarray,
          chosen: np.ndarray) -> MotionDataGoal:
    """The goal module: actions, the goal frame (its SMPL joints in our world) and the target props."""
    actions = _functions(r, module, count, rows, chosen, "the goal module")
    frame = module.get("GoalFrame") if isinstance(module.get("GoalFrame"), dict) else {}
    index = int(r.number(frame.get("Index", 0), "the goal frame's Index"))
    stamp = r.number(frame.get("Timestamp", 0.0), "the goal frame's Timestamp")
    joints = None
    world = frame.get("World")
    if isinstance(world, list) and len(world) == len(names):
        try:
            t = np.array([[world[b][k] for k in ("e03", "e13", "e23")] for b in used], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            r.fail("the goal frame has a World matrix without the fields e03, e13, e23")
        if not np.all(np.isfinite(t)):
            r.fail("the goal frame's World matrices hold NaN or infinity")
        joints = t @ UNITY_TO_WORLD.T
    target = module.get("Target") if isinstance(module.get("Target"), dict) else {}
    props = target.get("Props")
    props = tuple(str(props[i]) for i in rows) if isinstance(props, list) and len(props) == count else ()
    return MotionDataGoal(actions, index, stamp, joints, props)


__all__ = ["SMPLX_BONE_OF", "UNITY_TO_WORLD", "MotionDataClip", "MotionDataGoal", "read_motiondata"]

"""SMPL / SMPL-H / SMPL-X model files -> Skeleton, without chumpy and without executing the pickle.

A model file (.pkl or .npz) holds v_template (V, 3), shapedirs (V, 3, B), J_regressor (J, V) (dense
or scipy.sparse), kintree_table (2, J), weights, f, posedirs. The rest joints of a person with shape
``betas`` are J = J_regressor (v_template + shapedirs[..., :len(betas)] betas), in SMPL's body frame
(x left, y up, z forward), which is the Skeleton's frame; J[0] stays the Skeleton's root offset.

Pickles are read by RestrictedUnpickler, whose find_class admits only numpy array reconstruction
and scipy.sparse csc/csr matrices (SMPL ships a sparse J_regressor): a pickle naming anything else
(os.system, builtins.eval, chumpy) is refused before any of it runs.
"""
from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np

from body.skeleton import JOINT_INDEX, Skeleton, offsets_from_joints
from core.conventions import SMPL_PARENTS
from core.errors import InputError, UsageError
from core.files import load_npz

# (module, name) pairs a model pickle may load. numpy moved its core to numpy._core in 2.0; pickles
# written by numpy 1.x name numpy.core, so both spellings are listed.
ALLOWED_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("scipy.sparse._csc", "csc_matrix"), ("scipy.sparse.csc", "csc_matrix"),
    ("scipy.sparse._csr", "csr_matrix"), ("scipy.sparse.csr", "csr_matrix"),
    # Python 3 writes bytes in protocol-2 pickles as _codecs.encode(text, "latin1"): a pure
    # function of its arguments, needed to rebuild the arrays' raw data
    ("_codecs", "encode"),
})
CHUMPY_HELP = ("it stores chumpy objects (the original SMPL release). Convert it once where chumpy is "
               "installed: load it with pickle (encoding='latin1'), replace every chumpy value x by "
               "numpy.array(x), and save the dict again with pickle or numpy.savez (the SMPL-X "
               "project's tools/clean_ch.py does exactly this)")
REQUIRED_KEYS = ("v_template", "shapedirs", "J_regressor", "kintree_table")
# Models by joint count: SMPL 24; SMPL-H 52 (22 body + 2 x 15 finger joints); SMPL-X 55 (22 body,
# jaw, two eyes, 2 x 15 finger joints). Finger order per hand: index1-3, middle1-3, pinky1-3,
# ring1-3, thumb1-3, so the hand's middle1 is its first finger joint + 3. SMPL's hand joints 22/23
# (at the knuckles) take the positions of left/right middle1 in the hand models.
MODEL_HAND_JOINTS = {24: (22, 23), 52: (22 + 3, 37 + 3), 55: (25 + 3, 40 + 3)}
MODEL_NAMES = {24: "SMPL", 52: "SMPL-H", 55: "SMPL-X"}
BODY_JOINTS = 22  # the joints all three models share, with SMPL's parents
FOOT_SLAB_M = 0.03  # vertices within 3 cm of the lowest one are the soles (heel and toe end sites)


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only ALLOWED_GLOBALS; anything else raises InputError."""

    def __init__(self, file, *, path: str | Path = "", **kwargs) -> None:
        super().__init__(file, **kwargs)
        self.path = str(path)

    def find_class(self, module: str, name: str):
        if (module, name) not in ALLOWED_GLOBALS:
            what = f"{module}.{name}"
            if module.split(".")[0] == "chumpy":
                raise InputError(f"{self.path}: refused pickle global {what}: {CHUMPY_HELP}")
            raise InputError(f"{self.path}: refused pickle global {what} (a model file holds only "
                             f"numpy arrays, scipy sparse matrices and plain containers)")
        if module.startswith("numpy.core.") and hasattr(np, "_core"):
            module = "numpy._core." + module.split(".", 2)[2]
        return super().find_class(module, name)


def restricted_load(path: str | Path):
    """Load a pickle through RestrictedUnpickler (latin1 for Python 2 pickles, as SMPL's are)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        return RestrictedUnpickler(io.BytesIO(data), path=path, encoding="latin1").load()
    except InputError:
        raise
    except Exception as exc:  # any malformed pickle: truncated, bad opcode, bad array state
        raise InputError(f"{path}: not a readable model pickle ({type(exc).__name__}: {exc})") from None


def load_model_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a model file (.pkl through the restricted unpickler, .npz without pickles)."""
    path = Path(path)
    if path.suffix == ".npz":
        return load_npz(path, "model npz")
    if path.suffix != ".pkl":
        raise UsageError(f"{path}: a model file is .pkl or .npz")
    model = restricted_load(path)
    if not isinstance(model, dict):
        raise InputError(f"{path}: the pickle holds a {type(model).__name__}, not a dict of model arrays")
    return model


def _dense(value):
    return value.toarray() if hasattr(value, "toarray") else np.asarray(value, dtype=np.float64)


def rest_joints_and_vertices(model: dict, betas: np.ndarray, path: str | Path = "") -> tuple[np.ndarray, np.ndarray]:
    """(J, 3) rest joints and (V, 3) shaped vertices of ``model`` for ``betas`` (body frame, m)."""
    missing = [k for k in REQUIRED_KEYS if k not in model]
    if missing:
        raise InputError(f"{path}: model file lacks {', '.join(missing)}")
    try:
        v_template = np.asarray(model["v_template"], dtype=np.float64)
        shapedirs = np.asarray(model["shapedirs"], dtype=np.float64)
        regressor = _dense(model["J_regressor"])
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: model arrays are not numeric ({exc})") from None
    v = v_template.shape[0] if v_template.ndim == 2 else -1
    if v_template.shape != (v, 3) or shapedirs.ndim != 3 or shapedirs.shape[:2] != (v, 3) \
            or regressor.ndim != 2 or regressor.shape[1] != v:
        raise InputError(f"{path}: inconsistent model shapes v_template {v_template.shape}, shapedirs "
                         f"{shapedirs.shape}, J_regressor {regressor.shape}")
    betas = np.asarray(betas, dtype=np.float64).reshape(-1)
    if betas.size > shapedirs.shape[2]:
        raise UsageError(f"{betas.size} betas given; {path} has {shapedirs.shape[2]} shape components")
    # v_shaped[v, c] = v_template[v, c] + sum_b shapedirs[v, c, b] betas[b]
    shaped = v_template + np.einsum("vcb,b->vc", shapedirs[:, :, : betas.size], betas)
    joints = regressor @ shaped  # J[j] = sum_v J_regressor[j, v] v_shaped[v]
    if not np.all(np.isfinite(joints)):
        raise InputError(f"{path}: the model's rest joints are not finite")
    return joints, shaped


def skeleton_from_smpl(path: str | Path, betas: np.ndarray | None = None) -> Skeleton:
    """Skeleton of an SMPL / SMPL-H / SMPL-X model file for shape ``betas`` (default: the mean shape)."""
    model = load_model_arrays(path)
    joints, vertices = rest_joints_and_vertices(model, np.zeros(0) if betas is None else betas, path)
    count = joints.shape[0]
    if count not in MODEL_HAND_JOINTS:
        raise InputError(f"{path}: {count} joints; SMPL has 24, SMPL-H 52, SMPL-X 55")
    if "kintree_table" in model:
        parents = np.asarray(model["kintree_table"])[0, :BODY_JOINTS].astype(np.int64)
        parents[0] = -1  # SMPL writes the root's parent as 2^32 - 1
        if tuple(parents) != SMPL_PARENTS[:BODY_JOINTS]:
            raise InputError(f"{path}: kintree_table body parents {parents.tolist()} are not SMPL's")
    left, right = MODEL_HAND_JOINTS[count]
    body = np.concatenate([joints[:BODY_JOINTS], joints[[left, right]]])
    return Skeleton(offsets_from_joints(body, root_offset=True), _end_sites(body, vertices),
                    source=f"smpl:{path} ({MODEL_NAMES[count]})")


def _end_sites(joints: np.ndarray, vertices: np.ndarray) -> dict[str, tuple[int, np.ndarray]]:
    """head_top: the highest vertex; heels/toes: the rearmost/foremost sole vertex of each side."""
    sites = {"head_top": (JOINT_INDEX["head"], vertices[np.argmax(vertices[:, 1])] - joints[JOINT_INDEX["head"]])}
    sole = vertices[vertices[:, 1] < vertices[:, 1].min() + FOOT_SLAB_M]
    for side, on_side in (("left", sole[:, 0] > 0), ("right", sole[:, 0] < 0)):
        side_sole = sole[on_side]
        if side_sole.size == 0:
            continue
        ankle = JOINT_INDEX[f"{side}_ankle"]
        sites[f"{side}_heel"] = (ankle, side_sole[np.argmin(side_sole[:, 2])] - joints[ankle])
        sites[f"{side}_toe"] = (ankle, side_sole[np.argmax(side_sole[:, 2])] - joints[ankle])
    return sites



# ---- the posed mesh (linear blend skinning) --------------------------------------------------------
SMPLX_EXTRA_JOINTS = 3  # SMPL-X puts jaw and both eyes (22, 23, 24) before the hands
SKINNING_BLOCK_FRAMES = 16  # 16 frames of SMPL's 6,890 vertices blend in ~8 MB


def _model_pose(poses: np.ndarray, joint_count: int, path: str | Path) -> np.ndarray:
    """A Motion's poses (T, 72) SMPL or (T, 156) SMPL+H as the model's own (T, joint_count, 3)."""
    from body.motion import SMPL_POSE_DIM, smpl_to_smplh, smplh_to_smpl

    p = np.asarray(poses, dtype=np.float64)
    t = p.shape[0]
    if joint_count == 24:
        return (p if p.shape[1] == SMPL_POSE_DIM else smplh_to_smpl(p)).reshape(t, 24, 3)
    hands = (smpl_to_smplh(p) if p.shape[1] == SMPL_POSE_DIM else p).reshape(t, 52, 3)
    if joint_count == 52:
        return hands
    if joint_count == 55:  # body 22, jaw and eyes at rest, then the 30 finger joints
        return np.concatenate([hands[:, :BODY_JOINTS], np.zeros((t, SMPLX_EXTRA_JOINTS, 3)), hands[:, BODY_JOINTS:]], 1)
    raise InputError(f"{path}: {joint_count} joints; SMPL has 24, SMPL-H 52, SMPL-X 55")


def posed_vertices(path: str | Path, poses: np.ndarray, trans: np.ndarray, betas: np.ndarray | None = None,
                   *, model: dict | None = None) -> np.ndarray:
    """The model's mesh vertices (T, V, 3) m in the Motion's world for poses (T, 72 | 156) and trans
    (T, 3): SMPL's linear blend skinning (shape blend shapes for ``betas``, pose blend shapes where the
    file has ``posedirs``, skinning ``weights``), with the Motion's convention that the root joint
    sits at trans + J0 (the same as body.skeleton.forward_kinematics on skeleton_from_smpl)."""
    from core.rotations import quat_from_axis_angle, quat_to_matrix

    model = load_model_arrays(path) if model is None else model
    if "weights" not in model:
        raise InputError(f"{path}: the model file has no skinning weights ('weights'): no posed mesh")
    joints, shaped = rest_joints_and_vertices(model, np.zeros(0) if betas is None else betas, path)
    count = joints.shape[0]
    weights = _dense(model["weights"])
    if weights.shape != (shaped.shape[0], count):
        raise InputError(f"{path}: weights have shape {weights.shape}, expected ({shaped.shape[0]}, {count})")
    parents = np.asarray(model["kintree_table"])[0].astype(np.int64)
    parents[0] = -1
    local = quat_to_matrix(quat_from_axis_angle(_model_pose(poses, count, path)))  # (T, J, 3, 3)
    trans = np.asarray(trans, dtype=np.float64)
    t = local.shape[0]
    if trans.shape != (t, 3):
        raise UsageError(f"trans must be ({t}, 3) for {t} poses, not {trans.shape}")
    v = np.broadcast_to(shaped, (t,) + shaped.shape).copy()
    posedirs = model.get("posedirs")
    if posedirs is not None:
        pd = np.asarray(posedirs, dtype=np.float64)
        if pd.shape == (shaped.shape[0], 3, 9 * (count - 1)):
            feature = (local[:, 1:] - np.eye(3)).reshape(t, -1)  # SMPL's pose feature: (R - I) of joints 1..
            v += np.einsum("vck,tk->tvc", pd, feature)
    # global transforms G_j = G_parent [R_j | J_j - J_parent]; skinning A_j = G_j [I | -J_j]
    rot = np.empty_like(local)
    pos = np.empty((t, count, 3))
    for j in range(count):
        p = parents[j]
        if p < 0:
            rot[:, j], pos[:, j] = local[:, j], joints[j] + trans
        else:
            rot[:, j] = rot[:, p] @ local[:, j]
            pos[:, j] = pos[:, p] + np.einsum("tik,k->ti", rot[:, p], joints[j] - joints[p])
    offset = pos - np.einsum("tjik,jk->tji", rot, joints)  # A_j's translation
    out = np.empty_like(v)
    for a in range(0, t, SKINNING_BLOCK_FRAMES):  # (frames, V, 3, 3) blends: a few frames at a time
        b = min(a + SKINNING_BLOCK_FRAMES, t)
        blend_r = np.einsum("vj,tjik->tvik", weights, rot[a:b])
        out[a:b] = np.einsum("tvik,tvk->tvi", blend_r, v[a:b]) + np.einsum("vj,tji->tvi", weights, offset[a:b])
    return out

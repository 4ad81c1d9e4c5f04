"""The COUCH networks' training targets, from the same take the inputs (synth.features) come from.

Why this module: PoseNet and ControlNet learn to map frame t's inputs to frame t + 1/30 s (couch.md,
"training pairs frame t with t + 1/30 s"), ContactNet to map the chair's voxels to the hands' contact
points. The targets are computed here from the 30 fps Motion, the chair and the labels the features
were built from, with synth.features' own functions (roots, key frames, styles, goals, root-frame
transforms), so an input and its target can never disagree on a convention. Every vector is laid out
by synth.layout's paths with synth.features.lay_out (every index written exactly once).

Pairs. Frame t (t = 0 .. T - 2) is paired with s = t + 1; the last frame has no successor and is not
a training pair. ``pair_valid`` is the Motion's valid flag at both t and s. Keys beyond the take's
ends are held at the end frame, as in the inputs (synth.features.key_frames).

The PoseNet output of pair t, in frame t's root frame (R_t, r_t: a point p as R_t^T (p - r_t), a
direction d as R_t^T d), from the quantities of frame s:
- posture: J of frame s (positions, forward and up axes, velocities as J defines them), moved from
  root s into root t;
- future_joint_positions: the joints 1 s after s (frame s + 30, held at the end), each relative to
  the root of that frame, in that frame's root axes: the shape of the body 1 s ahead; where it will
  stand is the trajectory's key 12;
- future_trajectory: T's keys 6-12 of frame s (root ground position, facing, style one-hot);
- inverse_trajectory: the same keys' root ground position and facing in the frame of frame s's goal
  (origin at the goal on the ground, x along the goal's levelled forward direction, z up: the goal's
  own root frame, built with synth.features.root_rotations);
- goals: G's 13 keys of frame s; contacts: the 5 labels of frame s;
- phase_updates: the global phase's advance from frame t to each of frame s's keys 6-12,
  (phi(key_j(s)) - phi(t)) mod 1; its first value is the one-frame advance of the Neural State
  Machine's single phase update.

The global phase (``global_phase``). couch.md: the global phase is the Neural State Machine's,
detected on the right ankle. The NSM's Unity phase module (AI4Animation, SIGGRAPH_Asia_2019,
PhaseModule.cs: read with the search tool) marks key frames on the motion (set by hand or by an
optimiser over the detector bones' velocities) and interpolates the phase linearly from 0 to 1
between consecutive keys; before the first and after the last key it extrapolates at the
neighbouring cycle's rate; non-cyclic clips get a default advance per frame. Here the keys are the
right ankle's contact onsets (synth.labels' right_ankle label rising), so the phase is 0 at every
right-foot strike and advances one cycle per right-foot step cycle (a stride): linear between two
onsets at most MAX_CYCLE_S apart. Between onsets further apart (standing, sitting, a pause), before
the first onset and after the last, the phase advances at the constant IDLE_CYCLE_HZ, adjusted
between two onsets to a whole number of cycles so that every onset stays at phase 0. A take without
an onset advances at IDLE_CYCLE_HZ throughout. The phase is returned unwrapped (cycles since frame 0).

The gating input of frame t (synth.layout's gating_input): C of frame t, then per key k the phase
terms with p = 2 pi phi(key_k(t)): the 3 style weights of T (as T has them at that key) each times
(sin p, cos p) (weight-major: idle sin, idle cos, walk sin, ...); the goal's 3 action weights at that
key times (sin p, cos p); the action weights times the root-goal ground distance at that key (m)
times (sin p, cos p); the action weights times the root-goal angle at that key (rad, in [0, pi]:
between the root's facing and the goal's levelled forward direction; 0 where the character faces as
the goal wants) times (sin p, cos p). Unsigned, because a signed angle jumps from pi to -pi where the
character faces against the goal (walking up to a chair from its front, before turning to sit), so
that a rounding error would flip the term's sign. Every term is a distance, an
angle or a weight: the gating input does not change when the whole scene moves.

The ControlNet output of pair t (synth.layout's controlnet_output): per hand the hand point at frame
s's keys 6-12 minus frame s's target, in root s's axes, zero where the hand has no target at s,
NOT scaled by CONTROL_TRAJECTORY_SCALE (the layout's output is the plain (hand point - target) at
t + 1/30 s; the input's scale is an input encoding that would zero key 12), then the hands' local
phases at frame s's keys 6-12 as the ControlNet input of frame s has them (synth.phases, the
features' representation). So the output of t times the input's scale is the control part of the
input of t + 1: at run time the prediction is written back as the next input.

ContactNet pairs (synth.layout's contactnet_input / contactnet_output). One pair per seated segment
(a run of the pelvis label), or, in a take without a seated frame, one pair for the whole take
when a hand touches the chair (a take that never touches it says nothing about where hands go on
it). Input: the interaction voxels with their centres in the chair frame (synth.sensors,
``relative_to="chair"``: origin on the floor under the seat centre, the chair's axes), the same row
for every pair of one chair. Output: per hand (right, then left) the point of the hand's first
contact run that overlaps the segment, in the same chair frame (the contact's target, synth.labels /
the dataset's hand_targets); zero and ``contactnet_mask`` False for a hand without one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from body.motion import Motion
from body.skeleton import JOINT_COUNT, Skeleton, forward_kinematics
from core.errors import InputError, UsageError
from fusion.metrics import contact_runs
from synth.chair import ChairMesh
from synth.features import (
    BODY_FORWARD_COLUMN,
    BODY_UP_COLUMN,
    FACING_MIN_M,
    HAND_JOINTS,
    CouchFeatures,
    FeatureExtractor,
    directions_to_root_frame,
    goals,
    ground_speed,
    key_frames,
    lay_out,
    root_rotations,
    styles,
    to_root_frame,
)
from synth.labels import LABELS
from synth.layout import (
    BODY_JOINTS,
    CONTROL_TRAJECTORY_SCALE,
    CURRENT_KEY,
    FUTURE_KEYS,
    HANDS,
    KEY_COUNT,
    KEY_FRAME_OFFSETS,
    SERIES_FPS,
)

# Two right-ankle onsets at most this far apart are one step cycle; a slow walk's stride takes about
# 1.5 s, so a longer gap is a stop (standing or sitting) between them.
MAX_CYCLE_S = 2.0
# The phase's advance where there is no step to follow. Below one cycle per second, so that the
# advances to the future keys (up to 1 s + 1/30 s ahead) stay below one cycle and keep their order.
IDLE_CYCLE_HZ = 0.5
TIME_TOLERANCE_S = 1e-6  # the Motion's 30 fps times and the features' must agree to within this
HAND_NAMES = tuple(h.split("_")[0] for h in HANDS)  # the layout's hand block names: right, left
FUTURE_OFFSET = KEY_FRAME_OFFSETS[-1]  # frames to the last key: 1 s at 30 fps

assert KEY_FRAME_OFFSETS[CURRENT_KEY] == 0 and FUTURE_KEYS[0] == CURRENT_KEY, "key 6 is the current frame"


@dataclass(frozen=True)
class CouchTargets:
    """The targets of one take (T frames at 30 fps, T - 1 pairs), all float32 but the masks.

    posenet_output (T - 1, 536), gating_input (T - 1, gating size), controlnet_output (T - 1, size):
    row t is the pair (t, t + 1); pair_valid (T - 1,) bool: both frames valid. global_phase (T,)
    float64: the unwrapped global phase (cycles) of every frame. contactnet_input (P, 2048),
    contactnet_output (P, 6), contactnet_mask (P, 2) bool (right, left), contactnet_frames (P, 2)
    int64: the [first, end) frames of each pair's segment.
    """

    posenet_output: np.ndarray
    gating_input: np.ndarray
    controlnet_output: np.ndarray
    pair_valid: np.ndarray
    global_phase: np.ndarray
    contactnet_input: np.ndarray
    contactnet_output: np.ndarray
    contactnet_mask: np.ndarray
    contactnet_frames: np.ndarray

    @property
    def pair_count(self) -> int:
        return len(self.pair_valid)

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays a dataset stores per sequence, by name."""
        return {name: getattr(self, name) for name in TARGET_ARRAYS}


TARGET_ARRAYS = ("posenet_output", "gating_input", "controlnet_output", "pair_valid", "contactnet_input",
                 "contactnet_output", "contactnet_mask")


# ---- the global phase ---------------------------------------------------------------------------------
def onsets(contact: np.ndarray) -> np.ndarray:
    """(T,) bool -> the frames where a contact starts (the first frame of a run not at frame 0)."""
    c = np.asarray(contact, bool)
    return np.flatnonzero(c[1:] & ~c[:-1]) + 1


def global_phase(right_ankle: np.ndarray, fps: float = SERIES_FPS, *, max_cycle_s: float = MAX_CYCLE_S,
                 idle_cycle_hz: float = IDLE_CYCLE_HZ) -> np.ndarray:
    """(T,) right-ankle contact -> (T,) the unwrapped global phase in cycles (module docstring): 0 mod 1
    at every onset, linear between onsets up to ``max_cycle_s`` apart, ``idle_cycle_hz`` elsewhere."""
    c = np.asarray(right_ankle)
    if c.ndim != 1 or len(c) == 0:
        raise UsageError(f"right_ankle must be a non-empty (T,) contact signal, not shape {c.shape}")
    if not (np.isfinite(fps) and fps > 0 and np.isfinite(idle_cycle_hz) and idle_cycle_hz > 0 and max_cycle_s > 0):
        raise UsageError(f"fps, idle_cycle_hz and max_cycle_s must be positive, not {fps}, {idle_cycle_hz}, "
                         f"{max_cycle_s}")
    frames = np.arange(len(c), dtype=np.float64)
    idle = idle_cycle_hz / fps  # cycles per frame
    keys = onsets(c.astype(bool))
    if keys.size == 0:
        return frames * idle
    cycles = np.zeros(keys.size)  # the unwrapped phase at each onset: whole numbers
    for i in range(1, keys.size):
        gap = keys[i] - keys[i - 1]
        cycles[i] = cycles[i - 1] + (1 if gap <= max_cycle_s * fps else max(1, round(gap * idle)))
    out = np.interp(frames, keys.astype(np.float64), cycles)
    before, after = frames < keys[0], frames > keys[-1]
    out[before] = (frames[before] - keys[0]) * idle
    out[after] = cycles[-1] + (frames[after] - keys[-1]) * idle
    return out


def wrap_cycles(x: np.ndarray) -> np.ndarray:
    """Cycles -> [0, 1), also once stored as float32 (a value that rounds to 1.0 there is a whole cycle: 0)."""
    out = np.mod(x, 1.0)  # the mod of a tiny negative rounds up to exactly 1.0
    return np.where(out.astype(np.float32) >= 1.0, 0.0, out)


# ---- helpers -------------------------------------------------------------------------------------------
def _level_frames(direction: np.ndarray, what: str) -> np.ndarray:
    """(T, 3) directions -> (T, 3, 3) frames with x along the levelled direction (root_rotations)."""
    d = np.asarray(direction, dtype=np.float64).copy()
    d[:, 2] = 0.0
    length = np.linalg.norm(d, axis=1)
    flat = length < FACING_MIN_M
    if flat.any():
        raise InputError(f"frame {int(np.argmax(flat))}: {what} is vertical, so it has no facing on the ground")
    return root_rotations(d / length[:, None])


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3) level directions -> the unsigned angle between their ground parts, in [0, pi]."""
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return np.arctan2(np.abs(cross), a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1])


def sin_cos_terms(weights: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(..., 3) weights and (...) angles -> (..., 3, 2): each weight times (sin, cos)."""
    return weights[..., None] * np.stack([np.sin(angle), np.cos(angle)], axis=-1)[..., None, :]


def _motion_at_features(motion: Motion, features: CouchFeatures) -> Motion:
    """The 30 fps Motion the features were built from (resampled as the extractor does where needed)."""
    if not isinstance(motion, Motion):
        raise UsageError(f"the motion must be a body.motion.Motion, not {type(motion).__name__}")
    if not isinstance(features, CouchFeatures):
        raise UsageError(f"features must be synth.features.CouchFeatures, not {type(features).__name__}")
    m = motion.resample(SERIES_FPS) if features.resampled else motion
    if m.frame_count != features.frame_count or np.max(np.abs(m.time - features.time)) > TIME_TOLERANCE_S:
        raise UsageError(f"the motion ({m.frame_count} frames at 30 fps) is not the one the features "
                         f"({features.frame_count} frames) were built from")
    return m


# ---- the targets ---------------------------------------------------------------------------------------
def couch_targets(extractor: FeatureExtractor, motion: Motion, features: CouchFeatures) -> CouchTargets:
    """The targets of a take (module docstring): ``features`` = extractor.features(motion, ...), with
    the extractor (its chair and settings) and the Motion as given to it."""
    if not isinstance(extractor, FeatureExtractor):
        raise UsageError(f"extractor must be a synth.features.FeatureExtractor, not {type(extractor).__name__}")
    m = _motion_at_features(motion, features)
    if features.layouts.phases != extractor.layouts.phases:
        raise UsageError(f"the features were laid out for {features.layouts.phases} phases, the extractor's "
                         f"layouts are {extractor.layouts.phases}")
    layouts, chair = extractor.layouts, extractor.chair
    t = m.frame_count
    if t < 2:
        raise InputError("a take of fewer than two frames has no training pair")
    fps = float(SERIES_FPS)
    keys = key_frames(t)
    nj = len(BODY_JOINTS)
    joints = m.joints
    # the roots the features were written in (their rotation's x axis is the facing)
    root, rot = features.root_position, features.root_rotation
    forward = np.ascontiguousarray(rot[:, :, 0])
    labels = features.labels.astype(bool)
    seated = labels[:, LABELS.index("pelvis")]
    style = styles(seated, ground_speed(root, fps), extractor.settings.walk_speed_m_s)
    goal_pos, goal_dir, goal_act = goals(chair, seated, style, root, forward)
    phase = global_phase(labels[:, LABELS.index("right_ankle")], fps)

    now, nxt = np.arange(t - 1), np.arange(1, t)
    p, r_now = root[now], rot[now]
    future = list(FUTURE_KEYS)

    # PoseNet output: frame s's quantities in root t
    global_rot = forward_kinematics(Skeleton(np.zeros((JOINT_COUNT, 3))), m.smpl_poses).rotations[:, :nj]
    velocity = np.gradient(joints[:, :nj], 1.0 / fps, axis=0)
    ahead = np.minimum(nxt + FUTURE_OFFSET, t - 1)
    skeys = keys[nxt][:, future]  # (T - 1, 7) frame s's future key frames
    goal_frame = _level_frames(goal_dir[nxt], "the goal's forward direction")
    goal_ground = goal_pos[nxt].copy()
    goal_ground[:, 2] = 0.0
    pose_values = {
        "posture.position": to_root_frame(joints[nxt, :nj], p, r_now),
        "posture.forward": directions_to_root_frame(np.ascontiguousarray(global_rot[nxt][..., BODY_FORWARD_COLUMN]), r_now),
        "posture.up": directions_to_root_frame(np.ascontiguousarray(global_rot[nxt][..., BODY_UP_COLUMN]), r_now),
        "posture.velocity": directions_to_root_frame(velocity[nxt], r_now),
        "future_joint_positions": to_root_frame(joints[ahead, :nj], root[ahead], rot[ahead]),
        "future_trajectory.position": to_root_frame(root[skeys], p, r_now)[..., :2],
        "future_trajectory.direction": directions_to_root_frame(forward[skeys], r_now)[..., :2],
        "future_trajectory.styles": style[skeys],
        "inverse_trajectory.position": to_root_frame(root[skeys], goal_ground, goal_frame)[..., :2],
        "inverse_trajectory.direction": directions_to_root_frame(forward[skeys], goal_frame)[..., :2],
        "goals.position": to_root_frame(goal_pos[keys[nxt]], p, r_now),
        "goals.direction": directions_to_root_frame(goal_dir[keys[nxt]], r_now),
        "goals.actions": goal_act[keys[nxt]],
        "phase_updates": wrap_cycles(phase[skeys] - phase[now, None]),
    }
    pose_values.update({f"contacts.{name}": labels[nxt, i:i + 1] for i, name in enumerate(LABELS)})
    posenet_output = lay_out(layouts.posenet_output, pose_values, t - 1)

    # gating input: C of frame t, then the phase terms of its keys
    k = keys[now]  # (T - 1, 13)
    angle = 2.0 * np.pi * phase[k]
    goal_levelled = goal_dir.copy()
    goal_levelled[:, 2] = 0.0
    distance = np.linalg.norm((goal_pos[k] - root[k])[..., :2], axis=-1)
    turn = angle_between(forward[k], goal_levelled[k])
    if layouts.gating_input.block("C") != layouts.posenet_input.block("C"):
        raise UsageError("the gating input's C is not laid out as the PoseNet input's")
    gating_values = {
        "C": features.C[now],
        "phase_terms.styles": sin_cos_terms(style[k], angle),
        "phase_terms.actions": sin_cos_terms(goal_act[k], angle),
        "phase_terms.actions_distance": sin_cos_terms(goal_act[k] * distance[..., None], angle),
        "phase_terms.actions_angle": sin_cos_terms(goal_act[k] * turn[..., None], angle),
    }
    gating_input = lay_out(layouts.gating_input, gating_values, t - 1)

    # ControlNet output: (hand point - target) at frame s's future keys in root s, then s's local phases
    targets = features.hand_targets
    has_target = np.all(np.isfinite(targets), axis=-1)  # (T, 2)
    target_scene = chair.to_scene(np.where(has_target[..., None], targets, 0.0))
    hands = joints[:, list(HAND_JOINTS)]
    cn_in = layouts.controlnet_input
    cn_values = {}
    for h, name in enumerate(HAND_NAMES):
        rel = to_root_frame(hands[skeys, h], target_scene[nxt, h], rot[nxt])
        cn_values[f"hand_trajectories.{name}"] = np.where(has_target[nxt, h, None, None], rel, 0.0)
        cn_values[f"phase_updates.{name}"] = cn_in.view(features.controlnet[nxt], f"local_phases.{name}")
    controlnet_output = lay_out(layouts.controlnet_output, cn_values, t - 1)

    c_in, c_out, c_mask, c_frames = contactnet_pairs(extractor, seated, features.hand_contacts, targets)
    return CouchTargets(
        posenet_output=posenet_output, gating_input=gating_input, controlnet_output=controlnet_output,
        pair_valid=features.valid[now] & features.valid[nxt], global_phase=phase, contactnet_input=c_in,
        contactnet_output=c_out, contactnet_mask=c_mask, contactnet_frames=c_frames)


def contactnet_pairs(extractor: FeatureExtractor, seated: np.ndarray, hand_contacts: np.ndarray,
                     hand_targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(inputs (P, 2048), outputs (P, 6), masks (P, 2) bool, segments (P, 2) int64) of a take (module
    docstring): one pair per seated segment, or one for a take without one that touches the chair."""
    layouts = extractor.layouts
    seated = np.asarray(seated, bool)
    contacts = np.asarray(hand_contacts, bool)
    targets = np.asarray(hand_targets, dtype=np.float64)
    t = len(seated)
    segments = contact_runs(seated) if seated.any() else ([(0, t)] if contacts.any() else [])
    runs = [contact_runs(contacts[:, h]) for h in range(len(HANDS))]
    points = np.zeros((len(segments), len(HANDS), 3))
    mask = np.zeros((len(segments), len(HANDS)), bool)
    for i, (a, b) in enumerate(segments):
        for h in range(len(HANDS)):
            overlapping = [r for r in runs[h] if r[0] < b and r[1] > a]
            if overlapping:
                point = targets[overlapping[0][0], h]
                if not np.all(np.isfinite(point)):
                    raise InputError(f"the {HANDS[h]} is in contact from frame {overlapping[0][0]} but has no target")
                points[i, h], mask[i, h] = point, True
    row = extractor.interaction.sense(relative_to="chair").astype(np.float32)
    n = len(segments)
    inputs = np.repeat(row[None], n, axis=0).reshape(n, layouts.contactnet_input.total)
    values = {f"targets.{name}": points[:, h] for h, name in enumerate(HAND_NAMES)}
    # lay_out needs a first row to check shapes against; a take with no pair has nothing to lay out
    outputs = lay_out(layouts.contactnet_output, values, n) if n else \
        np.zeros((0, layouts.contactnet_output.total), dtype=np.float32)
    return inputs, outputs, mask, np.asarray(segments, dtype=np.int64).reshape(n, 2)


def motion_targets(motion: Motion, chair: ChairMesh, *, hand_contacts=None, hand_targets=None,
                   settings=None) -> tuple[CouchFeatures, CouchTargets]:
    """(features, targets) of one take with one chair (synth.features.motion_features' arguments)."""
    extractor = FeatureExtractor(chair, settings)
    features = extractor.features(motion, hand_contacts=hand_contacts, hand_targets=hand_targets)
    return features, couch_targets(extractor, motion, features)


assert len(CONTROL_TRAJECTORY_SCALE) == len(FUTURE_KEYS) and KEY_COUNT == len(KEY_FRAME_OFFSETS)

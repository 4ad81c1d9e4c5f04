"""The COUCH networks' input features per frame, from a Motion and the chair it interacts with.

Why this module: PoseNet and ControlNet are trained on, and run from, feature vectors laid out as
synth.layout says; this is the one place that turns a recorded (or fused) Motion and its chair into
those vectors, so the trainer and the synthesis read the same numbers. Every size and offset comes
from synth.layout (``couch_layouts``); the blocks are assembled by their dotted paths there and every
index of every block must be written exactly once, so a layout change cannot silently shift a value.

Input. A Motion in the scene (Z up, the floor the plane z = 0) and a synth.chair.ChairMesh placed
in the same scene. The networks run at 30 fps (synth.layout.SERIES_FPS): a Motion at any other rate,
or with uneven frame times, is first resampled to 30 fps (Motion.resample: slerp for rotations,
linear for positions, nearest for flags); ``CouchFeatures.resampled`` says so. Hand contacts and
hand targets may be given (per frame of the Motion as given, right then left hand; targets in the
chair frame, NaN where a hand has none); otherwise both come from synth.labels.interaction_labels,
which also gives the pelvis and ankle labels. Contacts without targets are refused: a target is the
point of a contact, so contacts and targets come together or not at all.

The time window (synth.layout): 13 keys, one every 5 frames, at frame offsets -30, -25, ..., 0, ...,
+30 from the current frame: the keys of the runtime's 61-sample series (1 s past, the current frame,
1 s future). Frames beyond the ends of the motion take the end frame's values: the keys of frame 0's
past all read frame 0, those of the last frame's future the last frame: a person holding still
beyond the take, so that every frame of a take has all 13 keys and its first and last second are
kept for training. Nothing else is padded.

The root (the published code's): the pelvis projected on the ground (its x, y; z = 0), facing
perpendicular to the averaged hip and shoulder lines: with across = (left_shoulder - right_shoulder)
+ (left_hip - right_hip), forward = across x up, levelled and normalised (a person facing +x has
across along +y and forward +x). Its rotation maps root axes (x forward, y left, z up) into the scene.
Every block of a frame is written in that frame's root ("root frame" is always the current root):
a point p as R^T (p - root), a direction d as R^T d.

The blocks of frame t (all float32; J, T, G, E, I, C in synth.layout's PoseNet input order):
- J, per body joint (synth.layout.BODY_JOINTS, SMPL's 22): position (the Motion's joints), forward
  and up axes of the joint's global rotation (SMPL's body frame has y up and z forward,
  body/skeleton.py: the 3rd and 2nd columns of the body -> world rotation) and velocity (m/s, central
  differences at 30 fps of the scene positions; one-sided at the first and last frame).
- T, per key: the root's ground position (2) and facing direction (2) in the current root frame,
  then the style weights idle, walk, sit, ONE-HOT per frame (not smoothed: the network sees the
  change of style at the keys where it happens): sit where the pelvis label is on (synth.labels),
  else walk where the root's ground speed exceeds ``walk_speed_m_s`` (default WALK_SPEED_M_S, 0.25
  m/s), else idle. The speed is the root's ground displacement over +-SPEED_HALF_SPAN_FRAMES frames
  (1/6 s each side, the key spacing) over that time, so a standing person's sway and the speed's
  swing within a step average out while a start or a stop shows within a key.
- G, per key: the goal at that key's frame, in the current root frame: position (3), forward
  direction (3), action weights idle, walk, sit (one-hot). The rule:
  * a sequence with a seated frame (the pelvis label on): from the first frame up to its last seated
    frame the goal is the sitting target, the chair frame's ORIGIN (on the floor under the seat
    centre, synth.chair) with the chair's forward axis, action sit. The origin rather than a point
    on the seat: it is defined exactly for every chair by the chair frame, with no seat to find in
    a scan; the seat's height is what I carries.
  * frames after the last seated frame, and every frame of a sequence with no seated frame
    (locomotion only): the goal is where the person ends up, the root of the motion's last frame
    (its ground position and facing), with the action of the frame's own style (idle or walk; never
    sit there, since no pelvis label is on), the same one-hot as T's.
- C: per hand (right, then left) and key, the hand point relative to the hand's CURRENT target: the
  hand point at the key's frame minus the target of the current frame, in the current root frame's
  axes (the target's frame: its origin at the target, the character's axes, as every other block),
  zero at every key where the hand has no target at the current frame. The current frame's target
  for all keys, past and future: at run time the character has one target per hand, and the keys
  then trace the hand's path to it. The hand point is SMPL's hand joint (right_hand, left_hand), the
  point synth.labels finds contacts and targets with. Then the hands' local phases over the 13 keys
  (synth.phases, the layout's representation: "starke", the paper's 2-D phase, by default; "ramp",
  the published scalar, as an option) from the hand contacts at 30 fps.
- I: synth.sensors.InteractionSensor relative to the root; E: synth.sensors.EnvironmentSensor.

The ControlNet input per frame (synth.layout): the 22 joint positions of J, per hand the future
keys (6-12) of C's hand points scaled by synth.layout.CONTROL_TRAJECTORY_SCALE, then the hands'
local phases at those keys. The contact labels (synth.labels.LABELS: pelvis, right wrist, left
wrist, right ankle, left ankle) come along as (T, 5) float32 0/1, with the given hand contacts in
the wrist columns where hand contacts were given.

Every frame is featurised, the Motion's invalid ones (Motion.valid) included: ``CouchFeatures.valid``
carries the flags, for a trainer to drop those frames (and the windows that reach them). Everything
is vectorised over frames; the sensors run in chunks of SENSOR_CHUNK_FRAMES frames so
that their (frames, voxels, 3) temporaries stay bounded on a long take.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from body.motion import Motion
from body.sampling import sampling
from body.skeleton import JOINT_COUNT, JOINT_INDEX, Skeleton, forward_kinematics
from core.errors import InputError, UsageError
from synth.chair import ChairMesh
from synth.labels import HANDS as LABEL_HANDS
from synth.labels import LABELS, interaction_labels
from synth.layout import (
    BODY_JOINTS,
    CONTACT_LABELS,
    CONTROL_TRAJECTORY_SCALE,
    CURRENT_KEY,
    ENV_LAYERS,
    ENV_RING_POINTS,
    FUTURE_KEYS,
    HANDS,
    KEY_COUNT,
    KEY_FRAME_OFFSETS,
    KEY_STEP,
    SERIES_FPS,
    STYLES,
    VOXELS_PER_AXIS,
    CouchLayouts,
    Layout,
    couch_layouts,
)
from synth.phases import DEFAULT_PHASE_METHOD, PHASE_METHODS, PHASE_WIDTHS, PhaseSettings, local_phases
from synth.sensors import EnvironmentSensor, InteractionSensor

# ---- settings and their defaults --------------------------------------------------------------------
# The root walks where its ground speed exceeds this. A standing person's pelvis sways by a few cm
# within a third of a second (under 0.15 m/s over the speed's span), a slow walk or a shuffle towards
# a chair moves at 0.3-0.5 m/s and an ordinary walk at 1-1.5 m/s.
WALK_SPEED_M_S = 0.25
# The speed is measured over +-this many frames: one key spacing each side (1/3 s in all).
SPEED_HALF_SPAN_FRAMES = KEY_STEP
SENSOR_CHUNK_FRAMES = 2048  # frames sensed at once: I's float64 temporaries stay about 25 MB
FPS_TOLERANCE = 1e-6  # relative: a Motion whose frame steps are all 1/30 s to within this is at 30 fps
FACING_MIN_M = 1e-6  # a shorter levelled hip+shoulder line gives no facing
UP = np.array([0.0, 0.0, 1.0])
BODY_FORWARD_COLUMN = 2  # SMPL's body frame: z forward (body/skeleton.py)
BODY_UP_COLUMN = 1  # y up
STYLE_INDEX = {name: i for i, name in enumerate(STYLES)}
HAND_JOINTS = tuple(JOINT_INDEX[h] for h in LABEL_HANDS)  # the hand points, right then left

assert tuple(BODY_JOINTS) == tuple(list(JOINT_INDEX)[:len(BODY_JOINTS)]), "BODY_JOINTS are SMPL's first joints"
assert tuple(LABELS) == tuple(CONTACT_LABELS), "synth.labels and synth.layout agree on the contact labels"
assert tuple(h.split("_")[0] for h in LABEL_HANDS) == tuple(h.split("_")[0] for h in HANDS), \
    "synth.labels and synth.layout order the hands the same way (right, then left)"


@dataclass(frozen=True)
class FeatureSettings:
    """``phases``: the local phase representation, "starke" (default, the paper's) or "ramp" (the
    published code's, its published sizes); it picks the layouts (synth.layout.couch_layouts).
    ``walk_speed_m_s``: the style threshold (module docstring). ``phase_settings``: the sinusoid fit
    of the "starke" phases (synth.phases.PhaseSettings; None: its defaults)."""

    phases: str = DEFAULT_PHASE_METHOD
    walk_speed_m_s: float = WALK_SPEED_M_S
    phase_settings: PhaseSettings | None = None

    def __post_init__(self) -> None:
        if self.phases not in PHASE_METHODS:
            raise UsageError(f"phases must be one of {', '.join(PHASE_METHODS)}, not {self.phases!r}")
        speed = self.walk_speed_m_s
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not np.isfinite(speed) or speed <= 0:
            raise UsageError(f"walk_speed_m_s must be a positive number of m/s, not {speed!r}")
        if self.phase_settings is not None:
            if not isinstance(self.phase_settings, PhaseSettings):
                raise UsageError(f"phase_settings must be a synth.phases.PhaseSettings, not "
                                 f"{type(self.phase_settings).__name__}")
            if self.phases != "starke":
                raise UsageError("phase_settings configure the starke phases' fit; the ramp phases have none")


# ---- the result ---------------------------------------------------------------------------------------
POSENET_BLOCKS = ("J", "T", "G", "E", "I", "C")


@dataclass(frozen=True)
class CouchFeatures:
    """The features of every frame of one take (T frames at 30 fps).

    J, T, G, E, I, C: (frames, size) float32, the PoseNet input blocks (sizes from ``layouts``);
    controlnet: (frames, size) float32, the ControlNet input; labels: (frames, 5) float32 0/1 in
    synth.labels.LABELS order. time (frames,) s and valid (frames,) bool: the 30 fps Motion's.
    root_position (frames, 3) m and root_rotation (frames, 3, 3) root -> scene: the frames every block
    is written in (to bring predictions back into the scene). hand_contacts (frames, 2) bool and
    hand_targets (frames, 2, 3) chair frame (NaN: none), right then left: what C was built from.
    resampled: whether the Motion had to be resampled to 30 fps first.
    """

    layouts: CouchLayouts
    J: np.ndarray
    T: np.ndarray
    G: np.ndarray
    E: np.ndarray
    I: np.ndarray
    C: np.ndarray
    controlnet: np.ndarray
    labels: np.ndarray
    time: np.ndarray
    valid: np.ndarray
    root_position: np.ndarray
    root_rotation: np.ndarray
    hand_contacts: np.ndarray
    hand_targets: np.ndarray
    resampled: bool

    def __post_init__(self) -> None:
        frames = len(self.time)
        expected = {name: self.layouts.posenet_input.size(name) for name in POSENET_BLOCKS}
        expected["controlnet"] = self.layouts.controlnet_input.total
        expected["labels"] = len(CONTACT_LABELS)
        for name, size in expected.items():
            a = getattr(self, name)
            if a.shape != (frames, size) or a.dtype != np.float32:
                raise UsageError(f"features block {name} must be ({frames}, {size}) float32, not {a.shape} {a.dtype}")

    @property
    def frame_count(self) -> int:
        return len(self.time)

    def block(self, name: str) -> np.ndarray:
        """One PoseNet input block by its layout name (J, T, G, E, I, C)."""
        if name not in POSENET_BLOCKS:
            raise UsageError(f"the PoseNet input has blocks {', '.join(POSENET_BLOCKS)}, not {name!r}")
        return getattr(self, name)

    def posenet_input(self) -> np.ndarray:
        """(frames, total) float32: the blocks end to end at the layout's offsets (J, T, G, E, I, C)."""
        layout = self.layouts.posenet_input
        out = np.empty((self.frame_count, layout.total), dtype=np.float32)
        stop = 0
        for name in layout.names:
            part = layout.slice(name)
            if part.start != stop:
                raise UsageError(f"PoseNet input block {name} starts at {part.start}, not where the one before "
                                 f"it ends ({stop})")
            out[:, part] = self.block(name)
            stop = part.stop
        if stop != layout.total:
            raise UsageError(f"the PoseNet input blocks cover {stop} of its {layout.total} values")
        return out


@dataclass(frozen=True)
class TakeQuantities:
    """Per frame of a take at 30 fps, in the scene, what its features are built from (everything but
    the sensors and the root-frame transforms): motion, the 30 fps Motion (resampled: whether it had
    to be); labels (T, 5) in synth.labels.LABELS order; hand_contacts (T, 2) bool and hand_targets
    (T, 2, 3) chair frame (NaN: none), right then left; hand_targets_scene (T, 2, 3) the same in the
    scene (zero where none); joints (T, 24, 3); root_position (T, 3) on the ground, root_facing (T, 3)
    level unit, root_rotation (T, 3, 3) root -> scene; joint_forward, joint_up (T, 22, 3) the body
    joints' axes and joint_velocity (T, 22, 3) m/s; seated (T,) bool; styles (T, 3); goal_position,
    goal_direction, goal_actions (T, 3); local_phases (T, 2, W) the hands'."""

    motion: Motion
    resampled: bool
    labels: np.ndarray
    hand_contacts: np.ndarray
    hand_targets: np.ndarray
    hand_targets_scene: np.ndarray
    joints: np.ndarray
    root_position: np.ndarray
    root_facing: np.ndarray
    root_rotation: np.ndarray
    joint_forward: np.ndarray
    joint_up: np.ndarray
    joint_velocity: np.ndarray
    seated: np.ndarray
    styles: np.ndarray
    goal_position: np.ndarray
    goal_direction: np.ndarray
    goal_actions: np.ndarray
    local_phases: np.ndarray

    @property
    def frame_count(self) -> int:
        return len(self.root_position)


# ---- roots ----------------------------------------------------------------------------------------------
def character_roots(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 24, 3) scene joints -> (root positions (T, 3) on the ground z = 0, facing (T, 3) unit, level).

    The published code's root (module docstring): the pelvis projected on the ground, facing
    perpendicular to the averaged hip and shoulder lines. A frame whose hip and shoulder lines are
    both vertical has no facing: InputError naming it.
    """
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (JOINT_COUNT, 3):
        raise UsageError(f"joints must be (T, {JOINT_COUNT}, 3), not {j.shape}")
    i = JOINT_INDEX
    across = (j[:, i["left_shoulder"]] - j[:, i["right_shoulder"]]) + (j[:, i["left_hip"]] - j[:, i["right_hip"]])
    forward = np.stack([across[:, 1], -across[:, 0], np.zeros(len(j))], axis=1)  # across x (0, 0, 1)
    length = np.linalg.norm(forward, axis=1)
    flat = length < FACING_MIN_M
    if flat.any():
        raise InputError(f"frame {int(np.argmax(flat))}: the hip and shoulder lines are vertical, so the body "
                         f"has no facing on the ground ({int(flat.sum())} such frames)")
    position = j[:, i["pelvis"]].copy()
    position[:, 2] = 0.0
    return position, forward / length[:, None]


def root_rotations(forward: np.ndarray) -> np.ndarray:
    """(T, 3) level unit facing -> (T, 3, 3) root -> scene rotations, columns forward, left, up."""
    f = np.asarray(forward, dtype=np.float64)
    r = np.zeros((len(f), 3, 3))
    r[:, :, 0] = f
    r[:, 0, 1], r[:, 1, 1] = -f[:, 1], f[:, 0]  # up x forward: the left
    r[:, 2, 2] = 1.0
    return r


def key_frames(frames: int) -> np.ndarray:
    """(T, 13) the frame of each key of each frame, held at the first and last frame beyond the ends."""
    return np.clip(np.arange(frames)[:, None] + np.asarray(KEY_FRAME_OFFSETS), 0, frames - 1)


def to_root_frame(points: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(T, ..., 3) scene points -> the same in each frame's root frame: R_t^T (p - root_t)."""
    t = len(position)
    rel = (points - position.reshape((t,) + (1,) * (points.ndim - 2) + (3,))).reshape(t, -1, 3)
    return np.matmul(rel, rotation).reshape(points.shape)  # the row vector d times R = (R^T d)^T


def directions_to_root_frame(directions: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(T, ..., 3) scene directions -> each frame's root frame: R_t^T d."""
    t = len(rotation)
    return np.matmul(directions.reshape(t, -1, 3), rotation).reshape(directions.shape)


# ---- styles and goals -------------------------------------------------------------------------------
def ground_speed(root_position: np.ndarray, fps: float = SERIES_FPS,
                 half_span: int = SPEED_HALF_SPAN_FRAMES) -> np.ndarray:
    """(T, 3) roots -> (T,) m/s: the ground displacement between frames t - half_span and t + half_span
    (held at the ends) over the time between them."""
    p = np.asarray(root_position, dtype=np.float64)[:, :2]
    n = len(p)
    lo = np.clip(np.arange(n) - half_span, 0, n - 1)
    hi = np.clip(np.arange(n) + half_span, 0, n - 1)
    span = (hi - lo) / fps
    return np.linalg.norm(p[hi] - p[lo], axis=1) / np.where(span > 0, span, 1.0)


def styles(seated: np.ndarray, speed: np.ndarray, walk_speed_m_s: float = WALK_SPEED_M_S) -> np.ndarray:
    """(T,) pelvis label and (T,) ground speed -> (T, 3) one-hot idle, walk, sit (module docstring)."""
    seated = np.asarray(seated, bool)
    walk = ~seated & (np.asarray(speed) > walk_speed_m_s)
    out = np.zeros((len(seated), len(STYLES)))
    out[seated, STYLE_INDEX["sit"]] = 1.0
    out[walk, STYLE_INDEX["walk"]] = 1.0
    out[~seated & ~walk, STYLE_INDEX["idle"]] = 1.0
    return out


def goals(chair: ChairMesh, seated: np.ndarray, style: np.ndarray, root_position: np.ndarray,
          forward: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The goal of every frame in the scene: (positions (T, 3), directions (T, 3), actions (T, 3)) by
    the rule of the module docstring (the chair until the last seated frame, then the last root)."""
    t = len(seated)
    position = np.broadcast_to(root_position[-1], (t, 3)).copy()
    direction = np.broadcast_to(forward[-1], (t, 3)).copy()
    action = np.array(style, dtype=np.float64, copy=True)
    if np.any(seated):
        to_chair = np.arange(t) <= int(np.flatnonzero(seated)[-1])
        position[to_chair] = chair.placement.translation
        direction[to_chair] = chair.placement.rotation[:, 0]
        action[to_chair] = 0.0
        action[to_chair, STYLE_INDEX["sit"]] = 1.0
    return position, direction, action


# ---- laying blocks out --------------------------------------------------------------------------------
def lay_out(layout: Layout, values: dict[str, np.ndarray], frames: int) -> np.ndarray:
    """{dotted path: (frames, ...) values} -> (frames, layout.total) float32, each value written onto
    ``layout.indices(path)`` (its occurrences in order, each occurrence's values in order: a (T, 22, 3)
    J.position lands joint by joint). Every index must be written exactly once."""
    out = np.empty((frames, layout.total), dtype=np.float32)
    paths = tuple(values)
    written = None if paths in layout.complete_path_sets else np.zeros(layout.total, dtype=np.int32)
    for path, value in values.items():
        idx = layout.indices(path)
        v = np.asarray(value)
        if v.shape[0] != frames or v[0].size != idx.size:
            raise UsageError(f"{layout.name}: {path} takes {idx.size} values per frame for {frames} frames, not "
                             f"shape {v.shape}")
        if idx[-1] - idx[0] + 1 == idx.size:
            out[:, idx[0]:idx[-1] + 1] = v.reshape(frames, -1)
        else:
            out[:, idx] = v.reshape(frames, -1)
        if written is not None:
            written[idx] += 1
    if written is not None:
        if np.any(written != 1):
            first = int(np.argmax(written != 1))
            raise UsageError(f"{layout.name}: value {first} is written {int(written[first])} times, not once")
        layout.complete_path_sets.add(paths)
    return out


# ---- the extractor ------------------------------------------------------------------------------------
class FeatureExtractor:
    """The features of takes with one chair: its sensors are built once (the chair is static in a
    session) and every ``features`` call reuses them. ``layouts`` are synth.layout's for the settings'
    phase representation; the sensors' sizes are checked against them here."""

    def __init__(self, chair: ChairMesh, settings: FeatureSettings | None = None) -> None:
        if not isinstance(chair, ChairMesh):
            raise UsageError(f"the chair must be a synth.chair.ChairMesh, not {type(chair).__name__}")
        self.settings = FeatureSettings() if settings is None else settings
        if not isinstance(self.settings, FeatureSettings):
            raise UsageError(f"settings must be FeatureSettings, not {type(self.settings).__name__}")
        self.chair = chair
        self.layouts = couch_layouts(self.settings.phases)
        self.phase_width = PHASE_WIDTHS[self.settings.phases]
        self.interaction = InteractionSensor(chair)
        self.environment = EnvironmentSensor(chair)
        pose = self.layouts.posenet_input
        voxel = pose.block("I")
        if (self.interaction.settings.voxel_count != voxel.count or voxel.count != VOXELS_PER_AXIS ** 3
                or voxel.parts.names != ("position", "occupancy")
                or (voxel.parts.size("position"), voxel.parts.size("occupancy")) != (3, 1)
                or self.interaction.size != voxel.size):
            raise UsageError(f"the interaction sensor's {self.interaction.size} values (x, y, z, occupancy per voxel) "
                             f"do not lay out as the layout's I ({voxel.size})")
        env = pose.block("E")
        if (self.environment.settings.ring_counts[1:] != ENV_RING_POINTS or env.count != ENV_LAYERS
                or self.environment.settings.layers != ENV_LAYERS or self.environment.size != env.size):
            raise UsageError(f"the environment sensor's {self.environment.size} values do not lay out as the "
                             f"layout's E ({env.size})")
        self._blocks = {name: pose.sub_layout(name) for name in ("J", "T", "G", "C")}

    # ---- inputs ----
    def _motion(self, motion: Motion) -> tuple[Motion, bool]:
        if not isinstance(motion, Motion):
            raise UsageError(f"the motion must be a body.motion.Motion, not {type(motion).__name__}")
        steps = np.diff(motion.time)
        at_rate = motion.frame_count > 1 and bool(
            np.all(np.abs(steps * SERIES_FPS - 1.0) <= FPS_TOLERANCE)) and \
            abs(motion.mocap_framerate / SERIES_FPS - 1.0) <= FPS_TOLERANCE
        out = motion if at_rate else motion.resample(SERIES_FPS)
        if out.frame_count < 2:
            raise InputError(f"the motion spans {out.frame_count} frame at {SERIES_FPS} fps; features need at least two")
        return out, not at_rate

    @staticmethod
    def _per_frame(values, shape_tail: tuple[int, ...], name: str, given: Motion, used: Motion, resampled: bool,
                   allow_nan: bool) -> np.ndarray:
        """A per-frame array of the Motion as given, checked, on the 30 fps frames (nearest frame)."""
        try:
            a = np.asarray(values)
        except (TypeError, ValueError):
            raise UsageError(f"{name} must be an array") from None
        if a.shape != (given.frame_count,) + shape_tail:
            raise UsageError(f"{name} must be {(given.frame_count,) + shape_tail} (per frame of the motion), "
                             f"not {a.shape}")
        if a.dtype == bool:
            pass
        elif a.dtype.kind in "iuf":
            a = a.astype(np.float64)
            bad = ~np.isfinite(a) & ~(np.isnan(a) if allow_nan else np.zeros(a.shape, bool))
            if bad.any():
                raise InputError(f"{name} of frame {int(np.argwhere(bad)[0][0])} is not finite")
        else:
            raise UsageError(f"{name} must be numeric or bool, not {a.dtype}")
        if resampled:
            a = a[sampling(given.time, used.time).nearest]
        return a

    def _hands(self, given: Motion, used: Motion, resampled: bool, hand_contacts, hand_targets):
        labels = interaction_labels(used, self.chair)
        flags = labels.labels.copy()
        contacts, targets = labels.hand_contacts, labels.hand_targets
        if hand_contacts is not None and hand_targets is None:
            raise UsageError("hand_contacts were given without hand_targets: a target is the point of a contact, "
                             "so give both, or neither to have synth.labels find both")
        if hand_targets is not None:
            targets = self._per_frame(hand_targets, (2, 3), "hand_targets", given, used, resampled, allow_nan=True)
            if targets.dtype == bool:
                raise UsageError("hand_targets must be chair-frame points in metres, not bool")
        if hand_contacts is not None:
            c = self._per_frame(hand_contacts, (2,), "hand_contacts", given, used, resampled, allow_nan=False)
            if c.dtype != bool:
                if np.any((c != 0) & (c != 1)):
                    raise InputError("hand_contacts must be 0 or 1 (or bool)")
                c = c != 0
            contacts = c
            flags[:, 1:3] = contacts
        return flags, np.asarray(contacts, bool), np.asarray(targets, dtype=np.float64)

    # ---- the features ----
    def take_quantities(self, motion: Motion, *, hand_contacts=None, hand_targets=None) -> TakeQuantities:
        """The per-frame scene quantities every block of ``motion`` is built from (TakeQuantities;
        arguments as ``features``): the run time (synth.rollout) starts from the same ones."""
        m, resampled = self._motion(motion)
        flags, contacts, targets = self._hands(motion, m, resampled, hand_contacts, hand_targets)
        fps = float(SERIES_FPS)
        joints = m.joints  # (T, 24, 3) scene
        root, forward = character_roots(joints)
        nj = len(BODY_JOINTS)
        global_rot = forward_kinematics(Skeleton(np.zeros((JOINT_COUNT, 3))), m.smpl_poses).rotations[:, :nj]
        seated = flags[:, LABELS.index("pelvis")].astype(bool)
        style = styles(seated, ground_speed(root, fps), self.settings.walk_speed_m_s)
        goal_pos, goal_dir, goal_act = goals(self.chair, seated, style, root, forward)
        has_target = np.all(np.isfinite(targets), axis=-1)  # (T, 2)
        return TakeQuantities(
            motion=m, resampled=resampled, labels=flags, hand_contacts=contacts, hand_targets=targets,
            hand_targets_scene=self.chair.to_scene(np.where(has_target[..., None], targets, 0.0)),
            joints=joints, root_position=root, root_facing=forward, root_rotation=root_rotations(forward),
            joint_forward=np.ascontiguousarray(global_rot[..., BODY_FORWARD_COLUMN]),
            joint_up=np.ascontiguousarray(global_rot[..., BODY_UP_COLUMN]),
            # central inside, one-sided at the ends
            joint_velocity=np.gradient(joints[:, :nj], 1.0 / fps, axis=0),
            seated=seated, styles=style, goal_position=goal_pos, goal_direction=goal_dir, goal_actions=goal_act,
            local_phases=self._phases(contacts, seated))

    def features(self, motion: Motion, *, hand_contacts=None, hand_targets=None) -> CouchFeatures:
        """The features of every frame of ``motion`` (module docstring). hand_contacts (T, 2) bool and
        hand_targets (T, 2, 3) chair frame (NaN: no target), right then left, per frame of ``motion``
        as given; both None: from synth.labels.interaction_labels."""
        q = self.take_quantities(motion, hand_contacts=hand_contacts, hand_targets=hand_targets)
        m = q.motion
        t = m.frame_count
        keys = key_frames(t)  # (T, 13)
        joints, root, forward, rot = q.joints, q.root_position, q.root_facing, q.root_rotation
        yaw = np.arctan2(forward[:, 1], forward[:, 0])
        nj = len(BODY_JOINTS)

        # J: the body joints and their axes in the current root frame
        position_root = to_root_frame(joints[:, :nj], root, rot)
        j_values = {
            "J.position": position_root,
            "J.forward": directions_to_root_frame(q.joint_forward, rot),
            "J.up": directions_to_root_frame(q.joint_up, rot),
            "J.velocity": directions_to_root_frame(q.joint_velocity, rot),
        }

        # T: the root over the keys, and the styles
        traj_pos = to_root_frame(root[keys], root, rot)[..., :2]  # (T, 13, 2)
        traj_dir = directions_to_root_frame(forward[keys], rot)[..., :2]
        t_values = {"T.position": traj_pos, "T.direction": traj_dir, "T.styles": q.styles[keys]}

        # G: the goal over the keys
        g_values = {"G.position": to_root_frame(q.goal_position[keys], root, rot),
                    "G.direction": directions_to_root_frame(q.goal_direction[keys], rot),
                    "G.actions": q.goal_actions[keys]}

        # C: the hands relative to their current targets, then the local phases
        has_target = np.all(np.isfinite(q.hand_targets), axis=-1)  # (T, 2)
        hands = joints[:, list(HAND_JOINTS)]  # (T, 2, 3)
        relative = np.empty((t, 2, KEY_COUNT, 3))
        for h in range(2):
            # (hand at the key - current target) in the current root frame: R_t^T (p_k - g_t)
            rel = to_root_frame(hands[keys, h], q.hand_targets_scene[:, h], rot)
            relative[:, h] = np.where(has_target[:, h, None, None], rel, 0.0)
        key_phases = q.local_phases[keys]  # (T, 13, 2, W)
        names = [h.split("_")[0] for h in HANDS]
        c_values = {f"C.hand_points.{n}": relative[:, h] for h, n in enumerate(names)}
        c_values.update({f"C.local_phases.{n}": key_phases[:, :, h] for h, n in enumerate(names)})

        # the ControlNet input
        future = list(FUTURE_KEYS)
        scale = np.asarray(CONTROL_TRAJECTORY_SCALE)[None, :, None]
        cn_values = {"joint_positions": position_root}
        cn_values.update({f"hand_trajectories.{n}": relative[:, h, future] * scale for h, n in enumerate(names)})
        cn_values.update({f"local_phases.{n}": key_phases[:, future, h] for h, n in enumerate(names)})

        blocks = {name: lay_out(self._blocks[name], values, t)
                  for name, values in (("J", j_values), ("T", t_values), ("G", g_values), ("C", c_values))}
        blocks["I"], blocks["E"] = self._sensors(root, yaw)
        return CouchFeatures(
            layouts=self.layouts, **blocks,
            controlnet=lay_out(self.layouts.controlnet_input, cn_values, t),
            labels=q.labels.astype(np.float32), time=m.time.copy(), valid=m.valid.copy(),
            root_position=root, root_rotation=rot, hand_contacts=q.hand_contacts, hand_targets=q.hand_targets,
            resampled=q.resampled)

    def _phases(self, contacts: np.ndarray, seated: np.ndarray) -> np.ndarray:
        """(T, 2) hand contacts -> (T, 2, W) local phases at 30 fps, the settings' representation."""
        if self.settings.phases == "ramp":
            first = int(np.argmax(seated)) if seated.any() else None
            out = local_phases(contacts, SERIES_FPS, method="ramp", first_sitting_frame=first)
        else:
            out = local_phases(contacts, SERIES_FPS, method="starke", settings=self.settings.phase_settings)
        return out.reshape(len(contacts), 2, self.phase_width)

    def _sensors(self, root: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(I (T, 2048), E (T, 2034)) float32, sensed SENSOR_CHUNK_FRAMES frames at a time."""
        t = len(root)
        inter = np.empty((t, self.interaction.size), dtype=np.float32)
        env = np.empty((t, self.environment.size), dtype=np.float32)
        for a in range(0, t, SENSOR_CHUNK_FRAMES):
            b = min(t, a + SENSOR_CHUNK_FRAMES)
            inter[a:b] = self.interaction.sense(root[a:b], root_yaw=yaw[a:b]).reshape(b - a, -1)
            env[a:b] = self.environment.sense(root[a:b], root_yaw=yaw[a:b]).reshape(b - a, -1)
        return inter, env


def motion_features(motion: Motion, chair: ChairMesh, *, hand_contacts=None, hand_targets=None,
                    settings: FeatureSettings | None = None) -> CouchFeatures:
    """The features of one take: FeatureExtractor(chair, settings).features(...). Build the extractor
    once and call ``features`` per take when a chair has several takes."""
    return FeatureExtractor(chair, settings).features(motion, hand_contacts=hand_contacts, hand_targets=hand_targets)


assert CURRENT_KEY == KEY_COUNT // 2 and KEY_FRAME_OFFSETS[CURRENT_KEY] == 0, "the current key is the middle one"

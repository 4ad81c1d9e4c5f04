"""COUCH synthesis: a person who starts from a recorded or a standing pose, goes to a chair, sits and
puts the hands on chosen contacts, rolled out by PoseNet and ControlNet at 30 fps.

Why this module: the networks (synth.networks) predict one frame from the one before; synth.rollout
turns a prediction back into the next frame's state and inputs. What makes a motion of that step is
here: the request (the chair, a series of contact goals, the start, the length, the seed), the
contacts (given, or sampled by ContactNet, and projected onto the chair by synth.contact's 10 cm
rule), the run-time blending of couch.md's "Runtime loop at 30 fps" that needs no IK, the series of
goals, and the synthesized frames as a body.motion.Motion.

The loop, per frame t (its state, in the scene, and its three inputs):
1. ControlNet.step on the normalised ControlNet input, the LSTM state carried from the frame before
   (zeros at the start, as at the start of every training window); its output denormalised.
2. PoseNet on the normalised PoseNet input and gating input; its output denormalised.
3. ``runtime_blend`` on PoseNet's output, in frame t's root frame (the frame the output is written in;
   every blend below is a lerp or a slerp, so it gives the same in the scene):
   - styles, actions and contacts clamped to [0, 1] (the published runtime clamps them);
   - joint positions 50/50 between the previous position advanced by the predicted velocity and the
     predicted position (``blend_joint_positions``);
   - trajectory keys 7-12 blended toward the inverse trajectory (the root as predicted relative to the
     goal) the closer the key is to the goal: weight ((k - 6) / 7) ** (d ** 2), d the key's ground
     distance to the goal (``trajectory_goal_weights``; the published runtime's; key 6 is the root of
     the next frame and stays as predicted). The inverse trajectory is placed on frame t's goal, as
     the published runtime places it (synth.rollout decodes it on the predicted goal of t + 1 for
     the record; with a goal that stands still the two are one);
   - goal keys eased from frame t's goal toward the predicted one: per key k the weight
     ((5 k + 1) / 61) ** 2 (the published TimeSeries.GetWeight1byN1(sample, 2)) times the network
     control of the command (``network_control``: 0.1 idle, 0.25 walk, 0.9 sit, the published
     runtime's per-signal NetworkControl). The command is the goal G below: its actions at the
     current key (sit, 0.9, for the chair's sitting goal).
4. synth.rollout.next_inputs with frame t + 1's hand targets -> frame t + 1's state, body and inputs.

The goal G (PoseNet's G input) at run time is the chair's sitting goal, written as
synth.features.goals writes it for a seated take (the chair frame's origin with the chair's forward
axis, action sit) at all 13 keys; it replaces the start state's own goal, so the first frame's
inputs already ask for the chair. From there the goal evolves as step 3 eases it. A caller may give
another goal instead (``SynthesisRequest.goal``, a ``RuntimeGoal``: a scene position, a facing and
the idle, walk, sit weights), held at all 13 keys in its place, e.g. where a recording goes next
and what it does there (jobs/fill.py); its actions are then the command.

Hand targets and the series of goals. Every goal of the request (``ContactGoal``) holds a point per
hand in the chair frame, None (ContactNet proposes it) or FREE (that hand has none). The points go
through synth.contact.project_contacts: one within 10 cm of the surface is snapped onto it, a
farther one is dropped and the report says how far it was; a goal left without a point is skipped;
when no point is left at all, UsageError. A goal's targets become active once the character sits:
the next frame's predicted sit style at its current key above SIT_ACTIVATION (0.1; the published
runtime's "Sit > 0.1", and the features' rule: hand targets from the first seated frame on,
synth.labels); before, the hands have no target, as in every training take before it sits. Once
active they stay. The series moves on when every hand of the current goal is within REACH_M (0.2 m,
couch.md) of its target (``goal_reached``): the next frame gets the next goal's targets; the last
goal stays. The report gives the frame each goal was reached at. An empty series (``contacts=()``)
gives no hand a target at any frame, as in a training take without hand contacts: the goal alone
drives the run.

Starts. A recorded Motion's LAST frame starts the rollout: its last START_WINDOW_S seconds are put on
a 30 fps grid that ends exactly at its last frame (Motion.at_times; sliced as it is when already at
30 fps), and synth.rollout.recorded_take / start_state give that frame's state (the past second from
the recording, the future keys held at the last frame, as the features hold them), with the hand
targets replaced by the run's. Without a recording, ``standing_take``: the character's skeleton
(body.skeleton.skeleton_from_height(1.75) unless one is given) in a neutral standing pose (SMPL's
rest pose upright on the floor, the arms lowered from the T-pose by ARMS_DOWN_RAD at the shoulders
and the elbows bent by ELBOW_BEND_RAD) held still for 31 frames (1 s + the current frame, so that
the past keys are the same pose) STANDING_DISTANCE_M (2 m) in front of the chair's origin along its
forward axis, facing the chair; its last frame starts the rollout as a recording's would. A recorded
start's character has the recording's bone lengths (body.retarget.skeleton_from_motion over its last
START_WINDOW_S seconds) unless a skeleton is given. A start frame with a joint inside the chair mesh
is refused. The first synthesized frame is one frame (1/30 s) after the start frame: its time is the
start's + 1/30 s (the standing take's last frame counts as -1/30 s, so a standing start's first
frame is at 0 s).

Local phases before a target (``synthesize(..., phases_without_target=...)``, ours). ControlNet runs
from the first frame, but a hand's target becomes active only once the character sits; until then
its predicted hand trajectories are zero (as the features write them), and by default its predicted
local phases are zero too ("zero"). In the training features a hand carries no local phase on 97.7%
of the frames before its first target (the CMU clips and 300 procedural takes of the shipped
model's data: amplitude 0 where no contact changes within the phase window), but ControlNet, rolled
out on its own output for seconds before any target, predicts phases there that PoseNet has never
seen beside zero hand points: with the predicted phases ("predicted", the networks' raw loop) the
earlier shipped model's (paper sizes, 3 PoseNet epochs) COUCH rollouts walked away from the chair
(distance to contact 58-288 cm on six held-out procedural takes); with zero phases the same networks
came within 7-36 cm. The compact model's ControlNet (40 epochs) predicts nearly no phase there, and
the two give the same to 0.1 cm on 16 held-out takes.

Control modes (``synthesize(..., control=...)``, CONTROL_MODES), the supplementary's table-3 methods.
The series, the activation of the targets and the report are the same in every mode; what differs
is the hand control that reaches PoseNet's C block (and, through C, its gating input):
- "controlnet" (COUCH): the loop above.
- "none" (the PoseNet baseline, "a vanilla PoseNet without conditioning on the contacts"): ControlNet
  is not run and C carries no control, as C is in a training take whose hands never have a target
  nor a contact (synth.features: hand points zero without a target; local phases zero, which both
  phase methods give a hand that never touches: the starke fit has amplitude 0, the ramp has no key
  frame after the first sitting one). So the state's control holds no target, zero hand
  trajectories and zero local phases, past and future, from the start frame on. The targets still
  activate and are reached as above (the result's hand_targets, goal and report say so), only
  PoseNet never sees them. Same trained PoseNet: the paper's baseline may have been trained
  without C; the project has one PoseNet and feeds it the C of a take without contacts.
- "straight" (PoseNet+, "a straight line from hand to the contact instead of our control signal"):
  ControlNet is not run; the hand trajectories of frame s (C's keys 6-12, and the ControlNet input,
  unused) are the straight line from the hand's current point h (frame s's hand joint) to its
  target p, reached at the last key: key k (frame offset o_k = 0, 5, ..., 30) holds R_s^T (h - p)
  (1 - o_k / 30), R_s frame s's root rotation (``straight_hand_trajectories``); key 6 is the hand's
  own offset, key 12 zero. The line is drawn anew every frame from where the hand is, so it always
  asks for the contact one second ahead (a receding horizon with no velocity profile, which is the
  baseline's point). A hand without an active target has zero trajectories (as C). The local
  phases are zero, past and future (ControlNet predicts them; without it nothing at run time knows
  when a contact begins). C's past keys (0-5) are the real past hand points relative to the
  target, as in COUCH.

Not here: the post-processing IK (couch.md: foot locking and the 7 cm floor clearance, hand IK
toward an active contact within 0.5 m, pelvis IK when the pelvis contact exceeds 0.98) is
synth.ik.post_process_ik, passed as ``synthesize``'s ``post_process`` (a function from the raw
rollout to the raw rollout; synth.ik imports this module, so it is not imported here); the CLI jobs
are jobs/synth.py and jobs/eval.py.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
import torch

from body.motion import Motion
from body.retarget import skeleton_from_motion
from body.skeleton import JOINT_COUNT, JOINT_INDEX, REST_TO_WORLD, Skeleton, forward_kinematics, skeleton_from_height
from core.conventions import FOOT_CONTACTS
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_to_axis_angle
from fusion.align import RigidTransform, yaw_matrix
from synth.chair import ChairMesh
from synth.contact import PROJECTION_RADIUS_M, project_contacts
from synth.features import (
    FPS_TOLERANCE,
    HAND_JOINTS,
    STYLE_INDEX,
    FeatureExtractor,
    FeatureSettings,
    directions_to_root_frame,
    goals,
    to_root_frame,
)
from synth.labels import LABELS
from synth.layout import (
    CURRENT_KEY,
    FUTURE_KEYS,
    HANDS,
    KEY_COUNT,
    KEY_FRAME_OFFSETS,
    KEY_SAMPLES,
    SERIES_FPS,
    SERIES_SAMPLES,
    STYLES,
    CouchLayouts,
    Layout,
    couch_layouts,
)
from synth.networks import ContactNet, ControlNet, CouchNetworks, PoseNet
from synth.rollout import (
    PAST_FRAMES,
    ControlState,
    RolloutState,
    RolloutStep,
    check_phases_without_target,
    decode_controlnet,
    decode_posenet,
    frame_inputs,
    next_inputs,
    pose_from_joints,
    recorded_take,
    start_state,
)
from synth.targets import HAND_NAMES, contactnet_pairs

# ---- settings ------------------------------------------------------------------------------------------
REACH_M = 0.2  # couch.md: the next contact of a series when the hand comes within 0.2 m of the current one
JOINT_BLEND = 0.5  # couch.md: joint positions 50/50 between the advanced previous and the predicted
NETWORK_CONTROL = {"idle": 0.1, "walk": 0.25, "sit": 0.9}  # couch.md / the published runtime's per-signal weights
GOAL_KEY_WEIGHT_POWER = 2.0  # the published runtime's TimeSeries.GetWeight1byN1(sample, 2f)
SIT_ACTIVATION = 0.1  # hand targets become active once the sit style exceeds this (the published "Sit > 0.1")
STANDING_DISTANCE_M = 2.0  # the standing start: this far in front of the chair, facing it
STANDING_HEIGHT_M = 1.75  # the default character when neither a recording nor a skeleton says otherwise
STANDING_TAKE_FRAMES = PAST_FRAMES + 1  # one still second and the current frame
ARMS_DOWN_RAD = 1.4  # the shoulders' turn from SMPL's T-pose down to the sides (about 80 degrees)
ELBOW_BEND_RAD = 0.3  # a relaxed elbow
START_WINDOW_S = 3.0  # the part of a recording its start state is built from: its past second and the
# onsets before it (the global phase), the runs its labels need (0.2 s); the rest is not read
ANKLE_ON_FLOOR = 0.5  # a predicted ankle contact above this puts that foot's heel and toe on the floor
DEFAULT_SECONDS = 5.0
PROVENANCE_NAMES = ("synthesized",)
SOURCE = "COUCH synthesis"
FREE = "free"  # a ContactGoal hand with no contact (None: ContactNet proposes one)
FLAT_M = 1e-6  # a shorter levelled direction has no facing on the ground
CONTROL_MODES = ("controlnet", "none", "straight")  # COUCH, the PoseNet baseline, PoseNet+ (module docstring)

assert tuple(NETWORK_CONTROL) == tuple(STYLES), "the network control weights follow the styles' order"
assert tuple(HAND_NAMES) == ("right", "left") and len(HANDS) == 2, "hands are right, then left"


# ---- the request -----------------------------------------------------------------------------------------
def _hand_point(value, what: str):
    """A ContactGoal hand: None, FREE or a finite (3,) chair-frame point (read-only float64)."""
    if value is None or (isinstance(value, str) and value == FREE):
        return value
    if isinstance(value, str):
        raise UsageError(f"{what} must be a point (x, y, z), None (sampled) or {FREE!r}, not {value!r}")
    return _vector3(value, what)


def _vector3(value, what: str) -> np.ndarray:
    """A finite (3,) vector as a read-only float64 array (a point, a direction, action weights)."""
    try:
        v = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise UsageError(f"{what} must be three numbers (x, y, z), not {type(value).__name__}") from None
    if v.shape != (3,):
        raise UsageError(f"{what} must be three numbers (x, y, z), not shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{what} is not finite: {v.tolist()}")
    v.setflags(write=False)
    return v


@dataclass(frozen=True)
class ContactGoal:
    """One goal of a series: per hand a chair-frame point (m), None (ContactNet proposes it) or FREE
    (the hand has no contact in this goal). The default asks ContactNet for both hands."""

    right: object = None
    left: object = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "right", _hand_point(self.right, "the right hand's contact"))
        object.__setattr__(self, "left", _hand_point(self.left, "the left hand's contact"))
        if all(isinstance(h, str) for h in self.hands):
            raise UsageError(f"a contact goal needs at least one hand's contact (a point or None to sample it), not "
                             f"both {FREE!r}")

    @property
    def hands(self) -> tuple:
        """(right, left)."""
        return self.right, self.left

    @property
    def sampled(self) -> bool:
        """Whether ContactNet proposes a hand of this goal."""
        return any(h is None for h in self.hands)


def _goal(value, index: int) -> ContactGoal:
    if isinstance(value, ContactGoal):
        return value
    if isinstance(value, (tuple, list)) and len(value) == 2:
        return ContactGoal(*value)
    raise UsageError(f"contact goal {index + 1} must be a ContactGoal or a (right, left) pair, not "
                     f"{type(value).__name__}")


@dataclass(frozen=True)
class RuntimeGoal:
    """The run-time goal G a caller gives instead of the chair's sitting goal (module docstring), in
    the scene. position (3,) m: where to go, as synth.features.goals writes it (the root, on the
    floor, of the frame the person ends up in; the chair frame's origin for sitting); direction (3,):
    the facing to arrive with (any length with a part on the ground); actions (3,): the idle, walk,
    sit weights in [0, 1] with a positive sum (the features write them one-hot), which are also the
    command (``network_control``). It is held at all 13 keys of the start frame (``keys``)."""

    position: object
    direction: object
    actions: object

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vector3(self.position, "the goal's position"))
        object.__setattr__(self, "direction", _vector3(self.direction, "the goal's direction"))
        object.__setattr__(self, "actions", _vector3(self.actions, "the goal's actions"))
        if np.linalg.norm(self.direction[:2]) < FLAT_M:
            raise UsageError(f"the goal's direction {self.direction.tolist()} is vertical, so it gives no facing on "
                             f"the ground")
        a = self.actions
        if np.any(a < 0) or np.any(a > 1) or a.sum() <= 0:
            raise UsageError(f"the goal's actions must be {len(STYLES)} weights (idle, walk, sit) in [0, 1] with a "
                             f"positive sum, not {a.tolist()}")

    def keys(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions, directions, actions) (13, 3) scene: the goal at every key, as ``sitting_goal``."""
        return tuple(np.repeat(np.asarray(a)[None], KEY_COUNT, axis=0) for a in (self.position, self.direction,
                                                                                 self.actions))


@dataclass(frozen=True)
class SynthesisRequest:
    """What to synthesize.

    chair: the synth.chair.ChairMesh; its placement maps the chair frame into the scene (identity:
    the scene frame is the chair frame); chair_pose, when given, replaces that placement. contacts:
    the series of ContactGoal (or (right, left) pairs) in the chair frame, reached in order. start: a
    recorded Motion in the scene whose LAST frame starts the rollout, or None for the standing start.
    An empty series (()) gives no hand a target. seconds: the length of the synthesized motion (> 0;
    round(seconds * 30) frames, at least one). seed: ContactNet's draws. skeleton: the character's
    (None: the recording's, by inverting its FK, body.retarget.skeleton_from_motion; without a
    recording skeleton_from_height(1.75)). goal: the run-time goal G (a RuntimeGoal in the scene;
    None: the chair's sitting goal, ``sitting_goal``).
    """

    chair: ChairMesh
    contacts: tuple = (ContactGoal(),)
    start: Motion | None = None
    seconds: float = DEFAULT_SECONDS
    seed: int = 0
    chair_pose: RigidTransform | None = None
    skeleton: Skeleton | None = None
    goal: RuntimeGoal | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.chair, ChairMesh):
            raise UsageError(f"the chair must be a triangle mesh (synth.chair.ChairMesh), not "
                             f"{type(self.chair).__name__}")
        if self.chair_pose is not None:
            if not isinstance(self.chair_pose, RigidTransform):
                raise UsageError(f"chair_pose must be a fusion.align.RigidTransform, not {type(self.chair_pose).__name__}")
            object.__setattr__(self, "chair", replace(self.chair, placement=self.chair_pose))
        if isinstance(self.contacts, ContactGoal):
            object.__setattr__(self, "contacts", (self.contacts,))
        if not isinstance(self.contacts, Sequence) or isinstance(self.contacts, str):
            raise UsageError("contacts must be a series of contact goals (empty: no hand has a target)")
        object.__setattr__(self, "contacts", tuple(_goal(g, i) for i, g in enumerate(self.contacts)))
        if self.start is not None and not isinstance(self.start, Motion):
            raise UsageError(f"the start must be a body.motion.Motion or None (standing), not {type(self.start).__name__}")
        s = self.seconds
        if isinstance(s, bool) or not isinstance(s, (int, float, np.integer, np.floating)) or not np.isfinite(s) or s <= 0:
            raise UsageError(f"seconds must be a positive number of seconds to synthesize, not {s!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise UsageError(f"the seed must be an integer >= 0, not {self.seed!r}")
        if self.skeleton is not None and not isinstance(self.skeleton, Skeleton):
            raise UsageError(f"the skeleton must be a body.skeleton.Skeleton, not {type(self.skeleton).__name__}")
        if self.goal is not None and not isinstance(self.goal, RuntimeGoal):
            raise UsageError(f"the goal must be a RuntimeGoal or None (the chair's sitting goal), not "
                             f"{type(self.goal).__name__}")

    @property
    def frames(self) -> int:
        """The number of synthesized frames: round(seconds * 30), at least one."""
        return max(1, round(float(self.seconds) * SERIES_FPS))


# ---- the result ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ContactOutcome:
    """What became of one hand's contact of one goal. goal: its index in the request (0-based); hand:
    "right" or "left"; source: "given" or "sampled"; proposed (3,) chair frame; point (3,) the
    projected point on the surface (chair frame) or None where dropped; distance_m: the proposal's
    distance to the surface; message: why it was dropped ("" where kept)."""

    goal: int
    hand: str
    source: str
    proposed: np.ndarray
    point: np.ndarray | None
    distance_m: float
    message: str

    @property
    def kept(self) -> bool:
        return self.point is not None

    def to_dict(self) -> dict:
        return {"goal": self.goal, "hand": self.hand, "source": self.source, "proposed": self.proposed.tolist(),
                "point": None if self.point is None else self.point.tolist(), "distance_m": self.distance_m,
                "kept": self.kept, "message": self.message}


@dataclass(frozen=True)
class GoalOutcome:
    """One goal of the series. goal: its index in the request; targets (2, 3) chair frame, right then
    left, NaN rows for a hand without one; skipped: every contact of it was dropped; active_frame,
    reached_frame: the output frames its targets became active and every hand came within REACH_M
    of them (None: not within the synthesized frames)."""

    goal: int
    targets: np.ndarray
    skipped: bool
    active_frame: int | None
    reached_frame: int | None

    def to_dict(self, start_time_s: float) -> dict:
        def time(frame):
            return None if frame is None else start_time_s + (frame + 1) / SERIES_FPS
        return {"goal": self.goal, "targets": [None if not np.all(np.isfinite(t)) else t.tolist() for t in self.targets],
                "skipped": self.skipped, "active_frame": self.active_frame, "active_time_s": time(self.active_frame),
                "reached_frame": self.reached_frame, "reached_time_s": time(self.reached_frame)}


@dataclass(frozen=True)
class SynthesisReport:
    """contacts: every hand contact of every goal (ContactOutcome); goals: the series (GoalOutcome);
    frames and seconds synthesized; start: "recorded" or "standing"; start_time_s: the start frame's
    time; seed; messages: one sentence per dropped contact or skipped goal."""

    contacts: tuple[ContactOutcome, ...]
    goals: tuple[GoalOutcome, ...]
    frames: int
    seconds: float
    start: str
    start_time_s: float
    seed: int
    messages: tuple[str, ...]

    def to_dict(self) -> dict:
        return {"frames": self.frames, "seconds": self.seconds, "fps": SERIES_FPS, "start": self.start,
                "start_time_s": self.start_time_s, "seed": self.seed,
                "contacts": [c.to_dict() for c in self.contacts],
                "goals": [g.to_dict(self.start_time_s) for g in self.goals], "messages": list(self.messages)}


@dataclass(frozen=True)
class SynthesisResult:
    """motion: the synthesized frames at 30 fps in the scene (provenance "synthesized"; foot contacts
    from the predicted ankle contacts); contact_labels (N, 5) the predicted contacts in [0, 1],
    synth.labels.LABELS order; hand_targets (N, 2, 3) scene, the active targets (NaN: none); goal
    (N,) the request's index of the goal whose targets each frame has (-1 before any is active);
    report."""

    motion: Motion
    contact_labels: np.ndarray
    hand_targets: np.ndarray
    goal: np.ndarray
    report: SynthesisReport


@dataclass(frozen=True)
class RawRollout:
    """The frames as the networks and the blending made them, before any post-processing: poses (N,
    72), trans (N, 3), joints (N, 24, 3) scene; contacts (N, 5); hand_targets (N, 2, 3) scene (NaN:
    none); skeleton: the character's; chair: the placed chair."""

    poses: np.ndarray
    trans: np.ndarray
    joints: np.ndarray
    contacts: np.ndarray
    hand_targets: np.ndarray
    skeleton: Skeleton
    chair: ChairMesh


# ---- the run-time blending (pure) ------------------------------------------------------------------------
def blend_joint_positions(previous: np.ndarray, predicted: np.ndarray, velocity: np.ndarray, *,
                          fps: float = SERIES_FPS, weight: float = JOINT_BLEND) -> np.ndarray:
    """(n, 3) joint positions of frame t, the predicted positions and velocities (m/s) of t + 1, all
    in one frame -> lerp(previous + velocity / fps, predicted, weight): the previous pose advanced by
    the predicted velocity, half way to the predicted pose (couch.md), which damps the frame-to-frame
    jitter of an autoregressive prediction."""
    advanced = np.asarray(previous, dtype=np.float64) + np.asarray(velocity, dtype=np.float64) / fps
    return (1.0 - weight) * advanced + weight * np.asarray(predicted, dtype=np.float64)


def network_control(actions) -> float:
    """The share of the network's goal a command takes per frame: its action weights (idle, walk, sit)
    averaged over NETWORK_CONTROL (0.1, 0.25, 0.9); a one-hot command gives its own value."""
    a = np.asarray(actions, dtype=np.float64)
    if a.shape != (len(STYLES),) or not np.all(np.isfinite(a)) or np.any(a < 0) or a.sum() <= 0:
        raise UsageError(f"command actions must be {len(STYLES)} non-negative weights (idle, walk, sit) with a "
                         f"positive sum, not {a.tolist()}")
    return float(a @ np.array(list(NETWORK_CONTROL.values())) / a.sum())


def goal_key_weights(power: float = GOAL_KEY_WEIGHT_POWER) -> np.ndarray:
    """(13,) per key the weight ((sample + 1) / 61) ** power, its sample in the 61-sample series (key k
    at 5 k): near 0 for the oldest key, 1 for the last: the prediction moves the far future of the
    goal, hardly its past (the published TimeSeries.GetWeight1byN1)."""
    return ((np.asarray(KEY_SAMPLES, dtype=np.float64) + 1.0) / SERIES_SAMPLES) ** power


def slerp_directions(a: np.ndarray, b: np.ndarray, t) -> np.ndarray:
    """(..., n) directions (n = 2 or 3, any length but zero) and weights t (...) -> the unit direction
    a fraction t of the way from a to b along the great circle. Opposite directions turn about the
    up axis (3-D) or counter-clockwise (2-D)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    la, lb = np.linalg.norm(a, axis=-1, keepdims=True), np.linalg.norm(b, axis=-1, keepdims=True)
    if np.any(la < FLAT_M) or np.any(lb < FLAT_M):
        raise InputError("a direction to blend has no length")
    a, b = a / la, b / lb
    t = np.asarray(t, dtype=np.float64)[..., None]
    cos = np.clip(np.sum(a * b, axis=-1, keepdims=True), -1.0, 1.0)
    theta = np.arccos(cos)
    ortho = b - cos * a  # b's part perpendicular to a
    length = np.linalg.norm(ortho, axis=-1, keepdims=True)
    parallel = length <= 1e-9
    u = ortho / np.where(parallel, 1.0, length)
    if parallel.any():  # b along a (or against it): turn about the vertical, or about x where a is vertical
        if a.shape[-1] == 2:
            fallback = np.stack([-a[..., 1], a[..., 0]], axis=-1)
        else:
            fallback = np.cross(np.array([0.0, 0.0, 1.0]), a)
            weak = np.linalg.norm(fallback, axis=-1, keepdims=True) < 1e-6
            fallback = np.where(weak, np.cross(np.array([1.0, 0.0, 0.0]), a), fallback)
            fallback = fallback / np.linalg.norm(fallback, axis=-1, keepdims=True)
        u = np.where(parallel, fallback, u)
    return np.cos(t * theta) * a + np.sin(t * theta) * u


def ease_goal(current_position: np.ndarray, current_direction: np.ndarray, current_actions: np.ndarray,
              predicted_position: np.ndarray, predicted_direction: np.ndarray, predicted_actions: np.ndarray,
              weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per key (13) the goal eased from the current toward the predicted by that key's weight:
    positions lerped, directions slerped (unit), actions lerped and kept in [0, 1]."""
    w = np.asarray(weights, dtype=np.float64)
    cp, pp = np.asarray(current_position, dtype=np.float64), np.asarray(predicted_position, dtype=np.float64)
    ca, pa = np.asarray(current_actions, dtype=np.float64), np.asarray(predicted_actions, dtype=np.float64)
    position = cp + w[:, None] * (pp - cp)
    direction = slerp_directions(current_direction, predicted_direction, w)
    actions = np.clip(ca + w[:, None] * (pa - ca), 0.0, 1.0)
    return position, direction, actions


def trajectory_goal_weights(distances: np.ndarray) -> np.ndarray:
    """(7,) ground distances (m) of trajectory keys 6-12 to the goal -> (7,) weights ((k - 6) / 7) **
    (d ** 2) toward the inverse trajectory: 1 at the goal, falling with the square of the distance,
    more for farther keys; key 6 (the next root) 0."""
    d = np.asarray(distances, dtype=np.float64)
    if d.shape != (len(FUTURE_KEYS),) or not np.all(np.isfinite(d)) or np.any(d < 0):
        raise UsageError(f"distances must be {len(FUTURE_KEYS)} finite distances >= 0, not {d}")
    fraction = np.arange(len(FUTURE_KEYS)) / float(len(FUTURE_KEYS))
    out = fraction ** (d ** 2)
    out[0] = 0.0
    return out


def blend_trajectory(position: np.ndarray, direction: np.ndarray, inverse_position: np.ndarray,
                     inverse_direction: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(7, 2) trajectory ground positions and directions and the inverse trajectory's (same frame) ->
    per key lerped positions and slerped (unit) directions by ``weights`` (7,)."""
    w = np.asarray(weights, dtype=np.float64)
    p = np.asarray(position, dtype=np.float64)
    return p + w[:, None] * (np.asarray(inverse_position, dtype=np.float64) - p), \
        slerp_directions(direction, inverse_direction, w)


def _level_2d(direction: np.ndarray, what: str) -> np.ndarray:
    d = np.asarray(direction, dtype=np.float64)[:2]
    length = float(np.linalg.norm(d))
    if length < FLAT_M:
        raise InputError(f"{what} is vertical, so it has no facing on the ground")
    return d / length


BLENDED_PATHS = ("posture.position", "posture.velocity", "future_trajectory.position", "future_trajectory.direction",
                 "future_trajectory.styles", "inverse_trajectory.position", "inverse_trajectory.direction",
                 "goals.position", "goals.direction", "goals.actions", "contacts")


@lru_cache(maxsize=4)
def _output_indices(layout: Layout) -> dict[str, np.ndarray]:
    """{path: its indices in the PoseNet output, each occurrence's values in order} for BLENDED_PATHS
    (Layout.indices walks the layout on every call; the loop asks for them every frame)."""
    return {path: layout.indices(path) for path in BLENDED_PATHS}


def runtime_blend(layouts: CouchLayouts, state: RolloutState, posenet_output, command_actions) -> np.ndarray:
    """The denormalised PoseNet output of pair t (536,) -> the same with the run-time blending applied
    (module docstring, step 3), written in frame t's root frame as the output is. ``state`` is frame
    t's; ``command_actions`` (3,) the command's idle, walk, sit weights (``network_control``)."""
    out = layouts.posenet_output
    y = np.array(posenet_output.detach().cpu().numpy() if hasattr(posenet_output, "detach") else posenet_output,
                 dtype=np.float64)
    if y.shape != (out.total,):
        raise UsageError(f"the PoseNet output must be one frame's {out.total} values, not shape {y.shape}")
    index = _output_indices(out)
    pose = state.pose
    r, rot = pose.root_position[None], pose.root_rotation[None]

    def get(path: str, width: int) -> np.ndarray:
        return y[index[path]].reshape(-1, width)

    def put(path: str, values: np.ndarray) -> None:
        y[index[path]] = np.asarray(values).reshape(-1)

    for path in ("future_trajectory.styles", "goals.actions", "contacts"):
        put(path, np.clip(y[index[path]], 0.0, 1.0))

    previous = to_root_frame(pose.joint_positions[None], r, rot)[0]
    put("posture.position", blend_joint_positions(previous, get("posture.position", 3), get("posture.velocity", 3)))

    # trajectory keys toward the inverse trajectory, placed on frame t's goal (its current key, levelled)
    goal_position = to_root_frame(pose.goal_position[None], r, rot)[0]  # (13, 3)
    goal_direction = directions_to_root_frame(np.ascontiguousarray(pose.goal_direction)[None], rot)[0]
    origin = goal_position[CURRENT_KEY, :2]
    c, s = _level_2d(goal_direction[CURRENT_KEY], "the goal's direction")
    goal_axes = np.array([[c, -s], [s, c]])
    trajectory = get("future_trajectory.position", 2)
    distances = np.linalg.norm(trajectory - goal_position[list(FUTURE_KEYS), :2], axis=-1)
    position, direction = blend_trajectory(
        trajectory, get("future_trajectory.direction", 2),
        get("inverse_trajectory.position", 2) @ goal_axes.T + origin,
        get("inverse_trajectory.direction", 2) @ goal_axes.T, trajectory_goal_weights(distances))
    put("future_trajectory.position", position)
    put("future_trajectory.direction", direction)

    # the goal eased toward the prediction
    eased = ease_goal(goal_position, goal_direction, pose.goal_actions, get("goals.position", 3),
                      get("goals.direction", 3), get("goals.actions", len(STYLES)),
                      goal_key_weights() * network_control(command_actions))
    for path, values in zip(("goals.position", "goals.direction", "goals.actions"), eased):
        put(path, values)
    return y


# ---- the baselines' hand control (pure) ------------------------------------------------------------------
def straight_hand_trajectories(hand_points: np.ndarray, targets: np.ndarray, root_rotation: np.ndarray) -> np.ndarray:
    """(2, 7, 3): per hand the straight line from its point to its target at keys 6-12, as (hand point -
    target) in the root axes (what ControlState.hand_trajectories holds): key k at frame offset o_k
    (0, 5, ..., 30) is R^T (h - p) (1 - o_k / 30), so key 6 is where the hand is and key 12 on the
    target. hand_points, targets (2, 3) scene (a target row NaN: that hand has none, and zeros);
    root_rotation (3, 3) root -> scene."""
    h = np.asarray(hand_points, dtype=np.float64)
    p = np.asarray(targets, dtype=np.float64)
    rot = np.asarray(root_rotation, dtype=np.float64)
    if h.shape != (len(HANDS), 3) or p.shape != (len(HANDS), 3) or rot.shape != (3, 3):
        raise UsageError(f"hand points and targets must be (2, 3) and the root rotation (3, 3), not {h.shape}, "
                         f"{p.shape} and {rot.shape}")
    has = np.all(np.isfinite(p), axis=-1)
    offset = directions_to_root_frame((h - np.where(has[:, None], p, h))[None], rot[None])[0]  # (2, 3)
    remaining = 1.0 - np.array([KEY_FRAME_OFFSETS[k] for k in FUTURE_KEYS], dtype=np.float64) / KEY_FRAME_OFFSETS[-1]
    return np.where(has[:, None, None], offset[:, None, :] * remaining[None, :, None], 0.0)


def baseline_control(control: ControlState, root_rotation: np.ndarray, mode: str) -> ControlState:
    """A frame's control state as the baseline ``mode`` feeds PoseNet (module docstring, "Control
    modes"): "none" without targets, hand trajectories or local phases; "straight" with the straight
    line to the targets (``straight_hand_trajectories``) and no local phases; "controlnet" as it is."""
    if mode == "controlnet":
        return control
    if mode not in CONTROL_MODES:
        raise UsageError(f"control must be one of {', '.join(CONTROL_MODES)}, not {mode!r}")
    targets = control.hand_targets if mode == "straight" else np.full_like(control.hand_targets, np.nan)
    trajectories = (straight_hand_trajectories(control.hand_points, targets, root_rotation) if mode == "straight"
                    else np.zeros_like(control.hand_trajectories))
    return replace(control, hand_targets=targets, hand_trajectories=trajectories,
                   local_phases=np.zeros_like(control.local_phases),
                   past_local_phases=np.zeros_like(control.past_local_phases))


def scene_targets(chair: ChairMesh, chair_points: np.ndarray) -> np.ndarray:
    """(2, 3) chair-frame hand targets (NaN rows: none) -> the scene, NaN rows kept (as
    synth.rollout.next_inputs places them)."""
    p = np.asarray(chair_points, dtype=np.float64)
    has = np.all(np.isfinite(p), axis=-1)[:, None]
    return np.where(has, chair.to_scene(np.where(has, p, 0.0)), np.nan)


def baseline_step(extractor: FeatureExtractor, skeleton: Skeleton, state: RolloutState, posenet_output,
                  chair_targets: np.ndarray, mode: str) -> RolloutStep:
    """synth.rollout.next_inputs for a baseline ``mode`` ("none" or "straight"): PoseNet's decoded
    prediction, its body, and a control state that no ControlNet output made (``baseline_control``
    on the decoding of an all-zero ControlNet output, whose trajectories and phases are zero) ->
    frame s's state, body and inputs."""
    layouts = extractor.layouts
    decoded = decode_posenet(layouts, state, posenet_output)
    pose = decoded.state
    body = pose_from_joints(skeleton, pose.joint_positions, pose.joint_forward, pose.joint_up)
    nothing = np.zeros(layouts.controlnet_output.total)
    control = decode_controlnet(layouts, state, nothing, hand_points=body.joints[list(HAND_JOINTS)],
                                hand_targets=scene_targets(extractor.chair, chair_targets))
    new = RolloutState(pose, baseline_control(control, pose.root_rotation, mode))
    return RolloutStep(new, body, decoded, frame_inputs(extractor, new))


# ---- the series of goals (pure) --------------------------------------------------------------------------
def goal_reached(hand_points: np.ndarray, targets: np.ndarray, *, reach_m: float = REACH_M) -> bool:
    """Whether every hand with a target (a finite row of ``targets`` (2, 3)) has its point (2, 3), same
    frame, within ``reach_m`` of it; False without any target."""
    p = np.asarray(hand_points, dtype=np.float64)
    t = np.asarray(targets, dtype=np.float64)
    if p.shape != (len(HANDS), 3) or t.shape != (len(HANDS), 3):
        raise UsageError(f"hand points and targets must be (2, 3), not {p.shape} and {t.shape}")
    has = np.all(np.isfinite(t), axis=-1)
    if not has.any():
        return False
    return bool(np.all(np.linalg.norm(p[has] - t[has], axis=-1) <= reach_m))


def next_goal(index: int, goal_count: int, reached: bool) -> int:
    """The goal the next frame works on: the next one once the current is reached; the last stays."""
    if not 0 <= index < goal_count:
        raise UsageError(f"goal {index} is not one of the {goal_count} goals")
    return min(index + 1, goal_count - 1) if reached else index


# ---- contacts --------------------------------------------------------------------------------------------
def contactnet_condition(extractor: FeatureExtractor) -> np.ndarray:
    """(2048,) float32: ContactNet's input for the extractor's chair, built by synth.targets.contactnet_pairs
    (the function the training pairs come from) for one seated frame with no hand contact."""
    inputs, _, _, _ = contactnet_pairs(extractor, np.ones(1, bool), np.zeros((1, len(HANDS)), bool),
                                       np.full((1, len(HANDS), 3), np.nan))
    return inputs[0]


def sample_contacts(contactnet: ContactNet, extractor: FeatureExtractor, count: int,
                    generator: torch.Generator) -> np.ndarray:
    """(count, 2, 3) chair frame: ``count`` proposals of both hands' contacts, z drawn from
    ``generator`` (ContactNet.sample), denormalised and read by the ContactNet output layout."""
    layout = extractor.layouts.contactnet_output
    condition = torch.from_numpy(np.repeat(contactnet_condition(extractor)[None], count, axis=0))
    with _inference([contactnet]):
        y = contactnet.denormalise_output(contactnet.sample(contactnet.normalise_input(condition), generator=generator))
    y = y.double().numpy()
    points = np.stack([layout.take(y, f"targets.{name}") for name in HAND_NAMES], axis=1)
    if not np.all(np.isfinite(points)):
        raise InputError("ContactNet proposed a non-finite contact: its checkpoint is bad")
    return points


def resolve_contacts(chair: ChairMesh, request_goals: Sequence[ContactGoal], sampled: np.ndarray | None, *,
                     radius_m: float = PROJECTION_RADIUS_M) -> tuple[np.ndarray, tuple[ContactOutcome, ...]]:
    """Every goal's points through synth.contact.project_contacts. ``sampled`` (G, 2, 3): ContactNet's
    proposals for the hands a goal leaves to it (None when no goal does). Returns (targets (G, 2, 3)
    chair frame, NaN rows for a hand without a contact, the outcomes of every proposal)."""
    proposals, where = [], []
    for g, goal in enumerate(request_goals):
        for h, value in enumerate(goal.hands):
            if isinstance(value, str):
                continue
            if value is None:
                if sampled is None:
                    raise UsageError(f"goal {g + 1} asks ContactNet for its {HAND_NAMES[h]} hand's contact, but "
                                     f"no proposals were drawn")
                proposals.append(sampled[g, h])
                where.append((g, h, "sampled"))
            else:
                proposals.append(value)
                where.append((g, h, "given"))
    names = tuple(f"the {HAND_NAMES[h]} hand's {source} contact of goal {g + 1}" for g, h, source in where)
    projected = project_contacts(chair, np.array(proposals, dtype=np.float64).reshape(-1, 3), radius_m=radius_m,
                                 names=names)
    targets = np.full((len(request_goals), len(HANDS), 3), np.nan)
    outcomes, dropped = [], iter(projected.messages)
    for i, (g, h, source) in enumerate(where):
        kept = bool(projected.kept[i])
        point = projected.points[i].copy() if kept else None
        if kept:
            targets[g, h] = point
        outcomes.append(ContactOutcome(g, HAND_NAMES[h], source, np.array(proposals[i], dtype=np.float64), point,
                                       float(projected.distance_m[i]), "" if kept else next(dropped)))
    if not projected.kept.any():
        far = ", ".join(f"{o.hand} hand of goal {o.goal + 1} {100 * o.distance_m:.1f} cm" for o in outcomes)
        raise UsageError(f"every contact was dropped, each lying more than {100 * radius_m:g} cm from the chair's "
                         f"surface ({far}), so there is nothing to reach")
    return targets, tuple(outcomes)


# ---- the start ------------------------------------------------------------------------------------------
def _axis_angle(matrix: np.ndarray) -> np.ndarray:
    return quat_to_axis_angle(matrix_to_quat(np.asarray(matrix)[None]))[0]


def standing_take(chair: ChairMesh, skeleton: Skeleton, *, distance_m: float = STANDING_DISTANCE_M,
                  frames: int = STANDING_TAKE_FRAMES) -> Motion:
    """A still standing take (module docstring, "Starts"): ``skeleton`` upright on the floor in a
    neutral pose (arms lowered from the T-pose, elbows relaxed), its pelvis ``distance_m`` in front
    of the chair's origin along the chair's levelled forward axis, facing the chair, ``frames``
    frames at 30 fps from 0 s."""
    forward = _level_2d(chair.placement.rotation[:, 0], "the chair's forward axis")
    place = chair.placement.translation[:2] + distance_m * forward
    heading = float(np.arctan2(-forward[1], -forward[0]))  # toward the chair
    root = yaw_matrix(np.array(heading)) @ REST_TO_WORLD
    local = np.zeros((JOINT_COUNT, 3))
    local[0] = _axis_angle(root)
    local[JOINT_INDEX["left_shoulder"]] = [0.0, 0.0, -ARMS_DOWN_RAD]  # about the body's forward axis, down
    local[JOINT_INDEX["right_shoulder"]] = [0.0, 0.0, ARMS_DOWN_RAD]
    local[JOINT_INDEX["left_elbow"]] = [0.0, -ELBOW_BEND_RAD, 0.0]
    local[JOINT_INDEX["right_elbow"]] = [0.0, ELBOW_BEND_RAD, 0.0]
    poses = np.broadcast_to(local.reshape(1, -1), (frames, 3 * JOINT_COUNT)).copy()
    pelvis = root @ skeleton.rest_joints()[0]  # where the root rotation puts the pelvis, trans 0
    trans = np.array([place[0] - pelvis[0], place[1] - pelvis[1], skeleton.standing_trans()[2]])
    trans = np.broadcast_to(trans, (frames, 3)).copy()
    joints = np.array(forward_kinematics(skeleton, poses, trans).positions)
    return Motion(poses=poses, trans=trans, joints=joints, time=np.arange(frames) / SERIES_FPS,
                  mocap_framerate=float(SERIES_FPS), foot_contacts=np.ones((frames, len(FOOT_CONTACTS)), bool),
                  contact_source="given", source="standing start")


def recording_window(motion: Motion, seconds: float = START_WINDOW_S) -> Motion:
    """The last ``seconds`` of a recording at 30 fps, its last frame the recording's last: sliced where
    the recording is at 30 fps already, else sampled (Motion.at_times) on a grid ending there."""
    t = motion.time
    steps = np.diff(t)
    at_rate = len(t) > 1 and bool(np.all(np.abs(steps * SERIES_FPS - 1.0) <= FPS_TOLERANCE)) and \
        abs(motion.mocap_framerate / SERIES_FPS - 1.0) <= FPS_TOLERANCE
    count = int(np.floor(min(seconds, t[-1] - t[0]) * SERIES_FPS + 1e-9)) + 1
    if count < 2:
        raise InputError(f"the start motion spans {t[-1] - t[0]:.3f} s: a start needs at least two frames at "
                         f"{SERIES_FPS} fps")
    if at_rate:
        return motion.frames(slice(motion.frame_count - count, motion.frame_count))
    return motion.at_times(t[-1] - np.arange(count)[::-1] / SERIES_FPS, fps=float(SERIES_FPS))


def check_start_outside(chair: ChairMesh, joints: np.ndarray) -> None:
    """InputError naming the joints of the start frame (24, 3) scene that lie inside the chair mesh."""
    inside = chair.inside(chair.to_chair(np.asarray(joints, dtype=np.float64)))
    if inside.any():
        names = ", ".join(n for n, i in JOINT_INDEX.items() if inside[i])
        raise InputError(f"the start pose is inside the chair ({names} inside its mesh): start from a pose "
                         f"outside it")


def sitting_goal(chair: ChairMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions, directions, actions) (13, 3) scene: the chair's sitting goal at every key, as
    synth.features.goals writes the goal of a seated frame."""
    position, direction, actions = goals(chair, np.ones(1, bool), np.zeros((1, len(STYLES))), np.zeros((1, 3)),
                                         np.array([[1.0, 0.0, 0.0]]))
    return tuple(np.repeat(a, KEY_COUNT, axis=0) for a in (position, direction, actions))


def sits(sit_weight: float) -> bool:
    """Whether a sit style weight activates the hand targets (SIT_ACTIVATION, module docstring)."""
    return bool(sit_weight > SIT_ACTIVATION)


def start_rollout(extractor: FeatureExtractor, motion: Motion, targets: np.ndarray, *,
                  goal: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> tuple[RolloutState, bool]:
    """(the state of ``motion``'s last frame, whether the targets are active there): the recording's
    window (``recording_window``), its last frame's hand targets the run's ``targets`` (2, 3) chair
    frame where that frame is seated (sit style above SIT_ACTIVATION) and none where not, its goal
    ``goal`` ((13, 3) positions, directions, actions in the scene; None: the chair's sitting goal,
    ``sitting_goal``)."""
    window = recording_window(motion)
    last = window.frame_count - 1
    check_start_outside(extractor.chair, window.joints[last])
    given = np.full((window.frame_count, len(HANDS), 3), np.nan)
    given[last] = targets
    take = recorded_take(extractor, window, hand_targets=given)
    active = sits(take.styles[last, STYLE_INDEX["sit"]])
    if not active:
        take = recorded_take(extractor, window, hand_targets=np.full_like(given, np.nan))
    state = start_state(take, last)
    position, direction, actions = sitting_goal(extractor.chair) if goal is None else goal
    pose = replace(state.pose, goal_position=position, goal_direction=direction, goal_actions=actions)
    return RolloutState(pose, state.control), active


# ---- the networks ----------------------------------------------------------------------------------------
def _network_parts(networks) -> tuple[ContactNet | None, ControlNet, PoseNet]:
    """(contactnet or None, controlnet, posenet) of a CouchNetworks or a {name: module} mapping
    (synth.checkpoint.Checkpoint.networks), checked to be laid out alike and as this code lays out."""
    if isinstance(networks, CouchNetworks):
        parts = {"contactnet": networks.contactnet, "controlnet": networks.controlnet, "posenet": networks.posenet}
    elif isinstance(networks, Mapping):
        parts = dict(networks)
    else:
        raise UsageError(f"networks must be synth.networks.CouchNetworks or {{name: network}}, not "
                         f"{type(networks).__name__}")
    kinds = {"contactnet": ContactNet, "controlnet": ControlNet, "posenet": PoseNet}
    for name in ("controlnet", "posenet"):
        if parts.get(name) is None:
            raise UsageError(f"synthesis needs a {kinds[name].__name__}; the networks hold {', '.join(parts) or 'none'}")
    for name, module in parts.items():
        if name in kinds and module is not None and not isinstance(module, kinds[name]):
            raise UsageError(f"networks[{name!r}] must be a {kinds[name].__name__}, not {type(module).__name__}")
    present = {n: parts[n] for n in kinds if parts.get(n) is not None}
    versions = {n: (m.layouts.version, m.layouts.fingerprint()) for n, m in present.items()}
    posenet_layout = versions["posenet"]
    other = [n for n, v in versions.items() if v != posenet_layout]
    current = couch_layouts(present["posenet"].layouts.phases)
    if other or posenet_layout != (current.version, current.fingerprint()):
        described = ", ".join(f"{n} {v[0]}" for n, v in versions.items())
        raise UsageError(f"the networks are of another feature layout than each other or this code's "
                         f"({current.version}): {described}; use the three networks of one checkpoint")
    return present.get("contactnet"), present["controlnet"], present["posenet"]


@contextmanager
def _inference(modules):
    """Evaluation mode (no dropout), no autograd and torch's own CPU kernels for the block; the
    modules' modes and the oneDNN flag are restored. oneDNN off: its LSTM kernel took 11-23 ms for
    one step of ControlNet's LSTM (2 x 512) at batch 1 on one thread, ATen's 1.8 ms (measured on the
    project's CPU machine, torch 2.13). The run-time ControlNet step no longer calls nn.LSTM
    (synth.networks._lstm_cell_step); the flag stays for the other kernels, not re-measured."""
    modes = [m.training for m in modules]
    onednn = torch.backends.mkldnn.enabled
    try:
        for m in modules:
            m.eval()
        torch.backends.mkldnn.enabled = False
        with torch.inference_mode():
            yield
    finally:
        torch.backends.mkldnn.enabled = onednn
        for m, mode in zip(modules, modes):
            m.train(mode)


# ---- the loop --------------------------------------------------------------------------------------------
@dataclass
class _Series:
    """The goals' progress (mutable, inside one synthesize call)."""

    targets: np.ndarray  # (G, 2, 3) chair frame, NaN rows
    order: list[int]  # the request's indices of the goals not skipped, in order
    position: int = 0  # into order
    active: bool = False
    active_frame: dict[int, int] = field(default_factory=dict)
    reached_frame: dict[int, int] = field(default_factory=dict)

    @property
    def goal(self) -> int:
        return self.order[self.position]

    def goal_targets(self) -> np.ndarray:
        """(2, 3) chair frame: the current goal's targets, active or not (NaN: an empty series)."""
        return self.targets[self.goal] if self.order else np.full((len(HANDS), 3), np.nan)

    def chair_targets(self) -> np.ndarray:
        """(2, 3) chair frame: the current goal's targets when active, else NaN."""
        return self.targets[self.goal] if self.active else np.full((len(HANDS), 3), np.nan)


def synthesize(networks, request: SynthesisRequest, *, settings: FeatureSettings | None = None,
               post_process: Callable[[RawRollout], RawRollout] | None = None,
               control: str = "controlnet", phases_without_target: str = "zero") -> SynthesisResult:
    """The motion ``request`` asks for, rolled out by ``networks`` (CouchNetworks or a checkpoint's
    {name: network}; ContactNet only where a contact is sampled) as the module docstring says.
    settings: the features' (synth.features.FeatureSettings; its phases must be the networks').
    post_process: a step applied to the raw rollout before it becomes the Motion
    (synth.ik.post_process_ik: couch.md's post-processing IK; None applies nothing). control: the hand
    control PoseNet gets, one of CONTROL_MODES (module docstring, "Control modes"): "controlnet"
    (COUCH), "none" (the PoseNet baseline) or "straight" (PoseNet+). phases_without_target: "zero"
    or "predicted", the local phases of a hand that has no target yet (module docstring, "Local
    phases before a target"; the baselines have none either way)."""
    if not isinstance(request, SynthesisRequest):
        raise UsageError(f"the request must be a SynthesisRequest, not {type(request).__name__}")
    if not isinstance(control, str) or control not in CONTROL_MODES:
        raise UsageError(f"control must be one of {', '.join(CONTROL_MODES)}, not {control!r}")
    check_phases_without_target(phases_without_target)  # before any work, whatever the control mode
    contactnet, controlnet, posenet = _network_parts(networks)
    layouts = posenet.layouts
    settings = FeatureSettings(phases=layouts.phases) if settings is None else settings
    if not isinstance(settings, FeatureSettings) or settings.phases != layouts.phases:
        raise UsageError(f"the feature settings must be FeatureSettings of the networks' {layouts.phases} phases")
    chair = request.chair
    extractor = FeatureExtractor(chair, settings)

    # contacts: sampled where asked, projected, the series
    sampled = None
    if any(g.sampled for g in request.contacts):
        if contactnet is None:
            raise UsageError("a contact is to be sampled, but the networks hold no ContactNet")
        generator = torch.Generator().manual_seed(int(request.seed))
        sampled = sample_contacts(contactnet, extractor, len(request.contacts), generator)
    if request.contacts:
        targets, outcomes = resolve_contacts(chair, request.contacts, sampled)
    else:  # no hand has a target
        targets, outcomes = np.full((0, len(HANDS), 3), np.nan), ()
    kept = np.all(np.isfinite(targets), axis=-1).any(axis=-1)  # (G,)
    series = _Series(targets, [int(g) for g in np.flatnonzero(kept)])
    messages = [o.message for o in outcomes if o.message]
    messages += [f"goal {g + 1} is skipped: every contact of it was dropped" for g in np.flatnonzero(~kept)]

    # the start
    if request.start is None:
        skeleton = request.skeleton or skeleton_from_height(STANDING_HEIGHT_M)
        start_motion, start_kind, start_time = standing_take(chair, skeleton), "standing", -1.0 / SERIES_FPS
    else:
        # the bone lengths from the recording's last seconds as recorded (a long take would cost FK of every frame)
        recent = int(np.searchsorted(request.start.time, request.start.time[-1] - START_WINDOW_S))
        skeleton = request.skeleton or skeleton_from_motion(request.start.frames(slice(recent, None)))
        start_motion, start_kind, start_time = request.start, "recorded", float(request.start.time[-1])
    goal = sitting_goal(chair) if request.goal is None else request.goal.keys()
    state, active = start_rollout(extractor, start_motion, series.goal_targets(), goal=goal)
    series.active = active and bool(series.order)  # an empty series has nothing to activate
    if control != "controlnet":
        state = RolloutState(state.pose, baseline_control(state.control, state.pose.root_rotation, control))
    inputs = frame_inputs(extractor, state)
    command = goal[2][CURRENT_KEY]

    n = request.frames
    poses, trans = np.empty((n, 3 * JOINT_COUNT)), np.empty((n, 3))
    joints, contacts = np.empty((n, JOINT_COUNT, 3)), np.empty((n, len(LABELS)))
    hand_targets, goal_index = np.full((n, len(HANDS), 3), np.nan), np.full(n, -1, dtype=np.int64)
    sit_styles = layouts.posenet_output.indices("future_trajectory.styles")[STYLE_INDEX["sit"]]  # key 6's sit
    lstm = None
    with _inference([controlnet, posenet]):
        for f in range(n):
            if control == "controlnet":
                c_out = controlnet.step(controlnet.normalise_input(torch.from_numpy(inputs.controlnet)[None]), lstm)
                lstm = c_out.state
                control_output = controlnet.denormalise_output(c_out.prediction)[0].double().numpy()
            p_out = posenet(posenet.normalise_input(torch.from_numpy(inputs.posenet)[None]),
                            posenet.normalise_gating(torch.from_numpy(inputs.gating)[None]))
            predicted = posenet.denormalise_output(p_out.prediction)[0].double().numpy()
            blended = runtime_blend(layouts, state, predicted, command)
            if not series.active and series.order and sits(blended[sit_styles]):
                series.active = True
            if series.active:
                series.active_frame.setdefault(series.goal, f)
            if control == "controlnet":
                step = next_inputs(extractor, skeleton, state, blended, control_output,
                                   hand_targets=series.chair_targets(), phases_without_target=phases_without_target)
            else:
                step = baseline_step(extractor, skeleton, state, blended, series.chair_targets(), control)
            state, inputs = step.state, step.inputs
            poses[f], trans[f], joints[f] = step.body.poses, step.body.trans, step.body.joints
            contacts[f] = state.pose.contacts
            # the active targets in the scene (the "none" control state holds none: PoseNet is not told)
            hand_targets[f] = scene_targets(chair, series.chair_targets())
            if series.active:
                goal_index[f] = series.goal
                if goal_reached(state.control.hand_points, hand_targets[f]):
                    series.reached_frame.setdefault(series.goal, f)
                    nxt = next_goal(series.position, len(series.order), True)
                    if nxt != series.position:
                        series.position = nxt

    raw = RawRollout(poses, trans, joints, contacts, hand_targets, skeleton, chair)
    raw = post_process(raw) if post_process is not None else raw
    if not isinstance(raw, RawRollout):
        raise UsageError(f"post_process must return a RawRollout, not {type(raw).__name__}")
    report = SynthesisReport(
        contacts=outcomes,
        goals=tuple(GoalOutcome(g, targets[g], not kept[g], series.active_frame.get(g), series.reached_frame.get(g))
                    for g in range(len(request.contacts))),
        frames=n, seconds=n / SERIES_FPS, start=start_kind, start_time_s=start_time, seed=int(request.seed),
        messages=tuple(messages))
    return SynthesisResult(_motion(raw, request, start_time), raw.contacts, raw.hand_targets, goal_index, report)


def _motion(raw: RawRollout, request: SynthesisRequest, start_time: float) -> Motion:
    """The synthesized frames as a Motion: 30 fps from one frame after the start, provenance
    "synthesized", the feet on the floor where the predicted ankle contact exceeds ANKLE_ON_FLOOR."""
    n = len(raw.trans)
    feet = np.zeros((n, len(FOOT_CONTACTS)), bool)
    for side in ("right", "left"):
        on = raw.contacts[:, LABELS.index(f"{side}_ankle")] > ANKLE_ON_FLOOR
        feet[:, FOOT_CONTACTS.index(f"{side}_heel")] = on
        feet[:, FOOT_CONTACTS.index(f"{side}_toe")] = on
    start = request.start
    extra = {} if start is None else {"betas": start.betas, "gender": start.gender}
    return Motion(poses=raw.poses, trans=raw.trans, joints=raw.joints,
                  time=start_time + np.arange(1, n + 1) / SERIES_FPS, mocap_framerate=float(SERIES_FPS),
                  foot_contacts=feet, valid=np.ones(n, bool), source=f"{SOURCE} (seed {int(request.seed)})",
                  provenance=np.zeros(n, np.int8), provenance_names=PROVENANCE_NAMES,
                  contact_source="synthesized: PoseNet's ankle contacts", **extra)


assert KEY_COUNT == len(KEY_SAMPLES), "a goal key weight per key"

"""The COUCH run-time step: the networks' predictions for frame s = t + 1 back into frame s's body in
the scene and frame s's network inputs, so that the next step can run.

Why this module: synthesis runs PoseNet and ControlNet autoregressively at 30 fps (couch.md, "write
predictions back"). Their outputs are written in frame t's root frame and describe frame s
(synth.targets); their inputs are written in frame s's own root frame and reach 1 s into the past,
which no output holds (synth.features). This module is the inverse of synth.targets plus the parts
of synth.features that one frame needs, applied one frame at a time; the synthesis loop, its
blending, ContactNet sampling and IK are not here.

The run-time state (``RolloutState``) is kept in the SCENE (Z up, floor z = 0): a state is moved into
its own root frame only when its inputs are laid out, so moving from root t to root s is a matter
of expressing scene quantities in another frame, never of chaining relative ones. It has two parts:
- ``PoseState``, what PoseNet writes: the root (position on the ground, rotation root -> scene with
  columns forward, left, up: synth.features.root_rotations), the 22 body joints' positions, forward
  and up axes (the 3rd and 2nd columns of each joint's body -> scene rotation, as J defines them)
  and velocities, the trajectory keys 6-12 (key 6 is the root itself), the goal's 13 keys, the
  global phase at keys 6-12 (unwrapped cycles; [0] the current frame's), the 5 contact labels, and
  ``PastTrajectory``: the root, facing, style and global phase of the PAST_FRAMES (30) frames
  before the current one, oldest first, which T's and the gating input's past keys read.
- ``ControlState``, what ControlNet and the contact targets give: the hand points (SMPL's hand
  joints, the points C tracks) and the hand targets in the scene (NaN: no target), per hand the
  (hand point - target) at keys 6-12 in the state's own root axes (zero without a target, as the
  ControlNet output writes them), the hands' local phases at keys 6-12, and the last 30 frames'
  hand points and local phases, which C's past keys read.

A step (``next_inputs``):
1. ``decode_posenet``: root s is the predicted trajectory's current key (key 6 of the future
   trajectory is root s in root t's frame, synth.targets), its facing levelled and normalised; the
   posture, trajectory keys, goals and the future joints come from root t's frame into the scene;
   the global phase advances by the first phase update (phase s = phase t + update 0, key j of s at
   phase t + update j); the contacts and styles are taken as predicted (not thresholded); the past
   gains frame t.
2. ``pose_from_joints``: the SMPL frame of the predicted joints (rotations from the axes, the root
   translation from the pelvis), whose hand joints give the hand points of frame s.
3. ``decode_controlnet``: "the output of t times the input's scale is the control part of the input
   of t + 1" (synth.targets): the predicted (hand point - target) at keys 6-12 and local phases
   become frame s's control state as they are (a hand without a target: zero trajectories, and on
   request zero local phases); the input's CONTROL_TRAJECTORY_SCALE is applied when the ControlNet
   input is laid out.
4. ``frame_inputs``: J, T, G, E, I, C of frame s at synth.layout's offsets, the gating input and the
   ControlNet input, laid out with synth.features.lay_out (every index written exactly once). E and
   I come from the extractor's sensors at root s with the arguments synth.features passes (the root
   position and its yaw).

Exactness. Teacher-forced (the true outputs of synth.targets fed back), a step reproduces frame s's
inputs to float32 rounding, and any number of steps keeps them: nothing an input of s needs is thrown
away by the outputs, because the past keys come from the state's own history. Two things do not
come back from the outputs: the hand joints' own rotations (22, 23: synth.features keeps the 22 body
joints only, synth/features.py ``[:, :nj]`` in FeatureExtractor.features), which only turn the hand
about the wrist and move no joint, so ``pose_from_joints`` gives them their wrists' rotation (local
identity); and the bone lengths, which ``pose_from_joints`` takes from the character's Skeleton.

Starting. ``recorded_take`` takes the per-frame quantities of a recorded Motion from
FeatureExtractor.take_quantities (everything the features are made of but the sensors); ``start_state`` takes the state of any of its frames from
them: a recording's last frame (its future keys held there, as the features hold them) or a short
standing take. Past frames before the take's first frame hold frame 0, as synth.features.key_frames
holds them, so a state near the start reproduces the features there too.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from body.motion import Motion
from body.skeleton import JOINT_COUNT, Skeleton, forward_kinematics, local_from_global
from core.errors import InputError, UsageError
from core.rotations import matrix_to_axis_angle
from synth.features import (
    FACING_MIN_M,
    HAND_JOINTS,
    FeatureExtractor,
    directions_to_root_frame,
    key_frames,
    lay_out,
    root_rotations,
    to_root_frame,
)
from synth.labels import LABELS
from synth.layout import (
    BODY_JOINTS,
    CONTACT_LABELS,
    CONTROL_TRAJECTORY_SCALE,
    CURRENT_KEY,
    FUTURE_KEYS,
    HANDS,
    KEY_COUNT,
    KEY_FRAME_OFFSETS,
    SERIES_FPS,
    STYLES,
    CouchLayouts,
    Layout,
)
from synth.targets import HAND_NAMES, angle_between, global_phase, sin_cos_terms

PAST_FRAMES = -KEY_FRAME_OFFSETS[0]  # the history reaches back to the first key: 30 frames, 1 s
PAST_KEY_ROWS = tuple(PAST_FRAMES + o for o in KEY_FRAME_OFFSETS[:CURRENT_KEY])  # rows of keys 0-5
FUTURE_KEY_COUNT = len(FUTURE_KEYS)  # keys 6-12
JOINTS = len(BODY_JOINTS)
# A joint whose predicted forward and up axes are closer to parallel than this (sine of the angle
# between them, about 0.6 degrees) gives no rotation: a joint's two axes are perpendicular, and a
# prediction that far off is not a pose.
AXES_MIN_SINE = 1e-2
AXIS_MIN_NORM = 1e-6  # a shorter predicted axis has no direction

assert FUTURE_KEYS[0] == CURRENT_KEY and KEY_FRAME_OFFSETS[CURRENT_KEY] == 0, "key 6 is the current frame"
assert tuple(HAND_NAMES) == tuple(h.split("_")[0] for h in HANDS), "right, then left"


# ---- small conversions ------------------------------------------------------------------------------
PHASES_WITHOUT_TARGET = ("predicted", "zero")  # decode_controlnet: a target-less hand's local phases


def check_phases_without_target(choice: str) -> str:
    """``choice`` if it is one of PHASES_WITHOUT_TARGET, else UsageError."""
    if choice not in PHASES_WITHOUT_TARGET:
        raise UsageError(f"phases_without_target must be one of {', '.join(PHASES_WITHOUT_TARGET)}, not {choice!r}")
    return choice


def _into_root(points: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(..., 3) scene points -> the root frame (synth.features.to_root_frame, one frame)."""
    return to_root_frame(np.asarray(points)[None], position[None], rotation[None])[0]


def _directions_into_root(directions: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(..., 3) scene directions -> the root frame (synth.features.directions_to_root_frame, one frame)."""
    return directions_to_root_frame(np.ascontiguousarray(directions)[None], rotation[None])[0]


def _points_to_scene(points: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(..., 3) root-frame points -> the scene: R p + root (the inverse of to_root_frame)."""
    return np.asarray(points, dtype=np.float64) @ rotation.T + position


def _directions_to_scene(directions: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(..., 3) root-frame directions -> the scene: R d."""
    return np.asarray(directions, dtype=np.float64) @ rotation.T


def _ground(values: np.ndarray) -> np.ndarray:
    """(..., 2) ground-plane values -> (..., 3) with z = 0."""
    v = np.asarray(values, dtype=np.float64)
    return np.concatenate([v, np.zeros(v.shape[:-1] + (1,))], axis=-1)


def _level_unit(directions: np.ndarray, what: str, first_key: int = CURRENT_KEY) -> np.ndarray:
    """(n, 3) directions of the keys from ``first_key`` on -> levelled and normalised; InputError
    naming the key of the first that has no ground part."""
    d = np.array(directions, dtype=np.float64)
    d[..., 2] = 0.0
    length = np.linalg.norm(d, axis=-1)
    flat = length < FACING_MIN_M
    if flat.any():
        raise InputError(f"{what} {first_key + int(np.argmax(flat))} has no direction on the ground (length "
                         f"{float(length[np.argmax(flat)]):.2g})")
    return d / length[..., None]


def _vector(values, size: int, what: str) -> np.ndarray:
    """A network's (denormalised) output as one float64 vector of ``size``, checked."""
    if hasattr(values, "detach"):  # a torch tensor, without importing torch here
        values = values.detach().cpu().numpy()
    try:
        y = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise UsageError(f"{what} must be a vector of {size} numbers, not {type(values).__name__}") from None
    if y.shape != (size,):
        raise UsageError(f"{what} must be one frame's vector of {size} values, not shape {y.shape}")
    bad = ~np.isfinite(y)
    if bad.any():
        raise InputError(f"{what} holds {int(bad.sum())} non-finite values (the first at index "
                         f"{int(np.argmax(bad))}): the network diverged or its checkpoint is bad")
    return y


def _hand_targets(values, what: str) -> np.ndarray:
    """(2, 3) hand targets, a hand's row all NaN where it has none."""
    try:
        a = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise UsageError(f"{what} must be (2, 3) points, right then left hand") from None
    if a.shape != (len(HANDS), 3):
        raise UsageError(f"{what} must be (2, 3) points, right then left hand, not shape {a.shape}")
    finite = np.isfinite(a)
    if np.any(finite.any(axis=1) & ~finite.all(axis=1)) or np.any(np.isinf(a)):
        raise InputError(f"{what}: a hand's target must be a finite point or all NaN (no target)")
    return a


def _lay_out_one(layout: Layout, values: dict[str, np.ndarray]) -> np.ndarray:
    """{path: one frame's values} -> (layout.total,) float32 (synth.features.lay_out on one frame)."""
    return lay_out(layout, {path: np.asarray(v)[None] for path, v in values.items()}, 1)[0]


def _frozen_arrays(owner, shapes: dict[str, tuple[int, ...]], *, nan_rows: tuple[str, ...] = ()) -> None:
    """Every field in ``shapes`` as a read-only float64 array of that shape (-1: any size), finite
    (fields in ``nan_rows`` may hold NaN: a hand target that is not there)."""
    name = type(owner).__name__
    for field_name, shape in shapes.items():
        a = np.array(getattr(owner, field_name), dtype=np.float64)
        if a.ndim != len(shape) or any(s not in (-1, n) for s, n in zip(shape, a.shape)):
            wanted = "(" + ", ".join("n" if s == -1 else str(s) for s in shape) + ")"
            raise UsageError(f"{name}.{field_name} must have shape {wanted}, not {a.shape}")
        finite = np.isfinite(a)
        if not finite.all() and (field_name not in nan_rows or not np.isnan(a[~finite]).all()):
            raise InputError(f"{name}.{field_name} holds non-finite values")
        a.setflags(write=False)
        object.__setattr__(owner, field_name, a)


# ---- the state ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PastTrajectory:
    """The PAST_FRAMES (30) frames before the current one, oldest first (row 0: 30 frames back;
    PAST_KEY_ROWS are the rows of keys 0-5): root_position (30, 3) scene (z = 0), facing (30, 3)
    level unit scene, styles (30, 3) idle/walk/sit, global_phase (30,) unwrapped cycles."""

    root_position: np.ndarray
    facing: np.ndarray
    styles: np.ndarray
    global_phase: np.ndarray

    def __post_init__(self) -> None:
        _frozen_arrays(self, {"root_position": (PAST_FRAMES, 3), "facing": (PAST_FRAMES, 3),
                              "styles": (PAST_FRAMES, len(STYLES)), "global_phase": (PAST_FRAMES,)})

    def advanced(self, root_position: np.ndarray, facing: np.ndarray, style: np.ndarray,
                 phase: float) -> PastTrajectory:
        """The past of the next frame: the oldest frame dropped, the current one appended."""
        return PastTrajectory(*(np.concatenate([old[1:], np.asarray(new, dtype=np.float64)[None]])
                                for old, new in ((self.root_position, root_position), (self.facing, facing),
                                                 (self.styles, style), (self.global_phase, phase))))


@dataclass(frozen=True)
class PoseState:
    """What PoseNet writes, of one frame, in the scene (module docstring).

    root_position (3,) on the ground; root_rotation (3, 3) root -> scene (columns forward, left, up);
    joint_positions, joint_forward, joint_up, joint_velocity (22, 3) (m, unit axes, m/s);
    trajectory_position (7, 3), trajectory_facing (7, 3), trajectory_styles (7, 3): keys 6-12 (key 6
    the root); goal_position, goal_direction, goal_actions (13, 3): the goal over the 13 keys;
    global_phases (7,) unwrapped cycles at keys 6-12; contacts (5,) in synth.layout.CONTACT_LABELS
    order; past: the 30 frames before.
    """

    root_position: np.ndarray
    root_rotation: np.ndarray
    joint_positions: np.ndarray
    joint_forward: np.ndarray
    joint_up: np.ndarray
    joint_velocity: np.ndarray
    trajectory_position: np.ndarray
    trajectory_facing: np.ndarray
    trajectory_styles: np.ndarray
    goal_position: np.ndarray
    goal_direction: np.ndarray
    goal_actions: np.ndarray
    global_phases: np.ndarray
    contacts: np.ndarray
    past: PastTrajectory

    def __post_init__(self) -> None:
        j, k, f, s = (JOINTS, 3), (KEY_COUNT, 3), (FUTURE_KEY_COUNT, 3), (FUTURE_KEY_COUNT, len(STYLES))
        _frozen_arrays(self, {
            "root_position": (3,), "root_rotation": (3, 3), "joint_positions": j, "joint_forward": j,
            "joint_up": j, "joint_velocity": j, "trajectory_position": f, "trajectory_facing": f,
            "trajectory_styles": s, "goal_position": k, "goal_direction": k, "goal_actions": (KEY_COUNT, len(STYLES)),
            "global_phases": (FUTURE_KEY_COUNT,), "contacts": (len(CONTACT_LABELS),)})
        if not isinstance(self.past, PastTrajectory):
            raise UsageError(f"PoseState.past must be a PastTrajectory, not {type(self.past).__name__}")

    @property
    def facing(self) -> np.ndarray:
        """(3,) the root's facing: its rotation's first column."""
        return self.root_rotation[:, 0]

    def key_roots(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions (13, 3), facings (13, 3), styles (13, 3)) of the 13 keys, scene: keys 0-5 from
        the past, keys 6-12 from the trajectory."""
        rows = list(PAST_KEY_ROWS)
        return (np.concatenate([self.past.root_position[rows], self.trajectory_position]),
                np.concatenate([self.past.facing[rows], self.trajectory_facing]),
                np.concatenate([self.past.styles[rows], self.trajectory_styles]))

    def key_phases(self) -> np.ndarray:
        """(13,) the global phase (cycles) at the 13 keys."""
        return np.concatenate([self.past.global_phase[list(PAST_KEY_ROWS)], self.global_phases])


@dataclass(frozen=True)
class ControlState:
    """What ControlNet and the contact targets give, of one frame (module docstring).

    hand_points (2, 3) scene, right then left (SMPL's right_hand, left_hand joints); hand_targets
    (2, 3) scene, a row of NaN where that hand has no target; hand_trajectories (2, 7, 3): per hand
    (hand point - target) at keys 6-12 in THIS frame's root axes, zero without a target; local_phases
    (7, 2, W) at keys 6-12 (W: synth.phases.PHASE_WIDTHS); past_hand_points (30, 2, 3) scene and
    past_local_phases (30, 2, W): the 30 frames before, oldest first.
    """

    hand_points: np.ndarray
    hand_targets: np.ndarray
    hand_trajectories: np.ndarray
    local_phases: np.ndarray
    past_hand_points: np.ndarray
    past_local_phases: np.ndarray

    def __post_init__(self) -> None:
        hands = len(HANDS)
        _frozen_arrays(self, {
            "hand_points": (hands, 3), "hand_targets": (hands, 3), "hand_trajectories": (hands, FUTURE_KEY_COUNT, 3),
            "local_phases": (FUTURE_KEY_COUNT, hands, -1), "past_hand_points": (PAST_FRAMES, hands, 3),
            "past_local_phases": (PAST_FRAMES, hands, -1)}, nan_rows=("hand_targets",))
        _hand_targets(self.hand_targets, "ControlState.hand_targets")
        if self.local_phases.shape[-1] != self.past_local_phases.shape[-1]:
            raise UsageError(f"ControlState: local_phases are {self.local_phases.shape[-1]} wide, past_local_phases "
                             f"{self.past_local_phases.shape[-1]}")
        if np.any(self.hand_trajectories[~self.has_target] != 0.0):
            raise InputError("ControlState: a hand without a target must have zero hand trajectories")

    @property
    def has_target(self) -> np.ndarray:
        """(2,) bool: whether each hand has a target."""
        return np.all(np.isfinite(self.hand_targets), axis=-1)


@dataclass(frozen=True)
class RolloutState:
    """The run-time state of one frame: what its network inputs, and the next frame's, are made of."""

    pose: PoseState
    control: ControlState

    def __post_init__(self) -> None:
        if not isinstance(self.pose, PoseState) or not isinstance(self.control, ControlState):
            raise UsageError(f"a RolloutState is a PoseState and a ControlState, not {type(self.pose).__name__} "
                             f"and {type(self.control).__name__}")


def _state(state) -> RolloutState:
    if not isinstance(state, RolloutState):
        raise UsageError(f"the state must be a synth.rollout.RolloutState, not {type(state).__name__}")
    return state


def _layouts(layouts) -> CouchLayouts:
    if not isinstance(layouts, CouchLayouts):
        raise UsageError(f"layouts must be synth.layout.CouchLayouts, not {type(layouts).__name__}")
    return layouts


def _extractor(extractor) -> FeatureExtractor:
    if not isinstance(extractor, FeatureExtractor):
        raise UsageError(f"the extractor must be a synth.features.FeatureExtractor, not {type(extractor).__name__}")
    return extractor


# ---- PoseNet's output -> the pose state of frame s ------------------------------------------------------
@dataclass(frozen=True)
class DecodedPose:
    """PoseNet's prediction of frame s in the scene.

    state: frame s's PoseState (its past: frame t's past with frame t appended). The parts no input
    of frame s reads, for the run time to blend or check, decoded when first asked for (the loop
    never asks, so a frame does not pay for them, and a flat predicted direction among them raises
    only then): future_joint_positions (22, 3) scene, the joints 1 s after s placed at the
    trajectory's last key; inverse_trajectory_position (7, 3) and inverse_trajectory_facing (7, 3)
    scene, keys 6-12 as predicted relative to the goal of frame s.
    """

    state: PoseState
    output: np.ndarray = field(repr=False)  # the denormalised PoseNet output, in frame t's root frame
    layout: Layout = field(repr=False)  # the PoseNet output's

    @cached_property
    def future_joint_positions(self) -> np.ndarray:
        # the joints 1 s ahead sit relative to the root of that frame: the trajectory's last key
        last = root_rotations(self.state.trajectory_facing[-1:])[0]
        return _points_to_scene(self.layout.view(self.output, "future_joint_positions"),
                                self.state.trajectory_position[-1], last)

    @cached_property
    def _goal_frame(self) -> tuple[np.ndarray, np.ndarray]:
        # the inverse trajectory's frame: frame s's goal (its current key) on the ground, levelled
        goal_ground = self.state.goal_position[CURRENT_KEY] * np.array([1.0, 1.0, 0.0])
        return goal_ground, root_rotations(_level_unit(self.state.goal_direction[CURRENT_KEY:CURRENT_KEY + 1],
                                                       "the predicted goal direction of key"))[0]

    @cached_property
    def inverse_trajectory_position(self) -> np.ndarray:
        ground, rotation = self._goal_frame
        return _points_to_scene(_ground(self.layout.view(self.output, "inverse_trajectory.position")), ground, rotation)

    @cached_property
    def inverse_trajectory_facing(self) -> np.ndarray:
        _, rotation = self._goal_frame
        return _level_unit(_directions_to_scene(_ground(self.layout.view(self.output, "inverse_trajectory.direction")),
                                                rotation), "the predicted inverse trajectory facing of key")


def decode_posenet(layouts: CouchLayouts, state: RolloutState, output) -> DecodedPose:
    """The denormalised PoseNet output of pair t (536,) and frame t's state -> frame s's pose in the
    scene (module docstring, step 1). Root s is the predicted current trajectory key: the future
    trajectory's key 6 is root s in root t's frame (synth.targets)."""
    out = _layouts(layouts).posenet_output
    now = _state(state).pose
    y = np.array(_vector(output, out.total, "the PoseNet output"))  # ours: DecodedPose decodes from it later
    y.setflags(write=False)
    r, rot = now.root_position, now.root_rotation

    trajectory = _points_to_scene(_ground(out.view(y, "future_trajectory.position")), r, rot)
    facing = _level_unit(_directions_to_scene(_ground(out.view(y, "future_trajectory.direction")), rot),
                         "the predicted trajectory facing of key")
    goal_position = _points_to_scene(out.view(y, "goals.position"), r, rot)
    goal_direction = _directions_to_scene(out.view(y, "goals.direction"), rot)
    pose = PoseState(
        root_position=trajectory[0],
        root_rotation=root_rotations(facing[:1])[0],
        joint_positions=_points_to_scene(out.view(y, "posture.position"), r, rot),
        joint_forward=_directions_to_scene(out.view(y, "posture.forward"), rot),
        joint_up=_directions_to_scene(out.view(y, "posture.up"), rot),
        joint_velocity=_directions_to_scene(out.view(y, "posture.velocity"), rot),
        trajectory_position=trajectory,
        trajectory_facing=facing,
        trajectory_styles=out.view(y, "future_trajectory.styles"),
        goal_position=goal_position,
        goal_direction=goal_direction,
        goal_actions=out.view(y, "goals.actions"),
        global_phases=now.global_phases[0] + out.take(y, "phase_updates"),
        contacts=out.take(y, "contacts"),
        past=now.past.advanced(r, now.facing, now.trajectory_styles[0], now.global_phases[0]),
    )
    return DecodedPose(pose, y, out)


# ---- the SMPL frame of predicted joints ------------------------------------------------------------------
@dataclass(frozen=True)
class SmplFrame:
    """One frame of a body.motion.Motion: poses (72,) SMPL local axis-angle in body.skeleton's joint
    order (the root's rotation body -> scene), trans (3,) m, joints (24, 3) scene (the forward
    kinematics of poses and trans on the character's Skeleton)."""

    poses: np.ndarray
    trans: np.ndarray
    joints: np.ndarray


def joint_rotations(forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(n, 3) forward and up axes -> (n, 3, 3) body -> scene rotations whose 3rd column is the forward
    and 2nd the up axis (SMPL's body frame: x left, y up, z forward; synth.features writes J's axes
    as those columns). The axes are normalised and the matrix (up x forward, up, forward) replaced by
    its nearest rotation (polar decomposition), so that neither predicted axis is trusted over the
    other; exact axes come back exactly."""
    f = np.asarray(forward, dtype=np.float64)
    u = np.asarray(up, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] != 3 or u.shape != f.shape:
        raise UsageError(f"forward and up axes must be the same (n, 3), not {f.shape} and {u.shape}")
    f_len, u_len = np.linalg.norm(f, axis=1), np.linalg.norm(u, axis=1)
    short = (f_len < AXIS_MIN_NORM) | (u_len < AXIS_MIN_NORM)
    if short.any():
        raise InputError(f"joint {int(np.argmax(short))}: a predicted axis has length 0, so it has no rotation")
    f, u = f / f_len[:, None], u / u_len[:, None]
    left = np.cross(u, f)  # x = y x z
    parallel = np.linalg.norm(left, axis=1) < AXES_MIN_SINE
    if parallel.any():
        raise InputError(f"joint {int(np.argmax(parallel))}: its predicted forward and up axes are parallel, so "
                         f"they give no rotation")
    m = np.stack([left, u, f], axis=-1)  # columns x, y, z
    w, _, vt = np.linalg.svd(m)
    # the nearest rotation: U diag(1, 1, det(U V^T)) V^T
    w[:, :, -1] *= np.sign(np.linalg.det(w @ vt))[:, None]
    return w @ vt


def pose_from_joints(skeleton: Skeleton, positions: np.ndarray, forward: np.ndarray, up: np.ndarray) -> SmplFrame:
    """The SMPL frame whose body matches predicted joints (22 joints, scene): every body joint's
    rotation from its forward and up axes (``joint_rotations``), local = parent^T world, the two
    hand joints (22, 23) with their wrists' rotation (the features carry no hand rotation: module
    docstring), and the root translation that puts the pelvis at its predicted position (pelvis =
    trans + offsets[0], body.skeleton). The other joints follow from the rotations and the
    skeleton's bone lengths; with consistent predictions they land on the predicted positions."""
    if not isinstance(skeleton, Skeleton):
        raise UsageError(f"the skeleton must be a body.skeleton.Skeleton, not {type(skeleton).__name__}")
    p = np.asarray(positions, dtype=np.float64)
    if p.shape != (JOINTS, 3):
        raise UsageError(f"joint positions must be ({JOINTS}, 3), not {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError("the joint positions hold non-finite values")
    world = np.empty((JOINT_COUNT, 3, 3))
    world[:JOINTS] = joint_rotations(forward, up)
    for hand in range(JOINTS, JOINT_COUNT):
        world[hand] = world[skeleton.parents[hand]]
    local = local_from_global(world, skeleton.parents)
    poses = matrix_to_axis_angle(local).reshape(3 * JOINT_COUNT)
    trans = p[0] - skeleton.offsets[0]
    joints = forward_kinematics(skeleton, local, trans).positions  # the matrices themselves, not a round trip
    return SmplFrame(poses=poses, trans=trans, joints=np.array(joints))


# ---- ControlNet's output -> the control state of frame s --------------------------------------------------
def decode_controlnet(layouts: CouchLayouts, state: RolloutState, output, *, hand_points: np.ndarray,
                      hand_targets: np.ndarray, phases_without_target: str = "predicted") -> ControlState:
    """The denormalised ControlNet output of pair t and frame t's state -> frame s's control state
    (module docstring, step 3). hand_points (2, 3): frame s's hand points in the scene (the hand
    joints of ``pose_from_joints``); hand_targets (2, 3) scene, NaN rows where a hand has none: frame
    s's targets, which the output is relative to. A hand without a target gets zero trajectories;
    its local phases are the predicted ones, or zero with ``phases_without_target="zero"`` (the
    synthesis loop's choice: synth.synthesis, "Local phases before a target")."""
    check_phases_without_target(phases_without_target)
    out = _layouts(layouts).controlnet_output
    now = _state(state).control
    y = _vector(output, out.total, "the ControlNet output")
    targets = _hand_targets(hand_targets, "hand_targets")
    has_target = np.all(np.isfinite(targets), axis=-1)
    trajectories = np.stack([out.view(y, f"hand_trajectories.{name}") for name in HAND_NAMES])  # (2, 7, 3)
    phases = np.stack([out.view(y, f"phase_updates.{name}") for name in HAND_NAMES], axis=1)  # (7, 2, W)
    if phases_without_target == "zero":
        phases = np.where(has_target[None, :, None], phases, 0.0)
    return ControlState(
        hand_points=hand_points, hand_targets=targets,
        hand_trajectories=np.where(has_target[:, None, None], trajectories, 0.0), local_phases=phases,
        past_hand_points=np.concatenate([now.past_hand_points[1:], now.hand_points[None]]),
        past_local_phases=np.concatenate([now.past_local_phases[1:], now.local_phases[:1]]))


# ---- a state -> its frame's network inputs ----------------------------------------------------------------
def pose_blocks(layouts: CouchLayouts, pose: PoseState) -> dict[str, np.ndarray]:
    """{"J", "T", "G": (size,) float32}: the pose's blocks of the PoseNet input, in its own root frame
    (synth.features' definitions)."""
    layout = _layouts(layouts).posenet_input
    r, rot = pose.root_position, pose.root_rotation
    key_position, key_facing, key_styles = pose.key_roots()
    values = {
        "J": {"J.position": _into_root(pose.joint_positions, r, rot),
              "J.forward": _directions_into_root(pose.joint_forward, rot),
              "J.up": _directions_into_root(pose.joint_up, rot),
              "J.velocity": _directions_into_root(pose.joint_velocity, rot)},
        "T": {"T.position": _into_root(key_position, r, rot)[:, :2],
              "T.direction": _directions_into_root(key_facing, rot)[:, :2],
              "T.styles": key_styles},
        "G": {"G.position": _into_root(pose.goal_position, r, rot),
              "G.direction": _directions_into_root(pose.goal_direction, rot),
              "G.actions": pose.goal_actions},
    }
    return {name: _lay_out_one(layout.sub_layout(name), v) for name, v in values.items()}


def _hand_keys(pose: PoseState, control: ControlState) -> np.ndarray:
    """(2, 13, 3) per hand and key the hand point relative to the CURRENT target, in the root axes:
    keys 0-5 from the past hand points, keys 6-12 as the control state holds them; zero without a
    target (synth.features, C)."""
    has_target = control.has_target
    target = np.where(has_target[:, None], control.hand_targets, 0.0)
    past = control.past_hand_points[list(PAST_KEY_ROWS)]  # (6, 2, 3)
    out = np.empty((len(HANDS), KEY_COUNT, 3))
    for h in range(len(HANDS)):
        out[h, :CURRENT_KEY] = _into_root(past[:, h], target[h], pose.root_rotation)
        out[h, CURRENT_KEY:] = control.hand_trajectories[h]
    return np.where(has_target[:, None, None], out, 0.0)


def control_block(layouts: CouchLayouts, pose: PoseState, control: ControlState) -> np.ndarray:
    """(size,) float32: C of the state's frame, the hand points relative to their current targets
    over the 13 keys, then the hands' local phases over the 13 keys."""
    layout = _layouts(layouts).posenet_input.sub_layout("C")
    relative = _hand_keys(pose, control)
    phases = np.concatenate([control.past_local_phases[list(PAST_KEY_ROWS)], control.local_phases])  # (13, 2, W)
    values = {f"C.hand_points.{name}": relative[h] for h, name in enumerate(HAND_NAMES)}
    values.update({f"C.local_phases.{name}": phases[:, h] for h, name in enumerate(HAND_NAMES)})
    return _lay_out_one(layout, values)


def controlnet_input(layouts: CouchLayouts, pose: PoseState, control: ControlState) -> np.ndarray:
    """(size,) float32: the ControlNet input of the state's frame: J's joint positions, the hand
    trajectories of keys 6-12 times CONTROL_TRAJECTORY_SCALE, the local phases of keys 6-12."""
    scale = np.asarray(CONTROL_TRAJECTORY_SCALE)[:, None]
    values = {"joint_positions": _into_root(pose.joint_positions, pose.root_position, pose.root_rotation)}
    values.update({f"hand_trajectories.{name}": control.hand_trajectories[h] * scale
                   for h, name in enumerate(HAND_NAMES)})
    values.update({f"local_phases.{name}": control.local_phases[:, h] for h, name in enumerate(HAND_NAMES)})
    return _lay_out_one(_layouts(layouts).controlnet_input, values)


def gating_input(layouts: CouchLayouts, pose: PoseState, c_block: np.ndarray) -> np.ndarray:
    """(size,) float32: the gating input of the state's frame (synth.targets' definition): C, then per
    key the styles, the goal's actions, the actions times the root-goal ground distance and times the
    root-goal angle, each times (sin, cos) of the global phase at that key."""
    layout = _layouts(layouts).gating_input
    key_position, key_facing, key_styles = pose.key_roots()
    angle = 2.0 * np.pi * pose.key_phases()
    goal_level = pose.goal_direction * np.array([1.0, 1.0, 0.0])
    distance = np.linalg.norm((pose.goal_position - key_position)[:, :2], axis=-1)
    turn = angle_between(key_facing, goal_level)
    actions = pose.goal_actions
    return _lay_out_one(layout, {
        "C": np.asarray(c_block),
        "phase_terms.styles": sin_cos_terms(key_styles, angle),
        "phase_terms.actions": sin_cos_terms(actions, angle),
        "phase_terms.actions_distance": sin_cos_terms(actions * distance[:, None], angle),
        "phase_terms.actions_angle": sin_cos_terms(actions * turn[:, None], angle),
    })


def sensed(extractor: FeatureExtractor, pose: PoseState) -> tuple[np.ndarray, np.ndarray]:
    """(E (2034,), I (2048,)) float32 at the pose's root: the extractor's sensors called as
    synth.features calls them (the root position and its yaw)."""
    ex = _extractor(extractor)
    root = pose.root_position[None]
    yaw = np.array([np.arctan2(pose.facing[1], pose.facing[0])])
    env = ex.environment.sense(root, root_yaw=yaw).reshape(-1).astype(np.float32)
    inter = ex.interaction.sense(root, root_yaw=yaw).reshape(-1).astype(np.float32)
    return env, inter


@dataclass(frozen=True)
class FrameInputs:
    """The three network inputs of one frame, float32 vectors laid out as ``layouts`` say: posenet
    (J T G E I C), gating, controlnet."""

    layouts: CouchLayouts
    posenet: np.ndarray
    gating: np.ndarray
    controlnet: np.ndarray

    def block(self, name: str) -> np.ndarray:
        """One PoseNet input block by name (J, T, G, E, I, C)."""
        return self.posenet[self.layouts.posenet_input.slice(name)]


def frame_inputs(extractor: FeatureExtractor, state: RolloutState) -> FrameInputs:
    """The PoseNet, gating and ControlNet inputs of the state's frame (module docstring, step 4)."""
    ex = _extractor(extractor)
    state = _state(state)
    layouts = ex.layouts
    blocks = pose_blocks(layouts, state.pose)
    blocks["C"] = control_block(layouts, state.pose, state.control)
    blocks["E"], blocks["I"] = sensed(ex, state.pose)
    return FrameInputs(
        layouts=layouts,
        posenet=layouts.posenet_input.join(blocks).astype(np.float32),
        gating=gating_input(layouts, state.pose, blocks["C"]),
        controlnet=controlnet_input(layouts, state.pose, state.control))


# ---- one step ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RolloutStep:
    """One run-time step's result: frame s's state, its body (SMPL frame), PoseNet's decoded
    prediction and frame s's network inputs."""

    state: RolloutState
    body: SmplFrame
    decoded: DecodedPose
    inputs: FrameInputs


def next_inputs(extractor: FeatureExtractor, skeleton: Skeleton, state: RolloutState, posenet_output,
                controlnet_output, *, hand_targets=None, phases_without_target: str = "predicted") -> RolloutStep:
    """Frame t's state and the denormalised PoseNet and ControlNet outputs of pair t -> frame s's
    state, body and inputs (module docstring, steps 1-4). hand_targets (2, 3) chair frame (as
    ContactNet and synth.labels give them), a row of NaN for a hand without one: frame s's targets;
    None keeps frame t's. phases_without_target: as ``decode_controlnet`` takes it."""
    ex = _extractor(extractor)
    state = _state(state)
    decoded = decode_posenet(ex.layouts, state, posenet_output)
    pose = decoded.state
    body = pose_from_joints(skeleton, pose.joint_positions, pose.joint_forward, pose.joint_up)
    if hand_targets is None:
        targets = state.control.hand_targets
    else:
        chair_points = _hand_targets(hand_targets, "hand_targets")
        has_target = np.all(np.isfinite(chair_points), axis=-1)[:, None]
        targets = np.where(has_target, ex.chair.to_scene(np.where(has_target, chair_points, 0.0)), np.nan)
    control = decode_controlnet(ex.layouts, state, controlnet_output, hand_points=body.joints[list(HAND_JOINTS)],
                                hand_targets=targets, phases_without_target=phases_without_target)
    new = RolloutState(pose, control)
    return RolloutStep(new, body, decoded, frame_inputs(ex, new))


# ---- starting from a recording ------------------------------------------------------------------------------
@dataclass(frozen=True)
class RecordedTake:
    """Per frame of a take at 30 fps, in the scene, what a run-time state is made of (everything the
    features are made of but the sensors). motion: the 30 fps Motion; joints (T, 24, 3);
    joint_forward, joint_up, joint_velocity (T, 22, 3); root_position (T, 3), root_rotation (T, 3, 3);
    styles (T, 3); goal_position, goal_direction, goal_actions (T, 3); labels (T, 5) 0/1 in
    synth.labels.LABELS order; global_phase (T,) unwrapped cycles (synth.targets.global_phase);
    hand_targets (T, 2, 3) scene, NaN rows where a hand has none; local_phases (T, 2, W)."""

    motion: Motion
    joints: np.ndarray
    joint_forward: np.ndarray
    joint_up: np.ndarray
    joint_velocity: np.ndarray
    root_position: np.ndarray
    root_rotation: np.ndarray
    styles: np.ndarray
    goal_position: np.ndarray
    goal_direction: np.ndarray
    goal_actions: np.ndarray
    labels: np.ndarray
    global_phase: np.ndarray
    hand_targets: np.ndarray
    local_phases: np.ndarray

    @property
    def frame_count(self) -> int:
        return len(self.root_position)


def recorded_take(extractor: FeatureExtractor, motion: Motion, *, hand_contacts=None,
                  hand_targets=None) -> RecordedTake:
    """The per-frame quantities of a recorded take (``RecordedTake``): FeatureExtractor.take_quantities,
    the ones its features are built from (arguments as there), with the global phase."""
    ex = _extractor(extractor)
    q = ex.take_quantities(motion, hand_contacts=hand_contacts, hand_targets=hand_targets)
    has_target = np.all(np.isfinite(q.hand_targets), axis=-1)[..., None]
    return RecordedTake(
        motion=q.motion, joints=np.asarray(q.joints, dtype=np.float64), joint_forward=q.joint_forward,
        joint_up=q.joint_up, joint_velocity=q.joint_velocity, root_position=q.root_position,
        root_rotation=q.root_rotation, styles=q.styles, goal_position=q.goal_position,
        goal_direction=q.goal_direction, goal_actions=q.goal_actions, labels=q.labels.astype(np.float64),
        global_phase=global_phase(q.labels[:, LABELS.index("right_ankle")].astype(bool), float(SERIES_FPS)),
        hand_targets=np.where(has_target, q.hand_targets_scene, np.nan), local_phases=q.local_phases)


def start_state(take: RecordedTake, frame: int) -> RolloutState:
    """The run-time state of one frame of a recorded take: its inputs (``frame_inputs``) are the
    features of that frame. Keys and past frames beyond the take's ends hold its end frames, as
    synth.features.key_frames holds them."""
    if not isinstance(take, RecordedTake):
        raise UsageError(f"take must be a synth.rollout.RecordedTake (recorded_take), not {type(take).__name__}")
    n = take.frame_count
    if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)) or not 0 <= frame < n:
        raise UsageError(f"frame must be a frame of the take, 0 to {n - 1}, not {frame!r}")
    keys = key_frames(n)[frame]
    future = keys[CURRENT_KEY:]
    past = np.clip(np.arange(frame - PAST_FRAMES, frame), 0, n - 1)
    root, rot = take.root_position[frame], take.root_rotation[frame]
    hands = take.joints[:, list(HAND_JOINTS)]  # (T, 2, 3)
    targets = take.hand_targets[frame]
    has_target = np.all(np.isfinite(targets), axis=-1)
    trajectories = np.stack([_into_root(hands[future, h], np.where(has_target[h], targets[h], 0.0), rot)
                             for h in range(len(HANDS))])  # (2, 7, 3)
    pose = PoseState(
        root_position=root, root_rotation=rot,
        joint_positions=take.joints[frame, :JOINTS], joint_forward=take.joint_forward[frame],
        joint_up=take.joint_up[frame], joint_velocity=take.joint_velocity[frame],
        trajectory_position=take.root_position[future], trajectory_facing=take.root_rotation[future][:, :, 0],
        trajectory_styles=take.styles[future],
        goal_position=take.goal_position[keys], goal_direction=take.goal_direction[keys],
        goal_actions=take.goal_actions[keys],
        global_phases=take.global_phase[future], contacts=take.labels[frame],
        past=PastTrajectory(take.root_position[past], take.root_rotation[past][:, :, 0], take.styles[past],
                            take.global_phase[past]))
    control = ControlState(
        hand_points=hands[frame], hand_targets=targets,
        hand_trajectories=np.where(has_target[:, None, None], trajectories, 0.0),
        local_phases=take.local_phases[future], past_hand_points=hands[past],
        past_local_phases=take.local_phases[past])
    return RolloutState(pose, control)

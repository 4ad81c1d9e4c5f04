"""The COUCH evaluation (supplementary table 3): COUCH against its two baselines on held-out
sequences, scored by three metrics that this one module computes for every method.

Why this module: the paper reports foot skating, penetration and distance to contact for PoseNet
(no contact control), PoseNet+ (a straight line from the hand to the contact as its control) and
COUCH, but its evaluation code is not public (shared/docs/couch.md): the metrics are the project's,
defined here once, with their formulas and thresholds, on plain arrays, so that every method is
measured by the same code and a reader can check a number by hand.

The methods (METHODS): synth.synthesis.synthesize with control "none" (PoseNet), "straight"
(PoseNet+) and "controlnet" (COUCH); that module's docstring, "Control modes", says exactly what
each feeds PoseNet. Same networks, same start, same contacts, same length, no post-processing IK
(the paper evaluates without its trajectory fitting; couch.md).

The metrics, per rollout (N synthesized frames at 30 fps; the contact labels are PoseNet's predicted
ones, clamped to [0, 1], "on" above LABEL_ON = 0.5):
- Foot skating (cm), during the approach: the frames before the first frame whose pelvis label is
  on (``approach_frames``; all N if it never is). The four foot points (heel = SMPL ankle joint, toe
  = foot joint, core.conventions.FOOT_CONTACTS, body.contacts.contact_points) are on the floor
  where their height above their planted height is below FOOT_ON_FLOOR_M (5 cm) (``feet_on_floor``).
  A point's planted height is its lowest height over the recorded start window (``planted_heights``:
  where the recording puts that point when the foot stands; body.contacts.planted_heights gives it
  from a skeleton's rest pose only where the skeleton has its end sites, which a skeleton recovered
  from a Motion lacks, and then puts the foot joint, not the sole, on the floor). Skating = mean over every point and frame step i -> i + 1 with the point on
  the floor at both frames of |horizontal displacement| (x, y), in cm per frame:
  sum |p_xy(i + 1) - p_xy(i)| / count (``foot_skating_cm``). This is fusion.metrics'
  foot_slide_speed_cm_s (the horizontal speed within a contact run) times the frame time, with the
  floor test for the contacts: a synthesized motion's own foot labels would let a method excuse its
  sliding by lifting its labels. (fusion.metrics.foot_skating_cm, the distance from the mean
  position of each contact run, is the residual of Eq. 2, not a per-frame slide, and grows with a
  run's length.)
- Penetration (%): of the frames in contact (``contact_frames``: the pelvis label or either wrist
  label on), the share in which the body is inside the chair (``body_in_chair``: a capsule of
  synth.contact's body deeper than PENETRATION_TOLERANCE_M, 5 mm, into the chair, the penetration
  test of the chairs issue), times 100 (``penetration_percent``). The body here is every capsule
  but the two hand capsules (wrist -> hand joint, 2.5 cm): the hands are the contacts, and a hand
  on its target lies on the surface, so its 2.5 cm capsule is inside the chair by construction
  (synthesis snaps a target onto the surface; the procedural recordings hold the hand joint 1.5 cm
  above it) and the penetration would reward missing the contact. The forearms still count, so an
  arm through an armrest does. The share with the hand capsules is reported beside it
  (``penetration_with_hands``).
- Distance to contact (cm): per hand with a target (the goal's projected contact), the distance from
  its SMPL hand joint (the point synthesis steers, synth.features.HAND_JOINTS) to the target at the
  first frame the interaction is reached, else at the last frame (``distance_to_contact_cm``). The
  interaction is reached for a hand at the first frame its target is active and its wrist label is
  on (``hands_reached``): the method says the hand touches. Not the series' 20 cm rule
  (synth.synthesis.REACH_M): at the first frame within 20 cm the distance is close to 20 cm by
  construction; the 20 cm rule is reported beside, as ``reached_share``.

Means over sequences pool the counted things: skating over every counted point-step of every
rollout, penetration over every contact frame, distance over every (rollout, hand); a rollout with
nothing to count (no approach step on the floor, no contact frame) adds nothing (its own value is
NaN). PAPER_TABLE_3 holds the supplementary's numbers to print beside ours. A reference row,
RECORDED ("Recorded"), scores the held-out recording itself, all of it after the start frame, with
the same functions (its labels from synth.labels.interaction_labels, its hand contacts the dataset's): what
the metrics give a motion that is right by construction.

The sequences (``evaluation_sequence``): a held-out sequence of a dataset folder
(ingest.dataset_files) gives its chair (the scene frame is its chair frame), the goal and the start.
The goal: per hand the target of its first contact (hand_targets at the first frame its contact is
on), FREE for a hand that never touches; a sequence whose hands never touch has nothing to reach and
is skipped (``skip_reason``). The start: the sequence's own first START_FRAMES frames (one second
and the current frame: all the past PoseNet reads), whose last frame starts the rollout, rather than
the standing start 2 m in front: every held-out approach then starts where and as its recording
does (distance, direction, pace, the character's bone lengths), instead of one approach repeated
on every chair, and the start state is a recorded one, as in training. The character's skeleton is
the start's (body.retarget.skeleton_from_motion), given to synthesis and to the metrics alike.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from body.capsules import CAPSULES
from body.contacts import contact_points
from body.motion import Motion
from body.retarget import skeleton_from_motion
from body.skeleton import JOINT_COUNT, Skeleton
from core.conventions import CM, FOOT_CONTACTS
from core.errors import InputError, UsageError
from fusion.metrics import foot_slide_speed_cm_s
from ingest.dataset_files import DatasetSequence
from synth.chair import ChairMesh
from synth.contact import PENETRATION_TOLERANCE_M, capsule_penetration, project_contacts
from synth.features import HAND_JOINTS
from synth.labels import LABELS, interaction_labels
from synth.layout import HANDS, SERIES_FPS
from synth.rollout import PAST_FRAMES
from synth.synthesis import (
    FREE,
    REACH_M,
    ContactGoal,
    SynthesisRequest,
    SynthesisResult,
    goal_reached,
    scene_targets,
    synthesize,
)
from synth.targets import HAND_NAMES

# ---- settings ------------------------------------------------------------------------------------------
LABEL_ON = 0.5  # a predicted contact label above this is a contact
FOOT_ON_FLOOR_M = 0.05  # a foot point this close above its planted height is on the floor
START_FRAMES = PAST_FRAMES + 1  # the recorded start: one second and the current frame
DEFAULT_SECONDS = 20.0  # an attempt: the procedural recordings touch 13-17 s after their start (make's sequences)
SEAT_CONTACT_SIDE_M = 0.18  # seat_goal: each hand this far to the side of the seat's centre
WRIST_LABELS = tuple(LABELS.index(h) for h in HANDS)  # right_wrist, left_wrist columns
PELVIS_LABEL = LABELS.index("pelvis")
HAND_CAPSULES = tuple(i for i, c in enumerate(CAPSULES) if c[1] in ("right_hand", "left_hand"))  # wrist -> hand
METRICS = ("foot_skating_cm", "penetration_percent", "distance_to_contact_cm")
METRIC_TITLES = {"foot_skating_cm": "Foot skating (cm)", "penetration_percent": "Penetration (% of contact frames)",
                 "distance_to_contact_cm": "Distance to contact (cm)"}
RECORDED = "Recorded"  # the reference row: the held-out recording itself


@dataclass(frozen=True)
class Method:
    """A row of table 3: its name and the synthesis control mode it runs (synth.synthesis.CONTROL_MODES)."""

    name: str
    control: str


METHODS = (Method("PoseNet", "none"), Method("PoseNet+", "straight"), Method("COUCH", "controlnet"))
PAPER_TABLE_3 = {  # the supplementary's table 3 (foot skating cm, penetration %, distance to contact cm)
    "PoseNet": {"foot_skating_cm": 3.69, "penetration_percent": 21.16, "distance_to_contact_cm": 10.61},
    "PoseNet+": {"foot_skating_cm": 3.77, "penetration_percent": 21.58, "distance_to_contact_cm": 10.24},
    "COUCH": {"foot_skating_cm": 3.60, "penetration_percent": 20.85, "distance_to_contact_cm": 4.73},
}

assert tuple(HAND_NAMES) == ("right", "left") and HANDS == ("right_wrist", "left_wrist"), "hands: right, then left"
assert tuple(m.name for m in METHODS) == tuple(PAPER_TABLE_3), "a paper row per method"
assert len(HAND_CAPSULES) == 2, "one capsule per hand"


# ---- the metrics (pure) --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Measure:
    """One metric of one rollout: value (NaN where there is nothing to measure) and count, how many
    things it averages (point-steps, contact frames, hands), the weight it pools with."""

    value: float
    count: int


def _labels(contact_labels) -> np.ndarray:
    c = np.asarray(contact_labels, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != len(LABELS):
        raise UsageError(f"contact labels must be (N, {len(LABELS)}) in synth.labels.LABELS order, not {c.shape}")
    return c


def _joints(joints) -> np.ndarray:
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (JOINT_COUNT, 3):
        raise UsageError(f"joints must be (N, {JOINT_COUNT}, 3), not {j.shape}")
    if not np.all(np.isfinite(j)):
        raise InputError("the joints hold non-finite values")
    return j


def approach_frames(contact_labels) -> int:
    """The approach's length in frames: those before the first frame whose pelvis label exceeds
    LABEL_ON (all of them where none does). contact_labels (N, 5) synth.labels.LABELS order."""
    pelvis = _labels(contact_labels)[:, PELVIS_LABEL] > LABEL_ON
    return int(np.argmax(pelvis)) if pelvis.any() else len(pelvis)


def planted_heights(start_joints) -> np.ndarray:
    """(4,) FOOT_CONTACTS order: each foot point's lowest height over a recorded window (T, 24, 3),
    where the recording puts it when that foot stands on the floor."""
    return contact_points(_joints(start_joints))[..., 2].min(axis=0)


def feet_on_floor(joints, planted_m, *, threshold_m: float = FOOT_ON_FLOOR_M) -> np.ndarray:
    """(N, 4) bool in FOOT_CONTACTS order: foot point k (heel = ankle joint, toe = foot joint) of
    frame i is on the floor where z_ik - planted_k < threshold_m. joints (N, 24, 3) scene, floor z = 0;
    planted_m (4,) each point's height when its foot stands (``planted_heights``)."""
    planted = np.asarray(planted_m, dtype=np.float64)
    if planted.shape != (len(FOOT_CONTACTS),):
        raise UsageError(f"planted heights must be ({len(FOOT_CONTACTS)},), FOOT_CONTACTS order, not {planted.shape}")
    return contact_points(_joints(joints))[..., 2] - planted < threshold_m


def foot_skating_cm(joints, on_floor, *, fps: float = SERIES_FPS) -> Measure:
    """Mean horizontal displacement per frame (cm) of the foot points over the frame steps i -> i + 1
    in which the point is on the floor at both frames: sum |p_xy(i + 1) - p_xy(i)| / count, the count
    of those (point, step) pairs; NaN where there is none. joints (N, 24, 3) m; on_floor (N, 4)
    (``feet_on_floor``). fusion.metrics.foot_slide_speed_cm_s's slide speed, times 1 / fps."""
    j = _joints(joints)
    c = np.asarray(on_floor)
    if c.shape != (len(j), len(FOOT_CONTACTS)) or c.dtype != bool:
        raise UsageError(f"on_floor must be ({len(j)}, {len(FOOT_CONTACTS)}) bool, not {c.shape} {c.dtype}")
    count = int((c[1:] & c[:-1]).sum()) if len(j) > 1 else 0
    if count == 0:
        return Measure(float("nan"), 0)
    return Measure(foot_slide_speed_cm_s(j, c, np.arange(len(j)) / fps) / fps, count)


def contact_frames(contact_labels) -> np.ndarray:
    """(N,) bool: the frames in contact, where the pelvis label or a wrist label exceeds LABEL_ON."""
    c = _labels(contact_labels)
    return (c[:, [PELVIS_LABEL, *WRIST_LABELS]] > LABEL_ON).any(axis=1)


def body_in_chair(chair: ChairMesh, joints, skeleton: Skeleton | None = None, *, hands: bool = False) -> np.ndarray:
    """(N,) bool: the frames in which a capsule of synth.contact's body (radii scaled to ``skeleton``)
    is more than PENETRATION_TOLERANCE_M inside the chair, the two hand capsules (wrist -> hand)
    counted only with ``hands`` (module docstring). joints (N, 24, 3) scene."""
    depth = capsule_penetration(chair, _joints(joints), skeleton).per_capsule_m  # (N, capsules)
    counted = np.ones(depth.shape[1], bool)
    if not hands:
        counted[list(HAND_CAPSULES)] = False
    return depth[:, counted].max(axis=1) > PENETRATION_TOLERANCE_M


def penetration_percent(in_chair, in_contact) -> Measure:
    """100 x (frames in contact with the body in the chair) / (frames in contact); NaN without a
    contact frame. in_chair, in_contact (N,) bool (``body_in_chair``, ``contact_frames``)."""
    inside, contact = np.asarray(in_chair), np.asarray(in_contact)
    if inside.shape != contact.shape or inside.ndim != 1 or inside.dtype != bool or contact.dtype != bool:
        raise UsageError(f"in_chair and in_contact must be the same (N,) bool, not {inside.shape} {inside.dtype} "
                         f"and {contact.shape} {contact.dtype}")
    count = int(contact.sum())
    return Measure(100.0 * float(inside[contact].mean()) if count else float("nan"), count)


def hands_reached(contact_labels, hand_targets) -> np.ndarray:
    """(N, 2) bool, right then left: the hand has an active target (a finite row of hand_targets
    (N, 2, 3)) and its wrist label exceeds LABEL_ON."""
    c = _labels(contact_labels)
    t = np.asarray(hand_targets, dtype=np.float64)
    if t.shape != (len(c), len(HANDS), 3):
        raise UsageError(f"hand targets must be ({len(c)}, {len(HANDS)}, 3), not {t.shape}")
    return np.all(np.isfinite(t), axis=-1) & (c[:, list(WRIST_LABELS)] > LABEL_ON)


def distance_to_contact_cm(hand_points, targets, reached) -> tuple[np.ndarray, Measure]:
    """Per hand with a target, |hand point - target| (cm) at the first frame ``reached`` holds for
    that hand, else at the last frame. hand_points (N, 2, 3) and targets (2, 3) in one frame (a
    target row NaN: that hand has none); reached (N, 2) bool (``hands_reached``). Returns ((2,) cm,
    NaN for a hand without a target; their mean over the hands with one and how many)."""
    h = np.asarray(hand_points, dtype=np.float64)
    t = np.asarray(targets, dtype=np.float64)
    r = np.asarray(reached)
    if h.ndim != 3 or h.shape[1:] != (len(HANDS), 3) or len(h) == 0 or t.shape != (len(HANDS), 3) \
            or r.shape != h.shape[:2] or r.dtype != bool:
        raise UsageError(f"hand points (N, 2, 3), targets (2, 3) and reached (N, 2) bool, not {h.shape}, {t.shape} "
                         f"and {r.shape} {r.dtype}")
    has = np.all(np.isfinite(t), axis=-1)
    at = np.where(r.any(axis=0), np.argmax(r, axis=0), len(h) - 1)  # (2,) the frame each hand is measured at
    gap = h[at, np.arange(len(HANDS))] - np.where(has[:, None], t, 0.0)
    per_hand = np.where(has, np.linalg.norm(gap, axis=-1) / CM, np.nan)
    count = int(has.sum())
    return per_hand, Measure(float(np.nanmean(per_hand)) if count else float("nan"), count)


def pooled(measures: Sequence[Measure]) -> Measure:
    """The mean of several rollouts' measures weighted by their counts (the mean over everything they
    counted); NaN where nothing was counted."""
    counted = [m for m in measures if m.count > 0]
    total = sum(m.count for m in counted)
    if not total:
        return Measure(float("nan"), 0)
    return Measure(float(sum(m.value * m.count for m in counted) / total), total)


# ---- the sequences -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EvaluationSequence:
    """One held-out attempt: name; chair (the scene is its chair frame unless placed); start, the
    recorded Motion whose last frame starts the rollout; goal, the ContactGoal (chair frame) to
    reach; interaction, the table-1 type; recording, the frames of the held-out sequence from the
    start's last frame on, with its hand_contacts (T, 2), for the reference row (None: no row)."""

    name: str
    chair: ChairMesh
    start: Motion
    goal: ContactGoal
    interaction: str = ""
    recording: Motion | None = None
    hand_contacts: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.chair, ChairMesh) or not isinstance(self.start, Motion) or \
                not isinstance(self.goal, ContactGoal):
            raise UsageError("an evaluation sequence needs a ChairMesh, a start Motion and a ContactGoal")
        if (self.recording is None) != (self.hand_contacts is None) or (
                self.recording is not None and np.shape(self.hand_contacts) != (self.recording.frame_count, len(HANDS))):
            raise UsageError("an evaluation sequence's recording comes with its (T, 2) hand contacts")


def first_contact_targets(hand_contacts, hand_targets) -> np.ndarray:
    """(2, 3) chair frame, right then left: each hand's target at the first frame its contact is on,
    NaN for a hand never in contact. hand_contacts (T, 2) bool, hand_targets (T, 2, 3)."""
    c = np.asarray(hand_contacts, dtype=bool)
    t = np.asarray(hand_targets, dtype=np.float64)
    out = np.full((len(HANDS), 3), np.nan)
    for h in range(len(HANDS)):
        if c[:, h].any():
            out[h] = t[int(np.argmax(c[:, h])), h]
    return out


def skip_reason(sequence: DatasetSequence) -> str | None:
    """Why a dataset sequence cannot be evaluated (one sentence), or None where it can."""
    if not sequence.hand_contacts.any():
        return f"{sequence.name}: no hand touches the chair ({sequence.interaction}), so there is no contact to reach"
    if sequence.motion.frame_count <= START_FRAMES:
        return (f"{sequence.name}: {sequence.motion.frame_count} frames, too few for a recorded start of "
                f"{START_FRAMES} and a frame after it")
    return None


def evaluation_sequence(sequence: DatasetSequence) -> EvaluationSequence:
    """A dataset sequence as an attempt (module docstring, "The sequences"); UsageError where
    ``skip_reason`` gives a reason."""
    reason = skip_reason(sequence)
    if reason is not None:
        raise UsageError(reason)
    targets = first_contact_targets(sequence.hand_contacts, sequence.hand_targets)
    goal = ContactGoal(*(p if np.all(np.isfinite(p)) else FREE for p in targets))
    chair = ChairMesh(sequence.chair_vertices, sequence.chair_triangles, name=f"{sequence.name} chair")
    start = sequence.motion.frames(slice(0, START_FRAMES))
    after = slice(START_FRAMES, None)  # the recording from the first frame a rollout synthesizes
    return EvaluationSequence(sequence.name, chair, start, goal, sequence.interaction,
                              sequence.motion.frames(after), sequence.hand_contacts[after])


def seat_goal(chair: ChairMesh, *, side_m: float = SEAT_CONTACT_SIDE_M) -> ContactGoal:
    """Both hands on the seat, ``side_m`` to either side of the chair frame's origin (right hand at -y),
    each on the surface point closest to the seat's top there: the top is where a ray dropped onto the
    origin from above the mesh first meets it (the seat's centre in the chair frame). The goal of an
    attempt on a chair that comes without a recording, as one steadies oneself while sitting down.
    InputError where nothing lies under the origin (the mesh is not in its chair frame)."""
    z = float(chair.surface_below(np.array([0.0, 0.0, chair.bounds[1][2] + 0.1])))
    if not np.isfinite(z):
        raise InputError(f"{chair.name or 'the chair'}: nothing lies under its chair frame's origin, so it has no seat "
                         "to put the hands on (is the mesh in its chair frame?)")
    right, left = chair.closest_points(np.array([[0.0, -side_m, z], [0.0, side_m, z]]))
    return ContactGoal(tuple(float(v) for v in right), tuple(float(v) for v in left))


def chair_attempt(name: str, chair: ChairMesh, *, goal: ContactGoal | None = None,
                  skeleton: Skeleton | None = None) -> EvaluationSequence:
    """An attempt on a chair with no recording (no reference row): the standing start
    (synth.synthesis.standing_take, 2 m in front of the chair, facing it) toward ``goal`` (default
    seat_goal). skeleton: the character (default synth.synthesis.STANDING_HEIGHT_M tall)."""
    from body.skeleton import skeleton_from_height
    from synth.synthesis import STANDING_HEIGHT_M, standing_take

    body = skeleton if skeleton is not None else skeleton_from_height(STANDING_HEIGHT_M)
    return EvaluationSequence(name, chair, standing_take(chair, body), goal if goal is not None else seat_goal(chair),
                              "standing start, hands on the seat")


# ---- scoring -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RolloutScore:
    """The metrics of one method on one sequence (cm, %, cm; NaN: nothing to measure) with their
    counts; penetration_with_hands: the same with the hand capsules; distance_per_hand_cm (right,
    left), NaN for a hand without a target; reached: the series' 20 cm rule (synth.synthesis.REACH_M)
    met within the attempt; approach_frames; frames."""

    sequence: str
    method: str
    foot_skating: Measure
    penetration: Measure
    penetration_with_hands: Measure
    distance_to_contact: Measure
    distance_per_hand_cm: tuple[float, float]
    reached: bool
    approach_frames: int
    frames: int

    def to_dict(self) -> dict:
        return {"sequence": self.sequence, "method": self.method,
                "foot_skating_cm": _number(self.foot_skating.value), "skating_steps": self.foot_skating.count,
                "penetration_percent": _number(self.penetration.value), "contact_frames": self.penetration.count,
                "penetration_with_hands_percent": _number(self.penetration_with_hands.value),
                "distance_to_contact_cm": _number(self.distance_to_contact.value),
                "distance_per_hand_cm": dict(zip(HAND_NAMES, (_number(v) for v in self.distance_per_hand_cm))),
                "reached_20cm": self.reached, "approach_frames": self.approach_frames, "frames": self.frames}


def _number(value: float) -> float | None:
    """A JSON number, None for NaN."""
    return float(value) if np.isfinite(value) else None


def score_motion(sequence: str, method: str, joints: np.ndarray, contact_labels: np.ndarray,
                 active_targets: np.ndarray, targets: np.ndarray, chair: ChairMesh, skeleton: Skeleton,
                 planted_m: np.ndarray, reached: bool) -> RolloutScore:
    """The three metrics (module docstring) of one attempt: joints (N, 24, 3) scene; contact_labels
    (N, 5) in [0, 1]; active_targets (N, 2, 3) scene (NaN: none active); targets (2, 3) scene, the
    goal's; skeleton for the capsule radii; planted_m (4,) (``planted_heights``); reached, the 20 cm
    rule's verdict."""
    approach = approach_frames(contact_labels)
    skating = foot_skating_cm(joints[:approach], feet_on_floor(joints[:approach], planted_m))
    in_contact = contact_frames(contact_labels)
    penetration = penetration_percent(body_in_chair(chair, joints, skeleton), in_contact)
    with_hands = penetration_percent(body_in_chair(chair, joints, skeleton, hands=True), in_contact)
    per_hand, distance = distance_to_contact_cm(joints[:, list(HAND_JOINTS)], targets,
                                                hands_reached(contact_labels, active_targets))
    return RolloutScore(sequence, method, skating, penetration, with_hands, distance,
                        (float(per_hand[0]), float(per_hand[1])), bool(reached), approach, len(joints))


def score_rollout(sequence: EvaluationSequence, method: str, result: SynthesisResult, skeleton: Skeleton,
                  chair: ChairMesh) -> RolloutScore:
    """A synthesized attempt's metrics: its predicted labels, its active targets, the goal as projected."""
    goal = result.report.goals[0]
    return score_motion(sequence.name, method, result.motion.joints, result.contact_labels, result.hand_targets,
                        scene_targets(chair, goal.targets), chair, skeleton, planted_heights(sequence.start.joints),
                        goal.reached_frame is not None)


def score_recording(sequence: EvaluationSequence, skeleton: Skeleton, frames: int | None = None) -> RolloutScore:
    """The reference row: the held-out recording's first ``frames`` frames after the start (all of
    them with None), its labels from synth.labels.interaction_labels with the dataset's hand
    contacts in the wrist columns, the goal's targets (projected as synthesis projects them) active
    throughout."""
    if sequence.recording is None:
        raise UsageError(f"sequence {sequence.name} carries no recording to score")
    chair = sequence.chair
    motion = sequence.recording if frames is None else sequence.recording.frames(slice(0, frames))
    labels = interaction_labels(motion, chair).labels.astype(np.float64)
    labels[:, list(WRIST_LABELS)] = sequence.hand_contacts[:motion.frame_count]
    goal = np.array([p if not isinstance(p, str) else np.full(3, np.nan) for p in sequence.goal.hands], dtype=np.float64)
    has = np.all(np.isfinite(goal), axis=-1)
    projected = project_contacts(chair, np.where(has[:, None], goal, 0.0))
    targets = scene_targets(chair, np.where((has & projected.kept)[:, None], projected.points, np.nan))
    hands = motion.joints[:, list(HAND_JOINTS)]
    reached = any(goal_reached(p, targets, reach_m=REACH_M) for p in hands)
    return score_motion(sequence.name, RECORDED, motion.joints, labels, np.broadcast_to(targets, hands.shape),
                        targets, chair, skeleton, planted_heights(sequence.start.joints), reached)


@dataclass(frozen=True)
class MethodSummary:
    """A method's pooled metrics over the sequences (``pooled``) and the share of attempts that met
    the 20 cm rule."""

    method: str
    foot_skating: Measure
    penetration: Measure
    penetration_with_hands: Measure
    distance_to_contact: Measure
    reached_share: float
    sequences: int

    def value(self, metric: str) -> float:
        return {"foot_skating_cm": self.foot_skating, "penetration_percent": self.penetration,
                "distance_to_contact_cm": self.distance_to_contact}[metric].value

    def to_dict(self) -> dict:
        return {"method": self.method, **{m: _number(self.value(m)) for m in METRICS},
                "penetration_with_hands_percent": _number(self.penetration_with_hands.value),
                "skating_steps": self.foot_skating.count, "contact_frames": self.penetration.count,
                "hands": self.distance_to_contact.count, "reached_20cm_share": _number(self.reached_share),
                "sequences": self.sequences, "paper": PAPER_TABLE_3.get(self.method)}


def summarise(method: str, scores: Sequence[RolloutScore]) -> MethodSummary:
    """The pooled means of one method's rollouts."""
    rows = [s for s in scores if s.method == method]
    return MethodSummary(method, pooled([s.foot_skating for s in rows]), pooled([s.penetration for s in rows]),
                         pooled([s.penetration_with_hands for s in rows]), pooled([s.distance_to_contact for s in rows]),
                         float(np.mean([s.reached for s in rows])) if rows else float("nan"), len(rows))


# ---- every method on every sequence ------------------------------------------------------------------------
@dataclass(frozen=True)
class Rollout:
    """An example attempt kept for a figure: joints (N, 24, 3) scene, targets (2, 3) scene (NaN: no
    target), the chair, the start's last frame's joints (24, 3)."""

    sequence: str
    method: str
    joints: np.ndarray
    targets: np.ndarray
    chair: ChairMesh
    start_joints: np.ndarray


@dataclass(frozen=True)
class Evaluation:
    """summaries: per method (the methods' order, then RECORDED where the sequences carry their
    recordings); scores: per sequence and method; rollouts: the kept example attempts; seconds and
    seed as run."""

    summaries: tuple[MethodSummary, ...]
    scores: tuple[RolloutScore, ...]
    rollouts: tuple[Rollout, ...]
    seconds: float
    seed: int


def _methods(methods) -> tuple[Method, ...]:
    out = tuple(methods)
    if not out or not all(isinstance(m, Method) for m in out):
        raise UsageError("methods must be a non-empty series of synth.evaluation.Method")
    if len({m.name for m in out}) != len(out) or RECORDED in {m.name for m in out}:
        raise UsageError(f"method names must differ from each other and from {RECORDED!r}")
    return out


def evaluate(networks, sequences: Sequence[EvaluationSequence], methods: Sequence[Method] = METHODS, *,
             seconds: float = DEFAULT_SECONDS, seed: int = 0, keep_rollouts: int = 3,
             progress: Callable[[str], None] | None = None) -> Evaluation:
    """Every method on every sequence (``seconds`` of synthesis from its recorded start toward its
    goal, ``seed`` for the request), scored by ``score_rollout`` and pooled per method
    (``summarise``), with the RECORDED reference row (the whole recording after the start) where the
    sequences carry their recordings. networks: as synth.synthesis.synthesize takes them. The
    attempts of the first ``keep_rollouts`` sequences are kept for a figure; ``progress`` gets a
    line per attempt."""
    methods = _methods(methods)
    sequences = tuple(sequences)
    if not sequences or not all(isinstance(s, EvaluationSequence) for s in sequences):
        raise UsageError("evaluate needs at least one EvaluationSequence")
    scores, rollouts = [], []
    for index, seq in enumerate(sequences):
        skeleton = skeleton_from_motion(seq.start)
        request = SynthesisRequest(seq.chair, (seq.goal,), start=seq.start, seconds=seconds, seed=seed,
                                   skeleton=skeleton)
        for method in methods:
            try:
                result = synthesize(networks, request, control=method.control)
            except (InputError, UsageError) as error:
                raise type(error)(f"sequence {seq.name}, {method.name}: {error}") from None
            score = score_rollout(seq, method.name, result, skeleton, request.chair)
            scores.append(score)
            if index < keep_rollouts:
                rollouts.append(Rollout(seq.name, method.name, result.motion.joints,
                                        scene_targets(request.chair, result.report.goals[0].targets), request.chair,
                                        seq.start.joints[-1]))
            if progress is not None:
                progress(f"{seq.name} {method.name}: skating {score.foot_skating.value:.2f} cm, penetration "
                         f"{score.penetration.value:.1f} %, distance {score.distance_to_contact.value:.1f} cm")
        if seq.recording is not None:
            scores.append(score_recording(seq, skeleton))
    names = [m.name for m in methods] + ([RECORDED] if any(s.method == RECORDED for s in scores) else [])
    return Evaluation(tuple(summarise(name, scores) for name in names), tuple(scores), tuple(rollouts),
                      float(seconds), int(seed))

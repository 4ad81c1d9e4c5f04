"""`fill MOTION --from T0 --to T1 --out OUT.npz` (or `--invalid`): frames of a recording replaced by
COUCH synthesis that leaves the recorded frame before them and arrives at the recorded frame after
them; every other frame is written back bit for bit.

Why a job: frames lost to an occlusion or a dropped suit leave a hole that a person sees as a jump
and a trainer has to drop; the networks can walk, stand and sit from one recorded state toward a
goal, so the hole can be bridged by motion of the kind the recording holds, on the recording's own
clock and rate, with nothing outside the hole touched.

The gap. ``--from T0 --to T1`` replaces every frame with T0 <= time <= T1; ``--invalid`` every run
of frames the Motion marks invalid (Motion.valid False), the runs filled in turn from the first, so
that a later run starts from frames an earlier one filled. A gap is bridged from its frame before
(the last frame before it) to its frame after (the first frame after it); both must be recorded
(valid). A gap at the very start or end of the take has no frame on one side and is refused (no
one-sided extension: that is the `extend` job's, toward chosen contacts). A gap whose frames before
and after lie more than MAX_GAP_S (10 s) apart is refused with that number: the rollout heads for a
goal that stands still, and the training takes reach theirs in a few seconds (sim.interactions: an
approach of 1.8-3 m, then a turn and a sit; the `extend`/`synth` default is 10 s), so a longer gap
would be filled mostly by standing at the goal and by the arrival correction below, which then
carries more of the motion than the networks do. A gap whose neighbours are no more than one 30 fps
frame apart (a gap of a frame or two at 60 fps or more) has no room for even one synthesized frame:
it is interpolated between its neighbours instead (rotations by slerp, the translation linearly:
Motion.at_times; the foot contacts the nearer neighbour's), its provenance "interpolated".

The rollout (``fill_gap``), on synth.synthesis:
- Start: the recording's valid frames up to the frame before, its last START_WINDOW_S seconds (the
  start state of synth.synthesis: the past second and the phases' onsets); the character's bone
  lengths from the recorded frames beside the gap (body.retarget.skeleton_from_motion).
- Length: the frames before and after lie L seconds apart; ceil(30 L) frames are rolled out at 30 fps,
  so the last is at or just beyond the frame after.
- Goal (synth.synthesis.RuntimeGoal, in place of the chair's sitting goal): where the recording goes,
  written as synth.features.goals writes the goal of a take that ends at the frame after. It is read
  from the recording after the gap (its valid frames over AFTER_WINDOW_S, the frame after held where
  fewer follow, as the features hold a take's last frame): sat there by synth.labels' rule (the pelvis
  on the seat for 0.2 s) -> the chair's sitting goal (the chair frame's origin, its forward axis,
  sit); else the root of the frame after (its pelvis on the ground, its facing) with its style, idle
  or walk by its ground speed (synth.features.styles).
- Hand contacts: with a chair, the hands that touch it at the frame after (synth.labels), at the
  points they touch; none where no hand does. They become active once the character sits, as every
  target in synth.synthesis.
- Chair: ``--chair`` puts the chair in the scene as `synth` does (jobs.synth.load_chair). Without it
  there is no chair, but the sensors need one: ``no_chair`` places a closed NO_CHAIR_SIDE_M (5 cm)
  cube on the floor beyond the environment sensor's reach of every root the gap can be expected to
  pass: the recorded roots beside the gap and the straight path between the frames before and after
  lie within a circle of radius R about their centre; the cube stands R + the cylinder's radius (2
  m) + its sample spheres' radius + its own half-diagonal + NO_CHAIR_MARGIN_M (1 m) from that centre,
  square to the travel. So E reads 0 at every one of those roots, as for a person in an empty room,
  no contact label can fire (a hand 5 cm from it, a pelvis 15 cm above it) and the start is never
  inside it. I has no such "nothing": it always holds the goal object's voxels seen from the root;
  here they are one small object 3.2 m away or more (R more), which is what a training take shows
  of its chair during the approach from 1.8-3 m and after the person leaves it (a distant object,
  a goal elsewhere), and not a chair 100 m off, whose voxel offsets no training frame has.
- Post-processing: synth.ik.post_process_ik (feet locked by contact, hands, pelvis) unless
  ``--no-ik``, before the correction below.

Onto the recording's clock and the arrival (``synthesized_frames``: ``correct_arrival``, ``continued``,
``seam_weights``; the check ``seam_jumps``):
1. The frame before and the rolled-out frames form a bridge sampled at the gap's frame times and at
   the frame after's time (Motion.at_times: slerp, linear translation), as `extend` samples its
   frames at the recording's rate.
2. The bridge's value at the frame after's time misses the frame after by a residual: a root
   translation and, per joint, a local rotation r_j = q_after,j q_j^-1. Each frame at the gap
   fraction u (0 at the frame before, 1 at the frame after) takes the weight w(u) = 6u^5 - 15u^4 +
   10u^3 of it (``arrival_weight``: 0 and 1 at the ends with zero first and second derivatives, so the
   correction neither jolts the departure nor the arrival): translation + w d, rotation slerp(1, r_j,
   w) q_j. At u = 1 the frame is the frame after's pose and translation exactly.
3. The seams are blended inside the gap over SEAM_BLEND_S (1/6 s, one key spacing; at most half the
   gap): the frames near the frame before are eased from the recording continued at its own
   velocity (its rotations and translation extrapolated from the frame before and the recorded frame
   VELOCITY_SPAN_S earlier; held where there is none) into the corrected synthesis, and those near
   the frame after from the synthesis into the recording continued backward from the frame after,
   by 1 - w(x), x the time to the seam over the blend's span. So the fill starts and ends at the
   recording's position and speed.
4. The joints are the forward kinematics of the poses on the character's skeleton. Check: the first
   filled frame may differ from the frame before, and the last from the frame after, by at most the
   tolerances (POSITION_TOLERANCE_M 2 cm for every joint position, ROTATION_TOLERANCE_DEG 5 deg for
   every joint's global rotation) plus the step the recording itself makes there over the same time
   (its frame before against the one VELOCITY_SPAN_S before it, its frame after against the one
   after); else InputError and nothing is written.
A recording in the SMPL+H layout gets its filled frames' fingers slerped from the frame before's to
the frame after's by w(u) (the networks move the 24 SMPL joints only) and the body's 22 joints from
the synthesis.

Output: OUT.npz, the Motion with its frames' count, times, rate, betas, gender, source and contact
source unchanged and every array bit for bit outside the gaps; the filled frames valid, their
provenance "synthesized" (or "interpolated"; names added to the recording's), their foot contacts
the predicted ones (PoseNet's ankle contacts, as synth.synthesis writes them). Beside the Motion
``filled_frames`` (the replaced frames' indices), which Motion readers ignore. stdout: a JSON report
per gap (its frames and times, how it was filled, the goal, the rollout's miss at the frame after
before the correction, the jumps at both seams).
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from body.motion import BODY_JOINTS, Motion, with_provenance_name
from body.retarget import skeleton_from_motion
from body.sampling import slerp
from body.skeleton import Skeleton, forward_kinematics
from core.errors import InputError, UsageError
from core.files import atomic_output
from core.rotations import (
    matrix_to_quat,
    quat_angle_between,
    quat_conjugate,
    quat_from_axis_angle,
    quat_multiply,
    quat_to_axis_angle,
)
from fusion.align import RigidTransform
from fusion.metrics import contact_runs
from synth.chair import ChairMesh, box_mesh
from synth.features import FeatureExtractor, character_roots
from synth.layout import CURRENT_KEY, KEY_STEP, SERIES_FPS, STYLES
from synth.sensors import EnvironmentSettings
from synth.synthesis import (
    FREE,
    PROVENANCE_NAMES,
    START_WINDOW_S,
    ContactGoal,
    RuntimeGoal,
    SynthesisRequest,
    sitting_goal,
    synthesize,
)

SYNTHESIZED = PROVENANCE_NAMES[0]
INTERPOLATED = "interpolated"
MAX_GAP_S = 10.0  # the longest time between a gap's neighbours the model bridges (module docstring)
POSITION_TOLERANCE_M = 0.02  # the issue's: every joint within 2 cm at the seams
ROTATION_TOLERANCE_DEG = 5.0  # the issue's: every joint's rotation within 5 deg at the seams
SEAM_BLEND_S = KEY_STEP / SERIES_FPS  # 1/6 s: one key spacing of the networks' time window
VELOCITY_SPAN_S = 1.0 / SERIES_FPS  # a seam's recorded velocity is measured over at least one 30 fps frame
AFTER_WINDOW_S = 1.0  # the recording after a gap its goal is read from (labels need 0.2 s runs, the speed 1/6 s)
NO_CHAIR_SIDE_M = 0.05
NO_CHAIR_MARGIN_M = 1.0
TIME_EPS_S = 1e-9


# ---- gaps --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Gap:
    """Frames first .. stop - 1 of a recording, replaced; ``before`` and ``after`` their neighbours."""

    first: int
    stop: int

    @property
    def before(self) -> int:
        return self.first - 1

    @property
    def after(self) -> int:
        return self.stop

    @property
    def frames(self) -> np.ndarray:
        return np.arange(self.first, self.stop)

    def span_s(self, motion: Motion) -> float:
        """The seconds between the frames before and after: what the fill bridges."""
        return float(motion.time[self.after] - motion.time[self.before])

    def describe(self, motion: Motion) -> str:
        t = motion.time
        return f"the gap of frames {self.first}-{self.stop - 1} ({t[self.first]:.3f}-{t[self.stop - 1]:.3f} s)"


def gap_between(motion: Motion, t0: float, t1: float) -> Gap:
    """The frames with t0 <= time <= t1 as a Gap; UsageError when t0 >= t1, when the times lie outside
    the take or hold no frame, or when the gap reaches the take's first or last frame."""
    if not (np.isfinite(t0) and np.isfinite(t1)):
        raise UsageError(f"--from and --to must be finite times in seconds, not {t0} and {t1}")
    if t0 >= t1:
        raise UsageError(f"--from ({t0:g} s) must be before --to ({t1:g} s)")
    t = motion.time
    if t1 < t[0] or t0 > t[-1]:
        raise UsageError(f"the gap {t0:g}-{t1:g} s lies outside the take, which runs from {t[0]:.3f} to {t[-1]:.3f} s")
    inside = np.flatnonzero((t >= t0) & (t <= t1))
    if inside.size == 0:
        raise UsageError(f"no frame of the take lies between {t0:g} and {t1:g} s, so there is nothing to fill")
    gap = Gap(int(inside[0]), int(inside[-1]) + 1)
    check_sides(motion, gap, UsageError)
    return gap


def invalid_gaps(motion: Motion) -> list[Gap]:
    """Every run of invalid frames as a Gap, in order; InputError for a run at the take's start or end."""
    gaps = [Gap(a, b) for a, b in contact_runs(~motion.valid)]
    for gap in gaps:
        check_sides(motion, gap, InputError)
    return gaps


def check_sides(motion: Motion, gap: Gap, error: type[Exception]) -> None:
    """``error`` when the gap has no recorded (valid) frame before or after it."""
    if gap.first == 0:
        raise error(f"{gap.describe(motion)} starts at the take's first frame, so there is no recorded frame before "
                    f"it to leave from (cut it off rather than fill it)")
    if gap.stop == motion.frame_count:
        raise error(f"{gap.describe(motion)} ends at the take's last frame, so there is no recorded frame after it to "
                    f"arrive at (cut it off, or continue the take with `extend`)")
    for side, frame in (("before", gap.before), ("after", gap.after)):
        if not motion.valid[frame]:
            raise error(f"the frame {side} {gap.describe(motion)} (frame {frame}) is invalid, so the fill has no "
                        f"recorded frame to meet there (widen the gap, or use --invalid)")


def check_span(motion: Motion, gap: Gap, error: type[Exception], max_gap_s: float = MAX_GAP_S) -> None:
    """``error`` naming the limit when the gap's neighbours lie more than ``max_gap_s`` apart."""
    span = gap.span_s(motion)
    if span > max_gap_s + TIME_EPS_S:
        raise error(f"{gap.describe(motion)} spans {span:.2f} s between its recorded neighbours, longer than the "
                    f"{max_gap_s:g} s the model can bridge")


def interpolates(motion: Motion, gap: Gap) -> bool:
    """Whether the gap's neighbours are no more than one 30 fps frame apart (module docstring)."""
    return gap.span_s(motion) <= 1.0 / SERIES_FPS + TIME_EPS_S


# ---- frames of a recording ---------------------------------------------------------------------------
def valid_before(motion: Motion, frame: int, seconds: float) -> np.ndarray:
    """The valid frames that run without a break up to ``frame`` (included), at most ``seconds`` back."""
    t, valid = motion.time, motion.valid
    first = frame
    while first > 0 and valid[first - 1] and t[frame] - t[first - 1] <= seconds + TIME_EPS_S:
        first -= 1
    return np.arange(first, frame + 1)


def valid_after(motion: Motion, frame: int, seconds: float) -> np.ndarray:
    """The valid frames that run without a break from ``frame`` (included), at most ``seconds`` on."""
    t, valid = motion.time, motion.valid
    last = frame
    while last + 1 < motion.frame_count and valid[last + 1] and t[last + 1] - t[frame] <= seconds + TIME_EPS_S:
        last += 1
    return np.arange(frame, last + 1)


def held(motion: Motion) -> Motion:
    """A Motion spanning at least one 30 fps frame: its last frame held 1/30 s on where it spans less
    (synth.features' rule beyond a take's end: a person holding still)."""
    t = motion.time
    if t[-1] - t[0] >= 1.0 / SERIES_FPS - TIME_EPS_S:
        return motion
    k = [motion.frame_count - 1] * 2  # the arrays taken directly: a Motion of two equal times is refused
    return Motion(motion.poses[k], motion.trans[k], motion.joints[k], np.array([t[-1], t[-1] + 1.0 / SERIES_FPS]),
                  betas=motion.betas, gender=motion.gender, mocap_framerate=float(SERIES_FPS),
                  foot_contacts=motion.foot_contacts[k], valid=motion.valid[k], source=motion.source,
                  contact_source=motion.contact_source)


def velocity_reference(motion: Motion, seam: int, frames: np.ndarray, backward: bool) -> int | None:
    """The recorded frame among ``frames`` at least VELOCITY_SPAN_S before (``backward``) or after the
    seam frame, nearest to it: the seam's velocity is measured against it; None where there is none."""
    t = motion.time
    if backward:
        ok = frames[t[frames] <= t[seam] - VELOCITY_SPAN_S + TIME_EPS_S]
        return int(ok[-1]) if ok.size else None
    ok = frames[t[frames] >= t[seam] + VELOCITY_SPAN_S - TIME_EPS_S]
    return int(ok[0]) if ok.size else None


# ---- the scene without a chair -----------------------------------------------------------------------
def no_chair(roots: np.ndarray, travel_from: np.ndarray, travel_to: np.ndarray) -> ChairMesh:
    """The stand-in for no chair (module docstring): a closed NO_CHAIR_SIDE_M cube on the floor, beyond
    the environment sensor's reach of every one of ``roots`` (N, 3) and of the straight path between
    the two roots ``travel_from`` and ``travel_to``, square to that path."""
    path = np.linspace(np.asarray(travel_from, dtype=np.float64), np.asarray(travel_to, dtype=np.float64), 11)
    points = np.concatenate([np.asarray(roots, dtype=np.float64).reshape(-1, 3), path])[:, :2]
    centre = points.mean(axis=0)
    radius = float(np.linalg.norm(points - centre, axis=1).max())
    sensor = EnvironmentSettings()
    half_diagonal = NO_CHAIR_SIDE_M * np.sqrt(3.0) / 2.0
    distance = radius + sensor.radius_m + sensor.reach_m + half_diagonal + NO_CHAIR_MARGIN_M
    travel = (np.asarray(travel_to, dtype=np.float64) - np.asarray(travel_from, dtype=np.float64))[:2]
    length = float(np.linalg.norm(travel))
    side = np.array([-travel[1], travel[0]]) / length if length > 0.01 else np.array([1.0, 0.0])
    place = np.array([*(centre + distance * side), 0.0])
    half = NO_CHAIR_SIDE_M / 2.0
    vertices, triangles = box_mesh([-half, -half, 0.0], [half, half, NO_CHAIR_SIDE_M])
    return ChairMesh(vertices, triangles, RigidTransform(np.eye(3), place),
                     name=f"no chair (a {100 * NO_CHAIR_SIDE_M:g} cm cube {distance:.1f} m away)")


# ---- the goal ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ArrivalGoal:
    """What the recording does at the frame after a gap: the run-time goal, the hand contacts (chair
    frame; () where no hand touches the chair) and the action's name."""

    goal: RuntimeGoal
    contacts: tuple
    action: str


def arrival_goal(extractor: FeatureExtractor, after: Motion, *, hands: bool) -> ArrivalGoal:
    """The goal of a take that ends at ``after``'s first frame (module docstring, "Goal"), read from
    ``after`` (the recording from the frame after on, spanning at least one 30 fps frame); with
    ``hands`` the contacts of the hands touching the chair there."""
    q = extractor.take_quantities(after)
    if q.seated[0]:
        position, direction, actions = (a[CURRENT_KEY] for a in sitting_goal(extractor.chair))
    else:
        position, direction, actions = q.root_position[0], q.root_facing[0], q.styles[0]
    goal = RuntimeGoal(position, direction, actions)
    points = [tuple(float(v) for v in q.hand_targets[0, h]) if hands and q.hand_contacts[0, h] else FREE
              for h in range(q.hand_contacts.shape[1])]
    contacts = () if all(isinstance(p, str) for p in points) else (ContactGoal(*points),)
    return ArrivalGoal(goal, contacts, STYLES[int(np.argmax(goal.actions))])


# ---- the arrival correction and the seams (pure) -----------------------------------------------------
def arrival_weight(u) -> np.ndarray:
    """w(u) = 6u^5 - 15u^4 + 10u^3 of u clipped to [0, 1]: 0 at 0, 1 at 1, no slope nor curvature at either."""
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
    return u ** 3 * (10.0 + u * (-15.0 + 6.0 * u))


def correct_arrival(rotations: np.ndarray, trans: np.ndarray, u: np.ndarray, target_rotations: np.ndarray,
                    target_trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint local rotations (n, J, 4) and translations (n, 3) at gap fractions u (n,), the last row
    at u = 1 -> the same with the residual to the target frame ((J, 4), (3,)) at the last row
    distributed by arrival_weight(u): translation + w d, rotation slerp(1, r_j, w) q_j with r_j =
    target_j q_j(last)^-1 (module docstring, step 2)."""
    q = np.asarray(rotations, dtype=np.float64)
    w = arrival_weight(u)
    residual = quat_multiply(np.asarray(target_rotations, dtype=np.float64), quat_conjugate(q[-1]))  # (J, 4)
    identity = np.zeros_like(residual)
    identity[:, 0] = 1.0
    share = slerp(np.broadcast_to(identity, q.shape), np.broadcast_to(residual, q.shape), w[:, None])
    moved = np.asarray(trans, dtype=np.float64) + w[:, None] * (np.asarray(target_trans) - trans[-1])
    return quat_multiply(share, q), moved


def continued(seam_rotations: np.ndarray, seam_trans: np.ndarray, seam_time: float, reference, at: np.ndarray):
    """The recording continued from a seam frame (per-joint local rotations (J, 4), translation (3,),
    time) at the velocity it has against ``reference`` (the same three of another recorded frame, or
    None: held): (rotations (n, J, 4), translations (n, 3)) at the times ``at``. The reference may
    lie before the seam (continued forward) or after it (continued backward)."""
    q0, p0 = np.asarray(seam_rotations, dtype=np.float64), np.asarray(seam_trans, dtype=np.float64)
    n = len(at)
    if reference is None:
        return np.broadcast_to(q0, (n,) + q0.shape).copy(), np.broadcast_to(p0, (n, 3)).copy()
    ref_q, ref_p, ref_t = reference
    s = (np.asarray(at, dtype=np.float64) - seam_time) / (seam_time - ref_t)  # recorded steps on from the seam
    turn = quat_to_axis_angle(quat_multiply(q0, quat_conjugate(ref_q)))  # (J, 3): one step's turn
    q = quat_multiply(quat_from_axis_angle(s[:, None, None] * turn[None]), np.broadcast_to(q0, (n,) + q0.shape))
    return q, p0 + s[:, None] * (p0 - np.asarray(ref_p, dtype=np.float64))


def seam_weights(at: np.ndarray, start: float, end: float, span: float) -> tuple[np.ndarray, np.ndarray]:
    """(departure, arrival) weights (n,) of the recording continued at the seams for frames at times
    ``at`` between ``start`` and ``end``: 1 - w(x), x the time to the seam over ``span``."""
    at = np.asarray(at, dtype=np.float64)
    return 1.0 - arrival_weight((at - start) / span), 1.0 - arrival_weight((end - at) / span)


def blend(q: np.ndarray, p: np.ndarray, q_other: np.ndarray, p_other: np.ndarray, weight: np.ndarray):
    """Rotations slerped and translations lerped toward the other's by ``weight`` (n,)."""
    return slerp(q, q_other, weight[:, None]), p + weight[:, None] * (p_other - p)


# ---- the seams' check ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SeamJump:
    """How far a filled frame lies from the recorded frame beside it: position_m (the largest joint
    distance), rotation_deg (the largest joint's global rotation angle), and what was allowed (the
    tolerances plus the recording's own step there over the same time)."""

    position_m: float
    rotation_deg: float
    allowed_position_m: float
    allowed_rotation_deg: float

    @property
    def within(self) -> bool:
        return self.position_m <= self.allowed_position_m and self.rotation_deg <= self.allowed_rotation_deg

    def to_dict(self) -> dict:
        return {"position_cm": float(100 * self.position_m), "rotation_deg": float(self.rotation_deg),
                "allowed_position_cm": float(100 * self.allowed_position_m),
                "allowed_rotation_deg": float(self.allowed_rotation_deg)}


def _difference(joints_a, rotations_a, joints_b, rotations_b) -> tuple[float, float]:
    """(largest joint distance m, largest global rotation angle deg) between two frames' (24, 3)
    positions and (24, 3, 3) rotations."""
    distance = float(np.linalg.norm(np.asarray(joints_a) - np.asarray(joints_b), axis=-1).max())
    angle = quat_angle_between(matrix_to_quat(np.asarray(rotations_a)), matrix_to_quat(np.asarray(rotations_b)))
    return distance, float(np.degrees(angle.max()))


def _pose_difference(skeleton: Skeleton, poses_a, trans_a, poses_b, trans_b) -> tuple[float, float]:
    """``_difference`` of two (1, 72) SMPL poses with their (1, 3) translations on ``skeleton``."""
    a, b = forward_kinematics(skeleton, poses_a, trans_a), forward_kinematics(skeleton, poses_b, trans_b)
    return _difference(a.positions[0], a.rotations[0], b.positions[0], b.rotations[0])


def seam_jump(filled_joints, filled_rotations, recorded_joints, recorded_rotations, step) -> SeamJump:
    """The jump from a recorded frame to the filled one beside it, allowed the tolerances plus ``step``
    ((m, deg): the recording's own step there over the same time)."""
    position, rotation = _difference(filled_joints, filled_rotations, recorded_joints, recorded_rotations)
    return SeamJump(position, rotation, POSITION_TOLERANCE_M + step[0], ROTATION_TOLERANCE_DEG + step[1])


# ---- one gap -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GapFill:
    """The filled frames of one gap, in the recording's layout: poses (n, 72 or 156), trans (n, 3),
    joints (n, 24, 3), foot_contacts (n, 4); method ("synthesized" or "interpolated"); report (JSON)."""

    poses: np.ndarray
    trans: np.ndarray
    joints: np.ndarray
    foot_contacts: np.ndarray
    method: str
    report: dict


def _local_quats(poses: np.ndarray) -> np.ndarray:
    """(n, 72) SMPL axis-angle -> (n, 24, 4)."""
    return quat_from_axis_angle(np.asarray(poses).reshape(len(poses), -1, 3))


def _poses(quats: np.ndarray) -> np.ndarray:
    """(n, 24, 4) -> (n, 72) axis-angle."""
    return quat_to_axis_angle(quats).reshape(len(quats), -1)


def _in_layout(motion: Motion, gap: Gap, smpl: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The filled frames' SMPL poses (n, 72) in the recording's layout: SMPL as they are; SMPL+H with
    the body's 22 joints from them and the fingers slerped from the frame before's to the frame
    after's by arrival_weight(u) (module docstring)."""
    if motion.layout == "smpl":
        return smpl
    body = 3 * BODY_JOINTS  # the 22 body joints' values, both layouts' first
    fingers = _local_quats(motion.poses[[gap.before, gap.after], body:])  # (2, 30, 4)
    w = arrival_weight(u)[:, None]
    between = slerp(np.broadcast_to(fingers[0], (len(u),) + fingers.shape[1:]),
                    np.broadcast_to(fingers[1], (len(u),) + fingers.shape[1:]), w)
    return np.concatenate([smpl[:, :body], _poses(between)], axis=1)


@dataclass(frozen=True)
class GapContext:
    """A gap and the recording around it: times (n,) of its frames; u (n,) their gap fractions;
    start_frames, after_frames the recorded valid frames before (up to the frame before, at most
    START_WINDOW_S) and after it (from the frame after, at most AFTER_WINDOW_S); the frames the seams'
    velocities are measured against (None: none); skeleton: the character's, from those frames."""

    gap: Gap
    times: np.ndarray
    u: np.ndarray
    start_frames: np.ndarray
    after_frames: np.ndarray
    before_reference: int | None
    after_reference: int | None
    skeleton: Skeleton


def gap_context(motion: Motion, gap: Gap) -> GapContext:
    """The recording around ``gap`` (GapContext)."""
    t = motion.time
    start = valid_before(motion, gap.before, START_WINDOW_S)
    after = valid_after(motion, gap.after, AFTER_WINDOW_S)
    times = t[gap.frames]
    return GapContext(gap, times, (times - t[gap.before]) / gap.span_s(motion), start, after,
                      velocity_reference(motion, gap.before, start, backward=True),
                      velocity_reference(motion, gap.after, after, backward=False),
                      skeleton_from_motion(motion.frames(np.concatenate([start, after]))))


@dataclass(frozen=True)
class FilledFrames:
    """Filled frames before their check: poses (n, 72 or 156, the recording's layout), trans (n, 3),
    joints (n, 24, 3), rotations (n, 24, 3, 3) global, foot_contacts (n, 4); report: how they came."""

    poses: np.ndarray
    trans: np.ndarray
    joints: np.ndarray
    rotations: np.ndarray
    foot_contacts: np.ndarray
    report: dict


def interpolated_frames(motion: Motion, context: GapContext) -> FilledFrames:
    """The gap's frames between its neighbours by Motion.at_times (slerp, linear translation), the
    joints by forward kinematics."""
    gap = context.gap
    ends = motion.frames(np.array([gap.before, gap.after])).at_times(context.times)
    fk = forward_kinematics(context.skeleton, ends.smpl_poses, ends.trans)
    return FilledFrames(ends.poses, ends.trans, fk.positions, fk.rotations, ends.foot_contacts, {})


def _recorded_state(motion: Motion, frame: int | None):
    """(local rotations (24, 4), translation (3,), time) of a recorded frame; None for None."""
    if frame is None:
        return None
    return _local_quats(motion.smpl_poses[frame:frame + 1])[0], motion.trans[frame], float(motion.time[frame])


def rollout_scene(motion: Motion, context: GapContext, chair: ChairMesh | None) -> ChairMesh:
    """The chair, or without one the stand-in ``no_chair`` beyond the sensors' reach of the gap."""
    if chair is not None:
        return chair
    frames = np.concatenate([context.start_frames, context.after_frames])
    roots = character_roots(motion.joints[frames])[0]
    before = len(context.start_frames) - 1
    return no_chair(roots, roots[before], roots[before + 1])


def synthesized_frames(networks, motion: Motion, context: GapContext, chair: ChairMesh | None,
                       post_process) -> FilledFrames:
    """The gap's frames rolled out toward the frame after, put on the recording's clock, corrected
    to arrive and eased into the recording at both seams (module docstring, steps 1-4)."""
    gap, t, skeleton = context.gap, motion.time, context.skeleton
    t_before, t_after = float(t[gap.before]), float(t[gap.after])
    span = t_after - t_before
    start_frames = context.start_frames
    if start_frames.size < 2 or t_before - t[start_frames[0]] < 1.0 / SERIES_FPS - TIME_EPS_S:
        raise InputError(f"{gap.describe(motion)} has {start_frames.size} recorded frame(s) without a break before "
                         f"it, and the rollout starts from at least 1/{SERIES_FPS} s of recorded motion")
    scene = rollout_scene(motion, context, chair)
    arrival = arrival_goal(FeatureExtractor(scene), held(motion.frames(context.after_frames)), hands=chair is not None)
    frames = int(np.ceil(span * SERIES_FPS - TIME_EPS_S))
    request = SynthesisRequest(scene, arrival.contacts, start=motion.frames(start_frames),
                               seconds=frames / SERIES_FPS, skeleton=skeleton, goal=arrival.goal)
    result = synthesize(networks, request, post_process=post_process)
    rolled = result.motion

    # 1. the frame before and the rollout sampled at the gap's times and the frame after's
    first = slice(gap.before, gap.before + 1)
    bridge = Motion(np.concatenate([motion.smpl_poses[first], rolled.poses]),
                    np.concatenate([motion.trans[first], rolled.trans]),
                    np.concatenate([motion.joints[first], rolled.joints]), np.concatenate([[t_before], rolled.time]),
                    foot_contacts=np.concatenate([motion.foot_contacts[first], rolled.foot_contacts]))
    sampled = bridge.at_times(np.concatenate([context.times, [t_after]]))
    q, p = _local_quats(sampled.smpl_poses), sampled.trans
    target = slice(gap.after, gap.after + 1)
    miss = _pose_difference(skeleton, sampled.smpl_poses[-1:], p[-1:], motion.smpl_poses[target], motion.trans[target])

    # 2. the residual at the frame after spread over the gap
    q, p = correct_arrival(q, p, np.concatenate([context.u, [1.0]]), _local_quats(motion.smpl_poses[target])[0],
                           motion.trans[gap.after])
    q, p = q[:-1], p[:-1]

    # 3. the seams eased from and into the recording continued at its own velocity
    weights = seam_weights(context.times, t_before, t_after, min(SEAM_BLEND_S, span / 2.0))
    for seam, reference, weight in ((gap.before, context.before_reference, weights[0]),
                                    (gap.after, context.after_reference, weights[1])):
        near = weight > 0.0
        if near.any():
            cq, cp = continued(*_recorded_state(motion, seam), _recorded_state(motion, reference), context.times[near])
            q[near], p[near] = blend(q[near], p[near], cq, cp, weight[near])

    # 4. the joints, and the poses in the recording's layout
    smpl = _poses(q)
    fk = forward_kinematics(skeleton, smpl, p)
    report = {"goal": {"action": arrival.action, "position": arrival.goal.position.tolist(),
                       "direction": arrival.goal.direction.tolist(), "actions": arrival.goal.actions.tolist()},
              "hand_contacts": [[None if isinstance(h, str) else h.tolist() for h in g.hands]
                                for g in arrival.contacts],
              "chair": scene.name, "rollout_frames": frames,
              "rollout_miss": {"position_cm": 100 * miss[0], "rotation_deg": miss[1]},
              "messages": list(result.report.messages)}
    return FilledFrames(_in_layout(motion, gap, smpl, context.u), p, fk.positions, fk.rotations,
                        sampled.foot_contacts[:-1], report)


def _seam_steps(motion: Motion, skeleton: Skeleton, context: GapContext) -> list[tuple[float, float]]:
    """Per seam (departure, arrival) the recording's own step ((m, deg)) over the time between the
    seam frame and the filled frame beside it (0 where there is no reference frame)."""
    t, gap = motion.time, context.gap
    steps = []
    for seam, reference, filled_time in ((gap.before, context.before_reference, context.times[0]),
                                         (gap.after, context.after_reference, context.times[-1])):
        if reference is None:
            steps.append((0.0, 0.0))
            continue
        fk = forward_kinematics(skeleton, motion.smpl_poses[[seam, reference]])
        position, rotation = _difference(motion.joints[seam], fk.rotations[0], motion.joints[reference],
                                         fk.rotations[1])
        scale = abs(filled_time - t[seam]) / abs(t[reference] - t[seam])
        steps.append((position * scale, rotation * scale))
    return steps


def seam_jumps(motion: Motion, context: GapContext, filled: FilledFrames) -> dict[str, SeamJump]:
    """{"departure": the first filled frame against the frame before, "arrival": the last against the
    frame after} (module docstring, step 4)."""
    gap = context.gap
    steps = _seam_steps(motion, context.skeleton, context)
    recorded = forward_kinematics(context.skeleton, motion.smpl_poses[[gap.before, gap.after]]).rotations
    return {"departure": seam_jump(filled.joints[0], filled.rotations[0], motion.joints[gap.before], recorded[0],
                                   steps[0]),
            "arrival": seam_jump(filled.joints[-1], filled.rotations[-1], motion.joints[gap.after], recorded[1],
                                 steps[1])}


def fill_gap(networks, motion: Motion, gap: Gap, chair: ChairMesh | None, *, post_process=None) -> GapFill:
    """The frames that bridge ``gap`` of ``motion`` (module docstring): synthesized by ``networks``
    with ``chair`` in the scene (None: no chair) and ``post_process`` (synth.ik.post_process_ik or
    None), or interpolated where the gap's neighbours are a 30 fps frame apart or less; InputError
    where they do not meet the recording within the tolerances."""
    context = gap_context(motion, gap)
    if interpolates(motion, gap):
        filled, method = interpolated_frames(motion, context), INTERPOLATED
    else:
        filled, method = synthesized_frames(networks, motion, context, chair, post_process), SYNTHESIZED
    jumps = seam_jumps(motion, context, filled)
    for name, jump in jumps.items():
        if not jump.within:
            side = "before" if name == "departure" else "after"
            raise InputError(f"the fill of {gap.describe(motion)} does not meet the recorded frame {side} it: "
                             f"{100 * jump.position_m:.1f} cm and {jump.rotation_deg:.1f} deg off, "
                             f"{100 * jump.allowed_position_m:.1f} cm and {jump.allowed_rotation_deg:.1f} deg allowed")
    report = {"first_frame": gap.first, "last_frame": gap.stop - 1, "from_s": float(context.times[0]),
              "to_s": float(context.times[-1]), "bridged_s": gap.span_s(motion), "method": method, **filled.report,
              **{name: jump.to_dict() for name, jump in jumps.items()}}
    return GapFill(np.asarray(filled.poses), np.asarray(filled.trans), np.asarray(filled.joints),
                   np.asarray(filled.foot_contacts, bool), method, report)


# ---- the recording -------------------------------------------------------------------------------------
def splice(motion: Motion, gap: Gap, fill: GapFill) -> Motion:
    """``motion`` with the gap's frames replaced by ``fill`` (valid, provenance its method, the name
    added to the recording's); every other frame's values as they were."""
    names, code = with_provenance_name(motion.provenance_names, fill.method)
    k = gap.frames
    poses, trans, joints = motion.poses.copy(), motion.trans.copy(), motion.joints.copy()
    feet, valid, provenance = motion.foot_contacts.copy(), motion.valid.copy(), motion.provenance.copy()
    poses[k], trans[k], joints[k], feet[k] = fill.poses, fill.trans, fill.joints, fill.foot_contacts
    valid[k] = True
    provenance[k] = code
    return Motion(poses, trans, joints, motion.time, betas=motion.betas, gender=motion.gender,
                  mocap_framerate=motion.mocap_framerate, foot_contacts=feet, valid=valid, source=motion.source,
                  provenance=provenance, provenance_names=names, contact_source=motion.contact_source)


def fill_motion(networks, motion: Motion, gaps: list[Gap], chair: ChairMesh | None, *,
                post_process=None) -> tuple[Motion, list[dict]]:
    """``motion`` with every gap filled in turn (each from the recording as the ones before left it),
    and each gap's report. ``networks`` may be None where every gap is interpolated."""
    reports = []
    for gap in gaps:
        fill = fill_gap(networks, motion, gap, chair, post_process=post_process)
        motion = splice(motion, gap, fill)
        reports.append(fill.report)
    return motion, reports


def run(args) -> int:
    from ingest.motion_files import read_motion
    from jobs.synth import load_chair, load_networks
    from synth.ik import post_process_ik

    out = Path(args.out)
    if out.suffix.lower() != ".npz":
        raise UsageError(f"--out must be a .npz (a Motion), not {out.name}")
    if args.invalid == (args.from_ is not None or args.to is not None):
        raise UsageError("give either --from T0 --to T1 or --invalid")
    if not args.invalid and (args.from_ is None or args.to is None):
        raise UsageError("--from and --to come together: the first and last time of the gap in seconds")
    recorded = read_motion(Path(args.motion))
    if args.invalid:
        gaps = invalid_gaps(recorded)
        error = InputError
    else:
        gaps = [gap_between(recorded, args.from_, args.to)]
        error = UsageError
    for gap in gaps:
        check_span(recorded, gap, error)
    chair, chair_info = (None, None) if args.chair is None else load_chair(Path(args.chair), args.chair_frame,
                                                                           args.chair_pose)
    networks, ckpt = None, None
    if any(not interpolates(recorded, gap) for gap in gaps):  # a gap or two of interpolation needs no model
        networks, ckpt = load_networks(args.ckpt)
    filled, reports = fill_motion(networks, recorded, gaps, chair, post_process=None if args.no_ik else post_process_ik)
    if not gaps:
        print(f"{args.motion}: no frame is invalid, so the take is written unchanged", file=sys.stderr)
    for report in reports:
        for message in report.get("messages", []):
            print(message, file=sys.stderr)
    frames = np.concatenate([g.frames for g in gaps]) if gaps else np.zeros(0, np.int64)
    with atomic_output(out, "wb") as handle:
        np.savez(handle, **filled.to_arrays(), filled_frames=frames)
    print(json.dumps({"out": str(out), "frames": filled.frame_count, "fps": filled.mocap_framerate,
                      "filled_frames": int(frames.size), "checkpoint": None if ckpt is None else str(ckpt),
                      "chair": chair_info, "gaps": reports}))
    return 0


__all__ = ["Gap", "arrival_goal", "arrival_weight", "correct_arrival", "fill_gap", "fill_motion", "gap_between",
           "invalid_gaps", "no_chair", "run", "splice"]

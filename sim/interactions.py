"""Procedural human-chair interactions of the six kinds of COUCH's table 1 (supplementary), on the
SMPL skeleton, with a random parametric chair (sim.chairs).

Why: the COUCH models learn from 500 captured sequences split by interaction type (right hand 17.3 %,
left hand 14.0 %, both hands 28.9 %, no contact 17.4 %, free interaction 15.2 %, locomotion 7.2 %);
without the dataset the project generates kinematic sequences of the same kinds, with the contact
labels and hand targets the models train on, so the sensors, labels and models can be exercised.

Frames: the scene frame is the chair frame (sim.chairs: origin on the floor under the seat centre,
x forward, the way a seated person faces; y to the sitter's left; z up; metres). 30 fps by default.

Machinery: sim.capture's script (C2 channel transitions, foot tracks with heel-off, swing and heel
strike, legs by two-bone IK onto exactly planted feet, sim.capture.pose_body), so a planted heel or
toe does not move while its flag is set. New here: the path (approach from a random place in front
of the chair, turn, sit at a place the chair's backrest and armrests leave free, stand up, leave in a
random direction) and the arms, posed by IK on top of the channels' hanging arms (_pose_arms):
- Rest: while seated the hand joint (SMPL right_hand / left_hand) lies on the top of its thigh
  (THIGH_TOP_M above the femur, at a random place along it), blended in (quintic) over REST_IN of
  the sit-down and out over REST_OUT of the stand-up, while the pelvis is high: the hands ride on
  the thighs as the body goes down and comes up, and none hangs into the seat.
- Touch: the hand goes from the thigh to a point of sim.chairs.contact_regions lifted
  HAND_CLEARANCE_M (the palm's flesh lies on the surface), on a quintic blend raised by an arc over
  the chair's edges, holds it (the contact frames are those of the full hold) and goes back; the
  palm turns down onto the surface, the wrist raised and bent at most WRIST_BEND_MAX_DEG.
- Elbow: two-bone IK (shoulder-elbow-wrist), the elbow only flexing; its swivel about the
  shoulder-hand line and the touch's arc are chosen from a few candidates, the most natural first
  (elbow back and a little out, no arc), as the first whose upper arm, forearm and hand keep out of
  the chair (exact distances to sim.chairs' parts, the flesh ARM_FLESH_M, _flesh). So the arms stay out
  of the seat, the armrests and the backrest: body.capsules' arm capsules at most 1.8 cm in over
  seeds 0-139 of every type, deepest on touches (the palm's flesh on the surface), the whole body at
  most 2 cm (tests/test_interactions.py); the pose is the channels' own wherever no blend is on.

Kinds: "right_hand" / "left_hand" (one hand touches: the armrest top, the seat's side edge, or
the backrest's top at that side where it is low and there are no armrests), "both_hands" (both at
once), "no_contact" (sits, hands on the thighs, no touch), "free_interaction" (a random mix of the
above while seated, at least one touch), "locomotion" (walks up to the chair, stops, turns and walks
away without sitting).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from body.capsules import REFERENCE_HEIGHT_M, capsule_radius
from body.motion import Motion
from body.skeleton import JOINT_INDEX, Skeleton, forward_kinematics, skeleton_from_height
from core.errors import UsageError
from ingest.dataset_files import INTERACTION_TYPES
from sim.capture import (
    ARMS_DOWN,
    CHANNELS,
    SIDES,
    SIT_HIP_ABOVE_SEAT_M,
    _body,
    _Channels,
    _detour,
    _ease,
    _FootTrack,
    _frame,
    _matrices_to_poses,
    _Script,
    _sway,
    _unit,
    pose_body,
    two_bone_ik,
)
from sim.chairs import (
    CHAIR_KINDS,
    ChairParameters,
    chair_kind_shares,
    chair_parts,
    contact_regions,
    random_chair_parameters,
)

J = JOINT_INDEX
# Table 1 of the COUCH supplementary: the interaction types and their shares of the dataset (%).
INTERACTION_SHARES = {"right_hand": 17.3, "left_hand": 14.0, "both_hands": 28.9, "no_contact": 17.4,
                      "free_interaction": 15.2, "locomotion": 7.2}
assert tuple(INTERACTION_SHARES) == INTERACTION_TYPES  # the dataset layout's names, in table 1's order
HANDS = ("right", "left")  # hand_contacts / hand_targets column order (synth.labels' order)
HAND_CLEARANCE_M = 0.015  # the hand joint this far above the touched surface (the palm's flesh)
REACH_SHARE = 0.93  # a target is used only within this share of the arm's length from the shoulder
BACK_CLEARANCE_M = 0.15  # the seated pelvis joint this far in front of the backrest (its capsule is 9 cm)
HIP_FLESH_M = 0.085  # the flesh outside a hip joint that must pass between the armrests (its capsule is 8 cm)
# an armrest is touched at least this far ahead of the seated hip: nearer, the hand lies right below the shoulder,
# and the elbow has no room between the armrest, the backrest and the trunk
ARMREST_AHEAD_M = 0.10
# a backrest's top is touched only this far below the seated shoulder: a higher one leaves the forearm level with
# it, and the hand would lie along the top's edge or pass the shoulder on the way
BACK_TOP_BELOW_SHOULDER_M = 0.15
SOURCE_INTERACTION = "sim.interactions"
THIGH_RADIUS_M = capsule_radius("right_hip", "right_knee")  # body.capsules' thigh and shin
SHIN_RADIUS_M = capsule_radius("right_knee", "right_ankle")
THIGH_SHIN_MARGIN_M = -0.01  # the thigh and shin capsules may touch the seat's front edge 1 cm deep (soft tissue)
THIGH_TOP_M = 0.08  # a resting hand joint this far above the femur: the thigh's upper flesh (6.5 cm) and the palm
REST_SHARE = (0.45, 0.65)  # drawn per hand: where along the thigh (hip 0, knee 1) it rests
REST_OUT_M = (0.0, 0.03)  # and how far to the thigh's outside (less where an armrest is near: _rest_room)
# a resting hand keeps this far from the armrests: beyond synth.labels' 5 cm reach of a hand contact, with 1.5 to spare
REST_CLEARANCE_M = 0.065
REST_IN = (0.0, 0.55)  # the hands go to the thighs over this part of the sit-down, while the pelvis is high,
REST_OUT = (0.6, 1.0)  # and leave them over this part of the stand-up, once it is high again
# The flesh the generator keeps out of the chair round the upper arm, forearm and hand of a person of
# FLESH_HEIGHT_M: body.capsules' arm capsules (the project's penetration measure) half a centimetre over,
# so that measure finds the arms clear; scaled with the skeleton's height as capsule_radii scales them.
ARM_FLESH_MARGIN_M = 0.005
ARM_FLESH_M = tuple(capsule_radius(a, b) + ARM_FLESH_MARGIN_M for a, b in (
    ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"), ("right_wrist", "right_hand")))
FLESH_HEIGHT_M = REFERENCE_HEIGHT_M
ARM_SAMPLES = 5  # points per bone for that check
ARM_CHECK_STRIDE = 2  # that check on every second frame of the rest pose (slow), on every frame of a touch
ARM_NEAR_M = 0.06  # a hand goal is kept this much farther from the shoulder than the folded arm reaches
ARM_REACH_SHARE = 0.99  # a hand (or wrist) goal is drawn in to this share of the arm's length (_within_reach)
ARM_SOFT_M = 0.03  # over the last this of the reach, and of the folded arm's nearness
PREFERRED_SWIVEL_DEG = 25.0  # the elbow's pole: backwards across the shoulder-hand line, this far towards the outside
SWIVELS_DEG = np.arange(-40.0, 91.0, 10.0)  # the swivels tried where the preferred one meets the chair
LIFTS_M = (0.0, 0.03, 0.06, 0.09, 0.12, 0.16)  # how high a reaching hand may arc over the chair's edges
PALM_PITCH_DEG = 15.0  # a touching hand's fingers this far below its wrist (_palm_direction)
PALM_PITCH_MAX_DEG = 60.0  # and at most this far, where the wrist must come nearer the shoulder
WRIST_BEND_MAX_DEG = 60.0  # the hand bone at most this far from the forearm's line
HAND_TWIST_MAX_DEG = 90.0  # and turned about itself (the forearm's pronation) at most this far to face the palm down
ARM_DEPTH_SLACK_M = 0.002  # a candidate within this of the best depth counts as equally clear


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point p to the segment a-b (any dimension)."""
    ab = b - a
    s = float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + s * ab)))


@dataclass(frozen=True)
class Interaction:
    """One generated sequence.

    kind: one of INTERACTION_TYPES. motion: 30 fps (by default) on the skeleton, scene = chair frame,
    foot_contacts from the construction (contact_source "simulation truth"). chair: the sim.chairs
    parameters (sim.chairs.chair_mesh(chair) is the mesh). hand_contacts (T, 2) bool (right, left):
    the hand holds a contact. hand_targets (T, 2, 3) chair frame: the contact each hand is in or goes
    to next (ingest.dataset_files' layout), by this rule: the touched surface point from the frame the
    hand starts to reach for it (the reach, at least 0.6 s) through the last frame of the contact;
    NaN from the let-go on until the next reach begins, and wherever a hand has no coming contact.
    regions: the contact_regions name of each contact, in order.
    seed: what reproduces it (generate_interaction(kind, seed) with the same skeleton and fps).
    """

    kind: str
    motion: Motion
    chair: ChairParameters
    hand_contacts: np.ndarray
    hand_targets: np.ndarray
    regions: tuple[str, ...]
    seed: int


@dataclass(frozen=True)
class _Touch:
    side: str  # "right" or "left"
    t0: float  # ramp in begins
    t1: float  # hold begins
    t2: float  # hold ends
    t3: float  # ramp out ends
    point: np.ndarray  # (3,) on the chair's surface, chair frame
    region: str
    heading: np.ndarray  # (3,) level unit vector from the seated shoulder towards the point


class _InteractionScript(_Script):
    """sim.capture's script on a sim.chairs chair, from a random start, with hand touches."""

    def __init__(self, rng: np.random.Generator, body, chair: ChairParameters, sk: Skeleton) -> None:
        super().__init__(rng, body, chair)
        self.params, self.sk = chair, sk
        self.touches: list[_Touch] = []
        self.sit_span: tuple[float, float] | None = None  # (start, end) of the sit-down
        self.stand_span: tuple[float, float] | None = None
        self.rest_place = {side: (self.u(*REST_SHARE), self.u(*REST_OUT_M)) for side in HANDS}
        # the seat's middle, within 4 cm, the hips' flesh clear of the armrests
        inner = 0.5 * chair.seat_width_m - (chair.armrest_width_m if chair.armrests else -1.0)
        self.lateral = self.u(-1.0, 1.0) * float(np.clip(inner - self.b.hip_half_width - HIP_FLESH_M, 0.0, 0.04))
        free_rear = chair.armrest_rear_x_m  # the backrest's front face (or the seat's rear edge)
        self.x_seat, self.x_stand = self._seat_and_feet(free_rear + BACK_CLEARANCE_M + self.u(0.0, 0.03))
        # start 1.8-3 m from the approach point, within 55 deg of the chair's facing, walking to it
        self.approach = (self.x_stand + 0.35, self.lateral)
        r, theta = self.u(1.8, 3.0), self.u(-55.0, 55.0) * math.pi / 180.0
        start = (self.approach[0] + r * math.cos(theta), self.approach[1] + r * math.sin(theta), theta + math.pi)
        self._restart(start)

    def _seat_and_feet(self, x_back: float) -> tuple[float, float]:
        """(x of the seated pelvis, x of the feet): the pelvis as far back as ``x_back`` (clear of the
        backrest) allows, moved forward in 1 cm steps (to 10 cm behind the front edge) until some
        place of the feet clears the seat (_feet_clearing_seat): on a high, deep seat a sitter sits
        forward, or the thighs would press into its front edge."""
        front = 0.5 * self.params.seat_depth_m
        for x_seat in np.arange(min(x_back, front - 0.10), front - 0.10 + 1e-9, 0.01):
            x_feet = self._feet_clearing_seat(float(x_seat))
            if x_feet is not None:
                return float(x_seat), x_feet
        raise UsageError("this skeleton cannot sit on this chair with its legs clear of the seat's front edge")

    def _feet_clearing_seat(self, x_seat: float) -> float | None:
        """x of the feet in front of the chair for a pelvis at ``x_seat``: the nearest (from 10 cm
        before the seat's front edge) at which the seated thigh passes over the front edge and the
        shin in front of it by their capsules' radii (THIGH_RADIUS_M, SHIN_RADIUS_M) plus THIGH_SHIN_MARGIN_M (a
        high seat needs the feet farther forward); None where no place in reach does. The sagittal
        two-bone geometry of the seated leg, as pose_body solves it."""
        p, b = self.params, self.b
        front, top = 0.5 * p.seat_depth_m, p.seat_height_m
        hip = np.array([x_seat, top + SIT_HIP_ABOVE_SEAT_M])
        for x in np.arange(front + 0.10, front + 0.45, 0.01):
            ankle = np.array([x, max(b.ankle_height)])
            d_vec = ankle - hip
            d = float(np.linalg.norm(d_vec))
            if d >= 0.985 * b.leg:
                break
            a = (b.thigh ** 2 - b.shin ** 2 + d ** 2) / (2 * d)
            u = d_vec / d
            knee = hip + a * u + math.sqrt(max(b.thigh ** 2 - a ** 2, 0.0)) * np.array([-u[1], u[0]])
            if knee[0] <= front:
                continue
            thigh_z = hip[1] + (knee[1] - hip[1]) * (front - hip[0]) / (knee[0] - hip[0])
            shin = _segment_distance(np.array([front, top]), knee, ankle)
            if thigh_z - top >= THIGH_RADIUS_M + THIGH_SHIN_MARGIN_M and shin >= SHIN_RADIUS_M + THIGH_SHIN_MARGIN_M:
                return float(x)
        return None

    def _restart(self, pose: tuple[float, float, float]) -> None:
        """Begin standing at ``pose`` (x, y, heading) instead of the box chair's start."""
        self.pose = pose
        initial = {name: self.ch.initial[name] for name in CHANNELS}
        initial.update(px=pose[0], py=pose[1], yaw=pose[2])
        self.ch = _Channels(initial)
        self.feet = {s: _FootTrack(self.slot(s, pose)) for s in SIDES}

    def walk_to(self, x: float, y: float, heading: float, step_s: float) -> None:
        self.walk((x, y, heading), steps=2, step_s=step_s)

    def approach_and_turn(self) -> None:
        """Walk to in front of the chair facing it, stop, turn round (left or right) to face away."""
        self.hold(self.u(0.3, 1.0))
        self.walk_to(*self.approach, math.pi, self.u(0.5, 0.65))
        self.hold(self.u(0.2, 0.5))
        turn = math.pi if self.rng.random() < 0.5 else -math.pi
        self.walk((self.x_stand, self.lateral, math.pi + turn), steps=3, step_s=self.u(0.8, 1.0))

    def leave(self, heading_now: float) -> None:
        """Walk away from the chair's front in a random direction within 60 deg of its facing."""
        psi = self.u(-60.0, 60.0) * math.pi / 180.0
        r = self.u(1.5, 2.5)
        x0, y0, _ = self.pose
        self.walk_to(x0 + r * math.cos(psi), y0 + r * math.sin(psi), heading_now + psi, self.u(0.5, 0.65))
        self.hold(self.u(0.3, 0.8))

    # -- the hands
    def shoulder_seated(self, side: str) -> np.ndarray:
        """Where the shoulder joint is when sitting upright at x_seat (chair frame), for the reach test."""
        off = self.sk.offsets
        up = sum(off[J[n]][1] for n in ("spine1", "spine2", "spine3", f"{side}_collar"))
        lateral = off[J[f"{side}_collar"]][0] + off[J[f"{side}_shoulder"]][0]  # SMPL x: the body's left
        z = self.params.seat_height_m + SIT_HIP_ABOVE_SEAT_M + self.b.hip_drop + up
        return np.array([self.x_seat, lateral, z])

    def arm_length(self, side: str) -> float:
        off = self.sk.offsets
        return float(np.linalg.norm(off[J[f"{side}_elbow"]]) + np.linalg.norm(off[J[f"{side}_wrist"]] + off[J[f"{side}_hand"]]))

    def heading(self, side: str, point: np.ndarray) -> np.ndarray:
        """The level unit direction from the seated shoulder towards ``point`` (a touch's hand heading)."""
        level = (point - self.shoulder_seated(side)) * np.array([1.0, 1.0, 0.0])
        return level / max(float(np.linalg.norm(level)), 1e-9)

    def pick_target(self, side: str, allow_back: bool) -> tuple[str, np.ndarray]:
        """A reachable point for ``side``'s hand: its armrest top ahead of the hip (ARMREST_AHEAD_M to
        25 cm), its seat side edge beside or ahead of it (-2 to 25 cm), or (``allow_back``) the
        backrest's top at that side where it is at least BACK_TOP_BELOW_SHOULDER_M below the seated
        shoulder and the chair has no armrests (their rear ends stand right under it: the reaching arm
        has no room between them, the backrest and the trunk)."""
        regions = contact_regions(self.params)
        sign = 1.0 if side == "left" else -1.0
        shoulder = self.shoulder_seated(side)
        candidates: list[tuple[str, np.ndarray]] = []
        for name, ahead in ((f"armrest_{side}_top", ARMREST_AHEAD_M), (f"seat_{side}_edge", -0.02)):
            if name in regions:
                pts = regions[name]
                candidates.append((name, pts[(pts[:, 0] >= self.x_seat + ahead) & (pts[:, 0] <= self.x_seat + 0.25)]))
        low_back = "back_top" in regions and regions["back_top"][0, 2] <= shoulder[2] - BACK_TOP_BELOW_SHOULDER_M
        if allow_back and low_back and not self.params.armrests:
            pts = regions["back_top"]
            candidates.append(("back_top", pts[sign * pts[:, 1] >= 0.5 * self.params.seat_width_m - 0.08]))
        reach = REACH_SHARE * self.arm_length(side)
        usable = []
        for name, pts in candidates:
            lifted = pts + np.array([0.0, 0.0, HAND_CLEARANCE_M])
            ok = pts[np.linalg.norm(lifted - shoulder, axis=1) <= reach]
            if len(ok):
                usable.append((name, ok))
        if not usable:
            raise UsageError(f"no contact region of this chair is within reach of the seated {side} hand")
        name, pts = usable[int(self.rng.integers(len(usable)))]
        return name, pts[int(self.rng.integers(len(pts)))]

    def touch(self, sides: tuple[str, ...], allow_back: bool) -> None:
        """The named hands reach for a target each, hold it, and let go."""
        ramp_in, hold, ramp_out = self.u(0.6, 0.9), self.u(1.2, 3.0), self.u(0.6, 0.9)
        t0 = self.t
        for side in sides:
            region, point = self.pick_target(side, allow_back)
            self.touches.append(_Touch(side, t0, t0 + ramp_in, t0 + ramp_in + hold, t0 + ramp_in + hold + ramp_out,
                                       point, region, self.heading(side, point)))
        self.t = t0 + ramp_in + hold + ramp_out + self.u(0.4, 1.0)

    def idle(self) -> None:
        """A seated moment without touching: a small lean forward and back, looking round."""
        d = self.u(1.2, 2.2)
        self.ch.move(self.t, self.t + d, detour={"lean": self.u(2.0, 8.0) * math.pi / 180.0},
                     look=self.u(-25.0, 25.0) * math.pi / 180.0, nod=self.u(-5.0, 10.0) * math.pi / 180.0)
        self.t += d + self.u(0.2, 0.8)

    def seated(self, kind: str) -> None:
        """The seated part of ``kind`` (module docstring)."""
        self.hold(self.u(0.5, 1.0))  # the arms stay on the thighs: no arm channel moves during a touch
        if kind == "no_contact":
            for _ in range(int(self.rng.integers(2, 4))):
                self.idle()
            return
        if kind in ("right_hand", "left_hand"):
            side = kind.split("_")[0]
            for _ in range(int(self.rng.integers(1, 3))):
                self.touch((side,), allow_back=self.rng.random() < 0.2)
            return
        if kind == "both_hands":
            for _ in range(int(self.rng.integers(1, 3))):
                self.touch(HANDS, allow_back=False)
            return
        if kind == "free_interaction":
            actions = [("right",), ("left",), HANDS, ()]
            plan = [actions[int(self.rng.integers(3))]] + [actions[int(self.rng.integers(4))]
                                                           for _ in range(int(self.rng.integers(1, 3)))]
            for sides in [plan[i] for i in self.rng.permutation(len(plan))]:
                if sides:
                    self.touch(sides, allow_back=self.rng.random() < 0.4)
                else:
                    self.idle()
            return
        raise UsageError(f"{kind!r} is not a seated interaction type")

    def script(self, kind: str) -> None:
        """The whole sequence of ``kind``."""
        if kind == "locomotion":
            self.hold(self.u(0.3, 1.0))
            near = (self.x_stand + self.u(0.3, 0.6), self.lateral)
            self.walk_to(*near, math.pi, self.u(0.5, 0.65))
            self.hold(self.u(0.5, 2.0))
            psi = self.u(-60.0, 60.0) * math.pi / 180.0  # leave this way: turn from facing the chair (pi)
            turn = (psi - math.pi + math.pi) % (2 * math.pi) - math.pi
            self.walk((near[0], near[1], math.pi + turn), steps=3, step_s=self.u(0.8, 1.0))
            r = self.u(1.5, 2.5)
            self.walk_to(near[0] + r * math.cos(psi), near[1] + r * math.sin(psi), math.pi + turn, self.u(0.5, 0.65))
            self.hold(self.u(0.3, 0.8))
            return
        self.approach_and_turn()
        self.ch.move(self.t, self.t + 0.6, px=self.x_stand - 0.03)
        self.hold(self.u(0.6, 1.0))  # the shuffle back to the seat ends before sitting begins
        t0 = self.t
        self.sit_down(self.x_seat, hands=ARMS_DOWN)  # the channels' arms hang: _pose_arms puts the hands on the thighs
        self.sit_span = (t0, self.t)
        self.seated(kind)
        self.hold(self.u(0.3, 0.8))
        t0 = self.t
        self.stand_up()
        self.stand_span = (t0, self.t)
        self.hold(self.u(0.3, 0.8))
        self.leave(self.pose[2])


def _rest_weight(t: np.ndarray, sit: tuple[float, float] | None, stand: tuple[float, float] | None) -> np.ndarray:
    """(T,) how far the hands rest on the thighs: 0 standing, 1 seated; in over REST_IN of the sit-down,
    out over REST_OUT of the stand-up (quintic), so the hands ride on the thighs while the pelvis is
    low and hang only where the hanging hand is above the seat."""
    if sit is None or stand is None:
        return np.zeros(t.shape)
    (s0, s1), (u0, u1) = sit, stand
    a, b = (s0 + k * (s1 - s0) for k in REST_IN)
    c, d = (u0 + k * (u1 - u0) for k in REST_OUT)
    return np.where(t < c, _ease(np.clip((t - a) / (b - a), 0, 1)), 1.0 - _ease(np.clip((t - c) / (d - c), 0, 1)))


def _thigh_rest(pos: np.ndarray, rot: np.ndarray, side: str, share: float, out: float) -> np.ndarray:
    """(T, 3) where ``side``'s hand joint rests on its thigh: ``share`` of the way from the hip to the
    knee, THIGH_TOP_M off the femur towards the thigh's front (up when seated, forward when standing:
    across the femur in the plane of the body's forward and up), ``out`` towards the body's outside."""
    sign = 1.0 if side == "left" else -1.0
    hip, knee = pos[:, J[f"{side}_hip"]], pos[:, J[f"{side}_knee"]]
    lateral = rot[:, 0][:, :, 0]  # the pelvis' body x: the body's left, in the chair frame
    femur = _unit(knee - hip)
    front = _unit(np.cross(femur, lateral))  # up for a thigh pointing forward, forward for one pointing down
    return hip + share * (knee - hip) + THIGH_TOP_M * front + sign * out * lateral


def _rest_room(params: ChairParameters, rest: np.ndarray, w_rest: np.ndarray) -> float:
    """How far (m) the resting hand may go to the thigh's outside from ``rest`` (T, 3) and stay
    REST_CLEARANCE_M from the armrests' inner faces while seated (w_rest 1); negative: it must go in.
    Unbounded (inf) without armrests or seated frames."""
    seated = w_rest >= 1.0
    if not params.armrests or not seated.any():
        return math.inf
    inner = 0.5 * params.seat_width_m - params.armrest_width_m
    return float(inner - REST_CLEARANCE_M - np.abs(rest[seated, 1]).max())


def _hand_path(t: np.ndarray, rest: np.ndarray, touches: list[_Touch],
               lifts: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(hand goal (T, 3), touch weight (T,), the touch's heading (T, 3)): ``rest`` where no touch
    is on, the lifted touch point over each hold, and between them a quintic blend raised by the touch's
    lift times the 64 u^3 (1-u)^3 bump: the hand comes over an edge (an armrest's, the seat's) onto its
    surface instead of through it. The heading is the touch's (zero where none)."""
    goal, weight, heading = rest.copy(), np.zeros(t.shape), np.zeros(rest.shape)
    up = np.array([0.0, 0.0, 1.0])
    for h, lift in zip(touches, lifts):
        aim = h.point + HAND_CLEARANCE_M * up
        for lo, hi, towards in ((h.t0, h.t1, True), (h.t2, h.t3, False)):
            m = (t >= lo) & (t <= hi)
            u = (t[m] - lo) / (hi - lo)
            e = _ease(u) if towards else 1.0 - _ease(u)
            goal[m] = rest[m] + e[:, None] * (aim - rest[m]) + lift * _detour(u)[:, None] * up
            weight[m] = e
        m = (t > h.t1) & (t < h.t2)
        goal[m], weight[m] = aim, 1.0
        heading[(t >= h.t0) & (t <= h.t3)] = h.heading
    return goal, weight, heading


def _swivel_pole(rot: np.ndarray, side: str, axis: np.ndarray, swivel_deg: np.ndarray) -> np.ndarray:
    """(T, 3) the elbow's pole across the shoulder-hand ``axis`` (T, 3): backwards, turned ``swivel_deg``
    (T,) towards the body's outside. Both directions are taken across the axis from the trunk's outside
    (spine3's body x, the left for the left arm), which a hand below the shoulder never points along, so
    the pole is defined (and smooth) wherever the hand goes, in front of, beside or behind the body."""
    sign = 1.0 if side == "left" else -1.0
    a = _unit(axis)
    outside = sign * rot[:, J["spine3"]][:, :, 0]
    out = _unit(outside - np.sum(outside * a, -1, keepdims=True) * a)
    back = -sign * np.cross(a, out)  # the trunk's backward for a hand hanging straight down
    angle = np.radians(swivel_deg)[:, None]
    return np.cos(angle) * back + np.sin(angle) * out


def _within_reach(shoulder: np.ndarray, goal: np.ndarray, near: float, reach: float) -> np.ndarray:
    """``goal`` moved along the line from the shoulder where it lies within ARM_SOFT_M of ``reach`` or
    of ``near``: the distance saturates smoothly (tanh, C2 at the knees) at both, so a hand resting on
    the thigh of a person still standing stays on the shoulder-thigh line without straightening the
    arm, and an arc over the chair never folds the arm shut; goals between are kept exactly."""
    v = goal - shoulder
    r = np.linalg.norm(v, axis=-1, keepdims=True)
    far, close = reach - ARM_SOFT_M, near + ARM_SOFT_M
    soft = np.where(r > far, far + ARM_SOFT_M * np.tanh((r - far) / ARM_SOFT_M), r)
    soft = np.where(r < close, close - ARM_SOFT_M * np.tanh((close - r) / ARM_SOFT_M), soft)
    return shoulder + v * soft / np.maximum(r, 1e-12)


@dataclass(frozen=True)
class _Arm:
    """One arm for the IK: the channels' shoulder and elbow positions, the elbow's hinge (the upper arm's
    y) and the collar's rotation (T, ...), and the rest bones (elbow, wrist and hand offsets)."""

    side: str
    shoulder: np.ndarray
    elbow_fk: np.ndarray
    hinge_fk: np.ndarray
    collar: np.ndarray
    upper: np.ndarray
    fore: np.ndarray
    hand: np.ndarray

    def solve(self, m: np.ndarray, hand: np.ndarray, pole: np.ndarray, w_touch: np.ndarray, heading: np.ndarray):
        """(hand, elbow, wrist, hand bone direction) (N, 3) on frames ``m`` with the hand joint at ``hand``:
        first the arm with a straight wrist (elbow to hand one bone) by two-bone IK towards ``pole``; then
        the hand bone turned from that forearm's line towards the palm's (_palm_direction) by ``w_touch``
        cubed (the wrist bends late in the reach) and the arm solved again to the wrist this leaves, its
        pole the first elbow, so the two agree where w_touch is 0. Over a touch (w_touch > 0) goals out
        of reach are drawn in (_within_reach); elsewhere they are the channels' hand, the thigh (drawn
        in by _plan_arm) or between, in reach."""
        lu, lf, lh = (float(np.linalg.norm(b)) for b in (self.upper, self.fore, self.hand))
        shoulder = self.shoulder[m]
        touching = (w_touch > 0)[:, None]  # elsewhere the goals are the channels' hand, the thigh or between
        hand = np.where(touching, _within_reach(shoulder, hand, abs(lu - lf - lh) + ARM_NEAR_M,
                                                ARM_REACH_SHARE * (lu + lf + lh)), hand)
        elbow = two_bone_ik(shoulder, hand, pole, lu, lf + lh)
        straight = _unit(hand - elbow)
        palm = _palm_direction(straight, heading, hand - shoulder, lh, REACH_SHARE * (lu + lf))
        direction = _unit(straight + w_touch[:, None] ** 3 * (palm - straight))  # within WRIST_BEND_MAX_DEG
        wrist = hand - lh * direction
        wrist = np.where(touching, _within_reach(shoulder, wrist, abs(lu - lf) + ARM_NEAR_M, ARM_REACH_SHARE * (lu + lf)),
                         wrist)
        elbow = two_bone_ik(shoulder, wrist, elbow - shoulder, lu, lf)
        return wrist + lh * direction, elbow, wrist, direction


def _palm_direction(forearm: np.ndarray, heading: np.ndarray, hand: np.ndarray, hand_m: float,
                    wrist_reach_m: float) -> np.ndarray:
    """(N, 3) the hand bone's direction on a touch: along the touch's level ``heading`` (from the shoulder
    to the point: the fingers point on the way the hand came), tilted PALM_PITCH_DEG fingers down, so the
    palm lies on the surface with the wrist raised and the forearm comes down onto the surface rather
    than along it; more (to PALM_PITCH_MAX_DEG) where the wrist, ``hand_m`` behind the hand joint
    (``hand`` from the shoulder), would lie beyond ``wrist_reach_m`` of the shoulder: a far point is
    touched with the fingers, the wrist high. Then turned towards the ``forearm``'s line where it is
    more than WRIST_BEND_MAX_DEG from it (a wrist bends no further)."""
    up = np.array([0.0, 0.0, 1.0])
    # hand . D >= c keeps the wrist within reach; with D = cos p heading - sin p up, hand . D = r cos(p - p_best)
    a, b = np.sum(hand * heading, -1), -hand[:, 2]
    c = (np.sum(hand * hand, -1) + hand_m ** 2 - wrist_reach_m ** 2) / (2.0 * hand_m)
    r, best = np.hypot(a, b), np.arctan2(b, a)
    need = best - np.arccos(np.clip(c / np.maximum(r, 1e-12), -1.0, 1.0))
    pitch = np.clip(need, math.radians(PALM_PITCH_DEG), math.radians(PALM_PITCH_MAX_DEG))[:, None]
    palm = np.cos(pitch) * heading - np.sin(pitch) * up
    angle = np.arccos(np.clip(np.sum(forearm * palm, -1), -1.0, 1.0))
    return _slerp(forearm, palm, np.minimum(1.0, math.radians(WRIST_BEND_MAX_DEG) / np.maximum(angle, 1e-9)))


def _hand_back(hinge: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(back (N, 3), turn (N,) rad): where the back of the hand faces (SMPL's rest y) for a hand bone
    along ``direction`` with a wrist that only bends, the forearm's ``hinge`` carried across the bend
    (made perpendicular to the hand); and the turn about the hand (right-handed about ``direction``)
    that would face it up, the palm down."""
    up = np.array([0.0, 0.0, 1.0])
    back = _unit(hinge - np.sum(hinge * direction, -1, keepdims=True) * direction)
    target = _unit(up - (direction @ up)[:, None] * direction)
    return back, np.arctan2(np.sum(np.cross(back, target) * direction, -1), np.sum(back * target, -1))


def _arm_chain(sk: Skeleton, pos: np.ndarray, rot: np.ndarray, side: str) -> _Arm:
    sh, el, wr, ha, co = (J[f"{side}_{n}"] for n in ("shoulder", "elbow", "wrist", "hand", "collar"))
    return _Arm(side, pos[:, sh], pos[:, el], rot[:, sh][:, :, 1], rot[:, co], sk.offsets[el], sk.offsets[wr],
                sk.offsets[ha])


def _chair_solids(params: ChairParameters) -> tuple[np.ndarray, np.ndarray]:
    """(polygons (P, 4, 2), spans (P, 2)): each part of the chair (sim.chairs.chair_parts: boxes, the
    backrest sheared along x by z) as a prism, a quadrilateral in the x-z plane (corners in order)
    times a span of y. Every part is one: the shear moves x with z only."""
    polygons, spans = [], []
    for v, _ in chair_parts(params).values():
        # corners are indexed 4 ix + 2 iy + iz: at iy = 0, (lo, lo), (hi, lo), (hi, hi), (lo, hi) in (x, z)
        polygons.append(v[[0, 4, 5, 1]][:, [0, 2]])
        spans.append((v[0, 1], v[2, 1]))
    return np.array(polygons), np.array(spans)


def _clearance(solids: tuple[np.ndarray, np.ndarray], points: np.ndarray) -> np.ndarray:
    """(...) each point's (..., 3) signed distance to the chair (negative inside), exact: per part the
    x-z quadrilateral's signed distance and the y span's, combined as for a box; the nearest part."""
    polygons, spans = solids
    q = points.reshape(-1, 1, 3)
    xz = q[..., [0, 2]]
    edge_d = np.full((q.shape[0], len(spans)), np.inf)
    inside = np.ones(edge_d.shape, bool)
    for i in range(4):
        a, e = polygons[:, i], polygons[:, (i + 1) % 4] - polygons[:, i]
        w = xz - a
        u = np.clip(np.sum(w * e, -1) / np.sum(e * e, -1), 0.0, 1.0)
        edge_d = np.minimum(edge_d, np.linalg.norm(w - u[..., None] * e, axis=-1))
        inside &= e[:, 0] * w[..., 1] - e[:, 1] * w[..., 0] >= 0  # counter-clockwise seen with z up, x right
    a = np.where(inside, -edge_d, edge_d)
    b = np.maximum(spans[:, 0] - q[..., 1], q[..., 1] - spans[:, 1])
    out = np.sqrt(np.maximum(a, 0.0) ** 2 + np.maximum(b, 0.0) ** 2)
    d = np.where((a > 0) | (b > 0), out, np.maximum(a, b))
    return d.min(axis=-1).reshape(points.shape[:-1])


def _arm_depth(solids, bones: list[tuple[np.ndarray, np.ndarray]], flesh: tuple[float, ...]) -> float:
    """How deep the arm's ``flesh`` (m, round each bone) goes into the chair at worst (0: clear)."""
    s = np.linspace(0.0, 1.0, ARM_SAMPLES)[None, :, None]
    depth = 0.0
    for (a, b), r in zip(bones, flesh):
        depth = max(depth, float((r - _clearance(solids, a[:, None] + s * (b - a)[:, None])).max()))
    return depth


def _first_clear(candidates: list, depth_of, allowed: float = 0.0) -> int:
    """The index of the first of ``candidates`` (cheapest first) whose depth_of is at most ``allowed``
    plus ARM_DEPTH_SLACK_M; where none is, the first within ARM_DEPTH_SLACK_M of the shallowest."""
    depths = []
    for i, c in enumerate(candidates):
        depths.append(depth_of(c))
        if depths[-1] <= allowed + ARM_DEPTH_SLACK_M:
            return i
    best = min(depths)
    return next(i for i, d in enumerate(depths) if d <= best + ARM_DEPTH_SLACK_M)


@dataclass(frozen=True)
class _ArmPose:
    """One arm's solved elbow and wrist (N, 3) on the frames ``active`` (elsewhere the channels' pose),
    the hand bone's direction and the touch weight (how far the palm turns onto the touched surface)."""

    active: np.ndarray
    elbow: np.ndarray
    wrist: np.ndarray
    direction: np.ndarray
    w_touch: np.ndarray


def _slerp(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors from ``a`` (w 0) to ``b`` (w 1), both (N, 3) unit, along the great circle."""
    angle = np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0))[:, None]
    w = w[:, None]
    arc = (np.sin((1.0 - w) * angle) * a + np.sin(w * angle) * b) / np.maximum(np.sin(angle), 1e-9)
    return _unit(np.where(angle > 1e-6, arc, a + w * (b - a)))


def _flesh(sk: Skeleton) -> tuple[float, float, float]:
    """ARM_FLESH_M for ``sk``: scaled by its rest pose's joint height span over FLESH_HEIGHT_M's."""
    def span(skeleton: Skeleton) -> float:
        return float(np.ptp(forward_kinematics(skeleton, np.zeros((1, 72))).positions[0][:, 1]))  # SMPL rest: Y up

    scale = span(sk) / span(skeleton_from_height(FLESH_HEIGHT_M))
    return tuple(scale * f for f in ARM_FLESH_M)


def _plan_arm(arm: _Arm, rot: np.ndarray, t: np.ndarray, hand_fk: np.ndarray, rest: np.ndarray, w_rest: np.ndarray,
              touches: list[_Touch], solids, flesh: tuple[float, float, float]) -> _ArmPose:
    """One arm's pose: the hand from its channel pose towards the thigh (w_rest) and on to its touches
    (_hand_path), the arm by _Arm.solve. The elbow's pole: at rest blended from the channels' elbow
    (w 0) to a swivel from the backward (w 1, _swivel_pole); over a hold the touch's own swivel; over
    a reach or a let-go the elbow's direction from the shoulder turned (_slerp) from the rest pose's to
    the hold's with the touch weight, so the elbow moves smoothly wherever the hand passes (below the
    shoulder, behind it). The rest swivel, then each touch's swivel and lift, are the first of
    SWIVELS_DEG x LIFTS_M, nearest PREFERRED_SWIVEL_DEG and lowest first, whose arm's flesh
    (``flesh`` round each bone, _flesh) keeps out of the chair (_first_clear), during a touch but for
    as deep as the palm's flesh lies on the touched surface (the hand's flesh less HAND_CLEARANCE_M)."""
    frames = t.shape[0]
    lengths = [float(np.linalg.norm(b)) for b in (arm.upper, arm.fore, arm.hand)]
    rest = _within_reach(arm.shoulder, rest, abs(lengths[0] - lengths[1] - lengths[2]) + ARM_NEAR_M,
                         ARM_REACH_SHARE * sum(lengths))  # the thigh of a person still standing may be out of reach
    rested = hand_fk + w_rest[:, None] * (rest - hand_fk)
    channel_pole = _unit(arm.elbow_fk - arm.shoulder)
    every = np.arange(frames) % ARM_CHECK_STRIDE == 0
    none, level = np.zeros(frames), np.zeros((frames, 3))

    def rest_pole(m: np.ndarray, swivel: float) -> np.ndarray:
        turned = _swivel_pole(rot[m], arm.side, rested[m] - arm.shoulder[m], np.full(int(m.sum()), swivel))
        return channel_pole[m] + w_rest[m, None] * (turned - channel_pole[m])

    def depth(m, pole, goal, w_touch, heading) -> float:
        hand, elbow, wrist, _ = arm.solve(m, goal[m], pole, w_touch[m], heading[m])
        return _arm_depth(solids, [(arm.shoulder[m], elbow), (elbow, wrist), (wrist, hand)], flesh)

    quiet = w_rest > 0
    for h in touches:
        quiet &= ~((t >= h.t0) & (t <= h.t3))
    quiet &= every
    by_swivel = sorted(SWIVELS_DEG, key=lambda s: (abs(s - PREFERRED_SWIVEL_DEG), s))
    swivel_rest = PREFERRED_SWIVEL_DEG
    if quiet.any():
        swivel_rest = by_swivel[_first_clear(by_swivel, lambda s: depth(quiet, rest_pole(quiet, s), rested, none,
                                                                        level))]
    seated = w_rest > 0
    rest_dir = channel_pole.copy()
    if seated.any():
        elbow = arm.solve(seated, rested[seated], rest_pole(seated, swivel_rest), none[seated], level[seated])[1]
        rest_dir[seated] = _unit(elbow - arm.shoulder[seated])

    def touch_pole(h: _Touch, swivel: float, goal, w_touch, heading) -> np.ndarray:
        """(frames, 3) the pole over the touch's frames (zero elsewhere)."""
        pole = np.zeros((frames, 3))
        hold = (t >= h.t1) & (t <= h.t2)
        pole[hold] = _swivel_pole(rot[hold], arm.side, goal[hold] - arm.shoulder[hold], np.full(int(hold.sum()), swivel))
        ends = np.zeros(frames, bool)
        ends[np.flatnonzero(hold)[[0, -1]]] = True
        elbow = arm.solve(ends, goal[ends], pole[ends], w_touch[ends], heading[ends])[1]
        first, last = _unit(elbow - arm.shoulder[ends])
        for m, end in (((t >= h.t0) & (t < h.t1), first), ((t > h.t2) & (t <= h.t3), last)):
            pole[m] = _slerp(rest_dir[m], np.broadcast_to(end, (int(m.sum()), 3)), w_touch[m])
        return pole

    combos = sorted(((s, lift) for s in SWIVELS_DEG for lift in LIFTS_M),
                    key=lambda c: (abs(c[0] - PREFERRED_SWIVEL_DEG) / 10.0 + c[1] / LIFTS_M[1], c[1], c[0]))
    touching = flesh[2] - HAND_CLEARANCE_M  # the palm's flesh on the surface: the hand joint that far into it
    lifts, swivels = [], []
    for h in touches:
        m = (t >= h.t0) & (t <= h.t3)

        def touch_depth(c, h=h, m=m) -> float:
            goal, w_touch, heading = _hand_path(t, rested, [h], [c[1]])
            return depth(m, touch_pole(h, c[0], goal, w_touch, heading)[m], goal, w_touch, heading)

        s, lift = combos[_first_clear(combos, touch_depth, touching)]
        swivels.append(s)
        lifts.append(lift)
    goal, w_touch, heading = _hand_path(t, rested, touches, lifts)
    active = np.maximum(w_rest, w_touch) > 0
    if not active.any():
        return _ArmPose(active, *(np.zeros((0, 3)),) * 3, np.zeros(0))
    pole = np.zeros((frames, 3))
    pole[active] = rest_pole(active, swivel_rest)
    for h, s in zip(touches, swivels):
        m = (t >= h.t0) & (t <= h.t3)
        pole[m] = touch_pole(h, s, goal, w_touch, heading)[m]
    _, elbow, wrist, direction = arm.solve(active, goal[active], pole[active], w_touch[active], heading[active])
    return _ArmPose(active, elbow, wrist, direction, w_touch[active])


def _pose_arms(local: np.ndarray, sk: Skeleton, trans: np.ndarray, script: _InteractionScript,
               t: np.ndarray) -> np.ndarray:
    """The local rotations with both arms re-posed: the hands resting on the thighs while seated and
    reaching for their touches, the palm turned down onto the surface (_plan_arm); the channels' own
    pose where neither is on. The elbow flexes as the channels' does, and the hand's back turns from
    the hinge (a straight wrist) towards up with the touch weight, so the pose is the channels' where
    the blends are 0."""
    fk = forward_kinematics(sk, local, trans)
    pos, rot = np.array(fk.positions), np.array(fk.rotations)
    solids, flesh = _chair_solids(script.params), _flesh(sk)
    w_rest = _rest_weight(t, script.sit_span, script.stand_span)
    for side in HANDS:
        arm = _arm_chain(sk, pos, rot, side)
        share, out = script.rest_place[side]
        room = _rest_room(script.params, _thigh_rest(pos, rot, side, share, 0.0), w_rest)
        rest = _thigh_rest(pos, rot, side, share, min(out, room))
        mine = [h for h in script.touches if h.side == side]
        p = _plan_arm(arm, rot, t, pos[:, J[f"{side}_hand"]], rest, w_rest, mine, solids, flesh)
        m = p.active
        if not m.any():
            continue
        s_pos = arm.shoulder[m]
        # the elbow only flexes: about the upper arm's y by -sign x angle (sim.capture.pose_body), so the hinge
        # is -sign (upper x forearm); the upper arm's twist follows the elbow wherever it goes
        sign = 1.0 if side == "left" else -1.0
        hinge = -sign * np.cross(p.elbow - s_pos, p.wrist - p.elbow)
        norm = np.linalg.norm(hinge, axis=-1, keepdims=True)
        hinge = np.where(norm > 1e-9, hinge / np.maximum(norm, 1e-12), arm.hinge_fk[m])
        # the palm turns down over a touch: by the turn its hold needs (at most HAND_TWIST_MAX_DEG, the forearm's
        # pronation), one turn per touch, so the hand turns smoothly with the touch weight
        back, turn = _hand_back(hinge, p.direction)
        twist, tm = np.zeros(turn.shape), t[m]
        limit = math.radians(HAND_TWIST_MAX_DEG)
        for h in mine:
            span = (tm >= h.t0) & (tm <= h.t3)
            held = float(np.clip(turn[int(np.argmin(np.abs(tm - 0.5 * (h.t1 + h.t2))))], -limit, limit))
            twist[span] = held * p.w_touch[span] ** 3
        back = np.cos(twist)[:, None] * back + np.sin(twist)[:, None] * np.cross(p.direction, back)
        g_upper = _aim(p.elbow - s_pos, hinge, arm.upper)
        g_fore = _aim(p.wrist - p.elbow, hinge, arm.fore)
        g_hand = _aim(p.direction, back, arm.hand)
        local[m, J[f"{side}_shoulder"]] = np.swapaxes(arm.collar[m], -1, -2) @ g_upper
        local[m, J[f"{side}_elbow"]] = np.swapaxes(g_upper, -1, -2) @ g_fore
        local[m, J[f"{side}_wrist"]] = np.swapaxes(g_fore, -1, -2) @ g_hand
    return local


def _aim(bone: np.ndarray, hinge: np.ndarray, rest_bone: np.ndarray) -> np.ndarray:
    """Global rotations (T, 3, 3) taking the rest bone direction (along the body's x for an arm) to
    ``bone`` and the rest y axis (the elbow's hinge; the back of the hand, SMPL's rest palms facing
    down) to ``hinge``."""
    b0 = _unit(rest_bone)
    n0 = np.array([0.0, 1.0, 0.0]) - b0[1] * b0
    n0 /= np.linalg.norm(n0)
    b = _unit(bone)
    n = _unit(hinge - np.sum(hinge * b, -1, keepdims=True) * b)
    return _frame(b, n) @ _frame(b0, n0).T


def _hand_labels(touches: list[_Touch], t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hand_contacts (T, 2), hand_targets (T, 2, 3)): a hand is in contact over its holds [t1, t2];
    its target is the touched point from the start of the reach (t0) to the end of the hold, NaN
    from there (the let-go) to the next reach."""
    contacts = np.zeros((t.shape[0], 2), bool)
    targets = np.full((t.shape[0], 2, 3), np.nan)
    for h in touches:
        k = HANDS.index(h.side)
        targets[(t >= h.t0) & (t <= h.t2), k] = h.point
        contacts[(t >= h.t1) & (t <= h.t2), k] = True
    return contacts, targets


def generate_interaction(kind: str, seed: int = 0, *, fps: float = 30.0, skeleton: Skeleton | None = None,
                         chair: ChairParameters | None = None, chair_kinds=CHAIR_KINDS) -> Interaction:
    """One sequence of ``kind`` (INTERACTION_TYPES) on ``skeleton`` (default skeleton_from_height(1.75))
    with ``chair`` (default: sim.chairs.random_chair_parameters of ``chair_kinds`` drawn from the
    seed). Deterministic for a seed."""
    if kind not in INTERACTION_SHARES:
        raise UsageError(f"interaction type must be one of {', '.join(INTERACTION_TYPES)}, not {kind!r}")
    if not (math.isfinite(fps) and fps > 0):
        raise UsageError(f"fps must be positive, not {fps}")
    sk = skeleton or skeleton_from_height(1.75)
    params = chair if chair is not None else random_chair_parameters(np.random.default_rng([int(seed), 11]),
                                                                     kinds=chair_kinds)
    if not isinstance(params, ChairParameters):
        raise UsageError(f"chair must be sim.chairs.ChairParameters, not {type(params).__name__}")
    body = _body(sk)
    rng = np.random.default_rng([int(seed), 12])
    script = _InteractionScript(rng, body, params, sk)
    script.script(kind)
    frames = math.floor(script.t * fps) + 1
    t = np.arange(frames) / fps
    c = {name: script.ch.evaluate(name, t) for name in CHANNELS}
    c["lean"] = c["lean"] + _sway(t, rng, 1.0, (3.0, 6.0))
    c["look"] = c["look"] + _sway(t, rng, 2.0, (4.0, 9.0))
    local, pelvis, foot = pose_body(c, script.feet, t, sk, body)
    trans = pelvis - sk.offsets[0]
    local = _pose_arms(local, sk, trans, script, t)
    hand_contacts, hand_targets = _hand_labels(script.touches, t)
    poses = _matrices_to_poses(local)
    joints = forward_kinematics(sk, poses, trans).positions
    motion = Motion(poses=poses, trans=trans, joints=np.array(joints), time=t, mocap_framerate=float(fps),
                    foot_contacts=foot, source=f"{SOURCE_INTERACTION}:{kind} seed={seed}",
                    contact_source="simulation truth")
    return Interaction(kind, motion, params, hand_contacts, hand_targets,
                       tuple(h.region for h in script.touches), int(seed))


def interaction_counts(n: int) -> dict[str, int]:
    """How many of each type ``n`` sequences hold: table 1's shares by largest remainder, every type
    at least once when n >= 6 (locomotion's 7.2 % would round to none below 14 sequences)."""
    if not (isinstance(n, (int, np.integer)) and n >= 0):
        raise UsageError(f"the number of sequences must be a non-negative integer, not {n!r}")
    n = int(n)
    total = sum(INTERACTION_SHARES.values())
    floor_of = 1 if n >= len(INTERACTION_TYPES) else 0
    counts = {k: floor_of for k in INTERACTION_TYPES}
    rest = n - floor_of * len(INTERACTION_TYPES)
    exact = {k: rest * s / total for k, s in INTERACTION_SHARES.items()}
    for k in counts:
        counts[k] += math.floor(exact[k])
    left = n - sum(counts.values())
    for k in sorted(INTERACTION_TYPES, key=lambda k: (-(exact[k] - math.floor(exact[k])), -INTERACTION_SHARES[k]))[:left]:
        counts[k] += 1
    return counts


def generate_interactions(n: int, seed: int = 0, *, fps: float = 30.0, skeleton: Skeleton | None = None,
                          chair_kinds=CHAIR_KINDS) -> list[Interaction]:
    """``n`` sequences in table 1's proportions (interaction_counts), in an order shuffled by ``seed``,
    each with its own chair (of ``chair_kinds``) and seed (derived from ``seed`` and its index: the
    same call gives the same list)."""
    chair_kind_shares(chair_kinds)  # refused before any work
    counts = interaction_counts(n)
    kinds = [k for k in INTERACTION_TYPES for _ in range(counts[k])]
    order = np.random.default_rng([int(seed), 13]).permutation(len(kinds))
    seeds = np.random.default_rng([int(seed), 14]).integers(0, 2**31 - 1, size=len(kinds))
    return [generate_interaction(kinds[i], int(seeds[j]), fps=fps, skeleton=skeleton, chair_kinds=chair_kinds)
            for j, i in enumerate(order)]

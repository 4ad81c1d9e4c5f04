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
random direction) and the hands: a hand contact moves the hand joint (SMPL right_hand / left_hand)
by two-bone IK (shoulder-elbow-hand, the wrist straight) onto a point of sim.chairs.contact_regions
lifted HAND_CLEARANCE_M along the surface's normal (the hand's flesh lies on the surface), blended in
and out from the arm's own pose by a quintic ramp; the contact frames are those of the full hold.

Kinds: "right_hand" / "left_hand" (one hand touches: the armrest top, the seat's side edge, or
the backrest's top at that side), "both_hands" (both at once), "no_contact" (sits, hands on the thighs
or hanging, no touch), "free_interaction" (a random mix of the above while seated, at least one touch),
"locomotion" (walks up to the chair, stops, turns and walks away without sitting).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from body.motion import Motion
from body.skeleton import JOINT_INDEX, Skeleton, forward_kinematics, skeleton_from_height
from core.errors import UsageError
from ingest.dataset_files import INTERACTION_TYPES
from sim.capture import (
    ARMS_THIGHS,
    CHANNELS,
    SIDES,
    SIT_HIP_ABOVE_SEAT_M,
    _body,
    _Channels,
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
from sim.chairs import ChairParameters, contact_regions, random_chair_parameters

J = JOINT_INDEX
# Table 1 of the COUCH supplementary: the interaction types and their shares of the dataset (%).
INTERACTION_SHARES = {"right_hand": 17.3, "left_hand": 14.0, "both_hands": 28.9, "no_contact": 17.4,
                      "free_interaction": 15.2, "locomotion": 7.2}
assert tuple(INTERACTION_SHARES) == INTERACTION_TYPES  # the dataset layout's names, in table 1's order
HANDS = ("right", "left")  # hand_contacts / hand_targets column order (synth.labels' order)
HAND_CLEARANCE_M = 0.015  # the hand joint this far above the touched surface (the palm's flesh)
REACH_SHARE = 0.93  # a target is used only within this share of the arm's length from the shoulder
BACK_CLEARANCE_M = 0.15  # the seated pelvis joint this far in front of the backrest (its capsule is 9 cm)
SOURCE_INTERACTION = "sim.interactions"
THIGH_SHIN_MARGIN_M = -0.01  # the thigh and shin capsules may touch the seat's front edge 1 cm deep (soft tissue)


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
    the hand holds a contact. hand_targets (T, 2, 3) chair frame: the touched surface point on
    contact frames, NaN elsewhere. regions: the contact_regions name of each contact, in order.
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


class _InteractionScript(_Script):
    """sim.capture's script on a sim.chairs chair, from a random start, with hand touches."""

    def __init__(self, rng: np.random.Generator, body, chair: ChairParameters, sk: Skeleton) -> None:
        super().__init__(rng, body, chair)
        self.params, self.sk = chair, sk
        self.touches: list[_Touch] = []
        self.lateral = self.u(-0.04, 0.04)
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
        shin in front of it by their capsules' radii (5.5 and 4.5 cm) plus THIGH_SHIN_MARGIN_M (a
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
            if thigh_z - top >= 0.055 + THIGH_SHIN_MARGIN_M and shin >= 0.045 + THIGH_SHIN_MARGIN_M:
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

    def pick_target(self, side: str, allow_back: bool) -> tuple[str, np.ndarray]:
        """A reachable point for ``side``'s hand: its armrest top or seat side edge beside or ahead of
        the hip, or (``allow_back``) the backrest's top at that side."""
        regions = contact_regions(self.params)
        sign = 1.0 if side == "left" else -1.0
        shoulder = self.shoulder_seated(side)
        candidates: list[tuple[str, np.ndarray]] = []
        for name in (f"armrest_{side}_top", f"seat_{side}_edge"):
            if name in regions:
                pts = regions[name]
                candidates.append((name, pts[(pts[:, 0] >= self.x_seat - 0.02) & (pts[:, 0] <= self.x_seat + 0.25)]))
        if allow_back and "back_top" in regions:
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
                                       point, region))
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
        self.sit_down(self.x_seat, hands=ARMS_THIGHS)  # hanging arms would pass through a narrow seat
        self.seated(kind)
        self.hold(self.u(0.3, 0.8))
        self.stand_up()
        self.hold(self.u(0.3, 0.8))
        self.leave(self.pose[2])


def _arm_ik(local: np.ndarray, sk: Skeleton, trans: np.ndarray, touches: list[_Touch], t: np.ndarray):
    """Put the hands on their touches: (local rotations with the arms re-posed, hand_contacts (T, 2),
    hand_targets (T, 2, 3)). Each touch blends the hand joint from where the arm's channels put it to
    the lifted target (quintic, 0 before t0, 1 over [t1, t2], 0 after t3); the arm is then solved by
    two-bone IK with its elbow towards where the channels had it, and the hinge kept on the side
    the channels' elbow bends to, so the pose is the channels' own where the blend is 0."""
    frames = t.shape[0]
    contacts = np.zeros((frames, 2), bool)
    targets = np.full((frames, 2, 3), np.nan)
    if not touches:
        return local, contacts, targets
    fk = forward_kinematics(sk, local, trans)
    pos, rot = np.array(fk.positions), np.array(fk.rotations)
    for k, side in enumerate(HANDS):
        mine = [h for h in touches if h.side == side]
        if not mine:
            continue
        w = np.zeros(frames)
        goal = np.zeros((frames, 3))
        for h in mine:
            ramp = np.where(t < h.t1, _ease(np.clip((t - h.t0) / (h.t1 - h.t0), 0, 1)),
                            1.0 - _ease(np.clip((t - h.t2) / (h.t3 - h.t2), 0, 1)))
            span = (t >= h.t0) & (t <= h.t3)
            w[span] = ramp[span]
            goal[span] = h.point + np.array([0.0, 0.0, HAND_CLEARANCE_M])
            hold = (t >= h.t1) & (t <= h.t2)
            contacts[hold, k] = True
            targets[hold, k] = h.point
        m = w > 0
        if not m.any():
            continue
        sh, el, wr, ha, co = (J[f"{side}_{n}"] for n in ("shoulder", "elbow", "wrist", "hand", "collar"))
        s_pos, e_fk, h_fk = pos[m, sh], pos[m, el], pos[m, ha]
        hand = h_fk + w[m, None] * (goal[m] - h_fk)
        upper = sk.offsets[el]
        lower = sk.offsets[wr] + sk.offsets[ha]  # the wrist stays straight: elbow to hand is one rigid bone
        elbow = two_bone_ik(s_pos, hand, e_fk - s_pos, float(np.linalg.norm(upper)), float(np.linalg.norm(lower)))
        hinge_fk = rot[m, sh][:, :, 1]  # the channels' elbow turns about the upper arm's y
        hinge = np.cross(elbow - s_pos, hand - elbow)
        norm = np.linalg.norm(hinge, axis=-1, keepdims=True)
        hinge = np.where(norm > 1e-9, hinge / np.maximum(norm, 1e-12), hinge_fk)
        hinge *= np.where(np.sum(hinge * hinge_fk, -1, keepdims=True) < 0, -1.0, 1.0)
        g_upper = _aim(elbow - s_pos, hinge, upper)
        g_lower = _aim(hand - elbow, hinge, lower)
        local[m, sh] = np.swapaxes(rot[m, co], -1, -2) @ g_upper
        local[m, el] = np.swapaxes(g_upper, -1, -2) @ g_lower
    return local, contacts, targets


def _aim(bone: np.ndarray, hinge: np.ndarray, rest_bone: np.ndarray) -> np.ndarray:
    """Global rotations (T, 3, 3) taking the rest bone direction (along the body's x for an arm) to
    ``bone`` and the rest y axis (the elbow's hinge) to ``hinge``."""
    b0 = _unit(rest_bone)
    n0 = np.array([0.0, 1.0, 0.0]) - b0[1] * b0
    n0 /= np.linalg.norm(n0)
    b = _unit(bone)
    n = _unit(hinge - np.sum(hinge * b, -1, keepdims=True) * b)
    return _frame(b, n) @ _frame(b0, n0).T


def generate_interaction(kind: str, seed: int = 0, *, fps: float = 30.0, skeleton: Skeleton | None = None,
                         chair: ChairParameters | None = None) -> Interaction:
    """One sequence of ``kind`` (INTERACTION_TYPES) on ``skeleton`` (default skeleton_from_height(1.75))
    with ``chair`` (default: sim.chairs.random_chair_parameters drawn from the seed). Deterministic
    for a seed."""
    if kind not in INTERACTION_SHARES:
        raise UsageError(f"interaction type must be one of {', '.join(INTERACTION_TYPES)}, not {kind!r}")
    if not (math.isfinite(fps) and fps > 0):
        raise UsageError(f"fps must be positive, not {fps}")
    sk = skeleton or skeleton_from_height(1.75)
    params = chair if chair is not None else random_chair_parameters(np.random.default_rng([int(seed), 11]))
    if not isinstance(params, ChairParameters):
        raise UsageError(f"chair must be sim.chairs.ChairParameters, not {type(params).__name__}")
    body = _body(sk)
    rng = np.random.default_rng([int(seed), 12])
    script = _InteractionScript(rng, body, params, sk)
    script.script(kind)
    frames = int(math.floor(script.t * fps)) + 1
    t = np.arange(frames) / fps
    c = {name: script.ch.evaluate(name, t) for name in CHANNELS}
    c["lean"] = c["lean"] + _sway(t, rng, 1.0, (3.0, 6.0))
    c["look"] = c["look"] + _sway(t, rng, 2.0, (4.0, 9.0))
    local, pelvis, foot = pose_body(c, script.feet, t, sk, body)
    trans = pelvis - sk.offsets[0]
    local, hand_contacts, hand_targets = _arm_ik(local, sk, trans, script.touches, t)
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
        counts[k] += int(math.floor(exact[k]))
    left = n - sum(counts.values())
    for k in sorted(INTERACTION_TYPES, key=lambda k: (-(exact[k] - math.floor(exact[k])), -INTERACTION_SHARES[k]))[:left]:
        counts[k] += 1
    return counts


def generate_interactions(n: int, seed: int = 0, *, fps: float = 30.0, skeleton: Skeleton | None = None) -> list[Interaction]:
    """``n`` sequences in table 1's proportions (interaction_counts), in an order shuffled by ``seed``,
    each with its own chair and seed (derived from ``seed`` and its index: the same call gives the same list)."""
    counts = interaction_counts(n)
    kinds = [k for k in INTERACTION_TYPES for _ in range(counts[k])]
    order = np.random.default_rng([int(seed), 13]).permutation(len(kinds))
    seeds = np.random.default_rng([int(seed), 14]).integers(0, 2**31 - 1, size=len(kinds))
    return [generate_interaction(kinds[i], int(seeds[j]), fps=fps, skeleton=skeleton) for j, i in enumerate(order)]

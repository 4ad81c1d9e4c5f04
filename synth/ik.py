"""COUCH's post-processing IK: the raw rollout's feet locked by contact and kept off the floor, the
hands pulled onto their active contacts, the pelvis put on the seat (couch.md, "Runtime loop at 30
fps": "feet locked by contact with two-bone IK and kept 7 cm above the floor; hand IK (shoulder to
wrist) toward the contact when within 0.5 m and sitting, eased by the predicted hand contact; pelvis
IK when the pelvis contact exceeds 0.98").

Why a post-process: PoseNet's poses slide their feet, stop a few centimetres short of a contact and
hover over or sink into the seat; the networks are not changed, the frames they made are corrected.
``post_process_ik`` is the function synth.synthesis.synthesize takes as ``post_process``. This module
imports synth.synthesis (for RawRollout), so synth.synthesis must not import it at module level: the
job that runs a synthesis passes it in.

The steps, in this order (each reads the body as the one before left it):
1. Pelvis IK. On frames whose pelvis contact exceeds ``pelvis_contact`` (0.98) the whole body is moved
   along the chair's up axis so that the pelvis joint stands ``pelvis_above_seat_m`` above the seat
   surface under it, lowered where it hovers, raised where it sank in. The published runtime moves the
   pelvis onto the seat; this is that reading, by a shift of the root only (the pose is kept), since a
   seated body rests its weight there. The seat under the pelvis is found by tracing down the chair's
   up axis from ``seat_search_above_m`` above the pelvis (so a pelvis that sank into the seat finds the
   seat's top above it) by sphere tracing on ChairMesh.distance: each step goes down by the distance to
   the nearest surface, which cannot cross one. A frame with no seat under it (the trace starts inside
   a part of the chair, or reaches the chair's bottom) is left alone. The shift is eased in and out
   over ``ease_frames`` frames around each run (``eased_offsets``), so the body does not jump when the
   contact crosses 0.98. 0.095 m above the seat: synth.labels measures SMPL's pelvis joint 9-10 cm
   above the seat of a seated person (which its 15 cm seat contact takes).
2. Foot IK, per ankle. A run of frames whose ankle contact exceeds ANKLE_ON_FLOOR (0.5, the rule by
   which synth.synthesis puts that foot's heel and toe on the floor) keeps the ankle joint where it was
   at the run's first frame (after step 1). The lock starts where the foot already is, so it starts
   without a jump; at the run's end the offset between the locked and the predicted ankle fades out
   linearly over ``ease_frames`` frames (the same ``eased_offsets``, which also ramps a run's first
   offset in before it). Then every frame keeps the ankle joint at least ``floor_clearance_m`` (7 cm)
   above the floor z = 0. The 7 cm is the ankle joint's and not the sole's: SMPL's ankle joint stands
   about 7-9 cm above the sole of an adult's foot, so an ankle much under 7 cm has its heel in the
   floor. (body.skeleton's proportions put it at Winter's 0.039 body heights, 6.8 cm for 1.75 m: such a
   body standing flat is lifted 2 mm, its knees bent to match.) The leg is solved hip-knee-ankle with
   the ankle's world rotation kept, so the foot keeps its orientation.
3. Hand IK, per hand. Where the hand has an active target (synth.synthesis's hand_targets, not NaN), its
   SMPL hand joint (synth.labels.HANDS: the point that must reach a contact) is within ``hand_reach_m``
   (0.5 m) of it and the character sits (pelvis contact above ``seated_contact``, 0.5: the raw rollout
   carries the contact labels, not the sit style), the hand joint is moved toward the target by the
   predicted contact of that hand (right_wrist / left_wrist label, clamped to [0, 1]): to hand + w
   (target - hand), w = 1 putting it on the target; the pull fades in and out over ``ease_frames``
   frames around those frames, as the feet's lock does (a target that ends, or a hand label that is
   already high when the character sits down, would otherwise move the hand in one frame). The arm is
   solved shoulder-elbow-wrist with the wrist's world rotation kept, so the hand joint rides on the
   wrist at its fixed offset.

The two-bone IK (``two_bone_ik``) is analytic: the law of cosines sets the middle joint's angle for the
distance to the target (clamped to what the chain reaches: a target beyond it gives the straightened
chain pointing at it), both bends about the normal of the plane the limb bends in now (a knee keeps
bending the way it bends), then one rotation at the upper joint turns the chain onto the target. A
straight limb has no plane of its own; it bends toward ``LimbChain.bend`` (the knee forward, the
elbow back), given in the upper joint's frame. Feet and hands are solved on one FK of the body after
step 1: no chain is an ancestor of another (the legs hang from the pelvis, the arms from the collars),
so solving one moves no other's joints.

Frames where a step does nothing keep their values bit for bit (only the solved joints' axis-angle
values are rewritten); the joints are recomputed by FK at the end; the input is never written.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from body.skeleton import JOINT_INDEX, REST_TO_WORLD, FKResult, Skeleton, axis_angle_to_matrix, forward_kinematics
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_to_axis_angle
from fusion.metrics import contact_runs
from synth.chair import ChairMesh
from synth.labels import HANDS as HAND_JOINTS
from synth.labels import LABELS, SEAT_CONTACT_M
from synth.layout import HANDS as HAND_LABELS
from synth.synthesis import ANKLE_ON_FLOOR, RawRollout

# ---- settings ------------------------------------------------------------------------------------------
FLOOR_CLEARANCE_M = 0.07  # couch.md: the ankle joint kept 7 cm above the floor (module docstring)
HAND_REACH_M = 0.5  # couch.md: hand IK toward a contact within 0.5 m
PELVIS_CONTACT = 0.98  # couch.md: pelvis IK when the pelvis contact exceeds 0.98
SEATED_CONTACT = 0.5  # the character sits for the hand IK where the pelvis label says so (above one half)
PELVIS_ABOVE_SEAT_M = 0.095  # SMPL's pelvis joint over the seat of a seated person (synth.labels: 9-10 cm)
SEAT_SEARCH_ABOVE_M = 0.3  # the seat is looked for from this far above the pelvis down (a sunk pelvis)
EASE_FRAMES = 5  # a lock's release and the pelvis shift fade over this many frames (1/6 s at 30 fps)
SEAT_HIT_M = 1e-4  # the seat trace has reached the surface within this
SEAT_TRACE_STEPS = 64  # and gives up after this many steps (a ray grazing a wall)
UNCHANGED_M = 1e-9  # a target closer than this to the joint asks for no IK: the frame keeps its values
STRAIGHT = 1e-6  # |ac x ab| / (|ac| |ab|) below this: the limb is straight (sine of its bend)

BODY_FORWARD = REST_TO_WORLD.T @ np.array([1.0, 0.0, 0.0])  # the SMPL body frame's forward axis (faces +x upright)
PELVIS = JOINT_INDEX["pelvis"]
PELVIS_LABEL = LABELS.index("pelvis")
FOOT_LABELS = tuple(name for name in LABELS if name.endswith("_ankle"))  # the ankle labels are the ankle joints
assert PELVIS_ABOVE_SEAT_M < SEAT_CONTACT_M, "the pelvis put on the seat must be one the labels call seated"
assert all(name in JOINT_INDEX for name in FOOT_LABELS + HAND_LABELS), "the foot and hand labels name SMPL joints"


@dataclass(frozen=True)
class IkSettings:
    """The post-processing's thresholds and distances (module docstring); each step can be switched off
    (``pelvis``, ``feet``, ``hands``) to measure what it does."""

    foot_contact: float = ANKLE_ON_FLOOR
    floor_clearance_m: float = FLOOR_CLEARANCE_M
    hand_reach_m: float = HAND_REACH_M
    seated_contact: float = SEATED_CONTACT
    pelvis_contact: float = PELVIS_CONTACT
    pelvis_above_seat_m: float = PELVIS_ABOVE_SEAT_M
    seat_search_above_m: float = SEAT_SEARCH_ABOVE_M
    ease_frames: int = EASE_FRAMES
    pelvis: bool = True
    feet: bool = True
    hands: bool = True

    def __post_init__(self) -> None:
        for name in ("foot_contact", "seated_contact", "pelvis_contact"):
            value = getattr(self, name)
            if not _number(value) or not 0.0 <= value <= 1.0:
                raise UsageError(f"IkSettings.{name} is a contact label threshold in [0, 1], not {value!r}")
        for name in ("floor_clearance_m", "hand_reach_m", "pelvis_above_seat_m", "seat_search_above_m"):
            value = getattr(self, name)
            if not _number(value) or not value >= 0.0:
                raise UsageError(f"IkSettings.{name} is a distance in metres >= 0, not {value!r}")
        e = self.ease_frames
        if isinstance(e, bool) or not isinstance(e, (int, np.integer)) or e < 0:
            raise UsageError(f"IkSettings.ease_frames is a number of frames >= 0, not {e!r}")
        for name in ("pelvis", "feet", "hands"):
            value = getattr(self, name)
            if not isinstance(value, bool):
                raise UsageError(f"IkSettings.{name} switches a step on or off: True or False, not {value!r}")


def _number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating)) and \
        bool(np.isfinite(value))


# ---- the two-bone IK ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LimbChain:
    """A two-bone limb: joint indices of the upper joint's parent, the upper (hip, shoulder), middle
    (knee, elbow) and end joint (ankle, wrist); bend (3,): the way the middle joint goes when a straight
    limb bends, in the upper joint's frame (only read where the limb is straight)."""

    parent: int
    upper: int
    middle: int
    end: int
    bend: tuple[float, float, float]


def limb_chain(skeleton: Skeleton, end: str, bend) -> LimbChain:
    """The chain ending at joint ``end`` (its parent and grandparent above it, by the skeleton's tree)."""
    if end not in JOINT_INDEX:
        raise UsageError(f"{end!r} is not an SMPL joint")
    e = JOINT_INDEX[end]
    middle = skeleton.parents[e]
    upper = skeleton.parents[middle] if middle >= 0 else -1
    parent = skeleton.parents[upper] if upper >= 0 else -1
    if parent < 0:
        raise UsageError(f"joint {end} has no two bones and a parent above it to solve")
    return LimbChain(parent, upper, middle, e, tuple(float(x) for x in np.asarray(bend, dtype=np.float64)))


def leg_chains(skeleton: Skeleton) -> dict[str, LimbChain]:
    """{ankle label: hip-knee-ankle chain}; a knee bends forward."""
    return {name: limb_chain(skeleton, name, BODY_FORWARD) for name in FOOT_LABELS}


def arm_chains(skeleton: Skeleton) -> dict[str, LimbChain]:
    """{wrist label: shoulder-elbow-wrist chain}; an elbow bends backward."""
    return {name: limb_chain(skeleton, name, -BODY_FORWARD) for name in HAND_LABELS}


def _norm(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v, axis=-1)


def _unit(v: np.ndarray) -> np.ndarray:
    n = _norm(v)[..., None]
    return v / np.where(n > 0.0, n, 1.0)


def _angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The angle between vectors, accurate near 0 and pi (atan2 of sine and cosine)."""
    return np.arctan2(_norm(np.cross(u, v)), np.einsum("...i,...i->...", u, v))


def _rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    return axis_angle_to_matrix(_unit(axis) * np.asarray(angle)[..., None])


def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...jk->...ik", a, b)


def _transpose(m: np.ndarray) -> np.ndarray:
    return np.swapaxes(m, -1, -2)


def two_bone_ik(fk: FKResult, chain: LimbChain, target: np.ndarray) -> np.ndarray:
    """New local rotations (n, 3, 3, 3) of the chain's upper, middle and end joint that put the end
    joint on ``target`` (n, 3) where the chain reaches it, else straighten the chain toward it; the
    middle joint bends in the plane it bends in now (``chain.bend`` where it is straight) and the end
    joint keeps its world rotation. fk: the body's current FK over the same n frames (positions (n, 24,
    3), global rotations (n, 24, 3, 3)). Module docstring for the method."""
    target = np.asarray(target, dtype=np.float64)
    pos, rot = fk.positions, fk.rotations
    if pos.ndim != 3 or target.shape != (pos.shape[0], 3):
        raise UsageError(f"two_bone_ik needs a target (n, 3) per FK frame (n = {pos.shape[0]}), not {target.shape}")
    a, b, c = pos[:, chain.upper], pos[:, chain.middle], pos[:, chain.end]
    g_parent, g_upper, g_middle, g_end = (rot[:, j] for j in (chain.parent, chain.upper, chain.middle, chain.end))
    ab, bc, ac, at = b - a, c - b, c - a, target - a
    l_ab, l_bc = _norm(ab), _norm(bc)
    l_at = np.clip(_norm(at), np.abs(l_ab - l_bc), l_ab + l_bc)  # what the chain can span
    l_at_safe = np.maximum(l_at, np.finfo(float).tiny)

    # the bend plane's normal: the limb's own, or toward its bend direction where it is straight
    normal = np.cross(ac, ab)
    straight = _norm(normal) <= STRAIGHT * np.maximum(_norm(ac) * l_ab, np.finfo(float).tiny)
    if straight.any():
        pole = np.einsum("nij,j->ni", g_upper[straight], np.asarray(chain.bend))
        normal[straight] = np.cross(ac[straight], pole)
    # law of cosines: the angle at the upper joint between a->c and a->b, and the middle joint's angle
    cos_upper = (l_ab ** 2 + l_at ** 2 - l_bc ** 2) / (2.0 * l_ab * l_at_safe)
    cos_middle = (l_ab ** 2 + l_bc ** 2 - l_at ** 2) / (2.0 * l_ab * l_bc)
    upper_turn = np.arccos(np.clip(cos_upper, -1.0, 1.0)) - _angle(ac, ab)
    middle_turn = np.arccos(np.clip(cos_middle, -1.0, 1.0)) - _angle(-ab, bc)
    r_upper, r_middle = _rotation(normal, upper_turn), _rotation(normal, middle_turn)

    # the bent chain's end, then one turn at the upper joint onto the target's direction
    bent_end = np.einsum("nij,nj->ni", r_upper, ab) + np.einsum("nij,nj->ni", _matmul(r_middle, r_upper), bc)
    swing_axis = np.cross(bent_end, at)
    swing = _angle(bent_end, at)
    parallel = _norm(swing_axis) <= STRAIGHT * np.maximum(_norm(bent_end) * _norm(at), np.finfo(float).tiny)
    swing_axis[parallel] = normal[parallel]  # opposite directions turn about the bend normal; equal ones by 0
    r_swing = _rotation(swing_axis, np.where(_norm(at) > 0.0, swing, 0.0))

    new_upper = _matmul(r_swing, _matmul(r_upper, g_upper))
    new_middle = _matmul(r_swing, _matmul(_matmul(r_middle, r_upper), g_middle))
    return np.stack([_matmul(_transpose(g_parent), new_upper), _matmul(_transpose(new_upper), new_middle),
                     _matmul(_transpose(new_middle), g_end)], axis=1)


def _axis_angles(matrices: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) axis-angle."""
    return quat_to_axis_angle(matrix_to_quat(matrices))


def solve_chain(poses: np.ndarray, fk: FKResult, chain: LimbChain, target: np.ndarray) -> np.ndarray:
    """``poses`` (N, 72) with the chain's three joints re-solved (``two_bone_ik``) on the frames whose
    target (N, 3) lies off the end joint (farther than UNCHANGED_M); the other frames and joints keep
    their values. A new array."""
    out = np.array(poses, dtype=np.float64)
    moved = _norm(np.asarray(target) - fk.positions[:, chain.end]) > UNCHANGED_M
    if not moved.any():
        return out
    frames = np.flatnonzero(moved)
    sub = FKResult(fk.positions[frames], fk.rotations[frames])
    local = _axis_angles(two_bone_ik(sub, chain, np.asarray(target)[frames]))  # (k, 3, 3)
    for i, joint in enumerate((chain.upper, chain.middle, chain.end)):
        out[frames, 3 * joint:3 * joint + 3] = local[:, i]
    return out


# ---- easing ----------------------------------------------------------------------------------------------
def eased_offsets(active: np.ndarray, offsets: np.ndarray, ease_frames: int) -> np.ndarray:
    """(N, 3): ``offsets`` on the ``active`` frames; on the ``ease_frames`` frames before a run its
    first offset and after a run its last, each fading linearly to zero away from the run (weight 1 -
    k / (ease_frames + 1) at k frames from it); where the fades of two runs meet, their weights are
    normalised once they add up to more than one; zero elsewhere."""
    active = np.asarray(active, dtype=bool)
    offsets = np.asarray(offsets, dtype=np.float64)
    n = len(active)
    out = np.where(active[:, None], offsets, 0.0)
    total, weight = np.zeros((n, offsets.shape[1])), np.zeros(n)
    for start, stop in contact_runs(active):
        for k in range(1, ease_frames + 1):
            w = 1.0 - k / (ease_frames + 1)
            for frame, source in ((start - k, start), (stop - 1 + k, stop - 1)):
                if 0 <= frame < n and not active[frame]:
                    total[frame] += w * offsets[source]
                    weight[frame] += w
    fading = ~active & (weight > 0.0)
    out[fading] = total[fading] / np.maximum(weight[fading], 1.0)[:, None]
    return out


# ---- the steps -------------------------------------------------------------------------------------------
def seat_heights_under(chair: ChairMesh, points: np.ndarray, search_above_m: float) -> np.ndarray:
    """(k,) chair-frame heights of the chair surface under chair-frame ``points`` (k, 3), traced down the
    chair's up axis from ``search_above_m`` above each (module docstring); NaN where there is none."""
    p = np.array(points, dtype=np.float64).reshape(-1, 3)
    p[:, 2] += search_above_m
    heights = np.full(len(p), np.nan)
    if not len(p):
        return heights
    bottom = chair.bounds[0][2]
    tracing = ~chair.inside(p)
    for _ in range(SEAT_TRACE_STEPS):
        live = np.flatnonzero(tracing)
        if not len(live):
            break
        d = chair.distance(p[live])
        hit = d <= SEAT_HIT_M
        heights[live[hit]] = p[live[hit], 2] - d[hit]
        tracing[live[hit]] = False
        step = live[~hit]
        p[step, 2] -= d[~hit]
        tracing[step[p[step, 2] < bottom]] = False  # below the chair: nothing under this point
    return heights


def pelvis_shift(pelvis: np.ndarray, pelvis_contact: np.ndarray, chair: ChairMesh, settings: IkSettings) -> np.ndarray:
    """(N, 3) scene: the root translation that puts the pelvis joint (N, 3) scene ``pelvis_above_seat_m``
    above the seat under it where the pelvis contact exceeds ``pelvis_contact``, eased around each run."""
    on = np.asarray(pelvis_contact) > settings.pelvis_contact
    shift = np.zeros((len(on), 3))
    if not on.any():
        return shift
    frames = np.flatnonzero(on)
    local = chair.to_chair(np.asarray(pelvis)[frames])
    seat = seat_heights_under(chair, local, settings.seat_search_above_m)
    found = np.isfinite(seat)
    rise = np.zeros(len(frames))
    rise[found] = seat[found] + settings.pelvis_above_seat_m - local[found, 2]
    on[frames[~found]] = False
    shift[frames] = rise[:, None] * chair.placement.rotation[:, 2]  # along the chair's up axis, in the scene
    return eased_offsets(on, shift, settings.ease_frames)


def foot_targets(ankle: np.ndarray, ankle_contact: np.ndarray, settings: IkSettings) -> np.ndarray:
    """(N, 3) scene: where the ankle joint (N, 3) scene goes: held at its run's first position (raised to
    the clearance) while the contact exceeds ``foot_contact``, released over ``ease_frames`` frames, and
    at least ``floor_clearance_m`` above the floor z = 0 on every frame."""
    ankle = np.asarray(ankle, dtype=np.float64)
    on = np.asarray(ankle_contact) > settings.foot_contact
    offsets = np.zeros_like(ankle)
    for start, stop in contact_runs(on):
        lock = ankle[start].copy()
        lock[2] = max(lock[2], settings.floor_clearance_m)
        offsets[start:stop] = lock - ankle[start:stop]
    target = ankle + eased_offsets(on, offsets, settings.ease_frames)
    target[:, 2] = np.maximum(target[:, 2], settings.floor_clearance_m)
    return target


def hand_ik_targets(hand: np.ndarray, contact_target: np.ndarray, hand_contact: np.ndarray,
                    pelvis_contact: np.ndarray, settings: IkSettings) -> np.ndarray:
    """(N, 3) scene: where the hand joint (N, 3) goes: hand + w (target - hand), w the hand's predicted
    contact clamped to [0, 1], on frames where the target (N, 3, NaN: none) is within ``hand_reach_m``
    and the pelvis contact exceeds ``seated_contact``; around those runs the pull fades in and out over
    ``ease_frames`` frames (``eased_offsets``: a target that vanishes or a gate that opens with the
    contact already high would move the hand in one frame); the hand itself elsewhere."""
    hand = np.asarray(hand, dtype=np.float64)
    contact_target = np.asarray(contact_target, dtype=np.float64)
    has = np.all(np.isfinite(contact_target), axis=-1)
    gap = np.where(has[:, None], contact_target - hand, 0.0)
    near = has & (_norm(gap) <= settings.hand_reach_m) & (np.asarray(pelvis_contact) > settings.seated_contact)
    w = np.where(near, np.clip(hand_contact, 0.0, 1.0), 0.0)
    return hand + eased_offsets(w > 0.0, w[:, None] * gap, settings.ease_frames)


# ---- the post-process ------------------------------------------------------------------------------------
def _check(raw: RawRollout) -> None:
    if not isinstance(raw, RawRollout):
        raise UsageError(f"post_process_ik takes a synth.synthesis.RawRollout, not {type(raw).__name__}")
    if not isinstance(raw.skeleton, Skeleton) or not isinstance(raw.chair, ChairMesh):
        raise UsageError("the raw rollout needs its body.skeleton.Skeleton and its synth.chair.ChairMesh")
    n = len(raw.poses)
    shapes = {"poses": (n, 3 * len(JOINT_INDEX)), "trans": (n, 3), "contacts": (n, len(LABELS)),
              "hand_targets": (n, len(HAND_LABELS), 3)}
    for name, shape in shapes.items():
        value = np.asarray(getattr(raw, name))
        if value.shape != shape:
            raise UsageError(f"the raw rollout's {name} must be {shape} for its {n} frames, not {value.shape}")
    for name in ("poses", "trans", "contacts"):
        bad = ~np.all(np.isfinite(np.asarray(getattr(raw, name), dtype=np.float64)).reshape(n, -1), axis=1)
        if bad.any():
            raise InputError(f"the raw rollout's {name} are not finite at frame {int(np.argmax(bad))}")


def post_process_ik(raw: RawRollout, settings: IkSettings | None = None) -> RawRollout:
    """The raw rollout after the pelvis, foot and hand IK, in that order (module docstring): new poses,
    trans and FK joints; contacts, hand targets, skeleton and chair as they were (copies of the arrays).
    ``raw`` is not written."""
    settings = IkSettings() if settings is None else settings
    if not isinstance(settings, IkSettings):
        raise UsageError(f"the IK settings must be IkSettings, not {type(settings).__name__}")
    _check(raw)
    skeleton, contacts = raw.skeleton, np.asarray(raw.contacts, dtype=np.float64)
    poses = np.array(raw.poses, dtype=np.float64)
    trans = np.array(raw.trans, dtype=np.float64)
    fk = forward_kinematics(skeleton, poses, trans)
    if settings.pelvis:
        shift = pelvis_shift(fk.positions[:, PELVIS], contacts[:, PELVIS_LABEL], raw.chair, settings)
        if np.any(shift):
            trans = trans + shift
            fk = FKResult(fk.positions + shift[:, None, :], fk.rotations)  # a translation moves every joint
    if settings.feet:
        for label, chain in leg_chains(skeleton).items():
            target = foot_targets(fk.positions[:, chain.end], contacts[:, LABELS.index(label)], settings)
            poses = solve_chain(poses, fk, chain, target)
    if settings.hands:
        for i, (label, chain) in enumerate(arm_chains(skeleton).items()):
            hand = fk.positions[:, JOINT_INDEX[HAND_JOINTS[i]]]
            goal = hand_ik_targets(hand, raw.hand_targets[:, i], contacts[:, LABELS.index(label)],
                                   contacts[:, PELVIS_LABEL], settings)
            # the wrist keeps its world rotation, so the hand joint keeps its offset from the wrist
            poses = solve_chain(poses, fk, chain, goal - (hand - fk.positions[:, chain.end]))
    joints = np.array(forward_kinematics(skeleton, poses, trans).positions)
    return replace(raw, poses=poses, trans=trans, joints=joints, contacts=np.array(raw.contacts),
                   hand_targets=np.array(raw.hand_targets))


assert HAND_JOINTS == tuple(f"{label.split('_')[0]}_hand" for label in HAND_LABELS), \
    "a hand's joint and its label (and its hand_targets row) come in one order, right then left"

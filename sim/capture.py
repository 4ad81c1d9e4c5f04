"""Ground truth for the fusion benchmark: a procedural human-chair motion on the SMPL skeleton, and
the two inputs the fuse pipeline receives (inertial and Kinect SMPL fits) simulated from it, each
with its own defects.

Frames and clocks (one convention, used by every field below):
- The *scene* frame is the Kinect's world and the truth's world: Z up, floor at z = 0, the chair
  somewhere on the floor (``Chair``). The IMU has its own world: the scene turned by
  ``InertialDefects.world_yaw_deg`` about the vertical and shifted by ``world_translation``
  (x_imu = Rz(yaw) x_scene + translation), because an inertial system knows the vertical from
  gravity but not the scene's heading or origin.
- *Truth time* is the time of the ground-truth Motion as built. The Kinect clock reads
  kinect_time = truth_time + KinectDefects.time_offset_s, the IMU clock imu_time = truth_time +
  InertialDefects.clock_offset_s. ``SimulatedCapture.true_time_offset_s`` = kinect_time - imu_time
  of one instant = the Kinect offset minus the IMU offset: what the sync must find.
- ``SimulatedCapture.truth`` is the ground truth in the scene frame on the **Kinect clock** at the
  truth's own rate (the IMU rate by default): the fused Motion (scene frame, Kinect clock) is
  compared with it, after interpolating it onto the fused times (``interpolate_motion``).

The procedural truth (``sitting_motion``) is built in the chair's frame (x towards the front of the
seat, the sitter facing +x, z up, origin on the floor under the seat centre) and carried into the
scene by the chair's placement. Every channel (pelvis position and heading, trunk lean, arms, foot
placements) is a chain of quintic transitions 10u^3 - 15u^4 + 6u^5 (zero velocity and acceleration
at both ends) plus optional detours 64 u^3 (1-u)^3 (also zero velocity and acceleration at the
ends), so every trajectory is C2. The legs are solved by analytic two-bone IK (hip-knee-ankle) from
the pelvis and fixed foot targets, and the ankle takes the foot's orientation, so a planted heel
(the ankle joint) or toe (the foot joint) does not move at all while its flag is set.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

from body.contacts import contact_points, motion_contacts, planted_heights
from body.fits import ChairPoses, KinectFits
from body.motion import Motion
from body.sampling import sample_cubic, sample_quaternions, sampling
from body.skeleton import (
    JOINT_COUNT,
    JOINT_INDEX,
    REST_TO_WORLD,
    Skeleton,
    axis_angle_to_matrix,
    forward_kinematics,
    local_from_global,
    pose_to_matrices,
    skeleton_from_height,
)
from core.conventions import CM, DEG, FOOT_CONTACTS
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_from_axis_angle, quat_to_axis_angle
from ingest.motion_files import read_motion
from ingest.mvnx import load_mvnx
from ingest.mvnx_motion import contacts_from_mvnx, skeleton_from_mvnx

J = JOINT_INDEX
SIDES = ("left", "right")
# Foot contact columns (FOOT_CONTACTS order) of each side: (heel, toe).
CONTACT_COLUMNS = {side: (FOOT_CONTACTS.index(f"{side}_heel"), FOOT_CONTACTS.index(f"{side}_toe")) for side in SIDES}
SOURCE_SITTING = "capture_sim:sitting_motion"
KINECT_BETAS = 10  # SMPL's usual shape components; the simulated fits carry zeros


# ---- small rotation helpers (vectorised over frames) ----------------------------------------------
def _rot(axis: int, angle) -> np.ndarray:
    """Rotations about a coordinate axis (0 x, 1 y, 2 z) by ``angle`` rad (...) -> (..., 3, 3)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(a.shape + (3, 3))
    i, k = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., axis, axis] = 1.0
    m[..., i, i], m[..., k, k] = c, c
    m[..., i, k], m[..., k, i] = -s, s
    return m


def _random_rotvecs(rng: np.random.Generator, shape: tuple, angle_rad: float) -> np.ndarray:
    """Rotation vectors (shape + (3,)) with uniformly random axes and the given angle."""
    axis = rng.normal(size=shape + (3,))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis * angle_rad


def _white_rotvecs(rng: np.random.Generator, shape: tuple, rms_rad: float) -> np.ndarray:
    """Isotropic Gaussian rotation vectors whose RMS angle is ``rms_rad`` (each component rms/sqrt 3)."""
    return rng.normal(scale=rms_rad / math.sqrt(3.0), size=shape + (3,))


def _matrices_to_poses(local: np.ndarray) -> np.ndarray:
    """(T, 24, 3, 3) local rotations -> (T, 72) axis-angle."""
    return quat_to_axis_angle(matrix_to_quat(local)).reshape(local.shape[0], 3 * JOINT_COUNT)


# ---- the chair --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Chair:
    """A box chair: seat and backrest, placed on the scene floor.

    Chair frame: origin on the floor under the seat centre, x towards the front edge (a sitter faces
    +x), z up. The scene placement is ``position`` (x, y m) and ``yaw_deg`` about the vertical; the
    default is off the axes on purpose, so no consumer can rely on the chair frame being the scene's.
    """

    seat_height_m: float = 0.45
    seat_depth_m: float = 0.48
    seat_width_m: float = 0.50
    seat_thickness_m: float = 0.05
    backrest_height_m: float = 0.45  # above the seat
    backrest_thickness_m: float = 0.05
    position: tuple[float, float] = (0.8, -0.4)
    yaw_deg: float = 25.0

    def __post_init__(self) -> None:
        sizes = (self.seat_height_m, self.seat_depth_m, self.seat_width_m, self.seat_thickness_m,
                 self.backrest_height_m, self.backrest_thickness_m)
        if not all(math.isfinite(v) and v > 0 for v in sizes) or self.seat_thickness_m >= self.seat_height_m:
            raise UsageError(f"chair sizes must be positive, the seat thicker than nothing and above the floor: {self}")

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) chair frame -> scene."""
        return _rot(2, self.yaw_deg * DEG)

    @property
    def translation(self) -> np.ndarray:
        """(3,) the chair frame's origin in the scene, m."""
        return np.array([self.position[0], self.position[1], 0.0])


def chair_points(chair: Chair = Chair(), spacing_m: float = 0.03) -> np.ndarray:
    """(P, 3) points on the surfaces of the seat box and the backrest box, chair frame, m."""
    d, w = chair.seat_depth_m, chair.seat_width_m
    top = chair.seat_height_m
    seat = (np.array([-d / 2, -w / 2, top - chair.seat_thickness_m]), np.array([d / 2, w / 2, top]))
    back = (np.array([-d / 2 - chair.backrest_thickness_m, -w / 2, top - chair.seat_thickness_m]),
            np.array([-d / 2, w / 2, top + chair.backrest_height_m]))
    return np.concatenate([_box_surface(lo, hi, spacing_m) for lo, hi in (seat, back)])


def _box_surface(lo: np.ndarray, hi: np.ndarray, spacing: float) -> np.ndarray:
    axes = [np.linspace(lo[k], hi[k], max(2, int(round((hi[k] - lo[k]) / spacing)) + 1)) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    on_face = np.any(np.isclose(grid, lo) | np.isclose(grid, hi), axis=1)
    return grid[on_face]


# ---- C2 channels ------------------------------------------------------------------------------------
def _ease(u: np.ndarray) -> np.ndarray:
    """Quintic smoothstep: 0 -> 1 with zero first and second derivatives at both ends."""
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def _detour(u: np.ndarray) -> np.ndarray:
    """64 u^3 (1-u)^3: 0 at both ends with zero first and second derivatives there, 1 at u = 1/2."""
    v = u * (1.0 - u)
    return 64.0 * v * v * v


class _Channels:
    """Scalar channels, each a chain of non-overlapping transitions (t0, t1, v0, v1, detour)."""

    def __init__(self, initial: dict[str, float]) -> None:
        self.value = dict(initial)
        self.initial = dict(initial)
        self.segments: dict[str, list[tuple[float, float, float, float, float]]] = {k: [] for k in initial}
        self.busy_until = {k: -math.inf for k in initial}

    def move(self, t0: float, t1: float, detour: dict[str, float] | None = None, **targets: float) -> None:
        """Every named channel goes from its value to its target over [t0, t1]; ``detour`` adds a
        bump of that height on the way (a channel only in ``detour`` returns to its value)."""
        detour = detour or {}
        for name in set(targets) | set(detour):
            if t0 < self.busy_until[name] - 1e-9:
                raise RuntimeError(f"channel {name} moves again at {t0:.3f} s before {self.busy_until[name]:.3f} s")
            v0 = self.value[name]
            v1 = float(targets.get(name, v0))
            self.segments[name].append((t0, t1, v0, v1, float(detour.get(name, 0.0))))
            self.value[name] = v1
            self.busy_until[name] = t1

    def evaluate(self, name: str, t: np.ndarray) -> np.ndarray:
        seg = self.segments[name]
        if not seg:
            return np.full(t.shape, self.initial[name])
        a = np.array(seg)
        i = np.searchsorted(a[:, 0], t, side="right") - 1
        before = i < 0
        i = np.maximum(i, 0)
        t0, t1, v0, v1, b = a[i].T
        u = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
        out = v0 + (v1 - v0) * _ease(u) + b * _detour(u)
        return np.where(before, self.initial[name], out)


@dataclass(frozen=True)
class _Step:
    t0: float
    t1: float
    start: tuple[float, float, float]  # (x, y, yaw) of the flat foot before
    end: tuple[float, float, float]
    heel_off_s: float
    strike_s: float
    lift_m: float
    toe_off_pitch: float  # rad, toes down at toe-off
    strike_pitch: float  # rad, toes up at heel strike


class _FootTrack:
    """One foot: its flat placement (x, y, yaw) and the steps that move it (heel-off, swing, strike)."""

    def __init__(self, placement: tuple[float, float, float]) -> None:
        self.initial = placement
        self.placement = placement
        self.steps: list[_Step] = []

    def step(self, t0: float, t1: float, target: tuple[float, float, float], *, lift_m: float = 0.08,
             toe_off_deg: float = 25.0, strike_deg: float = 12.0) -> None:
        if self.steps and t0 < self.steps[-1].t1 - 1e-9:
            raise RuntimeError("a foot steps again before its last step ended")
        d = t1 - t0
        self.steps.append(_Step(t0, t1, self.placement, target, 0.25 * d, 0.2 * d, lift_m,
                                toe_off_deg * DEG, strike_deg * DEG))
        self.placement = target


def _foot_rotation(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Global rotation of the ankle (the foot segment): heading ``yaw``, toes down by ``pitch``."""
    return _rot(2, yaw) @ _rot(1, pitch) @ REST_TO_WORLD


def _evaluate_foot(track: _FootTrack, t: np.ndarray, ankle_height: float, toe_offset: np.ndarray):
    """(ankle (T, 3), ankle global rotation (T, 3, 3), heel flag (T,), toe flag (T,)).

    Flat: heel and toe planted. Heel-off (first quarter of a step): the foot pitches toes-down about
    the planted toe (foot joint), heel off. Swing: both off, the ankle travels with a lift. Strike
    (last fifth): the heel (ankle joint) is planted while the foot rolls flat, toe off until the end.
    """
    n = t.shape[0]
    steps = track.steps
    starts = np.array([s.t0 for s in steps]) if steps else np.zeros(0)
    i = np.searchsorted(starts, t, side="right") - 1  # the last step begun at or before t, -1: none
    # outside a step the foot lies flat where the last step put it (index 0: the initial placement)
    flat_place = np.array([track.initial] + [s.end for s in steps])[i + 1]
    ankle = np.column_stack([flat_place[:, 0], flat_place[:, 1], np.full(n, ankle_height)])
    rot = _foot_rotation(flat_place[:, 2], np.zeros(n))
    heel, toe = np.ones(n, bool), np.ones(n, bool)
    for s in steps:  # steps do not overlap: each covers the frames in [t0, t1)
        m = slice(int(np.searchsorted(t, s.t0, side="left")), int(np.searchsorted(t, s.t1, side="left")))
        if m.start >= m.stop:
            continue
        tt = t[m]
        xa, ya, psa = s.start
        xb, yb, psb = s.end
        ankle_a = np.array([xa, ya, ankle_height])
        ankle_b = np.array([xb, yb, ankle_height])
        ball_a = ankle_a + _foot_rotation(np.array(psa), np.array(0.0)) @ toe_offset
        swing_start = ball_a - _foot_rotation(np.array(psa), np.array(s.toe_off_pitch)) @ toe_offset
        t_off, t_strike = s.t0 + s.heel_off_s, s.t1 - s.strike_s
        out_a = np.empty((tt.shape[0], 3))
        out_r = np.empty((tt.shape[0], 3, 3))
        h_flag = np.zeros(tt.shape[0], bool)
        t_flag = np.zeros(tt.shape[0], bool)
        ph1, ph3 = tt < t_off, tt >= t_strike
        ph2 = ~ph1 & ~ph3
        if ph1.any():  # heel-off: pivot about the planted toe
            u = _ease((tt[ph1] - s.t0) / s.heel_off_s)
            r = _foot_rotation(np.full(u.shape, psa), s.toe_off_pitch * u)
            out_r[ph1] = r
            out_a[ph1] = ball_a - r @ toe_offset
            t_flag[ph1] = True
        if ph2.any():  # swing
            u = (tt[ph2] - t_off) / (t_strike - t_off)
            e = _ease(u)
            r = _foot_rotation(psa + (psb - psa) * e, s.toe_off_pitch + (-s.strike_pitch - s.toe_off_pitch) * e)
            out_r[ph2] = r
            pos = swing_start + (ankle_b - swing_start) * e[:, None]
            pos[:, 2] += s.lift_m * _detour(u)
            out_a[ph2] = pos
        if ph3.any():  # heel strike: the heel (ankle) planted, the foot rolls flat
            u = _ease((tt[ph3] - t_strike) / s.strike_s)
            out_r[ph3] = _foot_rotation(np.full(u.shape, psb), -s.strike_pitch * (1.0 - u))
            out_a[ph3] = ankle_b
            h_flag[ph3] = True
        ankle[m], rot[m], heel[m], toe[m] = out_a, out_r, h_flag, t_flag
    return ankle, rot, heel, toe


# ---- leg IK -----------------------------------------------------------------------------------------
def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _frame(bone: np.ndarray, hinge: np.ndarray) -> np.ndarray:
    """(..., 3, 3) with columns bone, hinge, bone x hinge (both unit, orthogonal)."""
    return np.stack([bone, hinge, np.cross(bone, hinge)], axis=-1)


def two_bone_ik(hip: np.ndarray, ankle: np.ndarray, pole: np.ndarray, thigh_m: float, shin_m: float) -> np.ndarray:
    """Knee positions (T, 3) with |knee - hip| = thigh, |ankle - knee| = shin, the knee displaced
    from the hip-ankle line towards ``pole`` (T, 3). UsageError where an ankle target is out of
    reach: the construction keeps a margin, and clamping would break the planted feet, so a skeleton
    whose legs cannot reach the script's targets is refused rather than bent."""
    d_vec = ankle - hip
    d = np.linalg.norm(d_vec, axis=-1)
    reach = d / (thigh_m + shin_m)
    if reach.max() > 0.9995 or d.min() < abs(thigh_m - shin_m) + 1e-6:
        frame = int(np.argmax(reach))
        raise UsageError(f"leg IK: the ankle target is out of reach at frame {frame} "
                           f"({reach[frame]:.4f} of the leg length)")
    u = d_vec / d[:, None]
    a = (thigh_m ** 2 - shin_m ** 2 + d ** 2) / (2.0 * d)
    h = np.sqrt(np.maximum(thigh_m ** 2 - a ** 2, 0.0))
    v = _unit(pole - np.sum(pole * u, axis=-1, keepdims=True) * u)
    return hip + a[:, None] * u + h[:, None] * v


# ---- the procedural motion ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _Body:
    """Dimensions the script needs, from the skeleton."""

    thigh: float
    shin: float
    hip_half_width: float
    hip_drop: float  # how far the hip joints sit below the pelvis joint in the rest pose
    ankle_height: tuple[float, float]  # left, right, planted

    @property
    def leg(self) -> float:
        return self.thigh + self.shin

    def pelvis_height(self, reach: float) -> float:
        """Pelvis z with the ankles planted right below the hips at ``reach`` of the leg length."""
        return max(self.ankle_height) + reach * self.leg + self.hip_drop


def _body(skeleton: Skeleton) -> _Body:
    off = skeleton.offsets
    planted = planted_heights(skeleton)
    thighs = [np.linalg.norm(off[J[f"{s}_knee"]]) for s in SIDES]
    shins = [np.linalg.norm(off[J[f"{s}_ankle"]]) for s in SIDES]
    return _Body(thigh=float(min(thighs)), shin=float(min(shins)),
                 hip_half_width=float(abs(off[J["left_hip"], 0] - off[J["right_hip"], 0]) / 2),
                 hip_drop=float(-min(off[J["left_hip"], 1], off[J["right_hip"], 1])),
                 ankle_height=(float(planted[0]), float(planted[2])))


CHANNELS = ("px", "py", "pz", "yaw", "pitch", "roll", "lean", "twist", "side", "nod", "look",
            *(f"{s}_{c}" for s in SIDES for c in ("down", "flex", "elbow")))
STAND_REACH = 0.985  # hip-ankle distance / leg length when standing: knees slightly bent, never locked
WALK_REACH = 0.95  # lower while stepping, so the leading foot stays in reach at heel strike
SIT_HIP_ABOVE_SEAT_M = 0.09  # hip joint centres above the seat surface when sitting (soft tissue)
MAX_STRIDE_M = 0.3  # body placements of a walk at most this far apart (a foot moves up to twice this)
FOOT_SPLAY_DEG = 6.0  # feet turned out from the heading
ARMS_DOWN = {"down": 84.0, "flex": 6.0, "elbow": 12.0}  # deg, relaxed standing
ARMS_THIGHS = {"down": 82.0, "flex": 20.0, "elbow": 45.0}
ARMS_ARMREST = {"down": 62.0, "flex": 22.0, "elbow": 85.0}


class _Script:
    """Writes the channels and foot tracks of the human-chair interaction, in the chair frame."""

    def __init__(self, rng: np.random.Generator, body: _Body, chair: Chair) -> None:
        self.rng, self.b, self.chair = rng, body, chair
        self.t = 0.0
        self.x_stand = chair.seat_depth_m / 2 + 0.10  # feet this far in front of the seat centre
        self.x_far = self.x_stand + 1.0
        self.pose = (self.x_far, 0.0, math.pi)  # body placement (x, y, heading), facing the chair
        z = body.pelvis_height(STAND_REACH)
        initial = {name: 0.0 for name in CHANNELS}
        initial.update(px=self.pose[0], py=self.pose[1], pz=z, yaw=self.pose[2])
        for s in SIDES:
            initial.update({f"{s}_{k}": v for k, v in ARMS_DOWN.items()})
        self.ch = _Channels(initial)
        self.feet = {s: _FootTrack(self.slot(s, self.pose)) for s in SIDES}

    def u(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def slot(self, side: str, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        x, y, yaw = pose
        sign = 1.0 if side == "left" else -1.0
        return (x - sign * self.b.hip_half_width * math.sin(yaw), y + sign * self.b.hip_half_width * math.cos(yaw),
                yaw + sign * FOOT_SPLAY_DEG * DEG)

    def hold(self, seconds: float) -> None:
        self.t += seconds

    def arms(self, t0: float, t1: float, side: str, pose: dict[str, float]) -> None:
        self.ch.move(t0, t1, **{f"{side}_{k}": v for k, v in pose.items()})

    # -- stepping
    def walk(self, target: tuple[float, float, float], steps: int, step_s: float) -> None:
        """From the current placement to ``target`` in ``steps`` steps (more where the way is long:
        body placements at most MAX_STRIDE_M apart) and a closing step, the pelvis over the middle
        of the feet after each step (it moves during every step)."""
        x0, y0, h0 = self.pose
        steps = max(steps, math.ceil(math.hypot(target[0] - x0, target[1] - y0) / MAX_STRIDE_M))
        poses = [(x0 + (target[0] - x0) * k / steps, y0 + (target[1] - y0) * k / steps,
                  h0 + (target[2] - h0) * k / steps) for k in range(steps + 1)]
        # lead with the foot on the side of the turn (or of the first step), then alternate
        turn = target[2] - h0
        lead = ("left" if turn > 0 else "right") if abs(turn) > 1e-6 else SIDES[int(self.rng.integers(2))]
        other = "right" if lead == "left" else "left"
        order = [lead if k % 2 == 0 else other for k in range(steps)] + [other if steps % 2 == 1 else lead]
        z_walk, z_stand = self.b.pelvis_height(WALK_REACH), self.b.pelvis_height(STAND_REACH)
        for k, side in enumerate(order):
            t0, t1 = self.t, self.t + step_s
            pose = poses[min(k + 1, steps)]
            self.feet[side].step(t0, t1, self.slot(side, pose))
            other_side = "right" if side == "left" else "left"
            stance = self.feet[other_side].placement
            moved = self.feet[side].placement
            closing = k == len(order) - 1
            centre = pose if closing else ((stance[0] + moved[0]) / 2, (stance[1] + moved[1]) / 2,
                                           (poses[k][2] + pose[2]) / 2)
            swing = 8.0 * (1 if side == "left" else -1)  # arms swing opposite to the legs
            self.ch.move(t0, t1, px=centre[0], py=centre[1], yaw=centre[2],
                         pz=z_stand if closing else z_walk,
                         detour={"left_flex": -swing, "right_flex": swing})
            self.t = t1
        self.pose = target

    # -- the chair
    def sit_down(self, x_seat: float | None = None, hands: dict[str, float] | None = None) -> None:
        """Sit down over a random duration; the pelvis ends at ``x_seat`` (chair frame; None: drawn
        within 2-8 cm behind the seat centre, the box chair's place) and the arms at ``hands``
        (an ARMS_* pose; None: drawn, on the thighs 70 % of the time, else hanging)."""
        d = self.u(1.8, 2.6)
        t0, t1 = self.t, self.t + d
        if x_seat is None:
            x_seat = self.u(-0.08, -0.02)
        z_sit = self.chair.seat_height_m + SIT_HIP_ABOVE_SEAT_M + self.b.hip_drop
        self.ch.move(t0, t1, px=x_seat, pz=z_sit, pitch=-self.u(2, 6) * DEG, lean=self.u(0, 4) * DEG,
                     detour={"pitch": self.u(26, 36) * DEG, "lean": self.u(8, 16) * DEG})
        if hands is None:
            hands = ARMS_THIGHS if self.rng.random() < 0.7 else ARMS_DOWN
        for s in SIDES:
            self.arms(t0 + 0.3 * d, t1, s, hands)
        self.t = t1

    def stand_up(self) -> None:
        d = self.u(1.6, 2.4)
        t0, t1 = self.t, self.t + d
        for name in ("roll", "twist", "side", "nod", "look"):
            self.ch.move(t0, t0 + 0.5 * d, **{name: 0.0})
        self.ch.move(t0, t1, px=self.x_stand - 0.03, py=self.pose[1], pz=self.b.pelvis_height(STAND_REACH),
                     pitch=0.0, lean=0.0, detour={"pitch": self.u(30, 40) * DEG, "lean": self.u(10, 18) * DEG})
        for s in SIDES:
            self.arms(t0, t0 + 0.6 * d, s, ARMS_DOWN)
        self.t = t1

    def sitting(self, seconds: float) -> None:
        """Seated actions until ``seconds`` have passed: lean back, shift, armrest, thighs, look, a foot."""
        end = self.t + seconds
        actions = ("lean_back", "shift", "armrest", "thighs", "look", "foot", "lean_forward")
        while self.t < end - 2.0:
            kind = actions[int(self.rng.integers(len(actions)))]
            d = self.u(0.9, 1.8)
            t0, t1 = self.t, self.t + d
            if kind == "lean_back":
                self.ch.move(t0, t1, pitch=-self.u(8, 14) * DEG, lean=-self.u(4, 10) * DEG, nod=self.u(-6, 2) * DEG)
            elif kind == "lean_forward":
                self.ch.move(t0, t1, pitch=self.u(0, 8) * DEG, lean=self.u(8, 18) * DEG, nod=self.u(0, 10) * DEG)
            elif kind == "shift":
                self.ch.move(t0, t1, py=self.u(-0.04, 0.04), roll=self.u(-4, 4) * DEG,
                             twist=self.u(-10, 10) * DEG, side=self.u(-5, 5) * DEG)
            elif kind == "armrest":
                self.arms(t0, t1, SIDES[int(self.rng.integers(2))], ARMS_ARMREST)
            elif kind == "thighs":
                for s in SIDES:
                    self.arms(t0, t1, s, ARMS_THIGHS)
            elif kind == "look":
                self.ch.move(t0, t1, look=self.u(-35, 35) * DEG, nod=self.u(-10, 15) * DEG)
            else:  # put one foot somewhere else, a short step while seated
                side = SIDES[int(self.rng.integers(2))]
                fx, fy, fyaw = self.slot(side, (self.x_stand, self.pose[1], self.pose[2]))
                dx = self.u(-0.08, 0.10)
                self.feet[side].step(t0, t1, (fx + dx, fy, fyaw), lift_m=0.05, toe_off_deg=12.0, strike_deg=8.0)
            self.t = t1 + self.u(0.3, 1.8)
        self.t = max(self.t, end)
        # both feet back to their seated slots before standing
        for side in SIDES:
            slot = self.slot(side, (self.x_stand, self.pose[1], self.pose[2]))
            if np.hypot(self.feet[side].placement[0] - slot[0], self.feet[side].placement[1] - slot[1]) > 1e-9:
                self.feet[side].step(self.t, self.t + 1.0, slot, lift_m=0.05, toe_off_deg=12.0, strike_deg=8.0)
                self.t += 1.2

    def cycle(self) -> None:
        """Approach, turn, sit, sit a while, stand up, step away, turn back to the chair."""
        heading = self.pose[2]
        self.hold(self.u(0.5, 2.0))
        lateral = self.u(-0.06, 0.06)
        self.walk((self.x_stand + 0.3, lateral, heading), steps=2, step_s=self.u(0.75, 0.95))
        self.hold(self.u(0.2, 0.6))
        turn = math.pi if self.rng.random() < 0.5 else -math.pi  # turn left or right to face away
        self.walk((self.x_stand, lateral, heading + turn), steps=3, step_s=self.u(0.8, 1.0))
        self.ch.move(self.t, self.t + 0.6, px=self.x_stand - 0.03)
        self.hold(self.u(0.6, 1.2))
        self.sit_down()
        self.sitting(self.u(7.0, 14.0))
        self.stand_up()
        self.hold(self.u(0.3, 1.0))
        facing_out = self.pose[2]
        self.walk((self.x_far, lateral, facing_out), steps=2, step_s=self.u(0.75, 0.95))
        self.hold(self.u(0.2, 0.6))
        back = math.pi if self.rng.random() < 0.5 else -math.pi
        self.walk((self.x_far, lateral, facing_out + back), steps=3, step_s=self.u(0.8, 1.0))


def _sway(t: np.ndarray, rng: np.random.Generator, amplitude_deg: float, period_s: tuple[float, float]) -> np.ndarray:
    """A slow sum of two sinusoids (C-infinity): breathing and postural sway, so no frame is frozen."""
    out = np.zeros_like(t)
    for _ in range(2):
        out += amplitude_deg * DEG / 2 * np.sin(2 * np.pi * t / rng.uniform(*period_s) + rng.uniform(0, 2 * np.pi))
    return out


def sitting_motion(duration_s: float = 60.0, fps: float = 60.0, *, seed: int = 0, skeleton: Skeleton | None = None,
                   chair_seat_height_m: float = 0.45) -> Motion:
    """Procedural human-chair interaction on ``skeleton`` (default skeleton_from_height(1.75)).

    Cycles of: stand in front of the chair, step to it and turn, sit down, sit (leaning back and
    forward, shifting, an arm on the armrest, hands on the thighs, looking round, moving a foot),
    stand up, step away and turn back; the seed varies every timing, distance and choice. In the
    scene frame (the chair ``Chair(seat_height_m=chair_seat_height_m)`` placed as its defaults say;
    pass the same chair to simulate_capture), Z up, floor at z = 0, times 0, 1/fps, ...

    foot_contacts come from the construction: a heel (ankle joint) or toe (foot joint) flagged in
    contact does not move; on a step the heel leaves before the toe and lands before it. All
    trajectories are C2 (module docstring).
    """
    if not (math.isfinite(duration_s) and duration_s > 0 and math.isfinite(fps) and fps > 0):
        raise UsageError(f"duration_s and fps must be positive, not {duration_s} and {fps}")
    frames = int(round(duration_s * fps))
    if frames < 2:
        raise UsageError(f"{duration_s} s at {fps} Hz is fewer than 2 frames")
    sk = skeleton or skeleton_from_height(1.75)
    chair = Chair(seat_height_m=chair_seat_height_m)
    body = _body(sk)
    rng = np.random.default_rng([seed, 1])
    script = _Script(rng, body, chair)
    while script.t < duration_s:
        script.cycle()
    t = np.arange(frames) / fps
    c = {name: script.ch.evaluate(name, t) for name in CHANNELS}
    c["lean"] = c["lean"] + _sway(t, rng, 1.0, (3.0, 6.0))
    c["look"] = c["look"] + _sway(t, rng, 2.0, (4.0, 9.0))

    local, pelvis, contacts = pose_body(c, script.feet, t, sk, body)

    # into the scene: the chair's placement
    r_c, t_c = chair.rotation, chair.translation
    local[:, 0] = r_c @ local[:, 0]
    pelvis = pelvis @ r_c.T + t_c
    poses = _matrices_to_poses(local)
    trans = pelvis - sk.offsets[0]
    joints = forward_kinematics(sk, poses, trans).positions
    return Motion(poses=poses, trans=trans, joints=np.array(joints), time=t, mocap_framerate=float(fps),
                  foot_contacts=contacts, source=f"{SOURCE_SITTING} seed={seed}", contact_source="simulation truth")


def pose_body(c: dict[str, np.ndarray], feet: dict[str, _FootTrack], t: np.ndarray, sk: Skeleton,
              body: _Body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(local rotations (T, 24, 3, 3), pelvis (T, 3), foot contacts (T, 4)) in the script's frame from
    the evaluated channels ``c`` (CHANNELS) and the foot tracks: the trunk, head and arms from their
    channels, the legs by two-bone IK onto the feet. Shared by sitting_motion and sim.interactions,
    so every procedural motion is posed by the same code."""
    frames = t.shape[0]
    local = np.broadcast_to(np.eye(3), (frames, JOINT_COUNT, 3, 3)).copy()
    # root: heading, forward lean (about the lateral axis), side tilt; then the SMPL body into the world
    root = _rot(2, c["yaw"]) @ _rot(1, c["pitch"]) @ _rot(0, c["roll"]) @ REST_TO_WORLD
    local[:, 0] = root
    # trunk: body frame x left, y up, z forward; +x rotation leans forward
    for joint, share in (("spine1", 0.3), ("spine2", 0.35), ("spine3", 0.35)):
        local[:, J[joint]] = _rot(1, share * c["twist"]) @ _rot(0, share * c["lean"]) @ _rot(2, share * c["side"])
    local[:, J["neck"]] = _rot(0, 0.4 * c["nod"]) @ _rot(1, 0.4 * c["look"])
    local[:, J["head"]] = _rot(0, 0.6 * c["nod"]) @ _rot(1, 0.6 * c["look"])
    for side, sign in (("left", 1.0), ("right", -1.0)):
        down, flex, elbow = (c[f"{side}_{k}"] * DEG for k in ("down", "flex", "elbow"))
        # arm from the T-pose down (about the forward axis), then forward (about the lateral axis)
        local[:, J[f"{side}_shoulder"]] = _rot(0, -flex) @ _rot(2, -sign * down)
        local[:, J[f"{side}_elbow"]] = _rot(1, -sign * elbow)  # the forearm bends towards the front
    pelvis = np.stack([c["px"], c["py"], c["pz"]], axis=-1)

    # legs: IK from the hips to the foot tracks, the ankle takes the foot's orientation
    contacts = np.zeros((frames, len(FOOT_CONTACTS)), bool)
    for idx, side in enumerate(SIDES):
        hip_j, knee_j, ankle_j, foot_j = (J[f"{side}_{n}"] for n in ("hip", "knee", "ankle", "foot"))
        hip = pelvis + root @ sk.offsets[hip_j]
        ankle, foot_rot, heel, toe = _evaluate_foot(feet[side], t, body.ankle_height[idx], sk.offsets[foot_j])
        thigh_m, shin_m = np.linalg.norm(sk.offsets[knee_j]), np.linalg.norm(sk.offsets[ankle_j])
        pole = foot_rot[:, :, 2] * np.array([1.0, 1.0, 0.0])  # the foot's forward (body z) direction, level
        knee = two_bone_ik(hip, ankle, pole, thigh_m, shin_m)
        along = _unit(ankle - hip)
        # the knee's hinge axis: across the leg plane, the body's left for a knee bending forward
        hinge = _unit(np.cross(_unit(pole - np.sum(pole * along, -1, keepdims=True) * along), along))
        g_thigh = _segment_rotation(knee - hip, hinge, sk.offsets[knee_j])
        g_shin = _segment_rotation(ankle - knee, hinge, sk.offsets[ankle_j])
        local[:, hip_j] = np.swapaxes(root, -1, -2) @ g_thigh
        local[:, knee_j] = np.swapaxes(g_thigh, -1, -2) @ g_shin
        local[:, ankle_j] = np.swapaxes(g_shin, -1, -2) @ foot_rot
        heel_col, toe_col = CONTACT_COLUMNS[side]
        contacts[:, heel_col], contacts[:, toe_col] = heel, toe

    return local, pelvis, contacts


def _segment_rotation(bone: np.ndarray, hinge: np.ndarray, rest_offset: np.ndarray) -> np.ndarray:
    """Global rotation (T, 3, 3) taking the rest bone direction to ``bone`` and the rest hinge (body
    x, made orthogonal to the rest bone) to ``hinge`` (world, orthogonal to ``bone``)."""
    b0 = rest_offset / np.linalg.norm(rest_offset)
    n0 = np.array([1.0, 0.0, 0.0]) - b0[0] * b0
    n0 /= np.linalg.norm(n0)
    b = _unit(bone)
    n = _unit(hinge - np.sum(hinge * b, -1, keepdims=True) * b)
    return _frame(b, n) @ _frame(b0, n0).T


# ---- the real take ----------------------------------------------------------------------------------
def real_take(path: str | Path) -> tuple[Motion, Skeleton]:
    """The MVNX take at ``path`` as a Motion (ingest.motion_files.read_motion, the subject's own skeleton)
    and that skeleton. Contacts: the take's own where they mean something (ingest.mvnx_motion.
    contacts_from_mvnx); otherwise (no footContacts, or an upper-body configuration that writes a
    constant 1) detected from the joints by body.contacts.motion_contacts with its floor estimate."""
    path = Path(path)
    if path.suffix.lower() != ".mvnx":
        raise UsageError(f"{path}: the real take is an .mvnx file")
    take = load_mvnx(path)
    skeleton = skeleton_from_mvnx(take)
    motion = read_motion(path)
    own = contacts_from_mvnx(take)
    contacts = own if own is not None else motion_contacts(motion).contacts
    source = f"{motion.source} (contacts: {'mvnx' if own is not None else 'detected'})"
    return replace(motion, foot_contacts=contacts, source=source), skeleton


# ---- interpolation ----------------------------------------------------------------------------------
def interpolate_motion(motion: Motion, times: np.ndarray) -> Motion:
    """``motion`` at ``times`` (s, on the motion's clock, within its span): Motion.at_times with cubic
    positions (C2, so the jerk measured on the result is the motion's own, not kinks of a linear
    interpolation); rotations by slerp, contacts, valid and provenance from the nearest frame."""
    times = np.asarray(times, dtype=np.float64)
    t = motion.time
    if times.ndim != 1 or times.size == 0 or not np.all(np.isfinite(times)):
        raise UsageError("times must be a non-empty 1-D array of finite seconds")
    if times.min() < t[0] - 1e-9 or times.max() > t[-1] + 1e-9:
        raise UsageError(f"times {times.min():.3f}..{times.max():.3f} s leave the motion's span {t[0]:.3f}..{t[-1]:.3f} s")
    if t.size < 2:
        raise InputError("a motion of one frame cannot be interpolated")
    return motion.at_times(np.clip(times, t[0], t[-1]), positions="cubic")


def _sample_local(motion: Motion, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(local rotations (N, 24, 3, 3) by slerp, trans (N, 3) by cubic spline) of ``motion`` at
    ``times``; the frames themselves where ``times`` are the motion's own."""
    t = motion.time
    if times.shape == t.shape and np.allclose(times, t, rtol=0.0, atol=1e-9):
        return pose_to_matrices(motion.smpl_poses), motion.trans.copy()
    s = sampling(t, times)
    q = quat_from_axis_angle(motion.smpl_poses.reshape(-1, JOINT_COUNT, 3))
    return pose_to_matrices(sample_quaternions(q, s)), sample_cubic(t, motion.trans, times, s)


# ---- the simulated inputs ---------------------------------------------------------------------------
@dataclass(frozen=True)
class InertialDefects:
    """What the inertial stream gets wrong, and its clock and world.

    noise_deg: RMS angle of the orientation noise of every segment (its rotation vector isotropic
      Gaussian), low-passed at noise_bandwidth_hz (an inertial filter's output wanders slowly; None:
      white per frame), rescaled to this RMS after the low-pass.
    calibration_error_deg: each segment's constant sensor-to-segment error: a rotation of this angle
      about a random axis, on the segment's global orientation (body frame).
    yaw_drift_deg_per_min: the heading of the whole body drifts about the vertical at this rate; the
      pelvis trajectory is dead-reckoned with the drifting heading (its steps turn with it).
    position_drift_cm_per_min: plus a horizontal position drift at this speed, in a random direction.
    pelvis_from_feet: the pelvis placed as an inertial suit's body model places it: from the planted foot
      point (the truth's contact flags) up through the noisy legs; a foot point's place is fixed where it
      comes down and the pelvis is carried by the truth's own motion while no foot is planted, so the
      legs' orientation noise reaches the pelvis and each step's error stays (a random walk over steps).
      False: the truth's pelvis, dead-reckoned with the heading drift (no noise of its own). Without
      known contacts the truth's pelvis is used either way.
    contact_flip_fraction: the share of each foot-contact flag's frames flipped, in short runs of
      contact_flip_run_s (min, max).
    clock_offset_s: imu_time = truth_time + clock_offset_s. rate_hz: the stream's frame rate.
    world_yaw_deg, world_translation: the IMU world, x_imu = Rz(yaw) x_scene + translation.
    """

    noise_deg: float = 1.0
    noise_bandwidth_hz: float | None = 2.0
    calibration_error_deg: float = 5.0
    yaw_drift_deg_per_min: float = 3.0
    position_drift_cm_per_min: float = 5.0
    contact_flip_fraction: float = 0.02
    contact_flip_run_s: tuple[float, float] = (0.03, 0.15)
    pelvis_from_feet: bool = False
    clock_offset_s: float = 0.0
    rate_hz: float = 60.0
    world_yaw_deg: float = 63.0
    world_translation: tuple[float, float, float] = (2.1, -1.3, 0.0)

    def __post_init__(self) -> None:
        _check_defects(self, ("noise_deg", "calibration_error_deg", "yaw_drift_deg_per_min",
                              "position_drift_cm_per_min", "contact_flip_fraction"), ("rate_hz",))
        if not self.contact_flip_fraction <= 0.5:
            raise UsageError("contact_flip_fraction must be at most 0.5")
        if self.noise_bandwidth_hz is not None and not self.noise_bandwidth_hz > 0:
            raise UsageError("noise_bandwidth_hz must be positive or None")


@dataclass(frozen=True)
class KinectDefects:
    """What the Kinect SMPL fits get wrong, and their clock. The scene frame is the truth's world.

    rate_hz: the fits' frame rate (frames on the Kinect clock's own grid k / rate_hz).
    position_jitter_cm: RMS (3-D) of white noise on trans. rotation_jitter_deg: RMS angle of white
      noise on every joint's local rotation (the root's too), so FK gives the jittered joints.
    occluded_runs: runs of occluded_s (min, max) seconds marked invalid (values held from the nearest
      valid frame, as ingest.smpl_fits does for missing frames).
    bad_fit_fraction: share of valid frames, in runs of 1-3 frames, with a gross error the fitter did
      not notice (valid stays True): half a limb flipped (the hip or shoulder turned by 90-150 deg
      about an axis across the bone), half the body bad_fit_offset_m off in a horizontal direction.
    time_offset_s: kinect_time = truth_time + time_offset_s.
    chair_*: the chair's fitted pose per frame: rotation and position jitter, invalid share.
    """

    rate_hz: float = 30.0
    position_jitter_cm: float = 2.0
    rotation_jitter_deg: float = 3.0
    occluded_runs: int = 3
    occluded_s: tuple[float, float] = (0.5, 2.0)
    bad_fit_fraction: float = 0.03
    bad_fit_offset_m: float = 0.3
    time_offset_s: float = 1.37
    chair_rotation_jitter_deg: float = 1.0
    chair_position_jitter_cm: float = 1.0
    chair_invalid_fraction: float = 0.05

    def __post_init__(self) -> None:
        _check_defects(self, ("position_jitter_cm", "rotation_jitter_deg", "bad_fit_fraction", "bad_fit_offset_m",
                              "chair_rotation_jitter_deg", "chair_position_jitter_cm", "chair_invalid_fraction"),
                       ("rate_hz",))
        if not (isinstance(self.occluded_runs, int) and self.occluded_runs >= 0):
            raise UsageError("occluded_runs must be a non-negative integer")
        lo, hi = self.occluded_s
        if not 0 < lo <= hi:
            raise UsageError(f"occluded_s must be (min, max) with 0 < min <= max, not {self.occluded_s}")
        if self.bad_fit_fraction > 0.5 or self.chair_invalid_fraction > 0.9:
            raise UsageError("bad_fit_fraction must be at most 0.5 and chair_invalid_fraction at most 0.9")


def _check_defects(obj, non_negative: tuple[str, ...], positive: tuple[str, ...]) -> None:
    for name in non_negative + positive:
        v = getattr(obj, name)
        if not math.isfinite(v) or v < 0 or (name in positive and v == 0):
            raise UsageError(f"{type(obj).__name__}.{name} must be {'positive' if name in positive else 'non-negative'}"
                             f" and finite, not {v}")


@dataclass(frozen=True)
class SimulatedCapture:
    """The ground truth and both simulated inputs (module docstring for frames and clocks).

    truth: scene frame, Kinect clock, the truth's rate; what the fused output is compared with.
    imu: IMU world and clock, InertialDefects.rate_hz, contact flags with errors.
    fits: Kinect clock, scene frame, valid flags, betas zeros.
    chair_poses / chair_mesh_points: the chair's per-frame fitted poses (body.fits.ChairPoses, chair
      frame -> scene, Kinect clock) and points on its seat and backrest (chair frame).
    true_time_offset_s: kinect_time - imu_time of the same instant.
    imu_to_scene: (R (3, 3), t (3,)), x_scene = R x_imu + t: the IMU world's true placement (without
      the drift, which belongs to the IMU's own defects).
    kinect_occluded / kinect_bad_fit: (F,) bool per Kinect frame, what was done to it.
    """

    truth: Motion
    imu: Motion
    fits: KinectFits
    chair_poses: ChairPoses
    chair_mesh_points: np.ndarray
    true_time_offset_s: float
    skeleton: Skeleton
    chair: Chair = field(default_factory=Chair)
    imu_to_scene: tuple[np.ndarray, np.ndarray] = (np.eye(3), np.zeros(3))
    kinect_occluded: np.ndarray | None = None
    kinect_bad_fit: np.ndarray | None = None
    inertial: InertialDefects = InertialDefects()
    kinect: KinectDefects = KinectDefects()


def _rng(seed: int, stream: int) -> np.random.Generator:
    """One independent generator per defect, so changing one defect leaves the others' draws alone."""
    return np.random.default_rng([int(seed), 1000 + stream])


def _flip_runs(flags: np.ndarray, fraction: float, run_frames: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """``flags`` (T,) with short runs flipped until ``fraction`` of the frames are."""
    out = flags.copy()
    n = flags.shape[0]
    target = int(round(fraction * n))
    flipped = np.zeros(n, bool)
    tries = 0
    while flipped.sum() < target and tries < 100 * (target + 1):
        tries += 1
        length = int(rng.integers(run_frames[0], run_frames[1] + 1))
        start = int(rng.integers(0, max(1, n - length)))
        span = slice(start, min(n, start + length, start + target - int(flipped.sum())))
        if flipped[span].any():
            continue
        flipped[span] = True
    out[flipped] = ~out[flipped]
    return out


def pelvis_from_planted_feet(pelvis: np.ndarray, feet_from_pelvis: np.ndarray, contacts: np.ndarray,
                             speeds: np.ndarray, *, switch_m_s: float = 0.02) -> np.ndarray:
    """(T, 3) the pelvis as a body model finds it from its feet. While a foot point is planted (contacts
    (T, 4)) the pelvis hangs from where that point came down, through feet_from_pelvis (T, 4, 3) (the point
    minus the pelvis in the measured, noisy body); while none is, it moves as ``pelvis`` (T, 3), the true
    pelvis, does (what integrating the pelvis sensor's acceleration gives over a step). Of the planted
    points the stillest carries the body (speeds (T, 4), the true points' m/s: a heel rolls forward while
    its toe holds); another takes over when it is switch_m_s slower, or the carrying point lifts, its
    place taken from the body where it stands then (so each handover keeps the error so far)."""
    n = pelvis.shape[0]
    out = np.empty_like(pelvis)
    flags = np.asarray(contacts, bool)
    speed = np.where(flags, speeds, np.inf)
    stillest = np.argmin(speed, axis=1).tolist()
    stillest_speed = speed[np.arange(n), stillest].tolist()
    speed_list = speed.tolist()
    anchor = -1
    planted = None
    for t in range(n):
        if anchor >= 0 and np.isfinite(speed_list[t][anchor]):
            out[t] = planted - feet_from_pelvis[t, anchor]
        elif t > 0:
            out[t] = out[t - 1] + (pelvis[t] - pelvis[t - 1])
        else:
            out[t] = pelvis[t]
        best = stillest[t]
        if not np.isfinite(stillest_speed[t]):
            anchor = -1
        elif anchor < 0 or not np.isfinite(speed_list[t][anchor]) or \
                speed_list[t][anchor] > stillest_speed[t] + switch_m_s:
            anchor = best
            planted = out[t] + feet_from_pelvis[t, anchor]
    return out


def _point_speeds(points: np.ndarray, time: np.ndarray) -> np.ndarray:
    """(T, K) m/s of points (T, K, 3) by central differences (one-sided at the ends)."""
    if points.shape[0] < 2:
        return np.zeros(points.shape[:2])
    return np.linalg.norm(np.gradient(points, time, axis=0), axis=-1)


def _simulate_imu(truth: Motion, sk: Skeleton, d: InertialDefects, seed: int) -> Motion:
    """The inertial stream: truth-clock times resampled at d.rate_hz, defects in the module's order."""
    t_truth = truth.time[0] + np.arange(int(np.floor((truth.time[-1] - truth.time[0]) * d.rate_hz + 1e-9)) + 1) / d.rate_hz
    local, trans = _sample_local(truth, t_truth)
    n = t_truth.size
    true_body = forward_kinematics(sk, local, trans)
    true_joints = true_body.positions
    glob = true_body.rotations.copy()
    # sensor-to-segment calibration error, constant per segment (body frame: right-multiplied)
    calib = axis_angle_to_matrix(_random_rotvecs(_rng(seed, 1), (JOINT_COUNT,), d.calibration_error_deg * DEG))
    glob = glob @ calib
    # orientation noise, smooth in time, RMS angle noise_deg
    if d.noise_deg > 0:
        if d.noise_bandwidth_hz is None:
            noise = _white_rotvecs(_rng(seed, 2), (n, JOINT_COUNT), 1.0)
        else:
            # filtered over a longer draw and cut: filtering at the take's edges (any boundary mode)
            # makes the ends noisier than the middle (reflect: 1.44x the RMS at frame 0)
            sigma_frames = d.rate_hz / (2 * np.pi * d.noise_bandwidth_hz)
            pad = int(np.ceil(4 * sigma_frames))
            noise = _white_rotvecs(_rng(seed, 2), (n + 2 * pad, JOINT_COUNT), 1.0)
            noise = gaussian_filter1d(noise, sigma_frames, axis=0, mode="reflect")[pad:pad + n]
        noise *= d.noise_deg * DEG / np.sqrt(np.mean(np.sum(noise ** 2, axis=-1)))
        glob = glob @ axis_angle_to_matrix(noise)
    local = local_from_global(glob)
    pelvis = trans + sk.offsets[0]
    idx = np.clip(np.searchsorted(truth.time, t_truth - 0.5 / d.rate_hz), 0, truth.time.size - 1)
    if d.pelvis_from_feet and truth.contacts_known:
        noisy = forward_kinematics(sk, local, trans).positions
        pelvis = pelvis_from_planted_feet(pelvis, contact_points(noisy) - noisy[:, :1], truth.foot_contacts[idx],
                                          _point_speeds(contact_points(true_joints), t_truth))
    # heading drift of the whole body, and the pelvis dead-reckoned with it
    elapsed = t_truth - t_truth[0]
    drift = _rot(2, d.yaw_drift_deg_per_min * DEG / 60.0 * elapsed)
    local[:, 0] = drift @ local[:, 0]
    steps = np.einsum("tij,tj->ti", drift[1:], np.diff(pelvis, axis=0))
    pelvis = np.concatenate([pelvis[:1], pelvis[0] + np.cumsum(steps, axis=0)])
    heading = _rng(seed, 3).uniform(0, 2 * np.pi)
    pelvis += np.outer(elapsed, [np.cos(heading), np.sin(heading), 0.0]) * d.position_drift_cm_per_min * CM / 60.0
    # the IMU world
    r_w = _rot(2, d.world_yaw_deg * DEG)
    local[:, 0] = r_w @ local[:, 0]
    pelvis = pelvis @ r_w.T + np.asarray(d.world_translation, dtype=np.float64)
    poses = _matrices_to_poses(local)
    trans_imu = pelvis - sk.offsets[0]
    joints = forward_kinematics(sk, poses, trans_imu).positions
    # contact flags: the truth's at the nearest frame, short runs flipped
    contacts = truth.foot_contacts[idx].copy()
    runs = tuple(max(1, int(round(s * d.rate_hz))) for s in d.contact_flip_run_s)
    flip_rng = _rng(seed, 4)
    for k in range(contacts.shape[1]):
        contacts[:, k] = _flip_runs(contacts[:, k], d.contact_flip_fraction, runs, flip_rng)
    return Motion(poses=poses, trans=trans_imu, joints=np.array(joints), time=t_truth + d.clock_offset_s,
                  mocap_framerate=float(d.rate_hz), foot_contacts=contacts, source="capture_sim:imu",
                  contact_source="simulated inertial flags" if truth.contacts_known else "")


def _pick_runs(n: int, runs: int, lengths: tuple[int, int], rng: np.random.Generator,
               allowed: np.ndarray | None = None) -> np.ndarray:
    """(n,) bool with ``runs`` non-overlapping runs of lengths within ``lengths`` (frames)."""
    mask = np.zeros(n, bool)
    allowed = np.ones(n, bool) if allowed is None else allowed
    placed, tries = 0, 0
    while placed < runs and tries < 1000 * (runs + 1):
        tries += 1
        length = min(n, int(rng.integers(lengths[0], lengths[1] + 1)))
        start = int(rng.integers(0, n - length + 1))
        span = slice(max(0, start - 1), min(n, start + length + 1))  # keep a frame between runs
        if mask[span].any() or not allowed[start:start + length].all():
            continue
        mask[start:start + length] = True
        placed += 1
    return mask


def _hold_nearest_valid(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Invalid frames take the nearest valid frame's values (KinectFits' convention)."""
    if valid.all() or not valid.any():
        return values
    good = np.flatnonzero(valid)
    idx = np.arange(valid.size)
    after = good[np.clip(np.searchsorted(good, idx), 0, good.size - 1)]
    before = good[np.clip(np.searchsorted(good, idx) - 1, 0, good.size - 1)]
    pick = np.where(np.abs(before - idx) <= np.abs(after - idx), before, after)
    return values[pick]


LIMB_ROOTS = ("left_hip", "right_hip", "left_shoulder", "right_shoulder")
LIMB_CHILDREN = ("left_knee", "right_knee", "left_elbow", "right_elbow")


def _simulate_fits(truth: Motion, sk: Skeleton, d: KinectDefects, seed: int):
    """(KinectFits, occluded (F,), bad (F,), kinect times (F,)) on the Kinect clock's own grid."""
    k_first = math.ceil((truth.time[0] + d.time_offset_s) * d.rate_hz - 1e-9)
    k_last = math.floor((truth.time[-1] + d.time_offset_s) * d.rate_hz + 1e-9)
    if k_last - k_first < 1:
        raise InputError(f"the truth ({truth.time[-1] - truth.time[0]:.3f} s) is shorter than two Kinect frames")
    kinect_time = np.arange(k_first, k_last + 1) / d.rate_hz
    local, trans = _sample_local(truth, np.clip(kinect_time - d.time_offset_s, truth.time[0], truth.time[-1]))
    f = kinect_time.size
    rng = _rng(seed, 10)
    if d.rotation_jitter_deg > 0:
        local = local @ axis_angle_to_matrix(_white_rotvecs(rng, (f, JOINT_COUNT), d.rotation_jitter_deg * DEG))
    if d.position_jitter_cm > 0:
        trans = trans + rng.normal(scale=d.position_jitter_cm * CM / math.sqrt(3.0), size=(f, 3))
    # occlusion: whole frames invalid
    lo, hi = (max(1, int(round(s * d.rate_hz))) for s in d.occluded_s)
    occluded = _pick_runs(f, d.occluded_runs, (lo, hi), _rng(seed, 11))
    # gross errors on some valid frames
    bad_rng = _rng(seed, 12)
    target = int(round(d.bad_fit_fraction * int((~occluded).sum())))
    bad = np.zeros(f, bool)
    while bad.sum() < target:
        run = _pick_runs(f, 1, (1, min(3, target - int(bad.sum()))), bad_rng, allowed=~occluded & ~bad)
        if not run.any():
            break
        bad |= run
    for frame in np.flatnonzero(bad):
        if bad_rng.random() < 0.5:
            limb = int(bad_rng.integers(len(LIMB_ROOTS)))
            bone = sk.offsets[J[LIMB_CHILDREN[limb]]]
            axis = np.cross(_unit(bone), _unit(bad_rng.normal(size=3)))
            turn = axis_angle_to_matrix(_unit(axis) * bad_rng.uniform(90, 150) * DEG)
            local[frame, J[LIMB_ROOTS[limb]]] = local[frame, J[LIMB_ROOTS[limb]]] @ turn
        else:
            heading = bad_rng.uniform(0, 2 * np.pi)
            trans[frame] = trans[frame] + d.bad_fit_offset_m * np.array([np.cos(heading), np.sin(heading), 0.0])
    valid = ~occluded
    poses = _hold_nearest_valid(_matrices_to_poses(local), valid)
    trans = _hold_nearest_valid(trans, valid)
    source = tuple(f"capture_sim#{i}" if ok else "" for i, ok in enumerate(valid))
    fits = KinectFits(time=kinect_time, poses=poses, trans=trans, betas=np.zeros((f, KINECT_BETAS)), valid=valid,
                      source=source, gender="neutral", origin="capture_sim")
    return fits, occluded, bad, kinect_time


def _simulate_chair(chair: Chair, kinect_time: np.ndarray, d: KinectDefects, seed: int) -> ChairPoses:
    """The chair's fitted pose per Kinect frame: the true placement with jitter; invalid frames hold
    the identity and zeros (body.fits.ChairPoses' convention)."""
    f = kinect_time.size
    rng = _rng(seed, 20)
    jitter = axis_angle_to_matrix(_white_rotvecs(rng, (f,), d.chair_rotation_jitter_deg * DEG))
    rotation = chair.rotation @ jitter  # chair frame -> scene, perturbed in the chair frame
    translation = chair.translation + rng.normal(scale=d.chair_position_jitter_cm * CM / math.sqrt(3.0), size=(f, 3))
    valid = rng.random(f) >= d.chair_invalid_fraction
    rotation[~valid] = np.eye(3)
    translation[~valid] = 0.0
    return ChairPoses(time=kinect_time.copy(), rotation=rotation, translation=translation, valid=valid)


def simulate_capture(truth: Motion, inertial: InertialDefects = InertialDefects(), kinect: KinectDefects = KinectDefects(),
                     *, seed: int = 0, skeleton: Skeleton | None = None, chair: Chair | None = None) -> SimulatedCapture:
    """Both inputs of the fuse pipeline from a ground-truth ``truth`` (scene frame, truth time).

    ``skeleton`` must be the truth's (default skeleton_from_height(1.75), sitting_motion's default):
    the truth's joints are checked against FK on it. ``chair`` is the scene's chair (default Chair();
    pass Chair(seat_height_m=h) for a truth made with chair_seat_height_m=h). Deterministic for a
    seed; each defect draws from its own generator.
    """
    if not isinstance(inertial, InertialDefects) or not isinstance(kinect, KinectDefects):
        raise UsageError(f"simulate_capture takes InertialDefects then KinectDefects, not "
                         f"{type(inertial).__name__} and {type(kinect).__name__}")
    sk = skeleton or skeleton_from_height(1.75)
    chair = chair or Chair()
    if truth.frame_count < 4:
        raise InputError(f"the truth has {truth.frame_count} frames; at least 4 are needed")
    if not truth.valid.all():
        raise InputError("the truth must be valid on every frame")
    fk = forward_kinematics(sk, truth.smpl_poses, truth.trans).positions
    worst = float(np.abs(fk - truth.joints).max())
    if worst > 1e-3:
        raise UsageError(f"the truth's joints are {worst * 100:.1f} cm from FK on the skeleton: pass the truth's skeleton")
    imu = _simulate_imu(truth, sk, inertial, seed)
    fits, occluded, bad, kinect_time = _simulate_fits(truth, sk, kinect, seed)
    chair_track = _simulate_chair(chair, kinect_time, kinect, seed)
    truth_k = replace(truth, time=truth.time + kinect.time_offset_s)
    r_w = _rot(2, inertial.world_yaw_deg * DEG)
    to_scene = (r_w.T, -r_w.T @ np.asarray(inertial.world_translation, dtype=np.float64))
    return SimulatedCapture(truth=truth_k, imu=imu, fits=fits, chair_poses=chair_track,
                            chair_mesh_points=chair_points(chair),
                            true_time_offset_s=kinect.time_offset_s - inertial.clock_offset_s, skeleton=sk,
                            chair=chair, imu_to_scene=to_scene, kinect_occluded=occluded, kinect_bad_fit=bad,
                            inertial=inertial, kinect=kinect)


def imu_in_scene(capture: SimulatedCapture) -> Motion:
    """The inertial stream carried into the scene frame with the true IMU-world placement and onto
    the Kinect clock with the true offset, so that only its own defects (noise, calibration, drift,
    contact errors) remain: the benchmark's "IMU input"."""
    r, t = capture.imu_to_scene
    m = capture.imu
    local = pose_to_matrices(m.smpl_poses)
    local[:, 0] = r @ local[:, 0]
    pelvis = (m.trans + capture.skeleton.offsets[0]) @ r.T + t
    trans = pelvis - capture.skeleton.offsets[0]
    poses = _matrices_to_poses(local)
    joints = forward_kinematics(capture.skeleton, poses, trans).positions
    return replace(m, poses=poses, trans=trans, joints=np.array(joints), time=m.time + capture.true_time_offset_s,
                   source=m.source + " (in the scene)")

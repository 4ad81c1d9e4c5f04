"""The smoothing objective of the COUCH capture (supplementary 1.2, Eq. 1 and Eq. 2) and its solvers.

Unknowns per frame t: the 24 local joint rotations L_j(t) of the SMPL skeleton and the root
translation trans(t). The cost, with dt the frame step, is

    sum_t sum_j  w_rot[t,j] |log(O_j(t)^T L_j(t))|^2          rotation data (merged observation O)
  + sum_t sum_j  w_pos[t,j] |p_j(t) - q_j(t)|^2                position data (Kinect placement, chair contacts)
  + sum_t sum_k  w_foot[t,k] |f_k(t) - f~_k(t)|^2              Eq. 2: the four foot joints at their contact targets
  + rotation_smoothness / dt^2 * sum_t sum_j |log(L_j(t)^T L_j(t+1))|^2          Eq. 1, first term
  + acceleration / dt^4 * sum_t sum_j |p_j(t+1) - 2 p_j(t) + p_j(t-1)|^2          Eq. 1, second term

with p_j the joint positions by forward kinematics. Dividing the smoothness terms by dt^2 and dt^4
makes them squared angular speed (rad/s) and squared acceleration (m/s^2), so one set of weights means
the same at 30 Hz and at 240 Hz. Two departures from the paper, both for a least-squares solver: the
acceleration term is squared (the paper prints a plain norm), and the rotation difference is the
geodesic angle (the paper does not say which distance).

Solver: Gauss-Newton. Each step linearises the rotations as L_j exp([d_j]x) and the translation as
trans + u, and solves the normal equations by conjugate gradients (in float32) without forming them:
the Jacobian of the joint positions is applied as "linearised FK", dp_j = u + sum over the joints k
above j of w_k x (p_j - p_k) (w the world-frame rotation increments), and its transpose as moments
summed over the joints below; both sums over the tree are one product with a (24 x 24) incidence
matrix, vectorised over frames. Preconditioner: on long windows the exact per-axis banded systems
along time (fusion.solve._Window.banded_preconditioner: the smoothness terms tie frames over many
steps, which a per-frame preconditioner leaves to CG), on the online smoother's short windows a 3x3
block-Jacobi per joint and frame. All arrays are component-major (joint, component, frame) like
body.skeleton's FK kernel. Long sequences are cut into overlapping windows (memory bounded, cost
linear in length), solved by worker processes side by side and cross-faded where they meet.

Online: FixedLagSmoother runs the same objective over a sliding window, the oldest frames held at the
values already emitted, and emits each frame ``lag`` frames after it arrived; FixedLagSmoother.stream()
takes one OnlineFrame at a time (a live pipeline) in memory bounded by the window, run() streams a
recorded Problem through it. Its short windows take their step through _LagWindow, the same step in
fewer numpy calls (section comment there).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from body.contacts import CONTACT_JOINTS, ContactSettings
from body.skeleton import JOINT_COUNT, fk_component_major, tree_levels
from body.so3 import cross as _cross
from body.so3 import inv3_sym as _inv3_sym
from body.so3 import matmul as _matmul
from body.so3 import matvec as _matvec
from body.so3 import so3_exp, so3_log
from body.so3 import tmatmul as _tmatmul
from body.so3 import tmatvec as _tmatvec
from core.conventions import FOOT_CONTACTS, SMPL_PARENTS
from core.errors import InputError, UsageError

PARENTS = SMPL_PARENTS
FOOT_JOINTS = tuple(CONTACT_JOINTS)  # heel = ankle, toe = foot joint, in FOOT_CONTACTS order

def _chain(j: int) -> tuple[int, ...]:
    """Strict ancestors of joint j, nearest first."""
    out = []
    while PARENTS[j] >= 0:
        j = PARENTS[j]
        out.append(j)
    return tuple(out)


ANCESTORS = tuple(_chain(j) for j in range(JOINT_COUNT))
# (joint j, strict ancestor k) pairs, and the (24, P) matrix that sums a per-pair quantity onto k
_PAIR_J = np.array([j for j in range(JOINT_COUNT) for _ in ANCESTORS[j]])
_PAIR_K = np.array([k for j in range(JOINT_COUNT) for k in ANCESTORS[j]])
_ANCESTOR_MATRIX = np.zeros((JOINT_COUNT, JOINT_COUNT))  # [j, k] = 1: k is above j
_ANCESTOR_MATRIX[_PAIR_J, _PAIR_K] = 1.0
_DESCENDANT_MATRIX = np.ascontiguousarray(_ANCESTOR_MATRIX.T)
# The conjugate-gradient iterations run in float32: they only need a few digits (each solves a
# linearisation), and half the bytes is nearly half the time on these memory-bound passes. The state,
# the residuals and the gradient stay float64.
CG_DTYPE = np.float32
MAX_WORKERS = 8
BANDED_MIN_FRAMES = 64  # below this (the online smoother's windows) the per-frame blocks are cheaper
# A contact run whose foot point moves faster than this on most of its frames is a wrong flag, not a plant:
# the contact detector's own speed for leaving contact (a planted foot sliding while turning or sitting
# down stays below it, body.contacts.ContactSettings)
MAX_CONTACT_SPEED_M_S = ContactSettings().off_speed_m_s
# A flag that drops for at most this long while its foot point stays still is the same plant: inertial
# contact flags flicker for a few frames (the input simulator flips 0.03-0.15 s runs), and each half of a
# split run got its own mean target, a step of a centimetre or more in a foot that never moved.
MAX_FLAG_DROPOUT_S = 0.2
# "Still" across such a dropout: the contact detector's speed for entering contact (a stance foot).
STILL_FOOT_SPEED_M_S = ContactSettings().on_speed_m_s
_TREE = {np.dtype(np.float64): (_ANCESTOR_MATRIX, _DESCENDANT_MATRIX),
         np.dtype(CG_DTYPE): (_ANCESTOR_MATRIX.astype(CG_DTYPE), _DESCENDANT_MATRIX.astype(CG_DTYPE))}


# ---- settings -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SmoothingWeights:
    """Weights of the objective (module docstring). Defaults: tuned on benchmarks/fusion.py (see README).

    rotation_data: per rad^2, scales the merge's per-joint rotation confidences (1 = trust fully).
    position_data: per m^2, scales the merge's per-joint position confidences.
    foot_contact: per m^2, Eq. 2, on contact frames.
    rotation_smoothness: s^2 per rad^2 (Eq. 1 first term, on angular speed).
    acceleration: s^4 per m^2 (Eq. 1 second term, on joint acceleration).
    """

    # Chosen on benchmarks/fusion.py (README "Fusion"): rotation_data, position_data, foot_contact and
    # rotation_smoothness on 120 s of simulated sitting and standing (of the settings that kept the fused
    # jerk within 10% of the truth's, the lowest joint error); acceleration on real motion (below).
    rotation_data: float = 400.0  # ~ (1 / 3 deg)^2: an inertial local rotation is good to a few degrees
    # ~ (1 / 30 cm)^2 per joint and frame: the Kinect placement jitters by centimetres at 30 Hz; summed over
    # the torso joints and a second of frames it still holds the body where the fits put it
    position_data: float = 10.0
    foot_contact: float = 10000.0  # ~ (1 / 1 cm)^2: planted feet stay within a centimetre
    # the inertial rotations are smooth already: this only steadies the joints the Kinect carries
    rotation_smoothness: float = 0.01
    # with position_data: a low-pass of the placement at about (10 * 9 joints / 0.001)^(1/4) = 17 rad/s,
    # 2.8 Hz. Chosen on real motion (README "Fusion"): on the choosing half (CMU 14_27, the procedural
    # capture) 1e-3 had the lowest mean joint error with planted feet <= 0.5 cm of skating; 1e-2, tuned
    # on the procedural motion alone, smoothed a real walk's steps away (2.0 cm against 1.2 cm)
    acceleration: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("rotation_data", "position_data", "foot_contact", "rotation_smoothness", "acceleration"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise UsageError(f"weight {name} must be finite and >= 0, not {value}")

    def to_json(self) -> dict:
        return {k: float(getattr(self, k)) for k in
                ("rotation_data", "position_data", "foot_contact", "rotation_smoothness", "acceleration")}


@dataclass(frozen=True)
class SolverSettings:
    """gn_iterations Gauss-Newton steps of at most cg_iterations conjugate-gradient steps each;
    windows of window_frames frames plus margin_frames on each side (cross-faded over 2 x margin),
    solved by ``workers`` processes at once (1: in this process)."""

    gn_iterations: int = 3
    cg_iterations: int = 10  # inexact Newton; with the banded preconditioner 3 x 10 is as good as 5 x 80 (benchmarks/fusion.py)
    cg_tolerance: float = 1e-4  # relative residual norm
    window_frames: int = 3000  # ~1 MB per array: the CG passes stay in cache
    margin_frames: int = 120
    workers: int | None = None  # processes solving windows side by side; None: one per CPU core


@dataclass(frozen=True)
class Problem:
    """Observations for the objective, T frames (module docstring).

    time: (T,) s, uniform step. offsets: (24, 3) skeleton offsets (body.skeleton.Skeleton.offsets).
    rotations: (T, 24, 3, 3) observed local rotations O; rotation_weight: (T, 24) >= 0.
    positions: (T, 24, 3) m position targets q (NaN where none); position_weight: (T, 24) >= 0.
    foot_targets: (T, 4, 3) m, FOOT_CONTACTS order (NaN where none); foot_weight: (T, 4) >= 0.
    init_rotations: (T, 24, 3, 3), init_trans: (T, 3): where the solver starts.
    """

    time: np.ndarray
    offsets: np.ndarray
    rotations: np.ndarray
    rotation_weight: np.ndarray
    positions: np.ndarray
    position_weight: np.ndarray
    foot_targets: np.ndarray
    foot_weight: np.ndarray
    init_rotations: np.ndarray
    init_trans: np.ndarray

    @property
    def frame_count(self) -> int:
        return int(self.time.shape[0])


@dataclass
class SolveStats:
    """What the solver did: costs by term before and after, iterations, windows."""

    windows: int = 0
    gn_steps: int = 0
    cg_steps: int = 0
    cost_before: dict = field(default_factory=dict)
    cost_after: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"windows": self.windows, "gauss_newton_steps": self.gn_steps, "cg_steps": self.cg_steps,
                "cost_before": self.cost_before, "cost_after": self.cost_after}


# ---- one window: the linearised problem -------------------------------------------------------------
class _Window:
    """The objective on frames [0, N) of a window, component-major, with frames ``fixed`` held."""

    def __init__(self, problem_cm: dict, weights: SmoothingWeights, dt: float, fixed: np.ndarray | None = None):
        self.p = problem_cm
        self.offsets = problem_cm["offsets"]
        self.n = problem_cm["rot_obs"].shape[-1]
        self.dt = dt
        self.w_rot = weights.rotation_data * problem_cm["rot_w"]  # (24, N)
        # position data and Eq. 2 act on the same joint positions: one weighted target per joint and frame
        w_pos = weights.position_data * problem_cm["pos_w"]  # (24, N)
        target = np.where(w_pos[:, None] > 0, problem_cm["pos"], 0.0) * w_pos[:, None]
        for k, j in enumerate(FOOT_JOINTS):
            wf = weights.foot_contact * problem_cm["foot_w"][k]
            target[j] += np.where(wf > 0, problem_cm["foot"][k], 0.0) * wf
            w_pos[j] = w_pos[j] + wf
        self.w_pos = w_pos
        self.target = target / np.where(w_pos > 0, w_pos, 1.0)[:, None]
        self.lam_rot = weights.rotation_smoothness / dt ** 2
        self.lam_acc = weights.acceleration / dt ** 4
        self.free = np.ones(self.n, bool) if fixed is None else ~fixed
        self.all_free = bool(self.free.all())
        self.local = problem_cm["rot_init"].copy()
        self.trans = problem_cm["trans_init"].copy()  # (3, N)
        self.relinearise()

    # state-dependent quantities
    def relinearise(self) -> None:
        self.glob, self.pos = fk_component_major(self.local, self.offsets, self.trans.T)
        self.rel_pos = self.pos - self.pos[0]
        self._cg = None  # float32 copies for the CG iterations, made on first use
        self.r_rot = so3_log(_tmatmul(self.p["rot_obs"], self.local))  # (24, 3, N)
        if self.n > 1:
            rel = _tmatmul(self.local[..., :-1], self.local[..., 1:])
            self.rel = rel
            self.r_smooth = so3_log(rel)  # (24, 3, N-1)
        else:
            self.rel = np.zeros((JOINT_COUNT, 3, 3, 0))
            self.r_smooth = np.zeros((JOINT_COUNT, 3, 0))
        self.r_pos = self.pos - self.target
        self.r_acc = self._d2(self.pos)

    def costs(self) -> dict:
        return {
            "rotation_data": float((self.w_rot * (self.r_rot ** 2).sum(1)).sum()),
            "position_data_and_contacts": float((self.w_pos * (self.r_pos ** 2).sum(1)).sum()),
            "rotation_smoothness": float(self.lam_rot * (self.r_smooth ** 2).sum()),
            "acceleration": float(self.lam_acc * (self.r_acc ** 2).sum()),
        }

    @staticmethod
    def _d2(x: np.ndarray) -> np.ndarray:
        return x[..., 2:] - 2.0 * x[..., 1:-1] + x[..., :-2]

    @staticmethod
    def _d2t(a: np.ndarray, n: int) -> np.ndarray:
        out = np.zeros(a.shape[:-1] + (n,))
        out[..., :-2] += a
        out[..., 1:-1] -= 2.0 * a
        out[..., 2:] += a
        return out

    # The unknowns of a step are world-frame rotation increments w_j = G_j d_j (d_j in the joint's local
    # frame) and the translation increment u: the position Jacobian needs no rotation then, and the
    # rotation data term is isotropic, so |d|^2 = |w|^2. The smoothness term's Hessian takes the parent's
    # one-frame rotation change as identity (a few degrees at 60 Hz); its gradient is exact, so the
    # approximation costs CG iterations, not accuracy.
    # Both products sum over the tree with one (24 x 24) incidence matrix instead of a walk down it:
    # dp_j = u + sum_{k above j} w_k x (p_j - p_k) = u + (sum_k w_k) x p_j - sum_k (w_k x p_k), positions
    # taken relative to the pelvis so that nothing large cancels. A handful of array operations per
    # product, whatever the tree depth: what keeps the online smoother's small windows fast.
    def _operands(self, dtype) -> dict:
        if dtype == np.float64:
            return {"rel": self.rel_pos, "w_pos": self.w_pos, "w_rot": self.w_rot}
        if self._cg is None:
            self._cg = {"rel": self.rel_pos.astype(dtype), "w_pos": self.w_pos.astype(dtype),
                        "w_rot": self.w_rot.astype(dtype)}
        return self._cg

    def jv(self, w: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Position increments (24, 3, N) from world rotation increments w (24, 3, N) and translation u (3, N)."""
        shape = w.shape
        anc, _ = _TREE[w.dtype]
        rel = self._operands(w.dtype)["rel"]
        above = (anc @ w.reshape(JOINT_COUNT, -1)).reshape(shape)
        # both cross products with rel in one call: half the array operations on a small window
        crossed = _cross(np.stack((w, above)), rel)
        dp = crossed[1]
        dp -= (anc @ crossed[0].reshape(JOINT_COUNT, -1)).reshape(shape)
        dp += u
        return dp

    def jtv(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The transpose: forces y (24, 3, N) on the joints -> (moments (24, 3, N), total force (3, N)):
        M_k = sum_{j below k} (p_j - p_k) x y_j."""
        shape = y.shape
        _, desc = _TREE[y.dtype]
        rel = self._operands(y.dtype)["rel"]
        below_force = (desc @ y.reshape(JOINT_COUNT, -1)).reshape(shape)
        crossed = _cross(np.stack((y, below_force)), rel)  # y x rel and F x rel: the signs flip below
        below_moment = (desc @ crossed[0].reshape(JOINT_COUNT, -1)).reshape(shape)
        below_moment *= -1.0
        below_moment += crossed[1]
        return below_moment, y.sum(0)

    def _position_hessian(self, dp: np.ndarray) -> np.ndarray:
        """(W_pos + lam_acc D2^T D2) dp: the pentadiagonal stencil (1, -4, 6, -4, 1) written out."""
        y = self._operands(dp.dtype)["w_pos"][:, None] * dp
        lam = self.lam_acc
        if self.n > 2 and lam > 0:
            a = dp[..., 2:] - 2.0 * dp[..., 1:-1]
            a += dp[..., :-2]
            a *= lam
            y[..., :-2] += a
            y[..., 1:-1] -= 2.0 * a
            y[..., 2:] += a
        return y

    def hessian_vector(self, w: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gw, gu = self.jtv(self._position_hessian(self.jv(w, u)))
        gw += self._operands(w.dtype)["w_rot"][:, None] * w
        if self.n > 1 and self.lam_rot > 0:
            diff = w[..., 1:] - w[..., :-1]
            diff *= self.lam_rot
            gw[..., 1:] += diff
            gw[..., :-1] -= diff
        if not self.all_free:
            gw *= self.free
            gu *= self.free
        return gw, gu

    def gradient(self) -> tuple[np.ndarray, np.ndarray]:
        """Half the gradient of the cost with respect to (w, u)."""
        y = self.w_pos[:, None] * self.r_pos
        if self.n > 2 and self.lam_acc > 0:
            y += self.lam_acc * self._d2t(self.r_acc, self.n)
        gw, gu = self.jtv(y)
        # the rotation terms are linear in the local increments d; w = G d turns their gradient by G
        gd = self.w_rot[:, None] * self.r_rot
        if self.n > 1 and self.lam_rot > 0:
            # log(exp(-d_t) R exp(d_t+1)) ~ r + d_t+1 - R^T d_t
            s = self.lam_rot * self.r_smooth
            gd[..., 1:] += s
            gd[..., :-1] -= _matvec(self.rel, s)
        gw += _matvec(self.glob, gd)
        return gw * self.free, gu * self.free

    def _levers(self, w: np.ndarray) -> np.ndarray:
        """(24, 3, 3, N): for each joint k, sum over the joints j below it of w_j r r^T, r = p_j - p_k,
        from subtree moments of w, w p and w p p^T (positions relative to the pelvis: nothing large to
        cancel). A rotation increment about k moves joint j by a x r, so w_j |a x r|^2 summed is
        a^T (trace(M) I - M) a: both preconditioners take their lever arms from here."""
        p = self.rel_pos
        n = self.n
        wp = w[:, None] * p  # (24, 3, N)
        s0 = _DESCENDANT_MATRIX @ w  # (24, N)
        s1 = (_DESCENDANT_MATRIX @ wp.reshape(JOINT_COUNT, -1)).reshape(JOINT_COUNT, 3, n)
        s2 = (_DESCENDANT_MATRIX @ (wp[:, :, None] * p[:, None]).reshape(JOINT_COUNT, -1)).reshape(JOINT_COUNT, 3, 3, n)
        ps1 = p[:, :, None] * s1[:, None]  # p_k s1^T
        return s2 - ps1 - np.swapaxes(ps1, 1, 2) + s0[:, None, None] * p[:, :, None] * p[:, None]

    def preconditioner(self, damping: float) -> tuple[np.ndarray, np.ndarray]:
        """Inverse 3x3 blocks of the Gauss-Newton matrix's diagonal, per joint and frame (world frame):
        for joint k, sum over the joints j below it of w_j (|r|^2 I - r r^T), r = p_j - p_k (``_levers``)."""
        w = self.w_pos + (6.0 * self.lam_acc if self.n > 2 else 0.0)  # D2^T D2 has 6 on its diagonal
        block = -self._levers(w)
        trace = -np.einsum("jaan->jn", block)
        iso = trace + self.w_rot + (2.0 * self.lam_rot if self.n > 1 else 0.0) + damping
        for a in range(3):
            block[:, a, a] += iso
        trans_diag = w.sum(0) + damping
        return _inv3_sym(block), 1.0 / trans_diag

    def banded_preconditioner(self, damping: float) -> np.ndarray:
        """Per joint and axis (and per translation axis), the scalar pentadiagonal system: that axis's
        diagonal of the position term, plus the smoothness terms' coupling along time (D2^T c D2 for the
        accelerations, D1^T D1 for the rotation speeds). Where the smoothing is strong, the frames are tied
        over many steps and a per-frame preconditioner leaves CG crawling along time; this one solves that
        coupling exactly and drops only the coupling between axes and joints. The 75 systems are stacked
        into one banded matrix (zero coupling where one ends and the next begins): one LAPACK call solves
        them all. Returns its lower Cholesky factor in LAPACK's banded storage, (3, 75 N)."""
        from scipy.linalg import cholesky_banded

        n = self.n
        systems = JOINT_COUNT * 3 + 3
        d = np.empty((systems, n))
        c = np.empty((systems, n))
        lam = np.full((systems, 1), self.lam_rot)
        for target, weight in ((d, self.w_pos), (c, np.ones((JOINT_COUNT, n)))):
            spread = np.einsum("jaan->jan", self._levers(weight))  # (24, 3, N): sum w (p_j - p_k)_b^2
            # the lever of a rotation about axis a: the spread along the two other axes
            target[:-3] = (spread.sum(1, keepdims=True) - spread).reshape(-1, n)
        d[:-3] += np.repeat(self.w_rot, 3, axis=0)
        c[:-3] *= self.lam_acc
        d[-3:] = self.w_pos.sum(0)
        c[-3:] = self.lam_acc * JOINT_COUNT
        lam[-3:] = 0.0
        d += damping
        ab = np.zeros((3, systems, n))
        cm = c[:, 1:-1]  # D2^T diag(c) D2, c taken at each second difference's centre frame
        ab[0] = d
        ab[0, :, :-2] += cm
        ab[0, :, 1:-1] += 4.0 * cm
        ab[0, :, 2:] += cm
        ab[1, :, :-2] -= 2.0 * cm
        ab[1, :, 1:-1] -= 2.0 * cm
        ab[2, :, :-2] += cm
        ab[0, :, :-1] += lam
        ab[0, :, 1:] += lam
        ab[1, :, :-1] -= lam
        # the last sub-diagonal entries of each system stay 0: they would tie it to the next one
        return cholesky_banded(ab.reshape(3, systems * n), lower=True, check_finite=False)

    def step(self, settings: SolverSettings, damping: float = 1e-6, line_search: bool = True) -> tuple[int, float]:
        """One Gauss-Newton step (PCG on the normal equations); returns (CG iterations, cost after;
        NaN without line_search, which takes the full step and leaves the state unlinearised)."""
        gw, gu = self.gradient()
        gw, gu = gw.astype(CG_DTYPE), gu.astype(CG_DTYPE)
        free = self.free
        if self.all_free and self.n >= BANDED_MIN_FRAMES:
            from scipy.linalg import cho_solve_banded

            factor = self.banded_preconditioner(damping)
            n = self.n

            def precondition(rw, ru):
                stacked = np.concatenate([rw.reshape(-1), ru.reshape(-1)]).astype(np.float64)
                z = cho_solve_banded((factor, True), stacked, check_finite=False).astype(CG_DTYPE)
                return z[:-3 * n].reshape(rw.shape), z[-3 * n:].reshape(ru.shape)
        else:
            pw, pu = self.preconditioner(damping)
            pw, pu = pw.astype(CG_DTYPE), pu.astype(CG_DTYPE)

            def precondition(rw, ru):
                if self.all_free:
                    return _matvec(pw, rw), pu * ru
                return _matvec(pw, rw) * free, pu * ru * free

        def dot(a, b, c, d):
            return float(np.vdot(a, b) + np.vdot(c, d))

        bw, bu = -gw, -gu
        xw, xu = np.zeros_like(bw), np.zeros_like(bu)
        rw, ru = bw.copy(), bu.copy()
        zw, zu = precondition(rw, ru)
        qw, qu = zw.copy(), zu.copy()
        rz = dot(rw, zw, ru, zu)
        b_norm = np.sqrt(dot(bw, bw, bu, bu))
        iterations = 0
        if b_norm > 0:
            for iterations in range(1, settings.cg_iterations + 1):
                hw, hu = self.hessian_vector(qw, qu)
                if damping:
                    hw += damping * qw
                    hu += damping * qu
                curvature = dot(qw, hw, qu, hu)
                if curvature <= 0:
                    break
                alpha = rz / curvature
                xw += alpha * qw
                xu += alpha * qu
                rw -= alpha * hw
                ru -= alpha * hu
                if np.sqrt(dot(rw, rw, ru, ru)) < settings.cg_tolerance * b_norm:
                    break
                zw, zu = precondition(rw, ru)
                rz_new = dot(rw, zw, ru, zu)
                beta = rz_new / rz
                rz = rz_new
                qw *= beta
                qw += zw
                qu *= beta
                qu += zu
        xd = _tmatvec(self.glob, xw.astype(np.float64))  # back to local increments
        xu = xu.astype(np.float64)
        if not line_search:
            self.local = _matmul(self.local, so3_exp(xd))
            self.trans = self.trans + xu
            return iterations, float("nan")
        before = sum(self.costs().values())
        old_local, old_trans = self.local, self.trans
        scale = 1.0
        for _ in range(6):  # backtracking: a Gauss-Newton step on a strongly curved pose may overshoot
            self.local = _matmul(old_local, so3_exp(scale * xd))
            self.trans = old_trans + scale * xu
            self.relinearise()
            after = sum(self.costs().values())
            if after <= before:
                return iterations, after
            scale *= 0.5
        self.local, self.trans = old_local, old_trans
        self.relinearise()
        return iterations, before


# ---- the online smoother's window, lean -----------------------------------------------------------------
# FixedLagSmoother's windows are a dozen frames: there a step costs numpy calls (a few microseconds each,
# whatever their size) more than arithmetic, and _Window makes many hundreds of them. _LagWindow takes the
# same Gauss-Newton step (same objective, same linearisation, same block-Jacobi PCG and iterations;
# tests/test_solve.py compares the two to rounding) in about half the time (benchmarks/fusion.py, online):
# - arrays are component-first (component, frame, joint): the 3x3 kernels run over frames and joints as one
#   batch axis, and a run of frames of the stream's buffers is a view;
# - only the two newest held frames enter: the older ones' terms are constant (their increments are held
#   at zero, the acceleration term reaches two frames back and the rotation smoothness one);
# - the rotation and translation unknowns are one (3, n, 25) array (column 24: the translation), so each
#   CG update is one call, and the block-Jacobi preconditioner is one (3, 3, n, 25) batch of blocks,
#   zero on held frames;
# - the sums over the tree are matrix products that carry the own-joint terms and the translation along,
#   the cross products with the lever arms one batched product with their cross matrices;
# - the smoothness terms' coupling along time is a product with their (n x n) Hessians;
# - forward kinematics runs level by level of the tree (SMPL numbers its joints level by level: eight
#   levels, not 23 joints), all positions one product of the global rotations with the offsets;
# - everything is float64: at this size float32 saves nothing and its conversions cost calls (the online
#   results differ from _Window's float32 CG by its rounding: ~1e-6 on short takes).
HELD_FRAMES_THAT_MATTER = 2  # the acceleration term reaches two frames back; the rotation smoothness, one


_LEVELS = tree_levels(PARENTS)
# The lever arms' cross products act on 49 columns: 24 joints' sums from the tree, 24 joints' own, and one
# passed through unchanged (its "cross matrix" the identity): the translation in jv, the total force in jtv.
# jv: e = x @ _JV_SPREAD is [sum of the increments above j | j's own | u]; dp = (e x rel) @ _JV_GATHER
_JV_SPREAD = np.zeros((JOINT_COUNT + 1, 2 * JOINT_COUNT + 1))
_JV_SPREAD[:JOINT_COUNT, :JOINT_COUNT] = _ANCESTOR_MATRIX.T
_JV_SPREAD[:JOINT_COUNT, JOINT_COUNT:2 * JOINT_COUNT] = np.eye(JOINT_COUNT)
_JV_SPREAD[JOINT_COUNT, 2 * JOINT_COUNT] = 1.0
_JV_GATHER = np.vstack((np.eye(JOINT_COUNT), -_ANCESTOR_MATRIX.T, np.ones((1, JOINT_COUNT))))
# jtv: e = y @ _JT_SPREAD is [force below k | k's own | total]; (moments | total force) = (e x rel) @ _JT_GATHER
_JT_SPREAD = np.hstack((_DESCENDANT_MATRIX.T, np.eye(JOINT_COUNT), np.ones((JOINT_COUNT, 1))))
_JT_GATHER = np.zeros((2 * JOINT_COUNT + 1, JOINT_COUNT + 1))
_JT_GATHER[:JOINT_COUNT, :JOINT_COUNT] = np.eye(JOINT_COUNT)
_JT_GATHER[JOINT_COUNT:2 * JOINT_COUNT, :JOINT_COUNT] = -_DESCENDANT_MATRIX.T
_JT_GATHER[2 * JOINT_COUNT, JOINT_COUNT] = 1.0
# the preconditioner's lever sums over (joint j, ancestor k) pairs, as products: r_jk = rel @ _PAIR_DIFF,
# w_j = w @ _PAIR_FROM_J, and the sum onto k @ _PAIR_ONTO_K (products beat fancy indexing on these sizes)
_PAIR_COUNT = len(_PAIR_K)
_PAIR_DIFF = np.zeros((JOINT_COUNT, _PAIR_COUNT))
_PAIR_DIFF[_PAIR_J, np.arange(_PAIR_COUNT)] += 1.0
_PAIR_DIFF[_PAIR_K, np.arange(_PAIR_COUNT)] -= 1.0
_PAIR_FROM_J = np.zeros((JOINT_COUNT, _PAIR_COUNT))
_PAIR_FROM_J[_PAIR_J, np.arange(_PAIR_COUNT)] = 1.0
_PAIR_ONTO_K = np.zeros((_PAIR_COUNT, JOINT_COUNT))
_PAIR_ONTO_K[np.arange(_PAIR_COUNT), _PAIR_K] = 1.0
_FOOT_ONTO_JOINTS = np.zeros((len(FOOT_JOINTS), JOINT_COUNT))  # (4, 24): each contact's weight onto its joint
_FOOT_ONTO_JOINTS[np.arange(len(FOOT_JOINTS)), FOOT_JOINTS] = 1.0
_LEVI_CIVITA = np.zeros((3, 3, 3))  # (a x r)_i = eps_ijk a_j r_k: X_ij = eps_ijk r_k
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _LEVI_CIVITA[_i, _j, _k], _LEVI_CIVITA[_i, _k, _j] = 1.0, -1.0
_LEVI_CIVITA = _LEVI_CIVITA.reshape(9, 3)
_NEXT, _AFTER = np.array([1, 2, 0]), np.array([2, 0, 1])
# beyond this trace a rotation is within 1e-3 rad of a half turn: so3_log's symmetric-part branch takes it
_NEAR_HALF_TURN_TRACE = 1.0 + 2.0 * np.cos(np.pi - 1e-3)


def _offsets_by_ancestor(offsets: np.ndarray) -> np.ndarray:
    """(72, 24) C with p_j = trans + offset_0 + sum_q G_q C[(k, q), j]_k: the offset of the child of q on
    the way to j, for every strict ancestor q of j, so that all positions are one product with the global
    rotations (3 n, (k, q)) instead of a walk down the tree."""
    c = np.zeros((3, JOINT_COUNT, JOINT_COUNT))
    for j in range(1, JOINT_COUNT):
        child = j
        while PARENTS[child] >= 0:
            c[:, PARENTS[child], j] = offsets[child]
            child = PARENTS[child]
    return c.reshape(3 * JOINT_COUNT, JOINT_COUNT)


def _log_small(r: np.ndarray) -> np.ndarray:
    """so3_log of (3, 3, B) rotations in fewer calls: the angle as atan2(|2 sin t axis|, 2 cos t) from the
    antisymmetric part and the trace (no small-angle branch: the ratio t / |2 sin t axis| tends to 1/2);
    within 1e-3 rad of a half turn, so3_log itself."""
    d = r[_AFTER, _NEXT] - r[_NEXT, _AFTER]  # (r21 - r12, r02 - r20, r10 - r01) = 2 sin(t) axis
    trace = np.einsum("iib->b", r)
    if (trace < _NEAR_HALF_TURN_TRACE).any():
        return so3_log(r)
    norm = np.sqrt(np.einsum("ib,ib->b", d, d))
    angle = np.arctan2(norm, trace - 1.0)
    d *= np.divide(angle, norm, out=np.full_like(norm, 0.5), where=norm > 0)
    return d


_EYE3 = np.eye(3)[:, :, None, None]
_ADJ = (np.ix_(_NEXT, _NEXT), np.ix_(_AFTER, _AFTER), np.ix_(_NEXT, _AFTER))


def _inv3_sym_small(a: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Inverse of symmetric positive-definite (3, 3, ...) blocks into ``out``: the adjugate's entries as 2x2
    minors taken by index (three gathers: a symmetric block's fourth is the third's transpose), over the
    determinant."""
    np.multiply(a[_ADJ[0]], a[_ADJ[1]], out=out)
    crossed = a[_ADJ[2]]
    out -= crossed * crossed.swapaxes(0, 1)
    out /= np.einsum("i...,i...->...", a[0], out[0])
    return out


def _mv(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """m (3, 3, F, J) @ v (3, F, J)."""
    return np.einsum("ikfj,kfj->ifj", m, v)


def _tmv(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """m (3, 3, F, J)^T @ v (3, F, J)."""
    return np.einsum("kifj,kfj->ifj", m, v)


@dataclass(frozen=True)
class _LagLinearisation:
    """The state-dependent quantities of a _LagWindow step (_Window.relinearise), (component, frame, joint).

    glob: (3, 3, n, 24) global rotations;
    position, rel: (3, n, 24) joint positions, and relative to the pelvis; crossing: (3, 3, n, 49) the
    matrices of a -> a x rel (_LagWindow._crossing); r_rot (3, n, 24) and
    r_smooth (3, n - 1, 24) the rotation residuals; relative (3, 3, n - 1, 24): L_t^T L_t+1."""

    glob: np.ndarray
    position: np.ndarray
    rel: np.ndarray
    crossing: np.ndarray
    r_rot: np.ndarray
    r_smooth: np.ndarray
    relative: np.ndarray


class _LagWindow:
    """The Gauss-Newton step of _Window on the online smoother's short windows, in fewer numpy calls
    (section comment). Arrays (component, frame, joint); step() moves the free frames in place."""

    def __init__(self, offsets: np.ndarray, weights: SmoothingWeights, dt: float, settings: SolverSettings):
        self.offsets = offsets
        self.weights = weights
        self.lam_rot = weights.rotation_smoothness / dt ** 2
        self.lam_acc = weights.acceleration / dt ** 4
        self.settings = settings
        self._coupling: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._offset_sums = _offsets_by_ancestor(offsets)
        self._pass_through: dict[int, np.ndarray] = {}

    def _time_coupling(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(lam_acc D2^T D2, lam_rot D1^T D1) over n frames: the smoothness terms' Hessians along time."""
        if n not in self._coupling:
            d2 = np.zeros((max(n - 2, 0), n))
            for i in range(n - 2):
                d2[i, i:i + 3] = (1.0, -2.0, 1.0)
            d1 = np.zeros((max(n - 1, 0), n))
            for i in range(n - 1):
                d1[i, i:i + 2] = (-1.0, 1.0)
            self._coupling[n] = (self.lam_acc * (d2.T @ d2), self.lam_rot * (d1.T @ d1))
        return self._coupling[n]

    def step(self, local: np.ndarray, trans: np.ndarray, obs: np.ndarray, rot_w: np.ndarray, pos: np.ndarray,
             pos_w: np.ndarray, foot: np.ndarray, foot_w: np.ndarray, held: int, damping: float = 1e-6) -> int:
        """One step on n frames, the first ``held`` held: local (3, 3, n, 24) and trans (3, n) are updated in
        place. obs (3, 3, n, 24), rot_w (n, 24), pos (3, n, 24) (0 where none), pos_w (n, 24), foot (3, n, 4),
        foot_w (n, 4) as _Window's problem_cm. Returns the CG iterations."""
        n = local.shape[2]
        acc, rot = self._time_coupling(n)
        w_rot, w_pos, weighted = self._weights(rot_w, pos, pos_w, foot, foot_w)
        lin = self._linearise(local, trans, obs)
        g = self._gradient(lin, w_rot, w_pos, weighted, acc, held)
        precondition = self._preconditioner(w_pos, w_rot, lin.rel, n, held, damping)
        diagonal = np.concatenate((w_rot + damping, np.full((n, 1), damping)), 1)  # rotation data + damping

        def hessian_vector(q: np.ndarray) -> np.ndarray:
            dp = self._jv(q, lin.crossing)
            y = w_pos * dp
            y += np.matmul(acc, dp)
            h = self._jtv(y, lin.crossing)
            h += diagonal * q
            h[..., :JOINT_COUNT] += np.matmul(rot, q[..., :JOINT_COUNT])
            h[:, :held] = 0.0
            return h

        x, iterations = self._pcg(g, hessian_vector, precondition)
        free = slice(held, n)
        increment = _tmv(lin.glob[:, :, free], x[:, free, :JOINT_COUNT])  # back to local increments
        turned = so3_exp(increment.reshape(3, -1)).reshape(3, 3, n - held, JOINT_COUNT)
        local[:, :, free] = np.einsum("ikfj,klfj->ilfj", local[:, :, free], turned)
        trans[:, free] += x[:, free, JOINT_COUNT]
        return iterations

    def _weights(self, rot_w: np.ndarray, pos: np.ndarray, pos_w: np.ndarray, foot: np.ndarray,
                 foot_w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(w_rot (n, 24), w_pos (n, 24), weighted target (3, n, 24)) as _Window.__init__: the position data
        and the Eq. 2 targets act on the same joint positions, one weight and one weighted sum of targets
        per joint and frame (the buffers hold 0 where there is no target, so no mask is needed)."""
        weights = self.weights
        w_rot = weights.rotation_data * rot_w
        w_foot = weights.foot_contact * foot_w
        w_pos = weights.position_data * pos_w
        weighted = w_pos * pos
        w_pos += w_foot @ _FOOT_ONTO_JOINTS
        weighted += (w_foot * foot) @ _FOOT_ONTO_JOINTS
        return w_rot, w_pos, weighted

    def _crossing(self, rel: np.ndarray) -> np.ndarray:
        """(3, 3, n, 49) matrices X with X a = a x r: r the lever arms rel (3, n, 24) twice over, then the
        identity (the pass-through column of _JV_SPREAD and _JT_SPREAD)."""
        n = rel.shape[1]
        if n not in self._pass_through:
            identity = np.zeros((3, 3, n, 2 * JOINT_COUNT + 1))
            identity.reshape(9, n, -1)[::4, :, -1] = 1.0
            self._pass_through[n] = identity
        arms = np.concatenate((rel, rel, np.zeros((3, n, 1))), -1)
        x = (_LEVI_CIVITA @ arms.reshape(3, -1)).reshape(3, 3, n, -1)
        x += self._pass_through[n]
        return x

    def _linearise(self, local: np.ndarray, trans: np.ndarray, obs: np.ndarray) -> _LagLinearisation:
        """Forward kinematics level by level of the tree (matrix-last: numpy's matmul is quickest on a level's
        few dozen 3x3 products) and the positions in one product with the offsets; the lever arms' cross
        matrices; the rotation residuals O^T L (data) and L_t^T L_t+1 (smoothness) in one product and log."""
        n = local.shape[2]
        by_joint = np.ascontiguousarray(local.transpose(3, 2, 0, 1))  # (24, n, 3, 3): a level is a slice
        glob = np.empty_like(by_joint)
        glob[0] = by_joint[0]
        for joints, parents in _LEVELS:
            np.matmul(glob[parents], by_joint[joints], out=glob[joints])
        position = (np.ascontiguousarray(glob.transpose(2, 1, 3, 0)).reshape(3 * n, -1) @ self._offset_sums)
        position = position.reshape(3, n, JOINT_COUNT)
        position += (trans + self.offsets[0][:, None])[..., None]
        rel = position - position[..., :1]
        pairs = np.einsum("kifj,klfj->ilfj", np.concatenate((obs, local[:, :, :-1]), 2),
                          np.concatenate((local, local[:, :, 1:]), 2))
        logs = _log_small(pairs.reshape(3, 3, -1)).reshape(3, 2 * n - 1, JOINT_COUNT)
        return _LagLinearisation(np.ascontiguousarray(glob.transpose(2, 3, 1, 0)), position, rel, self._crossing(rel),
                                 logs[:, :n], logs[:, n:], pairs[:, :, n:])

    def _gradient(self, lin: _LagLinearisation, w_rot: np.ndarray, w_pos: np.ndarray, weighted: np.ndarray,
                  acc: np.ndarray, held: int) -> np.ndarray:
        """Half the gradient (3, n, 25), zero on held frames: _Window.gradient."""
        y = w_pos * lin.position
        y -= weighted  # w_pos (p - target)
        y += np.matmul(acc, lin.position)  # lam_acc D2^T r_acc, r_acc = D2 p
        g = self._jtv(y, lin.crossing)
        gd = w_rot * lin.r_rot
        s = self.lam_rot * lin.r_smooth
        gd[:, 1:] += s
        gd[:, :-1] -= _mv(lin.relative, s)
        g[..., :JOINT_COUNT] += _mv(lin.glob, gd)  # to the world frame
        g[:, :held] = 0.0
        return g

    def _pcg(self, g: np.ndarray, hessian_vector, precondition: np.ndarray) -> tuple[np.ndarray, int]:
        """_Window.step's preconditioned conjugate gradients on H x = -g, the same iterations."""
        settings = self.settings
        r = -g
        x = np.zeros_like(r)
        z = _mv(precondition, r)
        q = z.copy()
        rz = float(np.vdot(r, z))
        b_norm = np.sqrt(float(np.vdot(r, r)))
        iterations = 0
        if b_norm > 0:
            for iterations in range(1, settings.cg_iterations + 1):
                h = hessian_vector(q)
                curvature = float(np.vdot(q, h))
                if curvature <= 0:
                    break
                alpha = rz / curvature
                x += alpha * q
                r -= alpha * h
                if iterations == settings.cg_iterations or np.sqrt(float(np.vdot(r, r))) < settings.cg_tolerance * b_norm:
                    break
                z = _mv(precondition, r)
                rz_new = float(np.vdot(r, z))
                q *= rz_new / rz
                q += z
                rz = rz_new
        return x, iterations

    @staticmethod
    def _jv(x: np.ndarray, crossing: np.ndarray) -> np.ndarray:
        """_Window.jv: position increments (3, n, 24) from x (3, n, 25) (world rotation increments | translation)."""
        return _mv(crossing, x @ _JV_SPREAD) @ _JV_GATHER

    @staticmethod
    def _jtv(y: np.ndarray, crossing: np.ndarray) -> np.ndarray:
        """_Window.jtv: forces y (3, n, 24) -> (3, n, 25): the moments about each joint | the total force."""
        return _mv(crossing, y @ _JT_SPREAD) @ _JT_GATHER

    def _preconditioner(self, w_pos: np.ndarray, w_rot: np.ndarray, rel: np.ndarray, n: int, held: int,
                        damping: float) -> np.ndarray:
        """_Window.preconditioner's inverse 3x3 blocks, the translation's as a block too, zero on held
        frames: (3, 3, n, 25). The lever sums (_Window._levers) over the (joint, ancestor) pairs directly."""
        w = w_pos + (6.0 * self.lam_acc if n > 2 else 0.0)
        arms = rel @ _PAIR_DIFF  # (3, n, P): p_j - p_k
        weighted = (w @ _PAIR_FROM_J) * arms
        levers = ((weighted[:, None] * arms[None]).reshape(-1, _PAIR_COUNT) @ _PAIR_ONTO_K).reshape(3, 3, n, JOINT_COUNT)
        iso = np.einsum("iifj->fj", levers)  # sum w |r|^2
        iso += w_rot
        iso += (2.0 * self.lam_rot if n > 1 else 0.0) + damping
        block = np.multiply(_EYE3, iso)
        block -= levers
        out = np.empty((3, 3, n, JOINT_COUNT + 1))
        _inv3_sym_small(block, out[..., :JOINT_COUNT])
        np.multiply(_EYE3[..., 0], 1.0 / (w.sum(1) + damping), out=out[..., JOINT_COUNT])
        out[:, :, :held] = 0.0
        return out


# ---- layout conversions -----------------------------------------------------------------------------
def _to_cm(problem: Problem, start: int, stop: int) -> dict:
    sl = slice(start, stop)
    rot = np.ascontiguousarray(problem.rotations[sl].transpose(1, 2, 3, 0))
    init = np.ascontiguousarray(problem.init_rotations[sl].transpose(1, 2, 3, 0))
    return {
        "offsets": np.asarray(problem.offsets, np.float64),
        "rot_obs": rot,
        "rot_w": np.ascontiguousarray(problem.rotation_weight[sl].T),
        "pos": np.ascontiguousarray(np.nan_to_num(problem.positions[sl]).transpose(1, 2, 0)),
        "pos_w": np.ascontiguousarray(np.where(np.isfinite(problem.positions[sl]).all(-1),
                                               problem.position_weight[sl], 0.0).T),
        "foot": np.ascontiguousarray(np.nan_to_num(problem.foot_targets[sl]).transpose(1, 2, 0)),
        "foot_w": np.ascontiguousarray(np.where(np.isfinite(problem.foot_targets[sl]).all(-1),
                                                problem.foot_weight[sl], 0.0).T),
        "rot_init": init,
        "trans_init": np.ascontiguousarray(problem.init_trans[sl].T),
    }


def validate_problem(problem: Problem) -> float:
    """Shapes and values; returns the frame step dt."""
    t = problem.frame_count
    shapes = {
        "rotations": (t, JOINT_COUNT, 3, 3), "rotation_weight": (t, JOINT_COUNT),
        "positions": (t, JOINT_COUNT, 3), "position_weight": (t, JOINT_COUNT),
        "foot_targets": (t, len(FOOT_CONTACTS), 3), "foot_weight": (t, len(FOOT_CONTACTS)),
        "init_rotations": (t, JOINT_COUNT, 3, 3), "init_trans": (t, 3), "offsets": (JOINT_COUNT, 3),
    }
    for name, shape in shapes.items():
        value = np.asarray(getattr(problem, name))
        if value.shape != shape:
            raise UsageError(f"Problem.{name} must be {shape}, not {value.shape}")
    for name in ("rotations", "rotation_weight", "position_weight", "foot_weight", "init_rotations", "init_trans"):
        if not np.all(np.isfinite(getattr(problem, name))):
            raise UsageError(f"Problem.{name} holds NaN or infinity")
    for name in ("rotation_weight", "position_weight", "foot_weight"):
        if np.any(np.asarray(getattr(problem, name)) < 0):
            raise UsageError(f"Problem.{name} must be >= 0")
    if t < 2:
        raise UsageError("smoothing needs at least 2 frames")
    steps = np.diff(problem.time)
    if not np.all(steps > 0):
        raise UsageError("Problem.time must increase")
    dt = float(np.median(steps))
    if np.max(np.abs(steps - dt)) > 0.01 * dt:
        raise UsageError("Problem.time must be uniform (resample first)")
    return dt


def _windows(t: int, settings: SolverSettings) -> list[tuple[int, int]]:
    """Cores [a, b) of length window_frames covering [0, t)."""
    size = max(int(settings.window_frames), 2 * int(settings.margin_frames) + 2)
    return [(a, min(a + size, t)) for a in range(0, t, size)]


def _solve_window(job: tuple) -> tuple:
    """One window's Gauss-Newton steps (a process pool's task): (local, trans, costs before, after, GN, CG)."""
    problem_cm, weights, dt, settings = job
    window = _Window(problem_cm, weights, dt)
    before = window.costs()
    cg = 0
    for _ in range(settings.gn_iterations):
        iterations, _ = window.step(settings)
        cg += iterations
    return window.local, window.trans, before, window.costs(), settings.gn_iterations, cg


_FORKED: dict = {}  # the problem the forked workers solve spans of (set only while a pool runs)


def _solve_span(lo: int, hi: int) -> tuple:
    from threadpoolctl import threadpool_limits

    problem, weights, dt, settings = _FORKED["job"]
    with threadpool_limits(1, user_api="blas"):
        return _solve_window((_to_cm(problem, lo, hi), weights, dt, settings))


def _ordered(pool, spans: list, workers: int):
    """The spans' solutions in order, at most 2 x workers in flight: memory stays bounded."""
    from collections import deque

    pending: deque = deque()
    todo = iter(spans)
    for _, _, lo, hi in todo:
        pending.append(pool.submit(_solve_span, lo, hi))
        if len(pending) >= 2 * workers:
            break
    while pending:
        result = pending.popleft().result()
        for _, _, lo, hi in todo:
            pending.append(pool.submit(_solve_span, lo, hi))
            break
        yield result


def _worker_count(settings: SolverSettings, windows: int) -> int:
    import multiprocessing
    import os

    if "fork" not in multiprocessing.get_all_start_methods():
        return 1  # the pool relies on fork (module comment at _FORKED)
    wanted = settings.workers if settings.workers is not None else (os.cpu_count() or 1)
    return max(1, min(int(wanted), windows, MAX_WORKERS))


def solve_offline(problem: Problem, weights: SmoothingWeights = SmoothingWeights(),
                  settings: SolverSettings = SolverSettings(),
                  progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray, SolveStats]:
    """Minimise the objective over the whole sequence. Returns (local rotations (T, 24, 3, 3), trans (T, 3), stats).

    progress(frames_done) is called after each window."""
    from threadpoolctl import threadpool_limits

    dt = validate_problem(problem)
    # the smoother's products are (24 x 24) by (24 x 3N): a BLAS thread pool only adds hand-offs, and
    # beside the worker processes it oversubscribes the cores (measured: 2 workers ran slower than 1)
    with threadpool_limits(1, user_api="blas"):
        return _solve_offline(problem, weights, settings, progress, dt)


def _solve_offline(problem: Problem, weights: SmoothingWeights, settings: SolverSettings,
                   progress: Callable[[int], None] | None, dt: float) -> tuple[np.ndarray, np.ndarray, SolveStats]:
    t = problem.frame_count
    margin = int(settings.margin_frames)
    cores = _windows(t, settings)
    out_rot = np.empty((t, JOINT_COUNT, 3, 3))
    out_trans = np.empty((t, 3))
    stats = SolveStats(windows=len(cores))
    before_total: dict = {}
    after_total: dict = {}
    previous = None  # (start, local, trans) of the previous window's solution, for the cross-fade

    def stitch(a: int, b: int, lo: int, hi: int, local: np.ndarray, trans: np.ndarray) -> None:
        """Keep a window's solution from where the previous one's stops, cross-faded over the overlap."""
        nonlocal previous
        keep_lo = a if previous is None else a - margin  # the previous window reaches to a + margin
        keep = slice(keep_lo - lo, hi - lo)
        out_rot[keep_lo:hi] = local[..., keep].transpose(3, 0, 1, 2)
        out_trans[keep_lo:hi] = trans[:, keep].T
        if previous is not None and margin > 0:
            p_lo, p_local, p_trans = previous
            fade = slice(a - margin, min(a + margin, hi))
            n_fade = fade.stop - fade.start
            if n_fade > 0:
                alpha = (np.arange(n_fade) + 0.5) / n_fade  # 0 -> this window's weight 1
                mine = local[..., fade.start - lo:fade.stop - lo]
                theirs = p_local[..., fade.start - p_lo:fade.stop - p_lo]
                blend = _matmul(theirs, so3_exp(alpha * so3_log(_tmatmul(theirs, mine))))
                out_rot[fade] = blend.transpose(3, 0, 1, 2)
                mine_t = trans[:, fade.start - lo:fade.stop - lo]
                theirs_t = p_trans[:, fade.start - p_lo:fade.stop - p_lo]
                out_trans[fade] = (theirs_t * (1 - alpha) + mine_t * alpha).T
        previous = (lo, local, trans)

    spans = [(a, b, max(0, a - margin), min(t, b + margin)) for a, b in cores]
    workers = _worker_count(settings, len(spans))
    pool = None
    if workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # fork: the children see the problem in the parent's memory (nothing pickled on the way in) and
        # start in milliseconds; each takes a span of frames and sends back its solution
        _FORKED["job"] = (problem, weights, dt, settings)
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"))
        results = _ordered(pool, spans, workers)
    else:
        results = (_solve_window((_to_cm(problem, lo, hi), weights, dt, settings)) for _, _, lo, hi in spans)
    try:
        for (a, b, lo, hi), (local, trans, costs_before, costs_after, gn, cg) in zip(spans, results):
            for key, value in costs_before.items():
                before_total[key] = before_total.get(key, 0.0) + value
            for key, value in costs_after.items():
                after_total[key] = after_total.get(key, 0.0) + value
            stats.gn_steps += gn
            stats.cg_steps += cg
            stitch(a, b, lo, hi, local, trans)
            if progress is not None:
                progress(b - a)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
            _FORKED.clear()
    # Costs summed over windows count the overlaps twice; they compare before with after, nothing more.
    stats.cost_before = before_total
    stats.cost_after = after_total
    return out_rot, out_trans, stats


# ---- Eq. 2 targets ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ContactTargetStats:
    runs: int
    runs_used: int
    runs_rejected_spread: int  # a planted foot that "moves" this much is a wrong flag, not a slide to remove
    runs_rejected_length: int  # a flag that never changes says nothing
    frames_targeted: int
    runs_rejected_speed: int = 0  # the foot travelled faster than a planted one can: a wrong flag
    dropouts_bridged: int = 0  # short flag dropouts of a still foot, joined into the plant around them
    edge_frames_added: int = 0  # frames of a still foot just before a flag came on or after it went off
    runs_without_placement: int = 0  # runs that kept the feet's own mean: no placement on any of their frames

    def to_json(self) -> dict:
        return dict(self.__dict__)


def bridge_flag_dropouts(flags: np.ndarray, points: np.ndarray, time: np.ndarray, *,
                         max_gap_s: float = MAX_FLAG_DROPOUT_S,
                         still_speed_m_s: float = STILL_FOOT_SPEED_M_S) -> tuple[np.ndarray, int]:
    """One foot point's flags (T,) with each dropout of at most max_gap_s between two contact runs set
    on, where the point (T, 3) stays still across it: no frame from the last planted one before to the
    first after moves faster than still_speed_m_s (run_speeds over that span). Returns (flags, dropouts
    bridged). A foot that lifts and comes down again, however quickly, moves faster than that and keeps
    its two runs."""
    from fusion.metrics import contact_runs

    out = np.array(flags, bool)
    time = np.asarray(time, np.float64)
    bridged = 0
    runs = contact_runs(out)
    for (_, stop), (start, _) in zip(runs[:-1], runs[1:]):
        if time[start] - time[stop - 1] > max_gap_s + 1e-9:
            continue
        if np.all(run_speeds(points[stop - 1:start + 1], time[stop - 1:start + 1]) <= still_speed_m_s):
            out[stop:start] = True
            bridged += 1
    return out, bridged


def extend_flag_edges(flags: np.ndarray, points: np.ndarray, time: np.ndarray, *,
                      max_s: float = MAX_FLAG_DROPOUT_S, still_speed_m_s: float = STILL_FOOT_SPEED_M_S,
                      max_move_m: float = 0.01) -> tuple[np.ndarray, int]:
    """One foot point's flags (T,) with each contact run grown by up to max_s at either end over the frames
    where the point (T, 3) is already (or still) planted: slower than still_speed_m_s (run_speeds over the
    take) and within max_move_m of the run's first (last) point. A flag that comes on late or goes off
    early leaves the planted foot free on those frames, and it lands or leaves a centimetre off its
    target. Returns (flags, frames added); a run never grows into its neighbour."""
    from fusion.metrics import contact_runs

    out = np.array(flags, bool)
    time = np.asarray(time, np.float64)
    if out.size < 2:
        return out, 0
    speed = run_speeds(points, time)
    still = speed <= still_speed_m_s
    added = 0
    for a, b in contact_runs(out):
        i = a - 1
        while i >= 0 and not out[i] and still[i] and time[a] - time[i] <= max_s + 1e-9 \
                and np.linalg.norm(points[i] - points[a]) <= max_move_m:
            if i > 0 and out[i - 1]:
                break  # the previous run (grown already) ends there: the runs stay two
            out[i] = True
            added += 1
            i -= 1
        i = b
        while i < out.size and not out[i] and still[i] and time[i] - time[b - 1] <= max_s + 1e-9 \
                and np.linalg.norm(points[i] - points[b - 1]) <= max_move_m:
            if i + 1 < out.size and out[i + 1]:
                break  # the next run begins: the dropout rule joins them, or not
            out[i] = True
            added += 1
            i += 1
    return out, added


def contact_targets(feet: np.ndarray, contacts: np.ndarray, time: np.ndarray, *, max_spread_m: float = 0.15,
                    max_speed_m_s: float = MAX_CONTACT_SPEED_M_S,
                    max_run_fraction: float | None = None,
                    max_dropout_s: float = MAX_FLAG_DROPOUT_S,
                    max_edge_s: float = MAX_FLAG_DROPOUT_S,
                    placement: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, ContactTargetStats]:
    """Eq. 2's targets: each contact run's mean foot-joint position. feet (T, 4, 3) m, contacts (T, 4) bool.

    Returns targets (T, 4, 3) (NaN off contact), mask (T, 4), stats. Flag dropouts of a still foot of at
    most max_dropout_s are joined into the run around them first (bridge_flag_dropouts; 0 joins none).
    A run whose points spread more than max_spread_m from their mean, or that move faster than
    max_speed_m_s (run_speeds) on most of its frames, is a flag that stayed on while the foot moved: it is
    not used, it is counted instead. The speed catches the
    short wrong flags that the spread lets through: a foot lifting into a step travels 5-10 cm in a
    tenth of a second, no more than a planted heel rolls over a whole stance, and pinning it to its mean
    drags the whole body after it (centimetres on every joint while the flag lasts). A run over the whole
    take is a person standing still and is used; max_run_fraction, when given, refuses runs longer than
    that fraction of the sequence (counted as runs_rejected_length).

    placement (T, 3), NaN where unknown: where the body's placement is known better than the feet's own
    (fusion.fuse: the Kinect torso against the inertial one), each target is moved by the median of it over
    the run (robust to a few bad frames); a run without any placement keeps the feet's own mean, counted in
    runs_without_placement."""
    from fusion.metrics import contact_runs

    feet = np.asarray(feet, np.float64)
    contacts = np.asarray(contacts, bool)
    t = feet.shape[0]
    targets = np.full(feet.shape, np.nan)
    mask = np.zeros(contacts.shape, bool)
    time = np.asarray(time, np.float64)
    runs = used = spread = length = fast = bridged = edge_frames = unplaced = 0
    if placement is not None:
        placement = np.asarray(placement, np.float64)
    for k in range(contacts.shape[1]):
        flags = contacts[:, k]
        if max_dropout_s > 0:
            flags, joined = bridge_flag_dropouts(flags, feet[:, k], time, max_gap_s=max_dropout_s)
            bridged += joined
        if max_edge_s > 0:
            flags, grown = extend_flag_edges(flags, feet[:, k], time, max_s=max_edge_s)
            edge_frames += grown
        for a, b in contact_runs(flags):
            runs += 1
            pts = feet[a:b, k]
            if max_run_fraction is not None and (b - a) > max_run_fraction * t and t > 10:
                length += 1
                continue
            mean = pts.mean(0)
            if np.max(np.linalg.norm(pts - mean, axis=1)) > max_spread_m:
                spread += 1
                continue
            if np.mean(run_speeds(pts, time[a:b]) > max_speed_m_s) > 0.5:
                fast += 1
                continue
            used += 1
            if placement is not None:
                known = placement[a:b][np.isfinite(placement[a:b]).all(-1)]
                if known.shape[0]:
                    mean = mean + np.median(known, axis=0)
                else:
                    unplaced += 1
            targets[a:b, k] = mean
            mask[a:b, k] = True
    return targets, mask, ContactTargetStats(runs, used, spread, length, int(mask.sum()), fast, bridged, edge_frames,
                                             unplaced)


def speed_window_frames(dt: float) -> int:
    """Frames (>= 2) across which a foot point's speed is measured: the contact detector's speed window
    (body.contacts.ContactSettings.speed_window_s). Over neighbouring frames, millimetres of estimate noise
    would already read as tenths of a metre per second."""
    return 2 * max(1, round(ContactSettings().speed_window_s / (2.0 * dt)))


def run_speeds(points: np.ndarray, time: np.ndarray) -> np.ndarray:
    """(F,) m/s: the speed of a contact run's point (F, 3) at each of its frames, its displacement across
    speed_window_frames centred there and clipped to the run (the swing before and after is not the run's).
    In 3-D, unlike the detector's horizontal speed: a foot lifting straight up is not planted either.
    Zeros for a run of one frame (which constrains nothing: its target is where it is)."""
    f = points.shape[0]
    if f < 2:
        return np.zeros(f)
    half = speed_window_frames(float(np.median(np.diff(time)))) // 2
    idx = np.arange(f)
    lo, hi = np.maximum(idx - half, 0), np.minimum(idx + half, f - 1)
    return np.linalg.norm(points[hi] - points[lo], axis=-1) / (time[hi] - time[lo])


# ---- online --------------------------------------------------------------------------------------------
_FRAME_SHAPES = {"rotations": (JOINT_COUNT, 3, 3), "rotation_weight": (JOINT_COUNT,), "positions": (JOINT_COUNT, 3),
                 "position_weight": (JOINT_COUNT,), "init_rotation": (JOINT_COUNT, 3, 3), "init_trans": (3,),
                 "contacts": (len(FOOT_CONTACTS),), "feet": (len(FOOT_CONTACTS), 3)}
_FRAME_FINITE = ("rotations", "rotation_weight", "position_weight", "init_rotation", "init_trans")


@dataclass(frozen=True)
class OnlineFrame:
    """One arriving frame for the online smoother (OnlineSmoothing.push): one row of a Problem.

    rotations: (24, 3, 3) observed local rotations O; rotation_weight: (24,) >= 0.
    positions: (24, 3) m position targets (NaN where none); position_weight: (24,) >= 0.
    init_rotation: (24, 3, 3), init_trans: (3,) m: where this frame's solve starts (the smoother adds the
    previous frame's correction on top). contacts: (4,) bool, feet: (4, 3) m, FOOT_CONTACTS order: the
    contact flags and the merged observation's foot joints, from which the causal Eq. 2 targets come.
    The arrays are converted (float64, bool) and checked here, once: a wrong shape is the caller's
    mistake (UsageError); NaN, infinity or a negative weight is bad data (InputError)."""

    rotations: np.ndarray
    rotation_weight: np.ndarray
    positions: np.ndarray
    position_weight: np.ndarray
    init_rotation: np.ndarray
    init_trans: np.ndarray
    contacts: np.ndarray
    feet: np.ndarray

    def __post_init__(self) -> None:
        for name, shape in _FRAME_SHAPES.items():
            value = np.asarray(getattr(self, name), bool if name == "contacts" else np.float64)
            if value.shape != shape:
                raise UsageError(f"OnlineFrame.{name} must be {shape}, not {value.shape}")
            object.__setattr__(self, name, value)
        # one sum per array (NaN and infinity survive a sum); the arrays one by one only to name the culprit
        if not math.isfinite(sum(float(getattr(self, name).sum()) for name in _FRAME_FINITE)):
            for name in _FRAME_FINITE:
                if not np.isfinite(getattr(self, name)).all():
                    raise InputError(f"OnlineFrame.{name} holds NaN or infinity")
        if min(self.rotation_weight.min(), self.position_weight.min()) < 0:
            raise InputError("OnlineFrame weights must be >= 0")
        if self.contacts.any() and not np.isfinite(self.feet[self.contacts]).all():
            raise InputError("OnlineFrame.feet holds NaN or infinity on a foot flagged in contact")


@dataclass(frozen=True)
class SmoothedFrame:
    """One frame out of the online smoother. index: its number in the stream (0: the first pushed);
    local: (24, 3, 3) local rotations; trans: (3,) m; target_used: (4,) bool, FOOT_CONTACTS order, where an
    Eq. 2 target held that foot (a flagged contact whose run passed the tests so far)."""

    index: int
    local: np.ndarray
    trans: np.ndarray
    target_used: np.ndarray


class FixedLagSmoother:
    """The objective over a sliding window, causal: frame n is final once frame n + lag has arrived.

    The window holds ``history`` frames already emitted (held, they anchor the smoothness terms) and the
    lag + 1 newest frames (free), warm-started from the previous window's solution; a new frame starts
    from its observation carrying the previous frame's correction. Eq. 2 targets are causal: a contact
    run's target is the running mean of its foot positions from the onset up to the newest frame, and a run
    is dropped while it fails contact_targets' tests on the frames seen so far (the spread: for good; the
    speed, measured backwards over speed_window_frames: while most of its frames so far are fast). A flag
    dropout is held open while the foot stays still, for up to max_dropout_s (bridge_flag_dropouts): a flag
    back on within it continues the run, its target the mean over both parts and the dropout's frames.
    ``stream()`` gives the incremental form (one frame in, the frames that became final out); ``run()``
    streams a recorded Problem through it."""

    def __init__(self, offsets: np.ndarray, dt: float, *, weights: SmoothingWeights = SmoothingWeights(),
                 lag_frames: int = 6, history_frames: int | None = None, cg_iterations: int = 3,
                 max_spread_m: float = 0.15, max_speed_m_s: float = MAX_CONTACT_SPEED_M_S,
                 max_dropout_s: float = MAX_FLAG_DROPOUT_S):
        if lag_frames < 1:
            raise UsageError(f"the lag must be at least one frame, not {lag_frames}")
        self.offsets = np.asarray(offsets, np.float64)
        if self.offsets.shape != (JOINT_COUNT, 3):
            raise UsageError(f"the skeleton offsets must be ({JOINT_COUNT}, 3), not {self.offsets.shape}")
        self.dt = float(dt)
        if not np.isfinite(self.dt) or self.dt <= 0:
            raise UsageError(f"the frame step must be positive, not {dt}")
        self.weights = weights
        self.lag = int(lag_frames)
        self.history = int(history_frames if history_frames is not None else max(3, self.lag))
        if self.history < 0:
            raise UsageError(f"the history must be >= 0 frames, not {history_frames}")
        self.settings = SolverSettings(gn_iterations=1, cg_iterations=cg_iterations)
        self.max_spread_m = max_spread_m
        self.max_speed_m_s = max_speed_m_s
        self.max_dropout_s = float(max_dropout_s)
        self.stats = SolveStats(windows=0)
        self.targets_used: np.ndarray | None = None
        self.dropouts_bridged = 0  # by the last run()

    def stream(self) -> OnlineSmoothing:
        """A new online smoothing with this smoother's settings, fed one frame at a time (OnlineSmoothing)."""
        return OnlineSmoothing(self)

    def run(self, problem: Problem, contacts: np.ndarray, feet: np.ndarray,
            progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, np.ndarray, list[float]]:
        """Stream a recorded problem frame by frame, as a live session would; returns (local rotations
        (T, 24, 3, 3), trans (T, 3), seconds spent per arriving frame: making its OnlineFrame and pushing
        it). problem.foot_targets is ignored: the targets come causally from ``contacts`` (T, 4) and
        ``feet`` (T, 4, 3), the foot joints of the merged observation. Sets ``targets_used`` (T, 4)."""
        import time as clock

        validate_problem(problem)
        t = problem.frame_count
        contacts = np.asarray(contacts, bool)
        feet = np.asarray(feet, np.float64)
        if contacts.shape != (t, len(FOOT_CONTACTS)) or feet.shape != (t, len(FOOT_CONTACTS), 3):
            raise UsageError(f"contacts must be ({t}, 4) and feet ({t}, 4, 3), not {contacts.shape} and {feet.shape}")
        out_local = np.empty((t, JOINT_COUNT, 3, 3))
        out_trans = np.empty((t, 3))
        used = np.zeros((t, len(FOOT_CONTACTS)), bool)

        def keep(frames: list[SmoothedFrame]) -> None:
            for f in frames:
                out_local[f.index], out_trans[f.index], used[f.index] = f.local, f.trans, f.target_used

        online = self.stream()
        per_frame: list[float] = []
        for n in range(t):
            began = clock.perf_counter()
            final = online.push(OnlineFrame(
                rotations=problem.rotations[n], rotation_weight=problem.rotation_weight[n],
                positions=problem.positions[n], position_weight=problem.position_weight[n],
                init_rotation=problem.init_rotations[n], init_trans=problem.init_trans[n],
                contacts=contacts[n], feet=feet[n]))
            per_frame.append(clock.perf_counter() - began)
            keep(final)
            if progress is not None and (n % 500 == 0 or n == t - 1):
                progress(n + 1, t)
        keep(online.finish())
        self.stats.windows += online.stats.windows
        self.stats.gn_steps += online.stats.gn_steps
        self.stats.cg_steps += online.stats.cg_steps
        self.targets_used = used
        self.dropouts_bridged = online.dropouts_bridged
        return out_local, out_trans, per_frame


class OnlineSmoothing:
    """The state of one online smoothing (FixedLagSmoother.stream): push() one OnlineFrame at a time and
    get back the frames that became final (frame n - lag on pushing frame n), latest() for the newest
    frame's current estimate, finish() for the last lag frames at the end of the take.

    Memory is bounded whatever the take's length: every array of the state spans at most
    2 x (lag + history + 1) frames (the window slides through a buffer twice its length and is moved back
    to the front when it reaches the end), the causal targets' speed test keeps speed_window_frames."""

    def __init__(self, smoother: FixedLagSmoother):
        self._smoother = smoother
        self.lag = smoother.lag
        self.history = smoother.history
        self.stats = SolveStats(windows=0)
        self._window = self.lag + self.history + 1
        capacity = 2 * self._window
        contacts = len(FOOT_CONTACTS)
        # the window's frames, component-first (component, frame, joint): a contiguous run of frames is a
        # view, and (frame, joint) flattens to one batch axis for the rotation kernels
        self._obs = np.zeros((3, 3, capacity, JOINT_COUNT))  # observed local rotations O
        self._rot_w = np.zeros((capacity, JOINT_COUNT))
        self._pos = np.zeros((3, capacity, JOINT_COUNT))  # position targets, 0 where none
        self._pos_w = np.zeros((capacity, JOINT_COUNT))  # their weights, 0 where none
        self._foot = np.zeros((3, capacity, contacts))  # causal Eq. 2 targets
        self._foot_w = np.zeros((capacity, contacts))
        self._local = np.zeros((3, 3, capacity, JOINT_COUNT))  # the estimate: final on held frames
        self._trans = np.zeros((3, capacity))
        self._init_rotation = np.zeros((JOINT_COUNT, 3, 3))  # the newest frame's start, for the next one's
        self._init_trans = np.zeros(3)
        self._start = 0  # buffer index of the window's oldest frame
        self._count = 0  # frames in the window
        self._frames = 0  # frames pushed
        self._finished = False
        # causal Eq. 2 targets, per contact: the current run's onset (-1: none), sum of foot positions,
        # whether it failed the spread test, its frames so far that moved too fast and that had a speed
        self._run_start = [-1] * contacts
        self._run_sum = [[0.0, 0.0, 0.0] for _ in range(contacts)]
        self._rejected = [False] * contacts
        self._fast = [0] * contacts
        self._timed = [0] * contacts
        # a flag dropout being held open (FixedLagSmoother docstring): its first frame (-1: none), its feet's sum
        self._gap_start = [-1] * contacts
        self._gap_sum = [[0.0, 0.0, 0.0] for _ in range(contacts)]
        self.dropouts_bridged = 0
        self._speed_span = speed_window_frames(smoother.dt)
        # the newest speed_span + 1 frames' feet (4 x 3 floats each), by frame % length
        self._feet: list[list[list[float]]] = [[]] * (self._speed_span + 1)
        self._kernel = _LagWindow(smoother.offsets, smoother.weights, smoother.dt, smoother.settings)

    @property
    def nbytes(self) -> int:
        """Bytes held by the state's arrays: the same after ten frames and after ten hours."""
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))

    @property
    def frames_pushed(self) -> int:
        """Frames pushed so far: the next frame's index."""
        return self._frames

    def push(self, frame: OnlineFrame) -> list[SmoothedFrame]:
        """Add the newest frame, take one Gauss-Newton step over the window; returns the frames that became
        final with it: frame n - lag on pushing frame n, none during the first lag frames."""
        if self._finished:
            raise UsageError("this online smoothing has finished: start a new one with FixedLagSmoother.stream()")
        if not isinstance(frame, OnlineFrame):
            raise UsageError(f"push takes an OnlineFrame, not {type(frame).__name__}")
        n = self._frames
        self._append(frame)
        self._frames += 1
        self._update_targets(n, frame)
        iterations = self._solve_window(n)
        self.stats.windows += 1
        self.stats.gn_steps += 1
        self.stats.cg_steps += iterations
        return [self._frame(n - self.lag)] if n >= self.lag else []

    def latest(self) -> SmoothedFrame:
        """The newest frame's current estimate (not final: the next lag frames still move it), for a
        display that wants no lag."""
        if self._frames == 0:
            raise UsageError("no frame has been pushed yet")
        return self._frame(self._frames - 1)

    def finish(self) -> list[SmoothedFrame]:
        """The frames not yet final (the last lag, or all of a take shorter than that), as they stand: the
        end of the take. Pushing after this is refused; finishing again returns nothing."""
        if self._finished:
            return []
        self._finished = True
        return [self._frame(i) for i in range(max(0, self._frames - self.lag), self._frames)]

    # the window's buffers
    def _index(self, frame: int) -> int:
        """Buffer index of a frame in the window."""
        return self._start + self._count - (self._frames - frame)

    def _append(self, frame: OnlineFrame) -> None:
        """The frame into the window's buffers (the oldest frame out once the window is full), starting
        from its observation with the previous frame's correction."""
        if self._count == self._window:  # the oldest frame leaves the window
            self._start += 1
            self._count -= 1
        if self._start + self._count == self._obs.shape[2]:  # the end of the buffer: back to the front
            keep = slice(self._start, self._start + self._count)
            for buffer in (self._obs, self._local):
                buffer[:, :, :self._count] = buffer[:, :, keep]
            for buffer in (self._pos, self._foot, self._trans):
                buffer[:, :self._count] = buffer[:, keep]
            for buffer in (self._rot_w, self._pos_w, self._foot_w):
                buffer[:self._count] = buffer[keep]
            self._start = 0
        b = self._start + self._count
        self._count += 1
        self._obs[:, :, b] = frame.rotations.transpose(1, 2, 0)
        self._rot_w[b] = frame.rotation_weight
        self._pos[:, b] = frame.positions.T
        self._pos_w[b] = frame.position_weight
        known = np.isfinite(frame.positions).all(-1)
        if not known.all():  # no target there: 0, and no weight
            self._pos[:, b, ~known] = 0.0
            self._pos_w[b, ~known] = 0.0
        self._foot[:, b] = 0.0
        self._foot_w[b] = 0.0
        if self._count > 1:
            previous = self._local[:, :, b - 1].transpose(2, 0, 1)
            carry = np.matmul(self._init_rotation.transpose(0, 2, 1), previous)
            self._local[:, :, b] = np.matmul(frame.init_rotation, carry).transpose(1, 2, 0)
            self._trans[:, b] = frame.init_trans + self._trans[:, b - 1] - self._init_trans
        else:
            self._local[:, :, b] = frame.init_rotation.transpose(1, 2, 0)
            self._trans[:, b] = frame.init_trans
        self._init_rotation = frame.init_rotation
        self._init_trans = frame.init_trans

    def _update_targets(self, n: int, frame: OnlineFrame) -> None:
        """Causal Eq. 2 targets over the window (class docstring of FixedLagSmoother). Four feet of three
        coordinates: plain floats, the window's rows written once per foot."""
        s = self._smoother
        feet = frame.feet.tolist()
        span = len(self._feet)
        self._feet[n % span] = feet
        first = self._frames - self._count  # the window's oldest frame
        hi = self._index(n) + 1
        for k, on in enumerate(frame.contacts.tolist()):
            foot = feet[k]
            if not on:
                self._hold_dropout(n, k, foot)
                continue
            if self._run_start[k] >= 0 and self._gap_start[k] >= 0:  # a dropout ends
                if not self._faster(n, k, foot, self._gap_start[k] - 1, STILL_FOOT_SPEED_M_S):
                    for a in range(3):
                        self._run_sum[k][a] += self._gap_sum[k][a]
                    self.dropouts_bridged += 1
                else:
                    self._run_start[k] = -1
                self._gap_start[k] = -1
            if self._run_start[k] < 0:
                self._run_start[k], self._run_sum[k], self._rejected[k], self._fast[k], self._timed[k] = \
                    n, [0.0, 0.0, 0.0], False, 0, 0
            total = self._run_sum[k]
            for a in range(3):
                total[a] += foot[a]
            frames = n - self._run_start[k] + 1
            mean = [v / frames for v in total]
            if math.dist(foot, mean) > s.max_spread_m:
                self._rejected[k] = True  # the flag stayed on while the foot moved: not a plant
            fast = self._faster(n, k, foot, self._run_start[k], s.max_speed_m_s)
            if fast is not None:
                self._timed[k] += 1
                self._fast[k] += fast
            lo = self._index(max(self._run_start[k], first))
            if self._rejected[k] or 2 * self._fast[k] > self._timed[k]:
                self._foot_w[lo:hi, k] = 0.0
            else:
                self._foot[:, lo:hi, k] = np.array(mean)[:, None]
                self._foot_w[lo:hi, k] = 1.0

    def _hold_dropout(self, n: int, k: int, foot: list[float]) -> None:
        """A frame with contact k's flag off. Right after a run it may be a dropout (bridge_flag_dropouts,
        causally): the run is kept open while the foot stays still and a flag back on could still come within
        max_dropout_s; its frames are summed apart, and join the run (and its targets, where still in the
        window) only when the flag comes back. Otherwise the run ends."""
        s = self._smoother
        if self._run_start[k] < 0:
            return
        if self._gap_start[k] < 0:
            self._gap_start[k], self._gap_sum[k] = n, [0.0, 0.0, 0.0]
        for a in range(3):
            self._gap_sum[k][a] += foot[a]
        resumable = (n + 1 - (self._gap_start[k] - 1)) * s.dt <= s.max_dropout_s + 1e-9
        if not (resumable and not self._faster(n, k, foot, self._gap_start[k] - 1, STILL_FOOT_SPEED_M_S)):
            self._run_start[k] = self._gap_start[k] = -1

    def _faster(self, n: int, k: int, foot: list[float], since: int, speed_m_s: float) -> bool | None:
        """Whether foot point k at frame n moved faster than speed_m_s, measured back over the speed window
        (not before frame ``since``); None where there is no earlier frame to measure from."""
        back = max(since, n - self._speed_span)
        if n <= back:
            return None
        before = self._feet[back % len(self._feet)][k]
        return math.dist(foot, before) > speed_m_s * (n - back) * self._smoother.dt

    def _frame(self, frame: int) -> SmoothedFrame:
        """A frame of the window as it stands, copied out of the buffers."""
        b = self._index(frame)
        return SmoothedFrame(index=frame, local=self._local[:, :, b].transpose(2, 0, 1).copy(),
                             trans=self._trans[:, b].copy(), target_used=self._foot_w[b] > 0)

    # one window's Gauss-Newton step
    def _solve_window(self, n: int) -> int:
        """One Gauss-Newton step over the window, frames before n - lag held; returns the CG iterations.
        _LagWindow takes it on the newest frames; an all-free window of BANDED_MIN_FRAMES or more (a lag that
        long) goes to _Window, which preconditions it along time."""
        free = min(self._count, self.lag + 1)
        held = self._count - free
        if held == 0 and self._count >= BANDED_MIN_FRAMES:
            return self._solve_generic()
        held = min(held, HELD_FRAMES_THAT_MATTER)
        w = slice(self._start + self._count - free - held, self._start + self._count)
        return self._kernel.step(self._local[:, :, w], self._trans[:, w], self._obs[:, :, w], self._rot_w[w],
                                 self._pos[:, w], self._pos_w[w], self._foot[:, w], self._foot_w[w], held)

    def _solve_generic(self) -> int:
        """The step by _Window, on the whole window in its layout."""
        s = self._smoother
        window = slice(self._start, self._start + self._count)
        held = max(0, self._count - (self.lag + 1))
        cm = {
            "offsets": s.offsets,
            "rot_obs": np.ascontiguousarray(self._obs[:, :, window].transpose(3, 0, 1, 2)),
            "rot_w": np.ascontiguousarray(self._rot_w[window].T),
            "pos": np.ascontiguousarray(self._pos[:, window].transpose(2, 0, 1)),
            "pos_w": np.ascontiguousarray(self._pos_w[window].T),
            "foot": np.ascontiguousarray(self._foot[:, window].transpose(2, 0, 1)),
            "foot_w": np.ascontiguousarray(self._foot_w[window].T),
            "rot_init": np.ascontiguousarray(self._local[:, :, window].transpose(3, 0, 1, 2)),
            "trans_init": np.ascontiguousarray(self._trans[:, window]),
        }
        solver = _Window(cm, s.weights, s.dt, np.arange(self._count) < held)
        iterations, _ = solver.step(s.settings, line_search=False)
        free = slice(self._start + held, self._start + self._count)
        self._local[:, :, free] = solver.local[..., held:].transpose(1, 2, 3, 0)
        self._trans[:, free] = solver.trans[:, held:]
        return iterations

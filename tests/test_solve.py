"""The smoothing objective (fusion.solve): its derivatives against finite differences of FK, what each
term does on motions with a known answer, windows, and the causality of the online smoother."""
import numpy as np
import pytest

from body.contacts import contact_points
from body.skeleton import REST_TO_WORLD, forward_kinematics, pose_to_matrices, skeleton_from_height
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_to_axis_angle
from fusion import solve as S

SKELETON = skeleton_from_height(1.75)
FPS = 60.0
UPRIGHT = quat_to_axis_angle(matrix_to_quat(REST_TO_WORLD))


def smooth_pose(frames: int, seed: int = 0, amplitude: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / FPS
    phase = rng.uniform(0, 2 * np.pi, 72)
    freq = rng.uniform(0.1, 0.8, 72)
    pose = amplitude * np.sin(2 * np.pi * freq * t[:, None] + phase)
    pose[:, :3] = UPRIGHT
    return pose


def walk_trans(frames: int) -> np.ndarray:
    t = np.arange(frames) / FPS
    return np.stack([0.3 * np.sin(0.4 * t), 0.2 * np.cos(0.3 * t), 0.95 + 0.02 * np.sin(t)], 1)


def problem_for(rotations, trans, *, obs_rotations=None, positions=None, position_weight=0.0, rotation_weight=1.0,
                foot_targets=None, foot_weight=None):
    t = rotations.shape[0]
    return S.Problem(
        time=np.arange(t) / FPS, offsets=SKELETON.offsets,
        rotations=rotations if obs_rotations is None else obs_rotations,
        rotation_weight=np.full((t, 24), rotation_weight),
        positions=np.full((t, 24, 3), np.nan) if positions is None else positions,
        position_weight=np.full((t, 24), position_weight),
        foot_targets=np.full((t, 4, 3), np.nan) if foot_targets is None else foot_targets,
        foot_weight=np.zeros((t, 4)) if foot_weight is None else foot_weight,
        init_rotations=rotations, init_trans=trans)


def window_of(problem, weights=None):
    weights = S.SmoothingWeights() if weights is None else weights
    return S._Window(S._to_cm(problem, 0, problem.frame_count), weights, 1.0 / FPS)


def test_position_jacobian_matches_finite_differences_of_forward_kinematics():
    rot = pose_to_matrices(smooth_pose(20))
    window = window_of(problem_for(rot, walk_trans(20)))
    rng = np.random.default_rng(1)
    w = rng.normal(0, 1e-6, (24, 3, 20))
    u = rng.normal(0, 1e-6, (3, 20))
    # a world-frame increment w_j on joint j is the local increment G_j^T w_j
    d = S._tmatvec(window.glob, w)
    moved = forward_kinematics(SKELETON, S._matmul(window.local, S.so3_exp(d)).transpose(3, 0, 1, 2),
                               (window.trans + u).T).positions.transpose(1, 2, 0)
    predicted = window.jv(w, u)
    assert np.abs((moved - window.pos) - predicted).max() < 1e-4 * np.abs(predicted).max()


def test_position_jacobian_transpose_is_its_adjoint():
    rot = pose_to_matrices(smooth_pose(15, seed=2))
    window = window_of(problem_for(rot, walk_trans(15)))
    rng = np.random.default_rng(3)
    w, u, y = rng.normal(size=(24, 3, 15)), rng.normal(size=(3, 15)), rng.normal(size=(24, 3, 15))
    gw, gu = window.jtv(y)
    assert np.isclose((window.jv(w, u) * y).sum(), (gw * w).sum() + (gu * u).sum(), rtol=1e-12)


def test_gradient_matches_finite_differences_of_the_cost():
    frames = 25
    rng = np.random.default_rng(4)
    truth = pose_to_matrices(smooth_pose(frames, seed=4))
    noisy = pose_to_matrices(smooth_pose(frames, seed=4) + rng.normal(0, 0.05, (frames, 72)))
    trans = walk_trans(frames)
    joints = forward_kinematics(SKELETON, truth, trans).positions
    feet = contact_points(joints) + 0.01
    problem = problem_for(noisy, trans + 0.02, obs_rotations=truth, positions=joints, position_weight=1.0,
                          foot_targets=feet, foot_weight=np.ones((frames, 4)))
    window = window_of(problem)
    gw, gu = window.gradient()
    base = sum(window.costs().values())
    w, u = rng.normal(size=(24, 3, frames)), rng.normal(size=(3, frames))
    eps = 1e-6
    probe = window_of(problem)
    probe.local = S._matmul(window.local, S.so3_exp(eps * S._tmatvec(window.glob, w)))
    probe.trans = window.trans + eps * u
    probe.relinearise()
    slope = (sum(probe.costs().values()) - base) / eps
    # gradient() returns half the gradient (the cost is a sum of squares); the rotation terms take the
    # log's Jacobian as identity, good to the residual angle squared (here ~0.1 rad: ~1e-3)
    assert np.isclose(slope, 2 * ((gw * w).sum() + (gu * u).sum()), rtol=5e-3)


def test_position_targets_alone_recover_the_pose_that_made_them():
    frames = 30
    truth_pose = smooth_pose(frames, seed=5, amplitude=0.2)
    trans = walk_trans(frames)
    joints = forward_kinematics(SKELETON, truth_pose, trans).positions
    start = pose_to_matrices(truth_pose + np.random.default_rng(5).normal(0, 0.03, (frames, 72)))
    problem = problem_for(start, trans + 0.03, positions=joints, position_weight=1.0, rotation_weight=1e-4)
    weights = S.SmoothingWeights(position_data=100.0, rotation_smoothness=0.0, acceleration=0.0)
    rot, out_trans, _ = S.solve_offline(problem, weights, S.SolverSettings(gn_iterations=8, cg_iterations=60))
    fitted = forward_kinematics(SKELETON, rot, out_trans).positions
    assert np.abs(fitted - joints).max() < 1e-3  # 1 mm: the non-leaf joints pinned everywhere


def test_contact_term_removes_foot_sliding_and_leaves_the_upper_body_alone():
    frames = 120
    pose = smooth_pose(frames, seed=6, amplitude=0.05)
    trans = walk_trans(frames)
    truth = forward_kinematics(SKELETON, pose, trans).positions
    feet = contact_points(truth)
    contacts = np.zeros((frames, 4), bool)
    contacts[20:100] = True
    targets, mask, stats = S.contact_targets(feet, contacts, np.arange(frames) / FPS)
    assert stats.runs_used == 4
    before = np.linalg.norm(feet - targets, axis=-1)[mask].mean()
    # a weak hold on every joint where it is: without one the unconstrained frames float with the root
    problem = problem_for(pose_to_matrices(pose), trans, positions=truth, position_weight=0.01,
                          foot_targets=targets, foot_weight=mask.astype(float))
    weights = S.SmoothingWeights(acceleration=1e-4)  # a gentle smoothing: the slide is what is measured
    rot, out_trans, _ = S.solve_offline(problem, weights, S.SolverSettings(gn_iterations=4))
    after_joints = forward_kinematics(SKELETON, rot, out_trans).positions
    after = np.linalg.norm(contact_points(after_joints) - targets, axis=-1)[mask].mean()
    assert before > 0.01 and after < 0.15 * before
    # the feet hold by moving the whole body (this truth walks while its feet are flagged planted); the
    # upper body's own posture, the head seen from the pelvis, stays
    head, pelvis = 15, 0
    posture = after_joints[:, head] - after_joints[:, pelvis]
    assert np.abs(posture - (truth[:, head] - truth[:, pelvis])).max() < 0.02


def test_smoothness_terms_reduce_rotation_noise():
    frames = 600
    truth = smooth_pose(frames, seed=7)
    noisy = truth + np.random.default_rng(7).normal(0, 0.05, truth.shape)
    noisy[:, :3] = truth[:, :3]
    rot_truth = pose_to_matrices(truth)
    rot_noisy = pose_to_matrices(noisy)
    problem = problem_for(rot_noisy, walk_trans(frames))
    rot, _, _ = S.solve_offline(problem, S.SmoothingWeights(rotation_data=400.0, rotation_smoothness=0.5, acceleration=0.0))

    def error(r):
        rel = S._tmatmul(np.ascontiguousarray(r.transpose(1, 2, 3, 0)), np.ascontiguousarray(rot_truth.transpose(1, 2, 3, 0)))
        return np.linalg.norm(S.so3_log(rel), axis=1)[1:].mean()

    assert error(rot) < 0.6 * error(rot_noisy)


def test_windows_give_the_same_motion_as_one_solve_without_seams():
    frames = 900
    truth = smooth_pose(frames, seed=8)
    noisy = pose_to_matrices(truth + np.random.default_rng(8).normal(0, 0.03, truth.shape))
    trans = walk_trans(frames)
    joints = forward_kinematics(SKELETON, truth, trans).positions
    problem = problem_for(noisy, trans, positions=joints, position_weight=0.1)
    settings = S.SolverSettings(gn_iterations=6, cg_iterations=100)
    whole, whole_t, s1 = S.solve_offline(problem, settings=settings)
    cut, cut_t, s2 = S.solve_offline(problem, settings=S.SolverSettings(gn_iterations=6, cg_iterations=100,
                                                                         window_frames=300, margin_frames=150))
    assert s1.windows == 1 and s2.windows == 3
    a = forward_kinematics(SKELETON, whole, whole_t).positions
    b = forward_kinematics(SKELETON, cut, cut_t).positions
    assert np.abs(a - b).max() < 0.005
    # no jump where windows meet: the frame-to-frame motion there is like anywhere else
    step = np.linalg.norm(np.diff(b, axis=0), axis=-1).max(1)
    assert step[295:305].max() < 2 * np.median(step) + 0.005


def test_contact_targets_are_run_means_and_bad_runs_are_counted_not_used():
    frames = 200
    feet = np.zeros((frames, 4, 3))
    feet[:, 0, 0] = np.linspace(0, 0.02, frames)  # a 2 cm creep: a slide to remove
    feet[:, 1, 0] = np.linspace(0, 4.0, frames)  # 1 m over the run: the flag is wrong
    contacts = np.zeros((frames, 4), bool)
    contacts[50:100, 0] = True
    contacts[50:100, 1] = True
    # max_edge_s=0: the creeping foot is still around its run, which extend_flag_edges would grow into
    targets, mask, stats = S.contact_targets(feet, contacts, np.arange(frames) / FPS, max_edge_s=0.0)
    assert np.allclose(targets[50:100, 0, 0], feet[50:100, 0, 0].mean())
    assert mask[:, 0].sum() == 50 and not mask[:, 1].any()
    assert (stats.runs, stats.runs_used, stats.runs_rejected_spread, stats.runs_rejected_length) == (2, 1, 1, 0)


def test_a_contact_on_for_the_whole_take_is_a_person_standing_still_and_is_used():
    frames = 200
    feet = np.zeros((frames, 4, 3))
    feet[:, 2, 1] = 0.004 * np.sin(np.arange(frames) / 7.0)  # a planted foot, 4 mm of jitter
    contacts = np.zeros((frames, 4), bool)
    contacts[:, 2] = True
    targets, mask, stats = S.contact_targets(feet, contacts, np.arange(frames) / FPS)
    assert mask[:, 2].all() and np.allclose(targets[:, 2], feet[:, 2].mean(0))
    assert (stats.runs_used, stats.runs_rejected_length) == (1, 0)
    # the old rule, on request: a run over 95% of the take refused and counted
    _, mask, stats = S.contact_targets(feet, contacts, np.arange(frames) / FPS, max_run_fraction=0.95)
    assert not mask.any() and stats.runs_rejected_length == 1


def planted_foot_with_a_dropout(lift_cm: float = 0.0, gap: tuple[int, int] = (60, 65)):
    """200 frames of one foot point planted at the origin with a 3 mm creep, its flag on over 20..140 but
    off over ``gap``; during the gap the point rises by lift_cm and comes back (a foot tap) or stays put."""
    frames = 200
    feet = np.zeros((frames, 4, 3))
    feet[:, 0, 0] = np.linspace(0.0, 0.003, frames)
    a, b = gap
    feet[a - 1:b + 1, 0, 2] = 0.01 * lift_cm * np.sin(np.linspace(0.0, np.pi, b - a + 2))
    contacts = np.zeros((frames, 4), bool)
    contacts[20:140, 0] = True
    contacts[a:b, 0] = False
    return feet, contacts, np.arange(frames) / FPS


def test_a_short_flag_dropout_of_a_still_foot_is_one_plant_with_one_target():
    feet, contacts, time = planted_foot_with_a_dropout()
    # (the run's ends are left as flagged here: extend_flag_edges has its own tests)
    targets, mask, stats = S.contact_targets(feet, contacts, time, max_edge_s=0.0)
    assert mask[20:140, 0].all() and not mask[:20, 0].any() and not mask[140:, 0].any()
    assert np.allclose(targets[20:140, 0], feet[20:140, 0].mean(0))  # the dropout's frames in the mean
    assert (stats.runs, stats.runs_used, stats.dropouts_bridged) == (1, 1, 1)
    # without the bridge: two runs, two targets a step apart, the dropout free
    targets, mask, stats = S.contact_targets(feet, contacts, time, max_dropout_s=0.0, max_edge_s=0.0)
    assert (stats.runs, stats.dropouts_bridged) == (2, 0) and not mask[60:65, 0].any()
    assert abs(targets[59, 0, 0] - targets[65, 0, 0]) > 5e-4


def test_a_foot_that_lifts_during_a_dropout_or_stays_off_too_long_keeps_two_runs():
    # a 3 cm tap over 5 frames (about 0.4 m/s): the foot left the floor, the two plants are apart
    feet, contacts, time = planted_foot_with_a_dropout(lift_cm=3.0)
    _, mask, stats = S.contact_targets(feet, contacts, time, max_edge_s=0.0)
    assert (stats.runs, stats.dropouts_bridged) == (2, 0) and not mask[60:65, 0].any()
    # still, but off for 0.25 s: longer than a flicker
    feet, contacts, time = planted_foot_with_a_dropout(gap=(60, 75))
    _, mask, stats = S.contact_targets(feet, contacts, time, max_edge_s=0.0)
    assert (stats.runs, stats.dropouts_bridged) == (2, 0) and not mask[60:75, 0].any()


def test_a_flag_that_comes_on_late_over_a_still_foot_is_grown_back_but_not_over_the_landing():
    frames = 200
    t = np.arange(frames) / FPS
    point = np.zeros((frames, 3))
    point[:80, 0] = 0.6 * (t[:80] - t[80])  # swinging in at 0.6 m/s, planted from frame 80 on
    flags = np.zeros(frames, bool)
    flags[88:150] = True  # the flag comes on 8 frames late and goes off at 150 while the foot stays
    grown, added = S.extend_flag_edges(flags, point, t)
    # back to the landing (within half the speed window, whose centred speed still sees the swing), not into it
    assert grown[83:150].all() and not grown[:80].any()
    assert grown[150:150 + 12].all() and not grown[150 + 13:].any()  # forward by at most 0.2 s
    assert added == int(grown.sum()) - 62
    # the targets of the grown run hold the landing frames too
    feet = np.zeros((frames, 4, 3))
    feet[:, 1] = point
    contacts = np.zeros((frames, 4), bool)
    contacts[:, 1] = flags
    _, mask, stats = S.contact_targets(feet, contacts, t)
    assert mask[83:150, 1].all() and stats.edge_frames_added == added
    _, mask, _ = S.contact_targets(feet, contacts, t, max_edge_s=0.0)
    assert not mask[80:88, 1].any()


def test_a_grown_run_stops_where_the_next_run_of_its_foot_begins():
    frames = 100
    t = np.arange(frames) / FPS
    flags = np.zeros(frames, bool)
    flags[10:40] = True
    flags[45:90] = True
    point = np.zeros((frames, 3))
    point[40:45, 2] = 0.05  # lifted between the runs: no dropout to bridge, and no frame to grow over
    grown, added = S.extend_flag_edges(flags, point, t)
    assert not grown[40:45].any() and added == 10 + 10  # the outer ends only, 10 frames each by the speed


def test_a_placement_moves_each_run_target_by_its_median_over_the_run_and_a_run_without_one_is_counted():
    frames = 120
    t = np.arange(frames) / FPS
    feet = np.zeros((frames, 4, 3))
    contacts = np.zeros((frames, 4), bool)
    contacts[10:50, 0] = True
    contacts[70:110, 0] = True
    placement = np.full((frames, 3), np.nan)
    placement[10:50] = [0.02, -0.01, 0.0]
    placement[20] = [0.5, 0.5, 0.0]  # one bad fit: the median does not see it
    targets, mask, stats = S.contact_targets(feet, contacts, t, placement=placement, max_edge_s=0.0)
    assert np.allclose(targets[10:50, 0], [0.02, -0.01, 0.0])
    assert np.allclose(targets[70:110, 0], 0.0) and stats.runs_without_placement == 1


def test_the_online_smoother_bridges_a_dropout_causally_as_the_offline_targets_do():
    frames = 200
    pose = smooth_pose(frames, seed=4, amplitude=0.05)
    problem = problem_for(pose_to_matrices(pose), walk_trans(frames))
    for lift_cm, bridged in ((0.0, 1), (3.0, 0)):
        feet, contacts, _ = planted_foot_with_a_dropout(lift_cm=lift_cm)
        smoother = S.FixedLagSmoother(SKELETON.offsets, 1 / FPS, lag_frames=6)
        smoother.run(problem, contacts, feet)
        used = smoother.targets_used[:, 0]
        assert smoother.dropouts_bridged == bridged
        # the lag (6 frames) still holds the 5 dropout frames when the flag comes back: all targeted
        assert used[20:140].all() if bridged else (used[20:60].all() and not used[60:65].any())
        assert not used[:20].any() and not used[140:].any()


def test_bad_problems_are_refused_with_the_array_named():
    frames = 10
    rot = pose_to_matrices(smooth_pose(frames))
    good = problem_for(rot, walk_trans(frames))
    bad_weight = problem_for(rot, walk_trans(frames))
    bad_weight.rotation_weight[3, 4] = np.nan
    with pytest.raises(UsageError, match="rotation_weight"):
        S.solve_offline(bad_weight)
    uneven = S.Problem(**{**good.__dict__, "time": np.r_[np.arange(frames - 1) / FPS, 1.0]})
    with pytest.raises(UsageError, match="uniform"):
        S.solve_offline(uneven)
    with pytest.raises(UsageError, match="positions"):
        S.solve_offline(S.Problem(**{**good.__dict__, "positions": np.zeros((frames, 23, 3))}))


def test_online_smoother_is_causal_with_its_lag():
    frames = 120
    truth = smooth_pose(frames, seed=9)
    rng = np.random.default_rng(9)
    noisy = pose_to_matrices(truth + rng.normal(0, 0.03, truth.shape))
    trans = walk_trans(frames)
    joints = forward_kinematics(SKELETON, truth, trans).positions
    problem = problem_for(noisy, trans, positions=joints, position_weight=0.1)
    contacts = np.zeros((frames, 4), bool)
    feet = contact_points(joints)
    lag = 6
    first, first_t, _ = S.FixedLagSmoother(SKELETON.offsets, 1 / FPS, lag_frames=lag).run(problem, contacts, feet)
    # change every observation from frame 80 on: frames up to 80 - lag - 1 were final before frame 80 arrived
    changed = problem_for(noisy.copy(), trans.copy(), positions=joints.copy(), position_weight=0.1)
    changed.positions[80:] += 0.2
    changed.init_trans[80:] += 0.2
    second, second_t, _ = S.FixedLagSmoother(SKELETON.offsets, 1 / FPS, lag_frames=lag).run(changed, contacts, feet)
    final = 80 - lag
    assert np.array_equal(first[:final], second[:final]) and np.array_equal(first_t[:final], second_t[:final])
    assert not np.allclose(first_t[final:], second_t[final:])


# ---- the online smoother as a stream (FixedLagSmoother.stream) --------------------------------------------
def online_problem(take: int = 150, seed: int = 11):
    """A noisy walk with position data (a hole in it) and a contact run of each kind: two planted (used),
    one whose foot moves too fast and one whose foot spreads away (both refused by the causal tests);
    its first ``take`` frames (of 150)."""
    frames = 150
    rng = np.random.default_rng(seed)
    truth = smooth_pose(frames, seed=seed)
    trans = walk_trans(frames)
    joints = forward_kinematics(SKELETON, truth, trans).positions
    positions = joints + rng.normal(0, 0.01, joints.shape)
    positions[40:50, 3:9] = np.nan
    observed = pose_to_matrices(truth + rng.normal(0, 0.02, truth.shape))
    problem = problem_for(pose_to_matrices(truth + rng.normal(0, 0.03, truth.shape)), trans + 0.01,
                          obs_rotations=observed, positions=positions, position_weight=0.1)
    feet = contact_points(joints).copy()
    contacts = np.zeros((frames, 4), bool)
    contacts[20:80, 0] = True
    feet[20:80, 0] = feet[20, 0] + rng.normal(0, 0.002, (60, 3))  # planted
    contacts[30:60, 2] = True
    feet[30:60, 2, 0] += np.linspace(0, 0.3, 30)  # 0.6 m/s: too fast for a plant
    contacts[90:150, 1] = True
    feet[90:150, 1] = feet[90, 1] + np.linspace(0, 0.35, 60)[:, None] * [0, 1, 0]  # slow, but 15 cm from its mean
    contacts[100:150, 3] = True
    feet[100:150, 3] = feet[100, 3]  # planted
    cut = S.Problem(**{k: (v if k == "offsets" else v[:take]) for k, v in problem.__dict__.items()})
    return cut, contacts[:take], feet[:take]


def reference_online(smoother, problem, contacts, feet):
    """FixedLagSmoother.run as it was before the stream and the lean window (kept as the reference): each
    frame's window of lag + history + 1 frames solved by _Window. Returns (local, trans, targets used)."""
    t = problem.frame_count
    cm = S._to_cm(problem, 0, t)
    out_local, out_trans = cm["rot_init"].copy(), cm["trans_init"].copy()
    foot, foot_w = np.zeros((4, 3, t)), np.zeros((4, t))
    run_start, run_sum = np.full(4, -1), np.zeros((4, 3))
    rejected, fast, timed = np.zeros(4, bool), np.zeros(4, int), np.zeros(4, int)
    used = np.zeros((t, 4), bool)
    span = S.speed_window_frames(smoother.dt)
    lag, history = smoother.lag, smoother.history
    for n in range(t):
        for k in range(4):
            if not contacts[n, k]:
                run_start[k] = -1
                continue
            if run_start[k] < 0:
                run_start[k], run_sum[k], rejected[k], fast[k], timed[k] = n, 0.0, False, 0, 0
            run_sum[k] += feet[n, k]
            mean = run_sum[k] / (n - run_start[k] + 1)
            if np.linalg.norm(feet[n, k] - mean) > smoother.max_spread_m:
                rejected[k] = True
            back = max(run_start[k], n - span)
            if n > back:
                timed[k] += 1
                fast[k] += np.linalg.norm(feet[n, k] - feet[back, k]) > smoother.max_speed_m_s * (n - back) * smoother.dt
            lo = max(run_start[k], n - lag - history)
            if rejected[k] or 2 * fast[k] > timed[k]:
                foot_w[k, lo:n + 1] = 0.0
            else:
                foot[k, :, lo:n + 1] = mean[:, None]
                foot_w[k, lo:n + 1] = 1.0
        if n > 0:
            carry = S._tmatmul(cm["rot_init"][..., n - 1:n], out_local[..., n - 1:n])
            out_local[..., n:n + 1] = S._matmul(cm["rot_init"][..., n:n + 1], carry)
            out_trans[:, n] = cm["trans_init"][:, n] + out_trans[:, n - 1] - cm["trans_init"][:, n - 1]
        lo, first_free = max(0, n - lag - history), max(0, n - lag)
        window_cm = {key: (value[..., lo:n + 1] if key != "offsets" else value) for key, value in cm.items()}
        window_cm.update(foot=foot[..., lo:n + 1], foot_w=foot_w[:, lo:n + 1], rot_init=out_local[..., lo:n + 1],
                         trans_init=out_trans[:, lo:n + 1])
        window = S._Window(window_cm, smoother.weights, smoother.dt, np.arange(lo, n + 1) < first_free)
        window.step(smoother.settings, line_search=False)
        out_local[..., first_free:n + 1] = window.local[..., first_free - lo:]
        out_trans[:, first_free:n + 1] = window.trans[:, first_free - lo:]
        if n >= lag:
            used[n - lag] = foot_w[:, n - lag] > 0
    used[max(0, t - lag):] = (foot_w[:, max(0, t - lag):] > 0).T
    return out_local.transpose(3, 0, 1, 2), out_trans.T, used


def frames_of(problem, contacts, feet):
    for n in range(problem.frame_count):
        yield S.OnlineFrame(rotations=problem.rotations[n], rotation_weight=problem.rotation_weight[n],
                            positions=problem.positions[n], position_weight=problem.position_weight[n],
                            init_rotation=problem.init_rotations[n], init_trans=problem.init_trans[n],
                            contacts=contacts[n], feet=feet[n])


def test_pushing_frames_one_by_one_gives_what_run_gives_each_frame_once_lag_frames_late():
    problem, contacts, feet = online_problem(60)
    smoother = S.FixedLagSmoother(SKELETON.offsets, 1 / FPS, lag_frames=6)
    local, trans, _ = smoother.run(problem, contacts, feet)
    online = smoother.stream()
    final = []
    for n, frame in enumerate(frames_of(problem, contacts, feet)):
        out = online.push(frame)
        assert [f.index for f in out] == ([n - 6] if n >= 6 else [])
        final += out
    final += online.finish()
    assert [f.index for f in final] == list(range(60))
    assert np.array_equal(np.stack([f.local for f in final]), local)
    assert np.array_equal(np.stack([f.trans for f in final]), trans)
    assert np.array_equal(np.stack([f.target_used for f in final]), smoother.targets_used)


@pytest.mark.parametrize("lag, history", [(6, None), (2, 5), (70, None)])
def test_the_online_smoother_takes_the_reference_loops_steps(monkeypatch, lag, history):
    # the lean window (float64 CG) against the old loop over _Window, run in float64 too: the same steps to
    # rounding. A lag of 70 frames also goes through _Window itself (all-free windows of 64 frames or more).
    problem, contacts, feet = online_problem()
    smoother = S.FixedLagSmoother(SKELETON.offsets, 1 / FPS, lag_frames=lag, history_frames=history)
    float32 = reference_online(smoother, problem, contacts, feet)
    monkeypatch.setattr(S, "CG_DTYPE", np.float64)
    local, trans, _ = smoother.run(problem, contacts, feet)
    ref_local, ref_trans, ref_used = reference_online(smoother, problem, contacts, feet)
    assert np.abs(local - ref_local).max() < 1e-9 and np.abs(trans - ref_trans).max() < 1e-9
    assert np.array_equal(smoother.targets_used, ref_used)
    assert ref_used[:, 0].sum() > 30 and ref_used[:, 3].sum() > 30  # the planted runs held their feet
    assert not ref_used[40:60, 2].any() and not ref_used[145:, 1].any()  # the fast and the spreading one did not
    # and within float32 rounding of the old loop as it ran (its CG in float32)
    assert np.abs(local - float32[0]).max() < 1e-5 and np.abs(trans - float32[1]).max() < 1e-5


def test_the_lean_window_takes_the_generic_windows_step_from_two_held_frames(monkeypatch):
    # _LagWindow sees the two newest held frames; _Window the whole history: the same step (the older
    # frames enter the objective only through constant terms)
    import copy

    monkeypatch.setattr(S, "CG_DTYPE", np.float64)
    problem, contacts, feet = online_problem(60)
    online = S.FixedLagSmoother(SKELETON.offsets, 1 / FPS, lag_frames=4, history_frames=8).stream()
    frames = list(frames_of(problem, contacts, feet))
    for frame in frames[:40]:
        online.push(frame)
    online._append(frames[40])
    online._frames += 1
    online._update_targets(40, frames[40])
    lean, generic = copy.deepcopy(online), copy.deepcopy(online)
    lean._solve_window(40)
    generic._solve_generic()
    window = slice(online._start, online._start + online._count)
    assert np.abs(lean._local[:, :, window] - generic._local[:, :, window]).max() < 1e-12
    assert np.abs(lean._trans[:, window] - generic._trans[:, window]).max() < 1e-12
    assert np.abs(lean._local[:, :, window] - online._local[:, :, window]).max() > 1e-6  # it did move


def test_finish_returns_every_frame_of_a_take_shorter_than_the_lag():
    problem, contacts, feet = online_problem(4)
    smoother = S.FixedLagSmoother(SKELETON.offsets, 1 / FPS, lag_frames=6)
    online = smoother.stream()
    assert all(online.push(frame) == [] for frame in frames_of(problem, contacts, feet))
    newest = online.latest()
    rest = online.finish()
    assert [f.index for f in rest] == [0, 1, 2, 3] and newest.index == 3
    assert np.array_equal(rest[-1].local, newest.local)
    local, trans, _ = smoother.run(problem, contacts, feet)
    assert np.array_equal(np.stack([f.local for f in rest]), local)
    assert np.array_equal(np.stack([f.trans for f in rest]), trans)
    assert online.finish() == []  # nothing left


def test_latest_is_the_newest_frame_and_a_copy_that_later_frames_leave_alone():
    problem, contacts, feet = online_problem(30)
    online = S.FixedLagSmoother(SKELETON.offsets, 1 / FPS, lag_frames=6).stream()
    frames = list(frames_of(problem, contacts, feet))
    for frame in frames[:20]:
        online.push(frame)
    seen = online.latest()
    kept = seen.local.copy()
    assert seen.index == 19
    final = [f for frame in frames[20:] for f in online.push(frame)]
    assert np.array_equal(seen.local, kept)
    moved = next(f for f in final if f.index == 19)
    assert not np.allclose(moved.local, seen.local)  # the lag frames after it still moved it


def test_the_stream_state_does_not_grow_with_the_take():
    problem, contacts, feet = online_problem(150)
    online = S.FixedLagSmoother(SKELETON.offsets, 1 / FPS, lag_frames=6).stream()
    sizes = []
    for n, frame in enumerate(frames_of(problem, contacts, feet)):
        online.push(frame)
        if n in (40, 149):
            sizes.append((online.nbytes, sorted(v.shape for v in vars(online).values() if isinstance(v, np.ndarray)),
                          sorted(len(v) for v in vars(online).values() if isinstance(v, list))))
    assert sizes[0] == sizes[1]
    assert online.nbytes < 200_000  # about 2 x (lag + history + 1) frames of the window's arrays


def test_bad_frames_and_misuse_of_the_stream_are_refused_with_a_clear_sentence():
    problem, contacts, feet = online_problem(10)
    frame = next(frames_of(problem, contacts, feet))
    fields = {k: getattr(frame, k) for k in ("rotations", "rotation_weight", "positions", "position_weight",
                                             "init_rotation", "init_trans", "contacts", "feet")}
    nan_start = fields["init_rotation"].copy()
    nan_start[3, 1, 1] = np.nan
    with pytest.raises(InputError, match="init_rotation holds NaN"):
        S.OnlineFrame(**{**fields, "init_rotation": nan_start})
    with pytest.raises(UsageError, match=r"rotations must be \(24, 3, 3\), not \(23, 3, 3\)"):
        S.OnlineFrame(**{**fields, "rotations": fields["rotations"][:23]})
    with pytest.raises(UsageError, match=r"feet must be \(4, 3\)"):
        S.OnlineFrame(**{**fields, "feet": fields["feet"][:, :2]})
    with pytest.raises(InputError, match=">= 0"):
        S.OnlineFrame(**{**fields, "position_weight": -fields["position_weight"] - 1.0})
    lost_foot = fields["feet"].copy()
    lost_foot[0] = np.nan
    with pytest.raises(InputError, match="flagged in contact"):
        S.OnlineFrame(**{**fields, "feet": lost_foot, "contacts": np.array([True, False, False, False])})
    S.OnlineFrame(**{**fields, "feet": lost_foot, "contacts": np.zeros(4, bool)})  # a lost foot off contact is fine
    online = S.FixedLagSmoother(SKELETON.offsets, 1 / FPS).stream()
    with pytest.raises(UsageError, match="no frame has been pushed"):
        online.latest()
    with pytest.raises(UsageError, match="OnlineFrame"):
        online.push(fields)
    online.push(frame)
    online.finish()
    with pytest.raises(UsageError, match="has finished"):
        online.push(frame)


def test_two_runs_of_a_still_foot_further_apart_than_a_dropout_are_grown_but_stay_two():
    frames = 100
    t = np.arange(frames) / FPS
    flags = np.zeros(frames, bool)
    flags[10:40] = True
    flags[58:90] = True  # 0.3 s off: too long for a dropout, short enough that both ends' growth would meet
    grown, _ = S.extend_flag_edges(flags, np.zeros((frames, 3)), t)
    from fusion.metrics import contact_runs

    assert len(contact_runs(grown)) == 2 and grown[40:57].any() and not grown[40:58].all()

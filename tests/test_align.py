"""Spatial alignment: the rigid transform, the robust fit (outliers, NaN, full rotation), the drift track.

Ground truth: point sets mapped by a known transform written out with cos/sin (yaw) or scipy
(a full rotation), outliers displaced by a known 0.5 m, drift that grows linearly in time.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import InputError, UsageError
from fusion.align import DriftTrack, RigidTransform, estimate_drift, estimate_rigid


def rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def fitted_yaw_deg(transform: RigidTransform) -> float:
    r = transform.rotation
    return float(np.degrees(np.arctan2(r[1, 0], r[0, 0])))


def body_cloud(rng, n=200):
    """Points spread like a few people's joints in a room: 0.5 m around (1, 2, 0.9)."""
    return rng.normal(0.0, 0.5, (n, 3)) + np.array([1.0, 2.0, 0.9])


TRUE_T = np.array([0.4, -1.2, 0.05])


# ---- the transform ------------------------------------------------------------------------------
def test_rigid_transform_apply_inverse_and_compose_follow_x_target_equals_r_x_plus_t():
    a = RigidTransform(rz(30.0), np.array([1.0, 0.0, 0.0]))
    b = RigidTransform(rz(-90.0), np.array([0.0, 2.0, 0.5]))
    x = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 2.0]])
    assert np.allclose(a.apply(x), x @ rz(30.0).T + [1.0, 0.0, 0.0])
    assert np.allclose(a.inverse().apply(a.apply(x)), x)
    assert np.allclose(a.compose(b).apply(x), a.apply(b.apply(x)))  # a after b
    m = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    assert np.allclose(a.apply_rotation(np.stack([m, m])), rz(30.0) @ m)
    assert np.allclose(RigidTransform.identity().apply(x), x)


def test_rigid_transform_json_gives_yaw_pitch_roll_in_degrees_and_metres():
    tilt = Rotation.from_euler("ZYX", [30.0, 10.0, -5.0], degrees=True).as_matrix()
    out = RigidTransform(tilt, TRUE_T).to_json()
    assert (out["yaw_deg"], out["pitch_deg"], out["roll_deg"]) == pytest.approx((30.0, 10.0, -5.0))
    assert out["translation_m"] == pytest.approx(TRUE_T.tolist())
    assert np.allclose(out["rotation"], tilt)


def test_rigid_transform_refuses_wrong_shapes():
    with pytest.raises(UsageError):
        RigidTransform(np.eye(2), np.zeros(3))


# ---- the robust fit -----------------------------------------------------------------------------
def test_clean_points_give_the_yaw_and_translation_exactly():
    src = body_cloud(np.random.default_rng(0))
    fit = estimate_rigid(src, src @ rz(30.0).T + TRUE_T)
    assert np.allclose(fit.transform.rotation, rz(30.0), atol=1e-6)
    assert np.allclose(fit.transform.translation, TRUE_T, atol=1e-6)
    assert fit.inlier.all() and fit.rms_m < 1e-6


def test_thirty_percent_gross_outliers_do_not_pull_the_fit():
    rng = np.random.default_rng(1)
    src = body_cloud(rng)
    dst = src @ rz(30.0).T + TRUE_T + rng.normal(0.0, 0.005, src.shape)
    bad = rng.random(len(src)) < 0.3
    # all outliers pushed the same way: the worst case for a non-robust fit
    dst[bad] += np.array([0.3, 0.4, 0.0])  # 0.5 m
    fit = estimate_rigid(src, dst)
    assert abs(fitted_yaw_deg(fit.transform) - 30.0) < 0.5
    assert np.linalg.norm(fit.transform.translation - TRUE_T) < 0.01
    assert np.array_equal(fit.inlier, ~bad)
    assert fit.median_m < 0.015
    plain = estimate_rigid(src, dst, loss="l2")  # the same data without the robust loss is pulled away
    assert np.linalg.norm(plain.transform.translation - TRUE_T) > 0.1


def test_outliers_in_random_directions_do_not_pull_a_full_rotation_fit():
    rng = np.random.default_rng(2)
    src = body_cloud(rng)
    rot = Rotation.from_rotvec([0.3, -0.5, 0.8]).as_matrix()
    dst = src @ rot.T + TRUE_T
    bad = rng.random(len(src)) < 0.3
    direction = rng.normal(size=(bad.sum(), 3))
    dst[bad] += 0.5 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    fit = estimate_rigid(src, dst, yaw_only=False)
    assert np.allclose(fit.transform.rotation, rot, atol=1e-6)
    assert np.allclose(fit.transform.translation, TRUE_T, atol=1e-6)


def test_full_rotation_fit_recovers_a_tilted_frame_that_the_yaw_fit_cannot():
    src = body_cloud(np.random.default_rng(3))
    rot = Rotation.from_euler("ZYX", [40.0, 15.0, -20.0], degrees=True).as_matrix()
    dst = src @ rot.T + TRUE_T
    fit = estimate_rigid(src, dst, yaw_only=False)
    assert np.allclose(fit.transform.rotation, rot, atol=1e-6)
    assert np.allclose(fit.transform.translation, TRUE_T, atol=1e-6)
    yaw = estimate_rigid(src, dst)  # rotation about z only: cannot explain the tilt
    assert np.allclose(yaw.transform.rotation[2], [0.0, 0.0, 1.0])
    assert yaw.rms_m > 0.05


def test_nan_rows_and_zero_weights_are_ignored():
    rng = np.random.default_rng(4)
    src = body_cloud(rng, 50)
    dst = src @ rz(-75.0).T + TRUE_T
    src[3] = np.nan
    dst[7, 1] = np.nan
    weights = np.ones(50)
    weights[10] = 0.0
    dst[10] += 5.0  # would wreck the fit if it counted
    fit = estimate_rigid(src, dst, weights, loss="l2")
    assert np.allclose(fit.transform.rotation, rz(-75.0), atol=1e-9)
    assert np.isnan(fit.residual_m[[3, 7, 10]]).all() and not fit.inlier[[3, 7, 10]].any()
    assert np.isfinite(np.delete(fit.residual_m, [3, 7, 10])).all()


def test_fewer_than_three_usable_points_raise_input_error():
    src = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    with pytest.raises(InputError, match="at least 3"):
        estimate_rigid(src, src)
    with pytest.raises(InputError):
        estimate_rigid(np.zeros((4, 3)), np.zeros((5, 3)))


def test_unknown_loss_is_a_usage_error():
    src = body_cloud(np.random.default_rng(5), 10)
    with pytest.raises(UsageError):
        estimate_rigid(src, src, loss="cauchy")


# ---- drift over time ----------------------------------------------------------------------------
def drifting_take(seed=6, minutes=5.0, gap=None):
    """A walking body seen for `minutes` at 30 Hz: truth yaw 5 deg/min and 2 cm/min of position
    drift after a base transform, 2 cm of point noise, 20% unobserved frames, 10% bad frames."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(minutes * 60 * 30)) / 30.0
    body = rng.normal(0.0, 0.25, (24, 3)) * [1.0, 1.0, 2.5]
    path = np.stack([1.5 * np.sin(2 * np.pi * t / 40), np.cos(2 * np.pi * t / 55), 0 * t], axis=1)
    source = body[None] + path[:, None] + [2.0, 1.0, 0.9]
    base = RigidTransform(rz(40.0), np.array([0.3, -0.2, 0.1]))
    yaw = np.radians(5.0) * t / 60.0
    shift = np.stack([0.02 * t / 60.0, -0.01 * t / 60.0, 0.0 * t], axis=1)  # |v| = 2.2 cm/min
    c, s = np.cos(yaw), np.sin(yaw)
    mid = base.apply(source)
    target = np.stack([c[:, None] * mid[..., 0] - s[:, None] * mid[..., 1],
                       s[:, None] * mid[..., 0] + c[:, None] * mid[..., 1], mid[..., 2]], axis=-1) + shift[:, None]
    target += rng.normal(0.0, 0.02, target.shape)
    weights = np.ones(source.shape[:2])
    weights[rng.random(t.size) < 0.2] = 0.0
    bad = rng.random(t.size) < 0.1
    target[bad] += rng.normal(0.0, 0.5, (bad.sum(), 1, 3))
    if gap is not None:
        weights[(t >= gap[0]) & (t < gap[1])] = 0.0
    return t, source, target, weights, base, yaw, shift


def test_drift_of_5_deg_and_2_cm_per_minute_is_recovered_at_the_middle():
    t, source, target, weights, base, *_ = drifting_take()
    track = estimate_drift(t, source, target, weights, base=base)
    middle = np.array([150.0])
    y, tr = track.at(middle)
    assert abs(np.degrees(y[0]) - 12.5) < 0.5
    assert np.linalg.norm(tr[0] - [0.05, -0.025, 0.0]) < 0.01


def test_the_drift_rate_prior_steadies_the_track_at_a_takes_ends_and_leaves_its_middle():
    # 30 s takes with the fuse's 8 s time constant: at the first and last frame the kernel is one-sided,
    # and a plain local linear fit carries the last windows' noise out along its slope
    ends = {0.0: [], None: []}
    middles = {0.0: [], None: []}
    for seed in range(8):
        t, source, target, weights, base, _, shift = drifting_take(seed=seed, minutes=0.5)
        for ridge in ends:
            kw = {} if ridge is None else {"slope_ridge_s2": ridge}
            _, trans = estimate_drift(t, source, target, weights, base=base, time_constant_s=8.0,
                                      **kw).at(t[[0, -1, t.size // 2]])
            ends[ridge] += [np.linalg.norm(trans[0] - shift[0]), np.linalg.norm(trans[1] - shift[-1])]
            middles[ridge].append(np.linalg.norm(trans[2] - shift[t.size // 2]))
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in ends.items()}
    assert rms[None] < 0.9 * rms[0.0]  # 0.99 against 1.25 cm
    assert np.sqrt(np.mean(np.square(middles[None]))) < 1.05 * np.sqrt(np.mean(np.square(middles[0.0])))


def test_drift_windows_without_observations_take_their_neighbours_values():
    t, source, target, weights, base, *_ = drifting_take(seed=7, minutes=3.0, gap=(80.0, 100.0))
    track = estimate_drift(t, source, target, weights, base=base)
    y, tr = track.at(np.array([90.0]))  # inside the 20 s gap: the linear trend carries over
    assert abs(np.degrees(y[0]) - 7.5) < 0.5
    assert np.linalg.norm(tr[0] - [0.03, -0.015, 0.0]) < 0.01


def test_drift_track_interpolates_between_knots_and_holds_at_the_ends():
    track = DriftTrack(np.array([0.0, 10.0]), np.array([0.0, np.radians(10.0)]),
                       np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    yaw, trans = track.at(np.array([-5.0, 5.0, 20.0]))
    assert np.allclose(np.degrees(yaw), [0.0, 5.0, 10.0])
    assert np.allclose(trans[:, 0], [0.0, 0.5, 1.0])
    points = np.array([[[1.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]]])  # (T=2, N=1, 3)
    rots = np.broadcast_to(np.eye(3), (2, 1, 3, 3))
    moved, turned = track.apply(np.array([0.0, 10.0]), points, rots)
    # yaw about the world origin first, then the translation
    assert np.allclose(moved[1, 0], rz(10.0) @ [1.0, 0.0, 0.0] + [1.0, 0.0, 0.0])
    assert np.allclose(turned[1, 0], rz(10.0)) and np.allclose(turned[0, 0], np.eye(3))


def test_drift_without_any_observation_raises_input_error():
    t, source, target, weights, base, *_ = drifting_take(minutes=0.5)
    with pytest.raises(InputError, match="window"):
        estimate_drift(t, source, target, np.zeros_like(weights), base=base)
    with pytest.raises(InputError):
        estimate_drift(t[:-1], source, target, weights, base=base)

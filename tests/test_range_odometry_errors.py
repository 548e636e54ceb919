"""The range filter's odometry error states: wheel radius and wheelbase errors as constant states (issue 12)."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.agent.estimators import RANGE_VARIANTS, range_config
from assistloc_host.report.assisted import UNASSISTED
from assistloc_host.ranging.range_filter import (ODOMETRY_ERRORS, WHEEL_BASE_SPREAD, WHEEL_RADIUS_SPREAD,
                                                  RangeFilterConfig, RangeLocalizer, odometry_error_sigmas)

BASE = 0.21  # m, the simulated robots' nominal wheelbase


def _true_twist(v_m: float, w_m: float, e_l, e_r, e_b, b: float = BASE):
    """Exact differential drive: the encoders' wheel speeds (nominal radii) scaled by the true radii, over the
    true wheelbase."""
    v_l, v_r = v_m - 0.5 * w_m * b, v_m + 0.5 * w_m * b
    t_l, t_r = v_l * (1.0 + e_l), v_r * (1.0 + e_r)
    return 0.5 * (t_l + t_r), (t_r - t_l) / (b * (1.0 + e_b))


def test_prior_sigmas_are_those_of_uniform_wheel_errors():
    """The three sigmas equal the spread of the scale, turn and curvature errors that wheel radii uniform in
    +-1.1 % and a wheelbase uniform in +-1.5 % make through the exact kinematics (a factor wrong fails)."""
    rng = np.random.default_rng(1)
    n = 200_000
    e_l, e_r = rng.uniform(-WHEEL_RADIUS_SPREAD, WHEEL_RADIUS_SPREAD, (2, n))
    e_b = rng.uniform(-WHEEL_BASE_SPREAD, WHEEL_BASE_SPREAD, n)
    v, _ = _true_twist(1.0, 0.0, e_l, e_r, e_b)
    scale = v - 1.0  # driving straight at 1 m/s
    _, w = _true_twist(1.0, 0.0, e_l, e_r, e_b)
    curvature = w  # rad per metre driven straight
    _, w = _true_twist(0.0, 1.0, e_l, e_r, e_b)
    turn = w - 1.0  # turning in place at 1 rad/s
    expected = odometry_error_sigmas(BASE)
    for got, want in zip((scale.std(), turn.std(), curvature.std()), expected):
        assert abs(got - want) < 0.02 * want, (got, want)


def test_prediction_covariance_is_the_motion_jacobian_of_every_state():
    """P after a prediction is F P F^T + Q with F the finite-difference Jacobian of the motion, including the
    odometry error states' columns (a missing or wrong term fails)."""
    cfg = RangeFilterConfig(odometry_error_sigmas=odometry_error_sigmas(BASE))
    vel, var, dt = np.array([0.4, 0.01, 0.3]), np.array([1e-4, 2e-4, 3e-4]), 0.5
    x0 = np.array([1.0, 2.0, 0.7, 0.01, -0.02, 0.05])

    def predicted(x: np.ndarray, P: np.ndarray):
        f = RangeLocalizer(cfg)
        f.start_at(0.0, x[:3], np.eye(3))
        h = f.bank[0]
        assert [h.slot[name] for name in ODOMETRY_ERRORS] == [3, 4, 5]
        h.x[:] = x
        h.P = P.copy()
        f.odometry(dt, vel, var)
        return h.x.copy(), h.P.copy()

    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    P = a @ a.T * 0.01
    F = np.zeros((6, 6))
    eps = 1e-6
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        F[:, i] = (predicted(x0 + d, np.zeros((6, 6)))[0] - predicted(x0 - d, np.zeros((6, 6)))[0]) / (2 * eps)
    _, Q = predicted(x0, np.zeros((6, 6)))
    _, P1 = predicted(x0, P)
    assert np.allclose(P1, F @ P @ F.T + Q, atol=1e-9), np.abs(P1 - F @ P @ F.T - Q).max()
    assert abs(F[2, 5]) > 0.1 and abs(F[0, 3]) > 0.1  # the curvature turns, the scale moves


def _drive(odometry_errors: bool, seed: int) -> tuple[float, float, float, float]:
    """A robot with a 0.8 % large left wheel, a 0.4 % small right one and a 1 % long wheelbase drives loops for
    120 s among four beacons, then 30 s without a range: (position error at the end of the outage, NEES there,
    the curvature state's error in its sigmas before the outage, position error before the outage)."""
    e_l, e_r, e_b = 0.008, -0.004, 0.01
    beacons = {"0": (0.0, 0.0), "1": (8.0, 0.0), "2": (8.0, 8.0), "3": (0.0, 8.0)}
    rng = np.random.default_rng(seed)
    sigmas = odometry_error_sigmas(BASE) if odometry_errors else (0.0, 0.0, 0.0)
    f = RangeLocalizer(RangeFilterConfig(stated_sigma=0.05, odometry_error_sigmas=sigmas))
    pose = np.array([2.0, 2.0, 0.0])
    f.start_at(0.0, pose, np.diag([0.05 ** 2, 0.05 ** 2, 0.05 ** 2]))
    dt, var = 0.08, np.array([1e-4, 1e-4, 1e-4])
    k_err = before = math.nan
    for k in range(1, int(150.0 / dt) + 1):
        t = k * dt
        v_m, w_m = 0.3, 0.35 * math.sin(0.2 * t) + (0.2 if (t // 20) % 2 else -0.1)
        v, w = _true_twist(v_m, w_m, e_l, e_r, e_b)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pose = pose + (c * v * dt, s * v * dt, w * dt)
        f.odometry(t, (v_m + rng.normal(0.0, 0.01), 0.0, w_m + rng.normal(0.0, 0.01)), var)
        if t <= 120.0:
            b = str(k % 4)
            r = math.hypot(pose[0] - beacons[b][0], pose[1] - beacons[b][1]) + rng.normal(0.0, 0.05)
            f.range(t, b, *beacons[b], r, 0.05 ** 2)
        elif math.isnan(before):
            (x, y, _), _ = f.pose()
            before = math.hypot(x - pose[0], y - pose[1])
            if odometry_errors:
                h = f.bank[0]
                j = h.slot[ODOMETRY_ERRORS[2]]
                k_err = abs(h.x[j] - (e_r - e_l) / BASE) / math.sqrt(h.P[j, j])
    (x, y, _), P = f.pose()
    d = np.array([x, y]) - pose[:2]
    return float(np.hypot(*d)), float(d @ np.linalg.solve(P[:2, :2], d)), k_err, before


def test_odometry_error_states_carry_the_pose_through_a_range_outage():
    """Learnt while ranges arrive, the wheel errors keep dead reckoning right through a 30 s outage, and the
    covariance covers the error there. Stated as white noise only (the odometry's covariance is its random part),
    the systematic curvature (0.06 rad/m) turns the heading faster than the filter's yaw variance grows: it is
    metres off even while the ranges arrive."""
    with_states = [_drive(True, seed) for seed in (1, 2, 3)]
    without = [_drive(False, seed) for seed in (1, 2, 3)]
    assert all(b < 0.05 for *_, b in with_states), with_states
    assert all(b > 0.5 for *_, b in without), without
    err = np.mean([e for e, *_ in with_states])
    err_white = np.mean([e for e, *_ in without])
    assert err < 0.5 * err_white, (with_states, without)
    assert all(nees < 13.8 for _, nees, _, _ in with_states), with_states  # chi-square 2 dof, 99.9 %
    assert all(k < 3.0 for _, _, k, _ in with_states), with_states  # the curvature learnt within 3 sigmas


def test_the_assisted_filter_and_its_unassisted_baseline_carry_the_odometry_errors():
    """range_config: the assisted variant, and the unassisted baseline that has the same states (so that the map is
    what the assisted filter is credited with), get the wheel priors of the robot's wheelbase; the others (what the
    clients steer by, the lead's reference check) keep the odometry as white noise."""
    base = RangeFilterConfig(stated_sigma=0.05)
    with_states = {"odom_mag_ranges_assisted", "odom_mag_ranges_wheel_errors"}
    for variant in RANGE_VARIANTS:
        cfg = range_config(variant, base, 0.3)
        want = odometry_error_sigmas(0.3) if variant in with_states else (0.0, 0.0, 0.0)
        assert cfg.odometry_error_sigmas == want, variant
    assert range_config("odom_mag_ranges_fast_bias", base, 0.3).bias_drift_time == 3.0
    assert "odom_mag_ranges_wheel_errors" in UNASSISTED and not RANGE_VARIANTS["odom_mag_ranges_wheel_errors"]

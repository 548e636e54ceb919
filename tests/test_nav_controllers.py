"""Waypoint controllers on a simulated unicycle: the thesis baseline and pure pursuit, plus wheel conversion."""

import math

import numpy as np
import pytest

from assistloc_host.nav.diff_drive import DiffDrive
from assistloc_host.nav.go_to_point import GoToPoint
from assistloc_host.nav.pure_pursuit import PurePursuit, PurePursuitLimits

# Thesis client waypoints and start (FACTS section 3).
CLIENT_WAYPOINTS = [(0, 0), (0, 3), (2, 3), (4, 4), (6, 3), (6, -2), (4.5, -3)]
CLIENT_START = (-1.0, -1.0, 0.0)
DT = 0.02


def drive(controller, start, t_max=150.0, settle=3.0):
    """Unicycle x' = v cos(yaw), y' = v sin(yaw), yaw' = w; runs until done plus `settle` s of braking."""
    x, y, yaw = start
    t, t_done = 0.0, None
    rows = []
    while t < t_max:
        v, w = controller.update(t, (x, y, yaw))
        rows.append((t, x, y, yaw, v, w))
        x += v * math.cos(yaw) * DT
        y += v * math.sin(yaw) * DT
        yaw += w * DT
        t += DT
        if controller.done and t_done is None:
            t_done = t
        if t_done is not None and t - t_done > settle:
            break
    return np.array(rows), t_done


def closest_approach(traj, points):
    return [float(np.hypot(traj[:, 1] - px, traj[:, 2] - py).min()) for px, py in points]


def max_path_curvature(traj, ds=0.02):
    """Largest heading change per metre of the driven path, resampled every ds metres of arc length."""
    xy = traj[:, 1:3]
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], np.diff(s) > 0])
    grid = np.arange(0.0, s[-1], ds)
    rx, ry = np.interp(grid, s[keep], xy[keep, 0]), np.interp(grid, s[keep], xy[keep, 1])
    heading = np.arctan2(np.diff(ry), np.diff(rx))
    turn = np.abs((np.diff(heading) + math.pi) % (2 * math.pi) - math.pi)
    return float(turn.max() / ds)


@pytest.fixture(scope="module")
def baseline_run():
    ctl = GoToPoint.client()
    ctl.follow(CLIENT_WAYPOINTS)
    traj, t_done = drive(ctl, CLIENT_START)
    return ctl, traj, t_done


@pytest.fixture(scope="module")
def pursuit_run():
    ctl = PurePursuit(PurePursuitLimits(max_speed=0.5, max_turn_rate=1.5, goal_tolerance=0.1))
    ctl.follow(CLIENT_WAYPOINTS)
    traj, t_done = drive(ctl, CLIENT_START)
    return ctl, traj, t_done


def test_go_to_point_reaches_every_thesis_waypoint(baseline_run):
    ctl, traj, t_done = baseline_run
    assert t_done is not None, "baseline never finished"
    assert ctl.reached == list(range(len(CLIENT_WAYPOINTS)))
    assert max(closest_approach(traj, CLIENT_WAYPOINTS)) <= ctl.goal_tolerance


def test_go_to_point_uses_only_the_thesis_commands(baseline_run):
    _, traj, _ = baseline_run
    v, w = traj[:, 4], traj[:, 5]
    # turn-then-drive: either turning in place at 0.7 rad/s or driving straight at 0.5 m/s, never both
    assert set(np.round(v, 9)) <= {0.0, 0.5}
    assert set(np.round(np.abs(w), 9)) <= {0.0, 0.7}
    assert not np.any((v != 0) & (w != 0))


def test_go_to_point_lead_and_client_speeds():
    assert (GoToPoint.lead().speed, GoToPoint.lead().turn_rate) == (0.25, 0.4)
    assert (GoToPoint.client().speed, GoToPoint.client().turn_rate) == (0.5, 0.7)


def test_pure_pursuit_reaches_every_waypoint_within_tolerance(pursuit_run):
    ctl, traj, t_done = pursuit_run
    assert t_done is not None, "pure pursuit never finished"
    assert ctl.reached == list(range(len(CLIENT_WAYPOINTS)))
    assert max(closest_approach(traj, CLIENT_WAYPOINTS)) <= ctl.limits.goal_tolerance


def test_pure_pursuit_is_smoother_and_faster_than_the_baseline(baseline_run, pursuit_run):
    _, base, base_t = baseline_run
    _, pp, pp_t = pursuit_run
    assert max_path_curvature(pp) < 0.25 * max_path_curvature(base)
    assert pp_t < base_t


def test_pure_pursuit_respects_speed_and_acceleration_limits(pursuit_run):
    ctl, traj, _ = pursuit_run
    lim = ctl.limits
    v, w = traj[:, 4], traj[:, 5]
    assert np.abs(v).max() <= lim.max_speed + 1e-9
    assert np.abs(w).max() <= lim.max_turn_rate + 1e-9
    assert np.abs(np.diff(v)).max() <= lim.max_accel * DT + 1e-9
    assert np.abs(np.diff(w)).max() <= lim.max_turn_accel * DT + 1e-9


def test_pure_pursuit_brakes_to_a_stop_at_the_goal(pursuit_run):
    ctl, traj, _ = pursuit_run
    assert traj[-1, 4] == 0.0 and traj[-1, 5] == 0.0
    gx, gy = CLIENT_WAYPOINTS[-1]
    assert math.hypot(traj[-1, 1] - gx, traj[-1, 2] - gy) <= ctl.limits.goal_tolerance


def test_pure_pursuit_turns_in_place_for_a_goal_behind():
    ctl = PurePursuit()
    ctl.follow([(-1.0, 0.0)])
    traj, t_done = drive(ctl, (0.0, 0.0, 0.0), t_max=20.0)
    assert t_done is not None
    # the robot must not drive forwards (away from the goal) while facing away from it
    assert traj[:, 1].max() < 0.05


def test_intermediate_points_are_not_stops():
    """Points that are not checkpoints are only steered by: the speed stays up past them."""
    ctl = PurePursuit(PurePursuitLimits(max_speed=0.4))
    ctl.follow([(1.0, 0.0), (2.0, 0.05), (3.0, 0.0)], checkpoints=[2])
    traj, _ = drive(ctl, (0.0, 0.0, 0.0))
    near_middle = np.abs(traj[:, 1] - 2.0) < 0.05
    assert traj[near_middle, 4].min() > 0.3
    assert ctl.reached == [2]


@pytest.mark.parametrize("bad", [[], [(0.0, math.nan)], [(1.0,)], ["ab"]])
def test_bad_paths_are_refused_with_a_clear_error(bad):
    for ctl in (GoToPoint.client(), PurePursuit()):
        with pytest.raises(ValueError, match="path"):
            ctl.follow(bad)


def test_time_going_backwards_is_an_error():
    ctl = PurePursuit()
    ctl.follow([(1.0, 0.0)])
    ctl.update(1.0, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="backwards"):
        ctl.update(0.5, (0.0, 0.0, 0.0))


def test_diff_drive_round_trip_and_saturation_keeps_curvature():
    dd = DiffDrive(wheel_radius=0.035, wheel_base=0.2, max_wheel_speed=10.0)
    left, right = dd.wheel_speeds(0.2, 1.0)
    assert dd.body_speeds(left, right) == pytest.approx((0.2, 1.0))
    assert (left, right) == pytest.approx(((0.2 - 0.1) / 0.035, (0.2 + 0.1) / 0.035))
    for v, w in [(1.0, 0.0), (1.0, 3.0), (-0.8, 5.0), (0.0, 20.0), (0.5, -9.0)]:
        left, right = dd.wheel_speeds(v, w)
        assert max(abs(left), abs(right)) <= 10.0 + 1e-9
        v2, w2 = dd.body_speeds(left, right)
        assert math.copysign(1, v2) == math.copysign(1, v) or v == 0
        if v:
            assert w2 / v2 == pytest.approx(w / v)
        else:
            assert v2 == pytest.approx(0.0) and math.copysign(1, w2) == math.copysign(1, w)
    assert dd.max_speed == pytest.approx(0.35)
    with pytest.raises(ValueError, match="wheel_radius"):
        DiffDrive(0.0, 0.2)

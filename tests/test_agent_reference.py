"""The lead's reference check before it maps a sample (agent/reference.py, RobotAgent._reference_trusted) and the
lead's pose uncertainty carried into a mapped sample's variance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.agent.reference import ABSOLUTE, RELATIVE, ReferenceCheck, ReferenceCheckConfig
from assistloc_host.localization.magnetic_map import MagneticMap
from assistloc_host.sim.lidar_model import RPLidarA1Model
from assistloc_host.sim.world import Box, World
from test_agent_core import BEACONS, _ready, mag_raw

REF_SIGMA, IND_SIGMA = 0.03, 0.10  # m: stated sigmas of the reference and of the independent estimate


def _drive(check: ReferenceCheck, seconds: float, ref_offset, ind_sigma: float = IND_SIGMA, seed: int = 1,
           ref_sigma=(REF_SIGMA, REF_SIGMA), ind_bias=(0.0, 0.0)):
    """A robot driving +x at 0.25 m/s, checked at 5.5 Hz: odometry exact, the reference truth + its stated noise
    (sigmas along x and y) + ref_offset(t) (m along x), the independent estimate truth + ind_bias (x, y; not in its
    covariance) + its stated noise. Returns (t, passed, trusted)."""
    rng = np.random.default_rng(seed)
    p_ref = np.diag(np.square(ref_sigma))
    rows = []
    for k in range(int(seconds * 5.5)):
        t = k / 5.5
        x = 0.25 * t
        ref = (x + ref_offset(t) + rng.normal(0, ref_sigma[0]), rng.normal(0, ref_sigma[1]), 0.0)
        ind = (x + ind_bias[0] + rng.normal(0, ind_sigma), ind_bias[1] + rng.normal(0, ind_sigma))
        ok = check.update(t, ref, p_ref, [(ind, np.eye(2) * ind_sigma ** 2)], (x, 0.0, 0.0))
        rows.append((t, ok, check.trusted(t)))
    return np.array(rows)


def test_a_reference_as_good_as_it_says_is_trusted():
    rows = _drive(ReferenceCheck(), 120.0, lambda t: 0.0)
    assert rows[:, 1].mean() >= 0.99
    assert rows[5:, 2].mean() >= 0.98


def test_a_reference_that_jumps_by_half_a_metre_is_refused_for_the_whole_disagreement():
    check = ReferenceCheck()
    rows = _drive(check, 60.0, lambda t: 0.5 if 20.0 <= t < 40.0 else 0.0)
    t, trusted = rows[:, 0], rows[:, 2].astype(bool)
    assert not trusted[(t >= 20.0) & (t < 40.0)].any()
    assert trusted[(t > 5.0) & (t < 20.0)].mean() > 0.95
    assert trusted[t > 40.0 + check.config.hold_s + check.config.window_s].mean() > 0.95
    assert check.failures[ABSOLUTE] > 0 and check.failures[RELATIVE] > 0


def test_a_reference_sliding_away_from_the_odometry_is_refused_even_if_the_independent_estimate_is_loose():
    # a scan match sliding along an aisle at 0.1 m/s; the independent estimate too loose (1 m) to tell
    check = ReferenceCheck()
    rows = _drive(check, 60.0, lambda t: 0.1 * (min(t, 30.0) - 20.0) if t >= 20.0 else 0.0, ind_sigma=1.0)
    t, trusted = rows[:, 0], rows[:, 2].astype(bool)
    assert trusted[(t > 5.0) & (t < 20.0)].mean() > 0.95
    # seen within one window (0.2 m of slide beyond the odometry's 0.02 m + 5 %), refused until it stops
    assert trusted[(t >= 20.0 + check.config.window_s) & (t < 30.0)].mean() < 0.05
    assert check.failures[RELATIVE] >= 5  # the relative test sees it (the absolute one only by chance)


def test_a_reference_is_refused_only_when_every_independent_estimate_disagrees():
    # one independent estimate lost and too sure (0.5 m off, stated 0.02 m), one honest (0.1 m, stated 0.1 m)
    rng = np.random.default_rng(4)
    good, bad = ReferenceCheck(), ReferenceCheck()
    for k in range(600):
        t = k / 5.5
        x = 0.25 * t
        lost = ((x + 0.5, 0.0), np.eye(2) * 0.02 ** 2)
        honest = ((x + rng.normal(0, 0.1), rng.normal(0, 0.1)), np.eye(2) * 0.1 ** 2)
        ref = (x + rng.normal(0, REF_SIGMA), rng.normal(0, REF_SIGMA), 0.0)
        good.update(t, ref, np.eye(2) * REF_SIGMA ** 2, [lost, honest], (x, 0.0, 0.0))
        # a reference 1 m off: neither estimate agrees with it
        off = (ref[0] + 1.0, ref[1], 0.0)
        bad.update(t, off, np.eye(2) * REF_SIGMA ** 2, [lost, honest], (x, 0.0, 0.0))
    assert good.failures[ABSOLUTE] <= 3  # p = 0.999 against the honest one
    assert good.trusted(600 / 5.5)
    assert bad.failures[ABSOLUTE] >= 590
    with pytest.raises(ValueError):
        good.update(0.0, ref, np.eye(2), [], (0.0, 0.0, 0.0))


AISLE_SIGMA = (0.05, 0.02)  # m: a lidar SLAM in an aisle along x, weak along it, sure across it
WEAK_AXIS = ReferenceCheckConfig(absolute_weak_axis=True)


def test_the_weak_axis_test_keeps_the_gates_p_with_one_degree_of_freedom():
    from scipy.stats import chi2

    p = chi2.cdf(WEAK_AXIS.gate_chi2, 2)
    assert WEAK_AXIS.absolute_gate == pytest.approx(chi2.ppf(p, 1), rel=1e-6)
    assert ReferenceCheckConfig().absolute_gate == ReferenceCheckConfig().gate_chi2


def test_a_range_filter_biased_across_the_aisle_refuses_a_good_reference_only_with_the_full_test():
    # the range filter 0.4 m off across the aisle (NLOS ranges it takes uncorrected), stated 0.1 m: 12za's lower aisle
    full, weak = ReferenceCheck(), ReferenceCheck(WEAK_AXIS)
    rows_full = _drive(full, 120.0, lambda t: 0.0, ref_sigma=AISLE_SIGMA, ind_bias=(0.0, 0.4))
    rows_weak = _drive(weak, 120.0, lambda t: 0.0, ref_sigma=AISLE_SIGMA, ind_bias=(0.0, 0.4))
    assert rows_full[5:, 2].mean() < 0.05
    assert rows_weak[:, 1].mean() >= 0.99 and rows_weak[5:, 2].mean() >= 0.98
    # and a consistent one passes as often as the full test lets it (p = 0.999)
    rows = _drive(ReferenceCheck(WEAK_AXIS), 120.0, lambda t: 0.0, ref_sigma=AISLE_SIGMA, seed=2)
    assert rows[:, 1].mean() >= 0.99


@pytest.mark.parametrize("offset", [0.8, -0.8])
def test_the_weak_axis_test_refuses_a_reference_off_along_the_aisle_for_the_whole_disagreement(offset):
    # a scan match that jumped along the aisle and stays there; the range filter biased across it as above
    check = ReferenceCheck(WEAK_AXIS)
    rows = _drive(check, 60.0, lambda t: offset if 20.0 <= t < 40.0 else 0.0, ref_sigma=AISLE_SIGMA,
                  ind_bias=(0.0, 0.4))
    t, trusted = rows[:, 0], rows[:, 2].astype(bool)
    assert not trusted[(t >= 20.0) & (t < 40.0)].any()
    assert trusted[(t > 5.0) & (t < 20.0)].mean() > 0.95
    assert trusted[t > 40.0 + check.config.hold_s + check.config.window_s].mean() > 0.95
    assert check.failures[ABSOLUTE] >= 0.9 * 20.0 * 5.5  # the absolute test holds it, not only the jump's window


def test_the_weak_axis_test_still_refuses_a_slide_along_the_aisle_the_relative_test_sees():
    check = ReferenceCheck(WEAK_AXIS)
    rows = _drive(check, 60.0, lambda t: 0.1 * (min(t, 30.0) - 20.0) if t >= 20.0 else 0.0, ind_sigma=1.0,
                  ref_sigma=AISLE_SIGMA)
    t, trusted = rows[:, 0], rows[:, 2].astype(bool)
    assert trusted[(t >= 20.0 + check.config.window_s) & (t < 30.0)].mean() < 0.05


def test_nothing_is_trusted_before_the_first_check_and_the_config_refuses_nonsense():
    assert not ReferenceCheck().trusted(0.0)
    with pytest.raises(ValueError):
        ReferenceCheckConfig(window_s=0.0)


def test_a_field_sample_carries_the_position_covariance_projected_on_the_field_gradient():
    sure, loose = MagneticMap(), MagneticMap()
    var = 0.002 ** 2
    p = np.eye(2) * 0.3 ** 2
    assert sure.add_field(0.0, 1.0, 1.0, 0.0, 0.2, 0.05, var, 0.0)
    assert loose.add_field(0.0, 1.0, 1.0, 0.0, 0.2, 0.05, var, 0.0, p)
    for ch in ("x", "y"):
        w_sure = next(iter(sure.cells[ch].values())).w
        w_loose = next(iter(loose.cells[ch].values())).w
        assert w_sure == pytest.approx(1.0 / var)
        assert w_loose == pytest.approx(1.0 / (var + loose.field_slope ** 2 * 2 * 0.3 ** 2))
    assert loose.field_slope == pytest.approx(0.03)  # 0.006 G over a 0.2 m cell


ROOM = World([Box(0.5, -3.5, 9.0, 0.2, 0.0, "wall"), Box(0.5, 4.5, 9.0, 0.2, 0.0, "wall"),
              Box(-4.0, 0.5, 0.2, 8.0, 0.0, "wall"), Box(5.0, 0.5, 0.2, 8.0, 0.0, "wall"),
              Box(1.5, 2.5, 0.6, 0.6, 0.0, "box"), Box(-1.0, -1.5, 0.8, 0.4, 0.0, "box")])


def drive_lead(agent, wheels, lidar: RPLidarA1Model, steps: int, receiver, sound_speed: float):
    """Drive `agent` towards its goals in 10 ms steps (k, t yielded after each): the wheels' odometry, the compass at
    75 Hz, the controller at 20 Hz, a GoT range every 80 ms from the next of the four beacons, heard at
    `receiver()` (x, y) at the receiver's height and converted at `sound_speed`, and a lidar scan at each
    revolution's end from the wheels' true pose."""
    cmd = agent.control(0.0)
    next_scan = 0.0
    for k in range(1, steps + 1):
        t = k / 100
        counts = wheels.step(cmd.left, cmd.right, 0.01)
        agent.on_odometry(t, *counts)
        if k % 4:
            agent.on_magnetometer(t, *mag_raw(wheels.yaw), 0)
        if k % 5 == 0:
            cmd = agent.control(t)
        if k % 8 == 0:
            b = BEACONS[1 + (k // 8) % 4]
            r = math.dist((*receiver(), agent.cfg.receiver_z), (b.x, b.y, b.z))
            agent.on_got(t, [(b.id, 100, r / sound_speed * 1e6)])
        if t >= next_scan:
            pose = (wheels.x, wheels.y, wheels.yaw)
            rev = lidar.revolution(t, lambda ts: tuple(np.full(len(ts), v) for v in pose))
            agent.on_scan(rev.end_time, rev)
            next_scan = rev.end_time
        yield k, t


@pytest.mark.parametrize("config", [ReferenceCheckConfig(), WEAK_AXIS], ids=["full", "weak_axis"])
def test_a_lead_whose_slam_jumps_maps_no_ping_during_the_disagreement(config):
    agent, wheels = _ready(role="lead", pose=(0.0, 0.0, 0.0))
    agent.reference_check = ReferenceCheck(config)
    lidar = RPLidarA1Model(ROOM, np.random.default_rng(3))
    real_process = agent.slam.process
    jump = [math.inf]  # when the SLAM's pose begins to slip

    def process(t, scan, odom):
        """Matches that slip along x by 0.5 m within 5 s and stay there, each stated as sure as before: small steps
        that the fusion's gate lets through (one 0.5 m step it refuses), so the fused reference follows."""
        res = real_process(t, scan, odom)
        res.pose = res.pose + np.array([min(0.5, 0.1 * max(0.0, t - jump[0])), 0.0, 0.0])
        return res
    agent.slam.process = process
    agent.set_goals([(2.0, 0.0), (2.0, 1.0)])
    samples = lambda: sum(c.n for cells in agent.range_map.cells.values() for c in cells.values())  # noqa: E731
    marks = {}
    last = off_steps = mapped_while_off = mapped_far = 0
    for k, t in drive_lead(agent, wheels, lidar, 2600, lambda: (wheels.x, wheels.y), 343.0):
        if k == 1200:
            marks["before"] = samples()
            jump[0] = t
        ref = agent.bank.pose(t, "slam_fused")
        off = math.hypot(ref.x - wheels.x, ref.y - wheels.y)
        if off > 0.1:
            off_steps += 1
            # the reference is off: nothing may be mapped beyond 0.15 m, and only the slide's first moments beyond
            # 0.1 m (the fast-bias check filter, whose covariance is the looser of the two, agrees with a reference
            # up to 0.13 m off here, 1.6 s into the slide, until the relative test sees it)
            mapped_while_off += samples() - last
            mapped_far += (samples() - last) if off > 0.15 else 0
        last = samples()
    assert marks["before"] > 20  # mapped while its reference agreed with its range filters
    assert off_steps >= 50  # the fused reference followed the slip part of the way (0.1 m or more) for 0.5 s or more
    assert mapped_far == 0 and mapped_while_off <= 5
    assert agent.counters.reference_refused > 50


def _room_nees(seed: int, drift_s: float) -> tuple[float, float]:
    """Mean position NEES and RMSE of the range filter (started from its first ranges, the first 20 s left out) on a
    generated room log whose beacons are each behind a wall (+0.35 m) from part of the floor."""
    from range_log_synth import room_log
    from assistloc_host.ranging.range_filter import RangeFilterConfig, RangeLocalizer

    log, truth = room_log("heavy-tailed", seed, duration=90.0)
    f = RangeLocalizer(RangeFilterConfig(stated_sigma=0.05, bias_drift_time=drift_s))
    k, rows = 0, []
    for i in range(log.n_ranges):
        t = log.range_t[i]
        while k < len(log.odom_t) and log.odom_t[k] <= t:
            f.odometry(log.odom_t[k], log.odom[k], log.odom_var[k])
            k += 1
        f.range(t, log.beacon_ids[log.beacon_index[i]], log.beacon_xy[i, 0], log.beacon_xy[i, 1], log.range_r[i],
                log.range_var[i])
        if f.pose() is not None and t >= 20.0:
            (x, y, _), cov = f.pose()
            d = np.array([x, y]) - truth[min(np.searchsorted(truth[:, 0], t), len(truth) - 1), 1:3]
            rows.append((float(d @ np.linalg.solve(cov[:2, :2], d)), float(d @ d)))
    a = np.array(rows)
    return float(a[:, 0].mean()), float(np.sqrt(a[:, 1].mean()))


def test_the_fast_bias_check_filter_states_an_honest_covariance_where_nlos_changes_with_the_place():
    from assistloc_host.agent.estimators import RANGE_BIAS_DRIFT_S
    from assistloc_host.ranging.range_filter import RangeFilterConfig

    fast = [_room_nees(s, RANGE_BIAS_DRIFT_S["odom_mag_ranges_fast_bias"]) for s in (1, 2, 3)]
    plain = [_room_nees(s, RangeFilterConfig().bias_drift_time) for s in (1, 2, 3)]
    # 2 is consistent (2-dof); the nearly constant bias is 4-15x over it here
    assert np.mean([f[0] for f in fast]) < 4.0 < 8.0 < np.mean([p[0] for p in plain])
    assert np.mean([f[1] for f in fast]) <= 1.05 * np.mean([p[1] for p in plain])  # and no less accurate


def test_only_the_lead_runs_both_check_filters_and_the_clients_keep_theirs():
    from assistloc_host.agent.estimators import CHECK_VARIANTS, RANGE_BIAS_DRIFT_S
    from assistloc_host.ranging.range_filter import RangeFilterConfig

    lead, _ = _ready(role="lead", pose=(0.0, 0.0, 0.0))
    client, _ = _ready(role="client", pose=(0.0, 0.0, 0.0))
    drift = {v: e.filter.config.bias_drift_time for v, e in lead.bank.ranging.items()}
    assert drift == {v: RANGE_BIAS_DRIFT_S.get(v, RangeFilterConfig().bias_drift_time) for v in CHECK_VARIANTS}
    assert all(e.filter.config.bias_drift_time == RangeFilterConfig().bias_drift_time
               for e in client.bank.ranging.values())

"""Issue 12: the offline smoother carries what the range-error map still gets wrong as a time-correlated state per
beacon (an Ornstein-Uhlenbeck chain along the path, as the online filter does), not as white noise added to R."""

import math

import numpy as np

from assistloc_host.ranging.librsf_log import RangeLog
from assistloc_host.ranging.smoother import SmootherConfig, node_times, smooth

BEACONS = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
SIGMA = 0.05


def _log(truth_xy: np.ndarray, dt: float, extra: np.ndarray, seed: int) -> RangeLog:
    """One range per step, beacons in turn, `extra` (m, per beacon) added to every range; odometry per step."""
    rng = np.random.default_rng(seed)
    n = len(truth_xy)
    t = dt * np.arange(n)
    bi = np.arange(n) % len(BEACONS)
    r = np.hypot(*(truth_xy - BEACONS[bi]).T) + extra[bi] + rng.normal(0.0, SIGMA, n)
    vel = np.zeros((n, 3))
    vel[:-1, 0] = np.hypot(*np.diff(truth_xy, axis=0).T) / dt
    odom_var = np.full((n, 3), 1e-4)
    return RangeLog(range_t=t, range_r=r, range_var=np.full(n, SIGMA ** 2), beacon_xy=BEACONS[bi],
                    beacon_index=bi, beacon_ids=[str(i) for i in range(len(BEACONS))], odom_t=t + 1e-3,
                    odom=vel, odom_var=odom_var)


def _map(var: np.ndarray, length: float):
    def correct(pos: np.ndarray):
        return np.zeros(len(pos)), var.copy(), np.full(len(pos), length)
    return correct


def _smooth(log: RangeLog, truth_xy: np.ndarray, var: np.ndarray, length: float, state: bool):
    t = node_times(log)
    initial = np.column_stack([np.interp(t, log.range_t, truth_xy[:, 0]) + 0.1,
                               np.interp(t, log.range_t, truth_xy[:, 1]) - 0.1, np.zeros(len(t))])
    cfg = SmootherConfig(robust=False, per_beacon_bias=False, map_residual_state=state)
    return smooth(log, initial, cfg, correction=_map(var, length))


def test_a_standing_receiver_counts_the_map_error_of_a_place_once():
    """Standing still, beacon 0's map states 0.2 m of uncertainty and is 0.3 m wrong, the others' 0.01 m and
    right. 1,200 ranges: as white noise in R the weight of beacon 0 against the others stays 1 : 15 however many
    ranges are heard, so its error pulls the fix; as a state its 300 ranges are worth one map error of 0.2 m and
    the fix follows the beacons whose map is sure."""
    n = 1200
    truth = np.tile([5.0, 4.0], (n, 1))
    log = _log(truth, 0.08, np.array([0.3, 0.0, 0.0, 0.0]), seed=1)
    var = np.where(log.beacon_index == 0, 0.2 ** 2, 0.01 ** 2)
    err = {}
    for state in (True, False):
        tr = _smooth(log, truth, var, length=1.0, state=state)
        err[state] = float(np.mean(np.hypot(*(tr.pose[:, :2] - truth[0]).T)))
    assert err[True] < 0.01 and err[False] > 2.0 * err[True], err


def test_a_map_residual_that_decorrelates_between_ranges_is_white_noise_in_r():
    """Driving with a residual length far below the step between ranges, each state is independent with the map's
    variance: marginalised, exactly the range variance plus the map's, so both models give the same trajectory."""
    n = 600
    x = 1.0 + 0.3 * 0.1 * np.arange(n)
    truth = np.column_stack([x, 3.0 + 0.5 * np.sin(x)])
    log = _log(truth, 0.1, np.array([0.05, -0.04, 0.0, 0.08]), seed=2)
    var = np.full(n, 0.05 ** 2)
    a = _smooth(log, truth, var, length=1e-6, state=True)
    b = _smooth(log, truth, var, length=1e-6, state=False)
    assert np.max(np.abs(a.pose[:, :2] - b.pose[:, :2])) < 1e-4
    # and not the same once the residual persists over the drive (a length of 5 m, the map error per beacon fixed)
    c = _smooth(log, truth, var, length=5.0, state=True)
    assert np.max(np.abs(c.pose[:, :2] - b.pose[:, :2])) > 1e-2
    assert math.isfinite(c.cost)

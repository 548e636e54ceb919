"""The range filter's map offset: a map made against a lead reference that was off is wrong for every beacon at once,
as if the client stood elsewhere (issue 12 item 3, consistency; docs/localization.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.agent.estimators import RANGE_VARIANTS, range_config
from assistloc_host.ranging.range_filter import MAP_OFFSET, RangeFilterConfig, RangeLocalizer

BEACONS = {"1": (0.0, 0.0), "2": (10.0, 0.0), "3": (10.0, 10.0), "4": (0.0, 10.0)}
SHIFT = (0.12, -0.06)  # m: where the lead's reference was while it mapped, against where it stood


def circle_drive(f: RangeLocalizer, rng: np.random.Generator, start: tuple[float, float, float]):
    """Drive a 3 m circle from `start` for 120 s in 0.1 s steps, feeding `f` the odometry (white 2 % noise, started
    at `start`) and a compass (1 deg); yields (t, x, y, ping) after each step, the true position and, every 0.2 s
    in turn, (beacon, bx, by, its range with 0.05 m noise) for the caller to correct and feed (else None)."""
    x, y, yaw = start
    f.start_at(0.0, start, np.diag([1e-4, 1e-4, 1e-4]))
    v, w, dt = 0.3, 0.1, 0.1
    names = sorted(BEACONS)
    for k in range(1, 1201):
        t = k * dt
        x += v * math.cos(yaw + 0.5 * w * dt) * dt
        y += v * math.sin(yaw + 0.5 * w * dt) * dt
        yaw += w * dt
        vm, wm = v * (1 + 0.02 * rng.standard_normal()), w + 0.002 * rng.standard_normal()
        f.odometry(t, (vm, 0.0, wm), ((0.02 * v) ** 2 / dt, 1e-6, 0.002 ** 2 / dt))
        f.heading(t, math.remainder(yaw + math.radians(1.0) * rng.standard_normal(), math.tau),
                  math.radians(1.0) ** 2)
        ping = None
        if k % 2 == 0:
            b = names[(k // 2) % len(names)]
            bx, by = BEACONS[b]
            ping = (b, bx, by, math.hypot(x - bx, y - by) + 0.05 * rng.standard_normal())
        yield t, x, y, ping


def _run(seed: int, offset_sigma: tuple[float, float]) -> tuple[float, float]:
    """A client on a 3 m circle for 120 s: odometry (white 2 % noise), a compass (1 deg), a range every 0.2 s in
    turn (0.05 m), each corrected by a map that is right but for its lead's reference shift: e - u.d at the
    filter's position (stated sigma 0.02 m over 1 m). (RMSE, mean position NEES) after the first 20 s."""
    rng = np.random.default_rng(seed)
    cfg = RangeFilterConfig(stated_sigma=0.05, map_offset_sigma=offset_sigma)
    f = RangeLocalizer(cfg)
    err2, nees = [], []
    for t, x, y, ping in circle_drive(f, rng, (5.0, 2.0, 0.0)):
        if ping is not None:
            b, bx, by, r = ping
            (px, py, _), _ = f.pose()
            d = math.hypot(px - bx, py - by)
            corr = -((px - bx) * SHIFT[0] + (py - by) * SHIFT[1]) / d  # e - u.d with e = 0
            f.range(t, b, bx, by, r, 0.05 ** 2, corr, 0.02 ** 2, 0.0, 1.0)
        if t > 20.0:
            (px, py, _), P = f.pose()
            e = np.array([px - x, py - y])
            err2.append(float(e @ e))
            nees.append(float(e @ np.linalg.solve(P[:2, :2], e)))
    return math.sqrt(float(np.mean(err2))), float(np.mean(nees))


def test_a_map_off_by_its_leads_reference_shift_is_stated_by_the_offset_state_not_fused_away():
    """Without the offset the four beacons' shared error is averaged as independent: the filter sits near p - d and
    is sure of it (mean NEES 10-13 over four seeds against the 2 of a consistent 2-D estimate). With the offset
    state at the shift's size its covariance holds the shift (NEES 0.7-2.2), and the beacons' biases and the
    position no longer trade against it (RMSE 0.079-0.090 -> 0.045-0.073 m)."""
    sigma = (abs(SHIFT[0]), abs(SHIFT[1]))
    off = [_run(seed, (0.0, 0.0)) for seed in range(4)]
    on = [_run(seed, sigma) for seed in range(4)]
    nees_off, nees_on = np.mean([n for _, n in off]), np.mean([n for _, n in on])
    rmse_off, rmse_on = np.mean([r for r, _ in off]), np.mean([r for r, _ in on])
    assert rmse_off > 0.5 * math.hypot(*SHIFT)  # the map's shift is in the estimate
    assert nees_off > 8.0
    assert 0.5 < nees_on < 4.0
    assert rmse_on < rmse_off


def test_the_offset_decorrelates_along_the_path_and_is_no_beacon_bias():
    """Its states start at the configured sigmas (x, y), relax back to them (not beyond) over the path, and are not
    among the per-beacon range biases the filter reports."""
    cfg = RangeFilterConfig(stated_sigma=0.05, map_offset_sigma=(0.1, 0.05), map_offset_length=2.0)
    f = RangeLocalizer(cfg)
    f.start_at(0.0, (5.0, 2.0, 0.0), np.diag([1e-4, 1e-4, 1e-4]))
    for k in range(1, 400):
        t = 0.1 * k
        f.odometry(t, (0.3, 0.0, 0.0), (1e-4, 1e-6, 1e-6))
        if k % 5 == 0:
            b = "1234"[(k // 5) % 4]
            bx, by = BEACONS[b]
            (px, py, _), _ = f.pose()
            f.range(t, b, bx, by, math.hypot(px - bx, py - by), 0.05 ** 2, 0.0, 0.02 ** 2, 0.0, 1.0)
    h = f.bank[0]
    i, j = h.slot[MAP_OFFSET[0]], h.slot[MAP_OFFSET[1]]
    assert j == i + 1
    assert 0.0 < h.P[i, i] <= 0.1 ** 2 + 1e-12 and 0.0 < h.P[j, j] <= 0.05 ** 2 + 1e-12
    assert set(f.bias()) == set(BEACONS)


def test_the_offset_is_off_by_default_and_bad_settings_are_refused():
    for variant in RANGE_VARIANTS:
        assert range_config(variant, RangeFilterConfig(), 0.21).map_offset_sigma == (0.0, 0.0)
    with pytest.raises(ValueError, match="map_offset"):
        RangeFilterConfig(map_offset_sigma=(-0.1, 0.1))
    with pytest.raises(ValueError, match="map_offset"):
        RangeFilterConfig(map_offset_sigma=(0.1, 0.1), map_offset_length=0.0)

"""The assisted range filter's map refused where it disagrees with its unassisted twin (RangeFilterConfig.twin_gate): a
map measured against a lead whose reference was off, sure of itself, pulls the assisted estimate off by the lead's
error; the gate keeps it near the twin, and a map that agrees is never refused."""

from __future__ import annotations

import math

import numpy as np

from assistloc_host.agent import estimators
from assistloc_host.agent.estimators import TWIN, EstimatorBank, RangeEstimator, range_config
from assistloc_host.localization import Beacon, BeaconTable, FusionConfig
from assistloc_host.ranging.error_map import CellSums, RangeErrorMap
from assistloc_host.ranging.range_filter import RangeFilterConfig

BEACONS = ((1, 0.0, 0.0, 2.5), (2, 8.0, 0.0, 2.5), (3, 8.0, 8.0, 2.5), (4, 0.0, 8.0, 2.5))
RANGE_SIGMA = 0.05  # m
LEAD_OFFSET = (0.25, -0.1)  # m: where the lead's reference was off while it mapped


def offset_map(d: tuple[float, float]) -> RangeErrorMap:
    """The map a lead measures with its reference off by d (no other error): in every cell the range error as
    from c + d, e = |c + d - b| - |c - b|, pooled from many samples (a small stated variance)."""
    m = RangeErrorMap()
    c = m.config.cell
    for bid, bx, by, bz in BEACONS:
        for ix in range(int(8.0 / c)):
            for iy in range(int(8.0 / c)):
                x, y = (ix + 0.5) * c, (iy + 0.5) * c
                e = (math.sqrt((x + d[0] - bx) ** 2 + (y + d[1] - by) ** 2 + bz ** 2)
                     - math.sqrt((x - bx) ** 2 + (y - by) ** 2 + bz ** 2))
                m.put_cell(str(bid), (ix, iy), CellSums(1e6, 1e6 * e, 1e6 * e * e, 50, 0.0, 1))
    m.fit_prior()
    return m


def estimator(error_map: RangeErrorMap | None, gate: float) -> RangeEstimator:
    beacons = BeaconTable(Beacon(*b) for b in BEACONS)
    return RangeEstimator(beacons, 0.0, (0.0, 0.0), RangeFilterConfig(stated_sigma=RANGE_SIGMA, twin_gate=gate),
                          math.radians(3.0) ** 2, error_map)


def drive(ests: list[RangeEstimator], seconds: float = 240.0, seed: int = 3) -> list[np.ndarray]:
    """A circle of 2.5 m about the square's centre, each input to every estimator in turn (the twin first); the
    position error of each at every range."""
    rng = np.random.default_rng(seed)
    v, w, dt = 0.3, 0.12, 0.1
    x, y, yaw = 4.0 + 2.5, 4.0, math.pi / 2
    for e in ests:
        e.start(0.0, (x, y, yaw), np.diag([0.05 ** 2, 0.05 ** 2, 0.05 ** 2]))
    errors: list[list[float]] = [[] for _ in ests]
    cov = np.diag([0.01 ** 2, 0.01 ** 2])
    for k in range(1, int(seconds / dt) + 1):
        t = k * dt
        x += v * dt * math.cos(yaw + 0.5 * w * dt)
        y += v * dt * math.sin(yaw + 0.5 * w * dt)
        yaw += w * dt
        vm, wm = v + rng.normal(0.0, 0.01), w + rng.normal(0.0, 0.01)
        heading = yaw + rng.normal(0.0, math.radians(3.0))
        bid, bx, by, bz = BEACONS[k % len(BEACONS)]
        r = math.sqrt((x - bx) ** 2 + (y - by) ** 2 + bz ** 2) + rng.normal(0.0, RANGE_SIGMA)
        for e, err in zip(ests, errors):
            e.odometry(t, vm, wm, cov)
            e.heading(t, heading)
            e.range(t, bid, r, RANGE_SIGMA ** 2)
            (ex, ey, _), _ = e.filter.pose()
            err.append(math.hypot(ex - x, ey - y))
    return [np.asarray(err) for err in errors]


def test_a_map_off_by_the_leads_error_is_refused_where_the_twin_disagrees_and_the_estimate_stays_near_the_twin():
    wrong = offset_map(LEAD_OFFSET)
    twin, plain, gated = estimator(None, 0.0), estimator(wrong, 0.0), estimator(wrong, 2.0)
    gated.twin = twin
    e_twin, e_plain, e_gated = (e[200:] for e in drive([twin, plain, gated]))  # after the first 20 s
    lead = math.hypot(*LEAD_OFFSET)
    # without the gate the client inherits the lead's error: the map's small variance outweighs every range
    assert np.sqrt(np.mean(e_plain ** 2)) > 0.7 * lead
    # with it, the corrections go unused where the two disagree: the twin's accuracy, not the lead's error
    # (here 0.019 m twin, 0.257 plain, 0.048 gated: the gate opens again once the two agree, and the map pulls)
    assert np.sqrt(np.mean(e_gated ** 2)) < 0.3 * lead
    assert np.sqrt(np.mean(e_gated ** 2)) < np.sqrt(np.mean(e_twin ** 2)) + 0.05
    assert gated.refused > 0 and plain.refused == 0


def test_a_map_that_agrees_is_never_refused_and_the_gated_filter_is_the_ungated_one():
    right = offset_map((0.0, 0.0))  # the lead's reference exact: every correction 0 with a small variance
    twin, plain, gated = estimator(None, 0.0), estimator(right, 0.0), estimator(right, 2.0)
    gated.twin = twin
    drive([twin, plain, gated], seconds=120.0)
    assert gated.refused == 0
    assert np.array_equal(gated.filter.pose()[0], plain.filter.pose()[0])
    assert np.array_equal(gated.filter.pose()[1], plain.filter.pose()[1])


def test_the_bank_gives_the_gated_assisted_variant_its_twin_and_feeds_the_twin_first(monkeypatch):
    beacons = BeaconTable(Beacon(*b) for b in BEACONS)
    right = offset_map((0.0, 0.0))

    def ranging(variant: str) -> RangeEstimator:
        config = range_config(variant, RangeFilterConfig(stated_sigma=RANGE_SIGMA), 0.2)
        return RangeEstimator(beacons, 0.0, (0.0, 0.0), config, 0.01, right if variant in TWIN else None)

    (gated_variant, twin_variant), = TWIN.items()
    variants = (gated_variant, "odom_mag_ranges", twin_variant)  # the gated variant listed before its twin
    off = EstimatorBank(variants, FusionConfig(), ranging)  # the default: no gate, no twin, the order as given
    assert off.ranging[gated_variant].twin is None and list(off.ranging) == list(variants)
    monkeypatch.setattr(estimators, "ASSISTED_TWIN_GATE", (2.0, 10.0))
    on = EstimatorBank(variants, FusionConfig(), ranging)
    assert on.ranging[gated_variant].filter.config.twin_gate == 2.0
    assert on.ranging[gated_variant].twin is on.ranging[twin_variant]
    assert list(on.ranging)[-1] == gated_variant  # after its twin, so that it compares with the twin's present

"""Per-beacon range-error map: GP accuracy and honest variance, blunders, lead pose uncertainty, SQLite."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistloc_host.ranging.error_map import RangeErrorMap, RangeErrorMapConfig
from assistloc_host.ranging.error_map_store import ErrorMapStore, ErrorMapStoreError


def field(x: float, y: float) -> float:
    """A detour zone (+0.3 m for 2 < x < 4) on a gentle gradient."""
    return 0.3 * (2.0 < x < 4.0) + 0.03 * y


def lead_survey(emap: RangeErrorMap, seed: int = 1, blunders: float = 0.05) -> None:
    """Lawnmower rows over 6 x 1.5 m, 0.05 m range noise, a share of +-0.5..2.5 m blunders."""
    rng = np.random.default_rng(seed)
    t = 0.0
    for row in range(6):
        xs = np.linspace(0.0, 6.0, 300)
        for x in (xs if row % 2 == 0 else xs[::-1]):
            px, py = x + rng.normal(0, 0.01), 0.3 * row + rng.normal(0, 0.01)
            e = field(px, py) + rng.normal(0.0, 0.05)
            if rng.random() < blunders:
                e += rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 2.5)
            emap.add_error("A", t, px, py, e, 0.05 ** 2)
            t += 0.08


def _on_path(emap: RangeErrorMap):
    pts = [(x, y) for x in np.linspace(0.2, 5.8, 40) for y in (0.1, 0.75, 1.4) if abs(x - 2) > 0.3 and abs(x - 4) > 0.3]
    got = np.array([emap.lookup("A", x, y) for x, y in pts])
    truth = np.array([field(x, y) for x, y in pts])
    return got[:, 0] - truth, got[:, 1]


def test_map_recovers_the_field_with_blunders_and_a_calibrated_variance():
    emap = RangeErrorMap()
    lead_survey(emap)
    emap.fit_prior()
    emap.rebuild()
    err, var = _on_path(emap)
    assert np.sqrt(np.mean(err ** 2)) < 0.03  # 5 % blunders of up to 2.5 m do not show
    z = err / np.sqrt(var)
    assert 0.5 < np.sqrt(np.mean(z ** 2)) < 2.0  # the stated variance is the error's, within a factor 2


def test_variance_grows_away_from_the_data_to_the_prior():
    emap = RangeErrorMap()
    lead_survey(emap, blunders=0.0)
    sd = [math.sqrt(emap.lookup("A", 3.0, y)[1]) for y in (0.75, 1.9, 2.5, 3.2, 5.0)]
    assert all(a < b for a, b in zip(sd, sd[1:-1]))
    assert sd[0] < 0.03 and sd[-1] == pytest.approx(emap.config.prior_sigma)
    assert emap.lookup("B", 3.0, 0.75) == (0.0, emap.config.prior_sigma ** 2)  # another beacon: no data


def test_lead_pose_uncertainty_along_the_beacon_direction_weighs_a_sample_down():
    """Two maps from the same pings: one lead sure of its pose, one unsure along the line to the beacon."""
    sure, unsure = RangeErrorMap(), RangeErrorMap()
    rng = np.random.default_rng(3)
    for k in range(30):
        x, y = 3.0 + 0.01 * k, 1.0
        r = math.hypot(x, y) + 0.2 + rng.normal(0, 0.05)
        ux, uy = x / math.hypot(x, y), y / math.hypot(x, y)
        along = 0.2 ** 2 * np.array([[ux * ux, ux * uy], [ux * uy, uy * uy]])
        sure.add("A", k * 0.1, x, y, 0.0, 0.0, r, 0.05 ** 2, pose_cov=np.eye(2) * 1e-6)
        unsure.add("A", k * 0.1, x, y, 0.0, 0.0, r, 0.05 ** 2, pose_cov=along)
    m_sure, v_sure = sure.lookup("A", 3.1, 1.0)
    m_unsure, v_unsure = unsure.lookup("A", 3.1, 1.0)
    assert m_sure == pytest.approx(0.2, abs=0.03)
    assert v_unsure > 3.0 * v_sure


def test_store_round_trip_versions_and_incompatible_config(tmp_path):
    emap = RangeErrorMap()
    lead_survey(emap, blunders=0.0)
    store = ErrorMapStore(tmp_path / "range.sqlite")
    v1 = store.sync(emap)
    assert v1 == emap.version and store.version == v1
    emap.add_error("A", 99.0, 10.0, 10.0, 0.5, 0.01)
    store.sync(emap)
    assert list(store.changed_since(v1)) == [("A", (50, 50))]
    store.close()
    again = ErrorMapStore(tmp_path / "range.sqlite")
    loaded = again.load()
    assert loaded.version == emap.version
    for x, y in ((1.0, 0.5), (3.0, 1.2), (5.5, 0.1), (10.05, 10.05), (20.0, 20.0)):
        assert loaded.lookup("A", x, y) == pytest.approx(emap.lookup("A", x, y))
    again.close()
    with pytest.raises(ErrorMapStoreError, match="holds a map"):
        ErrorMapStore(tmp_path / "range.sqlite", RangeErrorMapConfig(cell=0.1))
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(ErrorMapStoreError, match="not a range-error map database"):
        ErrorMapStore(tmp_path / "junk.sqlite")


def test_blunder_beyond_max_error_is_counted_and_dropped():
    emap = RangeErrorMap()
    assert not emap.add_error("A", 0.0, 1.0, 1.0, 5.0, 0.01)
    assert not emap.add_error("A", 0.0, 1.0, 1.0, float("nan"), 0.01)
    assert emap.rejected == 2 and not emap.cells.get("A")


def test_fitted_prior_falls_back_to_each_beacons_common_error_off_the_path():
    """Beacon A reads 0.12 m long everywhere the lead went, B 0.05 m short: off the path the fitted map predicts
    those offsets (a zero-mean one would predict 0 and make the corrected range jump there)."""
    emap = RangeErrorMap()
    rng = np.random.default_rng(4)
    for i in range(400):
        x = 0.1 + 5.8 * i / 400
        for b, e in (("A", 0.12), ("B", -0.05)):
            emap.add_error(b, float(i), x, 0.5, e + rng.normal(0.0, 0.02), 0.02 ** 2)
    assert abs(emap.lookup("A", 3.0, 6.0)[0]) < 1e-9  # zero mean before
    emap.fit_prior()
    for b, e in (("A", 0.12), ("B", -0.05)):
        far, near = emap.lookup(b, 3.0, 6.0), emap.lookup(b, 3.0, 0.5)
        assert abs(far[0] - e) < 0.01 and abs(near[0] - e) < 0.01, b
    assert emap.lookup("C", 3.0, 6.0)[0] == 0.0  # a beacon the lead never heard: no common error known


def _rows(emap: RangeErrorMap, rows: int, spacing: float, per_row: int, seed: int, errors: dict) -> None:
    """The lead driving `rows` straight rows along x (0-6 m), `spacing` apart: every beacon of errors (name -> the
    true error at x, y) measured at each point with 0.06 m of white noise, stated honestly."""
    rng = np.random.default_rng(seed)
    t = 0.0
    for row in range(rows):
        for x in np.linspace(0.0, 6.0, per_row):
            y = spacing * row
            for beacon, error in errors.items():
                emap.add_error(beacon, t, x, y, error(x, y) + rng.normal(0.0, 0.06), 0.06 ** 2)
            t += 0.1


def test_fitted_prior_keeps_a_constant_error_constant_and_a_zone_sharp():
    """Type-II ML per beacon: a beacon whose error is the same everywhere (plus noise) gets a small prior sigma, so
    its map does not follow the lead's noise; a beacon with a +0.4 m zone keeps a large one and maps the zone."""
    emap = RangeErrorMap()
    _rows(emap, 6, 0.3, 150, 5, {"flat": lambda x, y: -0.08, "zone": lambda x, y: 0.4 * (2.0 < x < 4.0)})
    fitted = emap.fit_prior()
    assert fitted["flat"][1] <= 0.02 < 0.15 <= fitted["zone"][1]
    flat = np.array([emap.lookup("flat", x, 0.75)[0] for x in np.linspace(0.3, 5.7, 30)])
    assert np.max(np.abs(flat + 0.08)) < 0.02  # the lead's 0.06 m noise does not show
    assert emap.lookup("zone", 3.0, 0.75)[0] > 0.35 and abs(emap.lookup("zone", 0.8, 0.75)[0]) < 0.05


def test_a_beacon_the_map_never_heard_gets_no_correction_and_no_added_uncertainty():
    """With no sample of a beacon the assisted filter must behave as the unassisted one for it: the GP prior
    (0.3 m) added to every range would only weaken it."""
    emap = RangeErrorMap()
    assert emap.correction("A", 1.0, 2.0) == (0.0, 0.0, math.inf)
    for i in range(20):
        assert emap.add_error("A", float(i), 0.5 + 0.1 * i, 1.0, 0.12, 0.01 ** 2)
    mean, var, length = emap.correction("A", 1.0, 1.0)
    assert abs(mean - 0.12) < 0.03 and 0.0 < var < 0.3 ** 2 and math.isfinite(length)
    assert emap.correction("B", 1.0, 1.0) == (0.0, 0.0, math.inf)


def test_no_correction_where_the_lead_never_mapped_even_with_a_fitted_trend():
    # a +0.2 m error (a far beacon's ranges over the racking) mapped in one corner only: the fitted constant trend
    # must not become a +0.2 m correction 10 m away, where nothing was measured
    emap = RangeErrorMap()
    rng = np.random.default_rng(4)
    for i in range(400):
        x, y = rng.uniform(0.0, 2.0), rng.uniform(0.0, 2.0)
        emap.add_error("7", float(i), x, y, 0.2 + rng.normal(0.0, 0.02), 0.02 ** 2)
    emap.fit_prior()
    near = emap.correction("7", 1.0, 1.0)
    assert near[0] == pytest.approx(0.2, abs=0.03) and near[1] > 0.0
    assert emap.lookup("7", 12.0, 12.0)[0] > 0.1  # the GP's prior mean (the fitted trend) out there ...
    assert emap.correction("7", 12.0, 12.0) == (0.0, 0.0, math.inf)  # ... is not applied


def _single_pass(noise: float, stated: float, blunders: float = 0.0, seed: int = 4) -> RangeErrorMap:
    """Four rows 1 m apart over 8 m, each driven once with a ping every 0.1 m (2 pings per 0.2 m cell, as a lead
    that drives past once): the field above, range noise `noise`, stated as `stated`, a share of late echoes."""
    rng = np.random.default_rng(seed)
    emap = RangeErrorMap()
    k = 0
    for y in (0.5, 1.5, 2.5, 3.5):
        for x in np.arange(0.0, 8.0, 0.1):
            e = field(x, y) + rng.normal(0.0, noise)
            if rng.random() < blunders:
                e += rng.uniform(0.3, 1.0)  # a late echo: always long
            emap.add_error("A", 0.4 * k, x, y, e, stated ** 2)
            k += 1
    return emap


def _z_rms_at_data(emap: RangeErrorMap) -> float:
    emap.fit_prior()
    pts = [(x, y) for x in np.arange(0.3, 7.7, 0.2) if abs(x - 2.0) > 0.3 and abs(x - 4.0) > 0.3
           for y in (0.5, 1.5, 2.5, 3.5)]
    z = [(emap.lookup("A", x, y)[0] - field(x, y)) / math.sqrt(emap.lookup("A", x, y)[1]) for x, y in pts]
    return float(np.sqrt(np.mean(np.square(z))))


def test_noise_scale_is_measured_from_repeat_samples_and_keeps_the_map_honest():
    """Range noise twice the stated: the scatter of the cells' repeat samples says so (scale ~4), robustly (5 %
    late echoes hardly move it), and the map's variance at its data is the error's again; stated right, the
    scale is 1 (never below)."""
    honest = _single_pass(0.05, 0.05)
    assert honest.noise_scale("A") < 1.6, honest.noise_scale("A")
    assert honest.noise_scale("B") == 1.0  # no data
    loud = _single_pass(0.10, 0.05)
    assert 2.5 < loud.noise_scale("A") < 7.0, loud.noise_scale("A")
    echoes = _single_pass(0.10, 0.05, blunders=0.05)  # a mean over the cells would take them at ~20
    assert 2.5 < echoes.noise_scale("A") < 8.0, echoes.noise_scale("A")
    assert _z_rms_at_data(loud) < 1.5
    unscaled = _single_pass(0.10, 0.05)
    unscaled.noise_scale = lambda channel: 1.0  # the stated noise as the map took it before
    assert _z_rms_at_data(unscaled) > 1.25 * _z_rms_at_data(loud)
    loud.add_error("A", 99.0, 1.01, 0.5, 5.0, 0.05 ** 2)  # a blunder beyond max_error: refused, nothing changes
    s = loud.noise_scale("A")
    for x in np.arange(0.01, 8.0, 0.1):  # a second pass, 0.3 m off the first: the cache follows the cells
        for y in (0.5, 1.5, 2.5, 3.5):
            loud.add_error("A", 100.0 + x, x, y, field(x, y) + 0.3, 0.05 ** 2)
    assert loud.noise_scale("A") > 1.5 * s


def test_a_reference_sliding_along_an_aisle_makes_no_sure_but_wrong_cells():
    """One pass along an aisle (y = 1, x 2..8) with the lead's reference slid 0.2 m back along it, the same for every
    ping (a scan match sliding between racking rows), and its stated covariance honest about it (0.15 m along, 1 cm
    across): the beacon down the aisle, whose ranges the slide lengthens by 0.2 m, gets no cell claiming that error
    as sure; the beacon across the aisle, whose ranges the slide hardly touches, is mapped as if the pose were
    exact. Pooled as independent pings, each with the slide's variance added, the down-aisle cells would state
    a few cm and be 0.2 m wrong (the rule `FingerprintConfig.reference_drift` turns on)."""
    emap = RangeErrorMap(RangeErrorMapConfig(max_pose_share=1.0))
    rng = np.random.default_rng(7)
    beacons = {"down": (20.0, 1.0), "across": (5.0, 40.0)}
    cov = np.diag([0.15 ** 2, 0.01 ** 2])
    for k, x in enumerate(np.linspace(2.0, 8.0, 400)):
        for b, (bx, by) in beacons.items():
            r = math.hypot(x - bx, 1.0 - by) + 0.1 + rng.normal(0.0, 0.05)  # a constant +0.1 m error (the truth)
            emap.add(b, 0.08 * k, x - 0.2, 1.0, bx, by, r, 0.05 ** 2, pose_cov=cov)
    emap.fit_prior()
    for x in (3.0, 5.0, 7.0):
        mean, var = emap.lookup("across", x - 0.2, 1.0)
        assert mean == pytest.approx(0.1, abs=0.03)
        if emap.covers("down", x - 0.2, 1.0):
            mean, var = emap.lookup("down", x - 0.2, 1.0)
            assert abs(mean - 0.1) < 2.0 * math.sqrt(var)


def test_a_store_reopened_with_an_admission_rule_keeps_its_map(tmp_path):
    """The pose-share rule decides which pings are mapped, not what the map is: a store written with the default
    config opens again with the rule set (the agent with the drift-widened reference) and holds what it held."""
    path = tmp_path / "r.sqlite"
    store = ErrorMapStore(path, RangeErrorMapConfig())
    emap = RangeErrorMap(store.config)
    for k in range(20):
        emap.add("101", 0.1 * k, 1.0 + 0.05 * k, 1.0, 5.0, 5.0, math.hypot(4.0 - 0.05 * k, 4.0) + 0.1, 0.05 ** 2)
    store.sync(emap)
    store.close()
    again = ErrorMapStore(path, RangeErrorMapConfig(max_pose_share=1.0))
    assert again.config.max_pose_share == 1.0
    assert again.load().lookup("101", 1.5, 1.0)[0] == pytest.approx(emap.lookup("101", 1.5, 1.0)[0])


class SteppedMap(RangeErrorMap):
    level_steps = True  # the option (off by default: measured mixed, docs/localization.md)


def _zone_error(x: float, y: float) -> float:
    """thesis-maze's beacon 0: 4.8 m above the receiver, x1.1 inside a 3 m circle around its foot, every range 1 %
    short (the air's speed of sound against the assumed one)."""
    d = math.sqrt(x * x + y * y + 4.8 ** 2)
    return d * (1.1 if x * x + y * y < 9.0 else 1.0) * 0.99 - d


def _zone_survey(emap: RangeErrorMap, seed: int = 1) -> None:
    """Lead rows 0.9 m apart over 9 x 9 m across the zone, 0.06 m range noise (the built-ins' GoT sigma)."""
    rng = np.random.default_rng(seed)
    t = 0.0
    for row, y in enumerate(np.arange(-4.5, 4.6, 0.9)):
        xs = np.linspace(-4.5, 4.5, 450)
        for x in (xs if row % 2 == 0 else xs[::-1]):
            px, py = x + rng.normal(0, 0.01), y + rng.normal(0, 0.01)
            emap.add_error("0", t, px, py, _zone_error(px, py) + rng.normal(0.0, 0.06), 0.06 ** 2)
            t += 0.08


def test_a_sharp_edged_zone_is_mapped_as_a_level_and_its_edge_as_uncertain():
    """A stationary GP must fit the 0.5 m step with a large sigma and a short length: it follows the lead's noise on
    either side, and at the edge it blurs the step with a variance that does not cover it. The level step maps
    both sides flat and states the edge's ambiguity."""
    emap = SteppedMap()
    _zone_survey(emap)
    emap.fit_prior()
    step = emap.hyper["0"][4]
    assert step is not None and step.delta == pytest.approx(0.5, abs=0.05)
    on_rows = [(x, y) for y in (0.0, 0.9, 1.8, -2.7) for x in np.linspace(-4.4, 4.4, 89)
               if abs(math.hypot(x, y) - 3.0) > 0.4]
    err = np.array([emap.correction("0", x, y)[0] - _zone_error(x, y) for x, y in on_rows])
    assert np.sqrt(np.mean(err ** 2)) < 0.015 and np.max(np.abs(err)) < 0.05  # the stationary GP: 0.020, 0.075 m
    edge = [(3.0 * math.cos(a) + dr * math.cos(a), 3.0 * math.sin(a) + dr * math.sin(a))
            for a in np.linspace(0.0, math.tau, 60, endpoint=False) for dr in (-0.15, -0.05, 0.05, 0.15)]
    got = np.array([emap.correction("0", x, y)[:2] for x, y in edge])
    z = (got[:, 0] - np.array([_zone_error(x, y) for x, y in edge])) / np.sqrt(got[:, 1])
    assert np.sqrt(np.mean(z ** 2)) < 2.0  # the stationary GP: 7.0


def test_no_level_step_in_noise_or_in_a_smooth_gradient():
    """Otsu's threshold splits any channel in two; scored on the levels the neighbours predict, a split of noise or
    of a plane predicts nothing and the BIC's charge keeps the map without it."""
    emap = SteppedMap()
    _rows(emap, 8, 0.4, 200, 6, {"flat": lambda x, y: -0.08, "plane": lambda x, y: 0.03 * x - 0.02 * y,
                                 "zone": lambda x, y: 0.3 * (2.0 < x < 4.0)})
    emap.fit_prior()
    assert emap.hyper["flat"][4] is None and emap.hyper["plane"][4] is None
    assert emap.hyper["zone"][4] is not None and emap.hyper["zone"][4].delta == pytest.approx(0.3, abs=0.03)
    assert RangeErrorMap.level_steps is False  # an option: measured mixed (docs/localization.md)

"""The assisted client's range-error budget (report/assisted.py): per beacon, the map's corrected residual against
its stated variance, and where the position error's top 5 % happens."""

from __future__ import annotations

import numpy as np

from assistloc_host.report.assisted import range_error_budget, worst_places

RANGE_SIGMA = 0.05


def _ranges(n: int, map_sigma: float, stated_sigma: float, seed: int = 1):
    """Beacon "A": a +0.3 m NLOS error the map corrects with an error of map_sigma while stating stated_sigma; beacon
    "B": line of sight, the map never heard it (no correction, variance 0)."""
    rng = np.random.default_rng(seed)
    beacon = np.array(["A"] * n + ["B"] * n)
    raw = np.concatenate([0.3 + rng.normal(0, RANGE_SIGMA, n), rng.normal(0, RANGE_SIGMA, n)])
    correction = np.concatenate([0.3 + rng.normal(0, map_sigma, n), np.zeros(n)])
    var = np.concatenate([np.full(n, stated_sigma ** 2), np.zeros(n)])
    return beacon, raw, correction, var


def test_an_honest_map_has_unit_z_and_an_overconfident_one_shows_it():
    honest = range_error_budget(*_ranges(4000, 0.1, 0.1), RANGE_SIGMA ** 2)
    sure = range_error_budget(*_ranges(4000, 0.1, 0.025), RANGE_SIGMA ** 2)
    assert abs(honest["A"]["z_rms"] - 1.0) < 0.05
    # (0.1^2 + 0.05^2) / (0.025^2 + 0.05^2) = 4: z RMS 2
    assert abs(sure["A"]["z_rms"] - 2.0) < 0.1
    a = honest["A"]
    assert a["covered"] == 1.0 and a["ranges"] == 4000
    assert abs(a["raw_mean_m"] - 0.3) < 0.01 and abs(a["corrected_mean_m"]) < 0.01
    assert a["covered_corrected_abs_m"] < a["covered_raw_abs_m"] / 2
    assert abs(a["map_sigma_median_m"] - 0.1) < 1e-9


def test_a_beacon_the_map_never_corrected_has_no_z_and_counts_as_uncovered():
    b = range_error_budget(*_ranges(500, 0.1, 0.1), RANGE_SIGMA ** 2)["B"]
    assert b["covered"] == 0.0 and "z_rms" not in b
    assert b["raw_mean_m"] == b["corrected_mean_m"]


def test_worst_places_name_the_cell_where_the_top_five_percent_happens():
    rng = np.random.default_rng(2)
    n = 10_000
    xy = np.column_stack([rng.uniform(0, 20, n), rng.uniform(0, 2, n)])
    err = rng.uniform(0.0, 0.1, n)
    corner = (xy[:, 0] >= 17.0) & (xy[:, 0] < 18.0) & (xy[:, 1] >= 1.0)
    err[corner] = 0.4  # about 2.5 % of the samples, all of them above every other
    out = worst_places(np.arange(n, dtype=float), err, xy)
    top = out["cells"][0]
    assert top["x_m"] == [17.0, 18.0] and top["y_m"] == [1.0, 2.0]
    assert all(type(v) is float for v in top["x_m"] + top["y_m"])  # JSON-ready
    assert 0.4 < top["share"] < 0.6 and top["mean_err_m"] == 0.4
    assert 0.09 < out["p95_m"] < 0.1

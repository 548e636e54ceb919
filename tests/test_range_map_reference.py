"""The range map's reference covariance per cell: what the lead stated its position's error was where it mapped
(its SLAM's drift included), pooled per cell, carried by tiles and the store, and the client's map-offset state
taking its variance from it (issue 12 item 3, consistency; docs/localization.md)."""

from __future__ import annotations

import math
import sqlite3
import struct
import zlib
from dataclasses import replace

import numpy as np
import pytest

from assistloc_host.agent.estimators import RANGE_VARIANTS, range_config
from assistloc_host.fingerprint import FingerprintConfig
from assistloc_host.ranging.error_map import CellSums, RangeErrorMap
from assistloc_host.ranging.error_map_store import ErrorMapStore
from assistloc_host.ranging.error_tiles import RangeTileFormatError, decode_range_tile, encode_range_tile
from assistloc_host.ranging.range_filter import RangeFilterConfig, RangeLocalizer
from test_range_map_offset import BEACONS, circle_drive


def test_a_cell_pools_its_samples_reference_covariance_as_it_pools_their_errors():
    """Weighted by each sample's information, as the errors are; the map's reference covariance at a place is the
    cells' of every channel near it (one lead pose per ping cycle), and none where no cell carries one."""
    m = RangeErrorMap()
    a, b = np.diag([0.04, 0.0001]), np.array([[0.01, 0.002], [0.002, 0.0004]])
    assert m.add_error("1", 0.0, 1.05, 1.05, 0.1, 0.05 ** 2, a)
    assert m.add_error("1", 0.1, 1.06, 1.06, 0.1, 0.10 ** 2, b)  # a quarter of the first one's weight
    c = m.cells["1"][(5, 5)]
    assert c.reference_cov == pytest.approx((0.8 * 0.04 + 0.2 * 0.01, 0.2 * 0.002, 0.8 * 0.0001 + 0.2 * 0.0004))
    assert m.reference_cov(1.1, 1.1) == pytest.approx(c.reference_cov)
    m.add_error("2", 0.2, 1.15, 1.15, 0.0, 0.05 ** 2, np.diag([0.0009, 0.0009]))  # another beacon, the next cell
    between = m.reference_cov(1.1, 1.1)
    assert 0.0009 < between[0] < c.reference_cov[0]  # both channels' cells, weighted by the kernel
    assert m.reference_cov(9.0, 9.0) is None  # beyond `support` length scales of any cell
    assert not m.add_error("1", 0.3, 1.0, 1.0, 0.0, 0.01, np.array([[0.01, 0.02], [0.02, 0.01]]))  # no covariance
    m.add_error("9", 0.4, 20.0, 20.0, 0.0, 0.01)
    assert m.reference_cov(20.0, 20.0) is None  # a sample without one (the magnetic map's, an old lead's)


def test_range_add_pools_the_shared_reference_covariance_and_weighs_by_the_stated_one():
    """RangeErrorMap.add: the sample's weight is the stated pose covariance's (main's), the cell's reference
    covariance the shared one when given, else the stated."""
    stated, shared = np.diag([1e-4, 1e-4]), np.diag([0.02, 1e-4])
    m, n = RangeErrorMap(), RangeErrorMap()
    m.add("1", 0.0, 3.0, 4.0, 0.0, 0.0, 5.1, 0.05 ** 2, stated, 0.0, shared)
    n.add("1", 0.0, 3.0, 4.0, 0.0, 0.0, 5.1, 0.05 ** 2, stated, 0.0)
    cm, cn = m.cells["1"][(15, 20)], n.cells["1"][(15, 20)]
    assert cm.as_tuple()[:6] == cn.as_tuple()[:6]
    assert cm.reference_cov == pytest.approx((0.02, 0.0, 1e-4))
    assert cn.reference_cov == pytest.approx((1e-4, 0.0, 1e-4))


def _cells() -> dict:
    return {(10, 20): CellSums(400.0, 20.0, 2.0, 3, 1.5, 7, 400.0 * 0.01, 400.0 * 0.001, 400.0 * 0.0004),
            (12, 21): CellSums(100.0, -3.0, 1.0, 1, 2.0, 9, 100.0 * 0.0025, 0.0, 100.0 * 0.0001)}


def test_a_tile_carries_the_reference_sums_and_a_tile_without_them_is_the_old_format():
    m = RangeErrorMap()
    payload = encode_range_tile(("101", (1, 2)), _cells(), m.config, 9)
    assert payload[:4] == b"ALR2"
    got = decode_range_tile(payload)
    assert {k: c.as_tuple() for k, c in got.cells.items()} == {k: c.as_tuple() for k, c in _cells().items()}
    plain = {k: CellSums(*c.as_tuple()[:6]) for k, c in _cells().items()}
    old = encode_range_tile(("101", (1, 2)), plain, m.config, 9)
    assert old[:4] == b"ALR1" and len(payload) - len(old) == 2 * 24
    assert all(c.as_tuple()[6:] == (0.0, 0.0, 0.0) for c in decode_range_tile(old).cells.values())


def test_a_tile_whose_reference_sums_are_no_covariance_is_refused():
    """Re-checksummed (a faulty lead): a negative variance, a correlation beyond one."""
    m = RangeErrorMap()
    body = bytearray(encode_range_tile(("101", (1, 2)), _cells(), m.config, 9)[:-4])
    first = 27 + 3  # header, beacon name: the first cell
    for off, value in ((46, -1.0), (54, 10.0)):  # sum w r_xx; sum w r_xy
        bad = bytearray(body)
        bad[first + off:first + off + 8] = struct.pack("<d", value)
        with pytest.raises(RangeTileFormatError, match="reference covariance"):
            decode_range_tile(bytes(bad) + struct.pack("<I", zlib.crc32(bytes(bad))))


def test_a_store_round_trips_the_reference_and_a_store_from_before_it_still_opens(tmp_path):
    m = RangeErrorMap()
    for k, c in _cells().items():
        m.put_cell("101", k, c)
    store = ErrorMapStore(tmp_path / "new.sqlite")
    store.sync(m)
    store.close()
    again = ErrorMapStore(tmp_path / "new.sqlite").load()
    assert {k: c.as_tuple() for k, c in again.cells["101"].items()} == {k: c.as_tuple() for k, c in _cells().items()}
    # a file as main wrote it: the cells' table without the reference columns
    old = tmp_path / "old.sqlite"
    ErrorMapStore(old).close()
    db = sqlite3.connect(old)
    db.execute("DROP TABLE range_cells")
    db.execute("CREATE TABLE range_cells (beacon TEXT NOT NULL, ix INTEGER NOT NULL, iy INTEGER NOT NULL, w REAL, "
               "we REAL, we2 REAL, n INTEGER, t REAL, version INTEGER, PRIMARY KEY (beacon, ix, iy)) WITHOUT ROWID")
    db.execute("INSERT INTO range_cells VALUES ('101', 10, 20, 400.0, 20.0, 2.0, 3, 1.5, 7)")
    db.execute("UPDATE meta SET value = '7' WHERE key = 'version'")
    db.commit()
    db.close()
    store = ErrorMapStore(old)
    loaded = store.load()
    assert loaded.cells["101"][(10, 20)].as_tuple() == (400.0, 20.0, 2.0, 3, 1.5, 7, 0.0, 0.0, 0.0)
    assert loaded.reference_cov(2.1, 4.1) is None
    loaded.put_cell("101", (12, 21), _cells()[(12, 21)])
    store.sync(loaded)
    store.close()
    assert ErrorMapStore(old).load().cells["101"][(12, 21)].as_tuple() == _cells()[(12, 21)].as_tuple()


def test_the_leads_range_sample_carries_its_slam_drift_whether_or_not_its_reference_is_widened():
    """The drift the SLAM's propagated covariance holds beyond its match covariance: in the sample's shared
    reference covariance always; in the weight's pose covariance only with `reference_drift` (main's samples
    otherwise)."""
    from test_agent_core import _ready

    drift = np.diag([0.04, 0.0001])
    for widened in (False, True):
        agent, _ = _ready(role="lead")
        agent.fingerprints.config = replace(agent.fingerprints.config, reference_drift=widened)
        assert agent.fingerprints.config.reference == FingerprintConfig().reference == "fused_slam"
        stated = np.array(agent._range_reference(1.0)[1])
        agent._slam_drift = drift
        _, cov, shared = agent._range_reference(1.0)
        assert np.allclose(cov, stated + drift if widened else stated)
        assert np.allclose(shared, stated + drift)


def _client(seed: int, offset: str) -> tuple[float, float, float]:
    """A client on a 3 m circle round (5, 5) for 120 s: odometry (white 2 % noise), a compass (1 deg), a range every
    0.2 s in turn (0.05 m), each corrected by a map that is right where its lead's reference was (x < 5, stated
    0.005 m) and off by (0.15, 0) m where it slid (x > 5, stated 0.15 m along x). `offset`: "off", "constant" (the
    slide's sigma everywhere) or "map" (the map's reference covariance where the range is corrected). (RMSE on the
    right side, on the left, mean position NEES) after the first 20 s."""
    rng = np.random.default_rng(seed)
    slide, sure = (0.15, 0.0), 0.005
    m = RangeErrorMap()
    for ix in range(5, 50):  # the map's reference statistic: one sample per cell and beacon
        for iy in range(5, 50):
            x, y = 0.2 * ix + 0.1, 0.2 * iy + 0.1
            cov = np.diag([slide[0] ** 2, sure ** 2]) if x > 5.0 else np.diag([sure ** 2, sure ** 2])
            for b in BEACONS:
                m.add_error(b, 0.0, x, y, 0.0, 0.05 ** 2, cov)
    sigma = (slide[0], sure) if offset == "constant" else (0.0, 0.0)
    f = RangeLocalizer(RangeFilterConfig(stated_sigma=0.05, map_offset_sigma=sigma,
                                         map_offset_from_map=offset == "map"))
    right, left, nees = [], [], []
    for t, x, y, ping in circle_drive(f, rng, (8.0, 5.0, math.pi / 2)):
        if ping is not None:
            b, bx, by, r = ping
            (px, py, _), _ = f.pose()
            d = math.hypot(px - bx, py - by)
            corr = -(px - bx) * slide[0] / d if px > 5.0 else 0.0  # e - u.d, e = 0, d the slide where it was
            ref = m.reference_cov(px, py)
            f.range(t, b, bx, by, r, 0.05 ** 2, corr, 0.02 ** 2, 0.0, 1.0, offset_var=(ref[0], ref[2]))
        if t > 20.0:
            (px, py, _), P = f.pose()
            e = np.array([px - x, py - y])
            (right if x > 5.0 else left).append(float(e @ e))
            nees.append(float(e @ np.linalg.solve(P[:2, :2], e)))
    return math.sqrt(float(np.mean(right))), math.sqrt(float(np.mean(left))), float(np.mean(nees))


def test_the_offset_state_takes_its_variance_from_the_map_where_the_range_is_corrected():
    """Without the offset the slid side's shared error is fused away: the filter sits near p - d, sure of it (three
    seeds: RMSE 0.065 m on the slid side, mean NEES 4.7). With the slide's sigma as a constant it no longer is
    (NEES 0.26) but gives up the map's absolute position on the good side too (0.018 m there); with the map's
    per-place covariance it is as unsure where the lead slid and keeps the good side (0.014 / 0.015 m, NEES 0.27)."""
    runs = {o: [_client(seed, o) for seed in range(3)] for o in ("off", "constant", "map")}
    (r_off, _, nees_off), (r_const, l_const, _), (r_map, l_map, nees_map) = (np.mean(runs[o], axis=0)
                                                                             for o in ("off", "constant", "map"))
    assert r_off > 0.3 * 0.15 and nees_off > 3.0  # the slide is in the estimate, and stated as sure
    assert nees_map < 1.5 and r_map < 0.5 * r_off
    assert r_map < r_const and l_map < 0.9 * l_const  # the good side: the map's absolute position kept


def test_the_offset_from_the_map_is_off_by_default():
    for variant in RANGE_VARIANTS:
        assert not range_config(variant, RangeFilterConfig(), 0.21).map_offset_from_map


def test_a_recording_keeps_the_reference_sums_and_one_from_before_them_replays_with_none():
    from assistloc_host.experiment.replay import _parse
    from assistloc_host.record import schemas as S

    cells = [("101", k, c) for k, c in _cells().items()]
    message = S.range_error_cells(3.0, "lead", cells)
    got = _parse("range_cells", {**message, "t": 3.0})
    assert [(b, k, c.as_tuple()) for b, k, c in got] == [(b, k, c.as_tuple()) for b, k, c in cells]
    for cell in message["cells"]:
        for key in ("wrxx", "wrxy", "wryy"):
            del cell[key]
    assert all(c.as_tuple()[6:] == (0.0, 0.0, 0.0) for _, _, c in _parse("range_cells", {**message, "t": 3.0}))

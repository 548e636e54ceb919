"""Fingerprint map behaviour: rejection, robustness, interpolation, tiles, thesis baseline."""
import math

import numpy as np
import pytest

from assistloc_host.fingerprint import (FingerprintConfig, FingerprintMap, ThesisBaselineFingerprint,
                                        TileFormatError, decode_tile, encode_tile)

COV = np.eye(2) * 1e-4


def filled(config=None, err=(0.3, -0.2), area=((0.0, 2.0), (0.0, 2.0)), n=3000, seed=0):
    rng = np.random.default_rng(seed)
    fmap = FingerprintMap(config or FingerprintConfig())
    for i in range(n):
        ref = np.array([rng.uniform(*area[0]), rng.uniform(*area[1])])
        fmap.add_sample(i * 0.1, ref - err + rng.normal(0, 0.02, 2), ref, COV)
    return fmap


def test_correction_recovers_a_constant_error_and_falls_off_outside():
    fmap = filled()
    c = fmap.correction(1.0, 1.0)
    assert c.dx == pytest.approx(0.3, abs=0.01) and c.dy == pytest.approx(-0.2, abs=0.01)
    assert c.confidence > 0.9
    edge, beyond, far = fmap.correction(2.3, 1.0), fmap.correction(2.55, 1.0), fmap.correction(5.0, 5.0)
    assert c.confidence > edge.confidence > beyond.confidence
    assert far.confidence == 0.0 and far.dx == 0.0 and far.dy == 0.0
    assert far.cov[0, 0] == pytest.approx(0.3 ** 2)
    assert np.trace(beyond.cov) > np.trace(c.cov)


def test_interpolation_fills_gaps_between_visited_cells():
    fmap = FingerprintMap()
    for k in range(40):                       # two lanes 0.4 m apart, nothing in between
        for y in (0.0, 0.4):
            fmap.add_sample(k, (k * 0.05 - 0.2, y + 0.1), (k * 0.05, y + 0.1), COV)
    mid = fmap.correction(1.0, 0.25)
    assert mid.confidence > 0.5 and mid.dx == pytest.approx(0.2, abs=1e-6)


def test_poor_reference_blunder_and_outlier_are_rejected():
    fmap = FingerprintMap()
    assert not fmap.add_sample(0, (0.0, 0.0), (0.2, 0.0), np.eye(2) * 0.2 ** 2)
    assert not fmap.add_sample(0, (0.0, 0.0), (4.0, 0.0), COV)
    for i in range(10):
        assert fmap.add_sample(i, (0.01, 0.01), (0.21, 0.01), COV)
    assert not fmap.add_sample(11, (-0.99, 0.01), (0.21, 0.01), COV)   # a GoT jump
    assert fmap.correction(0.21, 0.01).dx == pytest.approx(0.2, abs=1e-9)
    assert (fmap.counters.rejected_reference, fmap.counters.rejected_blunder,
            fmap.counters.rejected_outlier) == (1, 1, 1)


def test_a_cell_whose_error_changed_for_good_restarts():
    fmap = FingerprintMap()
    for i in range(10):
        fmap.add_sample(i, (0.01, 0.01), (0.21, 0.01), COV)
    for i in range(10):
        fmap.add_sample(20 + i, (-0.59, 0.01), (0.21, 0.01), COV)
    assert fmap.counters.restarted_cells == 1
    assert fmap.cells()[(2, 0)].mx == pytest.approx(0.8, abs=1e-9)


@pytest.mark.parametrize("bad", [(float("nan"), 0.0), (1.0,), "xy", None])
def test_bad_input_names_the_field(bad):
    with pytest.raises(ValueError, match="got_xy"):
        FingerprintMap().add_sample(0.0, bad, (0.0, 0.0), COV)


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="reference"):
        FingerprintConfig(reference="gps")
    with pytest.raises(ValueError, match="tile_size"):
        FingerprintConfig(tile_size=0.25, resolution=0.1)


def test_configurable_resolution_changes_the_cell_grid():
    fmap = FingerprintMap(FingerprintConfig(resolution=0.25, tile_size=2.0))
    fmap.add_sample(0, (0.3, 0.3), (0.55, 0.3), COV)
    assert list(fmap.cells()) == [(2, 1)]


def test_patch_adds_correction_and_covariances():
    fmap = filled()
    got_cov = np.eye(2) * 0.01
    fix = fmap.patch((0.7, 1.2), got_cov, prior_xy=(1.0, 1.0))
    c = fmap.correction(1.0, 1.0)
    assert (fix.x, fix.y) == (0.7 + c.dx, 1.2 + c.dy)
    assert np.allclose(fix.cov, got_cov + c.cov) and fix.confidence == c.confidence


def test_tile_roundtrip_and_replica_gives_the_same_corrections():
    lead = filled(area=((-1.0, 3.0), (-1.0, 3.0)))
    replica = FingerprintMap(lead.config)
    sizes = []
    for key in lead.tiles():
        payload = encode_tile(key, lead.tile_cells(key), lead.config, lead.tile_version(key))
        sizes.append(len(payload) / max(1, len(lead.tile_cells(key))))
        tile = decode_tile(payload)
        assert tile.key == key and tile.version == lead.tile_version(key) and tile.reference == "fused_slam"
        replica.replace_tile(tile.key, tile.cells)
    assert max(sizes) < 32
    for x, y in [(0.0, 0.0), (1.0, 2.0), (-0.95, 2.9), (2.04, 1.96)]:
        a, b = lead.correction(x, y), replica.correction(x, y)
        assert a.dx == pytest.approx(b.dx, abs=1e-4) and a.confidence == pytest.approx(b.confidence, rel=1e-3)


def test_corrupt_tiles_are_refused_with_a_reason():
    lead = filled()
    key = lead.tiles()[0]
    payload = bytearray(encode_tile(key, lead.tile_cells(key), lead.config, 5))
    with pytest.raises(TileFormatError, match="too short"):
        decode_tile(b"ALT1")
    payload[40] ^= 0xFF
    with pytest.raises(TileFormatError, match="checksum"):
        decode_tile(bytes(payload))


def test_thesis_baseline_tolerance_weight_and_holes():
    th = ThesisBaselineFingerprint(tolerance=0.2, s=400.0)
    assert not th.add_sample(0, (1.0, 1.0), (1.15, 1.1))                     # below tolerance: not stored
    assert th.add_sample(0, (1.0, 1.0), (1.5, 1.1))
    ex, ey = th.correction(1.5, 1.1)
    assert ex == pytest.approx(0.5 * math.exp(-(0.25 + 0.01) / 400.0)) and ey == 0.0
    th.add_sample(1, (0.9, 1.0), (1.52, 1.12))                               # same cell, larger error
    assert th.correction(1.5, 1.1)[0] == pytest.approx(ex)                   # the smaller one is kept
    assert th.correction(3.0, 3.0) is None and th.patch((3.0, 3.0)) == (3.0, 3.0)


def test_a_lone_blunder_does_not_spread_to_the_neighbourhood():
    fm = FingerprintMap(FingerprintConfig())
    cov = np.eye(2) * 1e-4
    # The lead drives along y = 0 and measures a smooth 0.15 m error everywhere, one fix every 0.1 m.
    for i in range(40):
        x = 0.05 + 0.1 * i
        assert fm.add_sample(i * 0.4, (x - 0.15, 0.0), (x, 0.0), cov)
    before = fm.correction(2.0, 0.0)
    # A 1.3 m blunder lands at an unvisited cell beside the path: refused, the corrections stay put.
    assert not fm.add_sample(20.0, (2.05 + 0.9, 0.15 - 0.9), (2.05, 0.15), cov)
    assert fm.counters.rejected_outlier == 1
    after = fm.correction(2.0, 0.0)
    assert math.hypot(after.dx - before.dx, after.dy - before.dy) < 1e-9
    assert abs(after.dx - 0.15) < 0.01
    # The same error seen again and again is real (the world changed there): it is learnt after all.
    for k in range(8):
        fm.add_sample(30.0 + k, (2.05 + 0.9, 0.15 - 0.9), (2.05, 0.15), cov)
    cell = fm.cells()[fm.cell_key(2.05, 0.15)]
    assert abs(cell.mx + 0.9) < 1e-6 and abs(cell.my - 0.9) < 1e-6
    assert fm.correction(2.05, 0.15).dx < before.dx - 0.1

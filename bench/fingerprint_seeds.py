"""Fingerprint patching on the synthetic thesis-maze GoT world over several world seeds: the spread the bounds in
tests/test_fingerprint_accuracy.py are set against (GoT-keyed and reference-keyed maps, the thesis baseline).

Run: .venv/bin/python bench/fingerprint_seeds.py [--json OUT] [--seeds 1 2 3]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the scenario of the test

from test_fingerprint_accuracy import PRIOR_STD, REF_STD, build, reductions  # noqa: E402

from assistloc_host.fingerprint import FingerprintConfig, ThesisBaselineFingerprint  # noqa: E402
from assistloc_host.fingerprint.synthetic import (CLIENT_START, CLIENT_WAYPOINTS, FaultyBeaconWorld,  # noqa: E402
                                                  lawnmower, route)


def one_seed(seed: int) -> dict:
    """The test's fixture with another seed (the same draws in the same order)."""
    rng = np.random.default_rng(seed)
    world = FaultyBeaconWorld(range_noise=0.01)
    lead = route(lawnmower((-2.5, 6.5), (-4.5, 4.5), 0.4), 0.02)
    lead_got = world.fixes(lead, rng)
    lead_ref = lead + rng.normal(0.0, REF_STD, lead.shape)
    client = route([CLIENT_START] + CLIENT_WAYPOINTS, 0.04)
    client_got = world.fixes(client, rng)
    client_prior = client + rng.normal(0.0, PRIOR_STD, client.shape)
    got_map = build(FingerprintConfig(key_by="got"), lead_got, lead_ref)
    got_patched = np.array([got_map.patch(g, np.eye(2) * 0.01)[:2] for g in client_got])
    ref_map = build(FingerprintConfig(key_by="reference"), lead_got, lead_ref)
    fixes = [ref_map.patch(g, np.eye(2) * 0.01, p) for g, p in zip(client_got, client_prior)]
    ref_patched = np.array([(f.x, f.y) for f in fixes])
    thesis = ThesisBaselineFingerprint(tolerance=0.2, s=400.0)
    for i, (g, r) in enumerate(zip(lead_got, lead_ref)):
        thesis.add_sample(i * 0.08, g, r)
    thesis_patched = np.array([thesis.patch(g) for g in client_got])
    err = ref_patched - client
    m2 = np.array([e @ np.linalg.solve(f.cov, e) for e, f in zip(err, fixes)])
    out = {"seed": seed}
    for name, patched in (("got_keyed", got_patched), ("reference_keyed", ref_patched), ("thesis", thesis_patched)):
        zone, whole = reductions(world, client, client_got, patched)
        out[name] = {"zone_reduction": round(float(zone), 4), "route_reduction": round(float(whole), 4)}
    out["reference_keyed"]["cov_coverage_95"] = round(float(np.mean(m2 < 5.99)), 4)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(1, 13)))
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        rows.append(one_seed(seed))
        print(json.dumps(rows[-1]), flush=True)
    summary = {}
    for name in ("got_keyed", "reference_keyed", "thesis"):
        for k in ("zone_reduction", "route_reduction"):
            v = [r[name][k] for r in rows]
            summary[f"{name}.{k}"] = {"min": min(v), "max": max(v), "mean": round(float(np.mean(v)), 4)}
    print(json.dumps(summary, indent=1))
    if args.json:
        write_json(args.json, {"seeds": rows, "summary": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())

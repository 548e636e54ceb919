"""Where two of the honest worlds' default magnitudes come from (docs/scenarios.md, honest sources): the building's
magnetic anomaly (std and correlation length) measured on public indoor recordings, and the systematic wheel
errors of a real small differential-drive robot fitted against its motion-capture ground truth.

    git clone https://github.com/manonkok/1d-magnetic-field-slam /tmp/mag     # Kok & Solin 2024, iPad + ARKit
    git clone https://github.com/sousarbarb/optiodom /tmp/odo                  # Sousa et al. 2022, OptiOdom
    PYTHONPATH=host:protocol .venv/bin/python bench/world_magnitudes.py --magnetic /tmp/mag/data \
        --odometry /tmp/odo/data/diff --json bench/out/world_magnitudes.json

Without the data directories it says so and writes nothing (the data are not part of the project).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

import numpy as np
from scipy.io import loadmat

# OptiOdom sets whose effective wheelbase fits +18-23 %, five times every other set: not the nominal configuration
# their metadata names (the same session also ran deliberately changed wheel and base sizes).
ODOMETRY_OUTLIERS = frozenset({"250620202104", "250620202251", "250620202317", "250620202345"})


def anomaly_stats(field: np.ndarray, steps: np.ndarray, grid: float = 0.05, lags: int = 200) -> tuple[float, float]:
    """(std of |B|, correlation length) along a path: |B| resampled on distance travelled; the length is the lag at
    which its autocorrelation falls below exp(-1/2), one l of a squared-exponential kernel."""
    strength = np.linalg.norm(field, axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(steps[:, 0], steps[:, 1]))])
    moved = np.concatenate([[True], np.diff(s) > 1e-6])
    v = np.interp(np.arange(0.0, s[-1], grid), s[moved], strength[moved])
    v = v - v.mean()
    ac = np.array([np.mean(v[:len(v) - j] * v[j:]) for j in range(lags)]) / np.mean(v * v)
    return float(strength.std()), grid * float(np.argmax(ac < math.exp(-0.5)))


def wheel_fit(runs: list[np.ndarray], diameter: float, base: float, counts_per_rev: float) -> tuple[float, float, float]:
    """(right radius factor, left radius factor, effective wheelbase factor) by linear least squares of the
    ground-truth forward travel and heading change per odometry cycle on the nominal wheel travels:
    ds = (kR dR + kL dL) / 2, dtheta = (kR dR - kL dL) / b."""
    a, ds, h, dth = [], [], [], []
    for run in runs:
        _, x, y, th, ticks_r, ticks_l = run.T
        d_r, d_l = (ticks * math.pi * diameter / counts_per_rev for ticks in (ticks_r[1:], ticks_l[1:]))
        turn = np.remainder(np.diff(th) + math.pi, 2 * math.pi) - math.pi
        mid = th[:-1] + turn / 2
        a.append(np.column_stack([d_r, d_l]) / 2)
        ds.append(np.diff(x) * np.cos(mid) + np.diff(y) * np.sin(mid))
        h.append(np.column_stack([d_r, -d_l]))
        dth.append(turn)
    k_r, k_l = np.linalg.lstsq(np.vstack(a), np.concatenate(ds), rcond=None)[0]
    c_r, c_l = np.linalg.lstsq(np.vstack(h), np.concatenate(dth), rcond=None)[0]
    return float(k_r), float(k_l), float(0.5 * (k_r / c_r + k_l / c_l) / base)


def _metadata(path: Path) -> dict[str, list[str]]:
    rows = (line.split(",") for line in path.read_text().splitlines() if line.strip())
    return {r[0]: [v for v in r[1:] if v] for r in rows}


def magnetic_figures(data: Path) -> dict:
    out = {}
    for mat in sorted(data.glob("*.mat")):
        d = loadmat(mat)
        std, ell = anomaly_stats(d["m"], d["dPos"])
        out[mat.stem] = {"strength_std_uT": std, "correlation_length_m": ell,
                         "path_m": float(np.hypot(d["dPos"][:, 0], d["dPos"][:, 1]).sum())}
    return out


def odometry_figures(data: Path) -> dict:
    out = {}
    for meta_path in sorted(data.glob("*/*/*_metadata.csv")):
        meta = _metadata(meta_path)
        set_id = meta_path.parent.name
        base, diameter = float(meta["Li"][0]), float(meta["Di"][0])
        if set_id in ODOMETRY_OUTLIERS or (base, diameter) != (0.2, 0.084):
            continue
        runs = [np.loadtxt(p, delimiter=",") for p in sorted(meta_path.parent.glob(f"{set_id}_run-[0-9][0-9].csv"))]
        k_r, k_l, k_b = wheel_fit(runs, diameter, base, float(meta["ngear"][0]) * float(meta["encRes"][0]))
        out[set_id] = {"path": meta_path.parent.parent.name, "radius_right": k_r, "radius_left": k_l,
                       "wheelbase": k_b}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--magnetic", type=Path, help="data/ of a 1d-magnetic-field-slam checkout")
    ap.add_argument("--odometry", type=Path, help="data/diff/ of an optiodom checkout")
    ap.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    args = ap.parse_args()
    if not (args.magnetic and args.odometry and args.magnetic.is_dir() and args.odometry.is_dir()):
        print("world_magnitudes: give --magnetic and --odometry data directories (see the docstring); nothing done")
        return 0
    mag, odo = magnetic_figures(args.magnetic), odometry_figures(args.odometry)
    for name, f in mag.items():
        print(f"magnetic {name}: |B| std {f['strength_std_uT']:.2f} uT, correlation length "
              f"{f['correlation_length_m']:.2f} m over {f['path_m']:.0f} m")
    for name, f in odo.items():
        print(f"odometry {f['path']} {name}: radius right x{f['radius_right']:.4f} left x{f['radius_left']:.4f}, "
              f"wheelbase x{f['wheelbase']:.4f}")
    radii = [f[k] for f in odo.values() for k in ("radius_right", "radius_left")]
    bases = [f["wheelbase"] for f in odo.values()]
    squares = [f["wheelbase"] for f in odo.values() if f["path"] == "square"]
    summary = {
        "strength_std_uT_range": [min(f["strength_std_uT"] for f in mag.values()),
                                  max(f["strength_std_uT"] for f in mag.values())],
        "correlation_length_m_range": [min(f["correlation_length_m"] for f in mag.values()),
                                       max(f["correlation_length_m"] for f in mag.values())],
        "radius_factor_range": [min(radii), max(radii)], "wheelbase_factor_range": [min(bases), max(bases)],
        "square_wheelbase_factor_range": [min(squares), max(squares)], "odometry_sets": len(odo)}
    print(json.dumps(summary, indent=1))
    if args.json:
        write_json(args.json, {"magnetic": mag, "odometry": odo, "summary": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Pose-graph micro-benchmark: milliseconds per Gauss-Newton step of PoseGraph on a realistic graph.

    PYTHONPATH=host:protocol .venv/bin/python bench/pose_graph_step.py [--json bench/out/pose_graph_step.json]
        [--log intel [--seed 7]] [--steps 20] [--repeats 3]

The graph is either synthetic (default): a seeded drifting walk of 906 keyframes on a 10 m x 10 m floor with, per
keyframe, a chain edge and an odometry edge to the previous one (as the lead's Slam adds them) and robust loop
closures between revisits, 2,021 edges in all (intel seed 7's final graph: 906 / 2,029); or, with --log, the final
graph of a real run: the Radish log in ../shared/data/carmen/ degraded by ../shared/tools/carmen_bench.py (seed 7)
and run through run_log, saved once as plain arrays to bench/out/pose_graph_<log>_seed<seed>.npz and reused.

Each repeat starts a solve of a fresh copy of the graph with tol = 0 (never converged, so every step is a full
step) and --steps iterations per phase (with the last scales, then with the DCS scales re-evaluated), and times
each solve_steps(1) call: wall and CPU time (the fairer figure on a shared machine). The first step of a solve
also builds what the solve reuses (cpu_ms_first_step_median).
Also printed: the solution after the steps, so two versions of PoseGraph can be compared for identical results.
"""

from __future__ import annotations

import argparse
import math
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _json_out import write_json  # bench/, the script's own folder

import numpy as np

from assistloc_host.slam.geometry import compose, relative
from assistloc_host.slam.pose_graph import PoseGraph

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / ".." / "shared" / "data" / "carmen"
TOOL = ROOT / ".." / "shared" / "tools" / "carmen_bench.py"
OUT = ROOT / "bench" / "out"


def synthetic_arrays(seed: int, n: int = 906, closures: int = 211) -> dict:
    """A drifting walk of n keyframes 0.25 m apart bouncing in a 10 m box, two edges per step (chain and
    odometry, their noise of the Slam's sigmas), and `closures` robust edges between keyframes within 1 m of each
    other that lie at least 30 keyframes apart, measured from the truth (a tenth of them 1 m wrong: aliases)."""
    rng = np.random.default_rng(seed)
    truth = [np.zeros(3)]
    for _ in range(n - 1):
        p = truth[-1]
        yaw = p[2] + rng.normal(0.0, 0.3)
        step = np.array([p[0] + 0.25 * math.cos(yaw), p[1] + 0.25 * math.sin(yaw), yaw])
        if not (-5.0 < step[0] < 5.0 and -5.0 < step[1] < 5.0):
            yaw += math.pi / 2
            step = np.array([p[0] + 0.25 * math.cos(yaw), p[1] + 0.25 * math.sin(yaw), yaw])
        truth.append(step)
    truth = np.array(truth)
    chain_sd, odo_sd = np.array([0.02, 0.02, 0.005]), np.array([0.05, 0.05, 0.02])
    ii, jj, z, om, robust = [], [], [], [], []
    est = [truth[0]]
    for k in range(1, n):
        rel = relative(truth[k - 1], truth[k])
        for sd in (chain_sd, odo_sd):
            ii.append(k - 1)
            jj.append(k)
            z.append(rel + rng.normal(0.0, sd))
            om.append(np.diag(1.0 / sd ** 2))
            robust.append(False)
        est.append(compose(est[-1], z[-1]))
    near = np.hypot(*(truth[:, None, :2] - truth[None, :, :2]).transpose(2, 0, 1)) < 1.0
    pairs = np.argwhere(np.triu(near, 30))
    pick = rng.choice(len(pairs), size=min(closures, len(pairs)), replace=False)
    loop_sd = np.array([0.03, 0.03, 0.01])
    for c, p in enumerate(sorted(pick)):
        i, j = pairs[p]
        rel = relative(truth[i], truth[j]) + rng.normal(0.0, loop_sd)
        if c % 10 == 0:
            rel[0] += 1.0
        ii.append(i)
        jj.append(j)
        z.append(rel)
        om.append(np.diag(1.0 / loop_sd ** 2))
        robust.append(True)
    return {"nodes": np.array(est), "ii": np.array(ii), "jj": np.array(jj), "z": np.array(z), "om": np.array(om),
            "robust": np.array(robust), "scales": np.ones(len(ii))}


def real_arrays(log: str, seed: int) -> dict:
    """The final pose graph of `log` degraded with `seed` through run_log, from its cache when there is one."""
    cache = OUT / f"pose_graph_{log}_seed{seed}.npz"
    if cache.exists():
        return dict(np.load(cache))
    from assistloc_host.commands.slam import run_log  # only here: it pulls in the whole SLAM command
    matches = sorted(DATA.glob(f"{log}*.log.gz"))
    if not matches:
        raise SystemExit(f"pose_graph_step: no log {log}*.log.gz in {DATA}")
    with tempfile.TemporaryDirectory() as tmp:
        deg, ref = Path(tmp) / "deg.log", Path(tmp) / "ref.csv"
        subprocess.run([sys.executable, str(TOOL), "degrade", str(matches[0]), str(deg), str(ref),
                        "--seed", str(seed)], check=True)
        slam = run_log(deg)[0]
    slam.finish()
    g = slam.graph
    arrays = {"nodes": np.array(g.nodes), "ii": np.array([e[0] for e in g.edges]),
              "jj": np.array([e[1] for e in g.edges]), "z": np.array([e[2] for e in g.edges]),
              "om": np.array([e[3] for e in g.edges]), "robust": np.array(g.robust, bool),
              "scales": np.array(g.scales)}
    OUT.mkdir(parents=True, exist_ok=True)
    np.savez(cache, **arrays)
    return arrays


def build(arrays: dict) -> PoseGraph:
    """A PoseGraph of the arrays through the public API (so any version of PoseGraph can load them)."""
    g = PoseGraph()
    for p in arrays["nodes"]:
        g.add_node(p)
    for i, j, z, om, r in zip(arrays["ii"], arrays["jj"], arrays["z"], arrays["om"], arrays["robust"]):
        g.add_edge(int(i), int(j), z, om, robust=bool(r))
    g.scales[:] = arrays["scales"]
    return g


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=OUT / "pose_graph_step.json")
    ap.add_argument("--log", help="a real log's final graph (name prefix in ../shared/data/carmen/)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--steps", type=int, default=20, help="Gauss-Newton iterations per phase of each timed solve")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    arrays = real_arrays(args.log, args.seed) if args.log else synthetic_arrays(args.seed)
    wall, cpu, first = [], [], []
    for _ in range(args.repeats):
        g = build(arrays)
        g.start_solve(iterations=args.steps, tol=0.0)
        start, done = len(cpu), False
        while not done:
            t0, c0 = time.perf_counter(), time.process_time()
            done = g.solve_steps(1)
            wall.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
        first.append(cpu[start])
    sol = g.solution
    out = {
        "machine": platform.processor() or platform.machine(),
        "graph": f"{args.log} seed {args.seed}" if args.log else f"synthetic seed {args.seed}",
        "nodes": len(arrays["nodes"]), "edges": len(arrays["ii"]), "robust_edges": int(arrays["robust"].sum()),
        "steps": len(wall),
        "ms_per_step_median": round(float(np.median(wall)), 3),
        "ms_per_step_min": round(float(np.min(wall)), 3),
        "cpu_ms_per_step_median": round(float(np.median(cpu)), 3),
        "cpu_ms_per_step_min": round(float(np.min(cpu)), 3),
        "cpu_ms_first_step_median": round(float(np.median(first)), 3),
        "solution_sum": float(np.abs(sol).sum()),
        "solution_last": [float(v) for v in sol[-1]],
    }
    print(out)
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

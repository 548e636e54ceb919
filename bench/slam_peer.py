"""The Karto-style peer of issue 13 on the real lidar logs: OpenKarto's correlative scan matcher and a GTSAM graph.

    /tmp/peervenv/bin/python bench/slam_peer.py [--json bench/out/slam_peer.json] [--only intel] [--data DIR]
        [--keep DIR]   (with PYTHONPATH=host:protocol:bench)

Needs the optional extra `peer` (PyPI `karto-scanmatcher`, `gtsam`), kept out of `make setup`'s venv: a separate
venv with the project's dependencies and those two (`pip install -e '.[peer]'`). It reads the log `bench/slam_real.py`
reads (`carmen_bench.py degrade`, seed 7), scores with the same `carmen_bench.py score` and `map_error`, and writes
per log ate_m, rel_trans_m, rel_rot_deg, loop_closures, ms_per_scan_median. --keep writes each log's reference and
trajectory CSVs to DIR.

The pipeline is OpenKarto's Mapper (ros-perception/open_karto, src/Mapper.cpp at 3ef9f6b: Mapper::Process,
MapperGraph::AddEdges / LinkNearChains / TryCloseLoop / FindPossibleLoopClosure, MapperSensorManager::AddRunningScan)
in Python around the package's matcher (the package binds only ScanMatcher::MatchScan, safijari/karto-scanmatcher-
python), with Karto's default parameters (KARTO below); Karto's SPA back end is replaced by GTSAM Levenberg-Marquardt
over the same edges, each with the matcher's covariance. Karto's ComputeWeightedMean of a scan's link means is kept.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import platform
import shutil
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from assistloc_host.slam.geometry import compose, relative

ROOT = Path(__file__).resolve().parent.parent
PEER_PACKAGES = {"karto_scanmatcher": "karto-scanmatcher", "gtsam": "gtsam"}

# OpenKarto Mapper::InitializeParameters defaults (src/Mapper.cpp) and LaserRangeFinder's RangeThreshold (Karto.h).
# The variance penalties are the stored values (0.3 m and 20 degrees squared), which ScanMatcher divides by.
KARTO = {
    "minimum_travel_distance": 0.2, "minimum_travel_heading": math.radians(10),
    "scan_buffer_size": 70, "scan_buffer_maximum_scan_distance": 20.0,
    "link_match_minimum_response_fine": 0.8, "link_scan_maximum_distance": 10.0,
    "loop_search_maximum_distance": 4.0, "loop_match_minimum_chain_size": 10,
    "loop_match_maximum_variance_coarse": 0.4 ** 2,
    "loop_match_minimum_response_coarse": 0.8, "loop_match_minimum_response_fine": 0.8,
    "correlation_search_space_dimension": 0.3, "correlation_search_space_resolution": 0.01,
    "correlation_search_space_smear_deviation": 0.03,
    "loop_search_space_dimension": 8.0, "loop_search_space_resolution": 0.05,
    "loop_search_space_smear_deviation": 0.03,
    "distance_variance_penalty": 0.3 ** 2, "angle_variance_penalty": math.radians(20) ** 2,
    "fine_search_angle_offset": math.radians(0.2), "coarse_search_angle_offset": math.radians(20),
    "coarse_angle_resolution": math.radians(2), "minimum_angle_penalty": 0.9, "minimum_distance_penalty": 0.5,
    "use_response_expansion": False, "range_threshold": 12.0, "maximum_range": 80.0,
    # Not Karto's: one more solve after the last scan, so the links made since the last closure count too (Karto
    # solves only when it closes a loop)
    "final_solve": False,
}


def missing_peer_packages() -> str | None:
    """One line naming the peer's packages that are not importable and how to install them; None if all are."""
    gone = [pip for mod, pip in PEER_PACKAGES.items() if importlib.util.find_spec(mod) is None]
    if not gone:
        return None
    return (f"slam_peer: {' and '.join(gone)} not importable in {sys.executable}; the peer runs in a venv of its own: "
            f"python3 -m venv /tmp/peervenv && /tmp/peervenv/bin/pip install -e '.[peer]' (not in make setup's venv)")


def karto_ranges(ranges: np.ndarray, maximum_range: float) -> list[float]:
    """Our scan's ranges (0 = no return) for Karto: a missing return as the laser's maximum range, what a raw log
    gives it. (Karto's matcher uses every reading, not only those within the range threshold, GetPointReadings'
    default; one at the maximum range falls off its correlation grid and scores nothing.)"""
    r = np.asarray(ranges, float)
    return np.where(r > 0, r, maximum_range).tolist()


def local_barycenter(angles: np.ndarray, ranges: np.ndarray, range_threshold: float) -> np.ndarray:
    """Mean of the scan's kept points in the sensor frame (Karto's reference pose with UseScanBarycenter); the
    origin when none is kept."""
    keep = (ranges > 0) & (ranges <= range_threshold)
    if not keep.any():
        return np.zeros(2)
    return np.array([np.mean(ranges[keep] * np.cos(angles[keep])), np.mean(ranges[keep] * np.sin(angles[keep]))])


def loop_chain(positions: np.ndarray, center: np.ndarray, near_linked: set[int], start: int, max_distance: float,
               min_chain: int) -> tuple[list[int], int]:
    """Karto's FindPossibleLoopClosure from index `start`: the next run of consecutive scans within max_distance of
    center, none linked to the scan nearby (a linked one restarts the run), at least min_chain long. Returns the
    chain (empty when none) and where the next search starts."""
    chain: list[int] = []
    d2 = max_distance ** 2 + 1e-9
    i = start
    while i < len(positions):
        if float(np.sum((positions[i] - center) ** 2)) < d2:
            if i in near_linked:
                chain = []
            else:
                chain.append(i)
        elif len(chain) >= min_chain:
            return chain, i + 1
        else:
            chain = []
        i += 1
    return chain, i  # Karto returns the run that reaches the last scan whatever its length


def weighted_mean(means: list[np.ndarray], covs: list[np.ndarray]) -> np.ndarray:
    """Karto's ComputeWeightedMean: positions weighted by the inverse covariances, the heading the circular mean."""
    inv = [np.linalg.inv(c) for c in covs]
    total = np.linalg.inv(sum(inv))
    acc = sum((total @ w) @ m for w, m in zip(inv, means))
    th = math.atan2(np.mean([math.sin(m[2]) for m in means]), np.mean([math.cos(m[2]) for m in means]))
    return np.array([acc[0], acc[1], th])


@dataclass
class Node:
    scan: object  # karto_scanmatcher.LocalizedRangeScan
    odom: np.ndarray  # sensor odometry pose
    bary: np.ndarray  # barycenter in the sensor frame
    edges: set[int] = field(default_factory=set)

    @property
    def pose(self) -> np.ndarray:
        p = self.scan.corrected_pose
        return np.array([p.x, p.y, p.yaw])

    def reference(self) -> np.ndarray:
        p = self.pose
        c, s = math.cos(p[2]), math.sin(p[2])
        return np.array([p[0] + c * self.bary[0] - s * self.bary[1], p[1] + s * self.bary[0] + c * self.bary[1]])


class KartoPeer:
    """OpenKarto's Mapper: sequential matching against a running buffer, near-chain links, loop-closure chain search,
    a pose graph (GTSAM, Levenberg-Marquardt) solved after each closure."""

    def __init__(self, params: dict = KARTO) -> None:
        import gtsam
        import karto_scanmatcher as ks
        self.ks, self.gtsam, self.p = ks, gtsam, params
        self.seq = ks.Wrapper(self._matcher(params["correlation_search_space_dimension"],
                                            params["correlation_search_space_resolution"],
                                            params["correlation_search_space_smear_deviation"]))
        self.loop = ks.Wrapper(self._matcher(params["loop_search_space_dimension"],
                                             params["loop_search_space_resolution"],
                                             params["loop_search_space_smear_deviation"]))
        self.nodes: list[Node] = []
        self.running: deque[int] = deque()
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.loop_closures = 0
        # why closures were not made: chains tried, failed the coarse test, failed the fine one; near-chain links made
        self.loop_chains_tried = self.loop_coarse_failed = self.loop_fine_failed = self.near_chain_links = 0
        self.laser_config = None

    def _matcher(self, size: float, resolution: float, smear: float):
        c = self.ks.ScanMatcherConfig()
        c.search_size, c.resolution, c.smear_deviation = size, resolution, smear
        c.range_threshold = self.p["range_threshold"]
        c.distance_variance_penalty = self.p["distance_variance_penalty"]
        c.angle_variance_penalty = self.p["angle_variance_penalty"]
        c.fine_search_angle_resolution = self.p["fine_search_angle_offset"]
        c.coarse_search_angle_offset = self.p["coarse_search_angle_offset"]
        c.coarse_angle_resolution = self.p["coarse_angle_resolution"]
        c.minimum_angle_penalty = self.p["minimum_angle_penalty"]
        c.minimum_distance_penalty = self.p["minimum_distance_penalty"]
        c.use_response_expansion = self.p["use_response_expansion"]
        return c

    def _scan(self, ranges: list[float], pose: np.ndarray, num: int, t: float):
        return self.ks.LocalizedRangeScan(self.laser_config, ranges, self.ks.Pose2(*pose), self.ks.Pose2(*pose), num, t)

    def process(self, t: float, angles: np.ndarray, ranges: np.ndarray, odom: np.ndarray) -> bool:
        """One scan (sensor odometry pose `odom`); True if Karto keeps it (it moved enough)."""
        p = self.p
        if self.laser_config is None:
            res = float(angles[1] - angles[0])
            self.laser_config = self.ks.LaserScanConfig(float(angles[0]), float(angles[-1]), res, 0.0,
                                                        p["maximum_range"], p["range_threshold"], "laser")
        if self.nodes:
            last = self.nodes[-1]
            d = relative(last.odom, odom)
            if abs(d[2]) < p["minimum_travel_heading"] and math.hypot(d[0], d[1]) ** 2 < \
                    p["minimum_travel_distance"] ** 2 - 1e-9:
                return False
            guess = compose(last.pose, d)
        else:
            guess = odom.copy()
        kr = karto_ranges(ranges, p["maximum_range"])
        scan = self._scan(kr, guess, len(self.nodes), t)
        cov = np.eye(3)
        if self.nodes:
            r = self.seq.match_scan(scan, [self.nodes[i].scan for i in self.running], True, True)
            scan.corrected_pose = r.best_pose
            cov = np.array(r.covariance)
        k = len(self.nodes)
        self.nodes.append(Node(scan, odom.copy(), local_barycenter(angles, ranges, p["range_threshold"])))
        self.values.insert(k, self.gtsam.Pose2(*self.nodes[k].pose))
        if k == 0:
            self.graph.add(self.gtsam.PriorFactorPose2(0, self.gtsam.Pose2(*guess),
                                                       self.gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
        else:
            self._add_edges(k, cov)
        self._add_running(k)
        self._try_close_loop(k)
        return True

    # -- graph -----------------------------------------------------------------------------------------------------
    def _link(self, a: int, b: int, mean: np.ndarray, cov: np.ndarray) -> None:
        """Karto's LinkScans: an edge a -> b once, the mean of b in a's frame, the covariance rotated into a's frame."""
        if b in self.nodes[a].edges or a == b:
            return
        self.nodes[a].edges.add(b)
        self.nodes[b].edges.add(a)
        pa = self.nodes[a].pose
        c, s = math.cos(pa[2]), math.sin(pa[2])
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        rel = rot @ cov @ rot.T
        rel = 0.5 * (rel + rel.T) + np.diag([1e-9, 1e-9, 1e-12])
        self.graph.add(self.gtsam.BetweenFactorPose2(a, b, self.gtsam.Pose2(*relative(pa, mean)),
                                                     self.gtsam.noiseModel.Gaussian.Covariance(rel)))

    def _closest(self, chain, k: int) -> int:
        ref = self.nodes[k].reference()
        return min(chain, key=lambda i: float(np.sum((self.nodes[i].reference() - ref) ** 2)))

    def _link_chain(self, chain, k: int, mean: np.ndarray, cov: np.ndarray) -> None:
        """Karto's LinkChainToScan: to the chain's scan closest to k, if within the link distance."""
        j = self._closest(chain, k)
        if float(np.sum((self.nodes[j].reference() - self.nodes[k].reference()) ** 2)) < \
                self.p["link_scan_maximum_distance"] ** 2 + 1e-9:
            self._link(j, k, mean, cov)

    def _near_linked(self, k: int, max_distance: float) -> set[int]:
        """Karto's FindNearLinkedScans: breadth-first over the graph's edges through scans within max_distance."""
        ref, d2 = self.nodes[k].reference(), max_distance ** 2
        seen, out, queue = {k}, {k}, deque([k])
        while queue:
            for j in self.nodes[queue.popleft()].edges:
                if j in seen:
                    continue
                seen.add(j)
                if float(np.sum((self.nodes[j].reference() - ref) ** 2)) < d2:
                    out.add(j)
                    queue.append(j)
        return out

    def _near_chains(self, k: int) -> list[list[int]]:
        """Karto's FindNearChains: around each linked scan within the link distance, its run of consecutive scans
        within that distance of k; a run that reaches k itself is no chain."""
        ref, d2 = self.nodes[k].reference(), self.p["link_scan_maximum_distance"] ** 2 + 1e-9

        def near(i: int) -> bool:
            return float(np.sum((self.nodes[i].reference() - ref) ** 2)) < d2
        processed: set[int] = set()
        chains = []
        for n in sorted(self._near_linked(k, self.p["link_scan_maximum_distance"]) - {k}):
            if n in processed:
                continue
            processed.add(n)
            lo = n
            while lo - 1 >= 0 and near(lo - 1):
                lo -= 1
            hi = n
            while hi + 1 < len(self.nodes) and near(hi + 1):
                hi += 1
            processed.update(range(lo, hi + 1))
            if not (lo <= k <= hi):
                chains.append(list(range(lo, hi + 1)))
        return chains

    def _add_edges(self, k: int, cov: np.ndarray) -> None:
        """Karto's AddEdges: the previous scan, the running buffer's closest scan, every near chain that matches."""
        pose = self.nodes[k].pose
        self._link(k - 1, k, pose, cov)
        means, covs = [pose], [cov]
        self._link_chain(list(self.running), k, pose, cov)
        for chain in self._near_chains(k):
            if len(chain) < self.p["loop_match_minimum_chain_size"]:
                continue
            r = self.seq.match_scan(self.nodes[k].scan, [self.nodes[i].scan for i in chain], False, True)
            if r.response > self.p["link_match_minimum_response_fine"] - 1e-9:
                self.near_chain_links += 1
                m, c = np.array([r.best_pose.x, r.best_pose.y, r.best_pose.yaw]), np.array(r.covariance)
                means.append(m)
                covs.append(c)
                self._link_chain(chain, k, m, c)
        if len(means) > 1:
            self.nodes[k].scan.corrected_pose = self.ks.Pose2(*weighted_mean(means, covs))
            self.values.update(k, self.gtsam.Pose2(*self.nodes[k].pose))

    def _add_running(self, k: int) -> None:
        """MapperSensorManager::AddRunningScan: at most the buffer size, first to last within the buffer distance."""
        self.running.append(k)
        d2 = self.p["scan_buffer_maximum_scan_distance"] ** 2 - 1e-9

        def span() -> float:
            return float(np.sum((self.nodes[self.running[0]].pose[:2] - self.nodes[self.running[-1]].pose[:2]) ** 2))

        while len(self.running) > self.p["scan_buffer_size"] or span() > d2:
            self.running.popleft()

    def _try_close_loop(self, k: int) -> None:
        """Karto's TryCloseLoop: every candidate chain, a coarse match in the loop window, then a fine one."""
        p, start = self.p, 0
        while True:
            near = self._near_linked(k, p["loop_search_maximum_distance"])
            positions = np.array([n.reference() for n in self.nodes])
            chain, start = loop_chain(positions, positions[k], near, start, p["loop_search_maximum_distance"],
                                      p["loop_match_minimum_chain_size"])
            if not chain:
                return
            self.loop_chains_tried += 1
            base = [self.nodes[i].scan for i in chain]
            coarse = self.loop.match_scan(self.nodes[k].scan, base, False, False)
            cv = np.array(coarse.covariance)
            if not (coarse.response > p["loop_match_minimum_response_coarse"]
                    and cv[0, 0] < p["loop_match_maximum_variance_coarse"]
                    and cv[1, 1] < p["loop_match_maximum_variance_coarse"]):
                self.loop_coarse_failed += 1
                continue
            bp = coarse.best_pose
            tmp = self._scan(self.nodes[k].scan.ranges, np.array([bp.x, bp.y, bp.yaw]), k, self.nodes[k].scan.time)
            fine = self.seq.match_scan(tmp, base, False, True)
            if fine.response < p["loop_match_minimum_response_fine"]:
                self.loop_fine_failed += 1
                continue
            self.nodes[k].scan.corrected_pose = fine.best_pose
            self.values.update(k, self.gtsam.Pose2(fine.best_pose.x, fine.best_pose.y, fine.best_pose.yaw))
            self._link_chain(chain, k, self.nodes[k].pose, np.array(fine.covariance))
            self._correct_poses()
            self.loop_closures += 1

    def _correct_poses(self) -> None:
        """Karto's CorrectPoses, with GTSAM's Levenberg-Marquardt in place of SPA."""
        result = self.gtsam.LevenbergMarquardtOptimizer(self.graph, self.values,
                                                        self.gtsam.LevenbergMarquardtParams()).optimize()
        self.values = result
        for i, n in enumerate(self.nodes):
            q = result.atPose2(i)
            n.scan.corrected_pose = self.ks.Pose2(q.x(), q.y(), q.theta())


def run_peer(path: Path, params: dict = KARTO) -> tuple[np.ndarray, list[float], list[bool], dict]:
    """The peer over a CARMEN log: (t, x, y, yaw) per scan (a scan Karto skips follows its odometry from the last
    kept one, as Karto's Process places it), wall ms per scan, whether Karto kept it, the graph's counts."""
    from assistloc_host.slam.carmen import CarmenScan, load_log
    peer = KartoPeer(params)
    rows, ms, kept, anchor = [], [], [], []
    for rec in load_log(path, params["maximum_range"]).records:
        if not isinstance(rec, CarmenScan):
            continue
        odom = compose(np.asarray(rec.odom_pose, float), np.asarray(rec.laser_pose, float))
        t0 = time.perf_counter()
        kept.append(peer.process(rec.t, np.asarray(rec.angles), np.asarray(rec.ranges), odom))
        ms.append((time.perf_counter() - t0) * 1e3)
        kf = len(peer.nodes) - 1
        anchor.append((rec.t, kf, relative(peer.nodes[kf].odom, odom)))
    if params["final_solve"] and peer.nodes:
        peer._correct_poses()
    for t, kf, d in anchor:
        rows.append([t, *compose(peer.nodes[kf].pose, d)])
    counts = {"loop_closures": peer.loop_closures, "loop_chains_tried": peer.loop_chains_tried,
              "loop_coarse_failed": peer.loop_coarse_failed, "loop_fine_failed": peer.loop_fine_failed,
              "near_chain_links": peer.near_chain_links}
    return np.array(rows), ms, kept, counts


def bench_log(gz: Path, work: Path, seed: int, keep: Path | None, params: dict = KARTO) -> dict:
    from assistloc_host.slam.carmen import check_stamps
    from assistloc_host.slam.evaluation import map_error
    from slam_real import TOOL, by_scan_index, score, write_csv
    import subprocess
    name = gz.name.removesuffix(".log.gz").removesuffix("-corrected")
    log, ref = work / f"{name}.log", work / f"{name}.ref.csv"
    subprocess.run([sys.executable, str(TOOL), "degrade", str(gz), str(log), str(ref), "--seed", str(seed)],
                   check=True)
    traj_rows, ms, kept, counts = run_peer(log, params)
    ref_rows = np.loadtxt(ref, delimiter=",", skiprows=1, ndmin=2)
    by_index = not check_stamps(ref_rows[:, 0]).usable
    if by_index:  # as bench/slam_real.py: one trajectory row per scan, scored by scan order
        ref = work / f"{name}.ref-index.csv"
        write_csv(ref, by_scan_index(ref_rows))
        traj_rows = by_scan_index(traj_rows)
    traj = work / f"{name}.peer.csv"
    write_csv(traj, traj_rows)
    s = score(ref, traj)
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        shutil.copy(ref, keep / f"{name}.ref.csv")
        shutil.copy(traj, keep / f"{name}.peer.csv")
    ms_a, kept_ms = np.array(ms), np.array(ms)[np.array(kept)]
    return {"log": name, "scans": len(ms), "kept_scans": len(kept_ms), "ate_m": s["ate_m"], "rel_trans_m": s["rel_trans_m"],
            "rel_rot_deg": s["rel_rot_deg"], **counts,
            "scored_by": "scan_index" if by_index else "timestamp",
            "ms_per_scan_median": round(float(np.median(ms_a)), 2),
            "ms_per_scan_p95": round(float(np.percentile(ms_a, 95)), 2),
            "ms_per_scan_max": round(float(ms_a.max()), 1),
            # Karto matches only the scans that moved enough; the others cost a pose composition
            "ms_per_kept_scan_median": round(float(np.median(kept_ms)), 2),
            "map_error": map_error(np.loadtxt(ref, delimiter=",", skiprows=1, ndmin=2), traj_rows)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "out" / "slam_peer.json")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--only", action="append", help="log name prefix to run (default: every log)")
    ap.add_argument("--data", type=Path, default=ROOT / ".." / "shared" / "data" / "carmen",
                    help="folder of corrected CARMEN logs (*.log.gz) to run (default: ../shared/data/carmen)")
    ap.add_argument("--keep", type=Path, help="folder to keep each log's reference and trajectory CSVs in")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="replace one of Karto's defaults (the names of KARTO), to see what a parameter does")
    args = ap.parse_args(argv)
    params = dict(KARTO)
    for item in args.set:
        key, _, value = item.partition("=")
        if key not in KARTO or not value:
            ap.error(f"--set {item}: expected NAME=VALUE with NAME one of {', '.join(KARTO)}")
        try:
            params[key] = type(KARTO[key])(float(value)) if not isinstance(KARTO[key], bool) else value == "true"
        except ValueError:
            ap.error(f"--set {item}: {value!r} is not a number")
    gone = missing_peer_packages()
    if gone:
        print(gone, file=sys.stderr)
        return 2
    logs = sorted(args.data.glob("*.log.gz"))
    if args.only:
        logs = [g for g in logs if any(g.name.startswith(o) for o in args.only)]
    if not logs:
        ap.error(f"no *.log.gz to run in {args.data}")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for gz in logs:
            r = bench_log(gz, Path(tmp), args.seed, args.keep, params)
            results.append(r)
            print(json.dumps(r), flush=True)
    out = {"machine": platform.processor() or platform.machine(), "seed": args.seed, "params": params, "logs": results}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    raise SystemExit(main())

"""Ground truth of a run: every robot's true pose over time, the true receiver position of every GoT ping, and
the collisions; kept in memory and written as CSV for evaluation."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from assistloc_host.sim.got import Ping

POSE_HEADER = ("t", "robot", "x", "y", "yaw")
GOT_HEADER = ("t", "robot", "beacon", "x", "y", "z", "true_range", "range")
COLLISION_HEADER = ("t", "robot", "x", "y")


class GroundTruth:
    def __init__(self) -> None:
        self.poses: dict[str, list[tuple[float, float, float, float]]] = {}
        self.pings: dict[str, list[Ping]] = {}
        self.collisions: dict[str, list[tuple[float, float, float]]] = {}

    def add_pose(self, robot: str, t: float, pose: tuple[float, float, float]) -> None:
        self.poses.setdefault(robot, []).append((t, *pose))

    def add_pings(self, robot: str, pings: list[Ping]) -> None:
        self.pings.setdefault(robot, []).extend(pings)

    def add_collisions(self, robot: str, events: list[tuple[float, float, float]]) -> None:
        self.collisions.setdefault(robot, []).extend(events)

    def pose_array(self, robot: str) -> np.ndarray:
        """(n, 4) rows t, x, y, yaw."""
        return np.array(self.poses.get(robot, []), float).reshape(-1, 4)

    def pose_at(self, robot: str, t: float) -> tuple[float, float, float]:
        """True pose interpolated at time t (yaw unwrapped before interpolating)."""
        a = self.pose_array(robot)
        if not len(a):
            raise KeyError(f"no ground truth for robot {robot!r}")
        yaw = float(np.interp(t, a[:, 0], np.unwrap(a[:, 3])))
        return float(np.interp(t, a[:, 0], a[:, 1])), float(np.interp(t, a[:, 0], a[:, 2])), \
            math.atan2(math.sin(yaw), math.cos(yaw))

    def write_csv(self, out_dir: str | Path) -> dict[str, Path]:
        """poses.csv, got.csv and collisions.csv in out_dir (created); returns the paths."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"poses": out / "poses.csv", "got": out / "got.csv", "collisions": out / "collisions.csv"}
        with paths["poses"].open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(POSE_HEADER)
            for robot, rows in self.poses.items():
                w.writerows((f"{t:.4f}", robot, f"{x:.5f}", f"{y:.5f}", f"{yaw:.5f}") for t, x, y, yaw in rows)
        with paths["got"].open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(GOT_HEADER)
            for robot, pings in self.pings.items():
                w.writerows((f"{p.t:.4f}", robot, p.beacon_id, f"{p.x:.5f}", f"{p.y:.5f}", f"{p.z:.5f}",
                             f"{p.true_range:.5f}", "" if math.isnan(p.range) else f"{p.range:.5f}")
                            for p in pings)
        with paths["collisions"].open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(COLLISION_HEADER)
            for robot, events in self.collisions.items():
                w.writerows((f"{t:.4f}", robot, f"{x:.5f}", f"{y:.5f}") for t, x, y in events)
        return paths

"""Revolution assembly: nodes with arrival times in, whole revolutions with a timestamp per point out."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from assistloc_host.lidar.protocol import Node, laser_angle_rad


@dataclass
class Revolution:
    """One turn of the head, in measurement order. angles rad CCW (laser frame), ranges m (0 = no return)."""

    angles: np.ndarray
    ranges: np.ndarray
    times: np.ndarray
    quality: np.ndarray
    start_time: float
    end_time: float


class RevolutionAssembler:
    """Cuts the node stream at start flags. A point's time is interpolated by its angle between the arrival of its
    revolution's start node and the next one (the head turns at a steady rate within a turn), so the time does
    not depend on how the OS chunked the bytes."""

    def __init__(self, min_points: int = 50) -> None:
        self.min_points = min_points
        self._nodes: list[Node] = []
        self._t_start: float | None = None
        self.partial_revolutions = 0

    def reset(self) -> None:
        """Forget the revolution in progress (after a reconnect or mode change)."""
        self._nodes = []
        self._t_start = None

    def add(self, nodes: list[Node], t_arrival: float) -> list[Revolution]:
        out = []
        for node in nodes:
            if node.start:
                if self._t_start is not None:
                    rev = self._finish(t_arrival)
                    if rev is not None:
                        out.append(rev)
                self._nodes = []
                self._t_start = t_arrival
            if self._t_start is not None:
                self._nodes.append(node)
        return out

    def _finish(self, t_end: float) -> Revolution | None:
        nodes = self._nodes
        if len(nodes) < self.min_points or t_end <= self._t_start:
            self.partial_revolutions += 1
            return None
        wire = np.array([n.angle_deg for n in nodes])
        frac = np.mod(wire - wire[0], 360.0) / 360.0
        times = self._t_start + frac * (t_end - self._t_start)
        return Revolution(laser_angle_rad(wire), np.array([n.distance_mm for n in nodes]) / 1000.0, times,
                          np.array([n.quality for n in nodes], np.uint8), float(self._t_start), float(t_end))

"""Shared input checks and angle arithmetic for the waypoint controllers."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

Point = tuple[float, float]
Pose = tuple[float, float, float]


def wrap_angle(a: float) -> float:
    """Angle folded into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def as_points(path: Iterable[Sequence[float]], what: str = "path") -> list[Point]:
    """Validated list of finite (x, y) points; ValueError names the bad entry."""
    points = []
    for i, p in enumerate(path):
        try:
            x, y = float(p[0]), float(p[1])
        except (TypeError, ValueError, IndexError) as exc:
            raise ValueError(f"{what}[{i}] is not an (x, y) point: {p!r}") from exc
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"{what}[{i}] is not finite: {p!r}")
        points.append((x, y))
    if not points:
        raise ValueError(f"{what} is empty")
    return points


def as_checkpoints(checkpoints: Iterable[int] | None, n: int) -> list[int]:
    """Sorted path indices that must be reached within tolerance; the last point always is one."""
    if checkpoints is None:
        return list(range(n))
    out = sorted(set(int(i) for i in checkpoints) | {n - 1})
    if out[0] < 0 or out[-1] >= n:
        raise ValueError(f"checkpoint index out of range 0..{n - 1}: {out}")
    return out

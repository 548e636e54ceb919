"""A* search on an 8-connected grid with the octile-distance heuristic."""

from __future__ import annotations

import heapq
import math

import numpy as np

_SQRT2 = math.sqrt(2.0)


def astar(blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]] | None:
    """Shortest free cell path start -> goal (inclusive), or None; f = g + h, h = octile distance to the goal.

    Diagonal steps need both side cells free, so the path never cuts an obstacle corner.
    """
    rows, cols = blocked.shape
    free = (~blocked).ravel().tolist()  # plain lists: element access in the loop is several times faster
    s = start[0] * cols + start[1]
    g_idx = goal[0] * cols + goal[1]
    if not (free[s] and free[g_idx]):
        return None
    gr, gc = goal
    cost = [math.inf] * (rows * cols)
    parent = [-1] * (rows * cols)
    closed = bytearray(rows * cols)
    cost[s] = 0.0
    heap = [(0.0, -0.0, s)]  # ties in f go to the deeper node (larger g): far fewer expansions on open ground
    steps = ((-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0),
             (-1, -1, _SQRT2), (-1, 1, _SQRT2), (1, -1, _SQRT2), (1, 1, _SQRT2))
    while heap:
        _, neg_g, i = heapq.heappop(heap)
        g = -neg_g
        if closed[i]:
            continue
        if i == g_idx:
            break
        closed[i] = True
        r, c = divmod(i, cols)
        for dr, dc, step in steps:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < rows and 0 <= nc < cols):
                continue
            j = nr * cols + nc
            if closed[j] or not free[j]:
                continue
            if dr and dc and not (free[r * cols + nc] and free[nr * cols + c]):
                continue
            ng = g + step
            if ng < cost[j]:
                cost[j] = ng
                parent[j] = i
                ddr, ddc = abs(nr - gr), abs(nc - gc)
                h = max(ddr, ddc) + (_SQRT2 - 1.0) * min(ddr, ddc)
                heapq.heappush(heap, (ng + h, -ng, j))
    else:
        return None
    path = [g_idx]
    while path[-1] != s:
        path.append(parent[path[-1]])
    return [divmod(i, cols) for i in reversed(path)]

"""Where the pose graph cannot vouch for its map: keyframe pairs that may be a revisit of one place given their
relative uncertainty, yet so uncertain relative to each other that the local loop search could not have checked them.

A closure that disagrees shows a wrong map (Slam.consistency); a revisit never closed shows nothing, and a missed
one leaves the same place mapped twice, apart. The graph knows where that can have happened: for keyframes a and b
at least loop_min_gap apart, C = the covariance of b's pose given a's from the final solution's own information
(the marginal, every edge and closure as weighted: PoseGraph.relative_covariances). The pair may overlap when the
part of their estimated distance beyond the scans' reach is within the gate (Mahalanobis along that direction, chi2
at the matcher's gate); the loop search could not have verified it when the gate's reach of C (sqrt(chi2) sigma,
largest axis; yaw alike) exceeds the largest window it searches (loop_window_max_*): the second stage does not
search there, the first searches less; only the third stage (place_recognition.py) looks beyond, and a pair it
tied by a closure is no longer that uncertain. Such a pair is "unverified": the map there may hold a missed revisit,
and what overlaps (or is duplicated) there cannot be trusted.

A closure can also be all that vouches for a place: a long loop closed once. Then every pair it ties is certain,
yet only as certain as that one match, and nothing disagrees with it when it is a look-alike (a corridor's next door,
a twin recess: aces with the grid one cell moved, 4.3 m wrong at full weight, chi-square 0.1). Such a closure is
"lone" when the covariance of its relative pose from every other edge (PoseGraph.others_covariances) has a reach
beyond the largest window, the bound above: without it the place would be unverified. A lone closure is vouched for
only if its match stands out in the largest window at its pose (Slam.verification: the search's own aliasing test
there, as for a first-stage match whose window likely misses the truth); else the map is unverified there too.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from assistloc_host.slam.geometry import compose, wrap
from assistloc_host.slam.matcher import mahalanobis2
from assistloc_host.slam.pose_graph import PoseGraph


@dataclass
class Verification:
    verified: bool
    pairs: int  # pairs of submap-first keyframes loop_min_gap or more apart that may overlap
    unverified_pairs: int  # of those, the ones whose uncertainty the search's largest window cannot cover
    worst_pair: tuple[int, int] | None  # the pair that may overlap with the largest position uncertainty ...
    worst_sigma_xy: float  # ... its sigma on the largest axis (m) ...
    worst_sigma_yaw: float  # ... and in yaw (rad), and ...
    worst_distance: float  # ... their estimated distance (m)
    worst_position: tuple[float, float] | None  # the worst pair's first keyframe in the map frame (m)
    regions: list[tuple[int, int]] = field(default_factory=list)  # keyframe ranges in unverified pairs
    window: tuple[float, float] = (0.0, 0.0)  # the loop search's largest window (m, rad) the pairs were held to
    lone: list[tuple[int, int]] = field(default_factory=list)  # kept closures (old, new keyframe) alone vouching ...
    unvouched: list[tuple[int, int]] = field(default_factory=list)  # ... of those, the ones not standing out
    # of the unverified pairs, those within the final graph's reach that no loop attempt was likely to find (a
    # closure joining them counts as one that did; Slam's verify_reached)
    unreached_pairs: int = 0

    def as_dict(self) -> dict:
        return {"verified": self.verified, "pairs_may_overlap": self.pairs, "pairs_unverified": self.unverified_pairs,
                "pairs_unreached": self.unreached_pairs,
                "worst_pair": list(self.worst_pair) if self.worst_pair else None,
                "worst_sigma_xy_m": round(self.worst_sigma_xy, 3),
                "worst_sigma_yaw_rad": round(self.worst_sigma_yaw, 4),
                "worst_distance_m": round(self.worst_distance, 2),
                "worst_position_m": [round(v, 2) for v in self.worst_position] if self.worst_position else None,
                "unverified_keyframes": [list(r) for r in self.regions],
                "closures_lone": [list(c) for c in self.lone],
                "closures_lone_unvouched": [list(c) for c in self.unvouched]}

    def message(self) -> str:
        window_xy, window_yaw = self.window
        reach = f"+-{window_xy:g} m, +-{window_yaw:g} rad"
        worst = ""
        if self.worst_pair is not None:
            a, b = self.worst_pair
            worst = (f"; worst: keyframes {a} and {b} (keyframe {a} at x {self.worst_position[0]:.1f}, "
                     f"y {self.worst_position[1]:.1f} m), {self.worst_distance:.1f} m apart, relative sigma "
                     f"{self.worst_sigma_xy:.2f} m, {np.degrees(self.worst_sigma_yaw):.1f} deg")
        lone = ""
        if self.unvouched:
            lone = (f"the loop closure(s) {', '.join(f'{a} -> {b}' for a, b in self.unvouched)} alone tie keyframes "
                    f"that without them are more uncertain relative to each other than the loop search reaches "
                    f"({reach} at the gate), and their match does not stand out in that window: a look-alike "
                    f"place may have been closed")
        elif self.lone:
            lone = f"; {len(self.lone)} loop closure(s) alone vouch for a place, each standing out in that window"
        if self.verified:
            if self.worst_pair is None:
                return f"map verified: no two keyframes far apart on the chain may overlap{lone}"
            return (f"map verified: the {self.pairs} keyframe pairs that may overlap are within the loop search's "
                    f"reach ({reach}){lone}{worst}")
        if not self.unverified_pairs:
            return f"map unverified: {lone}{worst}"
        shown = ", ".join(f"{s}-{e}" for s, e in self.regions[:6]) + (", ..." if len(self.regions) > 6 else "")
        if window_xy > 0:
            far = self.unverified_pairs - self.unreached_pairs
            why = (f"{far} of {self.pairs} keyframe pairs that may overlap are more uncertain relative to each other "
                   f"than the local loop search reaches ({reach} at the gate; only place recognition looks beyond, "
                   f"and found no closure)")
            if self.unreached_pairs:
                never = (f"{self.unreached_pairs} of {self.pairs} keyframe pairs that may overlap are within the "
                         f"loop search's reach in the final graph ({reach} at the gate) but not its fixed window, "
                         f"and no loop attempt was likely to find them (its largest window more likely missed the "
                         f"true pose, the estimate that uncertain when passing; no closure joins them)")
                why = f"{why}; {never}" if far else never
        else:
            why = f"the loop search is off: nothing checks the {self.pairs} keyframe pairs that may overlap"
        also = f"; and {lone}" if self.unvouched else ""
        return f"map unverified: {why}; a revisit there may have been missed: keyframes {shown}{also}{worst}"


def with_lone_closures(v: Verification, lone: list[tuple[int, int]],
                       unvouched: list[tuple[int, int]]) -> Verification:
    """v with the lone closures and those of them not vouched for (unverified if any)."""
    return replace(v, verified=v.verified and not unvouched, lone=list(lone), unvouched=list(unvouched))


def lone_closures(graph: PoseGraph, edges: list[int], window_xy: float, window_yaw: float,
                  chi2: float) -> list[int]:
    """The edges (closures) whose relative pose the other edges leave with a gate's reach beyond the window:
    chi2 * lambda_max(C_xy) > window_xy^2 or chi2 * C_yaw > window_yaw^2, C = PoseGraph.others_covariances."""
    cov = graph.others_covariances(np.asarray(edges, int))
    far = (chi2 * _largest_eig2(cov) > window_xy ** 2) | (chi2 * cov[:, 2, 2] > window_yaw ** 2)
    return [int(e) for e, f in zip(edges, far) if f]


def standing_rejections(graph: PoseGraph, rejected: list[tuple[int, int, np.ndarray, np.ndarray]],
                        chi2: float) -> list[int]:
    """Which of the `rejected` matches (keyframe j, keyframe a, j's pose in a's frame, its covariance) the final
    graph still disagrees with (their indices): j's pose they imply against its final one, Mahalanobis under the
    final relative covariance of j given a (PoseGraph.relative_covariances) plus the match's (map frame), above
    chi2 (the match's leave-one-out innovation: it was never in the graph). A match rejected against a drifted
    estimate that the solved graph now agrees with is no disagreement of the graph."""
    if not rejected:
        return []
    keys = np.unique([k for j, a, _, _ in rejected for k in (a, j)])
    at = {int(k): n for n, k in enumerate(keys)}
    cov = graph.relative_covariances(keys)
    nodes = np.array(graph.nodes)
    out = []
    for n, (j, a, rel, match_cov) in enumerate(rejected):
        c, s = np.cos(nodes[a, 2]), np.sin(nodes[a, 2])
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        d = compose(nodes[a], rel) - nodes[j]
        d[2] = wrap(d[2])
        gate = cov[at[int(a)], at[int(j)]] + rot @ match_cov @ rot.T
        if not np.all(np.isfinite(gate)) or mahalanobis2(d, gate) > chi2:
            out.append(n)
    return out


def _largest_eig2(c: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of each 2x2 symmetric block c[..., :2, :2]."""
    a, b, d = c[..., 0, 0], c[..., 0, 1], c[..., 1, 1]
    return 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b ** 2)


def _ranges(flags: np.ndarray, join: int) -> list[tuple[int, int]]:
    """Index ranges (first, last) of the set flags, ranges fewer than `join` apart merged."""
    idx = np.flatnonzero(flags)
    if not len(idx):
        return []
    cut = np.flatnonzero(np.diff(idx) > join)
    return [(int(idx[s]), int(idx[e])) for s, e in zip(np.r_[0, cut + 1], np.r_[cut, len(idx) - 1])]


def unverified_revisits(graph: PoseGraph, reach: np.ndarray, min_gap: int, stride: int, window_xy: float,
                        window_yaw: float, chi2: float, reached: np.ndarray | None = None,
                        fixed: tuple[float, float] = (0.0, 0.0)) -> Verification:
    """Test every pair of anchors (each stride-th keyframe, as the loop search's submaps begin) at least min_gap
    keyframes apart: may overlap when the distance beyond max(reach) of both is within sqrt(chi2) sigma of C
    (PoseGraph.relative_covariances) along it, and is unverified when chi2 * lambda_max(C_xy) > window_xy^2 or
    chi2 * C_yaw > window_yaw^2 (a window of 0, the loop search off, verifies nothing). With `reached` (anchor x
    anchor, symmetric: at some loop attempt of the one the largest window likely held its pose relative to the
    other, or a closure joins them), a pair that may overlap, that C leaves beyond the `fixed` window (xy, yaw: the
    first stage's) at the gate, and that was never reached is unverified too: within the fixed window the closures
    that made C so small tie the pair (the consistency verdict tests them); beyond it a revisit is found only by an
    attempt whose own uncertainty a window held, and the final C says nothing of the attempts'."""
    nodes = np.array(graph.nodes)
    anchors = np.arange(0, len(nodes), stride)
    pair = np.abs(anchors[:, None] - anchors[None, :]) >= min_gap
    flagged = np.zeros(len(nodes), bool)
    if not pair.any():
        return Verification(True, 0, 0, None, 0.0, 0.0, 0.0, None, [], (window_xy, window_yaw))
    cov = graph.relative_covariances(anchors)
    delta = nodes[anchors][None, :, :2] - nodes[anchors][:, None, :2]
    dist = np.hypot(delta[..., 0], delta[..., 1])
    u = delta / np.maximum(dist, 1e-9)[..., None]
    var = np.einsum("abi,abij,abj->ab", u, cov[..., :2, :2], u)
    var = np.where(np.isfinite(var), var, np.inf)  # a node the edges do not tie to the rest: anything may be
    beyond = np.maximum(dist - np.maximum(reach[anchors][:, None], reach[anchors][None, :]), 0.0)
    may = pair & (beyond ** 2 <= chi2 * var)
    lam = np.maximum(_largest_eig2(cov), 0.0)
    hit = may & ((chi2 * lam > window_xy ** 2) | (chi2 * cov[..., 2, 2] > window_yaw ** 2))
    loose = (chi2 * lam > fixed[0] ** 2) | (chi2 * cov[..., 2, 2] > fixed[1] ** 2)
    unreached = may & ~hit & loose & ~reached if reached is not None else np.zeros_like(may)
    hit |= unreached
    flagged[anchors[hit.any(axis=1)]] = True
    worst_pair, sig_xy, sig_yaw, far, pos = None, 0.0, 0.0, 0.0, None
    if may.any():
        a, b = np.unravel_index(int(np.argmax(np.where(may, lam, -1.0))), lam.shape)
        worst_pair = (int(anchors[a]), int(anchors[b]))
        sig_xy, sig_yaw = float(np.sqrt(lam[a, b])), float(np.sqrt(max(cov[a, b, 2, 2], 0.0)))
        far, pos = float(dist[a, b]), (float(nodes[anchors[a], 0]), float(nodes[anchors[a], 1]))
    # each unordered pair is counted once
    return Verification(not hit.any(), int(may.sum()) // 2, int(hit.sum()) // 2, worst_pair, sig_xy, sig_yaw, far,
                        pos, _ranges(flagged, stride), (window_xy, window_yaw),
                        unreached_pairs=int(unreached.sum()) // 2)

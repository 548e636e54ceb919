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

A pass can also come back along itself sooner than the loop search looks: a corridor walked out and back within
loop_min_gap keyframes (aces seed 11: 30 m of path, the return 4.3 degrees off the outbound pass). No attempt tried
it, no pair above is that near on the chain, and the final graph is sure of it. With SlamConfig.verify_returns each
keyframe whose scan sees such a submap (return_pairs) is matched there at the end, and the match's relative pose is
held against the graph's in the directions the match holds (held_disagreement: across its strong axis and in yaw;
along a corridor a scan holds neither its lengthwise place nor a margin against lengthwise rivals). A pass whose
consecutive keyframes all disagree (disagreeing_passes: beyond both covariances, and by an offset the truth label
would call a wrong map) leaves the map unverified: the return may have lost its heading. One keyframe alone is not
a pass: a single scan matched into a wrong local optimum disagrees too.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from assistloc_host.slam.geometry import compose, wrap
from assistloc_host.slam.matcher import mahalanobis2
from assistloc_host.slam.pose_graph import PoseGraph

CHI2_2_99 = 9.210  # the chi-square distribution's 99 % quantile at 2 degrees of freedom (across, yaw)
RETURN_RUN = 3  # consecutive keyframes that must all disagree to make a disagreeing pass
# A keyframe disagrees only where the disagreement, in the directions the match holds, moves a point this far ahead
# of it (m) by at least RETURN_OFFSET: the truth label's measure of a revisit (evaluation.map_error: |dt| + reach
# 2 sin(|dtheta| / 2), reach 5 m) and the offset at which it calls a map wrong (1.0 m; docs/slam.md). A smaller
# disagreement the covariances call improbable is real too (orebro seed 7: 0.4 m), but not a wrong map.
RETURN_REACH = 5.0
RETURN_OFFSET = 1.0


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
    # verify_returns: keyframes matched in a submap the loop search never tried from them (return_pairs) ...
    returns_tested: int = 0
    # ... and the passes of them that disagree with the final graph: (first, last keyframe, the worst one's submap's
    # first keyframe, its chi-square)
    returns_disagreeing: list[tuple[int, int, int, float]] = field(default_factory=list)
    # every unreached pair (earlier, later anchor), flagged (unreached_pairs) or not (verify_reached_rematch) ...
    unreached: list[tuple[int, int]] = field(default_factory=list)
    # ... verify_reached_rematch: their later submaps' keyframes matched in the earlier submap, and the passes of
    # them that disagree with the final graph (as returns_disagreeing)
    reached_tested: int = 0
    reached_disagreeing: list[tuple[int, int, int, float]] = field(default_factory=list)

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
                "closures_lone_unvouched": [list(c) for c in self.unvouched],
                "returns_tested": self.returns_tested,
                "returns_disagreeing": [[a, b, k, round(x, 1)] for a, b, k, x in self.returns_disagreeing],
                "pairs_unreached_all": len(self.unreached), "reached_tested": self.reached_tested,
                "reached_disagreeing": [[a, b, k, round(x, 1)] for a, b, k, x in self.reached_disagreeing]}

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
        back = ""
        if self.returns_disagreeing:
            back = (_passes(self.returns_disagreeing)
                    + " came back along an earlier pass within loop_min_gap keyframes on the chain, where the loop "
                      "search never tried them, and " + _DISAGREE + ": the return may have lost its heading")
        elif self.returns_tested:
            lone += f"; {self.returns_tested} keyframes re-matched where they came back within loop_min_gap, no pass " \
                    f"disagreeing"
        if self.reached_disagreeing:
            seen = (_passes(self.reached_disagreeing)
                    + " may revisit an earlier pass that no loop attempt was likely to find (the estimate that "
                      "uncertain when passing; no closure joins them), and " + _DISAGREE
                    + ": the revisit may have been passed metres off")
            back = f"{back}; and {seen}" if back else seen
        elif self.reached_tested:
            lone += f"; {self.reached_tested} keyframes of {len(self.unreached)} pairs no loop attempt was likely " \
                    f"to find re-matched, no pass disagreeing"
        if self.verified:
            if self.worst_pair is None:
                return f"map verified: no two keyframes far apart on the chain may overlap{lone}"
            return (f"map verified: the {self.pairs} keyframe pairs that may overlap are within the loop search's "
                    f"reach ({reach}){lone}{worst}")
        if not self.unverified_pairs:
            body = lone if self.unvouched else ""
            if back:
                body = f"{body}; and {back}" if body else back
            return f"map unverified: {body}{worst}"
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
        also = (f"; and {lone}" if self.unvouched else "") + (f"; and {back}" if back else "")
        return f"map unverified: {why}; a revisit there may have been missed: keyframes {shown}{also}{worst}"


_DISAGREE = (f"their scans matched there disagree with the final graph across and in yaw at {RETURN_RUN} or more "
             f"consecutive keyframes (chi2 above {CHI2_2_99}, a point {RETURN_REACH:g} m ahead {RETURN_OFFSET:g} m "
             f"or more off)")


def _passes(passes: list[tuple[int, int, int, float]]) -> str:
    """The disagreeing passes named for a message."""
    return "the pass(es) " + ", ".join(f"keyframes {a}-{b} (in the submap from keyframe {k}, chi2 {x:.1f})"
                                       for a, b, k, x in passes)


def with_lone_closures(v: Verification, lone: list[tuple[int, int]],
                       unvouched: list[tuple[int, int]]) -> Verification:
    """v with the lone closures and those of them not vouched for (unverified if any)."""
    return replace(v, verified=v.verified and not unvouched, lone=list(lone), unvouched=list(unvouched))


def with_returns(v: Verification, tested: int, passes: list[tuple[int, int, int, float]]) -> Verification:
    """v with the returns re-matched and the passes of them disagreeing (unverified if any)."""
    return replace(v, verified=v.verified and not passes, returns_tested=tested, returns_disagreeing=list(passes))


def with_reached(v: Verification, tested: int, passes: list[tuple[int, int, int, float]]) -> Verification:
    """v with the unreached pairs' keyframes re-matched and the passes of them disagreeing (unverified if any)."""
    return replace(v, verified=v.verified and not passes, reached_tested=tested, reached_disagreeing=list(passes))


def return_pairs(nodes: np.ndarray, reach: np.ndarray, stride: int, min_gap: int,
                 min_path: float) -> list[tuple[int, int]]:
    """(keyframe b, submap s) for each keyframe b that may see a submap the loop search never tried from it: s ends
    before b but within min_gap keyframes of it ((s + 1) * stride > b - min_gap, the search's candidate rule failed),
    the chain's path (the nodes' steps summed) from s's last keyframe to b is at least min_path (the path went away
    and came back: not b's own pass), and s's centre (its keyframes' mean position) is within b's reach; the
    nearest such s, if any."""
    nodes = np.asarray(nodes, float)
    path = np.r_[0.0, np.cumsum(np.hypot(*np.diff(nodes[:, :2], axis=0).T))]
    n_sub = len(nodes) // stride
    centre = nodes[:n_sub * stride, :2].reshape(n_sub, stride, 2).mean(axis=1)
    last = np.arange(n_sub) * stride + stride - 1
    out = []
    for b in range(len(nodes)):
        s = np.arange(max(0, (b - min_gap) // stride), n_sub)
        s = s[(last[s] < b) & ((s + 1) * stride > b - min_gap) & (path[b] - path[last[s]] >= min_path)]
        if not len(s):
            continue
        dist = np.hypot(*(centre[s] - nodes[b, :2]).T)
        if dist.min() <= reach[b]:
            out.append((b, int(s[np.argmin(dist)])))
    return out


def held_disagreement(anchor: np.ndarray, node: np.ndarray, rel: np.ndarray, match_cov: np.ndarray,
                      graph_cov: np.ndarray) -> tuple[float, float]:
    """(chi-square, offset) of a match's pose `rel` of a keyframe in the frame of `anchor` (covariance match_cov,
    that frame) against the keyframe's graph pose `node`, in the directions the match holds: across its strong
    translation axis (the match covariance's smaller eigenvector) and in yaw; the match's weak axis (along a
    corridor) is left out. The chi-square is under match_cov plus graph_cov (the graph's covariance of the keyframe
    given the anchor, map frame); the offset is the truth label's, |dt across| + RETURN_REACH 2 sin(|dyaw| / 2)."""
    c, s = np.cos(anchor[2]), np.sin(anchor[2])
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    d = compose(anchor, rel) - np.asarray(node, float)
    d[2] = wrap(d[2])
    cm = rot @ match_cov @ rot.T
    strong = np.linalg.eigh(cm[:2, :2])[1][:, 0]
    p = np.array([[strong[0], strong[1], 0.0], [0.0, 0.0, 1.0]])
    e = p @ d
    return (float(e @ np.linalg.solve(p @ (cm + graph_cov) @ p.T, e)),
            float(abs(e[0]) + RETURN_REACH * 2.0 * abs(np.sin(e[1] / 2.0))))


def disagreeing_passes(units: list[tuple[int, int, float, float]], run: int = RETURN_RUN, bound: float = CHI2_2_99,
                       offset: float = RETURN_OFFSET) -> list[tuple[int, int, int, float]]:
    """The runs of at least `run` consecutive keyframes among `units` (keyframe, its submap's first keyframe, its
    held_disagreement's chi-square and offset), each with the chi-square above `bound` and the offset at least
    `offset`: (first, last keyframe, the worst one's submap's first keyframe, its chi-square)."""
    over = sorted((b, a, x) for b, a, x, o in units if x > bound and o >= offset)
    passes, start = [], 0
    for n in range(1, len(over) + 1):
        if n == len(over) or over[n][0] != over[n - 1][0] + 1:
            if n - start >= run:
                b, a, x = max(over[start:n], key=lambda u: u[2])
                passes.append((over[start][0], over[n - 1][0], a, x))
            start = n
    return passes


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
                        fixed: tuple[float, float] = (0.0, 0.0), flag_unreached: bool = True) -> Verification:
    """Test every pair of anchors (each stride-th keyframe, as the loop search's submaps begin) at least min_gap
    keyframes apart: may overlap when the distance beyond max(reach) of both is within sqrt(chi2) sigma of C
    (PoseGraph.relative_covariances) along it, and is unverified when chi2 * lambda_max(C_xy) > window_xy^2 or
    chi2 * C_yaw > window_yaw^2 (a window of 0, the loop search off, verifies nothing). With `reached` (anchor x
    anchor, symmetric: at some loop attempt of the one the largest window likely held its pose relative to the
    other, or a closure joins them), a pair that may overlap, that C leaves beyond the `fixed` window (xy, yaw: the
    first stage's) at the gate, and that was never reached is unverified too: within the fixed window the closures
    that made C so small tie the pair (the consistency verdict tests them); beyond it a revisit is found only by an
    attempt whose own uncertainty a window held, and the final C says nothing of the attempts'. Without
    flag_unreached such pairs are only listed (Verification.unreached), for a re-match to judge."""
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
    listed = [(int(anchors[a]), int(anchors[b])) for a, b in zip(*np.nonzero(np.triu(unreached)))]
    if not flag_unreached:
        unreached = np.zeros_like(may)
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
                        unreached_pairs=int(unreached.sum()) // 2, unreached=listed)

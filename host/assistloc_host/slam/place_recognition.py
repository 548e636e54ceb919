"""Global place recognition, the third loop-search stage: where the estimate may be farther off than any local
window holds (the graph's path covariance beyond the second stage's largest window), old keyframes anywhere within
that uncertainty are retrieved by a rotation-invariant polar descriptor of the local map and verified by the full
match around the descriptor's guess.

The descriptor is Scan Context's (Kim and Kim, IROS 2018) in 2-D: the points of a keyframe and the few before it,
in its frame, binned on rings x sectors (occupied or not); a ring's occupied share is the rotation-invariant key
that retrieves candidates, the column shift that best aligns two descriptors (mean cosine of the columns) their
relative heading. A recognition is kept only when a second one, at a later keyframe and in another submap, agrees
with it through the chain between the two: aliasing along a corridor (a place that looks like another) is the
known failure, and a wrong global closure is far worse than a missed one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import erf

from assistloc_host.slam.geometry import compose, relative, wrap
from assistloc_host.slam.matcher import mahalanobis2


@dataclass
class PlaceRecognitionConfig:
    enabled: bool = True
    every: int = 2  # run at most every n-th loop attempt that reaches it (every loop_every * n keyframes)
    rings: int = 20
    sectors: int = 60  # 6 degrees a sector: the heading the descriptor gives, to a sector
    reach: float = 20.0  # descriptor radius (m)
    context_keyframes: int = 10  # the keyframe and the ones before it, in its frame: one descriptor
    descriptors_per_attempt: int = 400  # descriptors of old keyframes built per attempt at most (spread work)
    retrieved: int = 25  # nearest ring keys, then aligned in full
    min_similarity: float = 0.55  # aligned descriptors' mean column cosine, at least
    verified: int = 3  # candidates (distinct submaps, best similarity first) verified by the full match
    # The match's window around the descriptor's guess (m): the second stage's largest. At 3 m a corridor of doors
    # every 3.5 m verified places two doors off (the true one outside the window); at 5 m the doors alike in it
    # fail the aliasing test (tests/test_slam_place_recognition.py).
    window_xy: float = 5.0
    window_yaw: float = 0.25  # (rad): two sectors and more
    agree_keyframes: int = 30  # a second recognition must come within this many keyframes ...
    agree_xy: float = 0.3  # ... and put the robot within this of the first's, carried along the chain (m)
    agree_yaw: float = 0.05  # (rad)


def polar_descriptor(points: np.ndarray, rings: int, sectors: int, reach: float) -> np.ndarray:
    """Occupancy of rings x sectors (ring i: i * reach / rings .. (i + 1) * reach / rings; sector j from -pi by
    2 pi / sectors, counter-clockwise) by points in the descriptor's frame."""
    return polar_descriptors(points, np.zeros(len(points), np.int64), 1, rings, sectors, reach)[0]


def polar_descriptors(points: np.ndarray, owner: np.ndarray, n: int, rings: int, sectors: int, reach: float
                      ) -> np.ndarray:
    """polar_descriptor of each of n point sets at once: point p belongs to descriptor owner[p] (n, rings,
    sectors); per point the same arithmetic, so each equals its own polar_descriptor."""
    r = np.hypot(points[:, 0], points[:, 1])
    keep = (r > 0.0) & (r < reach)
    ri = (r[keep] * (rings / reach)).astype(np.int64)
    si = np.floor((np.arctan2(points[keep, 1], points[keep, 0]) + math.pi) * (sectors / (2 * math.pi)))
    d = np.zeros((n, rings, sectors), np.float32)
    d[owner[keep], np.minimum(ri, rings - 1), si.astype(np.int64) % sectors] = 1.0
    return d


def ring_key(desc: np.ndarray) -> np.ndarray:
    """The rotation-invariant key: each ring's occupied share."""
    return desc.mean(axis=-1)


def align(query: np.ndarray, descs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(similarity, shift) of each of descs (n, rings, sectors) best aligned to query: the mean, over the columns
    occupied in either, of the columns' cosine, at the column shift that maximises it. The query's heading in the
    other's frame is shift * 2 pi / sectors (query column j is the other's column j + shift)."""
    sectors = query.shape[1]
    qn = query / np.maximum(np.linalg.norm(query, axis=0), 1e-9)
    dn = descs / np.maximum(np.linalg.norm(descs, axis=1, keepdims=True), 1e-9)
    qo, do = query.any(axis=0).astype(float), descs.any(axis=1).astype(float)
    idx = (np.arange(sectors)[None, :] + np.arange(sectors)[:, None]) % sectors  # [shift, j] -> j + shift
    cos = np.einsum("rj,nrsj->ns", qn, dn[:, :, idx])  # summed column cosines per shift
    both = np.einsum("j,nsj->ns", qo, do[:, idx])
    union = qo.sum() + do.sum(axis=1)[:, None] - both
    sim = cos / np.maximum(union, 1.0)
    shift = np.argmax(sim, axis=1)
    return sim[np.arange(len(descs)), shift], shift


def windows_cover(covs: np.ndarray, k2: float, max_xy: float, max_yaw: float) -> np.ndarray:
    """Per covariance (n, 3, 3): the largest window (max_xy, max_yaw) holds the gate's reach (sqrt(k2) sigma on
    the largest axis, and in yaw); Slam._window_covers for many at once (the 2 x 2 block's largest eigenvalue in
    closed form)."""
    a, b, c = covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]
    with np.errstate(invalid="ignore"):
        top = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b ** 2)
        ok = (k2 * top <= max_xy ** 2) & (k2 * covs[:, 2, 2] <= max_yaw ** 2)
    return ok & np.isfinite(covs).all(axis=(1, 2))


def window_probabilities(covs: np.ndarray, max_xy: float, max_yaw: float) -> np.ndarray:
    """Per covariance (n, 3, 3): the lower bound on the probability that the largest window (max_xy, max_yaw)
    holds the true pose: the disc inscribed in the window at the largest axis's sigma (chi-square, 2
    dof) times the yaw interval's (normal), as if independent (the 2 x 2 block's largest eigenvalue in closed
    form; 0 where not finite)."""
    finite = np.isfinite(covs).all(axis=(1, 2))
    c = np.where(finite[:, None, None], covs, 0.0)
    a, b, d = c[:, 0, 0], c[:, 0, 1], c[:, 1, 1]
    var_xy = np.maximum(0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b ** 2), 1e-18)
    p = (1.0 - np.exp(-0.5 * max_xy ** 2 / var_xy)) * erf(max_yaw / np.sqrt(2.0 * np.maximum(c[:, 2, 2], 1e-18)))
    return np.where(finite, p, 0.0)


class PlaceRecognition:
    """The third stage's state on one Slam: descriptors of keyframes, and recognitions waiting for a second."""

    def __init__(self, config: PlaceRecognitionConfig) -> None:
        self.config = config
        self._descs: dict[int, np.ndarray] = {}
        self._pending: list[tuple[int, list]] = []  # (keyframe, [(k0, rel, cov, implied, submap)])
        self._attempts = 0
        self.candidates = 0  # places the descriptors retrieved and the full match tried
        self.recognitions = 0  # verified recognitions (each waits for a second)
        self.closures = 0  # closures added by this stage (pairs of agreeing recognitions)
        self.contradicted = 0  # verified matches dropped: failing a gate, or disagreeing within one attempt
        self.held = 0  # the first stage's matches held as recognitions (corroborate)
        self.edges: list[tuple[int, int]] = []  # (submap's first keyframe, current keyframe) of each closure it added

    def descriptor(self, slam, k: int, nodes: np.ndarray) -> np.ndarray:
        """Keyframe k's descriptor: its points and those of the context keyframes before it, in its frame."""
        return self.descriptors(slam, [k], nodes)[0]

    def descriptors(self, slam, ks, nodes: np.ndarray) -> np.ndarray:
        """The descriptors of keyframes ks (n, rings, sectors), those not yet made built together (one array pass
        for all their points instead of a few small ones per keyframe: an attempt builds up to hundreds)."""
        cfg = self.config
        todo = [k for k in dict.fromkeys(int(k) for k in ks) if k not in self._descs]
        if todo:
            first = [max(0, k - cfg.context_keyframes + 1) for k in todo]
            ctx = np.array([i for k, f in zip(todo, first) for i in range(f, k + 1)])
            sizes = [k + 1 - f for k, f in zip(todo, first)]
            own = np.repeat(todo, sizes)
            # each context keyframe's pose in its descriptor's frame, and its points there (transform_points')
            x, y, th = relative(nodes[own].T, nodes[ctx].T)
            c, s_ = np.cos(th), np.sin(th)
            parts = [slam.keyframes[i].points[::2] for i in ctx]
            counts = np.array([len(p) for p in parts])
            pts = np.concatenate(parts).astype(float)
            c, s_, x, y = (np.repeat(a, counts) for a in (c, s_, x, y))
            world = np.empty_like(pts)
            world[:, 0] = x + c * pts[:, 0] - s_ * pts[:, 1]
            world[:, 1] = y + s_ * pts[:, 0] + c * pts[:, 1]
            owner = np.repeat(np.repeat(np.arange(len(todo)), sizes), counts)
            self._descs.update(zip(todo, polar_descriptors(world, owner, len(todo), cfg.rings, cfg.sectors,
                                                           cfg.reach)))
        return np.stack([self._descs[int(k)] for k in ks])

    def attempt(self, slam, cur: int, pts: np.ndarray, nodes: np.ndarray) -> list:
        """Closures (current keyframe, submap's first keyframe, relative pose, covariance) the stage accepts at
        keyframe cur (match points pts, graph nodes `nodes`), or []: candidates are the old keyframes of submaps whose
        uncertainty relative to cur (Slam._path_covariances) the second stage cannot hold and that lie within it
        (the gate); searched at every `every`-th attempt that has such submaps, descriptors built at most
        descriptors_per_attempt at a time. A recognition waits (pending) for a second that agrees."""
        cfg, scfg = self.config, slam.config
        self._expire(cur)
        n_sub = min(cur - scfg.loop_min_gap, len(nodes)) // scfg.submap_keyframes
        if n_sub <= 0:
            return []
        path_cov = slam._path_covariances(cur)
        beyond = np.flatnonzero(~windows_cover(path_cov[:n_sub * scfg.submap_keyframes:scfg.submap_keyframes],
                                               scfg.matcher.gate_chi2, scfg.loop_window_max_xy,
                                               scfg.loop_window_max_yaw))
        if not len(beyond):
            return []
        self._attempts += 1
        if (self._attempts - 1) % cfg.every:
            return []
        old = np.concatenate([np.arange(s * scfg.submap_keyframes, (s + 1) * scfg.submap_keyframes)
                              for s in beyond])
        d = nodes[old, :2] - slam.pose[:2]
        cov = np.nan_to_num(path_cov[old, :2, :2], posinf=1e18)
        m2 = np.einsum("ki,kij,kj->k", d, np.linalg.pinv(cov), d)
        old = old[m2 <= scfg.matcher.gate_chi2]
        built = 0
        ready = []
        for k in old:
            if int(k) not in self._descs:
                if built >= cfg.descriptors_per_attempt:
                    continue
                built += 1
            ready.append(int(k))
        if not ready:
            return []
        ready = np.array(ready)
        descs = self.descriptors(slam, ready, nodes)
        query = self.descriptor(slam, cur, nodes)
        near = np.argsort(np.abs(ring_key(descs) - ring_key(query)).sum(axis=1), kind="stable")[:cfg.retrieved]
        sim, shift = align(query, descs[near])
        # Every place that looks like here (best first, one per window: a pick's neighbours lie in its window) is
        # verified: where two verify in different places, neither is believed (a corridor's repeated doors).
        picks = []
        for n in np.argsort(-sim, kind="stable"):
            k = int(ready[near[n]])
            if sim[n] < cfg.min_similarity or len(picks) >= cfg.verified:
                break
            if all(math.hypot(*(nodes[k, :2] - nodes[p, :2])) > cfg.window_xy for p, _ in picks):
                picks.append((k, float(shift[n]) * 2 * math.pi / cfg.sectors))
        self.candidates += len(picks)
        found = [f for f in (self._verify(slam, cur, pts, nodes, path_cov, k, dyaw) for k, dyaw in picks) if f]
        if any(math.hypot(*(a[3][:2] - b[3][:2])) > scfg.loop_agreement for a in found for b in found):
            self.contradicted += len(found)
            return []
        if not found:
            return []
        self.recognitions += len(found)
        return self._accept(cur, nodes, found)

    def corroborate(self, cur: int, nodes: np.ndarray, found: list) -> list:
        """The first stage's verified matches (k0, relative pose, covariance, implied pose, submap) of keyframe cur
        where the largest local window likely misses the true pose (Slam._vouched): recognitions as this stage's,
        each waiting for a second that agrees. The closures accepted (as attempt's), or []."""
        self._expire(cur)
        self.held += len(found)
        return self._accept(cur, nodes, found)

    def _expire(self, cur: int) -> None:
        self._pending = [p for p in self._pending if cur - p[0] <= self.config.agree_keyframes]

    def _accept(self, cur: int, nodes: np.ndarray, found: list) -> list:
        """Closures of the recognitions `found` at keyframe cur with a pending one they agree with (its pose
        carried along the chain to cur within agree_xy / agree_yaw of theirs, in other submaps), or [] (found then
        waits)."""
        cfg = self.config
        for k_a, found_a in self._pending:
            # k_a's recognised pose (through its submap's anchor as the graph now has it) carried along the chain
            chained = compose(compose(nodes[found_a[0][0]], found_a[0][1]), relative(nodes[k_a], nodes[cur]))
            d = found[0][3] - chained
            if (math.hypot(d[0], d[1]) <= cfg.agree_xy and abs(wrap(d[2])) <= cfg.agree_yaw
                    and {f[4] for f in found_a}.isdisjoint({f[4] for f in found})):
                self._pending = []
                self.closures += 1
                out = [(k_a, *f[:3]) for f in found_a] + [(cur, *f[:3]) for f in found]
                self.edges += [(f[1], f[0]) for f in out]
                return out
        self._pending.append((cur, found))
        return []

    def _verify(self, slam, cur: int, pts: np.ndarray, nodes: np.ndarray, path_cov: np.ndarray, k: int,
                dyaw: float):
        """The full match of keyframe cur in old keyframe k's submap around the descriptor's guess (cur at k's
        place, turned by dyaw), its gates, and that its correction lies beyond the fixed window: (k0, relative pose,
        covariance, implied pose, submap) or None."""
        cfg, scfg = self.config, slam.config
        sub = k // scfg.submap_keyframes
        k0 = sub * scfg.submap_keyframes
        anchor = nodes[k0]
        guess = relative(anchor, compose(nodes[k], np.array([0.0, 0.0, dyaw])))
        m = slam._match_submap(sub, anchor, pts, cfg.window_xy, cfg.window_yaw, guess)
        if m is None:
            return None
        implied = compose(anchor, m[0])
        c, s_ = math.cos(anchor[2]), math.sin(anchor[2])
        rot = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        match_cov = rot @ m[1] @ rot.T
        d = implied - slam.pose
        d[2] = wrap(d[2])
        if math.hypot(d[0], d[1]) <= scfg.loop_window_xy and abs(d[2]) <= scfg.loop_window_yaw:
            return None  # within the fixed window: the first stage's to find
        for gate in (slam._chain_covariance(k0, cur) + match_cov, path_cov[k0] + match_cov):
            if mahalanobis2(d, gate) > scfg.matcher.gate_chi2:
                self.contradicted += 1
                return None
        return k0, m[0], m[1], implied, sub

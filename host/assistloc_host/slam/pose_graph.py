"""2-D pose graph: relative-pose constraints between nodes, optimised by sparse Gauss-Newton (LDLᵀ by qdldl).

Edges marked robust (loop closures) are weighted by dynamic covariance scaling (Agarwal et al., ICRA 2013):
s = min(1, 2Φ / (Φ + χ²)) scales the edge's information by s², the closed form of switchable constraints, so a
closure that disagrees with the rest of the graph is switched off instead of bending it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import qdldl
from scipy.sparse import coo_matrix, csc_matrix, csr_matrix, diags, triu
from scipy.sparse.csgraph import dijkstra
from scipy.sparse.linalg import splu

from assistloc_host.slam.geometry import compose, relative, wrap


def edge_covariance(cov: np.ndarray, yaw: float) -> np.ndarray:
    """A pose's covariance with additive errors in its parent frame, as the error of an edge ending at it:
    e = t2v(Z⁻¹ X_i⁻¹ X_j) perturbs on the right, in the frame of the pose itself, so the translation block turns
    by -yaw (Z ⊕ e = Z + (R(yaw) e_xy, e_yaw))."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot @ cov @ rot.T


class PoseGraph:
    """Nodes are poses (x, y, yaw); an edge (i, j, z, Ω) says node j seen from node i is z with information Ω.

    Error per edge e = t2v(Z⁻¹ X_i⁻¹ X_j); minimise Σ eᵀΩe with node 0 held fixed.
    """

    def __init__(self, dcs_phi: float = 1.0) -> None:
        self.nodes: list[np.ndarray] = []
        self.edges: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self.robust: list[bool] = []
        self.dcs_phi = dcs_phi  # Φ = 1: the value of the DCS paper; a closure at χ² = 3Φ gets half weight
        self.scales = np.ones(0)  # DCS scale s per edge after the last optimisation (1 for plain edges)
        self._phases: list[list] = []  # [steps left, rescale] of a solve under way, on ...
        self._x = np.zeros((0, 3))  # ... these nodes and ...
        self._m = 0  # ... the first _m edges
        self._fixed = np.ones((0, 1, 1))
        self._tol = 1e-4
        self._ii = self._jj = np.zeros(0, int)  # the edges as arrays (_edge_arrays)
        self._z, self._om, self._robust_a = np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0, bool)
        self._pat: _Pattern | None = None  # the normal equations' sparsity for the solve under way
        self._cov = np.zeros((0, 3, 3))  # the edges' covariances Ω⁻¹ (_edge_covariances)
        self._turns: tuple[int, np.ndarray, np.ndarray] = (-1, np.zeros(0), np.zeros(0))  # (_edge_turns)

    def __getstate__(self) -> dict:
        """A copy (copy.deepcopy, pickle) leaves the normal equations' pattern out: its LDLᵀ solver cannot be
        copied, and a solve's next step remakes both (the same analysis: the same steps)."""
        return {**self.__dict__, "_pat": None}

    def add_node(self, pose) -> int:
        self.nodes.append(np.asarray(pose, float).copy())
        return len(self.nodes) - 1

    def add_edge(self, i: int, j: int, z, information, robust: bool = False) -> int:
        if not (0 <= i < len(self.nodes) and 0 <= j < len(self.nodes)) or i == j:
            raise ValueError(f"edge ({i}, {j}) needs two distinct existing nodes (have {len(self.nodes)})")
        self.edges.append((i, j, np.asarray(z, float), np.asarray(information, float)))
        self.robust.append(bool(robust))
        self.scales = np.append(self.scales, 1.0)
        return len(self.edges) - 1

    def replace_edge(self, e: int, i: int, z, information) -> None:
        """Edge e (i', j) replaced by (i, j, z, information), its robustness kept: a refined measurement, possibly
        re-tied to another node; not while a solve is under way (it measures the edges it began with)."""
        if self.solving:
            raise RuntimeError("replace_edge during a solve: apply or finish it first")
        j = self.edges[e][1]
        if not 0 <= i < len(self.nodes) or i == j:
            raise ValueError(f"edge ({i}, {j}) needs two distinct existing nodes (have {len(self.nodes)})")
        self.edges[e] = (i, j, np.asarray(z, float), np.asarray(information, float))
        if e < len(self._ii):  # the cached arrays hold it: update them in place
            self._ii[e], self._z[e], self._om[e] = i, self.edges[e][2], self.edges[e][3]
        if e < len(self._cov):
            self._cov[e] = np.linalg.inv(self.edges[e][3])
        self._turns = (-1, np.zeros(0), np.zeros(0))
        self._pat = None  # the sparsity may have changed

    def edge_chi2(self) -> np.ndarray:
        """χ² of every edge at the current nodes, unscaled."""
        if not self.edges:
            return np.zeros(0)
        err = self._linearise(np.array(self.nodes))[2]
        return _chi2(err, self._edge_arrays(len(self.edges))[3])

    def path_covariances(self, target: int, edges: np.ndarray, nodes: np.ndarray | None = None) -> np.ndarray:
        """Covariance (map frame) of node `target`'s pose given each node's, along the path of the given edges
        through the graph that makes it least uncertain in position (Dijkstra projection, Bosse et al., ICRA 2003:
        one path, the others' information ignored, so on the loose side of the marginal). Each edge's covariance
        (its information scaled by its DCS s², as the optimiser weighs it) is in the frame of its node j, whatever
        way the path runs through it, and j's yaw error swings the path's rest about node j: its share of the
        covariance at `target` is J C Jᵀ, J = [[R(θⱼ), perp(x_target - xⱼ)], [0, 1]], a sum along the path.
        Nodes the edges do not reach get an infinite covariance. `nodes`: the nodes as an array, if at hand."""
        n = len(self.nodes)
        out = np.full((n, 3, 3), np.inf)
        edges = np.asarray(edges, int)
        if n == 0:
            return out
        out[target] = 0.0
        if not len(edges):
            return out
        ii, jj = (a[edges] for a in self._edge_arrays(len(self.edges))[:2])
        x = np.array(self.nodes) if nodes is None else nodes
        cov = np.take(self._edge_covariances(), edges, axis=0) / (self.scales[edges] ** 2)[:, None, None]
        c, s = np.cos(x[jj, 2]), np.sin(x[jj, 2])
        lever = x[target, :2] - x[jj, :2]
        jac = np.zeros((len(edges), 3, 3))
        jac[:, 0, 0], jac[:, 0, 1], jac[:, 1, 0], jac[:, 1, 1] = c, -s, s, c
        jac[:, 0, 2], jac[:, 1, 2], jac[:, 2, 2] = -lever[:, 1], lever[:, 0], 1.0
        share = jac @ cov @ jac.transpose(0, 2, 1)
        weight = share[:, 0, 0] + share[:, 1, 1] + 1e-12
        # one edge per node pair, the least uncertain (parallel edges would be summed by the sparse matrix)
        lo, hi = np.minimum(ii, jj), np.maximum(ii, jj)
        order = np.lexsort((weight, hi, lo))
        first = np.r_[True, (np.diff(lo[order]) != 0) | (np.diff(hi[order]) != 0)]
        e = order[first]
        graph = coo_matrix((weight[e], (lo[e], hi[e])), shape=(n, n)).tocsr()
        _, pred = dijkstra(graph, directed=False, indices=target, return_predecessors=True)
        reached = pred >= 0
        # each reached node's edge to its predecessor, found by the pair's key among the kept edges
        keys = lo[e] * n + hi[e]
        sort = np.argsort(keys)
        node = np.flatnonzero(reached)
        p = pred[node]
        where = sort[np.searchsorted(keys[sort], np.minimum(node, p) * n + np.maximum(node, p))]
        acc = np.zeros((n, 3, 3))
        acc[node] = np.take(share, e[where], axis=0)  # np.take: x[idx] of rows, faster
        up = np.arange(n)
        up[node] = p
        # the sum along each node's path to the target by pointer jumping: acc[k] sums the edges from k to up[k]
        while np.any(up != up[up]):
            acc, up = acc + np.take(acc, up, axis=0), up[up]
        out[reached] = acc[reached]
        return out

    def _edge_covariances(self) -> np.ndarray:
        """Ω⁻¹ of every edge, grown as edges are added (they are append-only)."""
        om = self._edge_arrays(len(self.edges))[3]
        have = len(self._cov)
        if have < len(om):
            self._cov = np.concatenate([self._cov, np.linalg.inv(om[have:])])
        return self._cov

    def _normal_matrix(self) -> tuple[csr_matrix, csc_matrix]:
        """The whitened Jacobian W (rows Lᵀ Jᵢ, Lᵀ Jⱼ of each edge, s²Ω = L Lᵀ with the last solve's DCS scales) at
        the current nodes and the normal matrix H = WᵀW with node 0 held (a 10⁹ prior)."""
        m, n = len(self.edges), len(self.nodes)
        ii, jj, _, c, s, d = self._linearise(np.array(self.nodes))
        w = self._edge_arrays(m)[3] * (self.scales[:m] ** 2)[:, None, None]
        jac_j = np.zeros((m, 3, 3))
        jac_j[:, 0, 0], jac_j[:, 0, 1], jac_j[:, 1, 0], jac_j[:, 1, 1], jac_j[:, 2, 2] = c, s, -s, c, 1.0
        jac_i = -jac_j
        jac_i[:, :2, 2] += d
        lt = np.linalg.cholesky(w).transpose(0, 2, 1)  # s²Ω = L Lᵀ: the rows of LᵀJ whiten the residual
        rows = np.broadcast_to(np.arange(3 * m).reshape(m, 3, 1), (m, 3, 3))
        cols = np.arange(3)[None, None, :]
        wj = csr_matrix((np.r_[(lt @ jac_i).ravel(), (lt @ jac_j).ravel()],
                         (np.r_[rows.ravel(), rows.ravel()],
                          np.r_[np.broadcast_to(3 * ii[:, None, None] + cols, (m, 3, 3)).ravel(),
                                np.broadcast_to(3 * jj[:, None, None] + cols, (m, 3, 3)).ravel()])),
                        shape=(3 * m, 3 * n))
        return wj, (wj.T @ wj + diags(np.r_[np.full(3, 1e9), np.zeros(3 * n - 3)])).tocsc()

    def relative_covariances(self, nodes: np.ndarray) -> np.ndarray:
        """Covariance (map frame) of node b's pose given node a's, for every pair (a, b) of the given nodes, from
        the solution's own uncertainty: the marginal Σ = H⁻¹ of the Gauss-Newton information at the current nodes
        (every edge, closures weighted s²Ω as the last solve left them), C = L Σ_ab Lᵀ with L the derivative of
        b's pose relative to a's, re-expressed in the map frame: (t_b - t_a - perp(t_b - t_a) θ_a, θ_b - θ_a).
        Gauge-free (the held node 0 drops out); unlike path_covariances every path's information counts, so on a
        chain of single edges the two agree and with parallel paths this is the tighter. Σ's columns by LDLᵀ
        (qdldl), one solve per column of the given nodes."""
        nodes = np.asarray(nodes, int)
        k, n = len(nodes), len(self.nodes)
        if k == 0 or not self.edges:
            return np.full((k, k, 3, 3), np.inf)
        try:
            ldl = qdldl.Solver(triu(self._normal_matrix()[1], format="csc"), upper=True)  # as the solve's steps
        except RuntimeError:  # a node the edges do not tie to node 0: nothing relative to it is known
            return np.full((k, k, 3, 3), np.inf)
        rows = (3 * nodes[:, None] + np.arange(3)).ravel()
        sig = np.zeros((3 * k, 3 * k))
        e = np.zeros(3 * n)
        for c, r in enumerate(rows):  # Σ's columns of the given nodes, their rows kept
            e[r] = 1.0
            sig[:, c] = ldl.solve(e)[rows]
            e[r] = 0.0
        sig = 0.5 * (sig + sig.T)
        blocks = sig.reshape(k, 3, k, 3).transpose(0, 2, 1, 3)  # blocks[a, b] = Σ_ab
        x = np.array(self.nodes)[nodes]
        diag = blocks[np.arange(k), np.arange(k)]
        out = np.empty((k, k, 3, 3))
        for a0 in range(0, k, 32):  # rows of pairs in blocks, to bound the memory
            a = slice(a0, min(k, a0 + 32))
            delta = x[None, :, :2] - x[a, None, :2]  # [a, b] = t_b - t_a
            lift = np.zeros(delta.shape[:2] + (3, 6))  # over (a's pose, b's pose)
            lift[..., 0, 0] = lift[..., 1, 1] = lift[..., 2, 2] = -1.0
            lift[..., 0, 3] = lift[..., 1, 4] = lift[..., 2, 5] = 1.0
            lift[..., 0, 2], lift[..., 1, 2] = delta[..., 1], -delta[..., 0]
            joint = np.zeros(delta.shape[:2] + (6, 6))
            joint[..., :3, :3] = diag[a, None]
            joint[..., 3:, 3:] = diag[None, :]
            joint[..., :3, 3:] = blocks[a]
            joint[..., 3:, :3] = blocks[a].transpose(0, 1, 3, 2)
            out[a] = lift @ joint @ lift.transpose(0, 1, 3, 2)
        return out

    def others_covariances(self, edges: np.ndarray) -> np.ndarray:
        """For each of the given edges, the covariance (in its error's frame) of its relative pose as every other
        edge puts it, at the current nodes: with C = J H⁻¹ Jᵀ from the whole graph (J the edge's Jacobian, H the
        normal matrix of _normal_matrix, edges weighted s²Ω), removing the edge's own information W = s²Ω from H
        gives (C⁻¹ - W)⁻¹ (Woodbury). A direction the other edges do not observe gets a variance of 10⁹."""
        edges = np.asarray(edges, int)
        if not len(edges):
            return np.zeros((0, 3, 3))
        ii, jj, _, c, s, d = self._linearise(np.array(self.nodes))
        ii, jj, c, s, d = ii[edges], jj[edges], c[edges], s[edges], d[edges]
        jac = np.zeros((len(edges), 3, 6))  # over (i's pose, j's pose), as in _normal_matrix
        jac[:, 0, 3], jac[:, 0, 4], jac[:, 1, 3], jac[:, 1, 4], jac[:, 2, 5] = c, s, -s, c, 1.0
        jac[:, :, :3] = -jac[:, :, 3:]
        jac[:, :2, 2] += d
        try:
            ldl = qdldl.Solver(triu(self._normal_matrix()[1], format="csc"), upper=True)
        except RuntimeError:  # a node the edges do not tie to node 0
            return np.broadcast_to(np.eye(3) * 1e9, (len(edges), 3, 3)).copy()
        ends = np.unique(np.r_[ii, jj])
        rows = (3 * ends[:, None] + np.arange(3)).ravel()
        at = {int(k): 3 * n for n, k in enumerate(ends)}
        sig = np.zeros((len(rows), len(rows)))
        e = np.zeros(3 * len(self.nodes))
        for col, r in enumerate(rows):  # Σ's columns of the edges' ends, their rows kept
            e[r] = 1.0
            sig[:, col] = ldl.solve(e)[rows]
            e[r] = 0.0
        w = self._edge_arrays(len(self.edges))[3][edges] * (self.scales[edges] ** 2)[:, None, None]
        out = np.empty((len(edges), 3, 3))
        for k, (a, b) in enumerate(zip(ii, jj)):
            sel = np.r_[at[int(a)]:at[int(a)] + 3, at[int(b)]:at[int(b)] + 3]
            cov = jac[k] @ sig[np.ix_(sel, sel)] @ jac[k].T
            info = np.linalg.inv(0.5 * (cov + cov.T)) - w[k]
            val, vec = np.linalg.eigh(0.5 * (info + info.T))
            out[k] = (vec / np.maximum(val, 1e-9)) @ vec.T
        return out

    def redundancy(self, masks: list[np.ndarray]) -> list[float]:
        """Degrees of freedom of each mask's edges that the solution leaves to their residuals (Förstner's
        redundancy): r = 3·|mask| - tr(H⁻¹H_mask), H the Gauss-Newton normal matrix at the current nodes (edges
        weighted s²Ω with the last solve's DCS scales), H_mask the masked edges' share. The masked edges' Σ s²χ² at
        the solution has expectation r when their covariances are right; divided by 3·|mask| instead it is biased
        low by the share the solve absorbed (most of a stiff chain edge's, with an odometry edge beside it)."""
        m, n = len(self.edges), len(self.nodes)
        if m == 0 or n < 2:
            return [0.0 for _ in masks]
        wj, h = self._normal_matrix()
        lu = splu(h)
        free = 3 * n - 1e9 * float(np.trace(lu.solve(np.eye(3 * n, 3))[:3]))  # tr(H⁻¹H) less the anchor's share

        def trace(sel: np.ndarray) -> float:  # tr(H⁻¹H_sel), in blocks of right-hand sides to bound the memory
            part = wj[np.flatnonzero(np.repeat(sel, 3))]
            return sum(float(np.sum(part[k:k + 512].toarray().T * lu.solve(part[k:k + 512].T.toarray())))
                       for k in range(0, part.shape[0], 512))

        out = []
        for mask in masks:
            mask = np.asarray(mask, bool)
            # the traces of the mask and of the rest sum to `free`: the smaller side is solved for
            t = trace(mask) if 2 * mask.sum() <= m else free - trace(~mask)
            out.append(3 * float(mask.sum()) - t)
        return out

    def _dcs(self, err: np.ndarray, om: np.ndarray) -> np.ndarray:
        """DCS scale s of each of the first len(err) edges (1 for plain edges)."""
        s = np.minimum(1.0, 2.0 * self.dcs_phi / (self.dcs_phi + _chi2(err, om)))
        return np.where(self._edge_arrays(len(err))[4], s, 1.0)

    def _edge_arrays(self, m: int) -> tuple[np.ndarray, ...]:
        """i, j, z, Ω and the robust flag of the first m edges as arrays, grown from self.edges (append-only) as
        edges are added, so a step does not rebuild them from the list."""
        have = len(self._ii)
        if have < m:
            new = self.edges[have:]
            self._ii = np.concatenate([self._ii, [e[0] for e in new]]).astype(int)
            self._jj = np.concatenate([self._jj, [e[1] for e in new]]).astype(int)
            self._z = np.concatenate([self._z, [e[2] for e in new]])
            self._om = np.concatenate([self._om, [e[3] for e in new]])
            self._robust_a = np.array(self.robust)
        return self._ii[:m], self._jj[:m], self._z[:m], self._om[:m], self._robust_a[:m]

    def _linearise(self, x: np.ndarray, m: int | None = None):
        """Errors of the first m edges (all by default) at nodes x and what their Jacobians need: with
        R = R_zᵀR_iᵀ = [[c, s], [-s, c]] and d = ∂e_xy/∂θᵢ, J_j = blockdiag(R, 1) and J_i = -J_j + (d, 0)e₃ᵀ."""
        ii, jj, z, _, _ = self._edge_arrays(len(self.edges) if m is None else m)
        xi, xj = np.take(x, ii, axis=0), np.take(x, jj, axis=0)  # as x[ii], x[jj], ten times faster on rows
        ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
        cz, sz = self._edge_turns(len(ii))
        dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
        # Rᵢᵀ(tⱼ - tᵢ), then Rzᵀ(· - tz)
        lx, ly = ci * dx + si * dy, -si * dx + ci * dy
        ax, ay = lx - z[:, 0], ly - z[:, 1]
        msz, mlx = -sz, -lx
        ex = cz * ax + sz * ay
        ey = msz * ax + cz * ay
        et = wrap(xj[:, 2] - xi[:, 2] - z[:, 2])
        err = np.column_stack([ex, ey, et])
        c, s = cz * ci - sz * si, cz * si + sz * ci
        # d(Rᵢᵀ(tⱼ - tᵢ))/dθᵢ = (-sᵢdx + cᵢdy, -cᵢdx - sᵢdy) = (ly, -lx), rotated by Rzᵀ
        d = np.column_stack([cz * ly + sz * mlx, msz * ly + cz * mlx])
        return ii, jj, err, c, s, d

    def _edge_turns(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        """cos and sin of the first m edges' measured yaw, kept while m stays (a solve's steps all ask for theirs)."""
        if self._turns[0] != m:
            z = self._edge_arrays(m)[2]
            self._turns = (m, np.cos(z[:, 2]), np.sin(z[:, 2]))
        return self._turns[1], self._turns[2]

    def chi2(self) -> float:
        """Σ s²·eᵀΩe at the current nodes (robust edges scaled as the optimiser sees them)."""
        if not self.edges:
            return 0.0
        err = self._linearise(np.array(self.nodes))[2]
        om = self._edge_arrays(len(self.edges))[3]
        return float(np.sum(self._dcs(err, om) ** 2 * _chi2(err, om)))

    def optimize(self, iterations: int = 10, tol: float = 1e-4) -> float:
        """Gauss-Newton on the sparse normal equations to the end; returns the final χ²."""
        self.start_solve(iterations, tol)
        self.solve_steps(1 << 30)
        self.apply_solution()
        return self.chi2()

    def start_solve(self, iterations: int = 10, tol: float = 1e-4) -> None:
        """Begin a solve of the graph as it is now, which solve_steps advances a bounded number of steps at a time
        and apply_solution applies. Nodes and edges added meanwhile stay out of it; the nodes added since are moved
        rigidly with the last node the solve knew (their chain edges still hold).

        First with the scales of the last optimisation (a new closure at full weight), then with the scales
        re-evaluated every step: a genuine closure after a long drift starts with a χ² of thousands, and scaled from
        there it would hardly pull; once the graph has moved toward it, it keeps full weight, while one that
        disagrees with the other closures ends with a large χ² and is switched off."""
        robust = any(self.robust)
        self._phases = [[iterations, False], [iterations, True]] if robust else [[iterations, False]]
        self._x = np.array(self.nodes)
        self._m = len(self.edges)
        self._fixed = (self.scales ** 2)[:, None, None]
        self._tol = tol

    @property
    def solving(self) -> bool:
        """A solve is under way (begun, not yet ended)."""
        return bool(self._phases)

    @property
    def solution(self) -> np.ndarray:
        """The nodes the solve under way knows, at its current estimate."""
        return self._x

    def solve_steps(self, budget: int) -> bool:
        """At most `budget` Gauss-Newton steps of the solve begun by start_solve; True once it has ended."""
        x, m = self._x, self._m
        if m == 0 or len(x) < 2:
            self._phases = []
        while budget > 0 and self._phases:
            phase = self._phases[0]
            converged = self._step(x, self._fixed, phase[1], self._tol, m)
            budget -= 1
            phase[0] -= 1
            if converged or phase[0] <= 0:
                self._phases.pop(0)
        return not self._phases

    def apply_solution(self) -> None:
        """The ended solve's result becomes the nodes (those added since move with the last one it knew) and its
        DCS scales the edges' scales."""
        x, m = self._x, self._m
        n0 = len(x)
        if m == 0 or n0 < 2:
            return
        old, new = self.nodes[n0 - 1], x[n0 - 1]
        self.nodes = [row.copy() for row in x] + [compose(new, relative(old, p)) for p in self.nodes[n0:]]
        self.scales[:m] = self._dcs(self._linearise(x, m)[2], self._edge_arrays(m)[3])
        self._x, self._m = np.zeros((0, 3)), 0

    def _step(self, x: np.ndarray, fixed: np.ndarray, rescale: bool, tol: float, m: int) -> bool:
        """One Gauss-Newton step over the first m edges on x in place; True once converged."""
        n = len(x)
        ii, jj, err, c, s, d = self._linearise(x, m)
        om = self._edge_arrays(m)[3]
        w = om * ((self._dcs(err, om) ** 2)[:, None, None] if rescale else fixed)
        # The edges' blocks with the edge index last, (3, 3, m): each product below then runs over all edges at once
        # (on (m, 3, 3) the slices step through rows of three). The same products, so the same values.
        wt = np.ascontiguousarray(w.transpose(1, 2, 0))
        # W·J_j turns W's first two columns by R; W·J_i = -W·J_j + (W d̂)e₃ᵀ.
        wj = wt.copy()
        wj[:, 0] = c * wt[:, 0] - s * wt[:, 1]
        wj[:, 1] = s * wt[:, 0] + c * wt[:, 1]
        wi = -wj
        d0, d1 = np.ascontiguousarray(d.T)
        wi[:, 2] += wt[:, 0] * d0 + wt[:, 1] * d1
        # H_ii, H_ij, H_jj and node 0's anchor laid end to end, as the pattern reads them
        vals = np.empty(27 * m + 3)
        blocks = vals[:27 * m].reshape(3, 3, 3, m)
        _jacobians_t(c, s, d0, d1, wi, (blocks[0], np.empty_like(wi)))
        _jacobians_t(c, s, d0, d1, wj, (blocks[1], blocks[2]))
        vals[27 * m:] = 1e9  # node 0 anchored where it is
        grads = np.empty((2, 3, m))  # g_i, g_j
        _jacobians_t(c, s, d0, d1, np.einsum("mij,mj->mi", w, err).T, (grads[0], grads[1]))
        pat = self._pattern(n, ii, jj)
        g = np.bincount(pat.grad, grads.ravel()[pat.grad_at], 3 * n)
        # H is symmetric positive definite (every node tied to node 0, which is anchored): LDLᵀ without pivoting is
        # stable on it. Its upper triangle is summed into the pattern's matrix; qdldl orders it (approximate minimum
        # degree) and analyses it (elimination tree, L's pattern) on the solve's first step, later steps refactor only.
        pat.upper.data = np.bincount(pat.slot, vals[pat.keep_at], pat.nnz)
        try:
            if pat.ldl:
                pat.ldl[0].update(pat.upper, upper=True)
            else:
                pat.ldl.append(qdldl.Solver(pat.upper, upper=True))
        except RuntimeError as exc:  # an empty column or a zero pivot: a node the edges do not tie to node 0
            raise ValueError(f"pose graph: singular normal equations ({exc}); is every node joined to node 0?"
                             ) from exc
        dx = pat.ldl[0].solve(-g).reshape(n, 3)
        x += dx
        x[:, 2] = wrap(x[:, 2])
        return bool(np.abs(dx).max() < tol)

    def _pattern(self, n: int, ii: np.ndarray, jj: np.ndarray) -> _Pattern:
        """Sparsity of the normal equations of nodes 0..n-1 and edges ii, jj, built once per solve (both are fixed
        while it runs): the node graph's pattern with a 3×3 block per entry, its upper triangle as LDLᵀ reads it."""
        m = len(ii)
        key = (n, m)
        if self._pat is not None and self._pat.key == key:
            return self._pat
        # H has the node graph's pattern with a 3×3 block per entry: the blocks H_ii, H_ij, H_ji, H_jj of every
        # edge, then the anchor's, found column by column (rows ascending) as CSC stores them.
        keys, block = np.unique(np.r_[ii, jj, ii, jj, 0] * n + np.r_[ii, ii, jj, jj, 0], return_inverse=True)
        col = keys // n
        count = np.bincount(col, minlength=n)  # blocks per block column
        first = np.cumsum(count) - count  # the column's first block
        base = 9 * first[col] + 3 * (np.arange(len(keys)) - first[col])  # where entry (0, 0) of a block goes
        step = 3 * count[col]  # from one column of a block to the next
        r3 = np.arange(3)
        where = base[:, None, None] + step[:, None, None] * r3[None, None, :] + r3[None, :, None]  # entry (r, c)
        indices = np.empty(9 * len(keys), int)
        indices[where] = 3 * (keys % n)[:, None, None] + r3[None, :, None]
        indptr = np.r_[(9 * first[:, None] + 3 * count[:, None] * r3).ravel(), 9 * len(keys)]
        slot = np.r_[where[block[:-1]].ravel(), where[block[-1]][r3, r3]]  # the anchor: its diagonal
        grad = np.r_[(3 * ii[:, None] + r3).ravel(), (3 * jj[:, None] + r3).ravel()]
        # LDLᵀ reads the upper triangle only: the entries above the diagonal keep their CSC order, the others go.
        cols = np.repeat(np.arange(3 * n), np.diff(indptr))
        upper = indices <= cols
        place = np.cumsum(upper) - 1  # an upper entry's place among them
        keep = np.flatnonzero(upper[slot])
        matrix = csc_matrix((np.zeros(int(upper.sum())), indices[upper].astype(np.intc),
                             np.r_[0, np.cumsum(np.bincount(cols[upper], minlength=3 * n))].astype(np.intc)),
                            shape=(3 * n, 3 * n))
        # The step lays the blocks out edge index last ((3, 3, m): H_ii, H_ij, H_jj; H_ji is H_ij transposed) and the
        # gradients so ((3, m): g_i, g_j); where the entries above (edge by edge, (m, 3, 3) each) are found there. The
        # sums take their terms in the same order as before, so the same values.
        e, r, c = np.arange(m)[:, None, None], r3[None, :, None], r3[None, None, :]
        block = (3 * r + c) * m + e
        at = np.r_[block.ravel(), 9 * m + block.ravel(), 9 * m + ((3 * c + r) * m + e).ravel(), 18 * m + block.ravel(),
                   27 * m + r3]
        grad_at = np.r_[(r3[None, :] * m + np.arange(m)[:, None]).ravel(),
                        3 * m + (r3[None, :] * m + np.arange(m)[:, None]).ravel()]
        self._pat = _Pattern(key, at[keep], place[slot[keep]], matrix.nnz, matrix, [], grad, grad_at)
        return self._pat


class _Pattern(NamedTuple):
    """Where the normal equations' entries go: the step's block values at keep_at (those of H's upper triangle) sum
    into CSC entry slot of upper (its data replaced each step), factored by ldl (the solve's qdldl.Solver once made,
    its symbolic factorisation reused); its gradient values at grad_at into entry grad of the gradient."""

    key: tuple[int, int]
    keep_at: np.ndarray
    slot: np.ndarray
    nnz: int
    upper: csc_matrix
    ldl: list
    grad: np.ndarray
    grad_at: np.ndarray


def _chi2(err: np.ndarray, om: np.ndarray) -> np.ndarray:
    """eᵀΩe per edge."""
    return np.einsum("mi,mi->m", err, np.einsum("mij,mj->mi", om, err))


def _jacobians_t(c: np.ndarray, s: np.ndarray, d0: np.ndarray, d1: np.ndarray, y: np.ndarray,
                 out: tuple[np.ndarray, np.ndarray]) -> None:
    """(J_iᵀy, J_jᵀy) per edge into out, for y of shape (3, m) or (3, k, m), edge index last: J_j = blockdiag(R, 1),
    R = [[c, s], [-s, c]]; J_i = -J_j + d̂e₃ᵀ with d̂ = (d0, d1, 0)."""
    iy, jy = out
    jy[2] = y[2]
    jy[0] = c * y[0] - s * y[1]
    jy[1] = s * y[0] + c * y[1]
    np.negative(jy, out=iy)
    iy[2] += d0 * y[0] + d1 * y[1]

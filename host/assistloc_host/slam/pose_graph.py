"""2-D pose graph: relative-pose constraints between nodes, optimised by sparse Gauss-Newton (scipy.sparse).

Edges marked robust (loop closures) are weighted by dynamic covariance scaling (Agarwal et al., ICRA 2013):
s = min(1, 2Φ / (Φ + χ²)) scales the edge's information by s², the closed form of switchable constraints, so a
closure that disagrees with the rest of the graph is switched off instead of bending it.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.linalg import spsolve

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

    def edge_chi2(self) -> np.ndarray:
        """χ² of every edge at the current nodes, unscaled."""
        if not self.edges:
            return np.zeros(0)
        _, _, err, om, _, _ = self._linearise(np.array(self.nodes))
        return np.einsum("mi,mij,mj->m", err, om, err)

    def _dcs(self, err: np.ndarray, om: np.ndarray, m: int | None = None) -> np.ndarray:
        chi = np.einsum("mi,mij,mj->m", err, om, err)
        s = np.minimum(1.0, 2.0 * self.dcs_phi / (self.dcs_phi + chi))
        return np.where(np.array(self.robust[:m]), s, 1.0)

    def _linearise(self, x: np.ndarray, m: int | None = None):
        """Errors, information and Jacobians of the first m edges (all by default) at nodes x."""
        edges = self.edges[:m]
        ii = np.array([e[0] for e in edges])
        jj = np.array([e[1] for e in edges])
        z = np.array([e[2] for e in edges])
        om = np.array([e[3] for e in edges])
        xi, xj = x[ii], x[jj]
        ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
        cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
        dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
        # Rᵢᵀ(tⱼ - tᵢ), then Rzᵀ(· - tz)
        lx, ly = ci * dx + si * dy, -si * dx + ci * dy
        ex = cz * (lx - z[:, 0]) + sz * (ly - z[:, 1])
        ey = -sz * (lx - z[:, 0]) + cz * (ly - z[:, 1])
        et = wrap(xj[:, 2] - xi[:, 2] - z[:, 2])
        err = np.column_stack([ex, ey, et])
        m = len(edges)
        # RzᵀRᵢᵀ as (m, 2, 2)
        rzri = np.empty((m, 2, 2))
        rzri[:, 0, 0] = cz * ci - sz * si
        rzri[:, 0, 1] = cz * si + sz * ci
        rzri[:, 1, 0] = -(sz * ci + cz * si)
        rzri[:, 1, 1] = -sz * si + cz * ci
        # d(Rᵢᵀ(tⱼ - tᵢ))/dθᵢ = (-sᵢdx + cᵢdy, -cᵢdx - sᵢdy) = (ly, -lx), rotated by Rzᵀ
        dth = np.column_stack([cz * ly + sz * (-lx), -sz * ly + cz * (-lx)])
        a = np.zeros((m, 3, 3))
        b = np.zeros((m, 3, 3))
        a[:, :2, :2] = -rzri
        a[:, :2, 2] = dth
        a[:, 2, 2] = -1.0
        b[:, :2, :2] = rzri
        b[:, 2, 2] = 1.0
        return ii, jj, err, om, a, b

    def chi2(self) -> float:
        """Σ s²·eᵀΩe at the current nodes (robust edges scaled as the optimiser sees them)."""
        if not self.edges:
            return 0.0
        _, _, err, om, _, _ = self._linearise(np.array(self.nodes))
        s = self._dcs(err, om)
        return float(np.einsum("m,mi,mij,mj->", s ** 2, err, om, err))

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
        _, _, err, om, _, _ = self._linearise(x, m)
        self.scales[:m] = self._dcs(err, om, m)
        self._x, self._m = np.zeros((0, 3)), 0

    def _step(self, x: np.ndarray, fixed: np.ndarray, rescale: bool, tol: float, m: int) -> bool:
        """One Gauss-Newton step over the first m edges on x in place; True once converged."""
        n = len(x)
        ii, jj, err, om, a, b = self._linearise(x, m)
        om = om * ((self._dcs(err, om, m) ** 2)[:, None, None] if rescale else fixed)
        blocks = {
            (0, 0): np.einsum("mki,mkl,mlj->mij", a, om, a),
            (0, 1): np.einsum("mki,mkl,mlj->mij", a, om, b),
            (1, 1): np.einsum("mki,mkl,mlj->mij", b, om, b),
        }
        blocks[(1, 0)] = np.transpose(blocks[(0, 1)], (0, 2, 1))
        idx = (ii, jj)
        rows, cols, vals = [], [], []
        r3 = np.arange(3)
        for (p, q), blk in blocks.items():
            rr = (3 * idx[p])[:, None, None] + r3[None, :, None]
            cc = (3 * idx[q])[:, None, None] + r3[None, None, :]
            rows.append(np.broadcast_to(rr, blk.shape).ravel())
            cols.append(np.broadcast_to(cc, blk.shape).ravel())
            vals.append(blk.ravel())
        # Anchor node 0 where it is.
        rows.append(r3)
        cols.append(r3)
        vals.append(np.full(3, 1e9))
        h = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(3 * n, 3 * n)).tocsc()
        ga = np.einsum("mki,mkl,ml->mi", a, om, err)
        gb = np.einsum("mki,mkl,ml->mi", b, om, err)
        g = np.zeros(3 * n)
        np.add.at(g, (3 * ii[:, None] + r3).ravel(), ga.ravel())
        np.add.at(g, (3 * jj[:, None] + r3).ravel(), gb.ravel())
        # Minimum degree on HᵀH+H suits the symmetric normal equations (SuperLU's default COLAMD is for general A).
        dx = spsolve(h, -g, permc_spec="MMD_AT_PLUS_A").reshape(n, 3)
        x += dx
        x[:, 2] = wrap(x[:, 2])
        return bool(np.abs(dx).max() < tol)

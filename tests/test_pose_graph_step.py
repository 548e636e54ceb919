"""PoseGraph's Gauss-Newton step against a dense reference of the same normal equations (plain and DCS-scaled
edges, the anchor on node 0), edge arrays kept in step with added edges, convergence on a loop."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from assistloc_host.slam import pose_graph
from assistloc_host.slam.geometry import compose, relative, wrap
from assistloc_host.slam.pose_graph import PoseGraph


def rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def ref_error_jacobians(xi: np.ndarray, xj: np.ndarray, z: np.ndarray):
    """e = t2v(Z⁻¹Xᵢ⁻¹Xⱼ) and de/dxᵢ, de/dxⱼ, written out with 2×2 rotations:
    e_xy = R_zᵀ(Rᵢᵀ(tⱼ - tᵢ) - t_z), e_θ = θⱼ - θᵢ - θ_z."""
    e = relative(z, relative(xi, xj))
    rz_t, ri_t = rot(z[2]).T, rot(xi[2]).T
    dri_t = np.array([[-math.sin(xi[2]), math.cos(xi[2])], [-math.cos(xi[2]), -math.sin(xi[2])]])  # dRᵢᵀ/dθᵢ
    a, b = np.zeros((3, 3)), np.zeros((3, 3))
    a[:2, :2] = -rz_t @ ri_t
    a[:2, 2] = rz_t @ dri_t @ (xj[:2] - xi[:2])
    a[2, 2] = -1.0
    b[:2, :2] = rz_t @ ri_t
    b[2, 2] = 1.0
    return e, a, b


def ref_dcs(edges, robust, x, phi: float = 1.0) -> np.ndarray:
    """s = min(1, 2Φ/(Φ + χ²)) for robust edges, 1 for plain ones."""
    s = np.ones(len(edges))
    for k, ((i, j, z, om), r) in enumerate(zip(edges, robust)):
        e = ref_error_jacobians(x[i], x[j], z)[0]
        if r:
            s[k] = min(1.0, 2 * phi / (phi + e @ om @ e))
    return s


def ref_step(x: np.ndarray, edges, weights: np.ndarray) -> np.ndarray:
    """One dense Gauss-Newton step: H = Σ JᵀwΩJ + 10⁹·I on node 0, g = Σ JᵀwΩe, x ← x - H⁻¹g (yaw wrapped)."""
    n = len(x)
    h, g = np.zeros((3 * n, 3 * n)), np.zeros(3 * n)
    for (i, j, z, om), w in zip(edges, weights):
        e, a, b = ref_error_jacobians(x[i], x[j], z)
        jac = np.zeros((3, 3 * n))
        jac[:, 3 * i:3 * i + 3], jac[:, 3 * j:3 * j + 3] = a, b
        h += jac.T @ (w * om) @ jac
        g += jac.T @ (w * om) @ e
    h[:3, :3] += 1e9 * np.eye(3)
    out = x + np.linalg.solve(h, -g).reshape(n, 3)
    out[:, 2] = wrap(out[:, 2])
    return out


def random_graph(seed: int, n: int = 14) -> tuple[PoseGraph, list[bool]]:
    """A drifted walk with two edges per step (chain and odometry, as the lead's Slam adds them), full (non-diagonal)
    information matrices, and robust closures of which some are 1 m wrong (DCS turns them down)."""
    rng = np.random.default_rng(seed)
    truth = [np.zeros(3)]
    for _ in range(n - 1):
        truth.append(compose(truth[-1], [0.5, rng.normal(0, 0.1), rng.normal(0, 0.4)]))

    def info(sd):
        a = rng.normal(0, 0.3, (3, 3))
        cov = np.diag(np.square(sd)) + (a @ a.T) * np.square(sd).min()
        return np.linalg.inv(cov)

    g = PoseGraph()
    g.add_node(truth[0])
    for k in range(1, n):
        g.add_node(compose(g.nodes[-1], relative(truth[k - 1], truth[k])) + rng.normal(0, [0.05, 0.05, 0.02]))
        for sd in ([0.02, 0.02, 0.01], [0.05, 0.05, 0.03]):
            g.add_edge(k - 1, k, relative(truth[k - 1], truth[k]) + rng.normal(0, sd), info(sd))
    for c in range(8):
        i, j = sorted(rng.choice(n, 2, replace=False))
        z = relative(truth[i], truth[j]) + rng.normal(0, [0.03, 0.03, 0.01]) + ([1.0, 0, 0] if c % 3 == 0 else 0)
        g.add_edge(int(i), int(j), z, info([0.03, 0.03, 0.01]), robust=True)
    return g, list(g.robust)


def test_reference_jacobians_match_finite_differences() -> None:
    """The reference itself: its analytic Jacobians are the derivatives of its error."""
    rng = np.random.default_rng(5)
    xi, xj, z = rng.normal(0, 1, 3), rng.normal(0, 1, 3), rng.normal(0, 1, 3)
    _, a, b = ref_error_jacobians(xi, xj, z)
    for jac, which in ((a, 0), (b, 1)):
        num = np.zeros((3, 3))
        for k in range(3):
            dp = np.zeros(3)
            dp[k] = 1e-6
            plus = ref_error_jacobians(xi + dp * (which == 0), xj + dp * (which == 1), z)[0]
            minus = ref_error_jacobians(xi - dp * (which == 0), xj - dp * (which == 1), z)[0]
            num[:, k] = (plus - minus) / 2e-6
        np.testing.assert_allclose(jac, num, atol=1e-7)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_steps_match_the_dense_reference(seed: int) -> None:
    """A step with the scales of the last optimisation (here set to values in (0, 1]), then a step with the DCS
    scales re-evaluated, each equal to the dense reference to rounding; the edges' χ² and the scaled χ² too."""
    g, robust = random_graph(seed)
    rng = np.random.default_rng(seed + 10)
    g.scales[:] = np.where(robust, rng.uniform(0.2, 1.0, len(robust)), 1.0)
    edges, x0 = list(g.edges), np.array(g.nodes)
    fixed_w = g.scales ** 2

    chi = [ref_error_jacobians(x0[i], x0[j], z)[0] @ om @ ref_error_jacobians(x0[i], x0[j], z)[0]
           for i, j, z, om in edges]
    np.testing.assert_allclose(g.edge_chi2(), chi, rtol=1e-12)
    dcs0 = ref_dcs(edges, robust, x0)
    assert g.chi2() == pytest.approx(float(np.sum(dcs0 ** 2 * np.array(chi))), rel=1e-12)

    g.start_solve(iterations=1, tol=0.0)
    g.solve_steps(1)
    x1 = ref_step(x0, edges, fixed_w)
    scale = np.abs(x1 - x0).max()
    np.testing.assert_allclose(g.solution, x1, rtol=0, atol=1e-9 * scale)

    dcs1 = ref_dcs(edges, robust, x1)
    assert dcs1.min() < 0.5  # the wrong closures are really turned down in the rescaled step
    assert not g.solve_steps(0)  # the rescaled phase is still to come
    assert g.solve_steps(1)
    x2 = ref_step(x1, edges, dcs1 ** 2)
    np.testing.assert_allclose(g.solution, x2, rtol=0, atol=1e-9 * scale)
    g.apply_solution()
    np.testing.assert_allclose(g.scales, ref_dcs(edges, robust, x2), rtol=1e-9)


@pytest.mark.parametrize("seed", [4, 5])
def test_later_steps_refactor_on_the_first_steps_analysis(monkeypatch, seed: int) -> None:
    """The LDLᵀ's ordering and symbolic analysis are made on a solve's first step and reused by the steps after it,
    whose values differ (the nodes moved, the DCS scales switch wrong closures off): every step still equals the
    dense reference; a solve over a graph with an edge more makes a new analysis."""
    made = []
    solver = pose_graph.qdldl.Solver

    def counted(*args, **kwargs):
        made.append(1)
        return solver(*args, **kwargs)

    monkeypatch.setattr(pose_graph.qdldl, "Solver", counted)
    g, robust = random_graph(seed, n=20)
    edges, x = list(g.edges), np.array(g.nodes)
    fixed_w = g.scales ** 2
    g.start_solve(iterations=3, tol=0.0)
    for k in range(6):
        g.solve_steps(1)
        x_ref = ref_step(x, edges, fixed_w if k < 3 else ref_dcs(edges, robust, x) ** 2)
        np.testing.assert_allclose(g.solution, x_ref, rtol=0, atol=1e-9 * np.abs(x_ref - x).max())
        x = x_ref
    assert len(made) == 1
    g.apply_solution()
    g.add_edge(0, len(g.nodes) - 1, relative(g.nodes[0], g.nodes[-1]) + 0.05, np.eye(3) * 100.0)
    edges, x = list(g.edges), np.array(g.nodes)
    g.start_solve(iterations=1, tol=0.0)
    g.solve_steps(1)
    x_ref = ref_step(x, edges, g.scales ** 2)
    np.testing.assert_allclose(g.solution, x_ref, rtol=0, atol=1e-9 * np.abs(x_ref - x).max())
    assert len(made) == 2


def test_edges_added_between_steps_join_the_next_solve() -> None:
    """The edge arrays and the normal equations' pattern follow edges added after a solve (none stale)."""
    g, _ = random_graph(3)
    g.optimize(iterations=2)
    n = len(g.nodes)
    z = relative(g.nodes[0], g.nodes[n - 1]) + np.array([0.3, -0.2, 0.1])
    g.add_edge(0, n - 1, z, np.diag([400.0, 400.0, 900.0]))
    g.add_node(compose(g.nodes[-1], [0.5, 0.0, 0.0]))
    g.add_edge(n - 1, n, [0.5, 0.0, 0.0], np.diag([100.0, 100.0, 100.0]))
    edges, x0 = list(g.edges), np.array(g.nodes)
    g.start_solve(iterations=1, tol=0.0)
    g.solve_steps(1)
    x1 = ref_step(x0, edges, g.scales ** 2)
    np.testing.assert_allclose(g.solution, x1, rtol=0, atol=1e-9 * np.abs(x1 - x0).max())


def test_node_zero_is_anchored_and_a_loop_converges() -> None:
    """A drifted ring with a closure: node 0 stays where it was, the solve reaches the least-squares optimum (its
    reference gradient vanishes, it equals dense Gauss-Newton run to the end), and the ring closes."""
    rng = np.random.default_rng(4)
    n = 30
    truth = [np.array([3 * math.cos(a), 3 * math.sin(a), a + math.pi / 2])
             for a in np.linspace(0, 2 * math.pi, n, endpoint=False)]
    info = np.diag([1 / 0.02 ** 2, 1 / 0.02 ** 2, 1 / 0.01 ** 2])
    g = PoseGraph()
    g.add_node(truth[0] + np.array([0.4, -0.3, 0.2]))  # the anchor is not at the truth: it must stay anyway
    for k in range(1, n):
        z = relative(truth[k - 1], truth[k]) + rng.normal(0, [0.02, 0.02, 0.01])
        g.add_node(compose(g.nodes[-1], z))
        g.add_edge(k - 1, k, z, info)
    g.add_edge(0, n - 1, relative(truth[0], truth[-1]), info * 10)
    x0, edges = np.array(g.nodes), list(g.edges)
    gap0 = np.hypot(*relative(x0[0], x0[-1])[:2] - relative(truth[0], truth[-1])[:2])
    g.optimize(iterations=20, tol=1e-10)
    x = np.array(g.nodes)
    np.testing.assert_allclose(x[0], x0[0], atol=1e-6)
    ref = x0
    for _ in range(20):
        ref = ref_step(ref, edges, np.ones(len(edges)))
    np.testing.assert_allclose(x, ref, atol=1e-8)
    grad = np.zeros(3 * n)
    for i, j, z, om in edges:
        e, a, b = ref_error_jacobians(x[i], x[j], z)
        grad[3 * i:3 * i + 3] += a.T @ om @ e
        grad[3 * j:3 * j + 3] += b.T @ om @ e
    assert np.abs(grad[3:]).max() < 1e-6
    gap = np.hypot(*relative(x[0], x[-1])[:2] - relative(truth[0], truth[-1])[:2])
    assert gap0 > 0.2 and gap < 0.01


def test_a_node_without_edges_is_a_clear_error() -> None:
    """A node no edge ties to the rest leaves the normal equations singular: say so, not NaN poses."""
    g = PoseGraph()
    for p in ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]):
        g.add_node(p)
    g.add_edge(0, 1, [1.0, 0.1, 0.0], np.eye(3))
    with pytest.raises(ValueError, match="every node joined to node 0"):
        g.optimize()


def test_a_part_not_joined_to_node_zero_is_a_clear_error() -> None:
    """Two nodes tied to each other but not to node 0 float freely (a zero pivot, not an empty column): the same
    clear error."""
    g = PoseGraph()
    for p in ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]):
        g.add_node(p)
    g.add_edge(0, 1, [1.0, 0.1, 0.0], np.eye(3))
    g.add_edge(2, 3, [1.0, 0.0, 0.1], np.eye(3))
    with pytest.raises(ValueError, match="every node joined to node 0"):
        g.optimize()


def test_a_copy_mid_solve_takes_the_same_steps() -> None:
    """A graph copied (copy.deepcopy, as a Slam is) while a solve runs ends it with the same nodes as the original:
    the copy remakes the LDLᵀ's analysis the original keeps."""
    g, _ = random_graph(6)
    g.start_solve(iterations=3, tol=0.0)
    g.solve_steps(2)
    c = copy.deepcopy(g)
    g.solve_steps(1 << 30)
    c.solve_steps(1 << 30)
    np.testing.assert_array_equal(c.solution, g.solution)


def ref_linearise(x: np.ndarray, i: int, j: int, z: np.ndarray):
    """One edge's error e and what its Jacobians need (c, s of R = R_zᵀRᵢᵀ, d = ∂e_xy/∂θᵢ), by _linearise's formulas."""
    ci, si, cz, sz = np.cos(x[i, 2]), np.sin(x[i, 2]), np.cos(z[2]), np.sin(z[2])
    dx, dy = x[j, 0] - x[i, 0], x[j, 1] - x[i, 1]
    lx, ly = ci * dx + si * dy, -si * dx + ci * dy
    e = np.array([cz * (lx - z[0]) + sz * (ly - z[1]), -sz * (lx - z[0]) + cz * (ly - z[1]),
                  wrap(x[j, 2] - x[i, 2] - z[2])])
    return e, cz * ci - sz * si, cz * si + sz * ci, cz * ly + sz * (-lx), -sz * ly + cz * (-lx)


def ref_normal_equations(g: PoseGraph, x: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The step's H (upper triangle, dense) and gradient summed as the sparse step sums them, written edge by edge:
    each edge's blocks W = wΩ, Jᵢᵀ W Jᵢ, Jᵢᵀ W Jⱼ, (its transpose), Jⱼᵀ W Jⱼ and Jᵢᵀ W e, Jⱼᵀ W e from the error
    and Jacobians of _linearise's formulas, each entry added in turn: all edges' H_ii, then H_ij, H_ji, H_jj, the
    anchor last; g_i of all edges, then g_j. The same terms in the same order: the same sums to the bit."""
    n = len(x)
    h, grad = np.zeros((3 * n, 3 * n)), np.zeros(3 * n)
    blocks = {"ii": [], "ij": [], "ji": [], "jj": []}
    gi, gj = [], []
    for (i, j, z, om), w in zip(g.edges, weights):
        e, c, s, d0, d1 = ref_linearise(x, i, j, z)
        ww = om * w
        wj = ww.copy()  # W·J_j: W's first two columns turned by R = [[c, s], [-s, c]]
        wj[:, 0], wj[:, 1] = c * ww[:, 0] - s * ww[:, 1], s * ww[:, 0] + c * ww[:, 1]
        wi = -wj
        wi[:, 2] += ww[:, 0] * d0 + ww[:, 1] * d1

        def jt(y):  # (J_iᵀ y, J_jᵀ y)
            jy = y.copy()
            jy[0], jy[1] = c * y[0] - s * y[1], s * y[0] + c * y[1]
            iy = -jy
            iy[2] += d0 * y[0] + d1 * y[1]
            return iy, jy

        blocks["ii"].append((i, i, jt(wi)[0]))
        h_ij, h_jj = jt(wj)
        blocks["ij"].append((i, j, h_ij))
        blocks["ji"].append((j, i, h_ij.T))
        blocks["jj"].append((j, j, h_jj))
        y = np.einsum("mij,mj->mi", ww[None], e[None])[0]  # W e, summed as the step's einsum sums it
        a, b = jt(y)
        gi.append((i, a))
        gj.append((j, b))
    for name in ("ii", "ij", "ji", "jj"):
        for i, j, blk in blocks[name]:
            for r in range(3):
                for c in range(3):
                    if 3 * i + r <= 3 * j + c:
                        h[3 * i + r, 3 * j + c] += blk[r, c]
    for r in range(3):
        h[r, r] += 1e9
    for k, v in gi + gj:
        for r in range(3):
            grad[3 * k + r] += v[r]
    return h, grad


@pytest.mark.parametrize("seed", [0, 6])
def test_step_sums_the_normal_equations_edge_by_edge_to_the_bit(seed: int) -> None:
    """The step's blocks laid out edge index last and gathered into the LDLᵀ's matrix by a permuted index: the
    matrix and the step equal the edge-by-edge sums above to the bit, with fixed scales and re-evaluated DCS scales,
    and again on the next solve of a graph with more edges (the pattern and the edges' kept turns made anew)."""
    g, robust = random_graph(seed)
    for extra in (False, True):
        if extra:
            g.apply_solution()
            n = len(g.nodes)
            g.add_node(compose(g.nodes[-1], [0.4, 0.1, 0.2]))
            g.add_edge(n - 1, n, [0.4, 0.1, 0.2], np.diag([300.0, 200.0, 500.0]))
            g.add_edge(0, n, relative(g.nodes[0], g.nodes[n]) + 0.1, np.eye(3) * 50.0, robust=True)
        g.start_solve(iterations=1, tol=0.0)
        for rescale in (False, True):
            x = g.solution.copy()
            err = np.array([ref_linearise(x, i, j, z)[0] for i, j, z, _ in g.edges])
            weights = g._dcs(err, np.array([e[3] for e in g.edges])) ** 2 if rescale else g.scales ** 2
            h_ref, g_ref = ref_normal_equations(g, x, weights)
            g.solve_steps(1)
            pat = g._pat
            assert np.array_equal(pat.upper.toarray(), h_ref)
            want = x + pose_graph.qdldl.Solver(pat.upper, upper=True).solve(-g_ref).reshape(-1, 3)
            want[:, 2] = wrap(want[:, 2])
            assert np.array_equal(g.solution, want)

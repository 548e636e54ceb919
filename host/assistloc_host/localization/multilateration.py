"""GoT position fix: weighted nonlinear least squares on beacon ranges at a known receiver height.

Model: d_i = |(x, y, z_r) - b_i| + noise(sigma_i). Start from the closed-form linearised solution (differences
of squared ranges), refine with Gauss-Newton (step halving when the cost grows), covariance (J^T W J)^-1.
With >= 4 ranges, a chi-square test on the weighted residuals detects an inconsistent (NLOS) range; the fix is
then recomputed without each range in turn and the most probable consistent subset is kept (likelihood times
a prior from each beacon's recent exclusion rate, since NLOS faults persist).

Beacons on one line in the horizontal plane (three of a cross-shaped layout, say) fit the receiver and its
mirror image across that line equally well, and the closed-form start cannot tell them apart. With a prior
position (the caller's filter prediction) both mirror solutions are refined and the prior picks one; without,
such a set is refused as ambiguous, except as a subset in the exclusion search, which starts from the full
set's solution and so stays on its side. The prior only ever makes discrete choices (which mirror, which
beacon to exclude); it never pulls the fix.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.special import gammaincinv

from assistloc_host.localization.beacons import Beacon, BeaconTable


class Range(NamedTuple):
    """One beacon range. (dx, dy): receiver position when the range was taken minus receiver position at
    the fix time, map frame (motion compensation); zero for a static receiver."""

    beacon_id: int
    distance: float
    t: float = 0.0
    dx: float = 0.0
    dy: float = 0.0


# Refusal reasons (FixRefused.reason).
TOO_FEW_RANGES = "too_few_ranges"
COLLINEAR = "collinear_geometry"
AMBIGUOUS = "ambiguous_mirror"
GDOP_LIMIT = "gdop_limit"
INCONSISTENT = "inconsistent_ranges"
NO_CONVERGENCE = "no_convergence"

# Prior weight of a beacon without fault history, relative to its exclusion rate.
FAULT_PRIOR_FLOOR = 0.05
# Beacons whose horizontal spread across their best-fit line is below this fraction of the spread along it
# have a mirror solution.
MIRROR_RATIO = 0.1

# Range gate reasons (GotFix.gated / FixRefused.gated).
GATE_UNKNOWN_BEACON = "unknown_beacon"
GATE_NOT_FINITE = "not_finite"
GATE_TOO_SHORT = "too_short"
GATE_TOO_LONG = "too_long"
GATE_BELOW_HEIGHT = "shorter_than_height_difference"


@dataclass(frozen=True, slots=True)
class GotFix:
    """A position fix in the map frame at time t."""

    t: float
    x: float
    y: float
    cov: np.ndarray  # 2x2, m^2
    gdop: float  # horizontal dilution of precision at the fix, sqrt(trace((J^T J)^-1))
    residuals: dict[int, float]  # beacon id -> measured minus predicted range, m (used beacons)
    used: tuple[int, ...]
    excluded: tuple[int, ...] = ()  # beacons dropped as inconsistent (NLOS)
    gated: tuple[tuple[int, str], ...] = ()  # ranges refused before solving
    chi2: float = 0.0  # sum of squared weighted residuals of the used ranges

    def __bool__(self) -> bool:
        return True


@dataclass(frozen=True, slots=True)
class FixRefused:
    """No fix at time t, with the reason (one of the module's refusal constants) and a readable detail."""

    t: float
    reason: str
    detail: str
    gated: tuple[tuple[int, str], ...] = field(default=())

    def __bool__(self) -> bool:
        return False


# One usable range, as the solver's loops unpack it: (bx, by, dz2, d, w) = beacon position (motion-compensated),
# squared height difference to the receiver plane, the range, its weight 1/sigma^2. A plain tuple: it is built
# for every range of every fix, and a NamedTuple costs ten times as much to make.
_Row = tuple[float, float, float, float, float]


class NormalEquations(NamedTuple):
    """Weighted least-squares terms at one (x, y): cost r^T W r, normal matrix J^T W J (axx, axy, ayy), gradient
    J^T W r (gx, gy), unweighted J^T J (jxx, jxy, jyy, for the GDOP) and the residuals d - rho."""

    cost: float
    axx: float
    axy: float
    ayy: float
    gx: float
    gy: float
    jxx: float
    jxy: float
    jyy: float
    residuals: list[float]


class Solution(NamedTuple):
    """A converged Gauss-Newton fix: position, weighted cost (chi2), normal matrix, GDOP, residuals."""

    x: float
    y: float
    cost: float
    axx: float
    axy: float
    ayy: float
    gdop: float
    residuals: list[float]

    def covariance(self) -> np.ndarray:
        """(J^T W J)^-1."""
        det = self.axx * self.ayy - self.axy * self.axy
        return np.array([[self.ayy / det, -self.axy / det], [-self.axy / det, self.axx / det]])


def position_crlb(beacons_xyz: np.ndarray, receiver_xyz: np.ndarray, sigma: float | np.ndarray) -> np.ndarray:
    """Cramer-Rao bound of (x, y) for ranges with Gaussian noise sigma: (J^T diag(1/sigma^2) J)^-1."""
    diff = np.asarray(receiver_xyz, float)[None, :] - np.asarray(beacons_xyz, float)
    jac = diff[:, :2] / np.linalg.norm(diff, axis=1)[:, None]
    w = np.broadcast_to(1.0 / np.asarray(sigma, float) ** 2, (len(jac),))
    return np.linalg.inv(jac.T @ (w[:, None] * jac))


class Multilaterator:
    """Turns a set of beacon ranges into a GotFix, or a FixRefused saying why not."""

    def __init__(
        self,
        beacons: BeaconTable | Iterable[Beacon],
        receiver_z: float = 0.0,
        range_sigma: float = 0.05,
        range_sigma_per_m: float = 0.0,
        min_range: float = 1.0,
        max_range: float = 11.0,
        max_gdop: float = 6.0,
        outlier_alpha: float = 0.01,
        fault_memory: float = 0.05,
        max_iterations: int = 12,
        tolerance: float = 1e-7,
    ):
        if not isinstance(beacons, BeaconTable):
            beacons = BeaconTable(beacons)
        if range_sigma <= 0.0 or range_sigma_per_m < 0.0:
            raise ValueError("range_sigma must be > 0 and range_sigma_per_m >= 0")
        if not 0.0 < outlier_alpha < 1.0:
            raise ValueError(f"outlier_alpha must be within (0, 1), got {outlier_alpha}")
        if not 0.0 < min_range < max_range:
            raise ValueError(f"need 0 < min_range < max_range, got {min_range}, {max_range}")
        self.beacons = beacons
        self.receiver_z = float(receiver_z)
        self.range_sigma = float(range_sigma)
        self.range_sigma_per_m = float(range_sigma_per_m)
        self.min_range = float(min_range)
        self.max_range = float(max_range)
        self.max_gdop = float(max_gdop)
        # NLOS faults persist (a beacon behind an obstacle stays behind it): each beacon's exclusion rate,
        # an exponential average with this weight per fix, breaks ties between equally good subsets.
        self.fault_memory = float(fault_memory)
        self._fault_rate: dict[int, float] = {}
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        # Per beacon: x, y and squared height difference to the receiver plane.
        self._geometry = {b.id: (b.x, b.y, (b.z - self.receiver_z) ** 2) for b in beacons.values()}
        # chi-square acceptance threshold indexed by degrees of freedom.
        # chi2.ppf(q, k) is 2 gammaincinv(k / 2, q), its own formula: scipy.special, not scipy.stats, whose import
        # costs a second of every start
        self._chi2_limit = [math.inf] + [float(2.0 * gammaincinv(k / 2, 1.0 - outlier_alpha))
                                         for k in range(1, len(beacons) + 1)]

    # -- public -------------------------------------------------------------------------------------------
    def solve(self, t: float, ranges: Iterable[Range | tuple], prior=None) -> GotFix | FixRefused:
        """Fix at t from ranges: Range objects or (beacon_id, distance[, t, dx, dy]) tuples; the last range of a
        beacon wins. prior: optional (x, y, 2x2 covariance) of the receiver, used only to choose between
        discrete alternatives (mirror solutions, which beacon to exclude)."""
        rows, gated = self._gate(ranges)
        n = len(rows)
        if n < 3:
            return FixRefused(t, TOO_FEW_RANGES, f"{n} usable range(s), need 3", gated)
        ids, data = list(rows), list(rows.values())
        sol = self._fit(t, ids, data, prior, gated)
        if isinstance(sol, FixRefused):
            return sol
        excluded: tuple[int, ...] = ()
        if sol.cost > self._chi2_limit[n - 2]:
            best = self._exclude_one(t, ids, data, sol, prior, gated)
            if isinstance(best, FixRefused):
                return best
            k, sol = best
            excluded = (ids[k],)
            ids = ids[:k] + ids[k + 1 :]
        if n >= 4 and self.fault_memory > 0.0:
            self._remember_faults(ids, excluded)
        if sol.gdop > self.max_gdop:
            return FixRefused(t, GDOP_LIMIT, f"GDOP {sol.gdop:.2f} above the limit {self.max_gdop:.2f}", gated)
        return GotFix(t, sol.x, sol.y, sol.covariance(), sol.gdop, dict(zip(ids, sol.residuals)), tuple(ids),
                      excluded, gated, sol.cost)

    # -- steps of solve -----------------------------------------------------------------------------------
    def _gate(self, ranges: Iterable[Range | tuple]) -> tuple[dict[int, _Row], tuple[tuple[int, str], ...]]:
        """The usable ranges as rows per beacon (the beacon moved by the motion compensation), and the refused
        ones with their gate reason."""
        gated: list[tuple[int, str]] = []
        rows: dict[int, _Row] = {}
        geometry = self._geometry
        for r in ranges:
            bid, d = r[0], float(r[1])
            g = geometry.get(bid)
            if g is None:
                gated.append((bid, GATE_UNKNOWN_BEACON))
                continue
            bx, by, dz2 = g
            if not math.isfinite(d):
                gated.append((bid, GATE_NOT_FINITE))
                continue
            if d < self.min_range:
                gated.append((bid, GATE_TOO_SHORT))
                continue
            if d > self.max_range:
                gated.append((bid, GATE_TOO_LONG))
                continue
            sigma = self.range_sigma + self.range_sigma_per_m * d
            if d * d < dz2 and math.sqrt(dz2) - d > 4.0 * sigma:
                gated.append((bid, GATE_BELOW_HEIGHT))
                continue
            if len(r) > 3:
                dx, dy = float(r[3]), float(r[4])
                if not (math.isfinite(dx) and math.isfinite(dy)):
                    gated.append((bid, GATE_NOT_FINITE))
                    continue
                bx, by = bx - dx, by - dy
            rows[bid] = (bx, by, dz2, d, 1.0 / (sigma * sigma))
        return rows, tuple(gated)

    def _fit(self, t: float, ids: list[int], data: list[_Row], prior, gated) -> Solution | FixRefused:
        """All ranges: closed-form start, Gauss-Newton, the mirror choice."""
        start = _linear_start(data)
        if start is None:
            return FixRefused(t, COLLINEAR, f"beacons {ids} are collinear in the horizontal plane", gated)
        sol = self._solution(data, start[0], start[1], prior, trusted_start=False)
        if sol is None:
            return FixRefused(t, NO_CONVERGENCE, "Gauss-Newton did not converge", gated)
        if sol is AMBIGUOUS:
            return FixRefused(t, AMBIGUOUS, f"beacons {ids} lie on a line: the fix has a mirror image", gated)
        return sol

    def _exclude_one(self, t: float, ids: list[int], data: list[_Row], sol: Solution, prior,
                     gated) -> tuple[int, Solution] | FixRefused:
        """The chi-square test failed: (index of the beacon to drop, the fix without it), the most probable
        consistent subset."""
        n = len(data)
        if n < 4:
            return FixRefused(
                t, INCONSISTENT, f"ranges disagree (chi2 {sol.cost:.1f}, 3 beacons cannot isolate a bad one)", gated
            )
        best: tuple[float, int, Solution] | None = None
        for k in range(n):
            cand = self._solution(data[:k] + data[k + 1 :], sol.x, sol.y, prior, trusted_start=True)
            if cand is None or cand is AMBIGUOUS or cand.cost > self._chi2_limit[n - 3]:
                continue
            # Posterior of "beacon k is the faulty one": prior from its fault history x likelihood,
            # x the agreement with the prior position when there is one.
            score = math.log(FAULT_PRIOR_FLOOR + self._fault_rate.get(ids[k], 0.0)) - 0.5 * cand.cost
            if prior is not None:
                score -= 0.5 * _prior_distance2(cand, prior)
            if best is None or score > best[0]:
                best = (score, k, cand)
        if best is None:
            return FixRefused(
                t, INCONSISTENT, f"ranges disagree (chi2 {sol.cost:.1f}) and no single beacon explains it", gated
            )
        return best[1], best[2]

    def _remember_faults(self, used, excluded) -> None:
        a = self.fault_memory
        rate = self._fault_rate
        for bid in used:
            rate[bid] = (1.0 - a) * rate.get(bid, 0.0)
        for bid in excluded:
            rate[bid] = (1.0 - a) * rate.get(bid, 0.0) + a

    def reset_fault_memory(self) -> None:
        self._fault_rate.clear()

    # -- maths --------------------------------------------------------------------------------------------
    def _solution(self, data: list[_Row], x: float, y: float, prior, trusted_start: bool):
        """Refined solution from (x, y); for beacons on a line also from the mirror start, the prior choosing.
        None when it does not converge, AMBIGUOUS for a mirror pair with neither a prior nor a trusted start."""
        sol = self._refine(data, x, y)
        line = _mirror_line(data)
        if line is None or sol is None:
            return sol
        if prior is None:
            return sol if trusted_start else AMBIGUOUS
        (px, py), (ux, uy) = line
        # Reflect the solution across the beacons' line: keep the along-line part, negate the across part.
        ex, ey = sol.x - px, sol.y - py
        along = ex * ux + ey * uy
        other = self._refine(data, px + 2.0 * along * ux - ex, py + 2.0 * along * uy - ey)
        if other is None:
            return sol
        return min((sol, other), key=lambda c: _prior_distance2(c, prior))

    def _refine(self, data: list[_Row], x: float, y: float) -> Solution | None:
        """Gauss-Newton with step halving from (x, y); None when it does not converge."""
        ne = _normal_equations(data, x, y)
        for _ in range(self.max_iterations):
            det = ne.axx * ne.ayy - ne.axy * ne.axy
            if det <= 0.0:
                return None
            sx = (ne.ayy * ne.gx - ne.axy * ne.gy) / det
            sy = (ne.axx * ne.gy - ne.axy * ne.gx) / det
            step = 1.0
            while True:
                nx, ny = x + step * sx, y + step * sy
                trial = _normal_equations(data, nx, ny)
                if trial.cost <= ne.cost * (1.0 + 1e-12) or step < 1e-3:
                    break
                step *= 0.5
            x, y = nx, ny
            ne = trial
            if (step * step) * (sx * sx + sy * sy) < self.tolerance * self.tolerance:
                break
        else:
            return None
        det_j = ne.jxx * ne.jyy - ne.jxy * ne.jxy
        gdop = math.sqrt((ne.jxx + ne.jyy) / det_j) if det_j > 0.0 else math.inf
        return Solution(x, y, ne.cost, ne.axx, ne.axy, ne.ayy, gdop, ne.residuals)


def _normal_equations(data: list[_Row], x: float, y: float) -> NormalEquations:
    """Weighted cost, normal matrix J^T W J, gradient J^T W r, unweighted J^T J and residuals at (x, y)."""
    cost = axx = axy = ayy = gx = gy = jxx = jxy = jyy = 0.0
    res = []
    for bx, by, dz2, d, w in data:
        ex = x - bx
        ey = y - by
        rho = math.sqrt(ex * ex + ey * ey + dz2)
        r = d - rho
        ux = ex / rho
        uy = ey / rho
        wr = w * r
        cost += wr * r
        gx += wr * ux
        gy += wr * uy
        jxx += ux * ux
        jxy += ux * uy
        jyy += uy * uy
        axx += w * ux * ux
        axy += w * ux * uy
        ayy += w * uy * uy
        res.append(r)
    return NormalEquations(cost, axx, axy, ayy, gx, gy, jxx, jxy, jyy, res)


def _prior_distance2(sol: Solution, prior) -> float:
    """Squared Mahalanobis distance of a solution from the prior, with both covariances."""
    det = sol.axx * sol.ayy - sol.axy * sol.axy
    px, py, pc = prior
    sxx = sol.ayy / det + pc[0][0]
    sxy = -sol.axy / det + pc[0][1]
    syy = sol.axx / det + pc[1][1]
    dx, dy = sol.x - px, sol.y - py
    d = sxx * syy - sxy * sxy
    return (syy * dx * dx - 2.0 * sxy * dx * dy + sxx * dy * dy) / d


def _mirror_line(data: list[_Row]):
    """(point, unit direction) of the line the beacons lie on in the horizontal plane, or None if they spread."""
    n = len(data)
    bx = [x for x, _, _, _, _ in data]
    by = [y for _, y, _, _, _ in data]
    mx = sum(bx) / n
    my = sum(by) / n
    sxx = sum((x - mx) ** 2 for x in bx) / n
    sxy = sum((x - mx) * (y - my) for x, y in zip(bx, by)) / n
    syy = sum((y - my) ** 2 for y in by) / n
    half = 0.5 * (sxx + syy)
    root = math.sqrt(max(0.25 * (sxx - syy) ** 2 + sxy * sxy, 0.0))
    if half - root > MIRROR_RATIO * MIRROR_RATIO * (half + root):
        return None
    angle = 0.5 * math.atan2(2.0 * sxy, sxx - syy)  # direction of largest spread
    return (mx, my), (math.cos(angle), math.sin(angle))


def _linear_start(data: list[_Row]):
    """Closed-form start: differences of squared ranges from their mean are linear in (x, y)."""
    n = len(data)
    mbx = sum(bx for bx, _, _, _, _ in data) / n
    mby = sum(by for _, by, _, _, _ in data) / n
    a = [d * d - dz2 - bx * bx - by * by for bx, by, dz2, d, _ in data]
    ma = sum(a) / n
    suu = suv = svv = su = sv = 0.0
    for (bx, by, _, _, _), ai in zip(data, a):
        u = -2.0 * (bx - mbx)
        v = -2.0 * (by - mby)
        rhs = ai - ma
        suu += u * u
        suv += u * v
        svv += v * v
        su += u * rhs
        sv += v * rhs
    det = suu * svv - suv * suv
    if det <= 1e-9 * (suu + svv) ** 2:
        return None
    return (svv * su - suv * sv) / det, (suu * sv - suv * su) / det

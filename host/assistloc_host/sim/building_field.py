"""The building's magnetic anomaly, one per scenario and seen by every robot (map frame, gauss, 3-D).

Two parts, both static so that a map can learn them, plus optional live loads:
- induced dipoles at steel elements: a steel body of mass M in the earth field B_e carries a moment
  m = chi_a (M / rho) B_e / mu0 with the apparent susceptibility chi_a = 3 of a highly permeable sphere
  (demagnetising factor 1/3), and B(r) = mu0 / (4 pi) (3 (m . r^) r^ - m) / |r|^3;
- a smooth random field (rebar, pipes, anything not drawn): each component an independent stationary Gaussian
  field with covariance std^2 exp(-d^2 / (2 l^2)), drawn once from the seed as random Fourier features
  (Rahimi & Recht 2007), so its std and correlation length are what the scenario says;
- live loads: dipoles present only between t_on and t_off (a parked robot, a pallet moved in).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

MU0 = 4e-7 * math.pi
STEEL_DENSITY = 7850.0  # kg/m^3, carbon steel
APPARENT_SUSCEPTIBILITY = 3.0  # a highly permeable sphere in a uniform field (demagnetising factor 1/3)
TESLA_TO_GAUSS = 1e4
_MU0_4PI = MU0 / (4.0 * math.pi)
MEMO_SIZE = 64  # points remembered (moving robots fill it, a parked one's point comes back after a clear)


@dataclass(frozen=True)
class Dipole:
    """A magnetic dipole at (x, y, z) with moment (mx, my, mz) in A m^2, present for t_on <= t < t_off."""

    position: tuple[float, float, float]
    moment: tuple[float, float, float]
    t_on: float = 0.0
    t_off: float = math.inf


@dataclass
class BuildingFieldParams:
    enabled: bool = True
    random_std: float = 0.055  # gauss (5.5 uT) per component of the smooth random field (docs/scenarios.md)
    correlation_length: float = 1.9  # m, the l of the squared-exponential covariance
    features: int = 256  # random Fourier features per component
    dipoles: tuple[Dipole, ...] = field(default_factory=tuple)  # steel elements and live loads


def induced_moment(steel_kg: float, earth_field_gauss: np.ndarray) -> np.ndarray:
    """Moment (A m^2) the earth field induces in a steel body of the given mass."""
    volume = steel_kg / STEEL_DENSITY
    return APPARENT_SUSCEPTIBILITY * volume * (np.asarray(earth_field_gauss, float) / TESLA_TO_GAUSS) / MU0


def dipole_field(moment: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Field (gauss) of a dipole of moment (A m^2) at displacement r (..., 3) from it."""
    r = np.asarray(r, float)
    d = np.sqrt(np.add.reduce(r * r, axis=-1, keepdims=True))  # |r|, as np.linalg.norm sums it
    np.maximum(d, 0.05, out=d)  # inside the body the point-dipole formula is meaningless: cap at 5 cm
    rhat = r / d
    mdotr = np.add.reduce(rhat * moment, axis=-1, keepdims=True)
    return _MU0_4PI * (3.0 * mdotr * rhat - moment) / d**3 * TESLA_TO_GAUSS


class BuildingField:
    """field(x, y, z, t) -> anomaly (3,) in gauss, map frame; the earth field is not included."""

    def __init__(self, p: BuildingFieldParams, rng: np.random.Generator) -> None:
        self.p = p
        n = max(1, p.features)
        # Drawn whether or not the source is on, so the draw never depends on the switch.
        omega = rng.standard_normal((3, n, 3)) / max(p.correlation_length, 1e-9)
        phase = rng.uniform(0.0, 2.0 * math.pi, (3, n))
        self._omega = omega
        self._phase = phase
        self._omega_rows = omega.reshape(-1, 3)  # every component's features in one (3 n, 3) block: one product
        self._phase_rows = phase.reshape(-1)
        self._amp = p.random_std * math.sqrt(2.0 / n)
        self._pos = np.array([d.position for d in p.dipoles], float).reshape(-1, 3)
        self._mom = np.array([d.moment for d in p.dipoles], float).reshape(-1, 3)
        self._on = np.array([d.t_on for d in p.dipoles], float)
        self._off = np.array([d.t_off for d in p.dipoles], float)
        # Without live loads the field at a point never changes: a parked robot's magnetometer (75 Hz, for
        # the whole of a long run) asks for the same point again and again. Bounded, shared by every robot.
        self._static = bool(np.all(self._on <= 0.0) and np.all(np.isinf(self._off)))
        self._memo: dict[tuple[float, float, float], np.ndarray] = {}

    def random_part(self, pts: np.ndarray) -> np.ndarray:
        """The smooth random field at points (N, 3) -> (N, 3)."""
        pts = np.atleast_2d(np.asarray(pts, float))
        out = np.empty((len(pts), 3))
        for k in range(3):
            out[:, k] = self._amp * np.cos(pts @ self._omega[k].T + self._phase[k]).sum(axis=1)
        return out

    def dipole_part(self, pts: np.ndarray, t: float = 0.0) -> np.ndarray:
        pts = np.atleast_2d(np.asarray(pts, float))
        live = (self._on <= t) & (t < self._off)
        if not live.any():
            return np.zeros((len(pts), 3))
        # (points, dipoles, 3) at once, summed over the dipoles present at t.
        return dipole_field(self._mom[live][None, :, :], pts[:, None, :] - self._pos[live][None, :, :]).sum(axis=1)

    def field_at(self, pts: np.ndarray, t: float = 0.0) -> np.ndarray:
        if not self.p.enabled:
            return np.zeros((len(np.atleast_2d(pts)), 3))
        return self.random_part(pts) + self.dipole_part(pts, t)

    def field(self, x: float, y: float, z: float, t: float = 0.0) -> np.ndarray:
        """The field at one point: what every magnetometer sample asks for (75 Hz per robot)."""
        if not self.p.enabled:
            return np.zeros(3)
        if not self._static:
            return self._at(np.array([x, y, z]), t)
        key = (x, y, z)
        b = self._memo.get(key)
        if b is None:
            if len(self._memo) >= MEMO_SIZE:
                self._memo.clear()
            b = self._memo[key] = self._at(np.array([x, y, z]), t)
        return b.copy()

    def _at(self, p: np.ndarray, t: float) -> np.ndarray:
        """random_part + dipole_part at the point p (3,), equal bit for bit to field_at for one point: the same
        sums without the batch's broadcast axes and temporaries (tests/test_sim_sources.py)."""
        a = self._omega_rows @ p
        a += self._phase_rows
        np.cos(a, out=a)
        b = self._amp * np.add.reduce(a.reshape(3, -1), axis=1)  # ndarray.sum's reduction, without its wrapper
        if self._static:
            pos, mom = self._pos, self._mom
        else:
            live = (self._on <= t) & (t < self._off)
            if not live.any():
                return b
            pos, mom = self._pos[live], self._mom[live]
        return b + np.add.reduce(dipole_field(mom, p - pos), axis=0)

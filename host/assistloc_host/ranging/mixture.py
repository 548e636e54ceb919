"""Self-tuning Gaussian mixture for range residuals, fitted by expectation-maximisation.

The mixture p(e) = sum_k pi_k N(e; mu_k, s_k^2) describes what the range error looks like (line of sight, NLOS
detours, blunders) without a magnitude chosen in advance: it starts from a few wide components around the
stated range noise and EM moves, widens and drops them (Pfeifer & Protzel, "Expectation-Maximization for Adaptive
Mixture Models in Graph Optimization", ICRA 2019, the self-tuning model of libRSF). Used inside a least-squares
problem, the E-step gives each residual an information weight sum_k g_k / s_k^2 and a target offset (the
responsibility-weighted mean), which is the exact M-step of the states for a sum-mixture (IRLS).
"""

from __future__ import annotations

import math

import numpy as np

# Start: a core near the stated noise and ever wider, positively shifted components (NLOS makes ranges long).
_START_SCALES = (1.0, 3.0, 10.0, 30.0)
_START_SHIFTS = (0.0, 1.0, 3.0, 0.0)  # in units of the stated sigma
MIN_WEIGHT = 0.002  # a component explaining less than this share is dropped
MIN_SIGMA_FRACTION = 0.05  # no component narrower than this share of the stated sigma (EM collapse)


class SelfTuningMixture:
    """Gaussian mixture over residuals (metres). `fit` runs EM on a batch; `observe` is the online variant with
    exponential forgetting (effective memory `memory` residuals); `weights` gives the IRLS weights."""

    def __init__(self, stated_sigma: float, components: int = 4, memory: float = 2000.0):
        if not stated_sigma > 0.0:
            raise ValueError("stated_sigma must be > 0")
        k = max(1, min(components, len(_START_SCALES)))
        self.floor = MIN_SIGMA_FRACTION * stated_sigma
        self.mu = np.array(_START_SHIFTS[:k]) * stated_sigma
        self.sigma = np.array(_START_SCALES[:k]) * stated_sigma
        self.pi = np.full(k, 1.0 / k)
        self.memory = float(memory)
        # online sufficient statistics: sum g, sum g e, sum g e^2 (with forgetting), seeded by the start
        prior_n = 10.0
        self._n = self.pi * prior_n
        self._s1 = self._n * self.mu
        self._s2 = self._n * (self.sigma ** 2 + self.mu ** 2)

    def responsibilities(self, e: np.ndarray, extra_var: np.ndarray | float = 0.0) -> np.ndarray:
        """(n, k) posterior component probabilities; `extra_var` adds the state's share of the residual variance."""
        e = np.asarray(e, float)[..., None]
        var = self.sigma ** 2 + np.asarray(extra_var, float)[..., None]
        logl = np.log(self.pi) - 0.5 * np.log(var) - 0.5 * (e - self.mu) ** 2 / var
        logl -= logl.max(axis=-1, keepdims=True)
        g = np.exp(logl)
        return g / g.sum(axis=-1, keepdims=True)

    def log_likelihood(self, e: np.ndarray, extra_var: np.ndarray | float = 0.0) -> np.ndarray:
        e = np.asarray(e, float)[..., None]
        var = self.sigma ** 2 + np.asarray(extra_var, float)[..., None]
        logl = np.log(self.pi) - 0.5 * np.log(2.0 * math.pi * var) - 0.5 * (e - self.mu) ** 2 / var
        m = logl.max(axis=-1)
        return m + np.log(np.exp(logl - m[..., None]).sum(axis=-1))

    def weights(self, e: np.ndarray, extra_var: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """IRLS information weight (1/m^2) and target offset (m) of each residual."""
        g = self.responsibilities(e, extra_var)
        info = g / self.sigma ** 2
        w = info.sum(axis=-1)
        return w, (info * self.mu).sum(axis=-1) / w

    def fit(self, e: np.ndarray, iterations: int = 1) -> None:
        """EM steps on a batch of residuals (the states held fixed)."""
        e = np.asarray(e, float)
        for _ in range(iterations):
            g = self.responsibilities(e)
            n = g.sum(axis=0)
            self._set(n, (g * e[:, None]).sum(axis=0), (g * e[:, None] ** 2).sum(axis=0), len(e))

    def observe(self, e: float, extra_var: float = 0.0) -> np.ndarray:
        """Online EM step for one residual; returns its responsibilities (before the update)."""
        g = self.responsibilities(np.array([e]), extra_var)[0]
        self.accumulate(e, g)
        return g

    def accumulate(self, e: float, g: np.ndarray) -> None:
        """Add one residual with its responsibilities `g` to the forgetting statistics and refit."""
        keep = 1.0 - 1.0 / self.memory
        self._n = keep * self._n + g
        self._s1 = keep * self._s1 + g * e
        self._s2 = keep * self._s2 + g * e * e
        self._set(self._n, self._s1, self._s2, None)

    def _set(self, n: np.ndarray, s1: np.ndarray, s2: np.ndarray, total: int | None) -> None:
        total_n = np.add.reduce(n)  # ndarray.sum's reduction, without its wrapper (once per range)
        keep = n / total_n >= MIN_WEIGHT
        if not keep.all():  # the largest component always stays
            keep[np.argmax(n)] = True
            n, s1, s2 = n[keep], s1[keep], s2[keep]
        self.mu = s1 / n
        self.sigma = np.sqrt(np.maximum(s2 / n - self.mu ** 2, self.floor ** 2))
        self.pi = n / np.add.reduce(n)
        if total is None:
            self._n, self._s1, self._s2 = n, s1, s2

    def copy(self) -> SelfTuningMixture:
        c = SelfTuningMixture.__new__(SelfTuningMixture)
        c.__dict__ = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()}
        return c

    def to_dict(self) -> dict:
        order = np.argsort(-self.pi)
        return {"weight": self.pi[order].round(4).tolist(), "mean_m": self.mu[order].round(4).tolist(),
                "sigma_m": self.sigma[order].round(4).tolist()}

"""The stretched radial grid on which the fluidity equation is discretised.

The radius is mapped to a uniform coordinate ``s`` in [0, 1] by
``r(s) = R_i + L (exp(beta s) - 1) / (exp(beta) - 1)``, which can cluster nodes toward
the inner wall (``beta > 0``). The default grid is uniform (``beta = 0``): the stress
ratio falls outward, so the cooperative length is shortest far from the inner wall and
clustering was measured to cost accuracy there. A :class:`Grid` also holds the
geometric terms of the scheme of :mod:`.numerov` (``sqrt P`` with ``P = r / r_s``, and
``(sqrt P)_ss / sqrt P``). Measured accuracy and convergence: ``BENCHMARKS.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np

from bayes_rheo.forward.kernel import Z_SERIES

#: Default resolution: grid intervals per grain diameter (the cooperative length scales
#: with ``A d``, so a spacing tied to ``d`` gives the same accuracy in every cell), and
#: the least number of intervals. Measured accuracy (BENCHMARKS.md): max |d log v|
#: <= 5e-4 with Dirichlet walls; zero-flux walls with a yielded layer thinner than a
#: cell and a short cooperative length reach 4e-3 (use 24 or more per grain there).
CELLS_PER_GRAIN = 16
MIN_INTERVALS = 64


@dataclass(frozen=True)
class Grid:
    """Stretched radial grid on which the fluidity equation is discretised.

    Build it with :meth:`Grid.make`. All arrays have ``N + 1`` entries.

    Attributes
    ----------
    R_i, R_o : float
        Wall radii [m].
    n : int
        Number of intervals.
    beta : float
        Stretching (0: uniform in r; larger values cluster nodes at the inner wall).
    s : ndarray
        Uniform computational coordinate in [0, 1].
    r : ndarray
        Radii of the nodes [m].
    r_s : ndarray
        dr/ds [m].
    sqrtP : ndarray
        sqrt(r / r_s) [-].
    G : ndarray
        (sqrt P)_ss / sqrt P [-], the geometric part of Q.
    c : ndarray
        P_s / (2 P) [-], the log-derivative of sqrt P (used by zero-flux walls).
    """

    R_i: float
    R_o: float
    n: int
    beta: float
    s: np.ndarray
    r: np.ndarray
    r_s: np.ndarray
    sqrtP: np.ndarray
    G: np.ndarray
    c: np.ndarray

    @property
    def h(self) -> float:
        """Step in the computational coordinate [-]."""
        return 1.0 / self.n

    @classmethod
    def make(cls, R_i: float, R_o: float, n: int, beta: float = 0.0):
        """Build a grid.

        Parameters
        ----------
        R_i, R_o : float
            Inner and outer wall radii [m], ``0 < R_i < R_o``.
        n : int
            Number of intervals (at least 8).
        beta : float
            Stretching, ``beta >= 0``.

        Returns
        -------
        Grid
        """
        n = int(n)
        if not (0.0 < R_i < R_o):
            raise ValueError(f"need 0 < R_i < R_o, got R_i={R_i}, R_o={R_o}")
        if n < 8:
            raise ValueError(f"need at least 8 grid intervals, got n={n}")
        if beta < 0:
            raise ValueError(f"need beta >= 0, got beta={beta}")
        L = R_o - R_i
        s = np.linspace(0.0, 1.0, n + 1)
        if beta < 1e-8:
            r = R_i + L * s
            r_s = np.full_like(s, L)
        else:
            em1 = np.expm1(beta)
            r = R_i + L * np.expm1(beta * s) / em1
            r_s = L * beta * np.exp(beta * s) / em1
        r[-1] = R_o
        P = r / r_s
        P_s = 1.0 - beta * P
        P_ss = -beta * P_s
        G = P_ss / (2.0 * P) - P_s**2 / (4.0 * P**2)
        c = P_s / (2.0 * P)
        if np.min(G) / n**2 <= -Z_SERIES:
            raise ValueError(
                f"grid of {n} intervals is too coarse for a cell with R_i = {R_i} m: "
                "the spacing must stay below a fifth of R_i"
            )
        return cls(R_i, R_o, n, beta, s, r, r_s, np.sqrt(P), G, c)

    @classmethod
    def default(cls, R_i: float, R_o: float, d: float, cells_per_grain: int | None = None) -> Grid:
        """Uniform grid at the default resolution for grains of diameter ``d`` [m].

        Parameters
        ----------
        R_i, R_o : float
            Wall radii [m].
        d : float
            Grain diameter [m].
        cells_per_grain : int, optional
            Intervals per grain diameter (default ``CELLS_PER_GRAIN``).

        Returns
        -------
        Grid
        """
        per_grain = CELLS_PER_GRAIN if cells_per_grain is None else cells_per_grain
        n = max(MIN_INTERVALS, int(np.ceil(per_grain * (R_o - R_i) / d)))
        return cls.make(R_i, R_o, n, 0.0)

    def r_of_s(self, s, xp: ModuleType = np):
        """Return radius and dr/ds at computational coordinates ``s`` [m, m]."""
        L = self.R_o - self.R_i
        if self.beta < 1e-8:
            return self.R_i + L * s, L + 0.0 * s
        em1 = np.expm1(self.beta)
        e = xp.exp(self.beta * s)
        return self.R_i + L * (e - 1.0) / em1, L * self.beta * e / em1

    def s_of_r(self, r) -> np.ndarray:
        """Return the computational coordinate of radii ``r`` [m]."""
        x = (np.asarray(r, dtype=float) - self.R_i) / (self.R_o - self.R_i)
        if self.beta < 1e-8:
            return x
        return np.log1p(x * np.expm1(self.beta)) / self.beta

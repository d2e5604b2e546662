"""From the shear rate at the grid nodes to speeds: angular velocity and interpolation.

``d omega / dr = -2 gammadot / r`` with ``omega(R_o) = 0`` and ``v = r omega``. The
angular velocity is integrated with a fourth-order cumulative Newton-Cotes rule (clipped
to the bracket of its end values so it stays positive), and speeds at arbitrary radii
are interpolated with cubic Hermite polynomials in ``log(v / (R_o - r))`` using the
exact slope ``(log v)' = 1/r - 2 gammadot / v``, and in ``v`` in the cells next to the
outer wall. Namespace-generic like :mod:`.numerov` (``xp``). Measured accuracy and
convergence: ``BENCHMARKS.md``.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from bayes_rheo.forward.grid import Grid
from bayes_rheo.forward.kernel import WALL_CELLS


def angular_velocity(gammadot, *, grid: Grid, xp: ModuleType = np):
    """Angular velocity ``omega(r) = integral_r^R_o 2 gammadot / s ds`` at the nodes [rad/s].

    Parameters
    ----------
    gammadot : array, shape (N+1,)
        Shear rate at the nodes [1/s].
    grid : Grid
        The grid.
    xp : module
        Array namespace.

    Returns
    -------
    array, shape (N+1,)
        omega [1/s]; ``omega[N] = 0`` (fixed outer wall).
    """
    F = 2.0 * gammadot * (grid.r_s / grid.r) * grid.h
    F0, F1, F2, F3 = F[:-3], F[1:-2], F[2:-1], F[3:]
    mid = (-F0 + 13.0 * F1 + 13.0 * F2 - F3) / 24.0
    first = (9.0 * F[0:1] + 19.0 * F[1:2] - 5.0 * F[2:3] + F[3:4]) / 24.0
    last = (F[-4:-3] - 5.0 * F[-3:-2] + 19.0 * F[-2:-1] + 9.0 * F[-1:]) / 24.0
    cells = xp.concatenate([first, mid, last])
    # Newton-Cotes has negative weights: where F changes by a large factor per cell
    # (steep growth toward a Dirichlet outer wall) it could return a negative cell
    # integral. The exact integral of a function monotone in the cell lies between
    # h min(F) and h max(F); clipping to that bracket keeps omega > 0.
    cells = xp.clip(cells, xp.minimum(F[:-1], F[1:]), xp.maximum(F[:-1], F[1:]))
    # cells[k] is the integral over [s_k, s_{k+1}], k = 0..N-1; omega_i = sum_{k>=i} cells[k]
    tail = xp.cumsum(cells[::-1])[::-1]
    return xp.concatenate([tail, xp.zeros_like(cells[:1])])


class HermiteInterpolator:
    """Cubic Hermite interpolation of ``log v`` from grid nodes to fixed radii.

    The weights depend only on the grid and the target radii, so the same object
    serves numpy and the PyTensor likelihood. What is interpolated is
    ``log(v / (R_o - r))``, smooth toward the fixed outer wall when the wall shear rate
    is finite; the last cells, where ``v -> 0`` as ``(R_o - r)`` or faster and every
    logarithm is singular, are interpolated in ``v`` itself.

    Parameters
    ----------
    grid : Grid
        The grid.
    r : array
        Target radii [m], inside [R_i, R_o).
    """

    def __init__(self, grid: Grid, r):
        r = np.atleast_1d(np.asarray(r, dtype=float))
        if np.any(r < grid.R_i) or np.any(r >= grid.R_o):
            raise ValueError("target radii must lie in [R_i, R_o)")
        s = grid.s_of_r(r)
        k = np.clip(np.floor(s * grid.n).astype(int), 0, grid.n - 1)
        x0, x1 = grid.r[k], grid.r[k + 1]
        dx = x1 - x0
        # Hermite in r (not s): slopes are d/dr.
        t = (r - x0) / dx
        self.k = k
        self.dx = dx
        self.h00 = (1 + 2 * t) * (1 - t) ** 2
        self.h10 = t * (1 - t) ** 2
        self.h01 = t * t * (3 - 2 * t)
        self.h11 = t * t * (t - 1)
        self.in_last = k >= grid.n - WALL_CELLS
        self.r = r

    def __call__(self, v, gammadot, *, grid: Grid, xp: ModuleType = np):
        """Interpolate speeds.

        Parameters
        ----------
        v : array, shape (N+1,)
            Speeds at the nodes [m/s].
        gammadot : array, shape (N+1,)
            Shear rates at the nodes [1/s].
        grid : Grid
            The grid the nodes belong to.
        xp : module
            Array namespace.

        Returns
        -------
        array
            v at the target radii [m/s].
        """
        k, k1 = self.k, self.k + 1
        dv = v / grid.r - 2.0 * gammadot  # dv/dr, exact
        gap = np.append(grid.R_o - grid.r[:-1], 1.0)
        safe_v = xp.where(v > 0, v, 1.0)
        logw = xp.log(safe_v) - np.log(gap)
        dlogw = dv / safe_v + np.append(1.0 / gap[:-1], 0.0)
        lk = (
            self.h00 * logw[k]
            + self.h10 * self.dx * dlogw[k]
            + self.h01 * logw[k1]
            + self.h11 * self.dx * dlogw[k1]
        ) + np.log(grid.R_o - self.r)
        lin = (
            self.h00 * v[k]
            + self.h10 * self.dx * dv[k]
            + self.h01 * v[k1]
            + self.h11 * self.dx * dv[k1]
        )
        use_v = self.in_last | (v[k] <= 0) | (v[k1] <= 0)
        return xp.where(use_v, lin, xp.exp(xp.where(use_v, 0.0, lk)))


def speed_at(r, v, gammadot, *, grid: Grid) -> np.ndarray:
    """Speed [m/s] at radii ``r`` in [R_i, R_o] from its values and the shear rate at the nodes.

    Interpolated by :class:`HermiteInterpolator`; zero at the outer wall (fixed).
    """
    r = np.asarray(r, dtype=float)
    out = np.zeros(r.shape)
    inside = r < grid.R_o
    if np.any(inside):
        out[inside] = HermiteInterpolator(grid, r[inside])(v, gammadot, grid=grid)
    return out

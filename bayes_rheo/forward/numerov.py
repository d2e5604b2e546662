"""The fluidity equation (Eq. 6) discretised on a :class:`~.grid.Grid`, and its solve.

Namespace-generic: numpy here, ``pytensor.tensor`` in the likelihood (passed as ``xp``).

Because ``1 / xi^2 = |mu - mu_s|^(2 nu) / (A d)^2`` the fluidity equation is linear in
``g`` once ``mu(r)`` is known, and finite at ``mu = mu_s`` (``nu > 0``). On the grid's
coordinate ``s`` (:mod:`.grid`), with ``P = r / r_s``, the equation reads
``(P g_s)_s = r_s^2 kappa P (g - g_loc)``, ``kappa = |mu - mu_s|^(2 nu) / (A d)^2``.
The Liouville substitution ``u = sqrt(P) g`` removes the first derivative:

    u_ss = Q u - S,   Q = r_s^2 kappa + (sqrt P)_ss / sqrt P,   S = r_s^2 kappa sqrt(P) g_loc.

This is solved with a Numerov scheme whose weights are exponentially fitted
(``z = h^2 Q``)::

    w_- u[i-1] - c_i u[i] + w_+ u[i+1] = -load_i,
    w_+- = 12 / (12 + z[i+-1]),   c_i = 24 cosh(sqrt z_i) / (12 + z_i),

which is exact for constant ``Q`` and ``S`` whatever the step, fourth order for smooth
``Q``, and an M-matrix for every step (so ``g >= 0``). The load is the hat-function
moment of ``S``, integrated over the yielded part of each cell with Gauss-Legendre on
the exact ``mu(r)``: the kink of ``S`` at ``mu = mu_s`` and a yielded layer thinner
than a cell are both handled. Zero-flux walls use a third-order closure
``u_1 - u_0 = h u_0' + h^2 (2 f_0 + f_1) / 6``. :func:`fluidity_system` assembles the
tridiagonal system, :func:`solve_tridiagonal` solves it. Measured accuracy and
convergence: ``BENCHMARKS.md``.
"""

from __future__ import annotations

from types import ModuleType
from typing import Literal

import numpy as np
from scipy.linalg import solve_banded

from bayes_rheo.forward.grid import Grid
from bayes_rheo.forward.kernel import GAUSS_T0, GAUSS_T1, Z_MAX, Z_SERIES
from bayes_rheo.forward.params import FIXED_EXPONENT, YIELD_SMOOTHING

BoundaryMode = Literal["dirichlet", "zero_flux"]


def _fitted_coefficients(z, xp: ModuleType = np):
    """Return ``phi(z) = 2 (cosh sqrt z - 1)``, ``psi = phi / z``, ``sigma = sinh(sqrt z)/sqrt z``.

    Series below ``Z_SERIES`` (which covers the slightly negative ``z`` that the
    cylindrical term gives; :meth:`Grid.make` guarantees ``z > -Z_SERIES``), one
    exponential above, finite gradients on both branches.
    """
    z = xp.minimum(z, Z_MAX)
    small = z < Z_SERIES
    x = 0.5 * xp.sqrt(xp.where(small, 1.0, z))
    e = xp.exp(x)
    sh, ch = 0.5 * (e - 1.0 / e), 0.5 * (e + 1.0 / e)
    psi = xp.where(small, 1.0 + z * (1.0 / 12.0 + z * (1.0 / 360.0 + z / 20160.0)), (sh / x) ** 2)
    sigma = xp.where(small, 1.0 + z * (1.0 / 6.0 + z * (1.0 / 120.0 + z / 5040.0)), sh * ch / x)
    return psi * z, psi, sigma


def _excess_power(ad, nu):
    """``|mu - mu_s|^(2 nu)`` given ``ad = |mu - mu_s|``: ``ad`` itself at ``nu = 1/2``.

    The exponent of Eq. 7 keeps the expressions (and the graph) of the fixed-exponent
    model as they are; any other ``nu``, numeric or symbolic, is the power smoothed at
    yield, ``(ad^2 + eps^2)^nu`` (:data:`~bayes_rheo.forward.params.YIELD_SMOOTHING`), as
    the kernel's free exponent is.
    """
    return ad if _is_half(nu) else (ad * ad + YIELD_SMOOTHING * YIELD_SMOOTHING) ** nu


def _is_half(nu) -> bool:
    return isinstance(nu, (int, float)) and nu == FIXED_EXPONENT


_GAUSS_T = np.array([GAUSS_T0, GAUSS_T1])
_GAUSS_W = np.array([0.5, 0.5])


def _source_loads(
    stress_ratio, *, grid: Grid, mu_s, A, b, T, d, nu=FIXED_EXPONENT, xp: ModuleType = np
):
    """Hat-function moments of the local source over each cell.

    The source ``S = r_s^2 kappa sqrt(P) g_loc`` is proportional to
    ``((mu - mu_s)^+)^(1 + 2 nu)``: it has a kink where ``mu`` crosses ``mu_s``, and the yielded
    layer at the inner wall can be thinner than a cell. Each cell's yielded part is
    located from the linear interpolant of ``mu - mu_s`` and integrated with two-point
    Gauss-Legendre on the exact ``mu(r)``, so the load is right however thin the layer,
    fourth order where the cell is fully yielded, and continuous as the crossing passes
    a node.

    Parameters
    ----------
    stress_ratio : callable
        ``mu(r)`` [-] for radii ``r`` [m], written with the namespace ``xp``.
    grid : Grid
        The grid.
    mu_s, A, b, T, d, nu : float
        As in :func:`fluidity_system`.
    xp : module
        Array namespace.

    Returns
    -------
    left, right : arrays, shape (N,)
        ``h^2 int_0^1 (1 - t) S dt`` and ``h^2 int_0^1 t S dt`` over each cell, ``t``
        from the cell's left node.
    """
    delta = stress_ratio(grid.r) - mu_s
    a, c = delta[:-1], delta[1:]
    down = (a > 0) & (c <= 0)
    up = (a <= 0) & (c > 0)
    both = (a > 0) & (c > 0)
    safe = xp.where(down | up, a - c, 1.0)
    t_star = a / safe  # crossing of the linear interpolant (cells with a sign change)
    t_lo = xp.where(up, t_star, 0.0)
    t_hi = xp.where(down, t_star, xp.where(both | up, 1.0, 0.0))
    width = t_hi - t_lo
    h = grid.h
    s0 = grid.s[:-1]
    left = 0.0
    right = 0.0
    Ad2 = (A * d) ** 2
    for tq, wq in zip(_GAUSS_T, _GAUSS_W, strict=True):
        t = t_lo + width * tq
        r, r_s = grid.r_of_s(s0 + h * t, xp=xp)
        mu = stress_ratio(r)
        yielded = mu > mu_s  # mu_s > 0, so mu > 0 where the source is nonzero
        if _is_half(nu):
            F = (mu - mu_s) ** 2
        else:  # a positive base where unyielded too, so the power's gradient stays finite
            excess = xp.where(yielded, mu - mu_s, 1.0)
            F = excess * _excess_power(excess, nu)
        F_over_mu = xp.where(yielded, F / xp.where(yielded, mu, 1.0), 0.0)
        S = (r_s * r_s) * xp.sqrt(r / r_s) * F_over_mu / (Ad2 * b * T)
        left = left + wq * width * (1.0 - t) * S
        right = right + wq * width * t * S
    return (h * h) * left, (h * h) * right


def fluidity_system(
    stress_ratio,
    *,
    grid: Grid,
    mu_s,
    A,
    b,
    T,
    d,
    g_i=0.0,
    g_o=0.0,
    inner: BoundaryMode = "dirichlet",
    outer: BoundaryMode = "dirichlet",
    nu=FIXED_EXPONENT,
    xp: ModuleType = np,
):
    """Assemble the tridiagonal system for ``u = sqrt(P) g`` on ``grid``.

    Parameters
    ----------
    stress_ratio : callable
        ``mu(r)`` [-] at radii ``r`` [m], written with the namespace ``xp`` (the source
        is integrated inside cells, so values at the nodes are not enough).
    grid : Grid
        The grid.
    mu_s : float
        Static yield stress ratio [-].
    A : float
        Nonlocal amplitude [-].
    b : float
        Local rheology slope [-].
    T : float
        Microscopic time [s].
    d : float
        Grain diameter [m].
    g_i, g_o : float
        Wall fluidities [1/s] (used by Dirichlet walls).
    inner, outer : {"dirichlet", "zero_flux"}
        Boundary condition at each wall.
    nu : float
        Exponent of the cooperative length [-] (1/2 in Eq. 7).
    xp : module
        Array namespace.

    Returns
    -------
    lower, diag, upper, rhs : arrays, shape (N+1,)
        ``lower[0]`` and ``upper[N]`` are unused and zero.
    """
    h = grid.h
    mu = stress_ratio(grid.r)
    rs2k = grid.r_s**2 * _excess_power(xp.abs(mu - mu_s), nu) / (A * d) ** 2
    z = h * h * (rs2k + grid.G)
    phi, psi, sigma = _fitted_coefficients(z, xp=xp)
    # Loads: hat moments of the source (see _source_loads), scaled for the exponential
    # fitting so that constant Q and S are reproduced exactly.
    ml, mr = _source_loads(stress_ratio, grid=grid, mu_s=mu_s, A=A, b=b, T=T, d=d, nu=nu, xp=xp)
    # Numerov weights with exponential fitting: the neighbour weights 1/(12 + z) keep
    # the off-diagonals positive for any step; the centre weight makes the scheme
    # exact for constant Q and S.
    w = 1.0 / (12.0 + z)
    off = 12.0 * w  # = 1 - z/(12 + z)
    centre = (12.0 * psi - 2.0) * w  # Gamma(z) / z
    n = grid.n
    lower_in = off[: n - 1]
    upper_in = off[2:]
    diag_in = -(2.0 + centre[1:n] * z[1:n])
    rhs_in = -(12.0 * psi[1:n] * w[1:n]) * (mr[: n - 1] + ml[1:])
    zero, one = xp.zeros_like(z[:1]), xp.ones_like(z[:1])

    # Zero-flux walls (g_s = 0, i.e. u_s = c u): the third-order closure
    # u_1 - u_0 = h u_0' + h^2 (2 f_0 + f_1) / 6 with f = Q u - S, written with the
    # same positive weights 6 / (6 + z) and exact for constant Q when S = 0.
    w6 = 1.0 / (6.0 + z)
    cosh = 1.0 + 0.5 * phi
    if inner == "dirichlet":
        d0, u0, b0 = one, zero, grid.sqrtP[0] * g_i * one
    elif inner == "zero_flux":
        d0 = -6.0 * w6[:1] * (cosh[:1] + grid.c[0] * h * sigma[:1])
        u0 = 6.0 * w6[1:2]
        b0 = -6.0 * w6[:1] * psi[:1] * ml[:1]
    else:
        raise ValueError(f"unknown inner boundary mode {inner!r}")
    if outer == "dirichlet":
        dn, ln, bn = one, zero, grid.sqrtP[n] * g_o * one
    elif outer == "zero_flux":
        dn = -6.0 * w6[n:] * (cosh[n:] - grid.c[n] * h * sigma[n:])
        ln = 6.0 * w6[n - 1 : n]
        bn = -6.0 * w6[n:] * psi[n:] * mr[n - 1 :]
    else:
        raise ValueError(f"unknown outer boundary mode {outer!r}")

    lower = xp.concatenate([zero, lower_in, ln])
    upper = xp.concatenate([u0, upper_in, zero])
    diag = xp.concatenate([d0, diag_in, dn])
    rhs = xp.concatenate([b0, rhs_in, bn])
    return lower, diag, upper, rhs


def solve_tridiagonal(lower, diag, upper, rhs) -> np.ndarray:
    """Solve a tridiagonal system (LAPACK gtsv through scipy).

    Parameters
    ----------
    lower, diag, upper, rhs : ndarray, shape (M,)
        Sub-diagonal (``lower[0]`` unused), diagonal, super-diagonal (``upper[-1]``
        unused) and right-hand side.

    Returns
    -------
    ndarray, shape (M,)
    """
    ab = np.empty((3, diag.size))
    ab[0, 1:] = upper[:-1]
    ab[0, 0] = 0.0
    ab[1] = diag
    ab[2, :-1] = lower[1:]
    ab[2, -1] = 0.0
    return solve_banded((1, 1), ab, rhs, overwrite_ab=True, check_finite=False)

"""Forward model of the cooperative nonlocal rheology in an annular Couette cell.

This module computes with numpy and scipy only; it takes Eq. 7's exponent from
:mod:`.params` and the scheme's constants from :mod:`.kernel`, the fused kernel it is the
reference of (importing it loads numba, compiling nothing).
The PyTensor likelihood reuses the array functions below by passing its own namespace
as ``xp`` (``pytensor.tensor`` provides the same names as numpy for everything used
here), so the discretisation exists in exactly one place.

Equations (numbers as in the LaTeX source of Fazelpour, Tang & Daniels):

- microscopic time ``T = d / sqrt(P / rho)`` and inertial number ``I = gammadot T`` (Eq. 1)
- stress ratio ``mu = tau / P`` (Eq. 2), shear stress with basal friction (Eq. 9)
  ``tau(r) = S0 (R_i / r)^2 + tau0 (1 - exp(-(r - R_i) / r0))``
- local fluidity ``g_loc = (mu - mu_s) H(mu - mu_s) / (b mu T)`` (Eq. 5)
- cooperative length ``xi = A d / sqrt(|mu - mu_s|)`` (Eq. 7); with a free exponent
  ``xi = A d |mu - mu_s|^-nu`` (``nu = 1/2`` is Eq. 7; every function takes ``nu``)
- fluidity equation ``g'' + g'/r = (g - g_loc) / xi^2`` (Eq. 6)
- ``gammadot = mu g``, ``d omega / dr = -2 gammadot / r``, ``omega(R_o) = 0``, ``v = r omega``
- packing fraction ``phi(r) = phi0 (1 - exp(-(r - R_i) / r0)) + phi(R_i)`` (Eq. 8)
- empirical speed profile ``v = v0 exp(a3 r^3 + a2 r^2 + a1 r + a0)`` (Eq. 10)

Discretisation
--------------
Because ``1 / xi^2 = |mu - mu_s|^(2 nu) / (A d)^2`` the fluidity equation is linear in
``g`` once ``mu(r)`` is known, and finite at ``mu = mu_s`` (``nu > 0``). The radius is mapped to a
uniform coordinate ``s`` in [0, 1] by ``r(s) = R_i + L (exp(beta s) - 1) / (exp(beta) - 1)``,
which can cluster nodes toward the inner wall (``beta > 0``). The default grid is
uniform (``beta = 0``): the stress ratio falls outward, so the cooperative length is
shortest far from the inner wall and clustering was measured to cost accuracy there.
With ``P = r / r_s`` the equation reads ``(P g_s)_s = r_s^2 kappa P (g - g_loc)``,
``kappa = |mu - mu_s|^(2 nu) / (A d)^2``.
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
``u_1 - u_0 = h u_0' + h^2 (2 f_0 + f_1) / 6``. The angular velocity is integrated
with a fourth-order cumulative Newton-Cotes rule (clipped to the bracket of its end
values so it stays positive), and speeds at arbitrary radii are interpolated with
cubic Hermite polynomials in ``log(v / (R_o - r))`` using the exact slope
``(log v)' = 1/r - 2 gammadot / v``, and in ``v`` in the cells next to the outer wall.
Measured accuracy and convergence: ``BENCHMARKS.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np
from scipy.linalg import solve_banded

from bayes_rheo.forward.kernel import GAUSS_T0, GAUSS_T1, WALL_CELLS, Z_MAX, Z_SERIES
from bayes_rheo.forward.params import FIXED_EXPONENT

BoundaryMode = Literal["dirichlet", "zero_flux"]

#: Default resolution: grid intervals per grain diameter (the cooperative length scales
#: with ``A d``, so a spacing tied to ``d`` gives the same accuracy in every cell), and
#: the least number of intervals. Measured accuracy (BENCHMARKS.md): max |d log v|
#: <= 5e-4 with Dirichlet walls; zero-flux walls with a yielded layer thinner than a
#: cell and a short cooperative length reach 4e-3 (use 24 or more per grain there).
CELLS_PER_GRAIN = 16
MIN_INTERVALS = 64


# --------------------------------------------------------------------------------------
# Closed-form constitutive pieces (Eqs. 1-5, 7-10)
# --------------------------------------------------------------------------------------


def microscopic_time(d, rho, P):
    """Microscopic time ``T = d / sqrt(P / rho)`` (Eq. 1).

    Parameters
    ----------
    d : float
        Mean grain diameter [m].
    rho : float
        Grain material density [kg/m^3].
    P : float or array
        Pressure [Pa].

    Returns
    -------
    float or array
        T [s].
    """
    return d / (P / rho) ** 0.5


def inertial_number(gammadot, d, rho, P):
    """Inertial number ``I = gammadot T`` (Eq. 1).

    Parameters
    ----------
    gammadot : float or array
        Shear rate [1/s].
    d : float
        Grain diameter [m].
    rho : float
        Material density [kg/m^3].
    P : float or array
        Pressure [Pa].

    Returns
    -------
    float or array
        I [-].
    """
    return gammadot * microscopic_time(d, rho, P)


def shear_stress(r, *, R_i, S0, tau0, r0, xp: ModuleType = np):
    """Shear stress with basal friction, Eq. 9 (eq:tor2).

    Parameters
    ----------
    r : array
        Radius [m].
    R_i : float
        Inner wall radius [m].
    S0 : float
        Geometric stress amplitude at the inner wall [Pa].
    tau0 : float
        Basal-friction stress amplitude [Pa].
    r0 : float
        Decay length of the packing-fraction profile [m].
    xp : module
        Array namespace (numpy or pytensor.tensor).

    Returns
    -------
    array
        tau(r) [Pa].
    """
    return S0 * (R_i / r) ** 2 + tau0 * (1.0 - xp.exp(-(r - R_i) / r0))


def packing_fraction(r, *, R_i, phi0, r0, phi_i, xp: ModuleType = np):
    """Packing fraction profile, Eq. 8 (eq:pf).

    Parameters
    ----------
    r : array
        Radius [m].
    R_i : float
        Inner wall radius [m].
    phi0 : float
        ``phi(R_o) - phi(R_i)`` in the limit of a wide cell [-].
    r0 : float
        Decay length [m].
    phi_i : float
        Packing fraction at the inner wall [-].
    xp : module
        Array namespace.

    Returns
    -------
    array
        phi(r) [-].
    """
    return phi0 * (1.0 - xp.exp(-(r - R_i) / r0)) + phi_i


def local_fluidity(mu, *, mu_s, b, T, xp: ModuleType = np):
    """Local fluidity ``g_loc = (mu - mu_s) H(mu - mu_s) / (b mu T)``, Eq. 5 (eq:k2).

    Parameters
    ----------
    mu : array
        Stress ratio [-].
    mu_s : float
        Static yield stress ratio [-].
    b : float
        Local rheology slope [-].
    T : float
        Microscopic time [s].
    xp : module
        Array namespace.

    Returns
    -------
    array
        g_loc [1/s].
    """
    yielded = mu > mu_s  # no local flow at or below yield, including mu = 0
    return xp.where(yielded, (mu - mu_s) / (b * xp.where(yielded, mu, 1.0) * T), 0.0)


def cooperative_length(mu, *, mu_s, A, d, nu=FIXED_EXPONENT):
    """Cooperative length ``xi = A d / |mu - mu_s|^nu``, Eq. 7 (eq:k4) at ``nu = 1/2``.

    Parameters
    ----------
    mu : array
        Stress ratio [-].
    mu_s : float
        Static yield stress ratio [-].
    A : float
        Nonlocal amplitude [-].
    d : float
        Grain diameter [m].
    nu : float
        Exponent of the divergence at yield [-] (1/2 in Eq. 7).

    Returns
    -------
    array
        xi [m] (infinite at ``mu = mu_s``).
    """
    with np.errstate(divide="ignore"):
        return A * d / _excess_power(np.abs(np.asarray(mu, dtype=float) - mu_s), nu) ** 0.5


def local_inertial_number(mu, *, mu_s, b):
    """Local rheology ``I(mu) = (mu - mu_s) H(mu - mu_s) / b``, Eq. 4 (eq:k1).

    Parameters
    ----------
    mu : array
        Stress ratio [-].
    mu_s : float
        Static yield stress ratio [-].
    b : float
        Local rheology slope [-].

    Returns
    -------
    array
        I [-].
    """
    return np.maximum(np.asarray(mu, dtype=float) - mu_s, 0.0) / b


def empirical_speed(r, *, v0, a3, a2, a1, a0):
    """Empirical speed profile ``v0 exp(a3 r^3 + a2 r^2 + a1 r + a0)``, Eq. 10 (eq:fit_speed).

    Parameters
    ----------
    r : array
        Radius [m].
    v0 : float
        Speed scale [m/s].
    a3, a2, a1, a0 : float
        Polynomial coefficients [1/m^3, 1/m^2, 1/m, -].

    Returns
    -------
    array
        v [m/s].
    """
    r = np.asarray(r, dtype=float)
    return v0 * np.exp(((a3 * r + a2) * r + a1) * r + a0)


# --------------------------------------------------------------------------------------
# Grid
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# Discretisation (namespace-generic: numpy here, pytensor.tensor in the likelihood)
# --------------------------------------------------------------------------------------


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
    model as they are; any other ``nu``, numeric or symbolic, is a power.
    """
    return ad if _is_half(nu) else ad ** (2.0 * nu)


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


# --------------------------------------------------------------------------------------
# Forward model (numpy)
# --------------------------------------------------------------------------------------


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


@dataclass(frozen=True)
class FlowSolution:
    """Fields of a forward solve at the grid nodes (SI units).

    Attributes
    ----------
    r : ndarray
        Radii [m].
    tau : ndarray
        Shear stress [Pa].
    mu : ndarray
        Stress ratio [-].
    g : ndarray
        Cooperative fluidity [1/s].
    g_loc : ndarray
        Local fluidity [1/s].
    gammadot : ndarray
        Shear rate [1/s].
    v : ndarray
        Tangential speed [m/s].
    I : ndarray
        Inertial number [-].
    grid : Grid
        The grid.
    """

    r: np.ndarray
    tau: np.ndarray
    mu: np.ndarray
    g: np.ndarray
    g_loc: np.ndarray
    gammadot: np.ndarray
    v: np.ndarray
    I: np.ndarray  # noqa: E741
    grid: Grid

    def speed_at(self, r) -> np.ndarray:
        """Return the speed at radii ``r`` in [R_i, R_o] [m/s]."""
        r = np.asarray(r, dtype=float)
        out = np.zeros(r.shape)
        inside = r < self.grid.R_o
        if np.any(inside):
            interp = HermiteInterpolator(self.grid, r[inside])
            out[inside] = interp(self.v, self.gammadot, grid=self.grid)
        return out


def fluidity_field(
    *,
    grid: Grid,
    d,
    rho,
    P,
    S0,
    tau0,
    r0,
    mu_s,
    A,
    b,
    g_i,
    g_o,
    inner: BoundaryMode = "dirichlet",
    outer: BoundaryMode = "dirichlet",
    nu=FIXED_EXPONENT,
    solve=solve_tridiagonal,
    xp: ModuleType = np,
):
    """Stress ratio, microscopic time and cooperative fluidity at the grid nodes.

    The one place where the stress profile, the tridiagonal system and its solve are
    put together; :func:`solve_flow` calls it with numpy, the PyTensor graph with
    ``xp=pytensor.tensor`` and the tridiagonal Op as ``solve``.

    Parameters
    ----------
    grid : Grid
        The grid.
    d, rho, P, S0, tau0, r0, mu_s, A, b, g_i, g_o, inner, outer, nu
        As in :func:`solve_flow`.
    solve : callable
        ``solve(lower, diag, upper, rhs) -> u``.
    xp : module
        Array namespace.

    Returns
    -------
    mu : array
        Stress ratio [-].
    T : float
        Microscopic time [s].
    g : array
        Fluidity [1/s].
    """
    T = microscopic_time(d, rho, P)

    def stress_ratio(x):
        return shear_stress(x, R_i=grid.R_i, S0=S0, tau0=tau0, r0=r0, xp=xp) / P

    system = fluidity_system(
        stress_ratio,
        grid=grid,
        mu_s=mu_s,
        A=A,
        b=b,
        T=T,
        d=d,
        g_i=g_i,
        g_o=g_o,
        inner=inner,
        outer=outer,
        nu=nu,
        xp=xp,
    )
    return stress_ratio(grid.r), T, solve(*system) / grid.sqrtP


def solve_flow(
    *,
    R_i,
    R_o,
    d,
    rho,
    P,
    S0,
    tau0,
    r0,
    mu_s,
    A,
    b,
    g_i=0.0,
    g_o=0.0,
    inner: BoundaryMode = "dirichlet",
    outer: BoundaryMode = "dirichlet",
    grid: Grid | None = None,
    rheology: str = "cooperative",
    nu=FIXED_EXPONENT,
) -> FlowSolution:
    """Solve the cooperative model (or, with ``rheology="local"``, the local law) in the annulus.

    With the local rheology ``g = g_loc`` (no fluidity equation: ``A``, ``g_i``, ``g_o``
    and the boundary modes are not used), the same model as the likelihood kernel's
    local mode.

    Parameters
    ----------
    R_i, R_o : float
        Inner (rotating) and outer (fixed) wall radii [m].
    d : float
        Mean grain diameter [m].
    rho : float
        Grain density [kg/m^3].
    P : float
        Pressure, uniform [Pa].
    S0 : float
        Geometric shear stress amplitude (torque term) [Pa].
    tau0 : float
        Basal friction stress amplitude [Pa].
    r0 : float
        Basal-friction decay length [m].
    mu_s : float
        Static yield stress ratio [-].
    A : float
        Nonlocal amplitude [-].
    b : float
        Local rheology slope [-].
    g_i, g_o : float
        Wall fluidities for Dirichlet walls [1/s].
    inner, outer : {"dirichlet", "zero_flux"}
        Boundary condition at each wall.
    grid : Grid, optional
        Grid to use; default ``Grid.default(R_i, R_o, d)``.
    rheology : {"cooperative", "local"}
        The rheology.
    nu : float
        Exponent of the cooperative length, ``xi = A d |mu - mu_s|^-nu`` (1/2: Eq. 7).

    Returns
    -------
    FlowSolution
    """
    if grid is None:
        grid = Grid.default(R_i, R_o, d)
    elif not (np.isclose(grid.R_i, R_i) and np.isclose(grid.R_o, R_o)):
        raise ValueError("grid radii do not match R_i, R_o")
    r = grid.r
    if rheology not in ("cooperative", "local"):
        raise ValueError(f"rheology: expected 'cooperative' or 'local', got {rheology!r}")
    if rheology == "local":
        T = microscopic_time(d, rho, P)
        mu = shear_stress(r, R_i=R_i, S0=S0, tau0=tau0, r0=r0) / P
        g = local_fluidity(mu, mu_s=mu_s, b=b, T=T)
        gammadot = mu * g
        v = r * angular_velocity(gammadot, grid=grid)
        return FlowSolution(r, mu * P, mu, g, g, gammadot, v, gammadot * T, grid)
    mu, T, g = fluidity_field(
        grid=grid,
        d=d,
        rho=rho,
        P=P,
        S0=S0,
        tau0=tau0,
        r0=r0,
        mu_s=mu_s,
        A=A,
        b=b,
        g_i=g_i,
        g_o=g_o,
        inner=inner,
        outer=outer,
        nu=nu,
    )
    tau = mu * P
    g_loc = local_fluidity(mu, mu_s=mu_s, b=b, T=T)
    gammadot = mu * g
    v = r * angular_velocity(gammadot, grid=grid)
    return FlowSolution(r, tau, mu, g, g_loc, gammadot, v, gammadot * T, grid)


def speed_profile(
    r,
    *,
    R_i,
    R_o,
    d,
    rho,
    P,
    S0,
    tau0,
    r0,
    mu_s,
    A,
    b,
    g_i,
    g_o,
    inner: BoundaryMode = "dirichlet",
    outer: BoundaryMode = "dirichlet",
    grid: Grid | None = None,
    nu=FIXED_EXPONENT,
) -> np.ndarray:
    """Tangential speed of the cooperative model at radii ``r`` [m/s].

    The stable entry point of the forward model. See :func:`solve_flow` for the
    parameters; ``r`` [m] must lie in [R_i, R_o].

    Returns
    -------
    ndarray
        v(r) [m/s], same shape as ``r``.
    """
    sol = solve_flow(
        R_i=R_i,
        R_o=R_o,
        d=d,
        rho=rho,
        P=P,
        S0=S0,
        tau0=tau0,
        r0=r0,
        mu_s=mu_s,
        A=A,
        b=b,
        g_i=g_i,
        g_o=g_o,
        inner=inner,
        outer=outer,
        grid=grid,
        nu=nu,
    )
    r = np.asarray(r, dtype=float)
    if np.any(r < R_i) or np.any(r > R_o):
        raise ValueError(f"radii must lie in [R_i, R_o] = [{R_i}, {R_o}]")
    return sol.speed_at(r)

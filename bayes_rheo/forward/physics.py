"""Forward model of the cooperative nonlocal rheology in an annular Couette cell.

The constitutive laws and the solve of a flow (:func:`solve_flow`, :func:`speed_profile`).
The discretisation they solve with is in three modules, each documenting its part: the
radial grid (:mod:`.grid`), the fluidity equation's Numerov scheme and tridiagonal solve
(:mod:`.numerov`), and the angular velocity and the speed at any radius (:mod:`.speed`).
All of them compute with numpy and scipy only; they take Eq. 7's exponent from
:mod:`.params` and the scheme's constants from :mod:`.kernel`, the fused kernel they are
the reference of (importing it loads numba, compiling nothing).
The PyTensor likelihood reuses the array functions by passing its own namespace
as ``xp`` (``pytensor.tensor`` provides the same names as numpy for everything used
there), so the discretisation exists in exactly one place.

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

Measured accuracy and convergence: ``BENCHMARKS.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np

from bayes_rheo.forward.grid import Grid
from bayes_rheo.forward.numerov import (
    BoundaryMode,
    _excess_power,
    fluidity_system,
    solve_tridiagonal,
)
from bayes_rheo.forward.params import FIXED_EXPONENT
from bayes_rheo.forward.speed import angular_velocity, speed_at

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
        xi [m] (infinite at ``mu = mu_s`` at ``nu = 1/2``; any other ``nu`` smooths the
        distance from yield, :data:`~bayes_rheo.forward.params.YIELD_SMOOTHING`).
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
# Forward model (numpy)
# --------------------------------------------------------------------------------------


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
        return speed_at(r, self.v, self.gammadot, grid=self.grid)


@dataclass(frozen=True)
class LocalFlowSolution(FlowSolution):
    """A flow of the local rheology; ``speed_at`` is exact, not interpolated from the nodes.

    Attributes
    ----------
    stress : dict
        The keywords of :func:`local_angular_velocity` but ``x``.
    """

    stress: dict

    def speed_at(self, r) -> np.ndarray:
        """Return the speed at radii ``r`` in [R_i, R_o] [m/s]."""
        r = np.asarray(r, dtype=float)
        if np.any(r < self.grid.R_i) or np.any(r > self.grid.R_o):
            raise ValueError(
                f"target radii must lie in [R_i, R_o] = [{self.grid.R_i}, {self.grid.R_o}]"
            )
        return r * local_angular_velocity(r, **self.stress)


#: Subdivisions of the cell and Gauss-Legendre points per piece of the local rheology's
#: quadrature (:func:`local_angular_velocity`): exact to rounding for Eq. 9's profile.
LOCAL_PIECES, LOCAL_POINTS = 4096, 16


def local_angular_velocity(x, *, R_i, R_o, P, S0, tau0, r0, mu_s, b, T) -> np.ndarray:
    """Angular velocity of the local rheology, ``omega(x) = int_x^R_o 2 gammadot / s ds`` [1/s].

    ``gammadot = (mu - mu_s)^+ / (b T)`` (Eq. 4-5) on Eq. 9's stress ratio, ``omega(R_o)
    = 0``. The cell is cut at ``x``, at every flow front (each sign change of ``mu - mu_s``
    on ``LOCAL_PIECES`` pieces, placed by :func:`scipy.optimize.brentq`) and into
    ``LOCAL_PIECES`` pieces; Gauss-Legendre of ``LOCAL_POINTS`` points integrates each
    piece, on each of which the integrand is smooth (zero where unyielded). The reference
    of the likelihood kernel's local mode: no interpolation, so right at a ring just short
    of a front, where the speed goes to zero as the square of the distance.
    """
    from scipy.optimize import brentq

    x = np.asarray(x, dtype=float)
    stress = dict(R_i=R_i, S0=S0, tau0=tau0, r0=r0)

    def excess(s):
        return shear_stress(s, **stress) / P - mu_s

    s = np.linspace(R_i, R_o, LOCAL_PIECES + 1)
    e = excess(s)
    cross = np.nonzero((e[:-1] > 0) != (e[1:] > 0))[0]
    fronts = [brentq(excess, s[i], s[i + 1], xtol=1e-15 * R_o, rtol=1e-15) for i in cross]
    edges = np.unique(np.concatenate([s, fronts, np.clip(x.ravel(), R_i, R_o)]))
    t, w = np.polynomial.legendre.leggauss(LOCAL_POINTS)
    lo, width = edges[:-1], np.diff(edges)
    q = lo[:, None] + 0.5 * width[:, None] * (t + 1.0)
    f = 2.0 * np.maximum(excess(q), 0.0) / (b * T * q)
    piece = 0.5 * width * (f @ w)
    omega = np.append(np.cumsum(piece[::-1])[::-1], 0.0)  # at every edge, 0 at R_o
    return omega[np.searchsorted(edges, np.clip(x, R_i, R_o))]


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
    local mode, and a :class:`LocalFlowSolution`: its speeds are the exact quadrature
    (:func:`local_angular_velocity`), not the grid's.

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
    rheology : {"cooperative", "local", "gradient"}
        The rheology. The gradient one (:mod:`bayes_rheo.forward.gradient`) takes ``A`` as
        its amplitude's square root and its Dirichlet walls at ``I_w = g_w mu_w T``.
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
    if rheology not in ("cooperative", "local", "gradient"):
        raise ValueError(
            f"rheology: expected 'cooperative', 'local' or 'gradient', got {rheology!r}"
        )
    if rheology == "gradient":
        return _gradient_flow(
            grid, d=d, rho=rho, P=P, S0=S0, tau0=tau0, r0=r0, mu_s=mu_s, A=A, b=b, g_i=g_i,
            g_o=g_o, inner=inner, outer=outer,
        )  # fmt: skip
    if rheology == "local":
        T = microscopic_time(d, rho, P)
        mu = shear_stress(r, R_i=R_i, S0=S0, tau0=tau0, r0=r0) / P
        g = local_fluidity(mu, mu_s=mu_s, b=b, T=T)
        gammadot = mu * g
        stress = dict(R_i=R_i, R_o=R_o, P=P, S0=S0, tau0=tau0, r0=r0, mu_s=mu_s, b=b, T=T)
        v = r * local_angular_velocity(r, **stress)
        return LocalFlowSolution(r, mu * P, mu, g, g, gammadot, v, gammadot * T, grid, stress)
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


def _gradient_flow(grid, *, d, rho, P, S0, tau0, r0, mu_s, A, b, g_i, g_o, inner, outer):
    """Solve the gradient rheology's flow as a :class:`FlowSolution` (``g = I / (mu T)``)."""
    from bayes_rheo.forward.gradient import solve_inertial_number

    r = grid.r
    T = microscopic_time(d, rho, P)
    mu = shear_stress(r, R_i=grid.R_i, S0=S0, tau0=tau0, r0=r0) / P
    I, _ = solve_inertial_number(  # noqa: E741
        mu, grid=grid, d=d, mu_s=mu_s, A=A, b=b, I_i=g_i * mu[0] * T, I_o=g_o * mu[-1] * T,
        inner=inner, outer=outer,
    )  # fmt: skip
    gammadot = I / T
    g = gammadot / mu
    v = r * angular_velocity(gammadot, grid=grid)
    g_loc = local_fluidity(mu, mu_s=mu_s, b=b, T=T)
    return FlowSolution(r, mu * P, mu, g, g_loc, gammadot, v, I, grid)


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

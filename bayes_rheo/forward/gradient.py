"""Forward model of the gradient rheology (Bouzid et al., PRL 111, 238301, 2013) in the cell.

What the equation rests on: the authors' abstracts (arXiv 1301.3308, 1312.4984,
1510.06965) describe a nonlocal relation from a gradient expansion of the local rheology
mu(I), whose relaxation length diverges as ``|mu - mu_s|^(-1/2)`` on both sides of yield
and whose fluidity variable is I itself. Its written form here is a public transcription
(a Basilisk sandbox code citing Bouzid 2013 and Lin & Yang 2021), not the paper's own
text::

    mu = mu_loc(I) (1 - nu d^2 lap(I) / I),    mu_loc(I) = mu_s + b I  (Eq. 4)

It is checked against the published properties, not against the paper: the
uniform-stress limit (``lap I = 0`` and ``mu = mu_loc(I)``), the two relaxation lengths
of :func:`relaxation_lengths` (measured on the solve, ``tests/test_gradient.py``) and an
independent solver (scipy's ``solve_bvp``). ``nu`` plays the part of the cooperative
model's ``A^2``; this module takes ``A = sqrt(nu)``, so that the length below yield,
``l = A d sqrt(mu_s / (mu_s - mu))``, reads like Eq. 7's ``xi = A d / sqrt(mu_s - mu)``.

In the annulus::

    A^2 d^2 (I'' + I'/r) = I (1 - mu(r) / (mu_s + b I))

with ``mu(r) = tau(r) / P`` from Eq. 9, which may cross yield anywhere (the basal
friction can lift it past yield near the outer wall). Walls: a given I
(``"dirichlet"``: a latent wall, or the local ``I_w = (mu_w - mu_s) / b`` of a wall past
yield) or no flux (``I' = 0``). Discretised on the uniform grid of
:class:`~bayes_rheo.forward.grid.Grid` by an exponentially fitted scheme (as
:mod:`.numerov` fits the fluidity's): the second difference divided by ``psi(z)``,
``z = h^2 sigma / (A d)^2`` with ``sigma`` the source's slope in I, is exact for the
creep's exponential decay below yield and for the relaxation to the local I above it,
where plain central differences lose accuracy over decades of creep; second order
otherwise. In I rather than ``log I``, a wall past yield held orders of magnitude below
its local I (a rate-controlled run whose wall would yield) is a boundary layer the scheme
resolves; in ``log I`` it has no discrete solution at a few intervals per grain. Solved by
Newton on the tridiagonal Jacobian from the linearised start, and where Newton fails (such
a wall's layer, overshot) by pseudo-transient continuation of ``I_t = A^2 d^2 lap(I) -
I (1 - mu / (mu_s + b I))`` (the relaxation whose steady state the flow is) to the same
discrete solution. ``gammadot = I / T`` and the speed follow as for the cooperative model
(:mod:`.speed`). Measured accuracy, robustness and cost: ``BENCHMARKS.md``, "The gradient
model's forward solve".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bayes_rheo.forward.grid import Grid
from bayes_rheo.forward.kernel import (
    GRADIENT_FLOOR,
    GRADIENT_STEPS,
    POLISH,
    Z_LOW,
    Z_MAX,
    Z_SERIES,
)
from bayes_rheo.forward.numerov import solve_tridiagonal
from bayes_rheo.forward.speed import HermiteInterpolator, angular_velocity, speed_at

#: Wall conditions: the wall's inertial number given, or no flux of it.
WALL_MODES = ("dirichlet", "zero_flux")


def relaxation_lengths(mu, *, mu_s, A, d):
    """Relaxation lengths of I about its uniform-stress solution [m], below and above yield.

    Linearising ``A^2 d^2 lap(I) = I - mu I / (mu_s + b I)``: about ``I = 0`` below yield
    a disturbance decays over ``l = A d sqrt(mu_s / (mu_s - mu))``; about the local
    ``I = (mu - mu_s) / b`` above it over ``l = A d sqrt(mu / (mu - mu_s))``. Both diverge
    as ``|mu - mu_s|^(-1/2)`` (Bouzid et al.'s property); b does not enter either.

    Returns
    -------
    array
        l [m]; ``inf`` at yield.
    """
    mu = np.asarray(mu, dtype=float)
    gap = np.abs(mu - mu_s)
    top = np.where(mu < mu_s, mu_s, mu)
    with np.errstate(divide="ignore"):
        return A * d * np.sqrt(top / gap)


@dataclass(frozen=True)
class GradientSolution:
    """Fields of a gradient-model solve at the grid nodes (SI units).

    Attributes
    ----------
    r, mu, I, gammadot, v : ndarray
        Radii [m], stress ratio, inertial number, shear rate [1/s], speed [m/s].
    grid : Grid
        The (uniform) grid.
    attempt : int
        1 if Newton solved it, 2 if the pseudo-transient continuation did.
    """

    r: np.ndarray
    mu: np.ndarray
    I: np.ndarray  # noqa: E741
    gammadot: np.ndarray
    v: np.ndarray
    grid: Grid
    attempt: int

    @property
    def g(self) -> np.ndarray:
        """The fluidity ``gammadot / mu`` [1/s] (what Eq. 11 relates to delta_v)."""
        return self.gammadot / self.mu

    def speed_at(self, r) -> np.ndarray:
        """Return the speed at radii ``r`` in [R_i, R_o] [m/s]."""
        return speed_at(r, self.v, self.gammadot, grid=self.grid)


def _wall_rows(F, lower, diag, upper, x, *, inner, outer, x_i, x_o):
    """Set a Newton system's wall rows (in place).

    A Dirichlet node is its value ``x_i`` / ``x_o``; a no-flux node's mirror doubles its
    neighbour's coefficient.
    """
    if inner == "dirichlet":
        F[0], diag[0], upper[0] = x[0] - x_i, 1.0, 0.0
    else:
        upper[0] = upper[0] + lower[0]
    if outer == "dirichlet":
        F[-1], diag[-1], lower[-1] = x[-1] - x_o, 1.0, 0.0
    else:
        lower[-1] = lower[-1] + upper[-1]


def fitted_weight(z):
    """``psi(z) = 2 (cosh sqrt z - 1) / z`` and ``dpsi/dz``, ``z`` clipped to ``[Z_LOW, Z_MAX]``.

    ``Delta^2 I / (h^2 psi(z))`` is exact for ``I = exp(+-k x)`` with ``z = (k h)^2``; a
    series below ``Z_SERIES`` (exact to 1e-12 down to ``Z_LOW``, where ``psi = 0.92``),
    zero slope where clipped.
    """
    z = np.asarray(z, dtype=float)
    clipped = (z <= Z_LOW) | (z >= Z_MAX)
    z = np.clip(z, Z_LOW, Z_MAX)
    small = z < Z_SERIES
    x = 0.5 * np.sqrt(np.where(small, 1.0, z))
    e = np.exp(x)
    sh, ch = 0.5 * (e - 1.0 / e), 0.5 * (e + 1.0 / e)
    psi = np.where(small, 1.0 + z * (1.0 / 12.0 + z * (1.0 / 360.0 + z / 20160.0)), (sh / x) ** 2)
    dpsi = np.where(
        small,
        1.0 / 12.0 + z * (1.0 / 180.0 + z / 6720.0),
        2.0 * (sh / x) * (ch / x - sh / (x * x)) * (0.125 / x),
    )
    return psi, np.where(clipped, 0.0, dpsi)


@dataclass(frozen=True)
class _Terms:
    """The discretised equation's pieces at one I (what the Jacobians are built from)."""

    F: np.ndarray  # the residual
    lower: np.ndarray
    diag: np.ndarray
    upper: np.ndarray
    second: np.ndarray  # Delta^2 I, the second difference (ghost nodes at the walls)
    operator: np.ndarray  # Delta^2 I / (h^2 psi) + (I_+ - I_-) / (2 h r)
    psi: np.ndarray
    dpsi: np.ndarray
    den: np.ndarray  # mu_s + b I
    z: np.ndarray
    rhs: np.ndarray  # J I - F, each node's from its own terms (no cancellation)


def _residual(inertial, mu, *, r, h, a2, mu_s, b, inner, outer, I_i, I_o) -> _Terms:
    """Residual of the fitted scheme in I and its tridiagonal Jacobian.

    ``a2 (Delta^2 I / (h^2 psi(z)) + (I_+ - I_-) / (2 h r)) - I (1 - mu / (mu_s + b I))``
    with ``z = h^2 sigma / a2`` and ``sigma = 1 - mu mu_s / (mu_s + b I)^2``, the source's
    slope: exact for the exponential decay of the creep below yield and for the
    relaxation to the local I above it (constant coefficients), second order otherwise.
    Ghost nodes: a no-flux wall mirrors its neighbour; a Dirichlet row is ``I - I_w``.
    """
    left = inertial[1] if inner == "zero_flux" else 2 * I_i - inertial[1]
    right = inertial[-2] if outer == "zero_flux" else 2 * I_o - inertial[-2]
    ext = np.concatenate([[left], inertial, [right]])
    im, ic, ip = ext[:-2], ext[1:-1], ext[2:]
    den = mu_s + b * ic
    sigma = 1.0 - mu * mu_s / den**2
    z = h * h * sigma / a2
    psi, dpsi = fitted_weight(z)
    second = ip - 2 * ic + im
    operator = second / (h * h * psi) + (ip - im) / (2 * h * r)
    F = a2 * operator - ic * (1.0 - mu / den)
    lower = a2 * (1 / (h * h * psi) - 1 / (2 * h * r))
    upper = a2 * (1 / (h * h * psi) + 1 / (2 * h * r))
    dsigma = 2 * mu * mu_s * b / den**3
    own = -second * dpsi * dsigma / psi**2 - sigma  # the node's own terms of J past the stencil
    diag = -2 * a2 / (h * h * psi) + own
    # J I - F: the stencil's terms cancel exactly, leaving I times the source's remainder
    rhs = ic * ((1.0 - mu / den) + own)
    _wall_rows(F, lower, diag, upper, ic, inner=inner, outer=outer, x_i=I_i, x_o=I_o)
    if inner == "dirichlet":
        rhs[0] = I_i
    if outer == "dirichlet":
        rhs[-1] = I_o
    return _Terms(F, lower, diag, upper, second, operator, psi, dpsi, den, z, rhs)


def _first_guess(mu, r, *, mu_s, A, b, d, inner, outer, u_i, u_o):
    """Return Newton's start (as log I): the linearised solution, then the creep.

    Past yield next to the inner wall, a wall away from its local I relaxes to it over
    the length above yield: ``I = I_loc + (I_w - I_loc(R_i)) exp(-x / l)``. Beyond the
    yielded layer (or from a wall below yield) I decays over the length below yield. A
    Dirichlet outer wall above that creep adds its own decay inward over the same
    lengths (tilting log I up to it would lift the middle of a deep creep by hundreds
    of decades); one below it tilts log I down to it.
    """
    local = np.maximum((mu - mu_s) / b, 0.0)
    below = relaxation_lengths(np.minimum(mu, mu_s * (1 - 1e-6)), mu_s=mu_s, A=A, d=d)
    creep = np.concatenate([[0.0], np.cumsum(np.diff(r) / below[1:])])
    wall = np.exp(u_i) if inner == "dirichlet" else max(local[0], 1e-6)
    if mu[0] <= mu_s:
        u = np.log(wall) - creep
    else:
        above = relaxation_lengths(mu[0], mu_s=mu_s, A=A, d=d)
        layer = np.maximum(local + (wall - local[0]) * np.exp(-(r - r[0]) / above), 1e-300)
        yielded = np.flatnonzero(mu <= mu_s)
        edge = yielded[0] - 1 if yielded.size else r.size - 1
        u = np.log(layer)
        decay = np.log(layer[edge]) - (creep - creep[edge])
        u[edge:] = np.maximum(u[edge:], decay[edge:])
    if outer == "dirichlet" and u[-1] > u_o:  # tilted down to a wall below the creep
        u = u + (u_o - u[-1]) * (r - r[0]) / (r[-1] - r[0])
    elif outer == "dirichlet":  # plus the outer wall's own creep inward
        u = np.logaddexp(u, u_o - (creep[-1] - creep))
    if inner == "dirichlet":  # the wall rows hold from the start
        u[0] = u_i
    return u


def next_iterate(inertial, new):
    """Step to ``new`` (the linear solve's next I), cut where it would not stay positive.

    The system is solved for the next I itself, ``(J - D / dt) I' = J I - F - D I / dt``,
    not for the increment: the creep's I, decaying from the walls over many decades
    (~200 for a small A, where the data are local), then comes out of the tridiagonal
    M-matrix solve accurate to each node's own size, where ``I + dI`` would be rounding
    noise of the start. Where a node of ``new`` is negative (an overshoot in a boundary
    layer), the step is cut so that no node loses more than nine tenths of its I. A node
    that underflows is held at ``GRADIENT_FLOOR`` (1e-300), far below anything that moves
    a speed.
    """
    step = new - inertial
    if np.all(new >= 0.0):
        return np.maximum(new, GRADIENT_FLOOR)
    losing = step < 0
    t = min(1.0, float(np.min(-0.9 * inertial[losing] / step[losing], initial=np.inf)))
    return np.maximum(inertial + t * step, GRADIENT_FLOOR)


def _iterate(inertial, terms, residual, *, free, pseudo_time, tol, max_steps):
    """Newton steps on the fitted scheme, or pseudo-transient continuation; I or None.

    Each step solves ``(J - D / dt) dI = -F`` (``D = free``: one at the free nodes, zero at
    a Dirichlet wall's), for the next I itself (:func:`next_iterate`) until the steps are
    below ``POLISH``, then for the increment. Newton
    (``pseudo_time`` false) is ``dt = inf``; the continuation starts at ``dt = 1`` (the
    source's time scale: the parabolic relaxation ``I_t = F(I)`` of which the flow is the
    steady state) and grows ``dt`` as the residual falls (switched evolution relaxation),
    ending in Newton's own steps. Converged when no node's I moves by more than ``tol`` of
    itself.
    """
    dt = 1.0 if pseudo_time else np.inf
    norm = np.linalg.norm(terms.F / inertial)
    change = np.inf
    for _ in range(max_steps):
        diag = terms.diag - free / dt
        if change > POLISH:
            new = solve_tridiagonal(
                terms.lower, diag, terms.upper, terms.rhs - free * inertial / dt
            )
        else:  # near the solution: the increment, whose own rounding vanishes with it
            new = inertial + solve_tridiagonal(terms.lower, diag, terms.upper, -terms.F)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            trial = next_iterate(inertial, new)
            trial_terms = residual(trial)
            trial_norm = np.linalg.norm(trial_terms.F / trial)
        if not (np.isfinite(trial_norm) and np.all(trial > 0)):
            if not pseudo_time:
                return None
            dt /= 4.0
            continue
        change = float(np.max(np.abs(trial - inertial) / trial))
        inertial, terms = trial, trial_terms
        if pseudo_time:
            dt = min(dt * float(np.clip(norm / max(trial_norm, 1e-300), 0.1, 10.0)), 1e15)
        norm = trial_norm
        if change < tol:
            return inertial
    return None


def solve_inertial_number(
    mu,
    *,
    grid: Grid,
    d: float,
    mu_s: float,
    A: float,
    b: float,
    I_i: float | None = None,
    I_o: float | None = None,
    inner: str = "dirichlet",
    outer: str = "dirichlet",
    tol: float = 1e-12,
    max_steps: int = GRADIENT_STEPS,
) -> tuple[np.ndarray, int]:
    """Solve ``A^2 d^2 lap(I) = I - mu I / (mu_s + b I)`` for I at the nodes of ``grid``.

    ``mu`` is the stress ratio at the nodes (any profile: it may cross yield anywhere).
    Newton from the linearised start; where that fails (a wall past yield held orders
    of magnitude below its local I, whose boundary layer Newton overshoots),
    pseudo-transient continuation from the same start, which the relaxation dynamics
    carry to the same discrete solution. Returns I and 1 or 2 (which of the two solved);
    see :func:`solve_gradient_flow` for the rest.
    """
    for name, mode, value in (("inner", inner, I_i), ("outer", outer, I_o)):
        if mode not in WALL_MODES:
            raise ValueError(f"{name} wall: expected one of {WALL_MODES}, got {mode!r}")
        if mode == "dirichlet" and not (value is not None and value > 0):
            raise ValueError(f"{name} wall: a dirichlet wall needs I > 0, got {value!r}")
    if grid.beta != 0.0:
        raise ValueError("the gradient model is discretised on a uniform grid (beta = 0)")
    mu = np.broadcast_to(np.asarray(mu, dtype=float), grid.r.shape)
    r, h = grid.r, (grid.R_o - grid.R_i) / grid.n
    I_i = float(I_i) if inner == "dirichlet" else 0.0
    I_o = float(I_o) if outer == "dirichlet" else 0.0
    terms = dict(r=r, h=h, a2=(A * d) ** 2, mu_s=mu_s, b=b, inner=inner, outer=outer)
    u = _first_guess(
        mu, r, mu_s=mu_s, A=A, b=b, d=d, inner=inner, outer=outer,
        u_i=np.log(I_i) if I_i > 0 else 0.0, u_o=np.log(I_o) if I_o > 0 else 0.0,
    )  # fmt: skip
    start = np.maximum(np.exp(u), GRADIENT_FLOOR)  # a deep creep's start would underflow to 0

    def residual(x):
        return _residual(x, mu, **terms, I_i=I_i, I_o=I_o)

    free = np.ones(r.size)  # the nodes the pseudo-time term acts on: not a Dirichlet wall's
    free[0] = 0.0 if inner == "dirichlet" else 1.0
    free[-1] = 0.0 if outer == "dirichlet" else 1.0
    for attempt, pseudo_time in enumerate((False, True), start=1):
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            solved = _iterate(
                start, residual(start), residual, free=free, pseudo_time=pseudo_time, tol=tol,
                max_steps=max_steps,
            )  # fmt: skip
        if solved is not None:
            return solved, attempt
    raise ValueError(f"gradient model: the solve did not converge in {max_steps} steps")


def solve_gradient_flow(
    *,
    R_i: float,
    R_o: float,
    d: float,
    rho: float,
    P: float,
    S0: float,
    tau0: float,
    r0: float,
    mu_s: float,
    A: float,
    b: float,
    I_i: float | None = None,
    I_o: float | None = None,
    inner: str = "dirichlet",
    outer: str = "dirichlet",
    grid: Grid | None = None,
    cells_per_grain: int = 32,
    tol: float = 1e-12,
) -> GradientSolution:
    """Solve the gradient model's steady flow in the annulus.

    Parameters
    ----------
    R_i, R_o, d, rho : float
        Wall radii, grain diameter [m], grain density [kg/m^3].
    P, S0, tau0, r0 : float
        Pressure and the stress profile of Eq. 9 [Pa, Pa, Pa, m].
    mu_s, A, b : float
        Static friction, the gradient amplitude (``nu = A^2``), the slope of mu(I).
    I_i, I_o : float, optional
        The walls' inertial numbers (for a ``"dirichlet"`` wall; > 0).
    inner, outer : {"dirichlet", "zero_flux"}
        Wall conditions.
    grid : Grid, optional
        A uniform grid (default: ``cells_per_grain`` intervals per grain).
    tol : float
        Newton stops when no node's ``log I`` moves by more than this.

    Returns
    -------
    GradientSolution

    Raises
    ------
    ValueError
        A bad wall mode or value, a stretched grid, or Newton not converging.
    """
    grid = Grid.default(R_i, R_o, d, cells_per_grain) if grid is None else grid
    r = grid.r
    mu = (S0 * (R_i / r) ** 2 + tau0 * (1.0 - np.exp(-(r - R_i) / r0))) / P
    I, attempt = solve_inertial_number(  # noqa: E741
        mu, grid=grid, d=d, mu_s=mu_s, A=A, b=b, I_i=I_i, I_o=I_o, inner=inner, outer=outer,
        tol=tol,
    )  # fmt: skip
    gammadot = I / (d / np.sqrt(P / rho))
    v = r * angular_velocity(gammadot, grid=grid)
    return GradientSolution(r, mu, I, gammadot, v, grid, attempt)


#: The parameters :func:`log_speed_jacobian` differentiates by, in its column order.
JACOBIAN_PARAMS = ("P", "S0", "tau0", "r0", "mu_s", "A", "b", "I_i", "I_o")


def _angular_velocity_tangent(gammadot, tangents, *, grid: Grid):
    """``angular_velocity`` and its tangents (columns of ``tangents``), clip included."""
    w = 2.0 * (grid.r_s / grid.r) * grid.h
    F, T = w * gammadot, w[:, None] * tangents

    def cells_of(x):
        first = (9.0 * x[0:1] + 19.0 * x[1:2] - 5.0 * x[2:3] + x[3:4]) / 24.0
        mid = (-x[:-3] + 13.0 * x[1:-2] + 13.0 * x[2:-1] - x[3:]) / 24.0
        last = (x[-4:-3] - 5.0 * x[-3:-2] + 19.0 * x[-2:-1] + 9.0 * x[-1:]) / 24.0
        return np.concatenate([first, mid, last])

    cells, tcells = cells_of(F), cells_of(T)
    lo, hi = np.minimum(F[:-1], F[1:]), np.maximum(F[:-1], F[1:])
    left_low = F[:-1] <= F[1:]  # which end is the bracket's low one
    t_lo = np.where(left_low[:, None], T[:-1], T[1:])
    t_hi = np.where(left_low[:, None], T[1:], T[:-1])
    tcells = np.where((cells < lo)[:, None], t_lo, np.where((cells > hi)[:, None], t_hi, tcells))
    cells = np.clip(cells, lo, hi)
    omega = np.append(np.cumsum(cells[::-1])[::-1], 0.0)
    tomega = np.vstack([np.cumsum(tcells[::-1], axis=0)[::-1], np.zeros((1, T.shape[1]))])
    return omega, tomega


def _log_speed_tangent(interp: HermiteInterpolator, grid: Grid, v, g, tv, tg):
    """``log`` of the interpolated speed at ``interp``'s radii, and its tangents."""
    k, k1 = interp.k, interp.k + 1
    r = grid.r[:, None]
    dv, tdv = v / grid.r - 2.0 * g, tv / r - 2.0 * tg
    gap = np.append(grid.R_o - grid.r[:-1], 1.0)
    safe = np.where(v > 0, v, 1.0)  # the outer wall's v = 0 serves the linear branch only
    logw, tlogw = np.log(safe) - np.log(gap), tv / safe[:, None]
    dlogw = dv / safe + np.append(1.0 / gap[:-1], 0.0)
    tdlogw = tdv / safe[:, None] - (dv / safe**2)[:, None] * tv
    h00, h10, h01, h11 = (c[:, None] for c in (interp.h00, interp.h10, interp.h01, interp.h11))
    dx = interp.dx[:, None]
    lk = (
        interp.h00 * logw[k] + interp.h10 * interp.dx * dlogw[k]
        + interp.h01 * logw[k1] + interp.h11 * interp.dx * dlogw[k1]
    ) + np.log(grid.R_o - interp.r)  # fmt: skip
    tlk = h00 * tlogw[k] + h10 * dx * tdlogw[k] + h01 * tlogw[k1] + h11 * dx * tdlogw[k1]
    lin = interp.h00 * v[k] + interp.h10 * interp.dx * dv[k] + interp.h01 * v[k1]
    lin = lin + interp.h11 * interp.dx * dv[k1]
    tlin = h00 * tv[k] + h10 * dx * tdv[k] + h01 * tv[k1] + h11 * dx * tdv[k1]
    use_v = interp.in_last | (v[k] <= 0) | (v[k1] <= 0)
    log_v = np.where(use_v, np.log(np.where(use_v, lin, 1.0)), lk)
    return log_v, np.where(use_v[:, None], tlin / np.where(use_v, lin, 1.0)[:, None], tlk)


def log_speed_jacobian(r_eval, **flow) -> tuple[np.ndarray, np.ndarray]:
    """``log v`` at ``r_eval`` and its exact derivatives by :data:`JACOBIAN_PARAMS`.

    ``flow`` holds :func:`solve_gradient_flow`'s arguments (Dirichlet walls at both
    ends: ``I_i`` and ``I_o`` are parameters). The derivative of the converged solve is
    the implicit one, ``du/dtheta = -J^-1 dF/dtheta`` with the Newton system's own
    tridiagonal Jacobian; the angular velocity's quadrature (its bracketing clip
    included) and the interpolation in ``log v`` are differentiated as written.

    Returns
    -------
    log_v : ndarray, shape (R,)
    jacobian : ndarray, shape (R, 9)
        ``d log v / d theta`` in the order of :data:`JACOBIAN_PARAMS`.
    """
    if flow.get("inner", "dirichlet") != "dirichlet" or flow.get("outer", "dirichlet") != (
        "dirichlet"
    ):
        raise ValueError("log_speed_jacobian: both walls must be dirichlet")
    sol = solve_gradient_flow(**flow)
    grid, r, mu, inertial = sol.grid, sol.r, sol.mu, sol.I
    R_i, P, d = flow["R_i"], flow["P"], flow["d"]
    mu_s, A, b, tau0, r0 = flow["mu_s"], flow["A"], flow["b"], flow["tau0"], flow["r0"]
    h, a2 = (grid.R_o - grid.R_i) / grid.n, (A * d) ** 2
    t = _residual(
        inertial, mu, r=r, h=h, a2=a2, mu_s=mu_s, b=b, inner="dirichlet", outer="dirichlet",
        I_i=flow["I_i"], I_o=flow["I_o"],
    )  # fmt: skip
    x = r - R_i
    decay = np.exp(-x / r0)
    dmu = {
        "P": -mu / P,
        "S0": (R_i / r) ** 2 / P,
        "tau0": (1.0 - decay) / P,
        "r0": -tau0 * decay * x / r0**2 / P,
    }
    # dF/dtheta at fixed I: through the source and through psi(z), z = h^2 sigma / a2
    weight = -t.second * t.dpsi / t.psi**2  # dF / dsigma
    den2, den3 = t.den**2, t.den**3
    dF = np.zeros((inertial.size, len(JACOBIAN_PARAMS)))
    by_mu = weight * (-mu_s / den2) + inertial / t.den
    for j, name in enumerate(("P", "S0", "tau0", "r0")):
        dF[:, j] = by_mu * dmu[name]
    dF[:, 4] = weight * (-mu / den2 + 2 * mu * mu_s / den3) - inertial * mu / den2
    dF[:, 5] = 2 * A * d**2 * (t.operator + t.second * t.dpsi * t.z / (h * h * t.psi**2))
    dF[:, 6] = weight * (2 * mu * mu_s * inertial / den3) - mu * inertial**2 / den2
    dF[[0, -1], :] = 0.0  # the wall rows are I - I_wall
    dF[0, 7] = -1.0
    dF[-1, 8] = -1.0
    dI = -solve_tridiagonal(t.lower, t.diag, t.upper, dF)
    # gammadot = I / T, T = d sqrt(rho / P): d gammadot / dP gains gammadot / (2 P)
    g = sol.gammadot
    T = d / np.sqrt(P / flow["rho"])
    tg = dI / T
    tg[:, 0] += g / (2 * P)
    omega, tomega = _angular_velocity_tangent(g, tg, grid=grid)
    v, tv = r * omega, r[:, None] * tomega
    interp = HermiteInterpolator(grid, r_eval)
    return _log_speed_tangent(interp, grid, v, g, tv, tg)

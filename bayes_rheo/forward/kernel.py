"""The likelihood's forward model as one fused numba kernel, with its exact Jacobian.

For every dataset of a fit, :func:`log_speed_batch` returns ``log v`` at the measured
rings and its derivatives with respect to the ten flow parameters
``(P, S0, tau0, r0, mu_s, A, b, g_i, g_o, nu)`` (:data:`PARAMS`; ``nu``, the exponent
of the cooperative length, is used only by the layout's ``FREE_EXPONENT`` rheology,
else it is 1/2 and its column is zero). For the field equations it is the same
discretisation as the reference solve (:mod:`bayes_rheo.forward.numerov`,
:mod:`bayes_rheo.forward.gradient`) on the uniform grid the model uses
(:meth:`bayes_rheo.forward.grid.Grid.default`), computed in one pass per dataset
(:func:`_dataset`), stage by stage, each stage with its derivatives by the chain rule
written out by hand:

1. the stress ratio at the nodes (:func:`_node_stress_ratio`) and at the Gauss points
   of the source integral, with its partial derivatives (and its radial slope, because
   the yielded part of a cell ends where ``mu`` crosses ``mu_s``, which moves with the
   parameters);
2. the fluidity: the cooperative one (:func:`_cooperative`): the exponentially fitted
   Numerov coefficients
   (:func:`_fitted_weights`), the source loads (:func:`_source_loads`), the interior
   and wall rows (:func:`_interior_rows`, :func:`_wall_row`), then one Thomas
   factorisation of the tridiagonal matrix (:func:`_thomas_solve`), reused for the
   ten sensitivity systems ``A du = d(rhs) - dA u`` (:func:`_tangent_interior`,
   :func:`_wall_tangent`, :func:`_thomas_resolve`);
3. the shear rate (:func:`_shear_rate`), the fourth-order angular-velocity quadrature
   with the same clip to the bracket of each cell's end values
   (:func:`_angular_velocity`) and the node speeds and slopes (:func:`_node_speeds`);
4. the cubic Hermite interpolation of ``log(v / (R_o - r))`` (of ``v`` in the cells
   next to the outer wall) to the rings (:func:`_interpolate_rings`).

The local rheology has no fluidity equation and leaves after stage 1: its angular
velocity is a quadrature of the exact shear rate, cell by cell and from each ring to its
cell's node, cut at the flow front (:func:`_local_speeds`), with no interpolation, since
the speed goes to zero as the square of the distance to the front. The gradient rheology
(:func:`_gradient`) replaces stage 2.

Forward-mode sensitivities fit here: ten parameters against tens of rings, every
derivative comes from the one factorisation, and the Jacobian is what the PyTensor Op
(:mod:`bayes_rheo.inference.ops`) hands back to the gradient, so the compiled model holds one
kernel call instead of a copy of the forward graph per dataset.

The numpy/PyTensor forward model stays the reference: ``tests/test_kernel.py``
checks this kernel's values and Jacobian against it and against finite differences (the
local mode: its values against the numpy quadrature, its Jacobian against finite
differences).

A failed solve (a vanishing or non-finite pivot, a non-finite parameter) gives NaN for
every ring of that dataset, which the model turns into a rejected point.

This module needs numpy and numba only (and :mod:`.params` for the parameters' names,
:mod:`._cache` for where numba keeps its compiled code).

It is the one module of bayes_rheo over ~600 lines, on purpose: numba freezes the
globals a jitted function reads when it compiles it, and keys its on-disk cache by the
source file, so every stage and constant of the kernel lives in this file and an edit
anywhere in it invalidates the cached machine code (:mod:`._cache` also stamps
:mod:`.params`). Split over several files, a changed helper or constant could leave a
stale kernel in the cache.
"""

from __future__ import annotations

import math
from hashlib import sha256
from pathlib import Path

import numba
import numpy as np

from bayes_rheo.forward import _cache  # noqa: F401  (the kernel's numba cache, before any @_jit)
from bayes_rheo.forward.params import FLOW_PARAMS, YIELD_SMOOTHING

#: Flow parameters, in the order of the columns of the parameter matrix and Jacobian.
PARAMS = FLOW_PARAMS
NPAR = len(PARAMS)
_P, _S0, _TAU0, _R0, _MUS, _A, _B, _GI, _GO, _NU = range(NPAR)

#: Columns of the per-dataset layout matrix (see :func:`layout`).
LAYOUT = ("R_i", "R_o", "d", "rho", "n", "inner", "outer", "rheology")
#: Boundary and rheology codes in the layout matrix.
DIRICHLET, ZERO_FLUX = 0, 1
COOPERATIVE, LOCAL, FREE_EXPONENT, GRADIENT = 0, 1, 2, 3

# The scheme's constants, shared with the reference solve (bayes_rheo.forward.grid,
# numerov and speed import them from here). They live in this file because numba
# freezes globals when it compiles and its cache is keyed by this file alone: a constant
# defined elsewhere could change without invalidating the cached kernel.
#: Largest ``h^2 Q`` used in the fitted coefficients: beyond it the fluidity falls by more
#: than e^-150 per cell and the exact value no longer matters (avoids overflow).
Z_MAX = 9.0e4
#: Below this ``h^2 Q`` the fitted coefficients are evaluated by their series.
Z_SERIES = 1.0e-2
#: The gradient rheology's fitted weight is taken at ``z >= Z_LOW`` (where the source
#: grows, past yield below the local I; the series is exact to 1e-12 there).
Z_LOW = -1.0
#: Cells next to the outer wall interpolated in ``v`` rather than ``log v``.
WALL_CELLS = 4
#: The two-point Gauss-Legendre nodes on [0, 1] (the source integral).
GAUSS_T0 = 0.5 - 0.5 / math.sqrt(3.0)
GAUSS_T1 = 0.5 + 0.5 / math.sqrt(3.0)
_TINY = 1e-300
_EPS2 = YIELD_SMOOTHING * YIELD_SMOOTHING  # a free exponent's smoothing at yield
_LOG_TINY = math.log(_TINY)
# The gradient rheology's solve (as bayes_rheo.forward.gradient, its reference):
#: Newton or the continuation stops when no node's I moves by more than this of itself,
GRADIENT_TOL = 1e-12
#: and fails (the dataset's rings NaN) after this many steps.
GRADIENT_STEPS = 200
#: Below this relative change of a step it solves for the increment, not the next I
#: (``forward.gradient.next_iterate``): the next I's own rounding (~1e-14) would stall a
#: tight tolerance;
POLISH = 1e-6
#: and a node's I is held at least this (far below anything that moves a speed).
GRADIENT_FLOOR = 1e-300

# Rows of the kernel's workspaces, one per array a stage fills: W1 holds vectors over
# the grid's nodes (or the ten parameters), W2 their derivatives (node x parameter).
(
    W1_R,
    W1_MU,
    W1_G,
    W1_GD,
    W1_F,
    W1_OMEGA,
    W1_W,
    W1_V,
    W1_SL,
    W1_Z,
    W1_PSI,
    W1_SIG,
    W1_DPSI,
    W1_DSIG,
    W1_ML,
    W1_MR,
    W1_DTLO,
    W1_DWID,
    W1_DMT,
    W1_LO,
    W1_DI,
    W1_UPR,
    W1_RHS,
    W1_WGT,
    W1_CDIAG,
    W1_CRHS,
    W1_COEF,
    W1_CP,
    W1_IPIV,
    W1_U,
) = range(30)
(
    W2_DMU,
    W2_DG,
    W2_DGD,
    W2_DF,
    W2_DOMEGA,
    W2_DV,
    W2_DSL,
    W2_DZ,
    W2_DML,
    W2_DMR,
    W2_RES,
) = range(11)
N_W1, N_W2 = W1_U + 1, W2_RES + 1  # workspace rows (1-D and 2-D)
_jit = numba.njit(cache=True, fastmath=False, error_model="numpy")


def source_version(path: Path | str) -> int:
    """Integer hash of a module's source file, the salt of its compiled code's cache keys.

    PyTensor's on-disk numba cache is keyed by the Op type, its props, the salt its numba
    dispatch returns and ``config.numba__fastmath`` only: if a kernel or its jit options
    changed without the salt changing, the stale compiled kernel would be loaded. Hashing
    the whole module invalidates the cache on every edit of it.
    """
    try:
        src = Path(path).read_bytes()
    except OSError:  # source unavailable (e.g. zipped install): bump by hand
        return 1
    return int(sha256(src).hexdigest()[:12], 16)


#: This file's :func:`source_version`: part of the PyTensor numba cache key of the Op.
KERNEL_VERSION = source_version(__file__)


# Small helpers are inlined into the stage that calls them; the stages are `_jit`
# functions. Helpers called inside the loops over cells and rings take and return
# scalars where they can: arrays handed to an inlined helper may leave reference
# counting inside the loop.
_inline = numba.njit(inline="always")


@_inline
def _stress_ratio(x, e, R_i, S0, tau0, r0, iP):
    """Eq. 9 over P at radius ``x`` given ``e = exp(-(x - R_i) / r0)``.

    Returns ``mu``, ``dmu/dx`` and the partials with respect to P, S0, tau0 and r0 (the
    only parameters ``mu`` depends on).
    """
    q = (R_i / x) ** 2
    mu = (S0 * q + tau0 * (1.0 - e)) * iP
    mu_x = (-2.0 * S0 * q / x + tau0 * e / r0) * iP
    d_P = -mu * iP
    d_S0 = q * iP
    d_tau0 = (1.0 - e) * iP
    d_r0 = -tau0 * e * (x - R_i) / (r0 * r0) * iP
    return mu, mu_x, d_P, d_S0, d_tau0, d_r0


@_jit
def _fitted(z):
    """``(psi, sigma, dpsi/dz, dsigma/dz)`` of the fitted Numerov weights at ``z``.

    ``psi = 2 (cosh sqrt z - 1) / z`` and ``sigma = sinh(sqrt z) / sqrt z``, from their
    Taylor series below ``Z_SERIES`` (which covers the slightly negative ``z`` that the
    cylindrical term gives where ``mu`` is near ``mu_s``), from one exponential above.
    """
    if z < Z_SERIES:
        psi = 1.0 + z * (1.0 / 12.0 + z * (1.0 / 360.0 + z / 20160.0))
        sigma = 1.0 + z * (1.0 / 6.0 + z * (1.0 / 120.0 + z / 5040.0))
        dpsi = 1.0 / 12.0 + z * (1.0 / 180.0 + z / 6720.0)
        dsigma = 1.0 / 6.0 + z * (1.0 / 60.0 + z / 1680.0)
        return psi, sigma, dpsi, dsigma
    x = 0.5 * math.sqrt(z)
    e = math.exp(x)
    sh = 0.5 * (e - 1.0 / e)
    ch = 0.5 * (e + 1.0 / e)
    psi = (sh / x) ** 2
    sigma = sh * ch / x
    dx = 0.125 / x
    dpsi = 2.0 * (sh / x) * (ch / x - sh / (x * x)) * dx
    dsigma = ((ch * ch + sh * sh) / x - sh * ch / (x * x)) * dx
    return psi, sigma, dpsi, dsigma


@_jit
def _fail(logv, jac):
    """NaN for ``log v`` and the Jacobian at every ring of a dataset whose solve failed."""
    for i in range(logv.shape[0]):
        logv[i] = np.nan
        for j in range(NPAR):
            jac[i, j] = np.nan


@_inline
def _admissible(p, local):
    """Whether the parameters ``p`` can be solved for.

    Every parameter must be finite, ``P``, ``r0`` and ``b`` positive, ``A`` positive
    for the cooperative rheology (the local one does not use it) and ``nu`` positive
    where it is free.
    """
    for j in range(NPAR):
        if not math.isfinite(p[j]):
            return False
    P, r0, A, b = p[_P], p[_R0], p[_A], p[_B]
    if P <= 0.0 or r0 <= 0.0 or b <= 0.0:
        return False
    return (local == LOCAL or A > 0.0) and (local != FREE_EXPONENT or p[_NU] > 0.0)


# ---- stage 1: the stress field ---------------------------------------------------------


@_jit
def _node_stress_ratio(p, R_i, R_o, L, n, r, mu, dmu):
    """Radii of the uniform grid and the stress ratio ``mu = tau / P`` at its nodes.

    ``tau`` is Eq. 9 (eq:tor2), ``S0 (R_i / r)^2 + tau0 (1 - exp(-(r - R_i) / r0))``; on
    the uniform grid the exponential is a power of one factor. ``dmu`` (node x
    parameter) holds the partials with respect to P, S0, tau0 and r0, zero elsewhere.
    """
    S0, tau0, r0 = p[_S0], p[_TAU0], p[_R0]
    h = 1.0 / n
    iP = 1.0 / p[_P]
    dmu[:] = 0.0
    for k in range(n + 1):
        r[k] = R_i + L * (k * h)
    r[n] = R_o
    decay = math.exp(-L * h / r0)  # exp(-(r - R_i) / r0) on the uniform grid: a power
    e = 1.0
    for k in range(n + 1):
        if k > 0:
            e *= decay
        mu[k], _, dmu[k, _P], dmu[k, _S0], dmu[k, _TAU0], dmu[k, _R0] = _stress_ratio(
            r[k], e, R_i, S0, tau0, r0, iP
        )


# ---- the local rheology: speeds by quadrature of the exact shear rate -------------------

#: Four-point Gauss-Legendre nodes and weights on [0, 1] (the local rheology's speeds).
_GL4_T = (
    0.5 - 0.5 * 0.8611363115940526, 0.5 - 0.5 * 0.3399810435848563,
    0.5 + 0.5 * 0.3399810435848563, 0.5 + 0.5 * 0.8611363115940526,
)  # fmt: skip
_GL4_W = (0.5 * 0.3478548451374538, 0.5 * 0.6521451548625461,
          0.5 * 0.6521451548625461, 0.5 * 0.3478548451374538)  # fmt: skip
#: Most Newton (or bisection) steps that place the flow front inside its cell.
_FRONT_STEPS = 60


@_inline
def _front(x0, x1, e0, e1, R_i, S0, tau0, r0, iP, mu_s):
    """Radius in ``[x0, x1]`` where ``mu`` crosses ``mu_s`` (excesses ``e0``, ``e1`` at the ends).

    Newton on the exact ``mu(x)`` (Eq. 9) from the chord's root, inside a bracket of the
    sign change that every iterate narrows; a step that would leave it bisects instead
    (``mu`` may peak inside the cell). Where the cell holds three crossings, one is found.
    """
    lo, hi = x0, x1  # the excess has e0's sign at lo, e1's at hi
    above_lo = e0 > 0.0
    x = x0 + (x1 - x0) * e0 / (e0 - e1)
    for _ in range(_FRONT_STEPS):
        mq, mq_x, _, _, _, _ = _stress_ratio(x, math.exp(-(x - R_i) / r0), R_i, S0, tau0, r0, iP)
        excess = mq - mu_s
        if excess == 0.0:
            return x
        if (excess > 0.0) == above_lo:
            lo = x
        else:
            hi = x
        nxt = x - excess / mq_x if mq_x != 0.0 else lo - 1.0
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
        if abs(nxt - x) <= 4e-16 * x:
            return nxt
        x = nxt
    return x


@_inline
def _local_omega(x0, x1, e0, e1, p, R_i, T, dI):
    """``int_x0^x1 2 gammadot / s ds`` of the local rheology, and its gradient in ``dI``.

    ``gammadot = (mu - mu_s)^+ / (b T)`` on the exact ``mu(s)`` (Eq. 9). The yielded part
    of ``[x0, x1]`` ends at the flow front (:func:`_front`, where the excesses ``e0``,
    ``e1`` at the ends change sign), and four-point Gauss-Legendre integrates the smooth
    integrand over it (a point below yield, in a dip inside a yielded cell, counts zero).
    The front needs no tangent: the integrand vanishes there. A stretch yielded between
    two unyielded ends (``mu`` rising and falling inside one cell) is not seen.
    """
    S0, tau0, r0, mu_s, b = p[_S0], p[_TAU0], p[_R0], p[_MUS], p[_B]
    for j in range(NPAR):
        dI[j] = 0.0
    if e0 <= 0.0 and e1 <= 0.0:
        return 0.0
    iP = 1.0 / p[_P]
    lo, hi = x0, x1
    if e0 > 0.0 and e1 <= 0.0:
        hi = _front(x0, x1, e0, e1, R_i, S0, tau0, r0, iP, mu_s)
    elif e0 <= 0.0:
        lo = _front(x0, x1, e0, e1, R_i, S0, tau0, r0, iP, mu_s)
    width = hi - lo
    total = 0.0
    for q in range(4):
        s = lo + width * _GL4_T[q]
        mq, _, d_P, d_S0, d_tau0, d_r0 = _stress_ratio(
            s, math.exp(-(s - R_i) / r0), R_i, S0, tau0, r0, iP
        )
        if mq <= mu_s:  # a dip below yield inside a yielded cell
            continue
        c = 2.0 * width * _GL4_W[q] / (b * T * s)
        f = c * (mq - mu_s)
        total += f
        dI[_P] += c * d_P + 0.5 * f * iP  # 1 / T grows as sqrt(P)
        dI[_S0] += c * d_S0
        dI[_TAU0] += c * d_tau0
        dI[_R0] += c * d_r0
        dI[_MUS] -= c
        dI[_B] -= f / b
    return total


@_jit
def _local_speeds(p, R_i, R_o, L, n, T, r, mu, r_eval, logv, jac, omega, domega, dI):
    """``log v`` and its Jacobian at the rings under the local rheology (Eq. 4-5).

    No fluidity equation: ``omega(x) = int_x^R_o 2 gammadot / s ds`` (``omega(R_o) = 0``)
    is a quadrature of the exact shear rate, accumulated cell by cell from the outer wall
    at the nodes and completed from a ring to its cell's right node
    (:func:`_local_omega`). Where the flow stops inside a cell, the speed of a ring
    there goes to zero as the square of its distance to the front, which no interpolation
    of node values follows (at the default 16 cells a grain, a ring 0.3 of a cell short of
    the front came out 2.4 times too fast, 0.1 of a cell short 9 times:
    ``benchmarks/forward.py``). ``v = r omega``, floored at ``_TINY`` as elsewhere.
    """
    mu_s = p[_MUS]
    omega[n] = 0.0
    for j in range(NPAR):
        domega[n, j] = 0.0
    for k in range(n - 1, -1, -1):
        cell = _local_omega(r[k], r[k + 1], mu[k] - mu_s, mu[k + 1] - mu_s, p, R_i, T, dI)
        omega[k] = omega[k + 1] + cell
        for j in range(NPAR):
            domega[k, j] = domega[k + 1, j] + dI[j]
    S0, tau0, r0 = p[_S0], p[_TAU0], p[_R0]
    iP = 1.0 / p[_P]
    for i in range(r_eval.shape[0]):
        x = r_eval[i]
        k = min(max(int(math.floor((x - R_i) / L * n)), 0), n - 1)
        mx = _stress_ratio(x, math.exp(-(x - R_i) / r0), R_i, S0, tau0, r0, iP)[0]
        part = _local_omega(x, r[k + 1], mx - mu_s, mu[k + 1] - mu_s, p, R_i, T, dI)
        om = omega[k + 1] + part
        if x * om > _TINY:
            logv[i] = math.log(x * om)
            iom = 1.0 / om
            for j in range(NPAR):
                jac[i, j] = (domega[k + 1, j] + dI[j]) * iom
        else:
            logv[i] = _LOG_TINY  # below the floor
            for j in range(NPAR):
                jac[i, j] = 0.0


# ---- stage 2b: the cooperative rheology (Eq. 6) -----------------------------------------


@_inline
def _excess_power(ad, nu, free):
    """``|mu - mu_s|^(2 nu)`` at ``ad = |mu - mu_s|``, and its derivatives by ``ad`` and ``nu``.

    With the exponent fixed (``free`` false) ``nu = 1/2``: the power is ``ad`` itself
    (exactly, and without a logarithm) and it has no ``nu`` derivative. Free, it is
    ``(ad^2 + eps^2)^nu`` (``eps`` = :data:`~bayes_rheo.forward.params.YIELD_SMOOTHING`),
    smooth at yield with a slope by ``ad`` of at most ``~eps^(2 nu - 1)``.
    """
    if not free:
        return ad, 1.0, 0.0
    q = ad * ad + _EPS2
    lg = math.log(q)
    pw = math.exp(nu * lg)
    return pw, 2.0 * nu * ad * pw / q, lg * pw


@_jit
def _fitted_weights(p, d, L, n, r, mu, dmu, z, dz, psi, sig, dpsi, dsig, free):
    """Node coefficients ``z = h^2 Q`` of the fitted Numerov scheme and its weights.

    With ``u = sqrt(r / L) g`` and the unit coordinate ``t = (r - R_i) / L`` the
    fluidity equation reads ``u_tt = Q u - S`` with ``Q = L^2 (|mu - mu_s|^(2 nu) / (A
    d)^2 - 1 / (4 r^2))`` (``nu = 1/2`` unless the exponent is ``free``); ``z`` is
    clipped at ``Z_MAX`` (zero derivative there, as for the reference's minimum).
    ``psi``, ``sig`` and their ``z`` derivatives come from :func:`_fitted`; ``dz`` (node
    x parameter) carries ``mu``'s partials, ``mu_s``, ``A`` and ``nu``.
    """
    mu_s, A, nu = p[_MUS], p[_A], p[_NU]
    h = 1.0 / n
    h2 = h * h
    L2 = L * L
    Ad2 = (A * d) ** 2
    c = h2 * L2 / Ad2
    dz[:] = 0.0
    for k in range(n + 1):
        delta = mu[k] - mu_s
        pw, dpw, dpw_nu = _excess_power(abs(delta), nu, free)
        zk = c * pw - h2 * L2 / (4.0 * r[k] * r[k])
        if zk > Z_MAX:
            zk = Z_MAX  # derivative zero, as for the reference's minimum
        else:
            cd = c * dpw
            cs = cd if delta > 0.0 else (-cd if delta < 0.0 else 0.0)
            for j in range(NPAR):
                dz[k, j] = cs * dmu[k, j]
            dz[k, _MUS] -= cs
            dz[k, _A] -= 2.0 * c * pw / A
            dz[k, _NU] += c * dpw_nu
        z[k] = zk
        psi[k], sig[k], dpsi[k], dsig[k] = _fitted(zk)


@_inline
def _yielded_part(a, cc):
    """Locate the yielded part ``[t_lo, t_hi]`` of a cell (linear interpolant of ``mu - mu_s``).

    ``a`` and ``cc`` are ``mu - mu_s`` at the cell's left and right nodes. Returns
    ``(active, up, down, t_lo, t_hi)``: not ``active``, the cell is unyielded and carries
    no source; ``down``, ``mu`` falls through ``mu_s`` at ``t = a / (a - cc)`` and the cell
    is yielded up to there; ``up``, it rises through it and is yielded from there.
    """
    down = a > 0.0 and cc <= 0.0
    up = a <= 0.0 and cc > 0.0
    active = down or up or (a > 0.0 and cc > 0.0)
    t_lo = 0.0
    t_hi = 1.0
    if up:
        t_lo = a / (a - cc)
    elif down:
        t_hi = a / (a - cc)
    return active, up, down, t_lo, t_hi


@_inline
def _source_at(x, R_i, L, S0, tau0, r0, iP, mu_s, nu, free, iAd2bT):
    """Source ``S`` of ``u_tt = Q u - S`` at radius ``x``, and the coefficients of its tangent.

    ``S = L^2 sqrt(x / L) ((mu - mu_s)^+)^(1 + 2 nu) / ((A d)^2 b T mu)`` on the exact
    ``mu(x)`` (Eq. 9; zero where unyielded, ``mu = 0`` included; ``nu = 1/2`` unless
    ``free``). Returns ``S``, ``dS/d excess``, ``S / mu`` (``dS = (cF - cm) dmu``
    through ``mu``) and ``dS/d nu``, then ``dmu/dx`` and the partials of ``mu`` with
    respect to P, S0, tau0 and r0.
    """
    e = math.exp(-(x - R_i) / r0)
    mq, mq_x, d_P, d_S0, d_tau0, d_r0 = _stress_ratio(x, e, R_i, S0, tau0, r0, iP)
    excess = max(mq - mu_s, 0.0)
    sq = math.sqrt(x / L)
    imq = 1.0 / mq if excess > 0.0 else 0.0  # S = 0 unyielded, mu = 0 included
    if free:
        pw, dpw, dpw_nu = _excess_power(excess, nu, free)
        scale = L * L * sq * iAd2bT * imq
        S = scale * (excess * pw)
        cF = scale * (pw + excess * dpw)
        dS_nu = scale * excess * dpw_nu
    else:  # nu = 1/2: S is quadratic in the excess
        S = L * L * sq * (excess * excess) * iAd2bT * imq
        cF = L * L * sq * 2.0 * excess * iAd2bT * imq
        dS_nu = 0.0
    return S, cF, S * imq, dS_nu, mq_x, d_P, d_S0, d_tau0, d_r0


@_inline
def _cell_moments(
    k, t_lo, width, h, R_i, L, S0, tau0, r0, iP, mu_s, A, b, nu, free, dlogT_P, iAd2bT,
    dtlo, dwid, dmt, dml, dmr,
):  # fmt: skip
    """Hat-function moments of ``S`` over cell ``k``'s yielded part, and their tangents.

    Two-point Gauss-Legendre on ``[t_lo, t_lo + width]``. The tangents run through the
    points' positions (which move with the yielded part: ``dtlo``, ``dwid``), through
    ``mu`` (``dmt``, scratch) and through ``mu_s``, ``A``, ``b``, ``nu`` and ``T(P)`` directly;
    they are added to ``dml[k]`` and ``dmr[k]``. Returns the left and right moments
    before the ``h^2`` scale.
    """
    left = 0.0
    right = 0.0
    for qd in range(2):
        tq = GAUSS_T0 if qd == 0 else GAUSS_T1
        t = t_lo + width * tq
        x = R_i + L * (k * h + h * t)
        S, cF, cm, dS_nu, mq_x, d_P, d_S0, d_tau0, d_r0 = _source_at(
            x, R_i, L, S0, tau0, r0, iP, mu_s, nu, free, iAd2bT
        )
        for j in range(NPAR):
            dmt[j] = mq_x * L * h * (dtlo[j] + dwid[j] * tq)
        dmt[_P] += d_P
        dmt[_S0] += d_S0
        dmt[_TAU0] += d_tau0
        dmt[_R0] += d_r0
        # dS = S (dsq / sq + dF / F - d mu / mu - d log(A^2 b T)), written without 1/F
        cx = 0.5 * S / x * L * h  # d S / d t through sqrt(x)
        wl = 0.5 * width * (1.0 - t)
        wr = 0.5 * width * t
        for j in range(NPAR):
            dt = dtlo[j] + dwid[j] * tq
            dSj = cx * dt + (cF - cm) * dmt[j]
            dml[k, j] += 0.5 * (dwid[j] * (1.0 - t) - width * dt) * S + wl * dSj
            dmr[k, j] += 0.5 * (dwid[j] * t + width * dt) * S + wr * dSj
        # parameters entering S directly: mu_s (through F), A, b, T(P), nu
        dS_mus = -cF
        dS_A = -2.0 * S / A
        dS_b = -S / b
        dS_P = -S * dlogT_P
        dml[k, _MUS] += wl * dS_mus
        dmr[k, _MUS] += wr * dS_mus
        dml[k, _A] += wl * dS_A
        dmr[k, _A] += wr * dS_A
        dml[k, _B] += wl * dS_b
        dmr[k, _B] += wr * dS_b
        dml[k, _P] += wl * dS_P
        dmr[k, _P] += wr * dS_P
        dml[k, _NU] += wl * dS_nu
        dmr[k, _NU] += wr * dS_nu
        left += wl * S
        right += wr * S
    return left, right


@_jit
def _source_loads(p, R_i, L, d, T, n, mu, dmu, ml, mr, dml, dmr, dtlo, dwid, dmt, free):
    """Hat-function moments of the source over each cell's yielded part, and their tangents.

    ``ml[k] = h^2 int_0^1 (1 - t) S dt`` and ``mr[k] = h^2 int_0^1 t S dt`` over cell
    ``k``, integrated by :func:`_cell_moments` on the part located by
    :func:`_yielded_part` (the kink of ``S`` at ``mu = mu_s`` and a yielded layer
    thinner than a cell are both handled). Where ``mu`` crosses ``mu_s`` in the cell,
    the crossing moves with ``mu`` and ``mu_s``: ``dtlo`` and ``dwid`` are the tangents
    of the part's start and width.
    """
    S0, tau0, r0, mu_s, A, b, nu = p[_S0], p[_TAU0], p[_R0], p[_MUS], p[_A], p[_B], p[_NU]
    h = 1.0 / n
    h2 = h * h
    iP = 1.0 / p[_P]
    dlogT_P = -0.5 / p[_P]  # d log T / dP
    iAd2bT = 1.0 / ((A * d) ** 2 * b * T)
    ml[:] = 0.0
    mr[:] = 0.0
    dml[:] = 0.0
    dmr[:] = 0.0
    for k in range(n):
        a = mu[k] - mu_s
        cc = mu[k + 1] - mu_s
        active, up, down, t_lo, t_hi = _yielded_part(a, cc)
        if not active:
            continue
        for j in range(NPAR):
            dtlo[j] = 0.0
            dwid[j] = 0.0
        if down or up:
            ac = a - cc
            iac2 = 1.0 / (ac * ac)
            sgn = -1.0 if up else 1.0
            for j in range(NPAR):
                dwid[j] = sgn * (a * dmu[k + 1, j] - cc * dmu[k, j]) * iac2
            dwid[_MUS] += sgn * (cc - a) * iac2
            if up:
                for j in range(NPAR):
                    dtlo[j] = -dwid[j]
        left, right = _cell_moments(
            k, t_lo, t_hi - t_lo, h, R_i, L, S0, tau0, r0, iP, mu_s, A, b, nu, free, dlogT_P,
            iAd2bT, dtlo, dwid, dmt, dml, dmr,
        )  # fmt: skip
        ml[k] = h2 * left
        mr[k] = h2 * right
        for j in range(NPAR):
            dml[k, j] *= h2
            dmr[k, j] *= h2


@_jit
def _interior_rows(n, z, psi, dpsi, ml, mr, lo, di, upr, rhs, wgt, cdiag, crhs, coef):
    """Rows ``1 .. n-1`` of the tridiagonal system, and the coefficients of their tangents.

    The exponentially fitted Numerov row ``w_- u[i-1] - c_i u[i] + w_+ u[i+1] = -load_i``
    with ``w_+- = 12 / (12 + z[i+-1])``, ``c_i = 2 + (12 psi_i - 2) z_i / (12 + z_i)``
    and ``load_i = 12 psi_i / (12 + z_i) (mr[i-1] + ml[i])``: exact for constant ``Q``
    and ``S``. ``wgt = 1 / (12 + z)``; per row, ``d diag = -cdiag dz``, ``d rhs = -crhs
    dz - coef d(load moments)`` (the off-diagonals' derivatives follow from ``wgt``).
    """
    for k in range(n + 1):
        wgt[k] = 1.0 / (12.0 + z[k])
    lo[:] = 0.0
    upr[:] = 0.0
    cdiag[:] = 0.0
    crhs[:] = 0.0
    coef[:] = 0.0
    for i in range(1, n):
        wi = wgt[i]
        lo[i] = 12.0 * wgt[i - 1]
        upr[i] = 12.0 * wgt[i + 1]
        centre = (12.0 * psi[i] - 2.0) * wi
        di[i] = -(2.0 + centre * z[i])
        M = mr[i - 1] + ml[i]
        coef[i] = 12.0 * psi[i] * wi
        rhs[i] = -coef[i] * M
        cdiag[i] = (12.0 * dpsi[i] * wi - (12.0 * psi[i] - 2.0) * wi * wi) * z[i] + centre
        crhs[i] = 12.0 * (dpsi[i] * wi - psi[i] * wi * wi) * M


@_inline
def _zero_flux_weights(z_w, z_nb, psi_w, sig_w, c):
    """Weights of the zero-flux closure at a wall node: ``(w, w_nb, bracket)``.

    The closure ``u_1 - u_0 = h u_0' + h^2 (2 f_0 + f_1) / 6`` with ``f = Q u - S`` and
    ``u_t = (L / 2r) u`` (``g' = 0``), written with ``w = 1 / (6 + z)`` of the wall and of
    its neighbour (the row's weights are ``6 w``); ``bracket = cosh(sqrt z) + c sigma``,
    with ``c = (L / 2r) h`` at the inner wall and its negative at the outer wall.
    """
    w = 1.0 / (6.0 + z_w)
    w_nb = 1.0 / (6.0 + z_nb)
    br = 1.0 + 0.5 * psi_w * z_w + c * sig_w
    return w, w_nb, br


@_inline
def _wall_row(row, nb, mode, g_w, c, r, L, z, psi, sig, load, di, off, rhs):
    """Row ``row`` of the tridiagonal system, a wall with neighbour node ``nb``.

    Dirichlet: ``u = sqrt(r / L) g_w``. Zero flux: the closure of
    :func:`_zero_flux_weights`, loaded with the wall cell's moment ``load`` (``ml[0]``
    inner, ``mr[n-1]`` outer); ``off`` is the row's off-diagonal (``upr`` inner, ``lo``
    outer).
    """
    if mode == ZERO_FLUX:
        w, w_nb, br = _zero_flux_weights(z[row], z[nb], psi[row], sig[row], c)
        di[row] = -6.0 * w * br
        off[row] = 6.0 * w_nb
        rhs[row] = -6.0 * w * psi[row] * load
    else:
        di[row] = 1.0
        rhs[row] = math.sqrt(r[row] / L) * g_w


@_jit
def _thomas_solve(n, lo, di, upr, rhs, cp, ipiv, u):
    """Thomas factorisation and solution of the tridiagonal system for ``u = sqrt(r/L) g``.

    Keeps the inverse pivots ``ipiv`` and the reduced upper diagonal ``cp`` for the
    tangent solves (:func:`_thomas_resolve`). False if a pivot vanishes or is not
    finite, or ``u`` is not finite.
    """
    prev_c = 0.0
    prev_u = 0.0
    for i in range(n + 1):
        pv = di[i] - lo[i] * prev_c
        if pv == 0.0 or not math.isfinite(pv):
            return False
        ipiv[i] = 1.0 / pv
        cp[i] = upr[i] * ipiv[i]
        u[i] = (rhs[i] - lo[i] * prev_u) / pv
        prev_c = cp[i]
        prev_u = u[i]
    for i in range(n - 1, -1, -1):
        u[i] -= cp[i] * u[i + 1]
    for i in range(n + 1):
        if not math.isfinite(u[i]):
            return False
    return True


@_jit
def _tangent_interior(n, z, dz, wgt, cdiag, crhs, coef, dml, dmr, u, res):
    """Right-hand sides ``d(rhs) - d(A) u`` of the sensitivity systems, interior rows.

    Forward mode: the tangent ``du`` of every parameter solves ``A du = d(rhs) - dA u``
    with the matrix already factorised; ``res`` (node x parameter) is zeroed and its
    rows ``1 .. n-1`` filled from the coefficients of :func:`_interior_rows`.
    """
    res[:] = 0.0
    for i in range(1, n):
        al = 12.0 * wgt[i - 1] ** 2 * u[i - 1]  # -d lower = 12 w^2 dz[i-1]
        ar = 12.0 * wgt[i + 1] ** 2 * u[i + 1]
        ad = cdiag[i] * u[i] - crhs[i]
        ci = coef[i]
        for j in range(NPAR):
            res[i, j] = (
                ad * dz[i, j] + al * dz[i - 1, j] + ar * dz[i + 1, j]
                - ci * (dmr[i - 1, j] + dml[i, j])
            )  # fmt: skip


@_inline
def _wall_tangent(row, nb, mode, col, c, r, L, z, dz, psi, dpsi, sig, dsig, load, dload, u, res):
    """Row ``row`` of the sensitivity right-hand sides, a wall (see :func:`_wall_row`).

    Dirichlet: only the wall fluidity (column ``col``, ``g_i`` or ``g_o``) enters, with
    ``d rhs = sqrt(r / L)``. Zero flux: the closure's derivatives through ``z`` of the
    wall and its neighbour and through the wall cell's load tangent ``dload``.
    """
    if mode != ZERO_FLUX:
        res[row, col] = math.sqrt(r[row] / L)
        return
    w, w_nb, br = _zero_flux_weights(z[row], z[nb], psi[row], sig[row], c)
    for j in range(NPAR):
        dw = -w * w * dz[row, j]
        dbr = (0.5 * (dpsi[row] * z[row] + psi[row]) + c * dsig[row]) * dz[row, j]
        ddi = -6.0 * (dw * br + w * dbr)
        doff = -6.0 * w_nb * w_nb * dz[nb, j]
        drhs = -6.0 * (
            dw * psi[row] * load + w * dpsi[row] * dz[row, j] * load + w * psi[row] * dload[j]
        )
        res[row, j] = drhs - ddi * u[row] - doff * u[nb]


@_jit
def _thomas_resolve(n, lo, cp, ipiv, res):
    """Forward and back substitution of the ten tangent systems with the stored factors."""
    for j in range(NPAR):
        res[0, j] *= ipiv[0]
    for i in range(1, n + 1):
        li, pi = lo[i], ipiv[i]
        for j in range(NPAR):
            res[i, j] = (res[i, j] - li * res[i - 1, j]) * pi
    for i in range(n - 1, -1, -1):
        ci = cp[i]
        for j in range(NPAR):
            res[i, j] -= ci * res[i + 1, j]


@_jit
def _fluidity_from_u(L, r, u, du, g, dg):
    """Undo the Liouville substitution: ``g = u / sqrt(r / L)``, and ``dg`` from ``du``."""
    for k in range(r.shape[0]):
        isp = 1.0 / math.sqrt(r[k] / L)
        g[k] = u[k] * isp
        for j in range(NPAR):
            dg[k, j] = du[k, j] * isp


@_jit
def _cooperative(p, R_i, L, d, T, n, inner, outer, free, r, mu, dmu, g, dg, W1, W2):
    """Fluidity ``g`` and ``dg`` of the cooperative model (Eq. 6); False if the solve fails.

    ``free``: the exponent of the cooperative length is the parameter ``nu`` (``xi = A d
    |mu - mu_s|^-nu``), else 1/2 (Eq. 7) and the ``nu`` column of ``dg`` is zero.

    The stages in order: the fitted Numerov coefficients, the source loads, the
    tridiagonal rows (interior, then the walls), one Thomas factorisation for ``u`` and
    the ten tangent systems, and ``g = u / sqrt(r / L)``.
    """
    N1 = n + 1
    h = 1.0 / n
    z, dz = W1[W1_Z, :N1], W2[W2_DZ, :N1]
    psi, sig = W1[W1_PSI, :N1], W1[W1_SIG, :N1]
    dpsi, dsig = W1[W1_DPSI, :N1], W1[W1_DSIG, :N1]  # d psi / dz, d sigma / dz
    _fitted_weights(p, d, L, n, r, mu, dmu, z, dz, psi, sig, dpsi, dsig, free)

    ml, mr = W1[W1_ML, :n], W1[W1_MR, :n]
    dml, dmr = W2[W2_DML, :n], W2[W2_DMR, :n]
    dtlo, dwid, dmt = W1[W1_DTLO, :NPAR], W1[W1_DWID, :NPAR], W1[W1_DMT, :NPAR]
    _source_loads(p, R_i, L, d, T, n, mu, dmu, ml, mr, dml, dmr, dtlo, dwid, dmt, free)

    lo, di, upr, rhs = W1[W1_LO, :N1], W1[W1_DI, :N1], W1[W1_UPR, :N1], W1[W1_RHS, :N1]
    wgt, coef = W1[W1_WGT, :N1], W1[W1_COEF, :N1]
    cdiag, crhs = W1[W1_CDIAG, :N1], W1[W1_CRHS, :N1]
    _interior_rows(n, z, psi, dpsi, ml, mr, lo, di, upr, rhs, wgt, cdiag, crhs, coef)
    c_in = L / (2.0 * r[0]) * h  # u'/u = L / (2r) at a zero-flux wall, times h
    c_out = -L / (2.0 * r[n]) * h  # the outer closure looks inward
    _wall_row(0, 1, inner, p[_GI], c_in, r, L, z, psi, sig, ml[0], di, upr, rhs)
    _wall_row(n, n - 1, outer, p[_GO], c_out, r, L, z, psi, sig, mr[n - 1], di, lo, rhs)

    cp, ipiv, u = W1[W1_CP, :N1], W1[W1_IPIV, :N1], W1[W1_U, :N1]
    if not _thomas_solve(n, lo, di, upr, rhs, cp, ipiv, u):
        return False

    res = W2[W2_RES, :N1]
    _tangent_interior(n, z, dz, wgt, cdiag, crhs, coef, dml, dmr, u, res)
    _wall_tangent(0, 1, inner, _GI, c_in, r, L, z, dz, psi, dpsi, sig, dsig, ml[0], dml[0], u, res)
    _wall_tangent(
        n, n - 1, outer, _GO, c_out, r, L, z, dz, psi, dpsi, sig, dsig, mr[n - 1], dmr[n - 1], u,
        res,
    )  # fmt: skip
    _thomas_resolve(n, lo, cp, ipiv, res)
    _fluidity_from_u(L, r, u, res, g, dg)
    return True


# ---- stage 2c: the gradient rheology (bayes_rheo.forward.gradient) ----------------------


@_inline
def _gradient_weight(z):
    """Return the fitted weight ``psi(z)`` and ``dpsi/dz``, ``z`` clipped to ``[Z_LOW, Z_MAX]``."""
    if z <= Z_LOW:
        psi, _, _, _ = _fitted(Z_LOW)
        return psi, 0.0
    if z >= Z_MAX:
        psi, _, _, _ = _fitted(Z_MAX)
        return psi, 0.0
    psi, _, dpsi, _ = _fitted(z)
    return psi, dpsi


@_inline
def _gradient_node(k, n, hp, a2, mu_s, b, inner, outer, I_i, I_o, r, mu, x):
    """Return the fitted scheme's pieces at node ``k`` (see ``forward.gradient._residual``).

    Returns the residual, the three Jacobian entries, the second difference, the
    operator, psi, dpsi, ``mu_s + b I``, z and ``J I - F`` (from the node's own terms).
    """
    xm = x[k - 1] if k > 0 else (x[1] if inner == ZERO_FLUX else 2.0 * I_i - x[1])
    xp = x[k + 1] if k < n else (x[n - 1] if outer == ZERO_FLUX else 2.0 * I_o - x[n - 1])
    xc = x[k]
    den = mu_s + b * xc
    sigma = 1.0 - mu[k] * mu_s / (den * den)
    z = hp * hp * sigma / a2
    psi, dpsi = _gradient_weight(z)
    second = xp - 2.0 * xc + xm
    ih2p = 1.0 / (hp * hp * psi)
    cyl = 0.5 / (hp * r[k])
    operator = second * ih2p + (xp - xm) * cyl
    F = a2 * operator - xc * (1.0 - mu[k] / den)
    lo = a2 * (ih2p - cyl)
    up = a2 * (ih2p + cyl)
    dsigma = 2.0 * mu[k] * mu_s * b / (den * den * den)
    own = -second * dpsi * dsigma / (psi * psi) - sigma  # J's diagonal past the stencil
    di = -2.0 * a2 * ih2p + own
    rhs = xc * ((1.0 - mu[k] / den) + own)  # J I - F: the stencil's terms cancel exactly
    return F, lo, di, up, second, operator, psi, dpsi, den, z, rhs


@_jit
def _gradient_rows(n, hp, a2, mu_s, b, inner, outer, I_i, I_o, r, mu, x, F, lo, di, upr, rhs):
    """Residual of the gradient model's fitted scheme in I, its tridiagonal Jacobian and J I - F.

    Returns the norm of ``F / I`` squared (``inf`` if any entry is not finite).
    """
    for k in range(n + 1):
        F[k], lo[k], di[k], upr[k], _, _, _, _, _, _, rhs[k] = _gradient_node(
            k, n, hp, a2, mu_s, b, inner, outer, I_i, I_o, r, mu, x
        )
    _gradient_walls(n, inner, outer, x, I_i, I_o, F, lo, di, upr)
    if inner == DIRICHLET:
        rhs[0] = I_i
    if outer == DIRICHLET:
        rhs[n] = I_o
    norm = 0.0
    for k in range(n + 1):
        q = F[k] / x[k]
        if not math.isfinite(q):
            return math.inf
        norm += q * q
    return norm


@_inline
def _gradient_walls(n, inner, outer, x, x_i, x_o, F, lo, di, upr):
    """Set a Newton system's wall rows: a Dirichlet node is its value, a mirror doubles."""
    if inner == DIRICHLET:
        F[0], di[0], upr[0] = x[0] - x_i, 1.0, 0.0
    else:
        upr[0] += lo[0]
    if outer == DIRICHLET:
        F[n], di[n], lo[n] = x[n] - x_o, 1.0, 0.0
    else:
        lo[n] += upr[n]


@_inline
def _creep_step(k, Ad, mu_s, r, mu):
    """Return the creep's decay in log I from node ``k - 1`` to ``k`` (length below yield)."""
    m = min(mu[k], mu_s * (1.0 - 1e-6))
    return (r[k] - r[k - 1]) / (Ad * math.sqrt(mu_s / (mu_s - m)))


@_jit
def _gradient_start(n, Ad, mu_s, b, inner, outer, I_i, I_o, r, mu, x):
    """Newton's start ``x`` (I): see ``forward.gradient._first_guess``.

    The linearised solution about the local one next to a yielded inner wall, the creep's
    decay over the length below yield beyond it; a Dirichlet outer wall above that creep
    adds its own decay inward, one below it tilts log I down to it.
    """
    wall = I_i if inner == DIRICHLET else max((mu[0] - mu_s) / b, 1e-6)
    edge = n
    for k in range(n + 1):
        if mu[k] <= mu_s:
            edge = k - 1
            break
    above = Ad * math.sqrt(mu[0] / (mu[0] - mu_s)) if mu[0] > mu_s else 1.0
    loc0 = max((mu[0] - mu_s) / b, 0.0)
    creep = creep_edge = u_edge = 0.0
    for k in range(n + 1):
        if k > 0:
            creep += _creep_step(k, Ad, mu_s, r, mu)
        if mu[0] <= mu_s:
            x[k] = math.log(wall) - creep
            continue
        local = max((mu[k] - mu_s) / b, 0.0)
        x[k] = math.log(max(local + (wall - loc0) * math.exp(-(r[k] - r[0]) / above), _TINY))
        if k == edge:
            creep_edge, u_edge = creep, x[k]
        if k > edge:
            x[k] = max(x[k], u_edge - (creep - creep_edge))
    u_o = math.log(I_o) if outer == DIRICHLET else 0.0
    tilt = outer == DIRICHLET and x[n] > u_o  # down to a wall below the creep
    shift = u_o - x[n] if tilt else 0.0
    total, creep = creep, 0.0
    for k in range(n + 1):
        if k > 0:
            creep += _creep_step(k, Ad, mu_s, r, mu)
        u = x[k] + shift * (r[k] - r[0]) / (r[n] - r[0])
        if outer == DIRICHLET and not tilt:  # plus the outer wall's own creep inward
            w = u_o - (total - creep)
            u = max(u, w) + math.log1p(math.exp(-abs(u - w)))
        x[k] = max(math.exp(u), _TINY)
    if inner == DIRICHLET:
        x[0] = I_i
    if outer == DIRICHLET:
        x[n] = I_o


@_jit
def _gradient_iterate(n, hp, a2, mu_s, b, inner, outer, I_i, I_o, r, mu, pseudo_time, W1):
    """Newton (``pseudo_time`` false) or pseudo-transient continuation; True if converged.

    As ``forward.gradient._iterate``: ``(J - D / dt) I' = J I - F - D I / dt`` solved for
    the next I itself while the steps exceed ``POLISH``, then for the increment; a step
    that would leave a node negative is cut so that none loses more than nine tenths of
    its I, and an underflowing node is held at ``GRADIENT_FLOOR``
    (``forward.gradient.next_iterate``); ``dt`` from 1 growing as the residual falls.
    Starts from and leaves the solution in ``W1[W1_U]``, its Newton system in ``W1_PSI``
    (F), ``W1_LO``, ``W1_DI``, ``W1_UPR``.
    """
    N1 = n + 1
    x, trial, dx = W1[W1_U, :N1], W1[W1_Z, :N1], W1[W1_RHS, :N1]
    F, lo, di, upr = W1[W1_PSI, :N1], W1[W1_LO, :N1], W1[W1_DI, :N1], W1[W1_UPR, :N1]
    Ft, lot, dit, uprt = W1[W1_SIG, :N1], W1[W1_DPSI, :N1], W1[W1_DSIG, :N1], W1[W1_WGT, :N1]
    rhs, rhst = W1[W1_CDIAG, :N1], W1[W1_CRHS, :N1]
    shifted, cp, ipiv = W1[W1_COEF, :N1], W1[W1_CP, :N1], W1[W1_IPIV, :N1]
    # (the start's norm may overflow where its creep is deep: only the trials' must be finite)
    norm = _gradient_rows(
        n, hp, a2, mu_s, b, inner, outer, I_i, I_o, r, mu, x, F, lo, di, upr, rhs
    )
    dt = 1.0 if pseudo_time else math.inf
    change = math.inf
    for _ in range(GRADIENT_STEPS):
        polish = change <= POLISH
        for k in range(N1):
            free = not ((k == 0 and inner == DIRICHLET) or (k == n and outer == DIRICHLET))
            shifted[k] = di[k] - 1.0 / dt if free else di[k]
            if polish:
                Ft[k] = -F[k]
            else:
                Ft[k] = rhs[k] - x[k] / dt if free else rhs[k]
        if not _thomas_solve(n, lo, shifted, upr, Ft, cp, ipiv, dx):
            if not pseudo_time:
                return False
            dt *= 0.25
            continue
        if polish:  # dx is the increment: the next I
            for k in range(N1):
                dx[k] += x[k]
        negative = False
        for k in range(N1):
            negative = negative or dx[k] < 0.0
        t = 1.0
        if negative:
            for k in range(N1):
                if dx[k] < x[k]:
                    t = min(t, 0.9 * x[k] / (x[k] - dx[k]))
        ok = True
        for k in range(N1):
            trial[k] = max(x[k] + t * (dx[k] - x[k]) if negative else dx[k], GRADIENT_FLOOR)
            ok = ok and math.isfinite(trial[k])
        nt = (
            _gradient_rows(
                n, hp, a2, mu_s, b, inner, outer, I_i, I_o, r, mu, trial, Ft, lot, dit, uprt,
                rhst,
            )
            if ok
            else math.inf
        )  # fmt: skip
        if not math.isfinite(nt):
            if not pseudo_time:
                return False
            dt *= 0.25
            continue
        change = 0.0
        for k in range(N1):
            change = max(change, abs(trial[k] - x[k]) / trial[k])
            x[k], F[k], lo[k], di[k], upr[k] = trial[k], Ft[k], lot[k], dit[k], uprt[k]
            rhs[k] = rhst[k]
        if pseudo_time:
            dt = min(dt * min(max(math.sqrt(norm / max(nt, _TINY)), 0.1), 10.0), 1e15)
        norm = nt
        if change < GRADIENT_TOL:
            return True
    return False


@_jit
def _gradient(p, L, d, T, n, inner, outer, r, mu, dmu, g, dg, W1, W2):
    """Fluidity ``g = I / (mu T)`` and ``dg`` of the gradient rheology; False if it fails.

    ``A^2 d^2 lap(I) = I - mu I / (mu_s + b I)`` for the inertial number (A plays
    ``sqrt(nu)``), the walls at ``I_w = g_w mu_w T`` (Dirichlet) or without flux, solved
    as :func:`bayes_rheo.forward.gradient.solve_inertial_number` does: the exponentially
    fitted scheme in I, Newton from the linearised start, else pseudo-transient
    continuation from it (:func:`_gradient_iterate`). The tangents are the implicit
    derivative of the converged solve, ``dI = -J^-1 dF``, with the Newton matrix
    factorised once for the ten of them.
    """
    N1 = n + 1
    mu_s, A, b = p[_MUS], p[_A], p[_B]
    if A <= 0.0:
        return False
    if (inner == DIRICHLET and not p[_GI] > 0.0) or (outer == DIRICHLET and not p[_GO] > 0.0):
        return False
    hp = L / n
    a2 = (A * d) * (A * d)
    I_i = p[_GI] * mu[0] * T if inner == DIRICHLET else 0.0
    I_o = p[_GO] * mu[n] * T if outer == DIRICHLET else 0.0
    x = W1[W1_U, :N1]
    start = W1[W1_ML, :N1]
    _gradient_start(n, A * d, mu_s, b, inner, outer, I_i, I_o, r, mu, start)
    solved = False
    for pseudo_time in (False, True):
        for k in range(N1):
            x[k] = start[k]
        if _gradient_iterate(n, hp, a2, mu_s, b, inner, outer, I_i, I_o, r, mu, pseudo_time, W1):
            solved = True
            break
    if not solved:
        return False
    F, lo, di, upr = W1[W1_PSI, :N1], W1[W1_LO, :N1], W1[W1_DI, :N1], W1[W1_UPR, :N1]
    cp, ipiv, scratch = W1[W1_CP, :N1], W1[W1_IPIV, :N1], W1[W1_RHS, :N1]
    if not _thomas_solve(n, lo, di, upr, F, cp, ipiv, scratch):  # factorise J
        return False
    res = W2[W2_RES, :N1]  # -dF/dtheta at fixed I, then dI
    for k in range(N1):
        _, _, _, _, second, operator, psi, dpsi, den, z, _ = _gradient_node(
            k, n, hp, a2, mu_s, b, inner, outer, I_i, I_o, r, mu, x
        )
        xk, mk = x[k], mu[k]
        weight = -second * dpsi / (psi * psi)  # dF / dsigma
        den2, den3 = den * den, den * den * den
        by_mu = weight * (-mu_s / den2) + xk / den
        for j in range(NPAR):
            res[k, j] = -by_mu * dmu[k, j]
        res[k, _MUS] = -(weight * (-mk / den2 + 2.0 * mk * mu_s / den3) - xk * mk / den2)
        res[k, _A] = -2.0 * A * d * d * (operator + second * dpsi * z / (hp * hp * psi * psi))
        res[k, _B] = -(weight * (2.0 * mk * mu_s * xk / den3) - mk * xk * xk / den2)
    for row, mode, wall in ((0, inner, I_i), (n, outer, I_o)):
        if mode == DIRICHLET:  # F = I - g_w mu_w T: -dF = I_w d log(g_w mu_w T)
            col = _GI if row == 0 else _GO
            for j in range(NPAR):
                res[row, j] = wall * dmu[row, j] / mu[row]
            res[row, col] += wall / p[col]
            res[row, _P] -= wall * 0.5 / p[_P]
    _thomas_resolve(n, lo, cp, ipiv, res)
    # g = I / (mu T), T = d sqrt(rho / P): dg = dI / (mu T) - g dmu / mu + g dP / (2 P)
    for k in range(N1):
        imT = 1.0 / (mu[k] * T)
        g[k] = x[k] * imT
        for j in range(NPAR):
            dg[k, j] = res[k, j] * imT - g[k] * dmu[k, j] / mu[k]
        dg[k, _P] += g[k] * 0.5 / p[_P]
    return True


# ---- stage 3: shear rate, angular velocity and speeds at the nodes ----------------------


@_jit
def _shear_rate(L, h, r, mu, dmu, g, dg, gd, dgd, F, dF):
    """Shear rate ``gammadot = mu g`` (Eq. 3) and the integrand of the angular velocity.

    ``F = 2 gammadot (L / r) h`` is ``d omega = -2 gammadot / r dr`` on the unit
    coordinate, one cell's step; ``dgd`` and ``dF`` are their tangents.
    """
    for k in range(r.shape[0]):
        gd[k] = mu[k] * g[k]
        fk = 2.0 * (L / r[k]) * h
        F[k] = 2.0 * gd[k] * (L / r[k]) * h
        gk, mk = g[k], mu[k]
        for j in range(NPAR):
            dgd[k, j] = dmu[k, j] * gk + mk * dg[k, j]
            dF[k, j] = fk * dgd[k, j]


@_inline
def _newton_cotes_weights(k, n, w):
    """Four-point weights (times 24) of cell ``k``'s integral; returns their first node.

    The centred rule ``(-1, 13, 13, -1) / 24`` inside, one-sided rules in the first and
    last cells: fourth order throughout.
    """
    if k == 0:
        w[0], w[1], w[2], w[3] = 9.0, 19.0, -5.0, 1.0
        return 0
    if k == n - 1:
        w[0], w[1], w[2], w[3] = 1.0, -5.0, 19.0, 9.0
        return n - 3
    w[0], w[1], w[2], w[3] = -1.0, 13.0, 13.0, -1.0
    return k - 1


@_jit
def _angular_velocity(n, F, dF, w, omega, domega):
    """Angular velocity ``omega(r) = int_r^R_o 2 gammadot / s ds`` at the nodes, and tangent.

    Cumulative fourth-order Newton-Cotes from the fixed outer wall (``omega(R_o) = 0``).
    Each cell's integral is clipped to the bracket of its end values of ``F`` (the
    exact integral of a monotone integrand lies there; it keeps ``omega > 0``), with
    the derivative of PyTensor's clip.
    """
    omega[:] = 0.0
    domega[:] = 0.0
    for k in range(n - 1, -1, -1):
        base = _newton_cotes_weights(k, n, w)
        cell = (
            w[0] * F[base] + w[1] * F[base + 1] + w[2] * F[base + 2] + w[3] * F[base + 3]
        ) / 24.0
        # clip to the bracket of the end values (derivative as PyTensor's clip/minimum)
        if F[k] <= F[k + 1]:
            klo, khi = k, k + 1
        else:
            klo, khi = k + 1, k
        if cell < F[klo]:
            omega[k] = omega[k + 1] + F[klo]
            for j in range(NPAR):
                domega[k, j] = domega[k + 1, j] + dF[klo, j]
        elif cell > F[khi]:
            omega[k] = omega[k + 1] + F[khi]
            for j in range(NPAR):
                domega[k, j] = domega[k + 1, j] + dF[khi, j]
        else:
            omega[k] = omega[k + 1] + cell
            w0, w1, w2, w3 = w[0] / 24.0, w[1] / 24.0, w[2] / 24.0, w[3] / 24.0
            for j in range(NPAR):
                domega[k, j] = domega[k + 1, j] + (
                    w0 * dF[base, j] + w1 * dF[base + 1, j] + w2 * dF[base + 2, j]
                    + w3 * dF[base + 3, j]
                )  # fmt: skip


@_jit
def _node_speeds(r, omega, domega, gd, dgd, v, dv, sl, dsl):
    """Speeds ``v = r omega`` at the nodes and their exact slopes ``dv/dr = v/r - 2 gammadot``.

    The slopes are the Hermite data of :func:`_interpolate_rings`; ``d(v/r) = d omega``.
    """
    for k in range(r.shape[0]):
        rk = r[k]
        v[k] = rk * omega[k]
        sl[k] = v[k] / rk - 2.0 * gd[k]
        for j in range(NPAR):
            dv[k, j] = rk * domega[k, j]
            dsl[k, j] = domega[k, j] - 2.0 * dgd[k, j]  # d(v/r) = d omega


# ---- stage 4: log v at the rings ---------------------------------------------------------


@_inline
def _hermite_basis(x, x0, x1):
    """Cubic Hermite basis at ``x`` on ``[x0, x1]``; the slope weights include ``x1 - x0``."""
    dx = x1 - x0
    t = (x - x0) / dx
    h00 = (1.0 + 2.0 * t) * (1.0 - t) ** 2
    h10 = t * (1.0 - t) ** 2 * dx
    h01 = t * t * (3.0 - 2.0 * t)
    h11 = t * t * (t - 1.0) * dx
    return h00, h10, h01, h11


@_jit
def _interpolate_rings(R_i, R_o, L, n, r, v, dv, sl, dsl, r_eval, logv, jac):
    """``log v`` and its Jacobian at the rings ``r_eval``, by cubic Hermite interpolation.

    Each ring's cell of the uniform grid is found by index, and the cubic Hermite basis
    in ``r`` (the slopes are d/dr) interpolates ``log(v / (R_o - r))``, smooth toward the
    fixed outer wall when the wall shear rate is finite, with the exact slope
    ``(log v)' + 1 / (R_o - r)``, ``(log v)' = sl / v``. In the ``WALL_CELLS`` cells next
    to the outer wall (``v -> 0`` there, every logarithm is singular) and where a node
    speed is not positive it interpolates ``v`` itself. Both are floored at
    ``log(_TINY)``, where the Jacobian is zero.
    """
    for i in range(r_eval.shape[0]):
        ri = r_eval[i]
        k = int(math.floor((ri - R_i) / L * n))
        k = min(max(k, 0), n - 1)
        k1 = k + 1
        h00, h10, h01, h11 = _hermite_basis(ri, r[k], r[k1])
        if k >= n - WALL_CELLS or v[k] <= 0.0 or v[k1] <= 0.0:
            vi = h00 * v[k] + h10 * sl[k] + h01 * v[k1] + h11 * sl[k1]
            if vi > _TINY:
                logv[i] = math.log(vi)
                ivi = 1.0 / vi
                for j in range(NPAR):
                    jac[i, j] = (
                        h00 * dv[k, j] + h10 * dsl[k, j] + h01 * dv[k1, j] + h11 * dsl[k1, j]
                    ) * ivi
                continue
        else:
            gap0 = R_o - r[k]
            gap1 = R_o - r[k1]
            iv0 = 1.0 / v[k]
            iv1 = 1.0 / v[k1]
            lw0 = math.log(v[k]) - math.log(gap0)
            lw1 = math.log(v[k1]) - math.log(gap1)
            dl0 = sl[k] * iv0 + 1.0 / gap0
            dl1 = sl[k1] * iv1 + 1.0 / gap1
            lk = (h00 * lw0 + h10 * dl0 + h01 * lw1 + h11 * dl1) + math.log(R_o - ri)
            if lk > _LOG_TINY:
                logv[i] = lk
                # d lw = dv / v; d dl = dsl / v - sl dv / v^2
                a0 = (h00 - h10 * sl[k] * iv0) * iv0
                a1 = (h01 - h11 * sl[k1] * iv1) * iv1
                b0 = h10 * iv0
                b1 = h11 * iv1
                for j in range(NPAR):
                    jac[i, j] = a0 * dv[k, j] + b0 * dsl[k, j] + a1 * dv[k1, j] + b1 * dsl[k1, j]
                continue
        logv[i] = math.log(_TINY)  # below the floor
        for j in range(NPAR):
            jac[i, j] = 0.0


# ---- one dataset -------------------------------------------------------------------------


@_jit
def _dataset(p, R_i, R_o, d, rho, n, inner, outer, local, r_eval, logv, jac, W1, W2):
    """Fill ``logv`` (m,) and ``jac`` (m, NPAR) for one dataset (see module docstring).

    Derivative arrays are (node, parameter), and every loop over parameters is
    branch-free arithmetic with per-node coefficients (so it vectorises); the few
    parameters that enter a stage directly are added after its loop.
    """
    if not _admissible(p, local):
        _fail(logv, jac)
        return
    N1 = n + 1
    L = R_o - R_i
    h = 1.0 / n
    T = d / math.sqrt(p[_P] / rho)  # microscopic time, Eq. 1

    r, mu, dmu = W1[W1_R, :N1], W1[W1_MU, :N1], W2[W2_DMU, :N1]
    _node_stress_ratio(p, R_i, R_o, L, n, r, mu, dmu)

    if local == LOCAL:
        _local_speeds(
            p, R_i, R_o, L, n, T, r, mu, r_eval, logv, jac, W1[W1_OMEGA, :N1],
            W2[W2_DOMEGA, :N1], W2[W2_DV, 0],
        )  # fmt: skip
        return
    g, dg = W1[W1_G, :N1], W2[W2_DG, :N1]
    if local == GRADIENT:
        if not _gradient(p, L, d, T, n, inner, outer, r, mu, dmu, g, dg, W1, W2):
            _fail(logv, jac)
            return
    elif not _cooperative(
        p, R_i, L, d, T, n, inner, outer, local == FREE_EXPONENT, r, mu, dmu, g, dg, W1, W2
    ):
        _fail(logv, jac)
        return

    gd, dgd = W1[W1_GD, :N1], W2[W2_DGD, :N1]
    F, dF = W1[W1_F, :N1], W2[W2_DF, :N1]
    _shear_rate(L, h, r, mu, dmu, g, dg, gd, dgd, F, dF)
    omega, domega = W1[W1_OMEGA, :N1], W2[W2_DOMEGA, :N1]
    _angular_velocity(n, F, dF, W1[W1_W, :4], omega, domega)
    v, dv = W1[W1_V, :N1], W2[W2_DV, :N1]
    sl, dsl = W1[W1_SL, :N1], W2[W2_DSL, :N1]  # dv/dr = v/r - 2 gammadot
    _node_speeds(r, omega, domega, gd, dgd, v, dv, sl, dsl)
    _interpolate_rings(R_i, R_o, L, n, r, v, dv, sl, dsl, r_eval, logv, jac)


@_jit
def log_speed_batch(params, layout, offsets, r_eval):
    """``log v`` at every ring of every dataset, and its Jacobian.

    Parameters
    ----------
    params : ndarray, shape (D, 10)
        Flow parameters per dataset, columns :data:`PARAMS` [Pa, Pa, Pa, m, -, -, -,
        1/s, 1/s, -].
    layout : ndarray, shape (D, 8)
        Per dataset ``R_i, R_o`` [m], ``d`` [m], ``rho`` [kg/m^3], the number of grid
        intervals, the inner and outer boundary codes and the rheology code (cooperative,
        local, or cooperative with the exponent free)
        (:data:`LAYOUT`; see :func:`layout`).
    offsets : ndarray of int64, shape (D + 1,)
        Dataset ``k``'s rings are ``r_eval[offsets[k]:offsets[k + 1]]``.
    r_eval : ndarray, shape (M,)
        Ring radii [m], inside ``[R_i, R_o)`` of their dataset.

    Returns
    -------
    logv : ndarray, shape (M,)
        ``log v`` [log m/s]; NaN for every ring of a dataset whose solve failed.
    jac : ndarray, shape (M, 10)
        ``d log v / d params`` of the ring's own dataset.
    """
    M = r_eval.shape[0]
    logv = np.empty(M)
    jac = np.empty((M, NPAR))
    # one workspace for every dataset (allocation costs as much as a stage of the solve)
    nmax = 8
    for k in range(params.shape[0]):
        nmax = max(nmax, int(layout[k, 4]))
    W1 = np.empty((N_W1, nmax + 1))
    W2 = np.empty((N_W2, nmax + 1, NPAR))
    for k in range(params.shape[0]):
        a, e = offsets[k], offsets[k + 1]
        _dataset(
            params[k],
            layout[k, 0],
            layout[k, 1],
            layout[k, 2],
            layout[k, 3],
            int(layout[k, 4]),
            int(layout[k, 5]),
            int(layout[k, 6]),
            int(layout[k, 7]),
            r_eval[a:e],
            logv[a:e],
            jac[a:e],
            W1,
            W2,
        )
    return logv, jac


def constant_inputs(layout, offsets, r_eval):
    """Return the constant inputs of :func:`log_speed_batch` as the compiled model holds them.

    numba compiles a function once per signature, and the read-only flag of an array is
    part of it. The PyTensor graph passes the layout, offsets and radii as read-only
    constants. Calls from numpy pass them the same way (read-only, C-contiguous copies),
    so a process that compiled or loaded the log density does not compile the kernel a
    second time (4 s on 2 cores) for its posterior or design calls.
    """
    out = (
        np.array(layout, dtype=np.float64, order="C"),
        np.array(offsets, dtype=np.int64, order="C"),
        np.array(r_eval, dtype=np.float64, order="C"),
    )
    for a in out:
        a.setflags(write=False)
    return out


def layout(
    *,
    R_i: float,
    R_o: float,
    d: float,
    rho: float,
    n: int,
    inner: str = "dirichlet",
    outer: str = "dirichlet",
    rheology: str = "cooperative",
    exponent: str = "fixed",
) -> np.ndarray:
    """One row of the layout matrix of :func:`log_speed_batch`.

    Parameters
    ----------
    R_i, R_o : float
        Wall radii [m].
    d : float
        Grain diameter [m].
    rho : float
        Grain density [kg/m^3].
    n : int
        Grid intervals (uniform grid, as :meth:`bayes_rheo.forward.grid.Grid.default`).
    inner, outer : {"dirichlet", "zero_flux"}
        Boundary modes.
    rheology : {"cooperative", "local", "gradient"}
        Rheology (the gradient one's amplitude ``nu`` is the ``A`` column squared).
    exponent : {"fixed", "free"}
        Cooperative rheology: the exponent of the cooperative length, 1/2 or the
        parameter ``nu``.

    Returns
    -------
    ndarray, shape (8,)
    """
    codes = {"dirichlet": DIRICHLET, "zero_flux": ZERO_FLUX}
    kinds = {"cooperative": COOPERATIVE, "local": LOCAL, "gradient": GRADIENT}
    for name, value, allowed in (
        ("inner", inner, codes),
        ("outer", outer, codes),
        ("rheology", rheology, kinds),
        ("exponent", exponent, {"fixed": 0, "free": 1}),
    ):
        if value not in allowed:
            raise ValueError(f"{name}: expected one of {sorted(allowed)}, got {value!r}")
    if not (0.0 < R_i < R_o) or d <= 0 or rho <= 0 or int(n) < 8:
        raise ValueError(f"need 0 < R_i < R_o, d > 0, rho > 0, n >= 8; got {R_i, R_o, d, rho, n}")
    kind = FREE_EXPONENT if (rheology, exponent) == ("cooperative", "free") else kinds[rheology]
    return np.array([R_i, R_o, d, rho, int(n), codes[inner], codes[outer], kind], dtype=float)

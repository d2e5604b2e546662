"""The likelihood's forward model as one fused numba kernel, with its exact Jacobian.

For every dataset of a fit, :func:`log_speed_batch` returns ``log v`` at the measured
rings and its derivatives with respect to the nine flow parameters
``(P, S0, tau0, r0, mu_s, A, b, g_i, g_o)`` (:data:`PARAMS`). It is the same
discretisation as :mod:`bayes_rheo.forward.physics` on the uniform grid the model uses
(:meth:`bayes_rheo.forward.physics.Grid.default`), computed in one pass per dataset:

1. the stress ratio at the nodes and at the Gauss points of the source integral, with
   its partial derivatives (and its radial slope, because the yielded part of a cell
   ends where ``mu`` crosses ``mu_s``, which moves with the parameters);
2. the exponentially fitted Numerov coefficients, the source loads and the wall rows,
   each with its derivatives by the chain rule written out by hand;
3. one Thomas factorisation of the tridiagonal matrix, reused for the solution ``u``
   and for the nine sensitivity systems ``A du = d(rhs) - dA u``;
4. the shear rate, the fourth-order angular-velocity quadrature (with the same clip to
   the bracket of each cell's end values) and the cubic Hermite interpolation of
   ``log(v / (R_o - r))`` (of ``v`` in the cells next to the outer wall), again with
   their derivatives.

Forward-mode sensitivities fit here: nine parameters against tens of rings, every
derivative comes from the one factorisation, and the Jacobian is what the PyTensor Op
(:mod:`bayes_rheo.inference.ops`) hands back to the gradient, so the compiled model holds one
kernel call instead of a copy of the forward graph per dataset.

The numpy/PyTensor forward model stays the reference: ``tests/test_kernel.py``
checks this kernel's values and Jacobian against it and against finite differences.

A failed solve (a vanishing or non-finite pivot, a non-finite parameter) gives NaN for
every ring of that dataset, which the model turns into a rejected point.

This module needs numpy and numba only (and :mod:`.params` for the parameters' names).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from bayes_rheo.forward.params import FLOW_PARAMS

#: Flow parameters, in the order of the columns of the parameter matrix and Jacobian.
PARAMS = FLOW_PARAMS
NPAR = len(PARAMS)
_P, _S0, _TAU0, _R0, _MUS, _A, _B, _GI, _GO = range(NPAR)

#: Columns of the per-dataset layout matrix (see :func:`layout`).
LAYOUT = ("R_i", "R_o", "d", "rho", "n", "inner", "outer", "rheology")
#: Boundary and rheology codes in the layout matrix.
DIRICHLET, ZERO_FLUX = 0, 1
COOPERATIVE, LOCAL = 0, 1

# The constants of bayes_rheo.forward.physics (repeated as literals for numba; a test checks
# that they agree).
_Z_MAX = 9.0e4
_Z_SERIES = 1.0e-2
_WALL_CELLS = 4
_GT0 = 0.5 - 0.5 / math.sqrt(3.0)
_GT1 = 0.5 + 0.5 / math.sqrt(3.0)
_TINY = 1e-300
_LOG_TINY = math.log(_TINY)

# Rows of the kernel's workspaces, one per array a stage fills: W1 holds vectors over
# the grid's nodes (or the nine parameters), W2 their derivatives (node x parameter).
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


def _source_version() -> int:
    """Integer hash of this file: part of the PyTensor numba cache key of the Op."""
    from hashlib import sha256
    from pathlib import Path

    try:
        return int(sha256(Path(__file__).read_bytes()).hexdigest()[:12], 16)
    except OSError:
        return 1


KERNEL_VERSION = _source_version()


@numba.njit(inline="always")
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
    """``(psi, sigma, dpsi/dz, dsigma/dz)`` of the fitted Numerov weights at ``z``."""
    if z < _Z_SERIES:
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
    for i in range(logv.shape[0]):
        logv[i] = np.nan
        for j in range(NPAR):
            jac[i, j] = np.nan


@_jit
def _dataset(p, R_i, R_o, d, rho, n, inner, outer, local, r_eval, logv, jac, W1, W2):
    """Fill ``logv`` (m,) and ``jac`` (m, NPAR) for one dataset (see module docstring).

    Derivative arrays are (node, parameter), and every loop over parameters is
    branch-free arithmetic with per-node coefficients (so it vectorises); the few
    parameters that enter a stage directly are added after its loop.
    """
    P, S0, tau0, r0, mu_s, A, b, g_i, g_o = (p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8])
    m = r_eval.shape[0]
    for j in range(NPAR):
        if not math.isfinite(p[j]):
            _fail(logv, jac)
            return
    if P <= 0.0 or r0 <= 0.0 or b <= 0.0 or (local == COOPERATIVE and A <= 0.0):
        _fail(logv, jac)
        return
    N1 = n + 1
    L = R_o - R_i
    h = 1.0 / n
    T = d / math.sqrt(P / rho)
    dlogT_P = -0.5 / P  # d log T / dP
    iP = 1.0 / P

    # ---- stress ratio at the nodes and its partials (only P, S0, tau0, r0) ----
    r = W1[W1_R, :N1]
    mu = W1[W1_MU, :N1]
    dmu = W2[W2_DMU, :N1]
    dmu[:] = 0.0
    for k in range(N1):
        r[k] = R_i + L * (k * h)
    r[n] = R_o
    decay = math.exp(-L * h / r0)  # exp(-(r - R_i) / r0) on the uniform grid: a power
    e = 1.0
    for k in range(N1):
        if k > 0:
            e *= decay
        mu[k], _, dmu[k, _P], dmu[k, _S0], dmu[k, _TAU0], dmu[k, _R0] = _stress_ratio(
            r[k], e, R_i, S0, tau0, r0, iP
        )

    g = W1[W1_G, :N1]
    dg = W2[W2_DG, :N1]
    dg[:] = 0.0
    if local == LOCAL:
        # g = g_loc = (mu - mu_s)^+ / (b mu T)
        for k in range(N1):
            excess = mu[k] - mu_s
            if excess > 0.0:
                iden = 1.0 / (b * mu[k] * T)
                g[k] = excess * iden
                c = iden - g[k] / mu[k]
                for j in range(NPAR):
                    dg[k, j] = c * dmu[k, j]
                dg[k, _MUS] -= iden
                dg[k, _B] -= g[k] / b
                dg[k, _P] -= g[k] * dlogT_P
            else:
                g[k] = 0.0
    else:
        if not _cooperative(
            P, S0, tau0, r0, mu_s, A, b, g_i, g_o, R_i, L, d, T, dlogT_P, n, inner, outer,
            r, mu, dmu, g, dg, W1, W2,
        ):  # fmt: skip
            _fail(logv, jac)
            return

    # ---- shear rate and angular velocity (fourth-order cumulative Newton-Cotes) ----
    gd = W1[W1_GD, :N1]
    dgd = W2[W2_DGD, :N1]
    F = W1[W1_F, :N1]
    dF = W2[W2_DF, :N1]
    for k in range(N1):
        gd[k] = mu[k] * g[k]
        fk = 2.0 * (L / r[k]) * h
        F[k] = 2.0 * gd[k] * (L / r[k]) * h
        gk, mk = g[k], mu[k]
        for j in range(NPAR):
            dgd[k, j] = dmu[k, j] * gk + mk * dg[k, j]
            dF[k, j] = fk * dgd[k, j]
    omega = W1[W1_OMEGA, :N1]
    omega[:] = 0.0
    domega = W2[W2_DOMEGA, :N1]
    domega[:] = 0.0
    w = W1[W1_W, :4]
    for k in range(n - 1, -1, -1):
        if k == 0:
            base = 0
            w[0], w[1], w[2], w[3] = 9.0, 19.0, -5.0, 1.0
        elif k == n - 1:
            base = n - 3
            w[0], w[1], w[2], w[3] = 1.0, -5.0, 19.0, 9.0
        else:
            base = k - 1
            w[0], w[1], w[2], w[3] = -1.0, 13.0, 13.0, -1.0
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

    # ---- speeds and exact slopes at the nodes, Hermite interpolation to the rings ----
    v = W1[W1_V, :N1]
    dv = W2[W2_DV, :N1]
    sl = W1[W1_SL, :N1]  # dv/dr = v/r - 2 gammadot
    dsl = W2[W2_DSL, :N1]
    for k in range(N1):
        rk = r[k]
        v[k] = rk * omega[k]
        sl[k] = v[k] / rk - 2.0 * gd[k]
        for j in range(NPAR):
            dv[k, j] = rk * domega[k, j]
            dsl[k, j] = domega[k, j] - 2.0 * dgd[k, j]  # d(v/r) = d omega
    for i in range(m):
        ri = r_eval[i]
        k = int(math.floor((ri - R_i) / L * n))
        k = min(max(k, 0), n - 1)
        k1 = k + 1
        x0 = r[k]
        dx = r[k1] - x0
        t = (ri - x0) / dx
        h00 = (1.0 + 2.0 * t) * (1.0 - t) ** 2
        h10 = t * (1.0 - t) ** 2 * dx
        h01 = t * t * (3.0 - 2.0 * t)
        h11 = t * t * (t - 1.0) * dx
        if k >= n - _WALL_CELLS or v[k] <= 0.0 or v[k1] <= 0.0:
            vi = h00 * v[k] + h10 * sl[k] + h01 * v[k1] + h11 * sl[k1]
            if vi > _TINY:
                logv[i] = math.log(vi)
                ivi = 1.0 / vi
                for j in range(NPAR):
                    jac[i, j] = (
                        h00 * dv[k, j] + h10 * dsl[k, j] + h01 * dv[k1, j] + h11 * dsl[k1, j]
                    ) * ivi
            else:
                logv[i] = math.log(_TINY)
                for j in range(NPAR):
                    jac[i, j] = 0.0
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
            else:
                logv[i] = math.log(_TINY)
                for j in range(NPAR):
                    jac[i, j] = 0.0


@_jit
def _cooperative(
    P, S0, tau0, r0, mu_s, A, b, g_i, g_o, R_i, L, d, T, dlogT_P, n, inner, outer,
    r, mu, dmu, g, dg, W1, W2,
):  # fmt: skip
    """Fluidity ``g`` and ``dg`` of the cooperative model; False if the solve fails."""
    N1 = n + 1
    h = 1.0 / n
    h2 = h * h
    L2 = L * L
    Ad2 = (A * d) ** 2
    iP = 1.0 / P

    # node coefficients z = h^2 (L^2 |mu - mu_s| / (A d)^2 - L^2 / (4 r^2)), clipped
    z = W1[W1_Z, :N1]
    dz = W2[W2_DZ, :N1]
    dz[:] = 0.0
    psi = W1[W1_PSI, :N1]
    sig = W1[W1_SIG, :N1]
    dpsi = W1[W1_DPSI, :N1]  # d psi / dz
    dsig = W1[W1_DSIG, :N1]
    c = h2 * L2 / Ad2
    for k in range(N1):
        delta = mu[k] - mu_s
        zk = c * abs(delta) - h2 * L2 / (4.0 * r[k] * r[k])
        if zk > _Z_MAX:
            zk = _Z_MAX  # derivative zero, as for the reference's minimum
        else:
            cs = c if delta > 0.0 else (-c if delta < 0.0 else 0.0)
            for j in range(NPAR):
                dz[k, j] = cs * dmu[k, j]
            dz[k, _MUS] -= cs
            dz[k, _A] -= 2.0 * c * abs(delta) / A
        z[k] = zk
        psi[k], sig[k], dpsi[k], dsig[k] = _fitted(zk)

    # source loads over each cell's yielded part (two-point Gauss-Legendre)
    ml = W1[W1_ML, :n]
    ml[:] = 0.0
    mr = W1[W1_MR, :n]
    mr[:] = 0.0
    dml = W2[W2_DML, :n]
    dml[:] = 0.0
    dmr = W2[W2_DMR, :n]
    dmr[:] = 0.0
    dtlo = W1[W1_DTLO, :NPAR]
    dwid = W1[W1_DWID, :NPAR]
    dmt = W1[W1_DMT, :NPAR]
    iAd2bT = 1.0 / (Ad2 * b * T)
    for k in range(n):
        a = mu[k] - mu_s
        cc = mu[k + 1] - mu_s
        down = a > 0.0 and cc <= 0.0
        up = a <= 0.0 and cc > 0.0
        if not (down or up or (a > 0.0 and cc > 0.0)):
            continue
        t_lo = 0.0
        t_hi = 1.0
        for j in range(NPAR):
            dtlo[j] = 0.0
            dwid[j] = 0.0
        if down or up:
            ac = a - cc
            ts = a / ac
            iac2 = 1.0 / (ac * ac)
            sgn = -1.0 if up else 1.0
            for j in range(NPAR):
                dwid[j] = sgn * (a * dmu[k + 1, j] - cc * dmu[k, j]) * iac2
            dwid[_MUS] += sgn * (cc - a) * iac2
            if up:
                t_lo = ts
                for j in range(NPAR):
                    dtlo[j] = -dwid[j]
            else:
                t_hi = ts
        width = t_hi - t_lo
        left = 0.0
        right = 0.0
        for qd in range(2):
            tq = _GT0 if qd == 0 else _GT1
            t = t_lo + width * tq
            x = R_i + L * (k * h + h * t)
            e = math.exp(-(x - R_i) / r0)
            mq, mq_x, d_P, d_S0, d_tau0, d_r0 = _stress_ratio(x, e, R_i, S0, tau0, r0, iP)
            for j in range(NPAR):
                dmt[j] = mq_x * L * h * (dtlo[j] + dwid[j] * tq)
            dmt[_P] += d_P
            dmt[_S0] += d_S0
            dmt[_TAU0] += d_tau0
            dmt[_R0] += d_r0
            excess = max(mq - mu_s, 0.0)
            F = excess * excess
            sq = math.sqrt(x / L)
            imq = 1.0 / mq if excess > 0.0 else 0.0  # S = 0 unyielded, mu = 0 included
            S = L2 * sq * F * iAd2bT * imq
            # dS = S (dsq / sq + dF / F - d mu / mu - d log(A^2 b T)), written without 1/F
            cx = 0.5 * S / x * L * h  # d S / d t through sqrt(x)
            cF = L2 * sq * 2.0 * excess * iAd2bT * imq
            cm = S * imq
            wl = 0.5 * width * (1.0 - t)
            wr = 0.5 * width * t
            for j in range(NPAR):
                dt = dtlo[j] + dwid[j] * tq
                dSj = cx * dt + (cF - cm) * dmt[j]
                dml[k, j] += 0.5 * (dwid[j] * (1.0 - t) - width * dt) * S + wl * dSj
                dmr[k, j] += 0.5 * (dwid[j] * t + width * dt) * S + wr * dSj
            # parameters entering S directly: mu_s (through F), A, b, T(P)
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
            left += wl * S
            right += wr * S
        ml[k] = h2 * left
        mr[k] = h2 * right
        for j in range(NPAR):
            dml[k, j] *= h2
            dmr[k, j] *= h2

    # tridiagonal system; one Thomas factorisation for u and the nine sensitivities
    lo = W1[W1_LO, :N1]
    lo[:] = 0.0
    di = W1[W1_DI, :N1]
    upr = W1[W1_UPR, :N1]
    upr[:] = 0.0
    rhs = W1[W1_RHS, :N1]
    wgt = W1[W1_WGT, :N1]
    for k in range(N1):
        wgt[k] = 1.0 / (12.0 + z[k])
    # per-row coefficients of the derivatives: d diag = -cdiag dz, d rhs = -crhs dz - coef dM
    cdiag = W1[W1_CDIAG, :N1]
    cdiag[:] = 0.0
    crhs = W1[W1_CRHS, :N1]
    crhs[:] = 0.0
    coef = W1[W1_COEF, :N1]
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
    sqrtP0 = math.sqrt(r[0] / L)
    sqrtPn = math.sqrt(r[n] / L)
    zf_in = inner == ZERO_FLUX
    zf_out = outer == ZERO_FLUX
    if zf_in:
        c0 = L / (2.0 * r[0])
        w0 = 1.0 / (6.0 + z[0])
        w1 = 1.0 / (6.0 + z[1])
        br0 = 1.0 + 0.5 * psi[0] * z[0] + c0 * h * sig[0]
        di[0] = -6.0 * w0 * br0
        upr[0] = 6.0 * w1
        rhs[0] = -6.0 * w0 * psi[0] * ml[0]
    else:
        di[0] = 1.0
        rhs[0] = sqrtP0 * g_i
    if zf_out:
        cn = L / (2.0 * r[n])
        wn = 1.0 / (6.0 + z[n])
        wm = 1.0 / (6.0 + z[n - 1])
        brn = 1.0 + 0.5 * psi[n] * z[n] - cn * h * sig[n]
        di[n] = -6.0 * wn * brn
        lo[n] = 6.0 * wm
        rhs[n] = -6.0 * wn * psi[n] * mr[n - 1]
    else:
        di[n] = 1.0
        rhs[n] = sqrtPn * g_o

    cp = W1[W1_CP, :N1]
    ipiv = W1[W1_IPIV, :N1]
    u = W1[W1_U, :N1]
    prev_c = 0.0
    prev_u = 0.0
    for i in range(N1):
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
    for i in range(N1):
        if not math.isfinite(u[i]):
            return False

    # sensitivity right-hand sides: d rhs - dA u (interior rows, then the walls)
    res = W2[W2_RES, :N1]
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
    if zf_in:
        for j in range(NPAR):
            dw0 = -w0 * w0 * dz[0, j]
            dbr = (0.5 * (dpsi[0] * z[0] + psi[0]) + c0 * h * dsig[0]) * dz[0, j]
            ddi = -6.0 * (dw0 * br0 + w0 * dbr)
            dup = -6.0 * w1 * w1 * dz[1, j]
            drhs = -6.0 * (
                dw0 * psi[0] * ml[0] + w0 * dpsi[0] * dz[0, j] * ml[0] + w0 * psi[0] * dml[0, j]
            )
            res[0, j] = drhs - ddi * u[0] - dup * u[1]
    else:
        res[0, _GI] = sqrtP0
    if zf_out:
        for j in range(NPAR):
            dwn = -wn * wn * dz[n, j]
            dbr = (0.5 * (dpsi[n] * z[n] + psi[n]) - cn * h * dsig[n]) * dz[n, j]
            ddi = -6.0 * (dwn * brn + wn * dbr)
            dlo = -6.0 * wm * wm * dz[n - 1, j]
            drhs = -6.0 * (
                dwn * psi[n] * mr[n - 1]
                + wn * dpsi[n] * dz[n, j] * mr[n - 1]
                + wn * psi[n] * dmr[n - 1, j]
            )
            res[n, j] = drhs - ddi * u[n] - dlo * u[n - 1]
    else:
        res[n, _GO] = sqrtPn
    # forward and back substitution with the stored factorisation, nine columns at once
    for j in range(NPAR):
        res[0, j] *= ipiv[0]
    for i in range(1, N1):
        li, pi = lo[i], ipiv[i]
        for j in range(NPAR):
            res[i, j] = (res[i, j] - li * res[i - 1, j]) * pi
    for i in range(n - 1, -1, -1):
        ci = cp[i]
        for j in range(NPAR):
            res[i, j] -= ci * res[i + 1, j]
    for k in range(N1):
        isp = 1.0 / math.sqrt(r[k] / L)
        g[k] = u[k] * isp
        for j in range(NPAR):
            dg[k, j] = res[k, j] * isp
    return True


@_jit
def log_speed_batch(params, layout, offsets, r_eval):
    """``log v`` at every ring of every dataset, and its Jacobian.

    Parameters
    ----------
    params : ndarray, shape (D, 9)
        Flow parameters per dataset, columns :data:`PARAMS` [Pa, Pa, Pa, m, -, -, -,
        1/s, 1/s].
    layout : ndarray, shape (D, 8)
        Per dataset ``R_i, R_o`` [m], ``d`` [m], ``rho`` [kg/m^3], the number of grid
        intervals, the inner and outer boundary codes and the rheology code
        (:data:`LAYOUT`; see :func:`layout`).
    offsets : ndarray of int64, shape (D + 1,)
        Dataset ``k``'s rings are ``r_eval[offsets[k]:offsets[k + 1]]``.
    r_eval : ndarray, shape (M,)
        Ring radii [m], inside ``[R_i, R_o)`` of their dataset.

    Returns
    -------
    logv : ndarray, shape (M,)
        ``log v`` [log m/s]; NaN for every ring of a dataset whose solve failed.
    jac : ndarray, shape (M, 9)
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
        Grid intervals (uniform grid, as :meth:`bayes_rheo.forward.physics.Grid.default`).
    inner, outer : {"dirichlet", "zero_flux"}
        Boundary modes.
    rheology : {"cooperative", "local"}
        Rheology.

    Returns
    -------
    ndarray, shape (8,)
    """
    codes = {"dirichlet": DIRICHLET, "zero_flux": ZERO_FLUX}
    kinds = {"cooperative": COOPERATIVE, "local": LOCAL}
    for name, value, allowed in (
        ("inner", inner, codes),
        ("outer", outer, codes),
        ("rheology", rheology, kinds),
    ):
        if value not in allowed:
            raise ValueError(f"{name}: expected one of {sorted(allowed)}, got {value!r}")
    if not (0.0 < R_i < R_o) or d <= 0 or rho <= 0 or int(n) < 8:
        raise ValueError(f"need 0 < R_i < R_o, d > 0, rho > 0, n >= 8; got {R_i, R_o, d, rho, n}")
    return np.array(
        [R_i, R_o, d, rho, int(n), codes[inner], codes[outer], kinds[rheology]], dtype=float
    )

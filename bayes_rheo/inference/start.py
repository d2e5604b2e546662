"""Where the chains start: the posterior mode, its Hessian, and draws of the Laplace fit there.

The mode is found with the compiled log density and gradient nutpie samples with
(L-BFGS, then Newton steps with a finite-difference Hessian); each chain starts at a draw
of the Gaussian approximation there, so the chains start apart and at the curvature the
posterior has.
"""

from __future__ import annotations

import ctypes
import time

import numpy as np
from scipy.optimize import minimize


def optimise_start(compiled, maxiter: int = 5000) -> tuple[np.ndarray, dict]:
    """Find the posterior mode (unconstrained space) from the data-based start.

    The data-based start (:func:`bayes_rheo.inference.model.initial_values`) leaves ``A``,
    ``b`` and the per-dataset nuisance parameters at their prior medians, where the
    log-likelihood of eight datasets is ~-1.5e5. L-BFGS climbs from there with the
    compiled log density and gradient; the posterior is badly conditioned (the
    curvature at the mode spans six decades on the bundled data), so L-BFGS alone
    stops short (after 500 iterations, 25 log units below the mode with gradients of
    ~90), and a few Newton steps with the finite-difference Hessian
    (:func:`hessian`, trust region) finish it to a gradient of ~1e-8.

    Parameters
    ----------
    compiled : nutpie compiled model
        From ``nutpie.compile_pymc_model`` (no jitter).
    maxiter : int
        L-BFGS iterations at most.

    Returns
    -------
    x : ndarray
        The mode, or the best point found.
    info : dict
        ``logp`` (at ``x``), ``grad_max`` (largest gradient component there),
        ``message``, ``time_s``, ``hessian`` (of the log density at ``x``).
    """
    t = time.perf_counter()
    x0 = np.asarray(compiled.initial_point_func(0), dtype=float)
    logp_and_grad = _native_logp(compiled)

    def objective(x):
        logp, grad = logp_and_grad(x)
        if not np.isfinite(logp):  # a failed forward solve: far worse than anywhere else
            return 1e30, np.zeros_like(x)
        return -logp, -grad

    res = minimize(
        objective,
        x0,
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": maxiter, "maxfun": 2 * maxiter},
    )
    x = res.x if res.fun < objective(x0)[0] else x0
    message = f"L-BFGS: {res.message} ({res.nit} iterations)"
    polish = minimize(
        objective,
        x,
        jac=True,
        hess=lambda y: -hessian(logp_and_grad, y),
        method="trust-exact",
        options={"maxiter": 50, "gtol": 1e-6},
    )
    if polish.fun <= objective(x)[0]:
        x = polish.x
        message += f"; Newton: {polish.message} ({polish.nit} iterations)"
    logp, grad = logp_and_grad(x)
    info = {
        "logp": float(logp),
        "grad_max": float(np.max(np.abs(grad))),
        "message": message,
        "time_s": time.perf_counter() - t,
        "hessian": hessian(logp_and_grad, x),
    }
    return x, info


def hessian(logp_and_grad, x: np.ndarray, step: float = 1e-5) -> np.ndarray:
    """Symmetrised central-difference Hessian of the log density from its gradient.

    ``2 n`` gradient calls (0.05 s for the eight bundled datasets, n = 101). An entry a
    step reaches a rejected point in (a non-finite gradient) is set to 0, silently.
    """
    n = x.size
    H = np.empty((n, n))
    with np.errstate(invalid="ignore", over="ignore"):
        for i in range(n):
            e = np.zeros(n)
            e[i] = step
            H[:, i] = (logp_and_grad(x + e)[1] - logp_and_grad(x - e)[1]) / (2 * step)
        H = 0.5 * (H + H.T)
    return np.where(np.isfinite(H), H, 0.0)


def _native_logp(compiled):
    """Log density and gradient through nutpie's compiled C function.

    ``compiled.logp_func`` would work too, but from Python it is a second numba
    compilation of the whole log density (44 s for one dataset, 265 s for eight
    when not in numba's disk cache);
    the C function nutpie samples with is already compiled.
    """
    double_p = ctypes.POINTER(ctypes.c_double)
    c_logp = compiled.compiled_logp_func.ctypes
    user_data = compiled.user_data.ctypes.data

    def logp_and_grad(x):
        x = np.ascontiguousarray(x, dtype=float)
        grad = np.empty_like(x)
        logp = np.empty(())
        code = c_logp(
            x.size, x.ctypes.data_as(double_p), grad.ctypes.data_as(double_p),
            logp.ctypes.data_as(double_p), user_data,
        )  # fmt: skip
        if code not in (0, 3, 4):  # 3, 4: non-finite gradient or density
            raise RuntimeError(f"log density failed (nutpie error code {code})")
        return float(logp), grad

    return logp_and_grad


def laplace_starts(x_map: np.ndarray, H: np.ndarray, *, floor: float = 1.0):
    """Chain starts drawn from the Laplace approximation at the posterior mode.

    Every chain starting at the mode itself would begin where the gradient vanishes,
    and nutpie (nuts-rs) sets its first mass matrix from the gradient at the start
    (variance ~ 1/|gradient|): coordinates with a near-zero gradient begin with a huge
    variance, and the early warm-up trees saturate until the adaptation recovers. A
    draw from ``N(x_map, (-H)^-1)`` has a gradient of the size the posterior's
    curvature sets in every direction, and the chains start apart, so R-hat can see a
    chain that has not left its start. Eigenvalues of ``-H`` below ``floor`` (a
    direction that is not concave, e.g. at a point that is not the mode) are raised
    to it: no start is thrown further than ``1 / sqrt(floor)`` in unconstrained units,
    a prior standard deviation of the standardised coordinates.

    Parameters
    ----------
    x_map : ndarray
        The mode (unconstrained space), from :func:`optimise_start`.
    H : ndarray
        Hessian of the log density there.
    floor : float
        Least curvature kept.

    Returns
    -------
    start : callable
        ``start(seed) -> ndarray``, a Laplace draw for each chain's seed.
    info : dict
        ``precision_eigenvalues`` (min, max) and ``raised`` (how many were raised).
    """
    lam, vec = np.linalg.eigh(-H)
    scale = vec / np.sqrt(np.maximum(lam, floor))
    n = x_map.size

    def start(seed) -> np.ndarray:
        rng = np.random.default_rng(seed)
        return x_map + scale @ rng.standard_normal(n)

    info = {
        "precision_eigenvalues": (float(lam.min()), float(lam.max())),
        "raised": int(np.sum(lam < floor)),
    }
    return start, info

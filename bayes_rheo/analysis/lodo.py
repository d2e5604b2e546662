"""Exact leave-one-dataset-out (LODO) cross-validation: the estimator and its rows.

PSIS-LOO over whole datasets (:func:`bayes_rheo.analysis.loo.dataset_log_likelihood`)
reweights the full posterior by ``1 / p(y_h | theta, eta_h)``, where ``eta_h`` are the
held-out dataset's own nuisance parameters (pressure, wall stress ratio or inertial
number, basal friction tau0 and r0, wall fluidities, tracking floor, extra scatter,
packing profile, a wall's regime offset). Those are pinned by the dataset itself and
revert to their priors when it is left out, so the weights are heavy-tailed and Pareto
k exceeds 0.7 for every bundled dataset. The exact alternative refits without the
dataset and predicts it:

``elpd_h = log p(y_h | y_-h) = log E_{theta ~ p(theta | y_-h)} [ p(y_h | theta) ]``,
``p(y_h | theta) = integral p(y_h | theta, eta) p(eta | theta) d eta``.

``theta`` are the particle-level parameters of the held-out dataset's type (mu_s, A, b
and nu where free). Where that type has other datasets in the training data, its
draws are the refit's posterior; where the held-out dataset is the only one of its
type, they come from the population: a hierarchical fit's intercept and the shape and
material effects of the levels the training data have, a fresh effect from its group
scale for a level they lack (:func:`bayes_rheo.analysis.new_types.predict_new_type`);
without a hierarchy (mu_s, A, b each unpooled) nothing in the training data bears on a
new type, and its parameters are drawn from their prior.

The nuisance integral. The prior of ``eta`` is what a new dataset's nuisances are, and
integrating them over it is the honest predictive; plain Monte Carlo from that prior is
not feasible: 40 rings with 5% noise and a torque at 5% give a likelihood that
occupies a tiny part of a ~10-dimensional prior, so prior draws almost never land in it
(the estimate is the largest of a few weights, and its error is not measurable). It is
therefore done by importance sampling with a proposal fitted to the integrand itself,
per draw of ``theta`` (:func:`laplace_importance`): the mode of ``log p(y_h, eta |
theta)`` in the model's unconstrained coordinates (Jacobians included, so the integral
is over those coordinates exactly), the principal directions of its Hessian there, and
along each of them a split Student-t whose two sides are as wide as the integrand is
(Geweke 1989: the wall fluidities have a cliff on one side and a plateau down to their
prior on the other, which a Gaussian of the Laplace curvature misses on both counts);
the weights ``p(y_h, eta_m | theta) / q(eta_m)`` average to an unbiased estimate of
``p(y_h | theta)`` for any proposal that covers the integrand. On a bundled dataset
(acrylic-circle-10kPa, 10 nuisances) 200 draws give an effective 17-75 of them and a
Monte Carlo error of 0.1-0.2 in ``log p(y_h | theta)``, against 5-35 for a Student-t
of the Laplace covariance; the Laplace approximation alone is off by 0.2-0.4.
The outer average over ``S`` draws of ``theta`` is a log-mean-exp
(:func:`log_mean_exp`); its Monte Carlo standard error is the delta method's over the
``S`` per-draw estimates, which carries the inner sampling's error too (each per-draw
estimate is unbiased, its variance adds to that of the outer average). Both levels'
effective sample sizes are reported: a held-out dataset whose estimate rests on a few
draws says so in its ESS and its error.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.optimize import minimize
from scipy.special import gammaln

#: Degrees of freedom of the Student-t proposal of :func:`laplace_importance`.
PROPOSAL_DF = 10.0
#: Steps (in Laplace standard deviations) at which the split proposal's scales are read.
SPLIT_STEPS = (0.5, 1.0, 1.5, 2.0, 3.0)
#: Largest scale of the split proposal, in Laplace standard deviations.
SPLIT_MAX = 10.0
#: Least curvature of the proposal (a flat direction gets at most unit scale, a prior
#: standard deviation of the standardised coordinates).
CURVATURE_FLOOR = 0.1
#: Outer effective sample size below which a held-out dataset's estimate is flagged.
MIN_ESS = 20.0


def log_mean_exp(values) -> tuple[float, float, float]:
    """``log mean exp(values)``, its Monte Carlo standard error and effective sample size.

    Parameters
    ----------
    values : array_like
        Log values of independent (or thinned) unbiased estimates, one per draw.

    Returns
    -------
    estimate, mcse, ess : float
        The estimate; its standard error by the delta method, ``sd(w) / (mean(w)
        sqrt(S))`` with ``w = exp(values - max)``; and ``(sum w)^2 / sum w^2``, the
        number of draws the estimate effectively rests on. A non-finite value counts
        as a zero estimate (a failed solve); all of them give ``-inf`` with infinite se.
    """
    x = np.asarray(values, dtype=float).ravel()
    x = np.where(np.isnan(x), -np.inf, x)
    if x.size == 0 or not np.isfinite(x).any():
        return -np.inf, np.inf, 0.0
    w = np.exp(x - x.max())
    mean = w.mean()
    mcse = float(w.std(ddof=1) / (mean * np.sqrt(w.size))) if w.size > 1 else np.inf
    return float(np.log(mean) + x.max()), mcse, float(w.sum() ** 2 / np.sum(w * w))


def laplace_importance(
    logp_grad: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    hessian: Callable[[Callable, np.ndarray], np.ndarray],
    *,
    draws: int,
    rng: np.random.Generator,
    df: float = PROPOSAL_DF,
) -> dict:
    """``log integral exp(logp(x)) dx`` by importance sampling about the integrand's mode.

    Parameters
    ----------
    logp_grad : callable
        ``x -> (logp, gradient)``, an unnormalised log density (e.g. ``log p(y, eta |
        theta)`` in unconstrained coordinates).
    x0 : ndarray
        Where the mode search starts.
    hessian : callable
        ``hessian(logp_grad, x) -> ndarray``, the Hessian of ``logp`` at ``x``
        (:func:`bayes_rheo.inference.start.hessian`).
    draws : int
        Importance draws.
    rng : numpy.random.Generator
        Random numbers.
    df : float
        Degrees of freedom of the Student-t proposal (heavier tails than the
        integrand's Gaussian approximation, so the weights stay bounded).

    Returns
    -------
    dict
        ``log_p`` (the log integral's estimate, unbiased on the natural scale),
        ``mcse`` (its standard error), ``ess`` (effective importance draws), ``mode``
        (for a warm start of the next search), ``laplace`` (the Laplace approximation
        of the log integral alone).
    """

    def objective(x):
        logp, grad = logp_grad(x)
        if not np.isfinite(logp):
            return 1e30, np.zeros_like(x)
        return -logp, -np.asarray(grad, dtype=float)

    x0 = np.asarray(x0, dtype=float)
    res = minimize(objective, x0, jac=True, method="L-BFGS-B", options={"maxiter": 2000})
    mode = res.x if res.fun <= objective(x0)[0] else x0
    # L-BFGS stops short on badly conditioned integrands: Newton steps finish the search
    polish = minimize(
        objective, mode, jac=True, hess=lambda y: -hessian(logp_grad, y), method="trust-exact",
        options={"maxiter": 20, "gtol": 1e-6},
    )  # fmt: skip
    if polish.fun <= objective(mode)[0]:
        mode = polish.x
    top = -objective(mode)[0]
    lam, vec = np.linalg.eigh(-hessian(logp_grad, mode))
    lam = np.maximum(np.where(np.isfinite(lam), lam, CURVATURE_FLOOR), CURVATURE_FLOOR)
    n = mode.size
    laplace = top + 0.5 * n * np.log(2 * np.pi) - 0.5 * np.sum(np.log(lam))
    left, right = _split_scales(logp_grad, mode, top, vec, 1.0 / np.sqrt(lam))
    log_w = _split_t_weights(logp_grad, mode, vec, left, right, draws, rng, df)
    estimate, mcse, ess = log_mean_exp(log_w)
    return {"log_p": estimate, "mcse": mcse, "ess": ess, "mode": mode, "laplace": float(laplace)}


def heldout_term(log_p: np.ndarray, inner_ess: np.ndarray | None = None) -> dict:
    """Return a held-out dataset's exact elpd from per-draw ``log p(y_h | theta_s)`` estimates.

    Returns
    -------
    dict
        ``elpd``, ``mcse``, ``ess`` (outer, :func:`log_mean_exp`), ``draws`` and, with
        ``inner_ess``, ``inner_ess_min`` (the fewest effective importance draws of any
        draw of theta).
    """
    elpd, mcse, ess = log_mean_exp(log_p)
    out = {"elpd": elpd, "mcse": mcse, "ess": ess, "draws": int(np.size(log_p))}
    if inner_ess is not None:
        out["inner_ess_min"] = float(np.min(inner_ess))
    return out


def _split_scales(logp_grad, mode, top, vec, sd, steps=SPLIT_STEPS):
    """Scales of the split proposal along each principal direction, on each side.

    Geweke's (1989) rule: along direction ``v_i`` at ``delta = k sd_i`` (``k`` in
    ``steps``), the scale a Gaussian would need to fall by ``top - logp(mode + delta
    v_i)``; the largest over ``k``. A cliff gives a short side, a plateau a long one, so
    the proposal covers where the integrand is and not much more.
    """
    n = mode.size
    scales = np.empty((2, n))
    for side, sign in enumerate((-1.0, 1.0)):
        for i in range(n):
            best = 0.0
            for k in steps:
                delta = k * sd[i]
                drop = top - logp_grad(mode + sign * delta * vec[:, i])[0]
                drop = drop if np.isfinite(drop) else np.inf
                best = max(best, delta / np.sqrt(2.0 * max(drop, 1e-12)))
            scales[side, i] = min(max(best, 1e-3 * sd[i]), SPLIT_MAX * sd[i])
    return scales[0], scales[1]


def _split_t_weights(logp_grad, mode, vec, left, right, draws, rng, df):
    """Log importance weights of draws of the split Student-t about ``mode``.

    ``x = mode + V (s(t) * t)``, ``t`` a unit Student-t vector and ``s_i`` the left or
    right scale by the sign of ``t_i``: a bijection, linear on each orthant, so the
    density is that of ``t`` over ``prod_i s_i(t_i)``, normalised.
    """
    n = mode.size
    z = rng.standard_normal((draws, n))
    t = z / np.sqrt(rng.chisquare(df, size=(draws, 1)) / df)
    s = np.where(t < 0, left, right)
    log_q = (
        gammaln((df + n) / 2)
        - gammaln(df / 2)
        - 0.5 * n * np.log(df * np.pi)
        - 0.5 * (df + n) * np.log1p(np.sum(t * t, axis=1) / df)
        - np.sum(np.log(s), axis=1)
    )
    xs = mode + (s * t) @ vec.T
    log_p = np.array([logp_grad(x)[0] for x in xs])
    return np.where(np.isfinite(log_p), log_p, -np.inf) - log_q

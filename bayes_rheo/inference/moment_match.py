"""Leave-one-ring-out PSIS-LOO with moment matching where Pareto k is high.

A ring whose removal moves the posterior more than importance sampling can follow has
a Pareto k above ArviZ's threshold (``good_k``: 0.7 from 2150 draws on) and an elpd
PSIS cannot be trusted with. Moment matching (Paananen, Piironen, Buerkner & Vehtari
2021, ``arviz_stats.loo_moment_match``) moves the draws themselves, in the model's
unconstrained coordinates, by affine maps that match the importance-weighted mean and
covariance of the leave-one-out posterior, and reweights them by the exact density
ratio; no refit. What it needs of the fit is here:

- the draws in unconstrained coordinates, from the stored (constrained) posterior by the
  model's own transforms, checked by mapping them back through the compiled model
  (:func:`unconstrained_draws`);
- the log posterior density at any unconstrained draw: the compiled C function the
  sampler used;
- a ring's log-likelihood at any unconstrained draw: the draws expanded by the compiled
  model, then the same numpy expressions as the fit's ``log_likelihood`` group
  (:func:`bayes_rheo.inference.fit.observation_groups`).

A ring still above the threshold after matching stays counted as unreliable
(:mod:`bayes_rheo.analysis.loo`).
"""

from __future__ import annotations

import ctypes
import hashlib
import warnings
from collections.abc import Mapping

import numpy as np
import pytensor
import xarray as xr
from scipy.special import logsumexp

from bayes_rheo.inference.fit import compile_model, observation_groups
from bayes_rheo.inference.start import _native_logp
from bayes_rheo.io.results import StoredResult
from bayes_rheo.problem import FitProblem, resolve

#: The pointwise level moment matching serves: the speeds' rings.
RING_VARIABLE = "log_v"
#: Fewest draws a fit must have to be matched: the affine maps match a covariance of all
#: the unconstrained parameters, which a short run cannot estimate (nor has it converged).
MIN_DRAWS = 400
#: Largest difference between a stored draw and its unconstrained image mapped back.
ROUND_TRIP_TOL = 1e-8


class _Draws:
    """A fit's model compiled again, and its draws in the sampler's coordinates."""

    def __init__(self, dt: xr.DataTree, problem: FitProblem | None = None):
        stored = StoredResult.of(dt)
        self.problem = problem or resolve(stored.datasets, stored.spec)
        self.model, self.compiled = compile_model(self.problem)
        self.post = dt["posterior"].to_dataset().transpose("chain", "draw", ...)
        self.logp = _native_logp(self.compiled)
        self.names, self.slices, self.shapes = self.compiled.shape_info
        self.upars = unconstrained_draws(self)

    def expand(self, x: np.ndarray) -> np.ndarray:
        """Map one unconstrained draw to the stored variables (flat, compiled order)."""
        double_p = ctypes.POINTER(ctypes.c_double)
        x = np.ascontiguousarray(x, dtype=float)
        out = np.empty(self.compiled.n_expanded)
        code = self.compiled.compiled_expand_func.ctypes(
            x.size, out.size, x.ctypes.data_as(double_p), out.ctypes.data_as(double_p),
            self.compiled.user_data.ctypes.data,
        )  # fmt: skip
        if code != 0:
            raise RuntimeError(f"expanding a draw failed (nutpie error code {code})")
        return out

    def _expanded_or_nan(self, x: np.ndarray) -> np.ndarray:
        """:meth:`expand`, or NaN where a moved draw cannot be expanded (no likelihood)."""
        try:
            return self.expand(x)
        except RuntimeError:
            return np.full(self.compiled.n_expanded, np.nan)

    def _logp_or_minus_inf(self, x: np.ndarray) -> float:
        """Return the log density; -inf where the forward model or the C function fails."""
        try:
            value = self.logp(x)[0]
        except RuntimeError:
            return -np.inf
        return value if not np.isnan(value) else -np.inf

    def posterior(self, upars: xr.DataArray) -> xr.Dataset:
        """Return the model's stored variables at unconstrained draws ``(chain, draw, upar)``."""
        chains, draws = upars.sizes["chain"], upars.sizes["draw"]
        flat = upars.transpose("chain", "draw", "upar").to_numpy().reshape(chains * draws, -1)
        out = np.array([self._expanded_or_nan(x) for x in flat])
        data = {}
        for name, where, shape in zip(self.names, self.slices, self.shapes, strict=True):
            if name in self.post:
                values = out[:, where].reshape(chains, draws, *shape)
                data[name] = (self.post[name].dims, values)
        coords = {k: v for k, v in self.post.coords.items() if k not in ("chain", "draw")}
        return xr.Dataset(data, coords={**coords, "chain": upars["chain"], "draw": upars["draw"]})

    def log_prob(self, upars: xr.DataArray) -> xr.DataArray:
        """Log posterior density (Jacobians included) at unconstrained draws."""
        flat = upars.transpose("chain", "draw", "upar").to_numpy()
        values = np.array([[self._logp_or_minus_inf(x) for x in chain] for chain in flat])
        return xr.DataArray(values, dims=("chain", "draw"), coords=_sample_coords(upars))

    def log_lik_ring(self, upars: xr.DataArray, i: int) -> xr.DataArray:
        """Log-likelihood of ring ``i`` (flat index of ``log_v``) at unconstrained draws.

        Only the ring's own dataset is solved (:meth:`FitProblem.only`).
        """
        label = self.problem.ring_labels[i]
        name = label.split("/")[0]
        j = self.problem.names.index(name)
        ds = self.problem.datasets[j]
        post = self.posterior(upars).sel(dataset=[name], particle=[ds.particle])
        loglik, _ = observation_groups(post, self.problem.only(j))
        values = loglik[RING_VARIABLE].sel(ring=label).transpose("chain", "draw").to_numpy()
        return xr.DataArray(values, dims=("chain", "draw"), coords=_sample_coords(upars))


def _sample_coords(upars: xr.DataArray) -> dict:
    return {"chain": upars["chain"], "draw": upars["draw"]}


def unconstrained_draws(draws: _Draws) -> xr.DataArray:
    """Return the stored draws in the sampler's unconstrained coordinates.

    Dims ``(chain, draw, upar)``: each free variable through its model transform, in
    the order the compiled log density takes them (the model's free variables); every
    draw is mapped back through the compiled model and must give the stored draw
    (``ROUND_TRIP_TOL``).
    """
    model, post = draws.model, draws.post
    inputs, outputs = [], []
    for rv in model.free_RVs:
        transform = model.rvs_to_transforms.get(rv)
        value = rv.type()
        inputs.append(value)
        outputs.append(value if transform is None else transform.forward(value, *rv.owner.inputs))
    forward = pytensor.function(inputs, outputs, on_unused_input="ignore")
    chains, n = post.sizes["chain"], post.sizes["draw"]
    values = [post[rv.name].to_numpy().reshape(chains * n, *post[rv.name].shape[2:])
              for rv in model.free_RVs]  # fmt: skip
    flat = np.array(
        [np.concatenate([np.ravel(x) for x in forward(*[v[j] for v in values])])
         for j in range(chains * n)]
    )  # fmt: skip
    if flat.shape[1] != draws.compiled.n_dim:
        raise RuntimeError(
            f"unconstrained draws have {flat.shape[1]} coordinates, the compiled model "
            f"{draws.compiled.n_dim}"
        )
    kept = [(name, w) for name, w in zip(draws.names, draws.slices, strict=True) if name in post]
    stored = np.concatenate([post[name].to_numpy().reshape(chains * n, -1) for name, _ in kept], 1)
    keep = np.concatenate([np.arange(w.start, w.stop) for _, w in kept])
    back = np.array([draws.expand(x)[keep] for x in flat])
    worst = float(np.max(np.abs(back - stored) / np.maximum(1.0, np.abs(stored))))
    if not worst <= ROUND_TRIP_TOL:
        raise RuntimeError(
            f"the unconstrained draws do not map back to the stored ones (worst relative "
            f"difference {worst:.1e}): the fit's model cannot be rebuilt from its spec and data"
        )
    return xr.DataArray(
        flat.reshape(chains, n, -1),
        dims=("chain", "draw", "upar"),
        coords={"chain": post["chain"], "draw": post["draw"]},
    )


def ring_loo(
    dt: xr.DataTree,
    k_max: float | None = None,
    *,
    problem: FitProblem | None = None,
    min_draws: int = MIN_DRAWS,
):
    """PSIS-LOO over rings, moment matched where Pareto k exceeds ``k_max``.

    Returns ArviZ's ``ELPDData`` (pointwise): the plain PSIS-LOO where no ring has a
    k above ``k_max`` (by default ArviZ's ``good_k`` of the fit's number of draws S,
    min(1 - 1/log10 S, 0.7)) or the fit has fewer than ``min_draws`` draws, else the
    moment-matched one, with ``influence_pareto_k`` the k before matching and
    ``pareto_k`` after. ``problem``: the fit's, if at hand (else resolved again from
    the spec and data the fit stores).
    """
    import arviz as az
    from arviz_stats import loo_moment_match

    # a moved draw where the forward model fails makes NaN and inf in numpy's arithmetic,
    # handled by _psis_where_matching_failed
    with warnings.catch_warnings(), np.errstate(invalid="ignore", over="ignore"):
        # the Pareto k of every ring is reported (before and after matching)
        warnings.filterwarnings("ignore", "Estimated shape parameter of Pareto")
        warnings.filterwarnings("ignore", "After Moment Matching")
        warnings.filterwarnings("ignore", "Observation .*: Moment matching did not improve")
        loo = az.loo(dt, var_name=RING_VARIABLE, pointwise=True)
        n = dt["posterior"].sizes["chain"] * dt["posterior"].sizes["draw"]
        k_max = loo.good_k if k_max is None else k_max
        if n < min_draws or not np.any(np.asarray(loo.pareto_k) > k_max):
            return loo
        draws = _Draws(dt, problem)
        matched = loo_moment_match(
            dt, loo, log_prob_upars_fn=draws.log_prob, log_lik_i_upars_fn=draws.log_lik_ring,
            upars=draws.upars, var_name=RING_VARIABLE, k_threshold=k_max, pointwise=True,
        )  # fmt: skip
    return _psis_where_matching_failed(dt, loo, matched)


def _psis_where_matching_failed(dt: xr.DataTree, loo, matched):
    """Keep PSIS's elpd and k at a ring whose matching gave no finite answer.

    A moved draw can leave the region where the forward model solves (its density
    -inf); where that leaves a ring's matched elpd or k undefined, the ring keeps its
    PSIS values, k above the threshold and so counted as unreliable. The totals are
    made again from the rings (the se as ArviZ's: ddof 1).
    """
    elpd, k = np.asarray(matched.elpd_i).copy(), np.asarray(matched.pareto_k).copy()
    failed = ~(np.isfinite(elpd) & np.isfinite(k))
    if not failed.any():
        return matched
    elpd[failed] = np.asarray(loo.elpd_i)[failed]
    k[failed] = np.asarray(loo.pareto_k)[failed]
    matched.elpd_i = matched.elpd_i.copy(data=elpd)
    matched.pareto_k = matched.pareto_k.copy(data=k)
    matched.warning = bool(np.any(k > matched.good_k))
    ll = dt["log_likelihood"][RING_VARIABLE].transpose("chain", "draw", ...).to_numpy()
    ll = ll.reshape(-1, ll.shape[-1])
    lpd_i = logsumexp(ll, axis=0) - np.log(ll.shape[0])
    lpd = float(np.sum(lpd_i))
    # the ring's other values where it keeps PSIS's: its p_loo from them; its effective
    # sample size PSIS's where the plain LOO has one (ArviZ's pointwise LOO does not), else NaN
    if isinstance(getattr(matched, "p_loo_i", None), xr.DataArray):
        values = np.asarray(matched.p_loo_i, dtype=float).copy()
        values[failed] = lpd_i[failed] - elpd[failed]
        matched.p_loo_i = matched.p_loo_i.copy(data=values)
    if isinstance(getattr(matched, "n_eff_i", None), xr.DataArray):
        values = np.asarray(matched.n_eff_i, dtype=float).copy()
        plain = getattr(loo, "n_eff_i", None)
        values[failed] = np.asarray(plain)[failed] if isinstance(plain, xr.DataArray) else np.nan
        matched.n_eff_i = matched.n_eff_i.copy(data=values)
    matched.elpd = float(elpd.sum())
    matched.se = float(np.sqrt(elpd.size * np.var(elpd, ddof=1)))
    matched.p = lpd - matched.elpd
    return matched


def ring_loos(fits: Mapping[str, xr.DataTree], k_max: float | None = None) -> dict:
    """Return :func:`ring_loo` of every fit, by name (once for a fit given twice).

    A fit given twice (the same draws: its rings' log-likelihood identical) is
    matched once.
    """
    done: dict[str, object] = {}
    out = {}
    for name, dt in fits.items():
        ll = np.ascontiguousarray(dt["log_likelihood"][RING_VARIABLE].to_numpy())
        key = hashlib.sha256(ll.tobytes()).hexdigest()
        if key not in done:
            done[key] = ring_loo(dt, k_max)
        out[name] = done[key]
    return out

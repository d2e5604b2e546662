"""Moment matching of the rings PSIS-LOO cannot leave out: what it needs of a fit.

The draws in the sampler's coordinates, the log density there and a ring's
log-likelihood there must be the fit's own (the shared fit); the moment-matched
elpd against an exact refit is in BENCHMARKS.md ("Model recovery").
"""

import warnings

import numpy as np
import pytest

from bayes_rheo import api
from bayes_rheo.analysis.loo import PARETO_K_MAX
from bayes_rheo.inference.moment_match import _Draws, ring_loo


@pytest.fixture(scope="module")
def fit(small_fit):
    return api.load(small_fit.path).tree


@pytest.fixture(scope="module")
def draws(fit):
    return _Draws(fit)


def test_the_unconstrained_draws_give_back_the_sampler_s_log_density(fit, draws):
    # unconstrained_draws has already mapped every draw back through the compiled model
    assert draws.upars.sizes["upar"] == draws.compiled.n_dim
    lp = draws.log_prob(draws.upars)
    stored = fit["sample_stats"]["logp"].transpose("chain", "draw")
    np.testing.assert_allclose(lp.to_numpy(), stored.to_numpy(), rtol=1e-10)


def test_a_ring_s_log_likelihood_at_the_draws_is_the_fit_s(fit, draws):
    stored = fit["log_likelihood"]["log_v"].transpose("chain", "draw", "ring").to_numpy()
    for i in (0, stored.shape[-1] // 2, stored.shape[-1] - 1):
        got = draws.log_lik_ring(draws.upars, i).to_numpy()
        np.testing.assert_allclose(got, stored[..., i], rtol=1e-12, atol=1e-12)


def test_moment_matching_leaves_a_ring_psis_could_leave_out_where_it_was(fit):
    import arviz as az

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = az.loo(fit, var_name="log_v", pointwise=True)
    k = np.asarray(plain.pareto_k)
    assert ring_loo(fit, k_max=np.inf) is not None  # nothing to match: PSIS as it is
    # the shared fit's two rings of highest k matched: fewer or equal high k after
    threshold = float(np.sort(k)[-3])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        matched = ring_loo(fit, k_max=threshold)
    before = np.asarray(matched.influence_pareto_k)
    after = np.asarray(matched.pareto_k)
    np.testing.assert_allclose(before, k)
    assert np.all(after[k <= threshold] == k[k <= threshold])
    assert np.sum(after > PARETO_K_MAX) <= np.sum(k > PARETO_K_MAX)
    assert np.isfinite(np.asarray(matched.elpd_i)).all()


def test_a_ring_whose_matching_fails_keeps_its_psis_values_and_the_totals_follow(fit):
    import copy

    import arviz as az

    from bayes_rheo.inference.moment_match import _psis_where_matching_failed

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = az.loo(fit, var_name="log_v", pointwise=True)
    broken = copy.deepcopy(plain)
    elpd = np.asarray(broken.elpd_i).copy()
    elpd[0], elpd[1] = np.nan, elpd[1] + 0.5  # ring 0 failed, ring 1 matched
    broken.elpd_i = broken.elpd_i.copy(data=elpd)
    mended = _psis_where_matching_failed(fit, plain, broken)
    got = np.asarray(mended.elpd_i)
    assert got[0] == np.asarray(plain.elpd_i)[0] and got[1] == elpd[1]
    assert mended.elpd == pytest.approx(plain.elpd + 0.5)
    assert mended.p == pytest.approx(plain.p - 0.5)
    assert mended.se == pytest.approx(np.sqrt(got.size * np.var(got)))

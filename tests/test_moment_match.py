"""Moment matching of the rings PSIS-LOO cannot leave out: what it needs of a fit.

The draws in the sampler's coordinates, the log density there and a ring's
log-likelihood there must be the fit's own (the shared fit); the moment-matched
elpd against exact refits is in BENCHMARKS.md ("Rings PSIS-LOO cannot leave out").
The checks that compile the shared fit's model run in a fresh process on the shared
fit's own compile caches (a cache hit: seconds, not the minutes of a cold compile).
"""

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from bayes_rheo import api

CHECKS = """
import json, sys, warnings
import numpy as np
import arviz as az
from bayes_rheo import api
from bayes_rheo.inference.moment_match import _Draws, ring_loo

fit = api.load(sys.argv[1]).tree
draws = _Draws(fit)
out = {"n_upar": int(draws.upars.sizes["upar"]), "n_dim": int(draws.compiled.n_dim)}
lp = draws.log_prob(draws.upars).to_numpy()
stored = fit["sample_stats"]["logp"].transpose("chain", "draw").to_numpy()
out["logp_rel"] = float(np.max(np.abs(lp - stored) / np.abs(stored)))
ll = fit["log_likelihood"]["log_v"].transpose("chain", "draw", "ring").to_numpy()
out["loglik_abs"] = max(
    float(np.max(np.abs(draws.log_lik_ring(draws.upars, i).to_numpy() - ll[..., i])))
    for i in (0, ll.shape[-1] // 2, ll.shape[-1] - 1)
)
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    plain = az.loo(fit, var_name="log_v", pointwise=True)
    k = np.asarray(plain.pareto_k)
    threshold = float(np.sort(k)[-3])  # the two rings of highest k
    unmatched = ring_loo(fit, np.inf, min_draws=0), ring_loo(fit, 0.0)
    out["none_to_match"], out["short_not_matched"] = (
        getattr(loo, "influence_pareto_k", None) is None for loo in unmatched
    )
    matched = ring_loo(fit, threshold, min_draws=0)
after = np.asarray(matched.pareto_k)
out.update(
    k=k.tolist(), before=np.asarray(matched.influence_pareto_k).tolist(), after=after.tolist(),
    threshold=threshold, elpd_finite=bool(np.isfinite(np.asarray(matched.elpd_i)).all()),
    k_max=float(plain.good_k),
)
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def checked(small_fit):
    env = {
        **os.environ,
        "NUMBA_CACHE_DIR": str(small_fit.caches / "numba"),
        "PYTENSOR_FLAGS": f"base_compiledir={small_fit.caches / 'pytensor'}",
    }
    run = subprocess.run(
        [sys.executable, "-c", CHECKS, str(small_fit.path)],
        env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_the_unconstrained_draws_give_back_the_sampler_s_log_density(checked):
    # unconstrained_draws has already mapped every draw back through the compiled model
    assert checked["n_upar"] == checked["n_dim"]
    assert checked["logp_rel"] < 1e-10


def test_a_ring_s_log_likelihood_at_the_draws_is_the_fit_s(checked):
    assert checked["loglik_abs"] < 1e-10


def test_moment_matching_changes_only_the_rings_above_the_threshold(checked):
    assert checked["none_to_match"]  # no ring above an infinite threshold: PSIS as it is
    assert checked["short_not_matched"]  # 30 draws: too few to match
    k, before, after = (np.array(checked[key]) for key in ("k", "before", "after"))
    np.testing.assert_allclose(before, k)
    low = k <= checked["threshold"]
    assert np.all(after[low] == k[low])
    assert np.sum(after > checked["k_max"]) <= np.sum(k > checked["k_max"])
    assert checked["elpd_finite"]


def test_a_ring_whose_matching_fails_keeps_its_psis_values_and_the_totals_follow(small_fit):
    import copy

    import arviz as az

    from bayes_rheo.inference.moment_match import _psis_where_matching_failed

    fit = api.load(small_fit.path).tree
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = az.loo(fit, var_name="log_v", pointwise=True)
    assert plain.p_loo_i is None  # ArviZ's pointwise LOO has none; matching's has
    broken = copy.deepcopy(plain)
    elpd = np.asarray(broken.elpd_i).copy()
    elpd[0], elpd[1] = np.nan, elpd[1] + 0.5  # ring 0 failed, ring 1 matched
    broken.elpd_i = broken.elpd_i.copy(data=elpd)
    broken.p_loo_i = broken.elpd_i.copy(data=np.full(elpd.size, np.nan))
    broken.n_eff_i = broken.elpd_i.copy(data=np.full(elpd.size, 3000.0))
    mended = _psis_where_matching_failed(fit, plain, broken)
    got = np.asarray(mended.elpd_i)
    assert got[0] == np.asarray(plain.elpd_i)[0] and got[1] == elpd[1]
    ll = fit["log_likelihood"]["log_v"].stack(sample=("chain", "draw")).to_numpy()[0]
    lpd_0 = np.log(np.mean(np.exp(ll - ll.max()))) + ll.max()
    assert float(mended.p_loo_i[0]) == pytest.approx(lpd_0 - got[0])
    assert np.isnan(float(mended.n_eff_i[0])) and float(mended.n_eff_i[1]) == 3000.0
    assert mended.elpd == pytest.approx(plain.elpd + 0.5)
    assert mended.p == pytest.approx(plain.p - 0.5)
    # the se by ArviZ's own convention (ddof 1)
    plain_i = np.asarray(plain.elpd_i)
    assert plain.se == pytest.approx(np.sqrt(plain_i.size * np.var(plain_i, ddof=1)))
    assert mended.se == pytest.approx(np.sqrt(got.size * np.var(got, ddof=1)))

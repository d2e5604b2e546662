"""Exact leave-one-dataset-out: the estimator against closed forms, the tasks, the report."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import xarray as xr
from scipy.stats import gamma, multivariate_normal

from bayes_rheo.analysis.lodo import heldout_term, laplace_importance, log_mean_exp
from bayes_rheo.analysis.loo import exact_rows, rheology_preference
from bayes_rheo.analysis.reports import CompareReport
from bayes_rheo.batch import lodo
from bayes_rheo.inference.start import hessian
from bayes_rheo.io.spec import MODELS, load_spec

_EMPTY_REPORT = {
    "converged": True, "reasons": [], "unreliable": False, "verdict": {}, "effects": {},
    "undetermined": {}, "rule": "", "group_scales": [], "contrasts": [], "predictions": [],
    "loo": None, "lodo": None,
}  # fmt: skip


def test_log_mean_exp_is_exact_for_equal_values_and_its_error_covers_the_truth():
    assert log_mean_exp(np.full(10, -3.0)) == pytest.approx((-3.0, 0.0, 10.0))
    assert log_mean_exp([-np.inf, np.nan]) == (-np.inf, np.inf, 0.0)
    rng = np.random.default_rng(0)
    # log of lognormal(0, 1) draws: E[exp(x)] = exp(1/2)
    misses = 0
    for _ in range(200):
        est, mcse, ess = log_mean_exp(rng.standard_normal(400))
        misses += abs(est - 0.5) > 2 * mcse
        assert 0 < ess < 400
    assert misses / 200 == pytest.approx(0.05, abs=0.05)  # a 2-se interval covers ~95%


def test_the_importance_integral_of_a_gamma_in_log_coordinates_is_one():
    a, rate = 3.0, 2.0

    def logp_grad(u):  # density of u = log x, x ~ Gamma(a, rate): integrates to 1
        x = np.exp(u[0])
        return float(gamma.logpdf(x, a, scale=1 / rate) + u[0]), np.array([a - rate * x])

    found = laplace_importance(
        logp_grad, np.array([2.0]), hessian, draws=2000, rng=np.random.default_rng(1)
    )
    assert abs(found["log_p"]) < max(4 * found["mcse"], 0.01)
    assert found["ess"] > 500
    assert found["laplace"] != pytest.approx(0.0, abs=1e-3)  # Laplace alone is off: IS corrects


def test_exact_lodo_of_a_conjugate_normal_model_equals_its_closed_form():
    # theta ~ N(0, s0^2); each dataset k an offset eta_k ~ N(0, tau^2) (its nuisance);
    # y_kj ~ N(theta + eta_k, sigma^2), j = 1..n. Left out: dataset h.
    rng = np.random.default_rng(2)
    s0, tau, sigma, n, K = 2.0, 0.5, 0.3, 6, 5
    theta_true = 0.7
    y = theta_true + tau * rng.standard_normal((K, 1)) + sigma * rng.standard_normal((K, n))
    h = 2
    train = np.delete(y, h, axis=0)
    # each training dataset's mean is N(theta, tau^2 + sigma^2 / n): conjugate posterior
    var_k = tau**2 + sigma**2 / n
    prec = 1 / s0**2 + (K - 1) / var_k
    m, v = train.mean(axis=1).sum() / var_k / prec, 1 / prec
    cov = (v + tau**2) * np.ones((n, n)) + sigma**2 * np.eye(n)
    exact = multivariate_normal(np.full(n, m), cov).logpdf(y[h])

    thetas = m + np.sqrt(v) * rng.standard_normal(300)
    log_p = []
    for theta in thetas:

        def logp_grad(x, theta=theta):
            eta = x[0]
            r = y[h] - theta - eta
            logp = (
                -0.5 * (eta / tau) ** 2 - np.log(tau) - 0.5 * np.log(2 * np.pi)
                - 0.5 * np.sum((r / sigma) ** 2) - n * np.log(sigma) - 0.5 * n * np.log(2 * np.pi)
            )  # fmt: skip
            return logp, np.array([-eta / tau**2 + np.sum(r) / sigma**2])

        log_p.append(
            laplace_importance(logp_grad, np.zeros(1), hessian, draws=50, rng=rng)["log_p"]
        )
    term = heldout_term(np.array(log_p))
    assert term["elpd"] == pytest.approx(exact, abs=max(4 * term["mcse"], 0.02))
    assert term["mcse"] < 0.1 and term["draws"] == 300


def _terms(elpd, mcse=0.1):
    return {f"d{i}": {"elpd": e, "mcse": mcse, "ess": 80.0} for i, e in enumerate(elpd)}


def test_exact_rows_give_differences_their_se_weights_and_the_monte_carlo_error():
    good = [-10.0, -12.0, -9.0, -11.0]
    worse = [-13.0, -12.5, -15.0, -11.2]
    rows = exact_rows({"worse": _terms(worse), "good": _terms(good, mcse=0.2)})
    assert [r["model"] for r in rows] == ["good", "worse"]
    diff = np.array(good) - np.array(worse)
    assert rows[1]["elpd_diff"] == pytest.approx(diff.sum())
    assert rows[1]["dse"] == pytest.approx(np.sqrt(4 * np.var(diff)))
    assert rows[0]["mcse"] == pytest.approx(0.4) and rows[1]["mcse"] == pytest.approx(0.2)
    assert rows[0]["weight"] > 0.9 and sum(r["weight"] for r in rows) == pytest.approx(1)
    assert all(r["exact"] and r["reliable"] for r in rows)
    json.dumps(rows)
    with pytest.raises(ValueError, match="cover"):
        exact_rows({"a": _terms(good), "b": _terms(good[:3])})


def _fit(spec_name, n=6):
    post = xr.Dataset(
        {"mu_s": (("chain", "draw"), np.full((1, 400), 0.24))},
        coords={"dataset": [f"d{k}" for k in range(n)]},
    )
    rng = np.random.default_rng(0)
    ll = -1.0 + 0.05 * rng.standard_normal((1, 400, n * 4))
    ll -= 30.0 * (rng.random(ll.shape) < 0.02)  # heavy tails: PSIS cannot leave these out
    rings = [f"d{k}/{i}" for k in range(n) for i in range(4)]
    loglik = xr.Dataset({"log_v": (("chain", "draw", "ring"), ll)}, coords={"ring": rings})
    dt = xr.DataTree.from_dict({"posterior": post, "log_likelihood": loglik})
    dt.attrs["model_spec"] = load_spec(spec_name).model_dump_json()
    return dt


def test_the_report_puts_exact_lodo_in_place_of_unreliable_psis_and_says_so():
    fits = {"cooperative": _fit("cooperative"), "local": _fit("local")}
    exact = {
        "cooperative": _terms([-5.0, -6.0, -5.5, -4.0, -6.5, -5.0]),
        "local": _terms([-9.0, -10.5, -8.0, -9.5, -11.0, -10.0]),
    }
    pref = rheology_preference(fits, exact=exact)
    assert not pref["loo"]["datasets"][0]["reliable"]  # PSIS cannot leave these out
    assert pref["sentence"].startswith(
        "Leaving out one dataset at a time (exact: one refit per dataset), the data prefer "
        "cooperative (nu = 1/2) over local by 26.0 +/- 2.3"
    )
    assert (
        "Leaving out one dataset at a time, the data cannot be compared"
        in (rheology_preference(fits)["sentence"])
    )
    loo = pref["loo"]
    rows = exact_rows(exact)
    text = str(CompareReport({**_EMPTY_REPORT, "loo": loo, "lodo": rows, "rheology": pref}))
    assert "the exact leave-one-dataset-out below replaces it" in text
    assert "exact leave-one-dataset-out over datasets" in text
    table = text[text.index("exact leave-one-dataset-out over datasets") :].splitlines()
    assert table[2].split()[:2] == ["cooperative", "-32.0"]
    assert table[3].split()[-3:-1] == ["0.00", "0.24"]  # its weight and Monte Carlo error
    assert "which rheology (exact LODO and PSIS-LOO among" in text
    # PSIS's own weights stay withheld
    assert all(r["weight"] is None for r in loo["datasets"])


def test_lodo_tasks_are_known_by_content_and_drop_superseded_records(tmp_path, bundled):
    datasets = bundled[:2]
    result = SimpleNamespace(datasets=datasets, attrs=SimpleNamespace(data_hash="abc"))
    specs = {
        "cooperative": load_spec(MODELS / "cooperative.toml"),
        "local (x)": load_spec("local"),
    }
    records = tmp_path / "fit.lodo"
    records.mkdir()
    settings = dict(draws=10, tune=10, chains=1, seed=2, outer=5, inner=7)
    work = lodo.tasks(tmp_path / "fit.nc", result, specs, records, **settings)
    assert [t.key for t in work] == [
        lodo.task_key(m, ds.name) for m in specs for ds in datasets
    ] and "local_x_--" in work[2].key
    first = work[0]
    ident = first.fingerprint()
    assert ident["data_hash"] == "abc" and ident["heldout"] == datasets[0].name
    assert ident["spec_hash"] == specs["cooperative"].content_hash()
    assert not any(str(tmp_path) in str(v) for v in ident.values())
    assert first.kwargs["target"] == str(tmp_path / f"fit.lodo.{first.key}.nc")
    # a record of this identity is kept (it resumes); one of other settings is removed
    same = {"status": "done", "identity": ident, "result": {}}
    (records / f"{first.key}.json").write_text(json.dumps(same))
    other = {"status": "done", "identity": {**ident, "draws": 99}, "result": {}}
    (records / f"{work[1].key}.json").write_text(json.dumps(other))
    lodo.tasks(tmp_path / "fit.nc", result, specs, records, **settings)
    assert (records / f"{first.key}.json").exists()
    assert not (records / f"{work[1].key}.json").exists()


def _posterior(particles, **variables):
    post = xr.Dataset(variables, coords={"particle": particles})
    return xr.DataTree.from_dict({"posterior": post})


def test_particle_draws_come_from_the_type_then_the_population_then_the_prior(bundled):
    spec = load_spec(MODELS / "cooperative.toml")
    ds = bundled[0]
    rng = np.random.default_rng(3)
    per_type = rng.random((2, 40, 2)) + 0.1
    known = _posterior(
        [ds.particle, "other"],
        mu_s=(("chain", "draw", "particle"), per_type),
        b=(("chain", "draw", "particle"), per_type),
    )
    draws, source = lodo.particle_draws(known, spec, ds, 10, seed=0)
    assert source == "posterior" and draws["mu_s"].shape == (10,)
    assert draws["mu_s"][0] == per_type[0, 0, 0] and draws["b"][-1] == per_type[1, -1, 0]
    population = _posterior(
        ["x", "other"],
        mu_s=(("chain", "draw", "particle"), per_type),
        mu_s_population=(("chain", "draw"), per_type[..., 1]),
    )
    draws, source = lodo.particle_draws(population, spec, ds, 80, seed=0)
    assert source == "population"
    assert np.allclose(np.sort(draws["mu_s"]), np.sort(per_type[..., 1].ravel()))
    unpooled = _posterior(["x", "other"], mu_s=(("chain", "draw", "particle"), per_type))
    draws, source = lodo.particle_draws(unpooled, spec, ds, 80, seed=0)
    assert source == "prior"
    assert np.median(draws["mu_s"]) == pytest.approx(spec.priors.mu_s.median, rel=0.2)
    # an unpooled fit of one other type says nothing of this one either
    one = _posterior(["x"], mu_s=(("chain", "draw", "particle"), per_type[..., :1]))
    draws, source = lodo.particle_draws(one, spec, ds, 80, seed=0)
    assert source == "prior" and not np.isin(draws["mu_s"], per_type).any()

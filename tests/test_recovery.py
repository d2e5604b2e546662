"""Recovery and posterior predictive coverage on simulator data unlike the bundled data (slow)."""

import numpy as np
import pytest

from bayes_rheo import simulate
from bayes_rheo.inference.fit import fit
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.spec import MODELS, load_spec

TRUTH = dict(mu_s=0.32, A=0.5, b=0.8)
CELL = {"R_i": 0.15, "R_o": 0.30, "wall_speed": 0.02}


def simulated_pair(tmp_path):
    spec = simulate.load_scenario()
    particle = {
        "material": "test",
        "shape": {"circle": 1.0},
        "d": 0.006,
        "rho": 1200.0,
        "mu_s_se": 0.02,
        "phi_i": 0.75,
        "phi_rcp": 0.84,
        **TRUTH,
    }
    common = dict(spec["common"], slip=0.5)
    folders = []
    for k, (P, P_se) in enumerate([(5000.0, 100.0), (3000.0, 80.0)]):
        name = f"test-{k}"
        entry = {"name": name, "particle": "test-circle", "P": P, "P_se": P_se, "S0_paper": 0.0}
        rng = np.random.default_rng(100 + k)
        sim = simulate.simulate_dataset(name, entry, particle, CELL, common, rng)
        sim.write(tmp_path / name)
        folders.append(tmp_path / name)
    return load_datasets(folders)


def hdi(x, prob=0.94):
    x = np.sort(np.ravel(x))
    n = int(np.floor(prob * x.size))
    widths = x[n:] - x[: x.size - n]
    i = int(np.argmin(widths))
    return x[i], x[i + n]


@pytest.mark.slow
def test_recovery_and_posterior_predictive_coverage(tmp_path):
    datasets = simulated_pair(tmp_path)
    dt = fit(
        datasets,
        load_spec(MODELS / "unpooled.toml"),
        draws=500,
        tune=700,
        chains=4,
        seed=11,
        progress="quiet",
    )
    post = dt["posterior"]
    rows = []
    for name, true in TRUTH.items():
        draws = post[name].sel(particle="test-circle").values
        lo, hi = hdi(draws)
        rows.append((name, true, float(draws.mean()), lo, hi))
        print(f"{name}: truth {true}, mean {draws.mean():.4f}, 94% HDI [{lo:.4f}, {hi:.4f}]")
    for name, true, _, lo, hi in rows[:2]:  # mu_s and A must be recovered
        assert lo <= true <= hi, (name, true, lo, hi)
    # b: reported, not asserted when weakly identified; truth must at least be in the 99.5% range
    b = post["b"].values.ravel()
    assert np.quantile(b, 0.0025) <= TRUTH["b"] <= np.quantile(b, 0.9975)

    predictive = dt["posterior_predictive"]["log_v"]
    pp = predictive.values.reshape(-1, predictive.sizes["ring"])
    obs = dt["observed_data"]["log_v"].values
    lo, hi = np.quantile(pp, [0.05, 0.95], axis=0)
    inside = (obs >= lo) & (obs <= hi)
    floor = np.concatenate([[t.truth["v_floor"]] * len(t.r) for t in datasets])
    resolved = np.exp(obs) > 10 * floor  # rings well above the tracking floor
    print(
        f"posterior predictive 90% coverage of log v: {inside.mean():.3f} over {obs.size} rings; "
        f"{inside[resolved].mean():.3f} over the {resolved.sum()} rings above 10x the floor"
    )
    assert 0.8 <= inside[resolved].mean() <= 0.99
    assert inside.mean() >= 0.8


@pytest.mark.slow
def test_the_gradient_model_recovers_its_own_data_and_loo_does_not_prefer_the_wrong_one(tmp_path):
    # data/gradient.toml: one creeping and two flowing runs of the gradient model; its fit
    # converges at the defaults and holds mu_s, A (= sqrt(nu)) and b; the cooperative
    # model fitted to the same data is not preferred to it
    from bayes_rheo.analysis.loo import rheology_preference
    from bayes_rheo.analysis.summary import enough_draws

    folders = []
    for name, sim in simulate.simulate_all(simulate.load_scenario("data/gradient.toml")).items():
        sim.write(tmp_path / name)
        folders.append(tmp_path / name)
    datasets = load_datasets(folders)
    truth = next(iter(simulate.load_scenario("data/gradient.toml")["particle"].values()))
    from bayes_rheo import api

    fits = {  # the fit's defaults: sampled until converged (at most 3000 draws per chain)
        name: api.fit(datasets, name, seed=5, progress="quiet", posterior_predictive=False).tree
        for name in ("gradient", "cooperative")
    }
    ok, why = enough_draws(fits["gradient"])
    assert ok, why
    post = fits["gradient"]["posterior"]
    for name in ("mu_s", "A", "b"):
        lo, hi = hdi(post[name].values)
        print(f"{name}: truth {truth[name]}, 94% HDI [{lo:.4f}, {hi:.4f}]")
        assert lo <= truth[name] <= hi, name
    pref = rheology_preference(fits)
    print(pref["sentence"])
    # three runs, two of them flowing, do not decide it (measured: the cooperative model
    # 0.7 +- 2.7 ahead over rings): undecided is right, preferring the wrong one is not
    best, second = pref["loo"]["rings"][:2]
    assert best["model"] == "gradient" or second["elpd_diff"] <= 2.0 * second["dse"]

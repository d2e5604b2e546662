"""Integrated group scales: the closed-form marginal and the exact conditional draws."""

import numpy as np
import pymc as pm
import pytest
import xarray as xr
from scipy import stats

from bayes_rheo.inference.derived_draws import group_scale_draws
from bayes_rheo.inference.model import build_model
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.spec import DEFAULT_MODEL, SpecError, load_spec, variance_prior
from bayes_rheo.problem import resolve
from tests.conftest import BUNDLED_DATA

N = 4000


def two_stage(rng, a, beta, n, draws):
    """sigma^2 ~ InvGamma(a, beta), then n zero-sum normal effects of scale sigma."""
    sigma = np.sqrt(beta / rng.standard_gamma(a, draws))
    z = rng.standard_normal((draws, n))
    return sigma, sigma[:, None] * (z - z.mean(axis=1, keepdims=True))


def test_inverse_gamma_prior_matches_the_half_normal_scale_in_variance_and_kurtosis():
    a, beta = variance_prior(0.3)
    # E[sigma^2] = beta / (a - 1) = s^2; kurtosis 3 E[sigma^4] / E[sigma^2]^2 = 9
    assert beta / (a - 1) == pytest.approx(0.09)
    assert 3 * (a - 1) / (a - 2) == pytest.approx(3 * 3)  # HalfNormal: E[s^4] = 3 E[s^2]^2


def test_the_models_effects_are_the_scale_mixture_integrated_in_closed_form():
    """The prior of the effects the sampler sees equals sigma^2 ~ InvGamma, e ~ N(0, sigma)."""
    spec = load_spec()
    datasets = load_datasets([BUNDLED_DATA])
    with build_model(resolve(datasets, spec)):
        prior = pm.sample_prior_predictive(
            draws=N, var_names=["b_shape_effect", "A_material_effect"], random_seed=4
        )["prior"]
    rng = np.random.default_rng(0)
    for name, group in (("b", "shape"), ("A", "material")):
        a, beta = variance_prior(getattr(spec.priors.group_scale, name))
        model = prior[f"{name}_{group}_effect"].values.reshape(N, -1)
        _, ref = two_stage(rng, a, beta, model.shape[1], N)
        np.testing.assert_allclose(model.sum(axis=1), 0.0, atol=1e-12)
        for k in range(model.shape[1]):
            assert stats.ks_2samp(model[:, k], ref[:, k]).pvalue > 1e-3, (name, k)
        # the norm carries the scale: a wrong Student-t scale or dof moves it
        norm = np.linalg.norm(model, axis=1)
        assert stats.ks_2samp(norm, np.linalg.norm(ref, axis=1)).pvalue > 1e-3, name


def test_conditional_scale_draws_recover_the_prior_of_the_scale():
    """(sigma | e) drawn after e ~ its marginal is a draw of the joint: sigma's prior back."""
    spec = load_spec()
    a, beta = variance_prior(spec.priors.group_scale.b)
    rng = np.random.default_rng(1)
    sigma, effects = two_stage(rng, a, beta, 3, N)
    draws = xr.Dataset(
        {"b_shape_effect": (("chain", "draw", "shape"), effects.reshape(2, N // 2, 3))}
    )
    out = group_scale_draws(draws, spec, seed=7)["sigma_shape_b"].values.ravel()
    assert stats.ks_2samp(out, sigma).pvalue > 1e-3
    # and it follows the effects: large effects, large scales
    assert stats.spearmanr(out, np.linalg.norm(effects, axis=1)).statistic > 0.5


def test_scale_draws_of_the_first_draws_are_those_of_a_longer_run():
    spec = load_spec()
    effects = np.random.default_rng(2).normal(size=(4, 300, 2)) * 0.2
    effects -= effects.mean(axis=2, keepdims=True)
    full = xr.Dataset({"mu_s_material_effect": (("chain", "draw", "material"), effects)})
    long = group_scale_draws(full, spec, seed=3)["sigma_material_mu_s"]
    short = group_scale_draws(full.isel(draw=slice(0, 100)), spec, seed=3)["sigma_material_mu_s"]
    np.testing.assert_array_equal(long.values[:, :100], short.values)
    other = group_scale_draws(full, spec, seed=4)["sigma_material_mu_s"]
    assert not np.allclose(other, long)


def test_centred_effects_need_sampled_scales(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(f'base = "{DEFAULT_MODEL}"\nname = "c"\n[hierarchy]\ncentred = ["mu_s"]\n')
    with pytest.raises(SpecError, match="sampled group scales only"):
        load_spec(path)
    path.write_text(
        f'base = "{DEFAULT_MODEL}"\nname = "c"\n[hierarchy]\nscales = "sampled"\n'
        'centred = ["mu_s"]\n'
    )
    assert load_spec(path).hierarchy.scales == "sampled"

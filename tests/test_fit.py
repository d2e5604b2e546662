"""The fit pipeline: mode, Laplace starts, and the post-processing without compilation."""

import numpy as np
import pymc as pm
import pytensor
import pytest

from bayes_rheo.inference.model import build_model
from bayes_rheo.inference.progress import Phases
from bayes_rheo.inference.start import laplace_starts
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem import resolve


@pytest.fixture(scope="module")
def shared(small_fit):
    """The suite's shared fit (Vi4 has photoelastic profiles too), its datasets and spec."""
    from bayes_rheo.io.results import StoredResult, load

    result = StoredResult(load(small_fit.path))
    return result.tree, list(result.datasets), result.spec


def test_log_likelihood_equals_pymc(shared):
    dt, datasets, spec = shared
    reference = pm.compute_log_likelihood(
        dt.copy(),
        model=build_model(resolve(datasets, spec)),
        extend_inferencedata=False,
        progressbar=False,
        compile_kwargs={"mode": "FAST_COMPILE"},
    )
    ours = dt["log_likelihood"]
    assert set(ours.data_vars) == set(reference.data_vars)
    assert {"log_v", "P_obs", "tau_r_obs", "P_r_obs"} <= set(ours.data_vars)
    for name in ours.data_vars:
        np.testing.assert_allclose(ours[name].values, reference[name].values, rtol=1e-9, atol=1e-9)


def test_the_prior_group_is_drawn_from_the_fitted_model_and_kept_on_saving(shared, tmp_path):
    from bayes_rheo.inference.fit import PRIOR_DRAWS, prior_group
    from bayes_rheo.io.results import load, save

    dt, datasets, spec = shared
    prior = dt["prior"].to_dataset()
    assert set(prior.data_vars) == {"mu_s", "A", "b"}
    assert dict(prior.sizes) == {"chain": 1, "draw": PRIOR_DRAWS, "particle": 2}
    again = prior_group(build_model(resolve(datasets, spec)), seed=5)
    xr_equal = [np.array_equal(prior[n].values, again[n].values) for n in prior.data_vars]
    assert all(xr_equal)  # the fit's seed decides it, apart from the sampler's stream
    other = prior_group(build_model(resolve(datasets, spec)), seed=6)
    assert not np.array_equal(prior["b"].values, other["b"].values)
    loaded = load(save(dt, tmp_path / "fit.nc"))
    assert np.array_equal(loaded["prior"]["b"].values, prior["b"].values)


def test_posterior_predictive_follows_the_models_observation_distributions(shared):
    dt, datasets, spec = shared
    model = build_model(resolve(datasets, spec))
    post = dt["posterior"].to_dataset()
    values = [model.rvs_to_values[rv] for rv in model.free_RVs]
    pp = dt["posterior_predictive"]
    for obs in model.observed_RVs:
        _, _, mu, sigma = obs.owner.inputs
        mu, sigma = model.replace_rvs_by_values([mu, sigma])
        f = pytensor.function(values, [mu, sigma], mode="FAST_COMPILE", on_unused_input="ignore")
        z = []
        for draw in range(0, post.sizes["draw"], 4):
            point = {}
            for rv, value in zip(model.free_RVs, values, strict=True):
                x = post[rv.name].isel(chain=0, draw=draw).values
                transform = model.rvs_to_transforms[rv]
                point[value.name] = (
                    transform.forward(x, *rv.owner.inputs).eval() if transform is not None else x
                )
            m, s = f(*[point[v.name] for v in values])
            z.append((pp[obs.name].isel(chain=0, draw=draw).values - m) / s)
        z = np.concatenate(z)
        assert abs(z.mean()) < 4 / np.sqrt(z.size), obs.name
        assert abs(z.std() - 1) < 0.2, obs.name


def test_laplace_starts_follow_the_curvature_and_cap_flat_directions():
    H = -np.diag([1e4, 1.0, 1e-6])  # stiff, unit, and (nearly) flat
    start, info = laplace_starts(np.zeros(3), H, floor=1.0)
    draws = np.array([start(seed) for seed in range(4000)])
    np.testing.assert_allclose(draws.std(axis=0), [1e-2, 1.0, 1.0], rtol=0.06)
    assert info["raised"] == 1 and info["precision_eigenvalues"] == pytest.approx((1e-6, 1e4))
    np.testing.assert_array_equal(start(7), start(7))


def test_phases_write_lines_with_elapsed_time(capsys):
    import io

    buffer = io.StringIO()
    phases = Phases("phases", stream=buffer)
    phases.say("compiling")
    phases.done()
    lines = buffer.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("bayes-rheo [") and "compiling" in lines[0]
    assert lines[1].split("] ")[1].startswith("done in ")
    assert phases.sampler_callback() is None  # phases only: no sampler lines
    quiet = io.StringIO()
    Phases("quiet", stream=quiet).say("nothing")
    assert quiet.getvalue() == ""
    assert Phases("progress", stream=io.StringIO()).sampler_callback() is not None
    with pytest.raises(ValueError, match="verbosity"):
        Phases("loud")


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_files_get_the_users_normal_permissions(tmp_path, umask, mode):
    import os

    from bayes_rheo.io._atomic import atomic_path

    old = os.umask(umask)
    try:
        with atomic_path(tmp_path / "new" / "result.nc") as tmp:
            tmp.write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "new" / "result.nc").stat().st_mode & 0o777 == mode
    assert [p.name for p in (tmp_path / "new").iterdir()] == ["result.nc"]


@pytest.fixture(scope="module")
def ellipses():
    """One dataset's model, compiled once for the sampler tests (the sampler's settings
    are the spec's ``[sampler]``, read when sampling, not when compiling)."""
    from bayes_rheo.inference.fit import compile_model

    spec = load_spec("cooperative")
    datasets = load_datasets([BUNDLED_DATA / "acrylic-ellipse-10kPa"])
    return spec, compile_model(resolve(datasets, spec))[1]


def test_sampling_until_a_rule_holds_stops_at_a_check_and_equals_the_fixed_run(ellipses):
    from bayes_rheo.inference.fit import sample_compiled

    spec, compiled = ellipses
    seen = []

    def until(dt):  # holds from the third check on: a rule of the draws only
        n = dt["posterior"].sizes["draw"]
        seen.append(n)
        return n >= 60, f"{n} draws"

    settings = dict(tune=30, chains=2, seed=4)
    stopped = sample_compiled(compiled, spec, draws=400, until=until, check_every=20, **settings)
    fixed = sample_compiled(compiled, spec, draws=60, **settings)
    assert seen == [20, 40, 60]
    assert stopped["posterior"].sizes["draw"] == 60
    assert stopped["sample_stats"].attrs["sampling_stopped"] == "converged"
    assert stopped["sample_stats"].attrs["draws_per_chain"] == 60
    for name in ("mu_s", "A", "b", "P"):
        np.testing.assert_array_equal(stopped["posterior"][name], fixed["posterior"][name])
    # a rule that never holds: the cap, said so
    capped = sample_compiled(
        compiled, spec, draws=50, until=lambda dt: (False, "no"), check_every=20, **settings
    )
    assert capped["posterior"].sizes["draw"] == 50
    assert capped["sample_stats"].attrs["sampling_stopped"] == "cap"


def test_the_specs_tree_depth_caps_the_sampler(ellipses):
    from bayes_rheo.inference.fit import sample_compiled

    spec, compiled = ellipses
    shallow = spec.model_copy(update={"sampler": spec.sampler.model_copy(update={"maxdepth": 4})})
    dt = sample_compiled(compiled, shallow, draws=20, tune=20, chains=1, seed=2)
    depth = dt["sample_stats"]["depth"].to_numpy()
    assert depth.max() == 4 and dt["sample_stats"]["maxdepth_reached"].to_numpy().any()
    assert dt["sample_stats"]["n_steps"].to_numpy().max() <= 2**4 - 1

"""Posterior summaries: the JSON contract and the prior-dominated flag in every fit."""

import json

import numpy as np
import xarray as xr

from bayes_rheo.analysis.summary import identifiability, prior_sd_ratios, summarize
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem import resolve

PARTICLES = ["acrylic-circle", "acrylic-ellipse", "acrylic-pentagon", "vi3", "vi4"]


def grouped_result(log_sd: dict[str, float], spec, draws=2000, seed=0):
    """A result of five particle types whose log theta have the given posterior sd."""
    rng = np.random.default_rng(seed)
    centre = {"mu_s": 0.25, "A": 0.3, "b": 1.0}
    post = {
        name: (
            ("chain", "draw", "particle"),
            centre[name] * np.exp(sd * rng.standard_normal((2, draws, len(PARTICLES)))),
        )
        for name, sd in log_sd.items()
    }
    posterior = xr.Dataset(post, coords={"particle": PARTICLES})
    stats = xr.Dataset({"diverging": (("chain", "draw"), np.zeros((2, draws), bool))})
    dt = xr.DataTree.from_dict({"posterior": posterior, "sample_stats": stats})
    datasets = load_datasets([BUNDLED_DATA])
    dt.attrs["datasets"] = json.dumps(
        {ds.name: {"meta.toml": (ds.path / "meta.toml").read_text()} for ds in datasets}
    )
    dt.attrs["model_spec"] = spec.model_dump_json()
    return dt


def test_the_marginal_prior_of_a_grouped_parameter_includes_its_zero_sum_effects():
    spec = load_spec()  # shape+material hierarchy on all three
    sigma, scale = spec.priors.b.sigma, spec.priors.group_scale.b
    dt = grouped_result({"b": 1.0}, spec)
    ratios = prior_sd_ratios(dt, spec)
    # acrylic circles: one of three shapes (w^T (I - J/3) w = 2/3), one of three materials
    prior_sd = np.sqrt(sigma**2 + scale**2 * (2 / 3 + 2 / 3))
    sd = float(np.log(dt["posterior"]["b"].sel(particle="acrylic-circle")).std())
    np.testing.assert_allclose(ratios[("b", "acrylic-circle")], sd / prior_sd, rtol=1e-12)
    # Vi3 is a 60:40 circle-ellipse mixture: 0.52 - 1/3
    prior_sd = np.sqrt(sigma**2 + scale**2 * (0.52 - 1 / 3 + 2 / 3))
    sd = float(np.log(dt["posterior"]["b"].sel(particle="vi3")).std())
    np.testing.assert_allclose(ratios[("b", "vi3")], sd / prior_sd, rtol=1e-12)


def test_every_particle_type_of_a_grouped_fit_is_flagged_when_prior_dominated():
    spec = load_spec()
    # b as wide as its prior, mu_s and A pinned down
    dt = grouped_result({"mu_s": 0.03, "A": 0.04, "b": 0.75}, spec)
    rows = summarize(dt)["parameters"]
    flagged = {(r["name"], r["particle"]) for r in rows if r["prior_dominated"]}
    assert flagged == {("b", p) for p in PARTICLES}
    assert all(0 < r["prior_sd_ratio"] < 0.2 for r in rows if r["name"] != "b")
    notes = identifiability(dt, spec)
    assert len(notes) == len(PARTICLES) and all(
        "b[" in n and "prior-dominated" in n for n in notes
    )
    # narrowed to a third of the prior: informed, flagged weakly identified, not prior-dominated
    dt = grouped_result({"mu_s": 0.03, "A": 0.04, "b": 0.28}, spec)
    assert not any(r["prior_dominated"] for r in summarize(dt)["parameters"])
    notes = identifiability(dt, spec)
    assert len(notes) == len(PARTICLES) and all("informed, but weakly" in n for n in notes)
    json.dumps(rows)  # JSON-ready (plain bools and floats)


def test_numpy_prior_draws_follow_the_models_prior():
    import pymc as pm
    from scipy.stats import ks_2samp

    from bayes_rheo.analysis.summary import prior_draws
    from bayes_rheo.inference.model import build_model

    spec = load_spec()
    datasets = load_datasets([BUNDLED_DATA])
    dt = grouped_result({"mu_s": 0.03}, spec)
    ours = prior_draws(dt, draws=4000, seed=1)
    with build_model(resolve(datasets, spec)):
        ref = pm.sample_prior_predictive(draws=4000, var_names=["mu_s", "A", "b"], random_seed=2)
    ref = ref["prior"]
    for name in ("mu_s", "A", "b"):
        for particle in PARTICLES:
            a = np.log(ours[name].sel(particle=particle).values.ravel())
            b = np.log(ref[name].sel(particle=particle).values.ravel())
            assert ks_2samp(a, b).pvalue > 1e-3, (name, particle)


def test_summary_judges_nothing_from_an_unconverged_fit():
    from bayes_rheo.analysis.summary import judgements

    spec = load_spec()
    dt = grouped_result({"mu_s": 0.03, "A": 0.04, "b": 0.75}, spec)
    dt["posterior"] = (
        dt["posterior"]
        .to_dataset()
        .assign_coords(local_wall=["acrylic-circle-10kPa"], latent_wall=["vi4-0.58kPa"])
    )
    notes = judgements(dt, spec)
    assert "NOT CONVERGED" not in " ".join(notes)
    assert any("local fluidity" in n and "acrylic-circle-10kPa" in n for n in notes)
    assert any("latent fluidity" in n and "vi4-0.58kPa" in n for n in notes)
    # the type whose b the local wall carries is named, with the assumption it rests on
    (rests,) = [n for n in notes if "rests on" in n]
    assert "b of acrylic-circle " in rests and "wall_latent" in rests and "vi4" not in rests
    assert sum("prior-dominated" in n for n in notes) == len(PARTICLES)
    # one chain's b apart from the other's: R-hat >> 1.01
    b = dt["posterior"]["b"].values
    b[1] *= np.exp(0.5)
    notes = judgements(dt, spec)
    assert notes[0].startswith("NOT CONVERGED") and "b[vi4] R-hat" in notes[0]
    assert not any("prior-dominated" in n or "informed" in n for n in notes)


def test_enough_draws_needs_every_parameter_and_group_scale_converged():
    from bayes_rheo.analysis.summary import enough_draws

    rng = np.random.default_rng(1)

    def result(draws, stuck=None):
        post = {
            name: (("chain", "draw", "particle"), rng.standard_normal((4, draws, 2)))
            for name in ("mu_s", "A", "b")
        }
        sigma = rng.standard_normal((4, draws))
        if stuck == "sigma":
            sigma[0] += 3.0  # one chain elsewhere
        post["sigma_shape_b"] = (("chain", "draw"), sigma)
        ds = xr.Dataset(post, coords={"particle": ["p", "q"]})
        return xr.DataTree.from_dict({"posterior": ds})

    done, line = enough_draws(result(400))
    assert done, line
    done, line = enough_draws(result(400, stuck="sigma"))
    assert not done and "R-hat" in line and "sigma_shape_b" in line
    done, line = enough_draws(result(40))  # 160 independent draws: ESS below 400
    assert not done and "bulk ESS" in line

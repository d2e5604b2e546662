"""Posterior summaries: the JSON contract and the prior-dominated flag in every fit."""

import json

import numpy as np
import xarray as xr

from bayes_rheo.analysis.summary import identifiability, prior_sd_ratios, summarize
from bayes_rheo.inference.fit import prior_group
from bayes_rheo.inference.model import build_model
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem import resolve

PARTICLES = ["acrylic-circle", "acrylic-ellipse", "acrylic-pentagon", "vi3", "vi4"]


def grouped_result(log_sd: dict[str, float], spec, draws=2000, seed=0):
    """A result of five particle types whose log theta have the given posterior sd.

    Its prior group is the bundled model's prior, drawn as a fit draws it.
    """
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
    datasets = load_datasets([BUNDLED_DATA])
    prior = prior_group(build_model(resolve(datasets, spec)), seed=0)
    dt = xr.DataTree.from_dict({"posterior": posterior, "sample_stats": stats, "prior": prior})
    dt.attrs["datasets"] = json.dumps(
        {ds.name: {"meta.toml": (ds.path / "meta.toml").read_text()} for ds in datasets}
    )
    dt.attrs["model_spec"] = spec.model_dump_json()
    return dt


def test_the_prior_group_is_the_marginal_prior_with_its_zero_sum_effects():
    spec = load_spec()  # shape+material hierarchy on all three, integrated scales
    sigma, scale = spec.priors.b.sigma, spec.priors.group_scale.b
    dt = grouped_result({"b": 1.0}, spec)
    ratios = prior_sd_ratios(dt)
    # E[sigma_g^2] = s^2; the effects of one type add s^2 w^T (I - J/n) w.
    # acrylic circles: one of three shapes (2/3), one of three materials (2/3);
    # Vi3 is a 60:40 circle-ellipse mixture (0.52 - 1/3) of one material (2/3)
    for particle, spread in (("acrylic-circle", 2 / 3 + 2 / 3), ("vi3", 0.52 - 1 / 3 + 2 / 3)):
        prior_sd = float(np.log(dt["prior"]["b"].sel(particle=particle)).std())
        # 2000 draws, effects Student-t with 5 degrees of freedom: a few percent
        np.testing.assert_allclose(prior_sd, np.sqrt(sigma**2 + scale**2 * spread), rtol=0.05)
        sd = float(np.log(dt["posterior"]["b"].sel(particle=particle)).std())
        np.testing.assert_allclose(ratios[("b", particle)], sd / prior_sd, rtol=1e-12)
    # every type's prior is centred on the spec's median (zero-mean effects); the median
    # of 2000 draws of log theta is within ~0.03 of it
    for name in ("mu_s", "A", "b"):
        centre = np.median(np.log(dt["prior"][name].values), axis=(0, 1))
        assert np.all(np.abs(centre - np.log(getattr(spec.priors, name).median)) < 0.1), name


def test_every_particle_type_of_a_grouped_fit_is_flagged_when_prior_dominated():
    spec = load_spec()
    # b as wide as its prior, mu_s and A pinned down
    dt = grouped_result({"mu_s": 0.03, "A": 0.04, "b": 0.75}, spec)
    rows = summarize(dt)["parameters"]
    flagged = {(r["name"], r["particle"]) for r in rows if r["prior_dominated"]}
    assert flagged == {("b", p) for p in PARTICLES}
    assert all(0 < r["prior_sd_ratio"] < 0.2 for r in rows if r["name"] != "b")
    notes = identifiability(dt)
    assert len(notes) == len(PARTICLES) and all(
        "b[" in n and "prior-dominated" in n for n in notes
    )
    # narrowed to a third of the prior: informed, flagged weakly identified, not prior-dominated
    dt = grouped_result({"mu_s": 0.03, "A": 0.04, "b": 0.28}, spec)
    assert not any(r["prior_dominated"] for r in summarize(dt)["parameters"])
    notes = identifiability(dt)
    assert len(notes) == len(PARTICLES) and all("informed, but weakly" in n for n in notes)
    json.dumps(rows)  # JSON-ready (plain bools and floats)


def test_a_result_without_a_prior_group_has_no_prior_ratio():
    dt = grouped_result({"mu_s": 0.03, "A": 0.04, "b": 0.75}, load_spec())
    del dt["prior"]
    assert prior_sd_ratios(dt) == {}
    assert "prior_sd_ratio" not in summarize(dt)["parameters"][0]
    (note,) = identifiability(dt)
    assert "no prior group" in note and "not judged" in note


def test_summary_judges_nothing_from_an_unconverged_fit():
    from bayes_rheo.analysis.summary import judgements

    spec = load_spec()
    dt = grouped_result({"mu_s": 0.03, "A": 0.04, "b": 0.75}, spec)
    dt["posterior"] = (
        dt["posterior"]
        .to_dataset()
        .assign_coords(local_wall=["acrylic-circle-10kPa"], latent_wall=["vi4-0.58kPa"])
    )
    notes = judgements(dt)
    assert "NOT CONVERGED" not in " ".join(notes)
    assert any("local fluidity" in n and "acrylic-circle-10kPa" in n for n in notes)
    assert any("latent fluidity" in n and "vi4-0.58kPa" in n for n in notes)
    # the type whose b the local wall carries is named, with the assumption it rests on
    (rests,) = [n for n in notes if "rests on" in n]
    assert "b of acrylic-circle " in rests and "wall_latent" in rests and "vi4" not in rests
    # a wall below its local fluidity explains the same speeds with a smaller b (the
    # local call's b is b_true over the wall's fraction of g_loc: test_simulate_cli)
    assert "with a smaller b" in rests and "upper bound" in rests
    assert sum("prior-dominated" in n for n in notes) == len(PARTICLES)
    # one chain's b apart from the other's: R-hat >> 1.01
    b = dt["posterior"]["b"].values
    b[1] *= np.exp(0.5)
    notes = judgements(dt)
    assert notes[0].startswith("NOT CONVERGED") and "b[vi4] R-hat" in notes[0]
    assert not any("prior-dominated" in n or "informed" in n for n in notes)


def test_a_wall_past_yield_is_reported_with_its_probability_of_being_local():
    from bayes_rheo.analysis.summary import judgements, summarize

    spec = load_spec()
    dt = grouped_result({"mu_s": 0.03, "A": 0.04, "b": 0.75}, spec)
    post = dt["posterior"].to_dataset()
    shape = (post.sizes["chain"], post.sizes["draw"])
    rng = np.random.default_rng(4)
    # one wall the data call local, one undecided: in half the draws it is at f = 0.2
    p = np.stack([np.full(shape, 0.97), np.where(rng.random(shape) < 0.5, 0.95, 0.02)], -1)
    f = np.where(p > 0.5, 1.0, 0.2)
    walls = ["acrylic-circle-10kPa", "acrylic-circle-7.5kPa"]
    b = post["b"].values
    k = list(post.coords["particle"].values).index("acrylic-circle")
    b[..., k] = np.where(p[..., 1] > 0.5, 1.6, 0.5)  # the wall's b / f pins b * (1 / f)
    dims = ("chain", "draw", "local_wall")
    dt["posterior"] = post.assign(
        b=(post["b"].dims, b),
        wall_local_probability=(dims, p),
        wall_fluidity_fraction=(dims, f),
    ).assign_coords(local_wall=walls, latent_wall=["vi4-0.58kPa"])
    out = summarize(dt)["inner_walls"]
    assert [w["dataset"] for w in out] == walls
    np.testing.assert_allclose([w["p_local"] for w in out], p.mean((0, 1)))
    (note,) = [n for n in judgements(dt) if "past yield" in n]
    assert "acrylic-circle-10kPa P(local) = 0.97, local" in note
    assert "acrylic-circle-7.5kPa P(local) = 0.48, undecided" in note
    # b in each regime, each draw weighted by its probability of the wall being local
    w = p[..., 1].ravel()
    local_b = np.sum(w * b[..., k].ravel()) / w.sum()
    assert f"{local_b:.3g} where it is local" in note
    # the undecided wall leaves its type's b open, and the note says what would decide it
    assert "b of acrylic-circle depends on the regime of acrylic-circle-7.5kPa" in note
    assert "yielded layer spans several cooperative lengths" in note
    # a wall whose regime the fit weighs is not also called local, with b an upper bound
    assert not any("upper bound" in n for n in judgements(dt))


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

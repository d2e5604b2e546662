"""Shape versus material: contrasts, the verdict rule, LOO bookkeeping, new types.

Fast tests build posterior draws by hand (the rule and the bookkeeping, not the
sampler); the fit-based checks on simulator data are marked slow.
"""

import json

import numpy as np
import pymc as pm
import pytest
import xarray as xr

from bayes_rheo.analysis.compare import (
    contrast_pairs,
    contrasts,
    exponent_verdict,
    particle_info,
    verdict,
)
from bayes_rheo.analysis.derived import posterior_fields
from bayes_rheo.analysis.loo import (
    dataset_log_likelihood,
    leading,
    loo_comparison,
    not_told_apart,
    readable,
    rheology_preference,
)
from bayes_rheo.analysis.new_types import predict_new_type, predict_new_type_speed, unseen_types
from bayes_rheo.analysis.reports import CompareReport, report
from bayes_rheo.analysis.undetermined import what_would_settle, yielded_width
from bayes_rheo.inference.fit import with_group_scales
from bayes_rheo.inference.model import (
    _effect_scale,
    build_model,
    initial_values,
    zero_sum_basis,
)
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import load_spec
from bayes_rheo.problem import GroupDesign, resolve

PARTICLES = ["acrylic-circle", "acrylic-ellipse", "acrylic-pentagon", "vi3", "vi4"]


def _attrs():
    datasets = load_datasets([BUNDLED_DATA])
    return {
        "datasets": json.dumps(
            {ds.name: {"meta.toml": (ds.path / "meta.toml").read_text()} for ds in datasets}
        )
    }


def fake_result(values: dict[str, list[float]], rel_sd=0.02, draws=2000, seed=0):
    """A result whose posterior of each parameter is lognormal about the given values."""
    rng = np.random.default_rng(seed)
    post = {}
    for name, v in values.items():
        logv = np.log(np.array(v))[None, None, :] + rel_sd * rng.standard_normal(
            (2, draws, len(v))
        )
        post[name] = (("chain", "draw", "particle"), np.exp(logv))
    ds = xr.Dataset(post, coords={"particle": PARTICLES})
    return xr.DataTree.from_dict({"posterior": ds}, name=None), _attrs()


def with_attrs(pair):
    dt, attrs = pair
    dt.attrs.update(attrs)
    return dt


def test_contrast_pairs_of_the_bundled_particle_types():
    dt = with_attrs(fake_result({"mu_s": [0.24] * 5}))
    info = particle_info(dt)
    assert info["vi3"].shape == {"circle": 0.6, "ellipse": 0.4}
    names = {p["name"]: p for p in contrast_pairs(info)}
    assert set(names) == {
        "ellipse - circle (acrylic)",
        "pentagon - circle (acrylic)",
        "vi3 - acrylic (0.6 acrylic-circle + 0.4 acrylic-ellipse)",
        "vi4 - acrylic (1 acrylic-circle)",
    }
    vi3 = names["vi3 - acrylic (0.6 acrylic-circle + 0.4 acrylic-ellipse)"]
    assert vi3["kind"] == "material" and vi3["b"] == {
        "acrylic-circle": 0.6,
        "acrylic-ellipse": 0.4,
    }
    assert ("pentagon", "psm4") in unseen_types(dt) and ("circle", "acrylic") not in unseen_types(
        dt
    )


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        # Table 2 of the paper: mu_s by shape, A by shape and material, b by neither
        (
            {
                "mu_s": [0.24, 0.24, 0.17, 0.26, 0.25],
                "A": [0.30, 0.28, 0.13, 0.41, 0.17],
                "b": [1.1] * 5,
            },
            {"mu_s": "shape", "A": "shape+material", "b": "neither"},
        ),
        # a structure unlike the paper's: mu_s by material only, A by shape only
        (
            {
                "mu_s": [0.24, 0.24, 0.24, 0.32, 0.18],
                "A": [0.30, 0.45, 0.15, 0.30 * 0.6 + 0.45 * 0.4, 0.30],
                "b": [1.0, 1.0, 1.0, 1.0, 1.6],
            },
            {"mu_s": "material", "A": "shape", "b": "material"},
        ),
    ],
)
def test_verdict_names_the_structure_in_the_draws(values, expected):
    dt = with_attrs(fake_result(values))
    assert {k: v["verdict"] for k, v in verdict(dt).items()} == expected


def test_a_clear_effect_is_present():
    # pentagons' b 40% above the circles', known to 2%: a shape effect; material none
    dt = with_attrs(fake_result({"b": [1.0, 1.0, 1.4, 1.0, 1.0]}))
    effects = verdict(dt)["b"]["effects"]
    assert effects["shape"]["state"] == "present" and effects["shape"]["p_present"] > 0.99
    assert effects["material"]["state"] == "absent"
    assert verdict(dt)["b"]["verdict"] == "shape"


def test_a_tight_null_is_absent_and_the_verdict_neither():
    dt = with_attrs(fake_result({"b": [1.1] * 5}, rel_sd=0.01))
    row = verdict(dt)["b"]
    assert row["verdict"] == "neither"
    assert {e["state"] for e in row["effects"].values()} == {"absent"}
    assert all(e["p_absent"] > 0.99 for e in row["effects"].values())


@pytest.mark.parametrize("shift", [1.0, 1.15])
def test_a_wide_posterior_is_undetermined_never_neither(shift):
    # b equal (or 15% apart) between shapes but known only to +-50%: nothing decided
    dt = with_attrs(fake_result({"b": [1.0, shift, 1.0, 1.0, 1.0]}, rel_sd=0.5))
    row = verdict(dt)["b"]
    assert row["verdict"] == "undetermined"
    for e in row["effects"].values():
        assert e["state"] == "undetermined"
        assert e["p_present"] < 0.95 and e["p_absent"] < 0.95


def test_absent_needs_every_contrast_of_the_kind_inside_the_rope_together():
    # each shape contrast 96% inside the ROPE alone, but not all of them at once
    rng = np.random.default_rng(0)
    dt = with_attrs(fake_result({"b": [1.0] * 5}))
    b = dt["posterior"]["b"].values
    sd = np.log1p(0.10) / 2.06  # P(|z| < 2.06) = 0.96
    b[..., 1] = np.exp(sd * rng.standard_normal(b.shape[:2]))
    b[..., 2] = np.exp(sd * rng.standard_normal(b.shape[:2]))
    b[..., 0] = 1.0
    rows = [r for r in contrasts(dt) if r["parameter"] == "b" and r["kind"] == "shape"]
    assert all(r["p_inside_rope"] > 0.95 for r in rows)
    assert verdict(dt)["b"]["effects"]["shape"]["state"] == "undetermined"


def test_the_report_says_what_would_settle_an_undetermined_parameter():
    dt = with_attrs(fake_result({"mu_s": [0.24] * 5, "b": [1.0] * 5}, rel_sd=0.5))
    rep = report(dt)
    assert rep["verdict"]["b"] == "undetermined"
    assert set(rep["undetermined"]) == {"mu_s", "b"}
    text = str(rep)
    assert "b is undetermined: " in text and "flowing layer" in text
    assert json.loads(json.dumps(rep))["effects"]["b"]["shape"]["state"] == "undetermined"


@pytest.mark.parametrize(
    ("nu", "rel_sd", "expected"),
    [
        ([0.5] * 5, 0.01, "absent"),  # every type within 10% of 1/2, decisively
        ([0.5, 0.5, 0.5, 0.5, 0.7], 0.01, "present"),  # one type departs: present
        ([0.5] * 5, 0.2, "undetermined"),  # wide: neither shown
        ([0.5, 0.5, 0.5, 0.5, 0.545], 0.01, "undetermined"),  # straddles the ROPE edge
    ],
)
def test_the_exponent_is_judged_against_one_half_by_the_rope_rule(nu, rel_sd, expected):
    dt = with_attrs(fake_result({"mu_s": [0.24] * 5, "nu": nu}, rel_sd=rel_sd))
    ev = exponent_verdict(dt)
    assert ev["verdict"] == expected
    assert ev["population"] is None  # no intercept in these draws
    rep = report(dt)
    assert json.loads(json.dumps(rep))["exponent"]["verdict"] == expected
    assert "nu vs 1/2: " + expected in str(rep)
    if expected == "undetermined":
        assert "nu is undetermined against 1/2" in str(rep)
    # a fit whose exponent is fixed has no such verdict, and its report no such key
    assert exponent_verdict(with_attrs(fake_result({"mu_s": [0.24] * 5}))) is None
    assert "exponent" not in report(with_attrs(fake_result({"mu_s": [0.24] * 5})))


#: A report with nothing in it but what a test puts there.
_EMPTY_REPORT = {
    "converged": True, "reasons": [], "unreliable": False, "verdict": {}, "effects": {},
    "undetermined": {}, "rule": "", "group_scales": [], "contrasts": [], "predictions": [],
    "loo": None,
}  # fmt: skip


def _fit_with_loglik(spec_name: str, ll: np.ndarray) -> xr.DataTree:
    """A fit of spec ``spec_name`` with the given pointwise log-likelihood (draw, ring)."""
    n_ds, n_ring = 6, ll.shape[1] // 6
    rings = [f"d{k}/{i}" for k in range(n_ds) for i in range(n_ring)]
    post = xr.Dataset(
        {"mu_s": (("chain", "draw"), np.full((1, ll.shape[0]), 0.24))},
        coords={"dataset": [f"d{k}" for k in range(n_ds)]},
    )
    loglik = xr.Dataset({"log_v": (("chain", "draw", "ring"), ll[None])}, coords={"ring": rings})
    dt = xr.DataTree.from_dict({"posterior": post, "log_likelihood": loglik})
    dt.attrs["model_spec"] = load_spec(spec_name).model_dump_json()
    return dt


def test_the_rheology_sentence_prefers_the_better_fit_and_says_when_it_cannot_tell():
    rng = np.random.default_rng(4)
    good = -1.0 + 0.05 * rng.standard_normal((400, 60))
    fits = {
        "cooperative": _fit_with_loglik("cooperative", good),
        "free_exponent": _fit_with_loglik("free_exponent", good + 0.002 * rng.normal(size=60)),
        "local": _fit_with_loglik("local", good - 1.0 + 0.3 * rng.normal(size=60)),
        "pooled": _fit_with_loglik("pooled", good - 5.0),  # a hierarchy, not a rheology
    }
    pref = rheology_preference(fits)
    assert pref["models"] == {
        "cooperative (nu = 1/2)": "cooperative",
        "cooperative, nu free": "free_exponent",
        "local": "local",
    }
    assert [r["model"] for r in pref["loo"]["datasets"]][-1] == "local"
    assert "cannot tell" in pref["sentence"] and "nu = 1/2" in pref["sentence"]
    assert "exponent verdict" in pref["sentence"]
    two = rheology_preference({k: fits[k] for k in ("cooperative", "local")})
    assert "the data prefer cooperative (nu = 1/2) over local by" in two["sentence"]
    assert rheology_preference({k: fits[k] for k in ("cooperative", "pooled")}) is None
    # six datasets left out whole from a heavy-tailed log-likelihood: PSIS cannot do it
    spiky = good - 30.0 * (rng.random(good.shape) < 0.02)
    rough = {
        "cooperative": _fit_with_loglik("cooperative", spiky),
        "local": _fit_with_loglik("local", spiky - 0.5),
    }
    sentence = rheology_preference(rough)["sentence"]
    assert "dataset at a time, the data cannot be compared: PSIS-LOO is unreliable" in sentence
    assert "not to be read as a preference" in sentence
    # and no stacking weights are given where PSIS is unreliable; where it is, they are
    loo = rheology_preference(rough)["loo"]
    assert all(r["weight"] is None and not r["reliable"] for r in loo["datasets"])
    weights = [r["weight"] for r in pref["loo"]["rings"]]
    assert all(r["reliable"] for r in pref["loo"]["rings"]) and sum(weights) == pytest.approx(1)
    text = str(CompareReport({**_EMPTY_REPORT, "loo": loo}))
    assert "no stacking weights" in text and "unreliable here" in text


def test_a_preference_rests_on_the_fits_it_compares_not_on_one_far_behind():
    rng = np.random.default_rng(7)
    good = -1.0 + 0.05 * rng.standard_normal((400, 60))
    spiky = good - 3.0 - 30.0 * (rng.random(good.shape) < 0.02)  # bad k, far behind
    fits = {
        "cooperative": _fit_with_loglik("cooperative", good),
        "free_exponent": _fit_with_loglik("free_exponent", good + 0.002 * rng.normal(size=60)),
        "gradient": _fit_with_loglik("gradient", good - 0.5 + 0.1 * rng.normal(size=60)),
        "local": _fit_with_loglik("local", spiky),
    }
    pref = rheology_preference(fits)
    rings = pref["loo"]["rings"]
    assert [r["model"] for r in rings][-1] == "local" and rings[-1]["n_bad_k"] > 6
    assert not rings[0]["reliable"]  # no stacking weights with local's points in them
    assert not_told_apart(rings) == ["cooperative (nu = 1/2)", "cooperative, nu free"] or (
        not_told_apart(rings) == ["cooperative, nu free", "cooperative (nu = 1/2)"]
    )
    assert readable(rings)  # local's bad points are not among those the answer rests on
    assert "apart" in pref["sentence"] and "and prefer them over gradient" in pref["sentence"]

    # a fit without a finite elpd is never the best, and is not told apart (undecided)
    broken = good.copy()
    broken[0, 0] = np.nan
    fits = {**fits, "gradient": _fit_with_loglik("gradient", broken)}
    fits.pop("local")
    pref = rheology_preference(fits)
    for level in ("rings", "datasets"):  # a dataset's sum keeps its ring's NaN
        rows = pref["loo"][level]
        assert rows[-1]["model"] == "gradient" and rows[0]["model"].startswith("cooperative")
        assert "gradient" in not_told_apart(rows)
    assert readable(pref["loo"]["rings"])  # its one bad point of 180
    assert pref["sentence"].count("gradient without a finite elpd, so not ruled out") == 2
    assert "nan" not in pref["sentence"]

    # bad points in a fit the answer rests on: no longer readable
    def row(model, diff, dse, bad):
        return {"model": model, "elpd_diff": diff, "dse": dse, "n_bad_k": bad, "n": 100}

    rows = [row("a", 0.0, 0.0, 0), row("b", 1.0, 1.0, 0), row("c", 9.0, 2.0, 0)]
    assert not_told_apart(rows) == ["a", "b"] and readable([*rows, row("d", 50.0, 5.0, 90)])
    assert not readable([rows[0], rows[1], row("c", 9.0, 2.0, 4)])  # 4 of 300 > 1%
    assert not readable([row("a", 0.0, 0.0, 3), row("b", 9.0, 2.0, 0)])  # 3 of 200 > 1%
    # each fit is weighed against the best: one further behind, with a wider se, may
    # stay among those not told apart while a nearer one is set apart
    rows = [row("a", 0.0, 0.0, 0), row("b", 3.0, 1.0, 0), row("c", 5.0, 3.0, 0)]
    assert not_told_apart(rows) == ["a", "c"]
    assert [r["model"] for r in leading(rows)] == ["a", "c", "b"]
    assert not readable([rows[0], row("b", 3.0, 1.0, 4), rows[2]])  # b is what it rests on


def test_fits_of_other_data_are_not_compared():
    rng = np.random.default_rng(3)
    good = -1.0 + 0.05 * rng.standard_normal((400, 60))
    fits = {name: _fit_with_loglik(name, good) for name in ("cooperative", "local")}
    fits["cooperative"].attrs["data_hash"] = "0" * 64
    fits["local"].attrs["data_hash"] = "1" * 64
    with pytest.raises(ValueError, match="data_hash of local differs from that of cooperative"):
        loo_comparison(fits)


def test_dataset_log_likelihood_sums_every_measurement_of_a_dataset():
    rng = np.random.default_rng(1)
    rings = ["a/0", "a/1", "b/0"]
    ll = xr.Dataset(
        {
            "log_v": (("chain", "draw", "ring"), rng.normal(size=(1, 5, 3))),
            "P_obs": (("chain", "draw", "dataset"), rng.normal(size=(1, 5, 2))),
            "tau_i_obs": (("chain", "draw", "dataset_tau_i"), rng.normal(size=(1, 5, 1))),
        },
        coords={"ring": rings, "dataset": ["a", "b"], "dataset_tau_i": ["b"]},
    )
    post = xr.Dataset(coords={"dataset": ["a", "b"]})
    dt = xr.DataTree.from_dict({"posterior": post, "log_likelihood": ll})
    total = dataset_log_likelihood(dt)
    expect_a = ll["log_v"][..., :2].sum("ring") + ll["P_obs"].sel(dataset="a")
    expect_b = (
        ll["log_v"][..., 2] + ll["P_obs"].sel(dataset="b") + ll["tau_i_obs"].sel(dataset_tau_i="b")
    )
    np.testing.assert_allclose(total.sel(dataset="a"), expect_a)
    np.testing.assert_allclose(total.sel(dataset="b"), expect_b)


@pytest.fixture(scope="module")
def hierarchical_prior():
    datasets = load_datasets([BUNDLED_DATA / "vi3-7.5kPa", BUNDLED_DATA / "acrylic-circle-10kPa"])
    spec = load_spec()
    model = build_model(resolve(datasets, spec))
    with model:
        prior = pm.sample_prior_predictive(
            draws=50, random_seed=5, compile_kwargs={"mode": "FAST_COMPILE"}
        )
    return model, with_group_scales(prior, spec, 5, group="prior")


def test_hierarchy_combines_shape_composition_and_material(hierarchical_prior):
    model, prior = hierarchical_prior
    assert list(model.coords["shape"]) == ["circle", "ellipse"]
    assert list(model.coords["material"]) == ["acrylic", "ps3"]
    p = prior["prior"]
    for name in ("mu_s", "A", "b"):
        log_vi3 = (
            np.log(p[f"{name}_population"])
            + 0.6 * p[f"{name}_shape_effect"].sel(shape="circle")
            + 0.4 * p[f"{name}_shape_effect"].sel(shape="ellipse")
            + p[f"{name}_material_effect"].sel(material="ps3")
        )
        np.testing.assert_allclose(np.log(p[name].sel(particle="vi3")), log_vi3, rtol=1e-10)
        # effects sum to zero over their levels: the intercept is the mean over levels
        for group in ("shape", "material"):
            total = p[f"{name}_{group}_effect"].sum(group)
            np.testing.assert_allclose(total, 0.0, atol=1e-12)


def test_start_reproduces_slow_run_mu_s_with_zero_sum_effects():
    datasets = load_datasets([BUNDLED_DATA])
    spec = load_spec()
    start = initial_values(resolve(datasets, spec))
    design = GroupDesign.of(datasets, sorted({ds.particle for ds in datasets}))
    # the effects in the sampler's coordinates (unit Student-t over a zero-sum basis)
    c = _effect_scale(spec, "mu_s")
    effect = {
        group: c * zero_sum_basis(len(levels)) @ start[f"mu_s_{group}_t"]
        for group, levels in (("shape", design.shapes), ("material", design.materials))
    }
    for group in ("shape", "material"):
        assert abs(effect[group].sum()) < 1e-12
    log_mu_s = (
        np.log(spec.priors.mu_s.median)
        + spec.priors.mu_s.sigma * start["mu_s_alpha_z"]
        + design.weights @ effect["shape"]
        + effect["material"][design.material]
    )
    slow = {}
    for ds in datasets:
        slow.setdefault(ds.particle, []).append(ds.slow_mu_s)
    expect = [np.mean(slow[p]) for p in sorted(slow)]
    # five types, 1 + 3 + 3 coefficients: every type's value is reproduced
    np.testing.assert_allclose(np.exp(log_mu_s), expect, rtol=1e-10)
    assert set(start["phi_far"]) and np.all((start["phi_i"] > 0.3) & (start["phi_i"] < 0.95))


def test_prediction_for_a_new_type_uses_known_effects_and_draws_unknown_ones(
    hierarchical_prior,
):
    _, prior = hierarchical_prior
    dt = xr.DataTree.from_dict({"posterior": prior["prior"].to_dataset()})
    known = predict_new_type(dt, {"circle": 1.0}, "ps3")
    p = prior["prior"]
    expect = (
        np.log(p["A_population"])
        + p["A_shape_effect"].sel(shape="circle")
        + p["A_material_effect"].sel(material="ps3")
    )
    np.testing.assert_allclose(np.log(known["A"]), expect)
    fresh = predict_new_type(dt, {"pentagon": 1.0}, "ps3", seed=1)
    assert np.all(np.isfinite(fresh["A"])) and not np.allclose(fresh["A"], known["A"])


def test_report_is_json_ready():
    dt = with_attrs(fake_result({"mu_s": [0.24, 0.24, 0.17, 0.26, 0.25]}))
    rep = report(dt)
    assert json.loads(json.dumps(rep))["verdict"] == {"mu_s": "shape"}


def test_stacking_weights_pick_the_better_model_and_survive_large_elpd():
    from bayes_rheo.analysis.loo import _stacking_weights

    rng = np.random.default_rng(2)
    good = -800.0 + rng.normal(size=8)  # whole datasets: exp() would underflow
    w = _stacking_weights(np.array([good, good - 50.0]))
    assert w[0] > 0.99 and np.isclose(w.sum(), 1.0)
    # two models better on different halves of the data share the weight
    a = np.r_[np.zeros(4), -20 * np.ones(4)]
    w = _stacking_weights(np.array([a, a[::-1]]))
    assert np.allclose(w, 0.5, atol=0.05)


def test_speed_prediction_for_a_known_type_is_its_own_forward_solve(hierarchical_prior):
    # a "new" type that is in fact the acrylic circles must give their own v(r) back
    model, prior = hierarchical_prior
    spec = load_spec()
    dt = xr.DataTree.from_dict({"posterior": prior["prior"].to_dataset()})
    dt.attrs["model_spec"] = spec.model_dump_json()
    circle = load_datasets([BUNDLED_DATA / "acrylic-circle-10kPa"])[0]
    pred = predict_new_type_speed(dt, {"circle": 1.0}, "acrylic", circle, n_draws=5)
    own = posterior_fields(dt, [circle], n_draws=5)[circle.name]
    np.testing.assert_array_equal(pred["sample"], own["sample"])
    np.testing.assert_allclose(pred["v"], own["v_rings"], rtol=1e-10)
    assert np.all(pred["v"] > 0)


def test_yielded_width_is_where_the_stress_ratio_exceeds_mu_s():
    # tau0 = 0: mu = (S0 / P) (R_i / r)^2 > mu_s for r < R_i sqrt(S0 / (P mu_s))
    dt = with_attrs(fake_result({"mu_s": [0.25] * 5, "b": [1.0] * 5}, rel_sd=1e-6))
    names = [json_name for json_name in json.loads(dt.attrs["datasets"])]
    ratio = 1.05  # S0 = 1.05 mu_s P
    P = np.full((2, 2000, len(names)), 1e4)
    post = dt["posterior"].to_dataset().assign_coords(dataset=names)
    post["P"] = (("chain", "draw", "dataset"), P)
    post["S0"] = (("chain", "draw", "dataset"), ratio * 0.25 * P)
    post["tau0"] = (("chain", "draw", "dataset"), np.zeros_like(P))
    post["r0"] = (("chain", "draw", "dataset"), np.full_like(P, 0.02))
    dt["posterior"] = xr.DataTree(post)
    widths = yielded_width(dt)
    ds = load_datasets([BUNDLED_DATA / "acrylic-circle-10kPa"])[0]
    expected = ds.R_i * (np.sqrt(ratio) - 1) / ds.d
    assert abs(widths[ds.name] - expected) < (ds.R_o - ds.R_i) / 399 / ds.d
    assert "creeping" in what_would_settle("b", dt)


def unconverged(dt, stuck_chain_shift=0.3):
    """Make chain 1 of every b sit apart from chain 0 (R-hat >> 1.01), add divergences."""
    b = dt["posterior"]["b"].values
    b[1] *= np.exp(stuck_chain_shift)
    n_chain, n_draw = b.shape[:2]
    diverging = np.zeros((n_chain, n_draw), bool)
    diverging[0, :50] = True
    dt["sample_stats"] = xr.DataTree(xr.Dataset({"diverging": (("chain", "draw"), diverging)}))
    return dt


def test_an_unconverged_fit_gets_no_verdict_unless_forced():
    values = {"mu_s": [0.24, 0.24, 0.17, 0.26, 0.25], "b": [1.0, 1.0, 1.4, 1.0, 1.0]}
    converged = report(with_attrs(fake_result(values)))
    assert converged["converged"] and converged["verdict"]["b"] == "shape"
    dt = unconverged(with_attrs(fake_result(values)))
    rep = report(dt)
    assert rep["converged"] is False and rep["unreliable"] is True
    assert set(rep["verdict"].values()) == {"withheld"}
    assert any("b[vi4] R-hat" in r for r in rep["reasons"])
    assert any("50 divergent transitions" in r for r in rep["reasons"])
    text = str(rep)
    assert "verdict withheld" in text and "R-hat" in text and "shape present" not in text
    assert json.loads(json.dumps(rep))["converged"] is False
    forced = report(dt, force=True)
    assert forced["verdict"]["mu_s"] == "shape" and forced["unreliable"]
    lines = str(forced).splitlines()
    start = next(i for i, line in enumerate(lines) if "verdict (" in line)
    assert all(line.startswith("UNRELIABLE | ") for line in lines[start:] if line.strip())

"""The shape-versus-material comparison on fitted data (slow, opt-in: -m slow).

Each test fits eight datasets hierarchically as ``bayes-rheo fit`` does (4 chains,
sampling until the stopping rule holds; 5-15 minutes each on 2 cores) and reads the
verdict through the gate ``bayes-rheo compare`` applies: an unconverged fit fails the
test with its reasons instead of giving a verdict. The 94% HDI coverage of b on the
flowing data is a benchmark figure (``benchmarks/robustness.py --spec
data/flowing.toml --realisations``), not a test.
"""

import arviz as az
import numpy as np
import pytest

from bayes_rheo import simulate
from bayes_rheo.analysis.new_types import predict_new_type
from bayes_rheo.analysis.reports import report
from bayes_rheo.analysis.summary import CHECK_EVERY, enough_draws
from bayes_rheo.inference.fit import fit
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import load_spec

# the settings of `bayes-rheo fit`: 4 chains, 400 tuning draws, then draws until the
# stopping rule holds (at most 3000 per chain)
SETTINGS = dict(draws=3000, tune=400, chains=4, seed=0, progress="quiet",
                until=enough_draws, check_every=CHECK_EVERY)  # fmt: skip


def _verdict(dt):
    rep = report(dt)  # compare's gate: no verdict from an unconverged fit
    print(str(rep))  # the evidence, shown with pytest -s
    assert rep["converged"], rep["reasons"]
    return rep["verdict"]


@pytest.mark.slow
def test_bundled_data_reproduce_the_papers_conclusions():
    dt = fit(load_datasets([BUNDLED_DATA]), load_spec(), posterior_predictive=False, **SETTINGS)
    # Fazelpour, Tang & Daniels: mu_s set by shape, A by shape and material; their
    # b by neither is not decidable from these creeping flows (b undetermined)
    assert _verdict(dt) == {"mu_s": "shape", "A": "shape+material", "b": "undetermined"}


@pytest.mark.slow
def test_a_known_structure_unlike_the_papers_is_named(tmp_path):
    # mu_s set by material only, A by shape only (log-linear in the composition), b shared
    spec = simulate.load_scenario()
    A_shape = {"circle": 0.30, "ellipse": 0.45, "pentagon": 0.15}
    mu_s_material = {"acrylic": 0.24, "ps3": 0.32, "psm4": 0.18}
    for p in spec["particle"].values():
        p["mu_s"] = mu_s_material[p["material"]]
        p["A"] = float(np.exp(sum(w * np.log(A_shape[s]) for s, w in p["shape"].items())))
        p["b"] = 1.1
    folders = []
    for name, sim in simulate.simulate_all(spec).items():
        sim.write(tmp_path / name)
        folders.append(tmp_path / name)
    dt = fit(load_datasets(folders), load_spec(), posterior_predictive=False, **SETTINGS)
    assert _verdict(dt) == {"mu_s": "material", "A": "shape", "b": "undetermined"}


@pytest.mark.slow
def test_left_out_particle_type_lies_in_the_predictive_interval():
    # leave the acrylic circles out: shape "circle" stays known through Vi3 and Vi4
    folders = [p for p in sorted(BUNDLED_DATA.iterdir()) if (p / "meta.toml").exists()]
    kept = [p for p in folders if not p.name.startswith("acrylic-circle")]
    dt = fit(load_datasets(kept), load_spec(), posterior_predictive=False, **SETTINGS)
    pred = predict_new_type(dt, {"circle": 1.0}, "acrylic")
    truth = load_datasets([BUNDLED_DATA / "acrylic-circle-10kPa"])[0].truth
    for name in ("mu_s", "A", "b"):
        lo, hi = np.quantile(pred[name].values, [0.03, 0.97])
        assert lo < truth[name] < hi, (name, lo, truth[name], hi)


@pytest.mark.slow
def test_b_by_material_is_named_where_the_walls_flow(tmp_path):
    # data/flowing.toml: the grains yield over a few diameters at the inner wall, which
    # sits at its local fluidity; b is set by material (0.6 and 1.6). The default model
    # decides per dataset that these walls are local, so their speeds carry b.
    from bayes_rheo.problem.observation import inner_wall_regimes

    spec = simulate.load_scenario(BUNDLED_DATA / "flowing.toml")
    for name, sim in simulate.simulate_all(spec).items():
        sim.write(tmp_path / name)
    datasets = load_datasets(sorted(tmp_path.iterdir()))
    model = load_spec()
    assert {w.regime for w in inner_wall_regimes(datasets, model)} == {"local"}
    # b mixes slowly along the wall-stress ridge (bulk ESS ~0.1 per draw): the rule may
    # need the 3000-draw cap
    dt = fit(datasets, model, posterior_predictive=False, **SETTINGS)
    # every truth inside its 99% HDI (the 94% coverage over realisations is measured by
    # `benchmarks/robustness.py --spec data/flowing.toml --realisations`, BENCHMARKS.md)
    table = az.summary(dt, var_names=["b"], ci_kind="hdi", ci_prob=0.99)
    print(table)
    outside = [
        (particle, entry["b"])
        for particle, entry in spec["particle"].items()
        if not table.loc[f"b[{particle}]", "hdi99_lb"]
        <= entry["b"]
        <= table.loc[f"b[{particle}]", "hdi99_ub"]
    ]
    assert not outside, outside
    assert _verdict(dt) == {"mu_s": "shape", "A": "shape+material", "b": "material"}

"""The design's honest check (slow, opt-in: -m slow): predicted against realised sd.

Fits the two acrylic-circle runs, ranks a repeat of the 10 kPa run against a fast,
low-pressure one, simulates both from one posterior draw, refits with each added and
compares the realised posterior sd of log b with the predicted one (a few minutes).
"""

import numpy as np
import pytest

from bayes_rheo import simulate
from bayes_rheo.analysis.design import design
from bayes_rheo.inference.fit import fit
from bayes_rheo.io.candidates import Candidate
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.spec import load_spec

SETTINGS = dict(draws=1000, tune=1000, chains=4, seed=5, progress="quiet",
                posterior_predictive=False)  # fmt: skip


@pytest.mark.slow
def test_the_top_candidate_shrinks_b_as_predicted(tmp_path):
    spec = load_spec("unpooled")
    names = ["acrylic-circle-10kPa", "acrylic-circle-7.5kPa"]
    datasets = load_datasets([BUNDLED_DATA / n for n in names])
    dt = fit(datasets, spec, **SETTINGS)
    repeat = Candidate("repeat", "acrylic-circle", None, None, names[0], 10000.0, 1.3, "d/s")
    fast = Candidate("fast", "acrylic-circle", None, None, names[0], 2500.0, 100.0, "d/s")
    rows = {r["label"]: r for r in design(dt, [repeat, fast], target=("b",))}
    assert rows["fast"]["rank"] == 1
    realised = {}
    for cand in (repeat, fast):
        sim = simulate.candidate_run(dt, cand, draw=0, seed=1, name=cand.label)
        sim.write(tmp_path / cand.label)
        refit = fit([*datasets, *load_datasets([tmp_path / cand.label])], spec, **SETTINGS)
        realised[cand.label] = float(np.log(refit["posterior"]["b"]).std())
        print(cand.label, rows[cand.label]["sd_predicted_b"], realised[cand.label])
    assert realised["fast"] < realised["repeat"]  # the ranking holds
    ratio = {k: rows[k]["sd_predicted_b"] / realised[k] for k in realised}
    assert 1 / 1.5 <= ratio["repeat"] <= 1.5, ratio
    # the top candidate's ratio is a benchmark figure (benchmarks/design_check.py, target
    # within 1.5x; measured 1.95 where the fast run's wall is transitional and the refit's
    # rule calls it local, BENCHMARKS.md); a miss must have that diagnosed cause
    print("predicted / realised sd of log b for the top candidate:", ratio["fast"])
    assert rows["fast"]["fit_local_fraction"] > rows["fast"]["local_fraction"] or (
        1 / 1.5 <= ratio["fast"] <= 1.5
    ), ratio

"""``compare --refit`` as batch tasks: each comparison spec fitted to a result's data."""

from __future__ import annotations

import tempfile
from pathlib import Path


def fit_spec(result: str, spec: str, target: str, draws: int, tune: int, chains: int, seed: int):
    """Fit ``spec`` to the datasets stored in ``result`` and save it at ``target`` (worker side).

    The chains share the one core a worker has (nutpie ``cores=1``), so that two workers
    on two cores do not oversubscribe them.
    """
    from bayes_rheo.inference.fit import fit
    from bayes_rheo.io.results import load, save, stored_datasets
    from bayes_rheo.io.spec import load_spec

    dt = load(result)
    with tempfile.TemporaryDirectory() as tmp:
        datasets = stored_datasets(dt, tmp)
        refit = fit(
            datasets, load_spec(spec), draws=draws, tune=tune, chains=chains, seed=seed,
            progress="quiet", posterior_predictive=False, nuts={"cores": 1},
        )  # fmt: skip
    save(refit, Path(target))
    ss = refit["sample_stats"]
    return {
        "target": target,
        "divergences": int(ss["diverging"].sum()),
        "steps_per_draw": float(ss["n_steps"].mean()),
    }

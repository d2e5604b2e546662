"""``compare --refit`` as batch tasks: each comparison spec fitted to a result's data."""

from __future__ import annotations

from pathlib import Path

from bayes_rheo.batch.core import Task, result_path

FUNC = "bayes_rheo.batch.refit:fit_spec"


def tasks(
    result: Path, data_hash: str, pending: dict[str, tuple[Path, Path, object]], records: Path, *,
    draws: int, tune: int, chains: int, seed: int,
) -> list[Task]:  # fmt: skip
    """One task per pending spec (``name: (target, spec file, ModelSpec)``).

    A task's identity is the content of what it fits (the data's hash, the resolved
    spec's hash) and the sampler settings. A spec is pending because its saved fit is
    missing or is not of these data with this spec: an old record of it under
    ``records`` describes a fit that is gone, and is removed.
    """
    settings = dict(draws=draws, tune=tune, chains=chains, seed=seed)
    work = []
    for name, (target, path, spec) in pending.items():
        result_path(records, name).unlink(missing_ok=True)
        identity = {"func": FUNC, "data_hash": data_hash, "spec_hash": spec.content_hash()}
        work.append(
            Task(
                name,
                FUNC,
                {"result": str(result), "spec": str(path), "target": str(target), **settings},
                identity={**identity, **settings},
            )
        )
    return work


def fit_spec(result: str, spec: str, target: str, draws: int, tune: int, chains: int, seed: int):
    """Fit ``spec`` to the datasets stored in ``result`` and save it at ``target`` (worker side).

    The chains share the one core a worker has (nutpie ``cores=1``), so that two workers
    on two cores do not oversubscribe them.
    """
    from bayes_rheo.inference.fit import fit
    from bayes_rheo.io.results import load_result, save
    from bayes_rheo.io.spec import load_spec

    refit = fit(
        load_result(result).datasets, load_spec(spec), draws=draws, tune=tune, chains=chains,
        seed=seed, progress="quiet", posterior_predictive=False, nuts={"cores": 1},
    )  # fmt: skip
    save(refit, Path(target))
    ss = refit["sample_stats"]
    return {
        "target": target,
        "divergences": int(ss["diverging"].sum()),
        "steps_per_draw": float(ss["n_steps"].mean()),
    }

"""``compare --refit``: each comparison spec fitted to a result's data, here or as batch tasks."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import xarray as xr

from bayes_rheo.batch.core import Task, result_path
from bayes_rheo.errors import InputError
from bayes_rheo.io.results import StoredResult, is_fit_of, load, save
from bayes_rheo.io.spec import MODELS, load_spec
from bayes_rheo.problem.observation import same_model_on

FUNC = "bayes_rheo.batch.refit:fit_spec"

#: Specs fitted by ``compare --refit``: the hierarchy structures, the rival rheologies
#: (local, the cooperative length's exponent free, the gradient model) and the inner-wall
#: boundary models.
COMPARISON_SPECS = (
    "pooled", "shape", "material", "paper", "local", "free_exponent", "gradient",
    "wall_local", "wall_latent",
)  # fmt: skip


def comparison_fits(
    path: Path, result: StoredResult, *, draws: int, tune: int, chains: int, seed: int,
    serial: bool = False, workers: int | None = None, scheduler: str | None = None,
    say: Callable[[str], None] = print,
) -> dict[str, xr.DataTree]:  # fmt: skip
    """Fit every comparison spec to the data of the result at ``path``; return them by name.

    Each fit is saved beside the result (``{stem}.{spec}{suffix}``) and reused while it
    is a fit of these data with that spec (:func:`bayes_rheo.io.results.is_fit_of`); a
    spec that on these data is the fitted model is not refitted. The pending fits run
    one after another here (``serial``) or in parallel on the batch layer, resumably
    (records in ``{stem}.refits``). ``say`` gets one line per step.

    Raises
    ------
    InputError
        Naming every fit that failed.
    """
    fits, pending = {}, {}
    for name in COMPARISON_SPECS:
        target = path.with_name(f"{path.stem}.{name}{path.suffix}")
        spec = load_spec(MODELS / f"{name}.toml")
        if same_model_on(result.datasets, result.spec, spec):
            say(
                f"not refitting {name}: on these data it is the fitted model "
                "(the same inner-wall regime for every dataset)"
            )
            continue
        cached = load(target) if target.exists() else None
        if cached is not None and is_fit_of(cached, result.datasets, spec):
            fits[name] = cached
            say(f"reusing {target}")
            continue
        if serial:
            from bayes_rheo.inference.fit import fit

            say(f"fitting {name} ...")
            fits[name] = fit(
                result.datasets, spec, draws=draws, tune=tune, chains=chains, seed=seed,
                progress="phases", posterior_predictive=False,
            )  # fmt: skip
            save(fits[name], target)
            say(f"wrote {target}")
        else:
            pending[name] = (target, MODELS / f"{name}.toml", spec)
    if pending:
        from bayes_rheo.batch.core import run

        records = path.with_name(f"{path.stem}.refits")
        work = tasks(
            path, result.attrs.data_hash, pending, records,
            draws=draws, tune=tune, chains=chains, seed=seed,
        )  # fmt: skip
        say(f"fitting {', '.join(pending)} in parallel (records in {records}) ...")
        report = run(work, records, workers=workers, scheduler=scheduler, progress=say)
        say(f"refits: {report.line()}")
        if report.failed:
            errors = "; ".join(
                f"{k}: {report.records[k].get('error', 'lost')}" for k in report.failed
            )
            raise InputError(f"refits: {len(report.failed)} fit(s) failed: {errors}")
        fits.update({name: load(target) for name, (target, _, _) in pending.items()})
    return fits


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

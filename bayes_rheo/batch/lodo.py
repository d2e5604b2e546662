"""Exact leave-one-dataset-out as batch tasks: one refit per (model, held-out dataset).

Each task fits a model's spec to every dataset but one (the fit saved beside the
result, ``{stem}.lodo.{model}.{dataset}{suffix}``, and reused while it is a fit of those
data with that spec), then estimates the held-out dataset's ``log p(y_h | y_-h)``: its
particle type's parameters from that fit (:func:`particle_draws`), its own nuisance
parameters integrated out per draw by importance sampling
(:func:`bayes_rheo.analysis.lodo.laplace_importance` on
:func:`bayes_rheo.inference.heldout.heldout_density`), the draws averaged
(:func:`bayes_rheo.analysis.lodo.heldout_term`); the method and its reasons are in
:mod:`bayes_rheo.analysis.lodo`. The tasks run in parallel on :mod:`.core`, resumably
(records in ``{stem}.lodo``), each known by the content of what it fits (the data's and
the spec's hashes, the held-out dataset, the settings).
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import xarray as xr

from bayes_rheo.batch.core import Task, read_record, result_path
from bayes_rheo.errors import InputError
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.io.results import StoredResult
from bayes_rheo.io.spec import PARAMETERS, ModelSpec

LODO_FUNC = "bayes_rheo.batch.lodo:heldout_elpd"
#: Posterior draws of the particle parameters averaged over, per held-out dataset.
OUTER_DRAWS = 100
#: Importance draws of the nuisance parameters per posterior draw.
INNER_DRAWS = 200


def particle_draws(
    train: xr.DataTree, spec: ModelSpec, heldout: Dataset, n: int, seed: int
) -> tuple[dict[str, np.ndarray], str]:
    """``n`` draws of the held-out dataset's particle-level parameters, and their source.

    ``"posterior"`` where its particle type is in the training fit (that type's
    posterior); ``"population"`` where it is not and the spec has a hierarchy (the
    intercept and the known shape and material effects, a fresh effect for an unknown
    level: :func:`bayes_rheo.analysis.new_types.predict_new_type`); ``"prior"`` where
    it is not and a parameter has no hierarchy (nothing in the training data bears on
    that parameter of a new type: its prior). Draws are spread evenly over the chains.
    """
    from bayes_rheo.analysis.new_types import predict_new_type

    post = train["posterior"]
    names = [name for name in PARAMETERS if name in post.data_vars]
    total = post.sizes["chain"] * post.sizes["draw"]
    pick = np.linspace(0, total - 1, min(n, total)).round().astype(int)

    def flat(da):
        return np.asarray(da.transpose("chain", "draw").values).ravel()[pick]

    known = [str(p) for p in post.coords["particle"].values]
    if heldout.particle in known:
        draws = {name: flat(post[name].sel(particle=heldout.particle)) for name in names}
        return draws, "posterior"
    predicted = predict_new_type(train, heldout.shape, heldout.material, seed=seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
    draws, source = {}, "population"
    for name in names:
        if f"{name}_population" in post.data_vars:
            draws[name] = flat(predicted[name])
        else:  # unpooled (even where one type is fitted): the prior
            prior = getattr(spec.priors, name)
            draws[name] = prior.median * np.exp(prior.sigma * rng.standard_normal(pick.size))
            source = "prior"
    return draws, source


def heldout_elpd(
    result: str, spec: str, heldout: str, target: str, draws: int, tune: int, chains: int,
    seed: int, outer: int = OUTER_DRAWS, inner: int = INNER_DRAWS,
) -> dict:  # fmt: skip
    """Fit ``spec`` without ``heldout`` and estimate its elpd (worker side).

    Parameters
    ----------
    result : str
        A result file whose stored datasets are the data.
    spec : str
        The model spec, as JSON (a result's ``model_spec``).
    heldout : str
        The dataset left out.
    target : str
        Where the fit of the others is saved (and reused from).
    draws, tune, chains, seed : int
        Sampler settings of the fit; the chains share the worker's one core.
    outer, inner : int
        Posterior draws averaged over, importance draws per posterior draw.

    Returns
    -------
    dict
        :func:`bayes_rheo.analysis.lodo.heldout_term` (``elpd``, ``mcse``, ``ess``,
        ``draws``, ``inner_ess_min``) with ``log_p`` (the per-draw estimates),
        ``inner_mcse_max``, ``particles`` (:func:`particle_draws`'s source),
        ``target``, ``reused``, ``divergences`` and the seconds of the integral.
    """
    from bayes_rheo.analysis.lodo import heldout_term, laplace_importance
    from bayes_rheo.inference.fit import fit
    from bayes_rheo.inference.heldout import heldout_density
    from bayes_rheo.inference.start import hessian
    from bayes_rheo.io.results import is_fit_of, load, load_result, save

    datasets = load_result(result).datasets
    left = [ds for ds in datasets if ds.name == heldout]
    if not left:
        raise InputError(
            f"{result}: no dataset {heldout!r} to leave out (datasets: "
            f"{', '.join(ds.name for ds in datasets)})"
        )
    train = [ds for ds in datasets if ds.name != heldout]
    model = ModelSpec.model_validate_json(spec)
    path = Path(target)
    cached = load(path) if path.exists() else None
    reused = cached is not None and is_fit_of(cached, train, model)
    if reused:
        refit = cached
    else:
        refit = fit(
            train, model, draws=draws, tune=tune, chains=chains, seed=seed, progress="quiet",
            posterior_predictive=False, nuts={"cores": 1},
        )  # fmt: skip
        save(refit, path)
    start = time.perf_counter()
    theta, source = particle_draws(refit, model, left[0], outer, seed)
    density = heldout_density(left[0], model)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    x = density.x0
    log_p, inner_ess, inner_mcse = [], [], []
    for s in range(len(next(iter(theta.values())))):
        at = density.at({name: values[s] for name, values in theta.items()})
        found = laplace_importance(at, x, hessian, draws=inner, rng=rng)
        log_p.append(found["log_p"])
        inner_ess.append(found["ess"])
        inner_mcse.append(found["mcse"])
        # the next draw's search starts at this mode (the draws are close), a failed one afresh
        x = found["mode"] if np.isfinite(found["log_p"]) else density.x0
    term = heldout_term(np.array(log_p), np.array(inner_ess))
    return {
        **term,
        "inner_mcse_max": float(np.max(inner_mcse)),
        "log_p": [float(v) for v in log_p],
        "particles": source,
        "target": target,
        "reused": bool(reused),
        "divergences": int(refit["sample_stats"]["diverging"].sum()),
        "integral_seconds": time.perf_counter() - start,
    }


def task_key(model: str, dataset: str) -> str:
    """Return the file-safe record key of one (model, held-out dataset)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", f"{model}--{dataset}")


def tasks(
    path: Path, result: StoredResult, specs: Mapping[str, ModelSpec], records: Path, *,
    draws: int, tune: int, chains: int, seed: int, outer: int = OUTER_DRAWS,
    inner: int = INNER_DRAWS,
) -> list[Task]:  # fmt: skip
    """One task per (model, held-out dataset) of the result at ``path``.

    A task's identity is the content of what it computes (the data's hash, the spec's
    hash, the dataset left out) and the settings; the paths that name them are not in
    it. A record under ``records`` of another identity (other settings, other data, an
    edited spec) describes a computation that is superseded, and is removed.
    """
    settings = dict(draws=draws, tune=tune, chains=chains, seed=seed, outer=outer, inner=inner)
    work = []
    for model, spec in specs.items():
        for ds in result.datasets:
            key = task_key(model, ds.name)
            target = path.with_name(f"{path.stem}.lodo.{key}{path.suffix}")
            identity = {
                "func": LODO_FUNC,
                "data_hash": result.attrs.data_hash,
                "spec_hash": spec.content_hash(),
                "heldout": ds.name,
                **settings,
            }
            task = Task(
                key,
                LODO_FUNC,
                {
                    "result": str(path), "spec": spec.model_dump_json(), "heldout": ds.name,
                    "target": str(target), **settings,
                },
                identity=identity,
            )  # fmt: skip
            record = read_record(records, key)
            if record is not None and record.get("identity") != task.fingerprint():
                result_path(records, key).unlink(missing_ok=True)
            work.append(task)
    return work


def exact_lodo(
    path: Path, result: StoredResult, fits: Mapping[str, xr.DataTree], *, draws: int,
    tune: int, chains: int, seed: int, serial: bool = False, workers: int | None = None,
    scheduler: str | None = None, outer: int = OUTER_DRAWS, inner: int = INNER_DRAWS,
    say: Callable[[str], None] = print,
) -> dict[str, dict[str, dict]]:  # fmt: skip
    """Exact LODO of every fit in ``fits`` (by name) on the data of the result at ``path``.

    Returns
    -------
    dict
        ``{model: {dataset: term}}`` (:func:`heldout_elpd`'s results), for
        :func:`bayes_rheo.analysis.loo.exact_rows`.

    Raises
    ------
    InputError
        Naming every task that failed.
    """
    from bayes_rheo.batch.core import run

    specs = {name: StoredResult.of(dt).spec for name, dt in fits.items()}
    records = path.with_name(f"{path.stem}.lodo")
    records.mkdir(parents=True, exist_ok=True)
    work = tasks(
        path, result, specs, records, draws=draws, tune=tune, chains=chains, seed=seed,
        outer=outer, inner=inner,
    )  # fmt: skip
    say(
        f"exact leave-one-dataset-out: {len(work)} refits ({len(specs)} model(s) x "
        f"{len(result.datasets)} datasets; records in {records}) ..."
    )
    report = run(work, records, workers=workers, scheduler=scheduler, serial=serial, progress=say)
    say(f"exact leave-one-dataset-out: {report.line()}")
    if report.failed:
        errors = "; ".join(f"{k}: {report.records[k].get('error', 'lost')}" for k in report.failed)
        raise InputError(f"exact LODO: {len(report.failed)} task(s) failed: {errors}")
    out: dict[str, dict[str, dict]] = {}
    for model in specs:
        for ds in result.datasets:
            term = report.records[task_key(model, ds.name)]["result"]
            out.setdefault(model, {})[ds.name] = term
    return out

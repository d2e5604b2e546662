"""Simulation-based calibration of any spec on any design, as batch tasks.

Each replication draws every parameter and a full set of measurements from the model's
own prior predictive (the design: the datasets' rings, standard errors and stress
measurements), fits the model to those measurements the way ``bayes-rheo fit`` does
(the mode, Laplace starts, nutpie NUTS), and records the rank of each true value among
evenly thinned posterior draws: mu_s, A, b of every particle type and every group scale
of the hierarchy. The draws are thinned to ``thin_to`` or to the quantity's bulk
effective sample size if that is smaller, so that the ranked draws are nearly
independent (Talts et al. 2018, section 5.1); a rank among n draws becomes the
randomised fraction (rank + U) / (n + 1), uniform on [0, 1] when inference is
calibrated, whatever n each replication had.

The model is built and compiled once per worker process (:func:`_compiled`, cached);
a replication swaps only the observed data (nutpie's ``with_data``). The prior
predictive is drawn with a fixed seed, so replication i is the same wherever and
whenever it runs.
"""

from __future__ import annotations

import functools
import json
import zlib
from pathlib import Path

import arviz as az
import numpy as np

from bayes_rheo.batch.core import DONE, Task, read_record
from bayes_rheo.errors import InputError
from bayes_rheo.io import results
from bayes_rheo.io._atomic import atomic_path
from bayes_rheo.problem import resolve


def tasks(
    spec: str, design: list[str], replications: int, *, draws: int, tune: int, chains: int,
    thin_to: int, seed: int,
) -> list[Task]:  # fmt: skip
    """One task per replication, its settings in its kwargs (and so in its record).

    A replication's identity is its settings with the content hashes of the resolved
    spec and of the design's data, not their paths: a folder of results made from other
    data (an edited ``meta.toml``) or another spec is refused, and a design named by a
    relative or an absolute path is the same design.
    """
    model_spec, datasets = _load(str(spec), tuple(str(p) for p in design))
    fingerprint = {
        "spec_hash": model_spec.content_hash(),
        "data_hash": results.data_hash(datasets),
    }
    settings = dict(
        replications=replications, draws=draws, tune=tune, chains=chains, thin_to=thin_to,
        seed=seed,
    )  # fmt: skip
    func = "bayes_rheo.batch.sbc:replicate"
    where = dict(spec=str(spec), design=[str(ds.path.resolve()) for ds in datasets])
    return [
        Task(
            f"rep-{i:04d}",
            func,
            {**where, **settings, "index": i, **fingerprint},
            identity={"func": func, **settings, "index": i, **fingerprint},
        )
        for i in range(replications)
    ]


def _load(spec: str, design: tuple[str, ...]):
    from bayes_rheo.io.datasets import load_datasets
    from bayes_rheo.io.spec import load_spec

    return load_spec(spec), load_datasets(list(design))


@functools.lru_cache(maxsize=2)
def _compiled(spec: str, design: tuple[str, ...], spec_hash: str, expected_data: str):
    from bayes_rheo.inference.fit import compile_model

    model_spec, datasets = _load(spec, design)
    found = {"spec_hash": model_spec.content_hash(), "data_hash": results.data_hash(datasets)}
    expected = {"spec_hash": spec_hash, "data_hash": expected_data}
    if found != expected:  # the files changed under a running batch
        raise InputError(
            f"{spec} on {', '.join(design)}: the spec or the data changed since the batch "
            f"was set up ({found} now, {expected} then)"
        )
    model, compiled = compile_model(resolve(datasets, model_spec))
    return model_spec, model, compiled


@functools.lru_cache(maxsize=2)
def _prior(design_key: tuple, replications: int, seed: int):

    from bayes_rheo.inference.fit import sample_prior, with_group_scales

    spec, model, _ = _compiled(*design_key)
    prior = sample_prior(model, draws=replications, random_seed=seed)
    # integrated group scales: the true scale of each replication from its conditional
    # given the true effects, so (scale, effects, data) is a draw of the joint prior
    return with_group_scales(prior, spec, seed, group="prior")


def ranked_quantities(prior, index: int) -> dict[str, float]:
    """Return the true values of replication ``index``: mu_s, A, b per type, group scales."""
    out = {}
    post = prior["prior"]
    for name in ("mu_s", "A", "b"):
        if name in post:
            for p in post[name].coords["particle"].values:
                out[f"{name}[{p}]"] = float(post[name].sel(particle=p).values[0, index])
    for name in sorted(post.data_vars):
        if name.startswith("sigma_"):
            out[name] = float(post[name].values[0, index])
    return out


def replicate(
    spec: str, design: list[str], replications: int, index: int, draws: int, tune: int,
    chains: int, thin_to: int, seed: int, spec_hash: str, data_hash: str,
) -> dict:  # fmt: skip
    """Fit replication ``index`` and return the ranks of its true values (worker side)."""
    from bayes_rheo.inference.fit import sample_compiled

    design_key = (spec, tuple(design), spec_hash, data_hash)
    model_spec, model, compiled = _compiled(*design_key)
    prior = _prior(design_key, replications, seed)
    pp = prior["prior_predictive"]
    data = {
        model.rvs_to_values[rv].name: pp[rv.name].values[0, index] for rv in model.observed_RVs
    }
    dt = sample_compiled(
        compiled.with_data(**data), model_spec, draws=draws, tune=tune, chains=chains,
        seed=seed * 100003 + index,
    )  # fmt: skip
    truth = ranked_quantities(prior, index)
    post = dt["posterior"]
    ranks, ranked, ess, pit = {}, {}, {}, {}
    for key, value in truth.items():
        name, _, rest = key.partition("[")
        da = post[name] if not rest else post[name].sel(particle=rest[:-1])
        chains_draws = np.asarray(da.values).reshape(-1, da.sizes["draw"])
        ess[key] = float(az.ess(chains_draws, method="bulk"))
        rank, n = thinned_rank(chains_draws.ravel(), value, min(thin_to, int(ess[key])))
        ranks[key], ranked[key] = rank, n
        jitter = np.random.default_rng([seed, index, zlib.crc32(key.encode())]).uniform()
        pit[key] = (rank + jitter) / (n + 1)
    ss = dt["sample_stats"]
    walls = {}
    if "wall_local_probability" in post:  # the wall law: predicted against realised P(local)
        p_true = prior["prior"]["wall_local_probability"].isel(chain=0, draw=index)
        predicted = post["wall_local_probability"].mean(("chain", "draw"))
        (dim,) = predicted.dims
        walls = {
            str(w): {
                "predicted": float(predicted.sel({dim: w})),
                "realised": float(p_true.sel({dim: w})),
            }
            for w in predicted.coords[dim].values
        }
    return {
        "walls": walls,
        "ranks": ranks,
        "ranked_among": ranked,
        "ess_bulk": ess,
        "pit": pit,
        "truth": truth,
        "divergences": int(ss["diverging"].sum()),
        "steps_per_draw": float(ss["n_steps"].mean()),
    }


def thinned_rank(draws: np.ndarray, value: float, n: int) -> tuple[int, int]:
    """Rank of ``value`` among ``n`` (at least 9) evenly spaced of ``draws``; and ``n``.

    Thinning to about the effective sample size makes the ranked draws nearly
    independent: correlated draws cluster, and the truth falls outside them too often
    (a U-shaped histogram that is the sampler's, not the model's).
    """
    n = max(9, min(n, draws.size))
    pick = np.linspace(0, draws.size - 1, n).round().astype(int)
    return int((draws[pick] < value).sum()), n


def summarize(out: Path | str, *, bins: int = 10, figure: bool = True) -> dict:
    """Rank histograms, chi-square and KS p-values, and the 99% binomial band check.

    Reads every ``done`` record under ``out``; writes ``report.json`` (and
    ``ranks.png``) there atomically.
    """
    from scipy import stats

    out = Path(out)
    records = [read_record(out, p.stem) for p in sorted(out.glob("rep-*.json"))]
    done = [r for r in records if r and r.get("status") == DONE]
    if not done:
        return {"replications": 0}
    thin_to = done[0]["kwargs"]["thin_to"]
    names = list(done[0]["result"]["ranks"])
    n = len(done)
    lo, hi = stats.binom.interval(0.99, n, 1 / bins)
    report = {
        "replications": n,
        "failed": sum(1 for r in records if r and r.get("status") != DONE),
        "thin_to": thin_to,
        "band_99": [float(lo), float(hi)],
        "divergences": sum(r["result"]["divergences"] for r in done),
        "seconds_per_replication": float(np.median([r["seconds"] for r in done])),
        "quantities": {},
    }
    for name in names:
        u = np.array([r["result"]["pit"][name] for r in done])
        counts, _ = np.histogram(u, bins=bins, range=(0, 1))
        among = np.array([r["result"]["ranked_among"][name] for r in done])
        ess = np.array([r["result"]["ess_bulk"][name] for r in done])
        report["quantities"][name] = {
            "counts": counts.tolist(),
            "chi2_p": float(stats.chisquare(counts).pvalue),
            "ks_p": float(stats.kstest(u, "uniform").pvalue),
            "outside_band_99": int(((counts < lo) | (counts > hi)).sum()),
            "ess_bulk_median": float(np.median(ess)),
            "ess_bulk_min": float(np.min(ess)),
            "ranked_among_median": float(np.median(among)),
            "thinned_below": int((among < thin_to).sum()),
            # fewer than 9 effective draws: even the 9 ranked draws are correlated
            "ess_below_9": int((ess < 9).sum()),
        }
    pairs = [
        (w["predicted"], w["realised"])
        for r in done
        for w in r["result"].get("walls", {}).values()
    ]
    if pairs:
        report["p_local"] = local_calibration(*np.array(pairs).T)
    with atomic_path(out / "report.json", suffix=".json") as tmp:
        tmp.write_text(json.dumps(report, indent=1))
    if figure:
        _figure(out, report, bins, lo, hi)
    return report


def local_calibration(predicted: np.ndarray, realised: np.ndarray, bins: int = 5) -> list[dict]:
    """Each wall's posterior P(local) against how often such walls were local, in bins.

    ``realised`` is the true wall's own probability of being local given its true f
    (the law's local part's share of the prior density there): the indicator of which
    part the truth was drawn from has that mean, so per bin the mean prediction and the
    mean realised value agree when P(local) is calibrated, within the binomial error
    ``sqrt(sum p (1 - p)) / n`` of indicators drawn with the predicted ``p`` (``within``:
    inside twice that).
    """
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(predicted, edges) - 1, 0, bins - 1)
    rows = []
    for k in range(bins):
        at = which == k
        if not at.any():
            continue
        p, q = realised[at], predicted[at]
        error = float(np.sqrt(np.sum(q * (1 - q))) / at.sum())
        rows.append({
            "bin": [float(edges[k]), float(edges[k + 1])], "walls": int(at.sum()),
            "predicted": float(q.mean()), "realised": float(p.mean()), "error": error,
            "within": bool(abs(q.mean() - p.mean()) <= 2 * max(error, 1e-3)),
        })  # fmt: skip
    return rows


def _figure(out: Path, report: dict, bins: int, lo: float, hi: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(report["quantities"])
    cols = 4
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.3 * rows), layout="constrained")
    edges = np.linspace(0, 1, bins + 1)
    for ax, name in zip(np.ravel(axes), names, strict=False):
        q = report["quantities"][name]
        ax.axhspan(lo, hi, color="0.9")
        ax.stairs(q["counts"], edges, fill=True, color="0.6")
        ax.axhline(report["replications"] / bins, color="C3", ls="--", lw=0.8)
        ax.set_title(f"{name}\nchi2 p {q['chi2_p']:.2f}, KS p {q['ks_p']:.2f}", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in np.ravel(axes)[len(names) :]:
        ax.set_visible(False)
    fig.suptitle(f"SBC ranks, {report['replications']} replications (grey: 99% band)")
    with atomic_path(out / "ranks.png", suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def summary_lines(summary: dict, out: Path | str) -> list[str]:
    """Return the lines ``bayes-rheo sbc`` prints of a :func:`summarize` report (none if empty)."""
    if not summary["replications"]:
        return []
    lo, hi = summary["band_99"]
    lines = [
        f"ranks of {summary['replications']} replications among up to "
        f"{summary['thin_to']} draws (fewer where the ESS is smaller), 10 bins, 99% "
        f"binomial band [{lo:.0f}, {hi:.0f}]:"
    ]
    for name, q in summary["quantities"].items():
        flag = f"  {q['outside_band_99']} bin(s) outside" if q["outside_band_99"] else ""
        if q["ess_below_9"]:
            flag += f"  ESS < 9 in {q['ess_below_9']} replication(s)"
        lines.append(
            f"  {name:<28} {q['counts']}  chi2 p {q['chi2_p']:.3f}  KS p {q['ks_p']:.3f}"
            f"  ESS median {q['ess_bulk_median']:.0f}" + flag
        )
    for row in summary.get("p_local", []):
        lo_p, hi_p = row["bin"]
        lines.append(
            f"  P(local) in [{lo_p:.1f}, {hi_p:.1f}): {row['walls']} wall(s), predicted "
            f"{row['predicted']:.2f}, realised {row['realised']:.2f} +- {row['error']:.2f}"
            + ("" if row["within"] else "  (off by more than 2 errors)")
        )
    lines.append(f"report: {Path(out) / 'report.json'}, figure: {Path(out) / 'ranks.png'}")
    return lines


def calibrate(
    spec: str, design: list[str], replications: int, out: Path | str, *, draws: int,
    tune: int, chains: int, thin_to: int, seed: int, workers: int | None = None,
    scheduler: str | None = None, serial: bool = False, say=print,
):  # fmt: skip
    """``bayes-rheo sbc``: run (or resume) the replications, then summarise the ranks.

    ``say`` gets the plan, the batch's progress lines and every failure. Returns the
    batch report (:class:`bayes_rheo.batch.core.BatchReport`) and the summary's lines
    (:func:`summary_lines`).
    """
    from bayes_rheo.batch.core import run

    work = tasks(
        spec, design, replications, draws=draws, tune=tune, chains=chains,
        thin_to=thin_to, seed=seed,
    )  # fmt: skip
    if serial:
        where = "in this process"
    elif scheduler:
        where = f"on {scheduler}"
    else:
        where = f"on a local cluster of {workers or 'one worker per core'}"
    say(
        f"sbc: {replications} replications of {spec} on {len(design)} dataset(s), "
        f"{chains} chain(s) x ({tune} + {draws}) each, {where}; results in {out}"
    )
    report = run(work, out, workers=workers, scheduler=scheduler, serial=serial, progress=say)
    for key in report.failed:
        say(f"  {key}: {report.records[key].get('error', 'lost')}")
    return report, summary_lines(summarize(out), out)

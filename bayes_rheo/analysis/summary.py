"""Posterior summaries of mu_s, A, b (ArviZ diagnostics) and their warnings."""

from __future__ import annotations

import csv
import io
import json
import math

import arviz as az
import numpy as np
import xarray as xr

from bayes_rheo.io.results import sampling_time, stored_metas
from bayes_rheo.io.spec import PARAMETERS

#: Probability mass of the highest-density intervals every report gives.
HDI_PROB = 0.94
#: Thresholds below which a plain warning is printed.
R_HAT_MAX = 1.01
ESS_MIN = 400
#: Draws per chain between two checks of whether ``bayes-rheo fit`` can stop sampling.
CHECK_EVERY = 100


def _float(x) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


def summarize(dt: xr.DataTree, hdi_prob: float = HDI_PROB) -> dict:
    """Summary of mu_s, A, b per particle type, as `bayes-rheo summary --format json` prints it.

    Parameters
    ----------
    dt : xarray.DataTree
        Result of :func:`bayes_rheo.inference.fit.fit`.
    hdi_prob : float
        HDI probability.

    Returns
    -------
    dict
        ``{"parameters": [...], "diagnostics": {...}}``; when the result carries its
        ``prior`` group, each parameter row also has ``prior_sd_ratio`` and
        ``prior_dominated`` (:func:`prior_sd_ratios`); where inner walls may yield,
        ``inner_walls``: each one's posterior probability of being local, ``p_local``.
    """
    post = dt["posterior"]
    names = [p for p in PARAMETERS if p in post.data_vars]
    table = az.summary(dt, var_names=names, ci_kind="hdi", ci_prob=hdi_prob)
    pct = round(hdi_prob * 100)
    rows = []
    for name in names:
        for particle in post[name].coords["particle"].values:
            row = table.loc[f"{name}[{particle}]"]
            rows.append(
                {
                    "name": name,
                    "particle": str(particle),
                    "mean": _float(row["mean"]),
                    "sd": _float(row["sd"]),
                    "hdi_low": _float(row[f"hdi{pct}_lb"]),
                    "hdi_high": _float(row[f"hdi{pct}_ub"]),
                    "hdi_prob": hdi_prob,
                    "r_hat": _float(row["r_hat"]),
                    "ess_bulk": _float(row["ess_bulk"]),
                    "ess_tail": _float(row["ess_tail"]),
                }
            )
    ratios = prior_sd_ratios(dt)
    if ratios:
        for row in rows:
            ratio = ratios[(row["name"], row["particle"])]
            row["prior_sd_ratio"] = ratio
            row["prior_dominated"] = bool(ratio > PRIOR_DOMINATED)
    stats = dt["sample_stats"]
    out = {
        "parameters": rows,
        "diagnostics": {
            "chains": int(post.sizes["chain"]),
            "draws": int(post.sizes["draw"]),
            "divergences": int(np.asarray(stats["diverging"]).sum()),
            "sampling_time_s": _float(sampling_time(dt)),
        },
    }
    if "wall_local_probability" in post:
        p = post["wall_local_probability"].mean(("chain", "draw"))
        (dim,) = p.dims
        out["inner_walls"] = [
            {"dataset": str(name), "p_local": float(p.sel({dim: name}))}
            for name in p.coords[dim].values
        ]
    return out


#: Divergent transitions, as a fraction of the draws, above which a fit is not trusted
#: (a few, e.g. 5 of 4000 in the default fit of the bundled data, are reported by
#: :func:`warnings_for` but do not disqualify it).
DIVERGENCE_FRACTION_MAX = 0.005


def convergence(dt: xr.DataTree) -> dict:
    """Whether the fit can carry conclusions: R-hat, bulk ESS of mu_s, A, b; divergences.

    Converged when every particle type's mu_s, A and b has R-hat <= ``R_HAT_MAX`` and
    bulk ESS >= ``ESS_MIN``, and divergent transitions are at most
    ``DIVERGENCE_FRACTION_MAX`` of the draws.

    Returns
    -------
    dict
        ``{"converged": bool, "reasons": [str, ...]}``.
    """
    table = diagnostics(dt)
    reasons = []
    for label, row in table.iterrows():
        if not row["r_hat"] <= R_HAT_MAX:
            reasons.append(f"{label} R-hat {row['r_hat']:.3f} > {R_HAT_MAX}")
        if not row["ess_bulk"] >= ESS_MIN:
            reasons.append(f"{label} bulk ESS {row['ess_bulk']:.0f} < {ESS_MIN}")
    if "sample_stats" in dt.children and "diverging" in dt["sample_stats"]:
        diverging = np.asarray(dt["sample_stats"]["diverging"])
        if diverging.mean() > DIVERGENCE_FRACTION_MAX:
            reasons.append(
                f"{int(diverging.sum())} divergent transitions ({diverging.mean():.2%} of the "
                f"draws, more than {DIVERGENCE_FRACTION_MAX:.1%})"
            )
    return {"converged": not reasons, "reasons": reasons}


def diagnostics(dt: xr.DataTree, group_scales: bool = False):
    """R-hat and ESS of every mu_s, A, b, nu (and group scale ``sigma_*``), one row each."""
    post = dt["posterior"]
    names = [p for p in PARAMETERS if p in post.data_vars]
    if group_scales:
        names += sorted(str(v) for v in post.data_vars if str(v).startswith("sigma_"))
    return az.summary(dt, var_names=names, kind="diagnostics")


def enough_draws(dt: xr.DataTree) -> tuple[bool, str]:
    """Whether sampling can stop: the rule ``bayes-rheo fit`` samples until.

    Every particle type's mu_s, A, b and every group scale (``sigma_*``) has R-hat <=
    ``R_HAT_MAX`` and bulk and tail ESS >= ``ESS_MIN``. Divergences are not part of it:
    more draws do not remove them (:func:`convergence` judges them).

    Returns
    -------
    (bool, str)
        Whether every criterion holds, and one line saying how far each is (the worst
        quantity of each).
    """
    table = diagnostics(dt, group_scales=True)
    worst = {
        "r_hat": table["r_hat"].idxmax(),
        "ess_bulk": table["ess_bulk"].idxmin(),
        "ess_tail": table["ess_tail"].idxmin(),
    }
    r_hat = table.loc[worst["r_hat"], "r_hat"]
    bulk = table.loc[worst["ess_bulk"], "ess_bulk"]
    tail = table.loc[worst["ess_tail"], "ess_tail"]
    done = bool(r_hat <= R_HAT_MAX and bulk >= ESS_MIN and tail >= ESS_MIN)
    line = (
        f"R-hat {r_hat:.3f} ({worst['r_hat']}; <= {R_HAT_MAX}), bulk ESS {bulk:.0f} "
        f"({worst['ess_bulk']}), tail ESS {tail:.0f} ({worst['ess_tail']}; both >= {ESS_MIN})"
    )
    return done, line


def warnings_for(summary: dict) -> list[str]:
    """Plain-language warnings when R-hat, ESS or divergences fall short."""
    out = []
    for row in summary["parameters"]:
        label = f"{row['name']}[{row['particle']}]"
        if row["r_hat"] is not None and row["r_hat"] > R_HAT_MAX:
            out.append(f"warning: {label} R-hat {row['r_hat']:.3f} > {R_HAT_MAX}: not converged")
        if row["ess_bulk"] is not None and row["ess_bulk"] < ESS_MIN:
            out.append(f"warning: {label} bulk ESS {row['ess_bulk']:.0f} < {ESS_MIN}")
    n_div = summary["diagnostics"]["divergences"]
    if n_div:
        out.append(f"warning: {n_div} divergent transitions: the posterior may be biased")
    return out


#: Posterior sd of log theta above this fraction of the prior's: prior-dominated.
PRIOR_DOMINATED = 0.5
#: Above this fraction (and up to PRIOR_DOMINATED): informed, but weakly identified.
WEAKLY_IDENTIFIED = 0.25


def prior_sd_ratios(dt: xr.DataTree) -> dict[tuple[str, str], float]:
    """Posterior sd of ``log theta`` over its prior sd, per parameter and particle type.

    The prior sd is that of the fit's ``prior`` group (the model's own prior, drawn at fit
    time: :func:`bayes_rheo.inference.fit.prior_group`), so it is the marginal prior of
    the type's ``log theta``, shape and material effects included; 2000 draws put about
    2% of Monte Carlo error on it. A ratio near 1 means the data did not narrow the
    prior; above ``PRIOR_DOMINATED`` (0.5) the parameter is called prior-dominated.
    Empty for a result without a ``prior`` group.
    """
    if "prior" not in dt.children:
        return {}
    post, prior = dt["posterior"], dt["prior"]
    out = {}
    for name in PARAMETERS:
        if name not in post.data_vars or name not in prior.data_vars:
            continue
        for particle in map(str, post[name].coords["particle"].values):
            sd = float(np.log(post[name].sel(particle=particle)).std())
            out[(name, particle)] = sd / float(np.log(prior[name].sel(particle=particle)).std())
    return out


def identifiability(dt) -> list[str]:
    """Return a note for every parameter of every particle type the data barely constrain.

    Prior-dominated above ``PRIOR_DOMINATED``; weakly identified above
    ``WEAKLY_IDENTIFIED`` (the data narrowed the prior, but the posterior still spans a
    wide range: a hierarchical fit pools what all types say about b, which narrows
    each type's b without deciding it).
    """
    if "prior" not in dt.children:
        return [
            "note: this result has no prior group (fitted by an earlier bayes_rheo): which "
            "parameters the data leave to their prior is not judged; refit to judge it"
        ]
    notes = []
    for (name, particle), ratio in prior_sd_ratios(dt).items():
        if ratio > PRIOR_DOMINATED:
            kind = "prior-dominated"
        elif ratio > WEAKLY_IDENTIFIED:
            kind = "informed, but weakly"
        else:
            continue
        notes.append(
            f"note: {name}[{particle}] is weakly identified: posterior sd of log {name} is "
            f"{ratio:.0%} of the prior's ({kind})"
        )
    return notes


#: A wall's posterior probability of a regime at which the data are said to decide it.
REGIME_DECIDED = 0.9


def inner_wall_notes(dt) -> list[str]:
    """Which datasets' inner walls sat at their local fluidity (and so carry b).

    Read from the result's wall coordinates (``local_wall``, ``latent_wall``,
    ``either_wall``: the model's boundary mode ``auto`` or ``local``); empty for other
    boundary modes. A wall that may yield (``either_wall``) gets its posterior
    probability of being local and b's posterior mean in each of its regimes.
    """
    post = dt["posterior"]

    def labels(dim):
        return [str(x) for x in post.coords[dim].values] if dim in post.coords else []

    weighed = "wall_local_probability" in post
    either = labels(post["wall_local_probability"].dims[-1]) if weighed else []
    local = [n for n in labels("local_wall") if n not in either]
    latent = labels("latent_wall")
    notes = []
    particle_of = {name: meta.get("particle") for name, meta in stored_metas(dt).items()}
    if local:
        notes.append(
            "note: inner walls at their local fluidity (they yield; their speeds carry b): "
            + ", ".join(local)
        )
        types = sorted({particle_of[n] for n in local if particle_of.get(n)})
        if types:
            # The local wall is a model of the wall, not a measurement: a wall held below
            # its local fluidity (transitional: past yield, sheared less than its stress
            # asks) gives the same speeds with a smaller b, b_local * (g_wall / g_loc).
            # The evidence of the two configurations does not tell them apart where the
            # yielded layer is a few grains wide (BENCHMARKS, "Can each inner wall's
            # evidence decide its regime?"): this b is an upper bound, not a measurement.
            notes.append(
                "note: b of " + ", ".join(types) + " rests on those walls being at their "
                "local fluidity; a wall held below it (transitional: past yield but sheared "
                "less than its stress asks) would give the same speeds with a smaller b, so "
                "the b here is an upper bound unless the walls are known to yield. The "
                "wall_latent spec, fitted to the same data for the comparison, does not "
                "assume it"
            )
    if either:
        notes.append(_regime_note(post, either, particle_of))
    if latent:
        notes.append(
            "note: inner walls with a latent fluidity (creeping, or nothing to decide from; "
            "b does not enter them): " + ", ".join(latent)
        )
    return notes


def _regime_note(post, either: list[str], particle_of: dict) -> str:
    """Each wall whose regime the fit weighs: P(local), what the data say, b in each regime.

    b's mean in each regime weighs every draw by its conditional probability that the
    wall is local (``wall_local_probability``), not by a drawn regime.
    """
    p_draws = post["wall_local_probability"]
    dim = p_draws.dims[-1]
    law = "wall_fluidity_fraction" in post
    p = p_draws.mean(("chain", "draw"))
    parts = []
    open_types = {}
    for name in either:
        prob = float(p.sel({dim: name}))
        if prob >= REGIME_DECIDED:
            word = "local"
        elif prob <= 1 - REGIME_DECIDED:
            word = "transitional" if law else "latent (transitional or creeping)"
        else:
            word = "undecided"
            if particle_of.get(name):
                open_types.setdefault(particle_of[name], []).append(name)
        text = f"{name} P(local) = {prob:.2f}, {word}"
        if law:
            f = post["wall_fluidity_fraction"].sel({dim: name}).values.ravel()
            text += f", f = g_wall / g_loc {np.median(f):.2g} (median)"
        particle = particle_of.get(name)
        if particle and "b" in post:
            b = post["b"].sel(particle=particle).values.ravel()
            w = p_draws.sel({dim: name}).values.ravel()
            if 0.05 <= w.mean() <= 0.95:
                text += (
                    f" (b of {particle}: {np.sum(w * b) / np.sum(w):.3g} where it is local, "
                    f"{np.sum((1 - w) * b) / np.sum(1 - w):.3g} where not)"
                )
        parts.append(text)
    if law:
        text = (
            "note: inner walls past yield, each at a fraction f of its local fluidity as the "
            "fit weighs it (local: f = 1, its speeds carry b; transitional: f < 1, they "
            "carry b / f): " + "; ".join(parts)
        )
        for particle, walls in sorted(open_types.items()):
            # a local wall and a transitional one with a smaller b give these speeds
            # alike where the yielded layer is a few grains wide (BENCHMARKS, "The
            # continuous wall law")
            text += (
                f". b of {particle} depends on the regime of {', '.join(walls)}, which these "
                "data leave open (its interval spans both); a run whose yielded layer spans "
                "several cooperative lengths (a higher wall stress), where the grains reach "
                "their local fluidity away from the wall, would decide it"
            )
        return text
    return (
        "note: inner walls that may yield, each local (its speeds carry b) or latent "
        "(sheared less than the local rheology asks: b does not enter it) as the fit "
        "weighs them: " + "; ".join(parts)
    )


def judgements(dt) -> list[str]:
    """Return the notes ``summary`` prints under the table: convergence first.

    A fit that has not converged (:func:`convergence`) gets its reasons and no
    judgement on what the data identify: a posterior that is not sampled says nothing
    about it.
    """
    status = convergence(dt)
    walls = inner_wall_notes(dt)
    if not status["converged"]:
        return [
            "NOT CONVERGED: the numbers above are not a result, and what the data "
            "identify is not judged; rerun with more warm-up or more draws, or another seed. "
            + "; ".join(status["reasons"])
        ] + walls
    return walls + identifiability(dt)


def format_table(summary: dict) -> str:
    """Human-readable table of a summary."""
    hdr = (
        f"{'param':<6} {'particle':<20} {'mean':>9} {'sd':>8} {'hdi':>21} {'r_hat':>6} "
        f"{'ess_bulk':>8} {'ess_tail':>8}"
    )
    lines = [hdr]

    def num(x, fmt):
        return "nan" if x is None else format(x, fmt)

    for row in summary["parameters"]:
        hdi = f"[{num(row['hdi_low'], '.3g')}, {num(row['hdi_high'], '.3g')}]"
        lines.append(
            f"{row['name']:<6} {row['particle']:<20} {num(row['mean'], '.4g'):>9} "
            f"{num(row['sd'], '.3g'):>8} {hdi:>21} {num(row['r_hat'], '.3f'):>6} "
            f"{num(row['ess_bulk'], '.0f'):>8} {num(row['ess_tail'], '.0f'):>8}"
        )
    d = summary["diagnostics"]
    lines.append(
        f"{d['chains']} chains x {d['draws']} draws, {d['divergences']} divergences, "
        f"sampling {d['sampling_time_s']:.1f} s; HDI {summary['parameters'][0]['hdi_prob']:.0%}"
        if summary["parameters"]
        else ""
    )
    return "\n".join(lines)


def render(dt: xr.DataTree, fmt: str = "table") -> tuple[str, list[str]]:
    """Return the summary as ``bayes-rheo summary`` prints it, and the notes under it.

    Parameters
    ----------
    dt : xarray.DataTree
        A fit's result.
    fmt : {"table", "json", "csv"}
        How the parameter rows are written.

    Returns
    -------
    text : str
        The table, the JSON of :func:`summarize` or its parameter rows as CSV, ending
        in a newline.
    notes : list of str
        :func:`notes`.
    """
    summary = summarize(dt)
    if fmt == "json":
        text = json.dumps(summary, indent=2) + "\n"
    elif fmt == "csv":
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(summary["parameters"][0]))
        writer.writeheader()
        writer.writerows(summary["parameters"])
        text = buffer.getvalue()
    else:
        text = format_table(summary) + "\n"
    return text, notes(dt, summary)


def notes(dt: xr.DataTree, summary: dict | None = None) -> list[str]:
    """Return the notes printed under a summary: :func:`warnings_for`, :func:`judgements`."""
    return warnings_for(summarize(dt) if summary is None else summary) + judgements(dt)

"""Posterior summaries of mu_s, A, b (ArviZ diagnostics) and their warnings."""

from __future__ import annotations

import math
import tomllib

import arviz as az
import numpy as np
import xarray as xr

from bayes_rheo.fit import sampling_time

PARAMETERS = ("mu_s", "A", "b")
HDI_PROB = 0.94
#: Thresholds below which a plain warning is printed.
R_HAT_MAX = 1.01
ESS_MIN = 400


def _float(x) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


def summarize(dt: xr.DataTree, hdi_prob: float = HDI_PROB) -> dict:
    """Summary in the JSON contract of DESIGN section 7.

    Parameters
    ----------
    dt : xarray.DataTree
        Result of :func:`bayes_rheo.fit.fit`.
    hdi_prob : float
        HDI probability.

    Returns
    -------
    dict
        ``{"parameters": [...], "diagnostics": {...}}``.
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
    stats = dt["sample_stats"]
    return {
        "parameters": rows,
        "diagnostics": {
            "chains": int(post.sizes["chain"]),
            "draws": int(post.sizes["draw"]),
            "divergences": int(np.asarray(stats["diverging"]).sum()),
            "sampling_time_s": _float(sampling_time(dt)),
        },
    }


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


def identifiability(dt, spec) -> list[str]:
    """Say which rheological parameters the data barely constrain.

    Compares the posterior sd of ``log theta`` with its prior sd: ``sigma`` of the
    lognormal prior, widened by the group scales where a hierarchy adds shape or
    material effects (``E[(sigma_g z)^2] = scale^2``; a mixture of shapes counts its
    squared weights). A ratio above 0.5 means the data removed less than half the
    prior's spread.
    """
    post = dt["posterior"]
    lines = []
    for name in PARAMETERS:
        if name not in post.data_vars:
            continue
        sigma = getattr(spec.priors, name).sigma
        structure = getattr(spec.hierarchy, name)
        scale = getattr(spec.priors.group_scale, name) if spec.priors.group_scale else 0.0
        weights = _shape_weights(dt)
        for particle in post[name].coords["particle"].values:
            var = sigma**2
            if "shape" in structure:
                var += scale**2 * float(np.sum(weights.get(str(particle), [1.0]) ** 2))
            if "material" in structure:
                var += scale**2
            ratio = float(np.log(post[name].sel(particle=particle)).std()) / np.sqrt(var)
            if ratio > 0.5:
                lines.append(
                    f"note: {name}[{particle}] is weakly identified: posterior sd of "
                    f"log {name} is {ratio:.0%} of the prior's (prior-dominated)"
                )
    return lines


def _shape_weights(dt) -> dict[str, np.ndarray]:
    """Shape composition of each particle type, from the datasets stored with a result."""
    import json

    texts = json.loads(dt.attrs.get("datasets", "{}"))
    out = {}
    for files in texts.values():
        meta = tomllib.loads(files["meta.toml"])
        out[meta["particle"]] = np.array(list(meta["shape"].values()), dtype=float)
    return out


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

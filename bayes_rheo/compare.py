"""Shape versus material: which of mu_s, A, b each sets, and how sure we are.

Everything is computed from posterior draws of a hierarchical fit (``bayes-rheo fit``
with a spec whose hierarchy has shape and material effects) and, for the model
comparison, from fits of the other structures to the same data.

Verdict rule (the documented one; the numbers it rests on are reported beside it).
For each parameter theta and each contrast between particle types that differ only
in shape (same material) or only in material (same shape composition), compute the
posterior probability that the two differ by more than ``ROPE`` (10%) in theta:
``P(|log theta_1 - log theta_2| > log 1.1)``. Shape *matters* when a shape contrast
reaches ``DECISIVE`` (0.95); material likewise. The verdict is ``"shape+material"``,
``"shape"``, ``"material"`` or ``"neither"``. A 10% region of practical equivalence
keeps a real but negligible difference (and a weakly identified parameter, whose
contrasts are wide) from being called an effect.
"""

from __future__ import annotations

import json
import tomllib
import warnings
from dataclasses import dataclass

import numpy as np
import xarray as xr

from bayes_rheo.summary import PARAMETERS

#: Relative difference below which two particle types count as practically equal.
ROPE = 0.10
#: Posterior probability of a difference beyond the ROPE that counts as an effect.
DECISIVE = 0.95
HDI_PROB = 0.94


@dataclass(frozen=True)
class ParticleInfo:
    """Material and shape composition of a particle type."""

    material: str
    shape: dict[str, float]


def particle_info(dt: xr.DataTree) -> dict[str, ParticleInfo]:
    """Material and shape composition of every particle type in a result."""
    info = {}
    for files in json.loads(dt.attrs["datasets"]).values():
        meta = tomllib.loads(files["meta.toml"])
        info[meta["particle"]] = ParticleInfo(meta["material"], dict(meta["shape"]))
    return info


def contrast_pairs(info: dict[str, ParticleInfo]) -> list[dict]:
    """Pairs of particle types that differ in shape only or in material only.

    Shape contrasts: within each material, every pure-shape type against the material's
    circles (or its first pure shape). Material contrasts: every type against the
    composition-matched mixture of the reference material (the one with most types),
    when that material has the needed pure shapes.
    """
    pairs = []
    by_material: dict[str, dict[str, str]] = {}
    for p, pi in info.items():
        if len(pi.shape) == 1:
            by_material.setdefault(pi.material, {})[next(iter(pi.shape))] = p
    for material, pure in sorted(by_material.items()):
        base = "circle" if "circle" in pure else sorted(pure)[0]
        for shape, p in sorted(pure.items()):
            if shape != base:
                pairs.append(
                    {
                        "name": f"{shape} - {base} ({material})",
                        "kind": "shape",
                        "a": {p: 1.0},
                        "b": {pure[base]: 1.0},
                    }
                )
    if not by_material:
        return pairs
    counts = {m: sum(pi.material == m for pi in info.values()) for m in by_material}
    ref = max(sorted(counts), key=counts.get)
    ref_pure = by_material[ref]
    for p, pi in sorted(info.items()):
        if pi.material == ref or not all(s in ref_pure for s in pi.shape):
            continue
        mix = {ref_pure[s]: w for s, w in pi.shape.items()}
        label = " + ".join(f"{w:g} {ref_pure[s]}" for s, w in pi.shape.items())
        pairs.append(
            {"name": f"{p} - {ref} ({label})", "kind": "material", "a": {p: 1.0}, "b": mix}
        )
    return pairs


def _log_combo(post, name, weights: dict[str, float]) -> xr.DataArray:
    return sum(w * np.log(post[name].sel(particle=p)) for p, w in weights.items())


def _hdi(x, prob: float = HDI_PROB) -> tuple[float, float]:
    """Highest-density interval of draws of any shape (ArviZ's, on the flattened draws)."""
    import arviz as az

    lo, hi = az.hdi(np.ravel(x), prob=prob)
    return float(lo), float(hi)


def contrasts(dt: xr.DataTree) -> list[dict]:
    """Posterior of every contrast for mu_s, A, b (ratio theta_a / theta_b)."""
    post = dt["posterior"]
    rows = []
    for pair in contrast_pairs(particle_info(dt)):
        for name in PARAMETERS:
            if name not in post.data_vars:
                continue
            diff = (_log_combo(post, name, pair["a"]) - _log_combo(post, name, pair["b"])).values
            lo, hi = _hdi(np.exp(diff))
            rows.append(
                {
                    "parameter": name,
                    "contrast": pair["name"],
                    "kind": pair["kind"],
                    "ratio_mean": float(np.mean(np.exp(diff))),
                    "ratio_hdi_low": lo,
                    "ratio_hdi_high": hi,
                    "p_beyond_rope": float(np.mean(np.abs(diff) > np.log1p(ROPE))),
                }
            )
    return rows


def group_scales(dt: xr.DataTree) -> list[dict]:
    """Posterior of sigma_shape and sigma_material per parameter, and P(shape > material)."""
    post = dt["posterior"]
    rows = []
    for name in PARAMETERS:
        row = {"parameter": name}
        draws = {}
        for group in ("shape", "material"):
            var = f"sigma_{group}_{name}"
            if var in post.data_vars:
                x = post[var].values
                draws[group] = x
                lo, hi = _hdi(x)
                row[f"sigma_{group}"] = {"mean": float(x.mean()), "hdi_low": lo, "hdi_high": hi}
        if len(draws) == 2:
            row["p_shape_gt_material"] = float(np.mean(draws["shape"] > draws["material"]))
        if len(row) > 1:
            rows.append(row)
    return rows


def verdict(contrast_rows: list[dict]) -> dict[str, dict]:
    """Apply the documented rule to the contrasts: one word per parameter, with evidence."""
    out = {}
    for name in PARAMETERS:
        rows = [r for r in contrast_rows if r["parameter"] == name]
        if not rows:
            continue
        evidence = {}
        for kind in ("shape", "material"):
            ps = [r["p_beyond_rope"] for r in rows if r["kind"] == kind]
            evidence[kind] = max(ps) if ps else None
        shape = (evidence["shape"] or 0.0) >= DECISIVE
        material = (evidence["material"] or 0.0) >= DECISIVE
        word = {
            (True, True): "shape+material",
            (True, False): "shape",
            (False, True): "material",
            (False, False): "neither",
        }[(shape, material)]
        out[name] = {
            "verdict": word,
            "p_shape_effect": evidence["shape"],
            "p_material_effect": evidence["material"],
        }
    return out


def format_verdict(v: dict[str, dict]) -> str:
    """One plain line per parameter, e.g. ``mu_s: shape (P shape 1.00, material 0.12)``."""
    lines = []
    for name, row in v.items():
        ps, pm_ = row["p_shape_effect"], row["p_material_effect"]

        def f(x):
            return "n/a" if x is None else f"{x:.2f}"

        lines.append(
            f"{name}: {row['verdict']}  (P(>{ROPE:.0%} difference): shape {f(ps)}, "
            f"material {f(pm_)})"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Model comparison (PSIS-LOO) and prediction for a particle type not in the data
# --------------------------------------------------------------------------------------

#: Observed variables whose dimension is labelled "dataset/i" or by dataset name.
_PER_DATASET = {
    "log_v": "ring",
    "phi_r_obs": "phi_ring",
    "tau_r_obs": "tau_ring",
    "P_r_obs": "P_ring",
    "P_obs": "dataset",
    "tau_i_obs": "dataset_tau_i",
    "tau_o_obs": "dataset_tau_o",
    "slow_mu_s_obs": "dataset_slow",
}


def dataset_log_likelihood(dt: xr.DataTree) -> xr.DataArray:
    """Log-likelihood of each whole dataset per draw (every measurement of it summed).

    PSIS-LOO over this leaves out one dataset at a time: the radial points of one
    profile are correlated (they share the latent nuisance parameters), so pointwise
    LOO over rings alone overstates how much independent evidence there is.
    """
    ll = dt["log_likelihood"]
    names = list(dt["posterior"].coords["dataset"].values)
    total = 0.0
    for var, dim in _PER_DATASET.items():
        if var not in ll.data_vars:
            continue
        labels = [str(x).split("/")[0] for x in ll[var].coords[dim].values]
        da = ll[var].assign_coords({dim: labels}).groupby(dim).sum()
        total = total + da.rename({dim: "dataset"}).reindex(dataset=names, fill_value=0.0)
    return total.rename("dataset_log_lik")


def loo_comparison(results: dict[str, xr.DataTree]) -> dict:
    """PSIS-LOO across fits of the same data: rings pointwise and whole datasets.

    ArviZ computes each fit's PSIS-LOO; the differences, their standard errors and the
    stacking weights are computed here from the pointwise elpd (ArviZ's stacking
    exponentiates raw pointwise elpd, which overflows for whole datasets).

    Parameters
    ----------
    results : dict of str to DataTree
        Fits by model name (each with a ``log_likelihood`` group).

    Returns
    -------
    dict
        ``{"rings": [...], "datasets": [...]}``, rows sorted best first with
        ``model, elpd, se, elpd_diff, dse, weight, p_loo, pareto_k_max, n_bad_k``.
    """
    import arviz as az

    out = {}
    for level in ("rings", "datasets"):
        data = {}
        for name, dt in results.items():
            if level == "rings":
                data[name] = dt
            else:
                ll = dataset_log_likelihood(dt)
                data[name] = xr.DataTree.from_dict(
                    {
                        "posterior": dt["posterior"].to_dataset(),
                        "log_likelihood": xr.Dataset({"dataset_log_lik": ll}),
                    }
                )
        var = "log_v" if level == "rings" else "dataset_log_lik"
        loos = {}
        with warnings.catch_warnings():
            # the Pareto k of every point is reported (pareto_k_max, n_bad_k)
            warnings.filterwarnings("ignore", "Estimated shape parameter of Pareto")
            for name, d in data.items():
                loos[name] = az.loo(d, var_name=var, pointwise=True)
        rows = []
        names = list(loos)
        points = np.array([np.ravel(loos[n].elpd_i) for n in names])
        best = int(np.argmax(points.sum(axis=1)))
        weights = _stacking_weights(points)
        for i, name in enumerate(names):
            res = loos[name]
            k = np.asarray(res.pareto_k)
            diff = points[best] - points[i]
            rows.append(
                {
                    "model": name,
                    "elpd": float(res.elpd),
                    "se": float(res.se),
                    "elpd_diff": float(diff.sum()),
                    "dse": float(np.sqrt(diff.size * np.var(diff))),
                    "weight": float(weights[i]),
                    "p_loo": float(res.p),
                    "pareto_k_max": float(np.nanmax(k)),
                    "n_bad_k": int(np.sum(k > 0.7)),
                    "n": int(k.size),
                }
            )
        out[level] = sorted(rows, key=lambda r: -r["elpd"])
    return out


def _stacking_weights(points: np.ndarray) -> np.ndarray:
    """Stacking weights (Yao et al. 2018) from pointwise LOO elpd, shape (model, point).

    Maximises ``sum_i log sum_k w_k exp(elpd_ki)`` over the simplex. Each point's
    elpd is shifted by its maximum over models first (the weights do not change), so
    whole-dataset elpds of hundreds do not overflow.
    """
    from scipy.optimize import minimize
    from scipy.special import logsumexp, softmax

    if points.shape[0] == 1:
        return np.ones(1)
    shifted = points - points.max(axis=0)

    def loss(z):
        w = softmax(np.append(z, 0.0))
        return -np.sum(logsumexp(shifted, b=w[:, None], axis=0))

    res = minimize(loss, np.zeros(points.shape[0] - 1), method="Nelder-Mead")
    return softmax(np.append(res.x, 0.0))


def predict_new_type(dt: xr.DataTree, shape: dict[str, float], material: str, seed: int = 0):
    """Posterior predictive of (mu_s, A, b) for a particle type not in the data.

    ``log theta = log theta_population + w . shape_effect + material_effect``; a shape
    or material not in the data gets a fresh effect drawn from its group scale.

    Parameters
    ----------
    dt : DataTree
        A hierarchical fit.
    shape : dict
        Shape composition by number, e.g. ``{"pentagon": 1.0}``.
    material : str
        Material name.
    seed : int
        Seed for the fresh effects.

    Returns
    -------
    xarray.Dataset
        ``mu_s``, ``A``, ``b`` with dims (chain, draw).
    """
    post = dt["posterior"]
    rng = np.random.default_rng(seed)
    out = {}
    for name in PARAMETERS:
        if f"{name}_population" not in post.data_vars:
            if name in post.data_vars and post[name].sizes.get("particle", 0) == 1:
                out[name] = post[name].isel(particle=0, drop=True)
            continue
        log_theta = np.log(post[f"{name}_population"])
        for group, levels in (("shape", shape), ("material", {material: 1.0})):
            effect = f"{name}_{group}_effect"
            if effect not in post.data_vars:
                continue
            known = [str(x) for x in post[effect].coords[group].values]
            for level, w in levels.items():
                if level in known:
                    log_theta = log_theta + w * post[effect].sel({group: level}, drop=True)
                else:
                    sigma = post[f"sigma_{group}_{name}"]
                    log_theta = log_theta + w * sigma * rng.standard_normal(sigma.shape)
        out[name] = np.exp(log_theta)
    return xr.Dataset(out)


def predict_new_type_speed(
    dt: xr.DataTree,
    shape: dict[str, float],
    material: str,
    reference,
    *,
    n_draws: int = 200,
    seed: int = 0,
) -> xr.Dataset:
    """Posterior predictive of v(r) in the cell for a particle type not in the data.

    The new type's ``mu_s``, ``A``, ``b`` come from :func:`predict_new_type`; the cell,
    grain size, density and everything the experiment sets (pressure, wall stress
    relative to yield, basal friction, packing layer, wall fluidities) from the same
    posterior draw of ``reference``, a fitted dataset standing in for the run (best of
    the same material, whose grains have the new type's size and density).

    Parameters
    ----------
    dt : DataTree
        A hierarchical fit.
    shape, material
        As in :func:`predict_new_type`.
    reference : Dataset
        A dataset of the fit.
    n_draws : int
        Number of posterior draws used.
    seed : int
        Seed for the draws and the fresh effects.

    Returns
    -------
    xarray.Dataset
        ``v`` [m/s] on dims (sample, ring_r) at the reference dataset's rings.
    """
    from bayes_rheo import physics as ph
    from bayes_rheo.derived import solve_draw
    from bayes_rheo.spec import spec_of_result

    spec = spec_of_result(dt.attrs)
    rheology = predict_new_type(dt, shape, material, seed=seed)
    stacked = {k: rheology[k].stack(sample=("chain", "draw")).values for k in rheology.data_vars}
    post = dt["posterior"].to_dataset().sel(dataset=reference.name)
    nuisance = {
        k: post[k].stack(sample=("chain", "draw")).values
        for k in ("P", "wall_ratio", "tau0", "r0", "g_i", "g_o")
    }
    total = stacked["mu_s"].size
    picks = np.random.default_rng(seed).choice(total, size=min(n_draws, total), replace=False)
    grid = ph.Grid.default(reference.R_i, reference.R_o, reference.d, spec.solver.cells_per_grain)
    rows = []
    for j in picks:
        mu_s = stacked["mu_s"][j]
        params = {k: nuisance[k][j] for k in ("P", "tau0", "r0", "g_i", "g_o")}
        params["S0"] = nuisance["wall_ratio"][j] * mu_s * nuisance["P"][j]
        params |= {"mu_s": mu_s, "b": stacked["b"][j]}
        params["A"] = stacked["A"][j] if "A" in stacked else 1e-6
        sol = solve_draw(reference, grid, params, spec)
        rows.append(sol.speed_at(reference.r))
    return xr.Dataset(
        {"v": (("sample", "ring_r"), np.array(rows))},
        coords={"sample": picks, "ring_r": reference.r},
        attrs={"reference": reference.name},
    )


def _speed_summary(dt: xr.DataTree, shape: str, material: str, datasets) -> dict | None:
    """Median and 94% interval of the predicted v(r) at a few radii (grain diameters)."""
    if not datasets:
        return None
    same = [ds for ds in datasets if ds.material == material]
    reference = (same or list(datasets))[0]
    v = predict_new_type_speed(dt, {shape: 1.0}, material, reference, n_draws=100)["v"]
    out = {"reference": reference.name, "r_minus_R_i_over_d": []}
    out |= {"median": [], "low": [], "high": []}
    gap = (reference.r - reference.R_i) / reference.d
    for target in (2.0, 5.0, 10.0, 20.0):
        i = int(np.argmin(np.abs(gap - target)))
        x = v.isel(ring_r=i).values
        lo, hi = np.quantile(x, [0.03, 0.97])
        out["r_minus_R_i_over_d"].append(round(float(gap[i]), 1))
        out["median"].append(float(np.median(x)))
        out["low"].append(float(lo))
        out["high"].append(float(hi))
    return out


def unseen_types(dt: xr.DataTree) -> list[tuple[str, str]]:
    """(shape, material) pairs of pure-shape particle types not in the data."""
    info = particle_info(dt)
    shapes = sorted({s for pi in info.values() for s in pi.shape})
    materials = sorted({pi.material for pi in info.values()})
    seen = {(next(iter(pi.shape)), pi.material) for pi in info.values() if len(pi.shape) == 1}
    return [(s, m) for m in materials for s in shapes if (s, m) not in seen]


def report(dt: xr.DataTree, others: dict[str, xr.DataTree] | None = None, datasets=None) -> dict:
    """Everything ``bayes-rheo compare`` prints, as a JSON-ready dict.

    Parameters
    ----------
    dt : DataTree
        The hierarchical fit the verdict is read from.
    others : dict, optional
        Fits of other specs to the same data, by name, for the LOO comparison.
    datasets : sequence of Dataset, optional
        The fitted datasets; with them, each unseen type also gets its predicted
        v(r) (:func:`predict_new_type_speed`).
    """
    rows = contrasts(dt)
    v = verdict(rows)
    predictions = []
    for shape, material in unseen_types(dt):
        draws = predict_new_type(dt, {shape: 1.0}, material)
        row = {"shape": shape, "material": material}
        for name in draws.data_vars:
            x = draws[name].values
            lo, hi = _hdi(x)
            row[name] = {"mean": float(x.mean()), "hdi_low": lo, "hdi_high": hi}
        row["speed"] = _speed_summary(dt, shape, material, datasets)
        predictions.append(row)
    out = {
        "verdict": {k: r["verdict"] for k, r in v.items()},
        "evidence": v,
        "rule": (
            f"an effect is present when some contrast has P(difference > {ROPE:.0%}) >= {DECISIVE}"
        ),
        "group_scales": group_scales(dt),
        "contrasts": rows,
        "predictions": predictions,
        "loo": None,
    }
    if others:
        name = dt.attrs.get("model_name", "result")
        out["loo"] = loo_comparison({name: dt, **others})
    return out


def format_report(rep: dict) -> str:
    """Human-readable tables of :func:`report`."""
    lines = ["verdict (" + rep["rule"] + "):", format_verdict(rep["evidence"]), ""]
    if rep["group_scales"]:
        lines.append(f"{'param':<6} {'sigma_shape':>22} {'sigma_material':>22} {'P(s>m)':>7}")
        for r in rep["group_scales"]:

            def cell(key, r=r):
                x = r.get(key)
                return (
                    "-"
                    if x is None
                    else f"{x['mean']:.2f} [{x['hdi_low']:.2f}, {x['hdi_high']:.2f}]"
                )

            p = r.get("p_shape_gt_material")
            lines.append(
                f"{r['parameter']:<6} {cell('sigma_shape'):>22} {cell('sigma_material'):>22} "
                f"{'-' if p is None else f'{p:.2f}':>7}"
            )
        lines.append("")
    lines.append(f"{'param':<6} {'contrast':<44} {'ratio':>7} {'94% HDI':>17} {'P(>10%)':>8}")
    for r in rep["contrasts"]:
        lines.append(
            f"{r['parameter']:<6} {r['contrast']:<44} {r['ratio_mean']:>7.3f} "
            f"{f'[{r["ratio_hdi_low"]:.3f}, {r["ratio_hdi_high"]:.3f}]':>17} "
            f"{r['p_beyond_rope']:>8.2f}"
        )
    if rep["predictions"]:
        lines += ["", "particle types not in the data (posterior predictive, mean [94% HDI]):"]
        for r in rep["predictions"]:
            cells = [
                f"{k} {r[k]['mean']:.3g} [{r[k]['hdi_low']:.3g}, {r[k]['hdi_high']:.3g}]"
                for k in PARAMETERS
                if k in r
            ]
            lines.append(f"  {r['material']} {r['shape']}: " + ", ".join(cells))
            sp = r.get("speed")
            if sp:
                cells = [
                    f"{g:g}d {m:.2g} [{lo:.2g}, {hi:.2g}]"
                    for g, m, lo, hi in zip(
                        sp["r_minus_R_i_over_d"], sp["median"], sp["low"], sp["high"], strict=True
                    )
                ]
                lines.append(
                    f"    v(r) [m/s] at r - R_i = (cell of {sp['reference']}): " + ", ".join(cells)
                )
    if rep["loo"]:
        for level, rows in rep["loo"].items():
            w = max(16, *(len(r["model"]) for r in rows))
            lines += ["", f"PSIS-LOO over {level} (best first):"]
            lines.append(
                f"  {'model':<{w}} {'elpd':>10} {'se':>7} {'diff':>8} {'dse':>7} {'weight':>7} "
                f"{'k>0.7':>6}"
            )
            for r in rows:
                lines.append(
                    f"  {r['model']:<{w}} {r['elpd']:>10.1f} {r['se']:>7.1f} "
                    f"{r.get('elpd_diff', 0.0):>8.1f} {r.get('dse', 0.0):>7.1f} "
                    f"{r.get('weight', 1.0):>7.2f} {r['n_bad_k']:>3}/{r['n']}"
                )
    return "\n".join(lines)

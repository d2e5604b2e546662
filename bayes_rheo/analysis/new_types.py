"""Posterior predictions for a particle type not in the data: its mu_s, A, b and its v(r).

A hierarchical fit's population, shape and material effects combine into the new type's
parameters; a shape or material not in the data gets a fresh effect drawn from its group
scale.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from bayes_rheo.analysis.summary import HDI_PROB
from bayes_rheo.forward.params import FIXED_EXPONENT, FlowParams
from bayes_rheo.io.results import StoredResult
from bayes_rheo.io.spec import PARAMETERS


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
    from bayes_rheo.analysis.derived import solve_draw
    from bayes_rheo.forward.grid import Grid

    spec = StoredResult.of(dt).spec
    rheology = predict_new_type(dt, shape, material, seed=seed)
    stacked = {k: rheology[k].stack(sample=("chain", "draw")).values for k in rheology.data_vars}
    post = dt["posterior"].to_dataset().sel(dataset=reference.name)
    nuisance = {
        k: post[k].stack(sample=("chain", "draw")).values
        for k in ("P", "wall_ratio", "tau0", "r0", "g_i", "g_o")
        if k in post  # a wall fluidity the model does not sample is set by solve_draw
    }
    total = stacked["mu_s"].size
    picks = np.random.default_rng(seed).choice(total, size=min(n_draws, total), replace=False)
    grid = Grid.default(reference.R_i, reference.R_o, reference.d, spec.solver.cells_per_grain)
    rows = []
    for j in picks:
        mu_s, P = stacked["mu_s"][j], nuisance["P"][j]
        at = {k: nuisance[k][j] if k in nuisance else 0.0 for k in ("tau0", "r0", "g_i", "g_o")}
        params = FlowParams(
            P=P, S0=nuisance["wall_ratio"][j] * mu_s * P, mu_s=mu_s, b=stacked["b"][j],
            A=stacked["A"][j] if "A" in stacked else np.nan, **at,  # no A: local rheology
            nu=stacked["nu"][j] if "nu" in stacked else FIXED_EXPONENT,
        )  # fmt: skip
        sol = solve_draw(reference, grid, params, spec)
        rows.append(sol.speed_at(reference.r))
    return xr.Dataset(
        {"v": (("sample", "ring_r"), np.array(rows))},
        coords={"sample": picks, "ring_r": reference.r},
        attrs={"reference": reference.name},
    )


def speed_summary(dt: xr.DataTree, shape: str, material: str, datasets) -> dict | None:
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
        lo, hi = np.quantile(x, [(1 - HDI_PROB) / 2, (1 + HDI_PROB) / 2])
        out["r_minus_R_i_over_d"].append(round(float(gap[i]), 1))
        out["median"].append(float(np.median(x)))
        out["low"].append(float(lo))
        out["high"].append(float(hi))
    return out


def unseen_types(dt: xr.DataTree) -> list[tuple[str, str]]:
    """(shape, material) pairs of pure-shape particle types not in the data."""
    info = StoredResult.of(dt).particles
    shapes = sorted({s for pi in info.values() for s in pi.shape})
    materials = sorted({pi.material for pi in info.values()})
    seen = {(next(iter(pi.shape)), pi.material) for pi in info.values() if len(pi.shape) == 1}
    return [(s, m) for m in materials for s in shapes if (s, m) not in seen]

"""Derived fields as posterior predictions: v, gammadot, I, mu, xi, g on the radial grid.

These are functions of the posterior draws, computed with the numpy forward model; they
are never fitted as extra data.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import xarray as xr

from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.grid import Grid
from bayes_rheo.forward.params import FIXED_EXPONENT, FlowParams
from bayes_rheo.io.datasets import Dataset
from bayes_rheo.io.results import StoredResult

FIELDS = ("v", "gammadot", "I", "mu", "xi", "g", "g_loc")


def _draw_params(post: xr.Dataset, ds: Dataset, flat: int) -> FlowParams:
    def value(name, dim_value):
        arr = post[name].stack(sample=("chain", "draw")).isel(sample=flat)
        return float(arr.sel(**dim_value)) if dim_value else float(arr)

    on_ds = {"dataset": ds.name}
    on_p = {"particle": ds.particle}
    return FlowParams(
        P=value("P", on_ds),
        S0=value("S0", on_ds),
        tau0=value("tau0", on_ds),
        r0=value("r0", on_ds),
        mu_s=value("mu_s", on_p),
        A=value("A", on_p) if "A" in post else np.nan,  # the local rheology has no A
        b=value("b", on_p),
        # a wall fluidity the model does not sample is set by solve_draw (or unused)
        g_i=value("g_i", on_ds) if "g_i" in post else 0.0,
        g_o=value("g_o", on_ds) if "g_o" in post else 0.0,
        nu=value("nu", on_p) if "nu" in post else FIXED_EXPONENT,
    )


def solve_draw(ds: Dataset, grid: Grid, params: FlowParams, spec) -> ph.FlowSolution:
    """Forward solve of one posterior draw in ``ds``'s cell with the spec's boundary modes.

    A wall the model does not sample (boundary mode ``fixed``) takes its fluidity from the
    data instead of ``params``.
    """
    from bayes_rheo.problem.observation import (
        sampled_walls,
        unsampled_wall_fluidity,
        wall_modes,
    )

    fixed = {
        key: unsampled_wall_fluidity(ds, spec, key)
        for key in ("g_i", "g_o")
        if key not in sampled_walls(spec)
    }
    inner, outer = wall_modes(spec)
    return ph.solve_flow(
        R_i=ds.R_i, R_o=ds.R_o, d=ds.d, rho=ds.rho, grid=grid, inner=inner, outer=outer,
        rheology=spec.rheology, **params._replace(**fixed)._asdict(),
    )  # fmt: skip


def _length(mu, p: FlowParams, d: float, rheology: str) -> np.ndarray:
    """Return the nonlocal length [m]: Eq. 7's cooperative length, or the gradient model's."""
    if rheology == "gradient":
        from bayes_rheo.forward.gradient import relaxation_lengths

        return relaxation_lengths(mu, mu_s=p.mu_s, A=p.A, d=d)
    return ph.cooperative_length(mu, mu_s=p.mu_s, A=p.A, d=d, nu=p.nu)


def posterior_fields(
    dt: xr.DataTree, datasets: Sequence[Dataset], *, n_draws: int = 200, seed: int = 0
) -> dict[str, xr.Dataset]:
    """Fields of the forward model for a random subset of posterior draws.

    Parameters
    ----------
    dt : xarray.DataTree
        Result of :func:`bayes_rheo.inference.fit.fit`.
    datasets : sequence of Dataset
        The fitted datasets.
    n_draws : int
        Number of posterior draws used.
    seed : int
        Seed for choosing the draws.

    Returns
    -------
    dict
        Dataset name to an xarray Dataset with variables ``v`` [m/s], ``gammadot``
        [1/s], ``I`` [-], ``mu`` [-], ``xi`` [m], ``g`` and ``g_loc`` [1/s] on dims
        ``(sample, radius)``; ``v_rings`` [m/s], the speed at the dataset's rings, and
        ``v_pred`` [m/s], one draw of the observed speed there from the likelihood
        (the posterior predictive: tracking floor and log-normal noise, as in
        :func:`bayes_rheo.inference.model.build_model`). ``sample`` indexes the stacked
        ``(chain, draw)`` posterior.
    """
    from bayes_rheo.problem.observation import observed_log_speed

    post = dt["posterior"].to_dataset()
    spec = StoredResult.of(dt).spec
    total = post.sizes["chain"] * post.sizes["draw"]
    rng = np.random.default_rng(seed)
    picks = rng.choice(total, size=min(n_draws, total), replace=False)
    stacked = post[["v_floor", "log_v_extra_sd"]].stack(sample=("chain", "draw"))
    out = {}
    for ds in datasets:
        grid = Grid.default(ds.R_i, ds.R_o, ds.d, spec.solver.cells_per_grain)
        rows = {f: [] for f in FIELDS}
        v_rings = []
        for flat in picks:
            p = _draw_params(post, ds, int(flat))
            sol = solve_draw(ds, grid, p, spec)
            rows["v"].append(sol.v)
            v_rings.append(sol.speed_at(ds.r))
            rows["gammadot"].append(sol.gammadot)
            rows["I"].append(sol.I)
            rows["mu"].append(sol.mu)
            rows["xi"].append(_length(sol.mu, p, ds.d, spec.rheology))
            rows["g"].append(sol.g)
            rows["g_loc"].append(sol.g_loc)
        v_rings = np.array(v_rings)
        noise = stacked.sel(dataset=ds.name).isel(sample=picks)
        floor = noise["v_floor"].to_numpy()[:, None]
        extra = noise["log_v_extra_sd"].to_numpy()[:, None]
        log_mean, log_sd = observed_log_speed(
            np.log(np.maximum(v_rings, 1e-300)), floor, ds.v_se / ds.v, extra
        )
        v_pred = np.exp(log_mean + log_sd * rng.standard_normal(v_rings.shape))
        out[ds.name] = xr.Dataset(
            {f: (("sample", "radius"), np.array(rows[f])) for f in FIELDS}
            | {
                "v_rings": (("sample", "ring_r"), v_rings),
                "v_pred": (("sample", "ring_r"), v_pred),
            },
            coords={"radius": grid.r, "sample": picks, "ring_r": ds.r},
            attrs={"dataset": ds.name, "particle": ds.particle},
        )
    return out

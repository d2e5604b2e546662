"""Draws computed after sampling, each from its exact conditional given a posterior draw.

The sampler sees neither the group scales of integrated hierarchies (integrated out in
closed form, :func:`bayes_rheo.inference.model._particle_parameter`) nor the regime of
a wall that may yield (marginalised, :func:`bayes_rheo.inference.model._mix_wall_regimes`).
Given each draw of the other parameters both have exact conditionals, which
:func:`group_scale_draws` and :func:`wall_regime_draws` draw from with seeded streams
(one per variable and chain, along the draws) to add them to the trace
(:func:`bayes_rheo.inference.fit.with_group_scales`).
"""

from __future__ import annotations

import zlib

import numpy as np
import xarray as xr
from scipy.special import expit

from bayes_rheo.io.spec import PARAMETERS, ModelSpec, variance_prior


def group_scale_draws(draws: xr.Dataset, spec: ModelSpec, seed: int) -> dict[str, xr.DataArray]:
    """Each draw's group scales from their exact conditionals (integrated scales).

    Given a group's n effects (``u = H^T e / c``-coordinates, ``||H^T e||^2 = ||e||^2``),
    ``sigma^2 | e ~ InvGamma(a + (n - 1) / 2, beta + ||e||^2 / 2)``; a group with one
    level has no effect to learn from and its scale is a prior draw. The Gamma variates
    come from one stream per scale and chain, drawn along the draws, so the first n draws
    of a longer run get the same scales as a run of n draws.

    Parameters
    ----------
    draws : xarray.Dataset
        Posterior (or prior) draws with dims (chain, draw) holding the
        ``{name}_{group}_effect`` variables.
    spec : ModelSpec
        The spec the draws are of.
    seed : int
        Seed of the streams.

    Returns
    -------
    dict
        ``sigma_{group}_{name}`` on dims (chain, draw) for every grouped parameter; empty
        for sampled scales (they are in the draws already).
    """
    if spec.hierarchy.scales != "integrated":
        return {}
    out = {}
    for name in PARAMETERS:
        structure = getattr(spec.hierarchy, name)
        for group in ("shape", "material"):
            label = f"{name}_{group}_effect"
            if group not in structure or label not in draws:
                continue
            a, beta = variance_prior(getattr(spec.priors.group_scale, name))
            effect = draws[label]
            n = effect.sizes[group]
            sq = (effect**2).sum(group).transpose("chain", "draw").values
            shape = a + (n - 1) / 2
            key = f"sigma_{group}_{name}"
            g = np.stack(
                [
                    np.random.default_rng([seed, zlib.crc32(key.encode()), c]).standard_gamma(
                        shape, size=sq.shape[1]
                    )
                    for c in range(sq.shape[0])
                ]
            )
            sigma = np.sqrt((beta + sq / 2) / g)
            coords = {d: effect.coords[d] for d in ("chain", "draw")}
            out[key] = xr.DataArray(sigma, dims=("chain", "draw"), coords=coords)
    return out


#: Per-dataset values that differ between the two regimes of a wall that may yield.
WALL_REGIME_VARIABLES = ("wall_ratio", "S0", "g_i")


def wall_regime_draws(draws: xr.Dataset, seed: int) -> dict[str, xr.DataArray]:
    """Each draw's regime of the walls that may yield, from its exact conditional.

    The fit marginalises the regime
    (:func:`bayes_rheo.inference.model._mix_wall_regimes`); given a draw's
    parameters it is local with probability ``expit(wall_local_log_odds)``
    (``wall_local_probability``). ``wall_local`` (1: the wall at its local fluidity) is
    drawn from it, one uniform stream per chain along the draws (a longer run starts
    with the same regimes), and ``wall_ratio``, ``S0`` and ``g_i`` of those walls become
    the drawn regime's: every draw has one wall, which the post-processing, the summary
    and the design read. The same draws give the same result when applied again.
    Empty where no wall may yield.
    """
    if "wall_local_log_odds" not in draws:
        return {}
    odds = draws["wall_local_log_odds"].transpose("chain", "draw", "either_wall")
    p = xr.apply_ufunc(expit, odds)
    u = np.stack(
        [
            np.random.default_rng([seed, zlib.crc32(b"wall_local"), c]).random(p.shape[1:])
            for c in range(p.shape[0])
        ]
    )
    local = p.copy(data=(u < p.values).astype(np.int8))
    out = {"wall_local": local, "wall_local_probability": p}
    names = list(odds.coords["either_wall"].values)
    as_dataset = local.rename(either_wall="dataset")
    for name in WALL_REGIME_VARIABLES:
        if name not in draws:
            continue
        value = draws[name].transpose("chain", "draw", "dataset").copy()
        latent = draws[f"{name}_latent"].rename(either_wall="dataset")
        value.loc[{"dataset": names}] = xr.where(
            as_dataset == 1, value.sel(dataset=names), latent
        ).transpose("chain", "draw", "dataset")
        out[name] = value
    return out
